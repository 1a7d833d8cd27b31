"""Configuration files: YAML sections that load into the frozen parameter dataclasses.

A config file is a mapping of sections (``phantom:``, ``scan:``, later stages' names) to
parameters. Unknown sections or keys and values of the wrong type are errors that name the file
and the key, never silently ignored.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import yaml

from .errors import InputError, MissingInputError

__all__ = ["dump_config", "load_config", "section_to"]


def load_config(path: str | os.PathLike, *, sections: tuple[str, ...] | None = None
                ) -> dict[str, dict[str, Any]]:
    """Read a YAML config: a mapping of section name to a mapping of parameters.

    Raises
    ------
    MissingInputError, InputError
        Missing file, not YAML, not a mapping of mappings, or a section not in ``sections``.
    """
    path = Path(path)
    if not path.exists():
        raise MissingInputError(path)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise InputError(path, f"not valid YAML ({exc})") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise InputError(path, "a config must be a mapping of sections (e.g. 'phantom:')")
    for name, section in data.items():
        if sections is not None and name not in sections:
            raise InputError(path, f"unknown section {name!r}; expected {list(sections)}")
        if not isinstance(section, dict):
            raise InputError(path, f"section {name!r} must be a mapping of parameters")
    return data


def section_to(cls, values: dict[str, Any], *, source: str | os.PathLike = "config",
               section: str = ""):
    """Build the frozen dataclass ``cls`` from a config section, naming the file and key on
    error (unknown key, wrong type, value out of range)."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    where = f"section {section!r}: " if section else ""
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise InputError(source, f"{where}unknown keys {unknown}; known: {sorted(fields)}")
    for key, value in values.items():
        default = fields[key].default
        if isinstance(default, bool) and not isinstance(value, bool):
            raise InputError(source, f"{where}{key} must be true or false, got {value!r}")
        if isinstance(default, (int, float)) and not isinstance(default, bool):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise InputError(source, f"{where}{key} must be a number, got {value!r}")
        if isinstance(default, str) and not isinstance(value, str):
            raise InputError(source, f"{where}{key} must be a string, got {value!r}")
    try:
        return cls(**values)
    except (TypeError, ValueError) as exc:
        raise InputError(source, f"{where}{exc}") from None


def dump_config(sections: dict[str, Any]) -> str:
    """YAML text of parameter sections (dataclasses are expanded), loadable by load_config."""
    plain = {}
    for name, value in sections.items():
        if dataclasses.is_dataclass(value):
            value = dataclasses.asdict(value)
        plain[name] = {k: list(v) if isinstance(v, tuple) else v for k, v in value.items()}
    return yaml.safe_dump(plain, sort_keys=False)
