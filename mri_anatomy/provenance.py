"""How an output was made: parameters, package versions, input checksums, command, time."""

from __future__ import annotations

import datetime as _dt
import hashlib
import os
import platform
import sys
from importlib import metadata
from pathlib import Path

from .config import to_plain

__all__ = ["PACKAGES", "checksum", "provenance"]

PACKAGES = ("mri_anatomy", "numpy", "scipy", "nibabel", "SimpleITK", "scikit-image", "trimesh",
            "pyvista", "vtk", "matplotlib", "PyYAML")


def checksum(path: str | os.PathLike) -> str:
    """SHA-256 of a file, or of a folder's files (names and contents, in sorted order)."""
    path = Path(path)
    h = hashlib.sha256()
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    for f in files:
        if path.is_dir():
            h.update(str(f.relative_to(path)).encode())
        with open(f, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


def _versions() -> dict[str, str | None]:
    out = {}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def provenance(*, parameters=None, inputs=(), command: list[str] | None = None,
               step: str | None = None) -> dict:
    """A record of how a result was made, for a ``provenance`` entry in its JSON.

    Parameters
    ----------
    parameters : dataclass or mapping, optional
        Everything that decides the result (frozen parameter dataclasses are expanded).
    inputs : iterable of paths
        Input files or folders; each is recorded with its size and SHA-256.
    command : list of str, optional
        The command line (default: ``sys.argv``).
    step : str, optional
        The stage or command that produced the output.
    """
    records = []
    for p in inputs:
        p = Path(p)
        records.append({"path": str(p), "sha256": checksum(p),
                        "bytes": p.stat().st_size if p.is_file() else
                        sum(f.stat().st_size for f in p.rglob("*") if f.is_file())})
    return {
        "step": step,
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "command": list(sys.argv if command is None else command),
        "parameters": to_plain(parameters),
        "inputs": records,
        "versions": _versions(),
        "python": sys.version.split()[0],
        "platform": platform.platform(),
    }
