"""Atomic writes: a file, or a whole folder, appears under its final name complete, or not at
all, and an earlier one stays intact until then."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path

from ..errors import InputError, MissingInputError

__all__ = ["RECORD", "RESULT_FORMAT", "atomic_files", "atomic_path", "check_folder",
           "is_result_folder", "read_json",
           "suffix_of", "whole_folder", "write_json", "write_text"]

#: the record every folder written by :func:`whole_folder` holds, and its format
RECORD = "result.json"
RESULT_FORMAT = "mri_anatomy.result/1"

_DOUBLE_SUFFIXES = (".nii.gz", ".tar.gz", ".vtk.gz")


def _file_mode() -> int:
    """Permissions a plain ``open()`` would give a new file (mkstemp gives 0600)."""
    return 0o666 & ~_umask()


def suffix_of(path: str | os.PathLike) -> str:
    """The file's format suffix, lower case, keeping double suffixes like ``.nii.gz``."""
    name = Path(path).name.lower()
    for double in _DOUBLE_SUFFIXES:
        if name.endswith(double):
            return double
    return Path(name).suffix


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (same suffix); rename it onto ``path`` on success.

    On an exception the temporary file is removed and ``path`` is left as it was.
    """
    final = Path(path)
    final.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{final.name}.", suffix=f".partial{suffix_of(final)}",
                               dir=final.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.chmod(tmp_path, _file_mode())
        os.replace(tmp_path, final)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


@contextlib.contextmanager
def atomic_files(folder: str | os.PathLike, *, last: tuple[str, ...] = ()) -> Iterator[Path]:
    """Yield an empty temporary folder; on success move what was written there into ``folder``.

    For results made of several files (MetaImage ``.mhd`` + ``.raw``, a DICOM series): files are
    moved one by one, those named in ``last`` (the headers) at the end, so a reader never finds a
    header whose data are missing. On an exception nothing is moved and the temporary folder is
    removed.
    """
    dest = Path(folder)
    dest.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".partial-", dir=dest))
    try:
        yield tmp
        files = [p for p in sorted(tmp.rglob("*")) if p.is_file()]
        files.sort(key=lambda p: p.name in last)
        for item in files:
            target = dest / item.relative_to(tmp)
            target.parent.mkdir(parents=True, exist_ok=True)
            os.replace(item, target)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def is_result_folder(folder: str | os.PathLike) -> bool:
    """Whether ``folder`` holds a record of this toolkit (``result.json`` of its format)."""
    record = Path(folder) / RECORD
    try:
        return json.loads(record.read_text(encoding="utf-8")).get("format") == RESULT_FORMAT
    except (OSError, ValueError, AttributeError):
        return False


def _inside(path: Path, folder: Path) -> bool:
    return path == folder or folder in path.parents


def _siblings(out: Path, tag: str) -> list[Path]:
    if not out.parent.is_dir():
        return []
    return sorted(out.parent.glob(f".{out.name}.{tag}-*"), key=lambda p: p.stat().st_mtime)


def _recover(out: Path) -> None:
    """Undo what a run killed part way left: a swap cut between its two renames (the earlier
    result waits under ``.NAME.old-*``: it is put back) and the folders it was building."""
    olds = _siblings(out, "old")
    if olds and not out.exists():
        os.replace(olds.pop(), out)
    for stale in olds + _siblings(out, "partial"):
        shutil.rmtree(stale, ignore_errors=True)


def check_folder(folder: str | os.PathLike, *, inputs: Iterable = ()) -> Path:
    """Refuse, naming it, a ``folder`` that a result cannot be written into: one that holds
    one of ``inputs`` (or lies inside an input folder), that is a file or lies under one, that
    cannot be written, or that is neither empty nor a result of this toolkit
    (:func:`is_result_folder`). What a killed run left beside it is cleaned up. Commands call
    it before any work; :func:`whole_folder` again before writing. Returns its absolute path.
    """
    out = Path(os.path.abspath(folder))
    for item in inputs:
        if item is None:
            continue
        src = Path(os.path.abspath(item))
        if _inside(src, out) or _inside(out, src):
            raise InputError(out, f"holds an input of this run ({src}) or lies inside it: "
                                  f"write the result to another folder")
    existing = out
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise InputError(out, "exists and is not a folder" if existing == out else
                              f"lies under {existing}, which is a file")
    writable = existing.parent if existing == out else existing
    if not os.access(writable, os.W_OK | os.X_OK):
        raise InputError(out, f"cannot be written: {writable} is not writable")
    _recover(out)
    if out.exists() and any(out.iterdir()) and not is_result_folder(out):
        raise InputError(out, f"is not empty and holds no result of mri_anatomy (no "
                              f"{RECORD}): give a new or empty folder, so that nothing in it "
                              f"is replaced by accident")
    return out


@contextlib.contextmanager
def whole_folder(folder: str | os.PathLike, *, inputs: Iterable = ()) -> Iterator[Path]:
    """Yield an empty folder beside ``folder`` to build a result in; on success it replaces
    ``folder`` whole (so no file of an earlier result survives in it), on an exception it is
    removed and ``folder`` is left as it was, its record included.

    Refused, naming the folder, before anything is written: a ``folder`` that holds one of
    ``inputs`` (or lies inside an input folder), that is a file, or that is neither empty nor
    a result of this toolkit (:func:`is_result_folder`). What a killed run left beside it is
    cleaned up first. The builder writes :data:`RECORD` (``result.json``, with ``"format":
    RESULT_FORMAT``) into the folder it is given; one process writes a folder at a time.
    """
    out = check_folder(folder, inputs=inputs)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~_umask())
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
            os.replace(out, old)      # a directory onto an empty one: atomic on POSIX
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def read_json(path: str | os.PathLike, *, what: str = "JSON file"):
    """The JSON document in ``path``; a missing or unreadable file is refused, naming it."""
    path = Path(path)
    if not path.is_file():
        raise MissingInputError(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(path, f"not a readable {what} ({exc})") from None


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Write a text file atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def write_json(path: str | os.PathLike, obj) -> Path:
    """Write JSON atomically (indented, keys in insertion order, NumPy scalars converted)."""
    return write_text(path, json.dumps(obj, indent=2, default=_json_default) + "\n")


def _json_default(obj):
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")
