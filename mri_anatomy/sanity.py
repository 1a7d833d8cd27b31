"""Checks that stop nonsense before it is written.

A segmentation finds *something* in any image: in pure noise, in a constant volume, in a Dixon pair
given the wrong way round. These checks look at what the image and its segmentation say of
themselves and either refuse (:class:`~mri_anatomy.errors.InputError`, naming the file, when the
input cannot be a body scan of that kind) or return notes (for the record and stderr, when a result
is possible but implausible for a human body).
"""

from __future__ import annotations

import os

import numpy as np
from scipy import ndimage

from .errors import InputError
from .volume import Volume

__all__ = ["DIXON_CORE_FAT_FRACTION", "MIN_BODY_MM", "MIN_NEIGHBOUR_CORRELATION", "NO_BODY",
           "PLAUSIBLE_MEDIAN_MM", "check_body", "check_dixon_order", "check_signal",
           "fat_notes"]

#: neighbouring voxels of any scan of a body are alike; of white noise they are not (the lag-one
#: correlation along the axes, the largest of the three)
MIN_NEIGHBOUR_CORRELATION = 0.3
#: what an image without a body is told
NO_BODY = ("no body found: nothing in the image stands out of the background as a body does (is "
           "it the right contrast?)")
#: a body is at least this wide (mm) across two of its axes
MIN_BODY_MM = 30.0
#: the deepest share of the body that is muscle, organs and bone in every human trunk or limb
CORE_SHARE = 0.3
#: the median fat fraction of that core above which a Dixon pair is taken as swapped
DIXON_CORE_FAT_FRACTION = 0.5
#: subcutaneous fat thicker than this at the median over the skin is not a human body's (mm)
PLAUSIBLE_MEDIAN_MM = 60.0
#: a share of skin voxels with fat under them below which the fat was probably not found
MIN_SHARE_WITH_FAT = 0.05

_SAMPLE = 2_000_000   # voxels the checks look at, at most


def _strided(data: np.ndarray, target: int = _SAMPLE) -> tuple[np.ndarray, tuple[int, ...]]:
    """A view of ``data`` taking every n-th voxel along each axis, of about ``target`` voxels."""
    step = max(1, int(np.ceil((data.size / target) ** (1 / 3))))
    steps = tuple(step if n > 2 * step else 1 for n in data.shape[:3])
    return data[tuple(slice(None, None, s) for s in steps)], steps


def _neighbour_correlation(data: np.ndarray) -> float:
    """The largest lag-one correlation of ``data`` along its axes (0 for no axis of two)."""
    best = 0.0
    for axis in range(data.ndim):
        if data.shape[axis] < 2:
            continue
        a = np.moveaxis(data, axis, 0)
        x, y = a[:-1].ravel(), a[1:].ravel()
        sx, sy = x.std(), y.std()
        if sx > 0 and sy > 0:
            best = max(best, float(np.mean((x - x.mean()) * (y - y.mean())) / (sx * sy)))
    return best


def check_signal(image: Volume, source: str | os.PathLike) -> dict:
    """Refuse an image that holds no body to segment: constant, a handful of values (a label
    map or a mask), or noise (neighbouring voxels uncorrelated). Returns the evidence."""
    data = np.asarray(image.data)
    data = data[..., 0] if data.ndim > 3 else data
    sample = np.asarray(_strided(data, _SAMPLE // 4)[0], np.float64)
    lo, hi = float(sample.min()), float(sample.max())
    if lo == hi and float(np.min(data)) == float(np.max(data)):
        raise InputError(source, f"every voxel reads {lo:g}: a constant image holds no body to "
                                 f"segment")
    values = np.unique(sample)
    if values.size <= 4 and np.unique(data).size <= 4:
        shown = ", ".join(f"{v:g}" for v in np.unique(data))
        raise InputError(source, f"holds only the values {shown}: it is a label map or a mask, "
                                 f"not a scan")
    r = _neighbour_correlation(sample)
    if r < MIN_NEIGHBOUR_CORRELATION:
        raise InputError(source, f"looks like noise, not a scan: neighbouring voxels are "
                                 f"uncorrelated (r = {r:.2f}; any scan of a body reads above "
                                 f"{MIN_NEIGHBOUR_CORRELATION})")
    return {"neighbour_correlation": round(r, 3)}


def check_body(body: np.ndarray, affine, source: str | os.PathLike) -> dict:
    """Refuse a segmentation that found no body, or one smaller than a human body can be
    (under :data:`MIN_BODY_MM` across two axes). Returns its extent (mm)."""
    if not body.any():
        raise InputError(source, NO_BODY)
    ijk = [np.flatnonzero(body.any(axis=tuple(a for a in range(3) if a != k))) for k in range(3)]
    spacing = np.sqrt((np.asarray(affine, float)[:3, :3] ** 2).sum(axis=0))
    extent = [float((idx[-1] - idx[0] + 1) * s) for idx, s in zip(ijk, spacing)]
    if sorted(extent)[1] < MIN_BODY_MM:
        size = " x ".join(f"{e:.0f}" for e in extent)
        raise InputError(source, f"the body found is only {size} mm: too small for a human "
                                 f"body (are its voxel sizes right?)")
    return {"extent_mm": [round(e, 1) for e in extent]}


def check_dixon_order(fat: Volume, water: Volume, body: np.ndarray,
                      source: str | os.PathLike) -> dict:
    """Refuse a Dixon pair given the wrong way round. The deepest :data:`CORE_SHARE` of any
    trunk or limb is muscle, organs and bone, water-dominant: its median fat fraction is low
    (0.1-0.3); the same pair swapped reads one minus that. Returns the evidence."""
    f, steps = _strided(np.asarray(fat.data), _SAMPLE)
    w, _ = _strided(np.asarray(water.data), _SAMPLE)
    inside, _ = _strided(body, _SAMPLE)
    spacing = np.asarray(fat.spacing, float) * np.asarray(steps)
    depth = ndimage.distance_transform_edt(np.pad(inside, 1), sampling=spacing)[1:-1, 1:-1, 1:-1]
    d = depth[inside]
    if d.size < 100:
        return {}
    core = inside & (depth >= np.quantile(d, 1 - CORE_SHARE))
    total = np.abs(f[core].astype(np.float64)) + np.abs(w[core].astype(np.float64))
    fraction = float(np.median(np.abs(f[core]) / np.maximum(total, 1e-12)))
    if fraction > DIXON_CORE_FAT_FRACTION:
        raise InputError(source, f"the fat image reads brighter than the water image deep in "
                                 f"the body (median fat fraction {fraction:.2f} there, where "
                                 f"muscle and organs read about 0.1): fat and water look "
                                 f"swapped; give the fat image as the scan and the water image "
                                 f"as --water")
    return {"core_fat_fraction": round(fraction, 3)}


def fat_notes(summary: dict) -> list[str]:
    """Notes on a fat map that is possible but implausible for a human body (for the record
    and stderr)."""
    notes = []
    n_skin, n_fat = summary.get("skin_voxels", 0), summary.get("skin_voxels_with_fat", 0)
    median = summary.get("overall", {}).get("median_mm")
    if n_skin and n_fat < MIN_SHARE_WITH_FAT * n_skin:
        notes.append(f"only {n_fat} of {n_skin} skin voxels ({100 * n_fat / n_skin:.1f}%) have "
                     f"fat under them; every body has some: is the contrast right?")
    if median is not None and median > PLAUSIBLE_MEDIAN_MM:
        notes.append(f"the median fat thickness, {median:.1f} mm, is more than a human body's "
                     f"(at most about {PLAUSIBLE_MEDIAN_MM:.0f} mm): check the contrast, the "
                     f"voxel sizes and, for Dixon, which image is fat")
    return notes
