"""Volumes to and from SimpleITK images: ITK's LPS world turned into RAS here, and nowhere else.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from .affines import LPS_TO_RAS, voxel_sizes
from .volume import Volume

__all__ = ["execute_registration", "sitk_module", "sitk_to_array", "volume_to_sitk"]

_ONE_THREAD = threading.Lock()


def sitk_module():
    """SimpleITK, imported on first use (a heavy import)."""
    try:
        import SimpleITK as sitk
    except ImportError as exc:  # pragma: no cover - a hard dependency
        raise ImportError("reading this format needs SimpleITK: pip install SimpleITK") from exc
    return sitk


def execute_registration(reg, fixed, moving):
    """``reg.Execute(fixed, moving)`` (a SimpleITK ``ImageRegistrationMethod``) on one thread,
    so that the same input registers the same way every time.

    On several threads ITK sums the metric's samples in an order that changes from run to
    run: two runs of the CT torso's chain placed the reference 4e-5 apart (its affine), which
    the skin's registration carried to vertices 0.3 mm apart on average, and the transfer's
    Dice to 0.501 and 0.510. The registration method's own thread count does not reach its
    metric; ITK's global default does, so it is set to one for the call and restored after
    (under a lock: two such calls at once would restore each other's)."""
    sitk = sitk_module()
    with _ONE_THREAD:
        before = sitk.ProcessObject.GetGlobalDefaultNumberOfThreads()
        sitk.ProcessObject.SetGlobalDefaultNumberOfThreads(1)
        try:
            reg.SetNumberOfThreads(1)
            return reg.Execute(fixed, moving)
        finally:
            sitk.ProcessObject.SetGlobalDefaultNumberOfThreads(before)


def sitk_to_array(img) -> tuple[NDArray, NDArray, bool]:
    """SimpleITK image to an ``(i, j, k[, c])`` array, a RAS affine, and whether it is a vector
    image."""
    sitk = sitk_module()
    dim = img.GetDimension()
    arr = sitk.GetArrayFromImage(img)  # (k, j, i[, c]) for 3-D
    n_comp = img.GetNumberOfComponentsPerPixel()
    spatial = arr.ndim - (1 if n_comp > 1 else 0)
    order = tuple(range(spatial))[::-1] + ((spatial,) if n_comp > 1 else ())
    arr = np.ascontiguousarray(np.transpose(arr, order))
    if dim != 3:
        return arr, np.eye(4), False
    direction = np.asarray(img.GetDirection(), dtype=np.float64).reshape(3, 3)
    lps = np.eye(4)
    lps[:3, :3] = direction * np.asarray(img.GetSpacing(), dtype=np.float64)
    lps[:3, 3] = img.GetOrigin()
    return arr, LPS_TO_RAS @ lps, n_comp > 1


def volume_to_sitk(vol: Volume, path: str | os.PathLike = "volume"):
    """``vol`` as a SimpleITK image (LPS, as ITK has it); refused, naming ``path``, when its
    affine has shear, which ITK cannot store."""
    sitk = sitk_module()
    path = Path(path)
    lps = LPS_TO_RAS @ vol.affine
    spacing = voxel_sizes(lps)
    direction = lps[:3, :3] / spacing
    if not np.allclose(direction.T @ direction, np.eye(3), atol=1e-5):
        what = "".join(path.suffixes) or "ITK"
        raise ValueError(f"{path}: the affine has shear, which {what} cannot store; save as "
                         f"NIfTI instead")
    data = vol.data
    if data.dtype == np.bool_:
        data = data.astype(np.uint8)
    order = (2, 1, 0, 3) if vol.n_components > 1 else (2, 1, 0)
    img = sitk.GetImageFromArray(np.ascontiguousarray(np.transpose(data, order)),
                                 isVector=vol.n_components > 1)
    img.SetSpacing(spacing.tolist())
    img.SetDirection(direction.ravel().tolist())
    img.SetOrigin(lps[:3, 3].tolist())
    return img
