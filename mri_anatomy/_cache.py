"""A disk cache for arrays this package computes deterministically from its own code alone (the
built-in phantom reference's skin and meshes: 5-60 s to build, the same in every process).

An entry is keyed by what it was made from and by this package's code: the SHA-256 of every
module's source, with the versions of the libraries that compute it. A change to any of them
makes new keys, so an entry is never stale; old ones are only disk space
(``rm -r ~/.cache/mri_anatomy``). Entries are ``.npz`` files of plain arrays (no pickles), each
written to a temporary file and renamed, so that a reader (another process, a parallel test
worker) sees a whole entry or none. A cache that cannot be read or written is skipped: the
result is computed as if there were none.

The folder is ``$MRI_ANATOMY_CACHE``, else ``$XDG_CACHE_HOME/mri_anatomy``, else
``~/.cache/mri_anatomy``; ``MRI_ANATOMY_CACHE=off`` turns the cache off.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
import zipfile
from functools import lru_cache
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import numpy as np

__all__ = ["cache_dir", "load_arrays", "store_arrays"]

CACHE_ENV = "MRI_ANATOMY_CACHE"
_OFF = {"0", "off", "no", "none", "false"}
#: this package (its version: its source may not be files to read) and the libraries whose
#: results an entry holds (marching cubes, the linear algebra)
_LIBRARIES = ("mri_anatomy", "numpy", "scipy", "scikit-image")


def cache_dir() -> Path | None:
    """The cache folder, or None when ``MRI_ANATOMY_CACHE`` turns the cache off."""
    value = os.environ.get(CACHE_ENV, "").strip()
    if value.lower() in _OFF:
        return None
    return Path(value).expanduser() if value else user_cache()


def user_cache() -> Path:
    """The package's folder in the user's cache: ``$XDG_CACHE_HOME/mri_anatomy``, else
    ``~/.cache/mri_anatomy`` (the computed entries here, the fetched sample data in its
    ``data`` folder: :mod:`..datasets`)."""
    base = os.environ.get("XDG_CACHE_HOME", "").strip()
    return (Path(base) if base else Path.home() / ".cache") / "mri_anatomy"


@lru_cache(maxsize=1)
def code_version() -> str:
    """A digest of this package's source and version and of the libraries' versions."""
    root = Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        digest.update(path.relative_to(root).as_posix().encode())
        digest.update(path.read_bytes())
    for name in _LIBRARIES:
        try:
            digest.update(f"{name}=={version(name)}".encode())
        except PackageNotFoundError:
            digest.update(f"{name} absent".encode())
    return digest.hexdigest()


def _path(kind: str, key: str) -> Path | None:
    folder = cache_dir()
    if folder is None:
        return None
    name = hashlib.sha256(f"{code_version()}\n{key}".encode()).hexdigest()[:32]
    return folder / kind / f"{name}.npz"


def load_arrays(kind: str, key: str) -> dict[str, np.ndarray] | None:
    """The arrays stored under ``key`` (any string that names what they were made from), or
    None when there is no whole entry for it."""
    path = _path(kind, key)
    if path is None or not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            return {name: data[name] for name in data.files}
    except (OSError, ValueError, KeyError, zipfile.BadZipFile):
        return None


def store_arrays(kind: str, key: str, arrays: dict[str, np.ndarray]) -> bool:
    """Store ``arrays`` under ``key``; False (and nothing written) when the cache is off or
    its folder cannot be written."""
    path = _path(kind, key)
    if path is None:
        return False
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-", suffix=".npz")
        with os.fdopen(fd, "wb") as handle:
            np.savez(handle, **arrays)
        os.replace(tmp, path)
        return True
    except OSError:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
        return False
