"""Fat maps on disk: ``.npz`` with the texture (mm), the coverage, the UV convention, the
reference's name and the provenance (JSON)."""

from __future__ import annotations

import json
import os
import zipfile
from pathlib import Path

import numpy as np

from ..config import to_plain
from ..errors import InputError, MissingInputError
from ..fatmap import FORMAT, UV_CONVENTION, FatMap
from ._atomic import atomic_path

__all__ = ["load_fatmap", "save_fatmap"]


def save_fatmap(fatmap: FatMap, path: str | os.PathLike) -> Path:
    """Write ``fatmap`` as ``.npz`` (atomically): texture (mm), coverage, UV convention,
    reference, provenance (JSON), and the skin texture (mm) where it has one."""
    path = Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"{path}: a fat map is saved as .npz")
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            skin = {} if fatmap.skin_mm is None else {"skin_mm": fatmap.skin_mm}
            np.savez_compressed(fh, texture_mm=fatmap.texture_mm, coverage=fatmap.coverage,
                                format=FORMAT, uv_convention=fatmap.uv_convention,
                                reference=fatmap.reference,
                                provenance=json.dumps(to_plain(fatmap.provenance)), **skin)
    return path


def load_fatmap(path: str | os.PathLike) -> FatMap:
    """Read a fat map written by :func:`save_fatmap`; a file of another format or of another
    (u,v) convention is refused, naming it."""
    path = Path(path)
    if not path.exists():
        raise MissingInputError(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z.get("format", "")) != FORMAT:
                raise InputError(path, f"not an mri_anatomy fat map (format "
                                       f"{str(z.get('format', 'missing'))!r})")
            convention = str(z["uv_convention"])
            if convention != UV_CONVENTION:
                raise InputError(path, f"its (u,v) convention is {convention!r}, not this "
                                       f"toolkit's ({UV_CONVENTION!r}): its texels would be "
                                       f"read at the wrong places")
            return FatMap(z["texture_mm"], z["coverage"], reference=str(z["reference"]),
                          uv_convention=convention,
                          provenance=json.loads(str(z["provenance"])),
                          skin_mm=z["skin_mm"] if "skin_mm" in z.files else None)
    except (zipfile.BadZipFile, OSError, ValueError, KeyError) as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(path, f"cannot read this fat map ({type(exc).__name__}: {exc})") \
            from None
