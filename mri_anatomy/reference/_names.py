"""What structure names say: side, mirror partner, axial bones; the sagittal plane from the
pairs; the (u,v) atlas charts of a skin from its nearest bones."""

from __future__ import annotations

import re
from collections.abc import Iterable

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from ..anatomy import Plane, Structure
from ..surface import Surface
from ..uv_atlas import CHARTS, segment_atlas

__all__ = ["is_axial", "limb_charts", "mirror_name", "sagittal_plane_from_pairs", "side_of",
           "with_atlas"]

_SIDE_PATTERNS = (
    ("left", re.compile(r"(^|[_\s-])left([_\s-]|$)|[_\s-]l$", re.I)),
    ("right", re.compile(r"(^|[_\s-])right([_\s-]|$)|[_\s-]r$", re.I)),
)
_AXIAL = re.compile(r"vert|spine|sacrum|coccyx|sternum|skull|mandible|cervical|thoracic|lumbar|"
                    r"^s1$|^c\d|^t\d+$|^l\d$", re.I)


def side_of(name: str) -> str:
    """``left``, ``right`` or ``midline`` from a structure name's suffix or prefix."""
    stem = name.strip()
    for side, pattern in _SIDE_PATTERNS:
        if pattern.search(stem):
            return side
    return "midline"


def mirror_name(name: str, names: Iterable[str]) -> str | None:
    """The partner of a left/right structure among ``names`` (``femur_left`` <->
    ``femur_right``, ``bone_femur_L`` <-> ``bone_femur_R``), or None."""
    names = set(names)
    swaps = [(r"_left$", "_right"), (r"_right$", "_left"), (r"_L$", "_R"), (r"_R$", "_L"),
             (r"^left_", "right_"), (r"^right_", "left_"), (r"_l$", "_r"), (r"_r$", "_l"),
             (r"_left_", "_right_"), (r"_right_", "_left_")]
    for pattern, repl in swaps:
        if re.search(pattern, name):
            other = re.sub(pattern, repl, name)
            if other in names and other != name:
                return other
    return None


def is_axial(name: str, tissue_class: str, side: str) -> bool:
    """The trunk's midline bones: vertebrae, sacrum, coccyx, sternum, skull, mandible."""
    return tissue_class == "bone" and side == "midline" and bool(_AXIAL.search(name))


def sagittal_plane_from_pairs(structures: Iterable[Structure], *,
                              fallback: Plane | None = None) -> Plane:
    """The midsagittal plane that best maps each left structure onto its right partner:
    normal along the mean left-to-right offset of the pairs' centroids, through the mean of
    their midpoints (and of the midline structures' centroids, when there are no pairs)."""
    structures = list(structures)
    by_name = {s.name: s for s in structures}
    offsets, mids = [], []
    for s in structures:
        if s.side == "left" and s.mirror in by_name:
            cl = s.mesh.points_ras_mm.mean(0)
            cr = by_name[s.mirror].mesh.points_ras_mm.mean(0)
            offsets.append(cr - cl)
            mids.append(0.5 * (cl + cr))
    if offsets:
        normal = np.mean([o / np.linalg.norm(o) for o in offsets], axis=0)
        return Plane(np.mean(mids, axis=0), normal)
    if fallback is not None:
        return fallback
    mid = [s.mesh.points_ras_mm.mean(0) for s in structures if s.side == "midline"]
    if mid:
        return Plane(np.mean(mid, axis=0), [1.0, 0.0, 0.0])
    raise ValueError("no paired or midline structures to place a sagittal plane")


def limb_charts(skin: Surface, structures: list[Structure], plane: Plane) -> NDArray:
    """Each skin vertex's atlas chart: that of its nearest bone (arm bones -> arm charts, leg
    bones -> leg charts, every other bone -> trunk); trunk everywhere without limb bones."""
    arm = re.compile(r"humer|radius|ulna|hand|carp|metacarp|phalan.*hand|finger", re.I)
    leg = re.compile(r"femur|tibia|fibula|patella|foot|tars|calcane|toe", re.I)
    chart_index = {n: i for i, n in enumerate(CHARTS)}
    pts, codes = [], []
    for s in structures:
        if s.tissue_class != "bone":
            continue
        kind = "arm" if arm.search(s.name) else "leg" if leg.search(s.name) else "trunk"
        if kind == "trunk":
            code = np.full(s.mesh.n_points, chart_index["trunk"])
        else:
            # side from the plane (robust to names): the subject's right is the plane's -normal
            # or +normal depending on how the plane was built, so use RAS x through the plane
            right = plane.signed_distance(s.mesh.points_ras_mm) * np.sign(plane.normal[0] or 1)
            code = np.where(right > 0, chart_index[f"{kind}_right"], chart_index[f"{kind}_left"])
        pts.append(s.mesh.points_ras_mm)
        codes.append(code)
    if not pts:
        return np.zeros(skin.n_points, np.int64)
    _, nearest = cKDTree(np.vstack(pts)).query(skin.points_ras_mm, workers=-1)
    return np.concatenate(codes)[nearest]


def with_atlas(skin: Surface, chart: NDArray, plane: Plane) -> Surface:
    right = plane.normal * np.sign(plane.normal[0] or 1.0)
    uv, _ = segment_atlas(skin.points_ras_mm, chart, right=right)
    return skin.with_point_data(uv=uv, atlas_chart=chart.astype(np.int32))


