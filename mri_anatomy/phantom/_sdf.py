"""Signed distance primitives for the phantom, vectorised over points of shape (N, 3).

Every function returns a value that is negative inside, positive outside and close to the
Euclidean distance to the surface near the surface (exactly so for spheres, capsules and planes).
The phantom only relies on the zero level set being smooth and on the values being distance-like
within a few millimetres of it: its fat layer and skin are measured with true distances
(:mod:`._body`), not with these.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

Array = NDArray[np.float64]


def rotation(rx_deg: float = 0.0, ry_deg: float = 0.0, rz_deg: float = 0.0) -> Array:
    """Rotation matrix ``Rz @ Ry @ Rx`` (degrees, about the RAS axes)."""
    ax, ay, az = np.deg2rad([rx_deg, ry_deg, rz_deg])
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    rz = np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1]])
    return rz @ ry @ rx


def ellipsoid(p: Array, center: ArrayLike, radii: ArrayLike, rot: Array | None = None) -> Array:
    """Ellipsoid (Quilez's bound ``k0 (k0 - 1) / k1``, exact on the axes)."""
    q = p - np.asarray(center, dtype=float)
    if rot is not None:
        q = q @ rot  # into the ellipsoid's own axes: q_local = R^T q
    r = np.asarray(radii, dtype=float)
    k0 = np.linalg.norm(q / r, axis=-1)
    k1 = np.linalg.norm(q / (r * r), axis=-1)
    return np.where(k1 > 0, k0 * (k0 - 1.0) / np.maximum(k1, 1e-12), -r.min())


def sphere(p: Array, center: ArrayLike, radius: float) -> Array:
    return np.linalg.norm(p - np.asarray(center, dtype=float), axis=-1) - radius


def capsule(p: Array, a: ArrayLike, b: ArrayLike, ra: float, rb: float | None = None) -> Array:
    """Segment ``a``-``b`` swept by a radius varying linearly from ``ra`` to ``rb``."""
    a = np.asarray(a, dtype=float)
    ab = np.asarray(b, dtype=float) - a
    t = np.clip(((p - a) @ ab) / (ab @ ab), 0.0, 1.0)
    rb = ra if rb is None else rb
    return np.linalg.norm(p - a - t[:, None] * ab, axis=-1) - (ra + (rb - ra) * t)


def plane(p: Array, point: ArrayLike, normal: ArrayLike) -> Array:
    """Half-space: negative on the side opposite to ``normal``."""
    n = np.asarray(normal, dtype=float)
    return (p - np.asarray(point, dtype=float)) @ (n / np.linalg.norm(n))


def elliptic_cylinder(p: Array, center: ArrayLike, half_xy: ArrayLike, half_z: float,
                      rounding: float = 0.0) -> Array:
    """Vertical cylinder of elliptical cross-section, with rounded rims."""
    q = p - np.asarray(center, dtype=float)
    hx, hy = np.asarray(half_xy, dtype=float) - rounding
    k0 = np.hypot(q[:, 0] / hx, q[:, 1] / hy)
    k1 = np.hypot(q[:, 0] / hx ** 2, q[:, 1] / hy ** 2)
    d_xy = np.where(k1 > 0, k0 * (k0 - 1.0) / np.maximum(k1, 1e-12), -min(hx, hy))
    d_z = np.abs(q[:, 2]) - (half_z - rounding)
    outside = np.hypot(np.maximum(d_xy, 0), np.maximum(d_z, 0))
    return outside + np.minimum(np.maximum(d_xy, d_z), 0.0) - rounding


def union(*ds: Array) -> Array:
    return np.minimum.reduce(ds)


def intersect(*ds: Array) -> Array:
    return np.maximum.reduce(ds)


def subtract(d: Array, *cut: Array) -> Array:
    return np.maximum.reduce([d] + [-c for c in cut])


def smooth_union(a: Array, b: Array, k: float) -> Array:
    """Polynomial smooth minimum with blend radius ``k`` mm."""
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b + (a - b) * h - k * h * (1.0 - h)


def smooth_intersect(a: Array, b: Array, k: float) -> Array:
    return -smooth_union(-a, -b, k)


@dataclass(frozen=True, eq=False)
class SphereCloud:
    """A union of many spheres: tubes along curves and thick plates along sampled surfaces.

    Parameters
    ----------
    centers : (M, 3) array
        Sphere centres, sampled densely (spacing below the smallest radius) along the curve or
        surface the structure follows.
    radii : (M,) array
        Radius at each centre (half the tube's or plate's thickness).
    """

    centers: Array
    radii: Array

    def __post_init__(self):
        object.__setattr__(self, "_tree", cKDTree(self.centers))

    @classmethod
    def tube(cls, polyline: ArrayLike, radii: ArrayLike, *, step_mm: float = 1.0) -> "SphereCloud":
        """A tube along a polyline, radius interpolated between its vertices."""
        pts, r = _resample(np.asarray(polyline, float), np.asarray(radii, float), step_mm)
        return cls(pts, r)

    @classmethod
    def join(cls, *clouds: "SphereCloud") -> "SphereCloud":
        return cls(np.vstack([c.centers for c in clouds]), np.concatenate([c.radii for c in clouds]))

    @property
    def bounds(self) -> tuple[Array, Array]:
        pad = self.radii.max()
        return self.centers.min(0) - pad, self.centers.max(0) + pad

    @cached_property
    def _uniform(self) -> bool:
        return bool(np.ptp(self.radii) < 1e-9)

    def __call__(self, p: Array) -> Array:
        """Signed distance to the union of the spheres, clipped at ``REACH`` mm outside.

        With equal radii the nearest centre decides; with varying radii the best of the six
        nearest centres does (exact for neighbouring radii that vary slowly).
        """
        r_max = float(self.radii.max())
        k = 1 if self._uniform else min(6, len(self.radii))
        dist, idx = self._tree.query(p, k=k, distance_upper_bound=r_max + REACH)
        if k == 1:
            return np.minimum(dist - r_max, REACH)
        valid = np.isfinite(dist)
        r = self.radii[np.where(valid, idx, 0)]
        return np.minimum(np.where(valid, dist - r, REACH).min(axis=1), REACH)


#: how far outside a sphere cloud its distance is known (mm); beyond, it reads REACH
REACH = 5.0


def _resample(poly: Array, radii: Array, step: float) -> tuple[Array, Array]:
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(int(np.ceil(s[-1] / step)) + 1, 2)
    t = np.linspace(0.0, s[-1], n)
    pts = np.column_stack([np.interp(t, s, poly[:, c]) for c in range(3)])
    return pts, np.interp(t, s, radii)


def smooth_polyline(points: ArrayLike, n: int = 64) -> Array:
    """A smooth curve through control points (Catmull-Rom), ``n`` samples."""
    from scipy.interpolate import CubicSpline

    pts = np.asarray(points, dtype=float)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    spline = CubicSpline(s, pts, bc_type="natural")
    return spline(np.linspace(0.0, s[-1], n))


def surface_cloud(surface_fn, s_range, t_range, thickness_fn, *, step_mm: float = 1.5
                  ) -> SphereCloud:
    """A thick plate: spheres on a parametric surface ``surface_fn(s, t) -> (..., 3)``.

    Sampling is uniform in (s, t) and dense enough that neighbouring centres are closer than
    ``step_mm``; ``thickness_fn(s, t)`` gives the plate's half-thickness (mm).
    """
    s_probe, t_probe = np.meshgrid(np.linspace(*s_range, 24), np.linspace(*t_range, 24),
                                   indexing="ij")
    probe = surface_fn(s_probe, t_probe)
    len_s = np.linalg.norm(np.diff(probe, axis=0), axis=-1).sum(axis=0).max()
    len_t = np.linalg.norm(np.diff(probe, axis=1), axis=-1).sum(axis=1).max()
    ns, nt = max(int(len_s / step_mm) + 2, 2), max(int(len_t / step_mm) + 2, 2)
    s, t = np.meshgrid(np.linspace(*s_range, ns), np.linspace(*t_range, nt), indexing="ij")
    pts = surface_fn(s, t).reshape(-1, 3)
    return SphereCloud(pts, np.broadcast_to(thickness_fn(s, t), s.shape).reshape(-1).astype(float))
