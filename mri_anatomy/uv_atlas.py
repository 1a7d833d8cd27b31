"""A deterministic (u,v) atlas for a skin that has no texture coordinates of its own.

Layout. The skin is cut into body segments (trunk with neck and head, each leg, each arm; the
caller says which vertex belongs to which). Each segment is one rectangular chart of the
texture, with an axis: the polyline through the centroids of slabs of its vertices (along the
body's superior direction for the trunk, along the principal direction for a limb). Inside a
chart

* ``v`` runs along the axis, 0 at its proximal end (bottom of the trunk, hip, shoulder) to 1 at
  its distal end (top of the head, foot, hand),
* ``u`` is the angle around the axis, measured from the posterior direction through the
  subject's right (0 and 1 both on the posterior line: that is the chart's seam).

Charts (u ranges; each spans v in [0, 1]) sit side by side with gaps of a few texels between
them, wider for the trunk, whose circumference is largest::

    trunk [0.00, 0.46]  leg_right [0.48, 0.64]  leg_left [0.66, 0.82]
    arm_right [0.84, 0.91]  arm_left [0.92, 0.99]

Limits. The atlas is a cylindrical map per segment, so it is many-to-one where the skin folds
back on itself along the axis (top of the head, soles, finger tips, between the thighs at the
crotch); the texel size differs between charts and along ``u`` and ``v``. A fat map is smooth, so
these matter little, but a painted texture would see them. Skins with their own UVs (MakeHuman)
keep them.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["CHARTS", "chart_axis", "segment_atlas"]

#: chart name -> (u0, u1); each chart spans v in [0, 1]
CHARTS = {
    "trunk": (0.00, 0.46),
    "leg_right": (0.48, 0.64),
    "leg_left": (0.66, 0.82),
    "arm_right": (0.84, 0.91),
    "arm_left": (0.92, 0.99),
}


def _closest_on_polyline(points: NDArray, line: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """Distance of each point to a polyline, the arc length (0..1) of its foot, and the unit
    direction of the segment it falls on."""
    seg_a, seg_b = line[:-1], line[1:]
    seg = seg_b - seg_a
    lengths = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(lengths)])
    t = np.einsum("nsc,sc->ns", points[:, None, :] - seg_a[None], seg) / lengths ** 2
    t = np.clip(t, 0.0, 1.0)
    foot = seg_a[None] + t[..., None] * seg[None]
    dist = np.linalg.norm(points[:, None, :] - foot, axis=2)
    best = dist.argmin(axis=1)
    rows = np.arange(len(points))
    arc = (cum[best] + t[rows, best] * lengths[best]) / cum[-1]
    return dist[rows, best], arc, seg[best] / lengths[best, None]


def chart_axis(points: NDArray, direction: NDArray, *, n_slabs: int = 24) -> NDArray:
    """A chart's axis: the polyline through the centroids of ``n_slabs`` slabs of its points
    along ``direction`` (first point at the low end)."""
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    t = points @ d
    edges = np.linspace(t.min(), t.max(), n_slabs + 1)
    slab = np.clip(np.searchsorted(edges, t, side="right") - 1, 0, n_slabs - 1)
    count = np.bincount(slab, minlength=n_slabs)
    sums = np.stack([np.bincount(slab, points[:, c], minlength=n_slabs) for c in range(3)], 1)
    centres = sums[count > 0] / count[count > 0, None]
    if len(centres) < 2:  # a chart of one slab: a short segment along the direction
        centres = np.vstack([centres[0] - d, centres[0] + d])
    # extend to the chart's ends so that every point's foot falls inside the polyline
    first = centres[0] + d * (t.min() - centres[0] @ d)
    last = centres[-1] + d * (t.max() - centres[-1] @ d)
    return np.vstack([first, centres, last])


def segment_atlas(points_ras_mm: NDArray, chart: NDArray, *,
                  anterior: NDArray = (0.0, 1.0, 0.0), right: NDArray = (1.0, 0.0, 0.0),
                  superior: NDArray = (0.0, 0.0, 1.0), n_slabs: int = 24
                  ) -> tuple[NDArray, dict[str, NDArray]]:
    """UVs of skin points from their body segments (see the module's layout).

    Parameters
    ----------
    points_ras_mm : (N, 3)
    chart : (N,) int, index into ``list(CHARTS)`` of each point's segment (the caller decides:
        the phantom from its lean parts, a mesh reference from its nearest bones).
    anterior, right, superior : the reference's own directions (RAS unit vectors).

    Returns
    -------
    uv : (N, 2) float in [0, 1]
    axes : chart name -> the polyline (K, 3) its ``v`` runs along
    """
    pts = np.asarray(points_ras_mm, dtype=float)
    chart = np.asarray(chart, dtype=np.int64)
    if chart.shape != (len(pts),):
        raise ValueError(f"chart must have one entry per point ({len(pts)}), got {chart.shape}")
    if chart.size and (chart.min() < 0 or chart.max() >= len(CHARTS)):
        raise ValueError(f"chart indices must be in 0..{len(CHARTS) - 1}")
    anterior = np.asarray(anterior, float) / np.linalg.norm(anterior)
    right = np.asarray(right, float) / np.linalg.norm(right)
    superior = np.asarray(superior, float) / np.linalg.norm(superior)
    centre = pts.mean(axis=0)
    uv = np.zeros((len(pts), 2))
    axes = {}
    for index, name in enumerate(CHARTS):
        sel = np.flatnonzero(chart == index)
        if len(sel) < 3:
            continue
        p = pts[sel]
        if name == "trunk":
            direction = superior
        else:  # a limb: its principal axis, pointing away from the body's centre
            cov = np.cov((p - p.mean(0)).T)
            direction = np.linalg.eigh(cov)[1][:, -1]
            if (p.mean(0) - centre) @ direction < 0:
                direction = -direction
            # proximal end first: the end nearer the body's centre
            t = (p - centre) @ direction
            if np.abs(t.min()) > np.abs(t.max()):
                direction = -direction
        line = chart_axis(p, direction, n_slabs=n_slabs)
        axes[name] = line
        _, arc, seg_dir = _closest_on_polyline(p, line)
        radial = p - _foot(p, line)
        post = -anterior[None] + (seg_dir @ anterior)[:, None] * seg_dir
        post /= np.maximum(np.linalg.norm(post, axis=1, keepdims=True), 1e-12)
        side = np.cross(seg_dir, post)
        flip = np.sign(side @ right)      # 'side' points to the subject's right on every chart
        flip[flip == 0] = 1.0
        side *= flip[:, None]
        angle = np.arctan2(np.einsum("nc,nc->n", radial, side),
                           np.einsum("nc,nc->n", radial, post))   # 0 posterior, +pi/2 right
        u0, u1 = CHARTS[name]
        uv[sel, 0] = u0 + (u1 - u0) * np.mod(angle, 2 * np.pi) / (2 * np.pi)
        uv[sel, 1] = arc
    return uv, axes


def _foot(points: NDArray, line: NDArray) -> NDArray:
    seg_a, seg = line[:-1], line[1:] - line[:-1]
    t = np.clip(np.einsum("nsc,sc->ns", points[:, None, :] - seg_a[None], seg)
                / (seg ** 2).sum(1), 0.0, 1.0)
    foot = seg_a[None] + t[..., None] * seg[None]
    best = np.linalg.norm(points[:, None, :] - foot, axis=2).argmin(axis=1)
    return foot[np.arange(len(points)), best]
