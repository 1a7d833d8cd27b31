"""Configuration files: strict YAML into nested frozen parameter dataclasses, and back.

A config file is a mapping of sections (``segment:``, ``register:``, ``transfer:``...) to
parameters; a section may hold nested sections (``transfer: {harmonic: {tol: 0.001}}``). One
loader serves every command and every parameter class: the annotations of the dataclass say
what each key takes, and anything else is refused with the file, the section and the key named:

- an unknown key, at any depth (with the nearest known key when one is close: a misspelling);
- a value of the wrong type (``radii_mm: 5`` where a list of numbers is expected, ``tol: fast``);
- a value the class itself refuses (its ``__post_init__`` raises ``ValueError``);
- a key given twice in one mapping (YAML would silently keep the last one);
- text that is not YAML, or not a mapping of sections.

``1e-3`` is read as a number (plain PyYAML reads it as a string, following YAML 1.1).

:func:`to_plain` and :func:`dump_config` write parameters back as YAML that :func:`from_mapping`
reads into equal dataclasses (tested for every sample config and every output's
``params.yaml``).
"""

from __future__ import annotations

import dataclasses
import difflib
import os
import re
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from .errors import InputError, MissingInputError

__all__ = ["check_keys", "dump_config", "from_mapping", "load_config", "load_params",
           "read_yaml", "section_to", "to_plain"]


# =============================================================================================
# YAML: duplicate keys refused, 1e-3 a number
# =============================================================================================
class _DuplicateKey(Exception):
    def __init__(self, key, line: int, first_line: int):
        super().__init__(key)
        self.key, self.line, self.first_line = key, line, first_line


class _StrictLoader(yaml.SafeLoader):
    """SafeLoader that refuses a key given twice in one mapping."""

    def construct_mapping(self, node, deep=False):
        seen: dict = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)
            try:
                first = seen.get(key)
            except TypeError:  # an unhashable key: the base class says so
                break
            if first is not None:
                raise _DuplicateKey(key, key_node.start_mark.line + 1, first)
            seen[key] = key_node.start_mark.line + 1
        return super().construct_mapping(node, deep=deep)


# numbers such as 1e-3 and 5E+2, which YAML 1.1 (PyYAML) reads as strings
_StrictLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"))


def read_yaml(path: str | os.PathLike) -> Any:
    """The YAML document in ``path``, read strictly (duplicate keys refused).

    Raises
    ------
    MissingInputError, InputError
        The file is missing, not UTF-8 text, not YAML, or repeats a key.
    """
    path = Path(path)
    if not path.is_file():
        raise MissingInputError(path, "no such file" if not path.exists() else
                                "is a folder, not a YAML file")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, f"cannot read it as text ({exc})") from None
    try:
        return yaml.load(text, Loader=_StrictLoader)  # noqa: S506 - a SafeLoader subclass
    except _DuplicateKey as exc:
        raise InputError(path, f"line {exc.line}: key {exc.key!r} is given twice (first on "
                               f"line {exc.first_line}); YAML would keep only the last") from None
    except yaml.YAMLError as exc:
        raise InputError(path, f"not valid YAML ({exc})") from None


def load_config(path: str | os.PathLike, *, sections: tuple[str, ...] | None = None
                ) -> dict[str, dict[str, Any]]:
    """Read a YAML config: a mapping of section name to a mapping of parameters.

    Raises
    ------
    MissingInputError, InputError
        Missing file, not YAML, a repeated key, not a mapping of mappings, or a section not in
        ``sections``.
    """
    data = read_yaml(path)
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise InputError(path, "a config must be a mapping of sections (e.g. 'register:')")
    if sections is not None:
        check_keys(data, sections, source=path, what="section")
    for name, section in data.items():
        if section is None:
            data[name] = {}
        elif not isinstance(section, dict):
            raise InputError(path, f"section {name!r} must be a mapping of parameters, got "
                                   f"{_shown(section)}")
    return data


def check_keys(values: Mapping, known, *, source: str | os.PathLike, where: str = "",
               what: str = "key") -> None:
    """Refuse the keys of ``values`` not in ``known``, naming the nearest known one."""
    known = list(known)
    for key in values:
        if key in known:
            continue
        near = difflib.get_close_matches(str(key), [str(k) for k in known], n=1, cutoff=0.6)
        hint = f" (did you mean {near[0]!r}?)" if near else ""
        prefix = f"section {where!r}: " if where else ""
        if what == "section" and not where:
            raise InputError(source, f"unknown section {key!r}{hint}; expected {known}")
        raise InputError(source, f"{prefix}unknown {what} {key!r}{hint}; known: "
                                 f"{sorted(map(str, known))}")


# =============================================================================================
# mappings -> dataclasses
# =============================================================================================
def from_mapping(cls, values: Mapping | None, *, source: str | os.PathLike = "config",
                 where: str = ""):
    """Build the frozen dataclass ``cls`` from a mapping, recursively: nested dataclass fields
    from nested mappings, tuples from lists, numbers checked, keys checked; a missing key takes
    the field's default. Errors name ``source`` and the dotted section ``where``."""
    values = {} if values is None else values
    if not isinstance(values, Mapping):
        raise InputError(source, f"{_where(where)}must be a mapping of parameters, got "
                                 f"{_shown(values)}")
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    check_keys(values, fields, source=source, where=where)
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for key, value in values.items():
        inner = f"{where}.{key}" if where else str(key)
        kwargs[key] = _convert(value, hints.get(key, Any), source=source, where=inner)
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(source, f"{_where(where)}{exc}") from None


def section_to(cls, values: Mapping | None, *, source: str | os.PathLike = "config",
               section: str = ""):
    """:func:`from_mapping` for one section of a config file."""
    return from_mapping(cls, values, source=source, where=section)


def load_params(cls, path: str | os.PathLike):
    """A whole config file into ``cls``, whose fields are the file's sections."""
    data = read_yaml(path)
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise InputError(path, "a config must be a mapping of sections (e.g. 'register:')")
    fields = [f.name for f in dataclasses.fields(cls) if f.init]
    check_keys(data, fields, source=path, what="section")
    return from_mapping(cls, data, source=path)


def _where(where: str) -> str:
    return f"section {where!r}: " if where else ""


def _say(where: str, problem: str) -> str:
    parent, _, key = where.rpartition(".")
    return (f"section {parent!r}: " if parent else "") + f"{key} {problem}"


def _shown(value) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


_NONE = type(None)


def _describe(hint) -> str:
    origin = typing.get_origin(hint)
    if hint is bool:
        return "true or false"
    if hint is int:
        return "a whole number"
    if hint is float:
        return "a number"
    if hint is str:
        return "a string"
    if hint is _NONE:
        return "null"
    if dataclasses.is_dataclass(hint):
        return "a mapping of parameters"
    if origin is tuple:
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_plural(args[0])}"
        return f"a list of {len(args)} {_plural(args[0])}" if args else "a list"
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in typing.get_args(hint))
    if origin is typing.Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(hint))
    if origin in (dict, Mapping) or hint in (dict, Mapping):
        return "a mapping"
    return getattr(hint, "__name__", str(hint))


def _plural(hint) -> str:
    text = _describe(hint)
    for one, many in (("a whole number", "whole numbers"), ("a number", "numbers"),
                      ("a string", "strings"), ("true or false", "true/false values")):
        if text == one:
            return many
    return text.removeprefix("a ").removeprefix("an ") + "s"


class _Mismatch(Exception):
    pass


def _convert(value, hint, *, source, where):
    try:
        return _coerce(value, hint, source=source, where=where)
    except _Mismatch:
        if dataclasses.is_dataclass(hint):
            raise InputError(source, f"section {where!r} must be a mapping of parameters, got "
                                     f"{_shown(value)}") from None
        raise InputError(source, _say(where, f"must be {_describe(hint)}, got "
                                             f"{_shown(value)}")) from None


def _coerce(value, hint, *, source, where):
    if hint is Any or hint is object:
        return value
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        if value is None:
            if _NONE in args:
                return None
            raise _Mismatch
        for arg in args:
            if arg is _NONE:
                continue
            try:
                return _coerce(value, arg, source=source, where=where)
            except _Mismatch:
                continue
        raise _Mismatch
    if dataclasses.is_dataclass(hint):
        if isinstance(value, hint):
            return value
        if not isinstance(value, Mapping):
            raise _Mismatch
        return from_mapping(hint, value, source=source, where=where)
    if hint is bool:
        if isinstance(value, bool):
            return value
        raise _Mismatch
    if hint is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return int(value)
        raise _Mismatch
    if hint is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise _Mismatch
    if hint is str:
        if isinstance(value, str):
            return value
        raise _Mismatch
    if hint is _NONE:
        if value is None:
            return None
        raise _Mismatch
    if origin is typing.Literal:
        if value in typing.get_args(hint):
            return value
        raise _Mismatch
    if origin is tuple or hint is tuple:
        if not isinstance(value, (list, tuple)):
            raise _Mismatch
        args = typing.get_args(hint)
        if not args:
            return tuple(value)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], source=source, where=where) for v in value)
        if len(value) != len(args):
            raise _Mismatch
        return tuple(_coerce(v, a, source=source, where=where) for v, a in zip(value, args))
    if origin in (dict, Mapping) or hint in (dict, Mapping):
        if not isinstance(value, Mapping):
            raise _Mismatch
        args = typing.get_args(hint)
        if len(args) == 2:   # a wrong value is named by its own key
            return {_coerce(k, args[0], source=source, where=where):
                    _convert(v, args[1], source=source, where=f"{where}.{k}")
                    for k, v in value.items()}
        return dict(value)
    if isinstance(hint, type):
        if isinstance(value, hint):
            return value
        raise _Mismatch
    return value


# =============================================================================================
# dataclasses -> YAML
# =============================================================================================
def to_plain(value):
    """Parameters as plain YAML/JSON values: dataclasses as mappings (every field), tuples as
    lists, paths as strings, NumPy scalars and arrays as numbers and lists."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        return {str(k): to_plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_plain(v) for v in value]
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if hasattr(value, "tolist") and callable(value.tolist):
        return value.tolist()
    return value


def dump_config(sections: Mapping[str, Any] | Any) -> str:
    """YAML text of parameter sections (a mapping of name to dataclass, or one dataclass whose
    fields are the sections), which :func:`load_config` and :func:`from_mapping` read back."""
    plain = to_plain(sections)
    return yaml.safe_dump(plain, sort_keys=False, default_flow_style=None, width=96)
