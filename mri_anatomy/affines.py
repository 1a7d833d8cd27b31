"""Small, exact helpers for 4x4 voxel-to-world affines.

World coordinates are RAS millimetres throughout the package (``+x`` towards the subject's right,
``+y`` anterior, ``+z`` superior), as in nibabel. ITK and DICOM use LPS; :data:`LPS_TO_RAS` converts.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "LPS_TO_RAS",
    "apply_affine",
    "axcodes",
    "check_affine",
    "coarse_step_mm",
    "fit_affine",
    "fit_similarity",
    "is_oblique",
    "voxel_sizes",
]

#: Converts LPS (ITK, DICOM) world coordinates to RAS and back: it is its own inverse.
LPS_TO_RAS: NDArray[np.float64] = np.diag([-1.0, -1.0, 1.0, 1.0])
LPS_TO_RAS.setflags(write=False)


def check_affine(affine: ArrayLike, *, name: str = "affine") -> NDArray[np.float64]:
    """Return ``affine`` as a float64 4x4 array, or raise ``ValueError`` saying what is wrong.

    An affine is accepted when it is 4x4, finite, has last row ``[0, 0, 0, 1]`` and a 3x3 part that
    is not singular (relative to its column lengths).
    """
    try:
        a = np.array(affine, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} is not a numeric 4x4 matrix ({exc})") from None
    if a.shape != (4, 4):
        raise ValueError(f"{name} must be 4x4, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} holds NaN or infinite values:\n{a}")
    if not np.array_equal(a[3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError(f"{name} last row must be [0, 0, 0, 1], got {a[3].tolist()}")
    lengths = np.linalg.norm(a[:3, :3], axis=0)
    if np.any(lengths == 0) or abs(np.linalg.det(a[:3, :3])) <= 1e-9 * np.prod(lengths):
        raise ValueError(
            f"{name} is singular (a voxel axis has zero length or the axes are coplanar):\n{a}"
        )
    return a


def voxel_sizes(affine: ArrayLike) -> NDArray[np.float64]:
    """Voxel edge lengths in mm: the norms of the affine's first three columns (nibabel's rule)."""
    a = np.asarray(affine, dtype=np.float64)
    return np.linalg.norm(a[:3, :3], axis=0)


def apply_affine(affine: ArrayLike, points: ArrayLike) -> NDArray[np.float64]:
    """Map points of shape ``(..., 3)`` through a 4x4 affine."""
    a = np.asarray(affine, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    if p.shape[-1] != 3:
        raise ValueError(f"points must have shape (..., 3), got {p.shape}")
    return p @ a[:3, :3].T + a[:3, 3]


def axcodes(affine: ArrayLike) -> tuple[str, str, str]:
    """Nearest anatomical direction of each voxel axis, e.g. ``('L', 'P', 'S')``."""
    import nibabel.orientations as nio

    return tuple(nio.aff2axcodes(np.asarray(affine, dtype=np.float64)))


def is_oblique(affine: ArrayLike, *, atol_deg: float = 0.5) -> bool:
    """True when a voxel axis is more than ``atol_deg`` degrees away from every world axis."""
    a = np.asarray(affine, dtype=np.float64)[:3, :3]
    cosines = np.abs(a / np.linalg.norm(a, axis=0)).max(axis=0)
    return bool(np.any(cosines < np.cos(np.deg2rad(atol_deg))))


def coarse_step_mm(spacing: ArrayLike, *, finest_mm: float) -> float:
    """A step for work on a scan of voxel ``spacing`` (mm) that needs no detail finer than its
    voxels: the finest voxel size, but no finer than ``finest_mm`` (the interpolation grid of
    a transfer, the control spacing of a registration: a coarse scan gains nothing from a
    finer step, and the cost grows as its cube)."""
    return float(max(float(finest_mm), min(float(s) for s in np.asarray(spacing).ravel())))


def fit_similarity(x: ArrayLike, y: ArrayLike, weights: ArrayLike | None = None, *,
                   scale: bool = True) -> NDArray[np.float64]:
    """The (weighted) least-squares similarity taking points ``x`` (N, 3) onto ``y`` (N, 3):
    a rotation, one scale (1 with ``scale=False``) and a translation, as a 4x4 matrix
    (Umeyama 1991; a reflection is never returned)."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    w = np.ones(len(x)) if weights is None else np.asarray(weights, np.float64)
    ws = w.sum()
    mx, my = (w @ x) / ws, (w @ y) / ws
    xc, yc = x - mx, y - my
    cov = (yc * w[:, None]).T @ xc / ws
    u, s, vt = np.linalg.svd(cov)
    d = np.ones(3)
    d[2] = np.sign(np.linalg.det(u @ vt)) or 1.0
    r = u @ np.diag(d) @ vt
    var = (w @ (xc ** 2).sum(1)) / ws
    c = (s * d).sum() / var if scale else 1.0
    m = np.eye(4)
    m[:3, :3] = c * r
    m[:3, 3] = my - c * r @ mx
    return m


def fit_affine(x: ArrayLike, y: ArrayLike) -> NDArray[np.float64]:
    """The least-squares affine taking points ``x`` (N, d) onto ``y`` (N, d), as a
    (d+1, d+1) matrix."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    d = x.shape[1]
    xh = np.column_stack([x, np.ones(len(x))])
    sol, *_ = np.linalg.lstsq(xh, y, rcond=None)
    m = np.eye(d + 1)
    m[:d, :] = sol.T
    return m
