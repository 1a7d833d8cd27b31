"""Atomic writes: a result appears under its final name complete, or not at all."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

__all__ = ["atomic_path", "atomic_files", "write_json", "write_text", "suffix_of"]

_DOUBLE_SUFFIXES = (".nii.gz", ".tar.gz", ".vtk.gz")


def _file_mode() -> int:
    """Permissions a plain ``open()`` would give a new file (mkstemp gives 0600)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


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
