"""Constraints from a segmentation: reference structures fitted onto the subject's own labels and
held by the transfer (the remedy the paper's section 9 names: "sparser but more accurate
segmentation methods may provide useful constraints to insert in our interpolation").

A user who holds labels for some structures (TotalSegmentator's output, a few manual outlines)
names them with a map in the format of ``validate --map`` (reference structure -> label ids or
names). For each such structure:

1. its label's surface is taken from the label map (:func:`constraint_targets`; open where the
   field of view cuts the label: the cut faces are no surface);
2. the reference structure, placed where the transfer's first field (or its bone fit) puts it,
   is fitted onto that surface (:func:`fit_constraint`): a similarity by iterated closest points
   in both directions (mesh to label where the mesh lies inside the field of view, label to
   mesh everywhere), then a smooth non-rigid deformation, the closest-point forces averaged over
   the mesh with a stiffness that decreases;
3. the transfer holds it as a boundary of its final harmonic interpolation, as it holds the
   registered bones (a constrained bone's fit replaces its affine), so the rest of the anatomy is
   transferred around it (:func:`mri_anatomy.transfer.transfer`, ``constraints=``).

Recorded per constraint (:class:`ConstraintFit`): the fit's residual (mean distance from the
fitted mesh's vertices inside the field of view to the label's surface, and back), the share of
the structure the scan covers, and the fit's scale. After the transfer, :func:`overlap_report`
gives the share of every other transferred structure's volume that lies inside each constrained
label.
"""

from __future__ import annotations

import hashlib
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from ._cache import load_arrays, store_arrays
from ._parallel import thread_imap
from .affines import fit_similarity
from .errors import InputError
from .mesh_ops import (closest_points, is_closed, kd_workers, mask_surface, vertex_components,
                       voxelize, voxelize_at)
from .surface import Surface
from .volume import LabelVolume, mask_box

__all__ = ["FOUND", "ConstraintFit", "ConstraintParams", "ConstraintTarget", "bone_targets",
           "constraint_targets", "ct_bone_mask", "displacement_inside", "fit_constraint",
           "keep_out", "overlap_report"]

#: ``found: auto`` per contrast: the constraints a scan of that contrast gives by itself
FOUND = {"ct": "bone"}


@dataclass(frozen=True)
class ConstraintParams:
    """Parameters of :func:`fit_constraint` (the ``constrain`` section of a config).

    Parameters
    ----------
    rigid_iterations : int
        Rounds of the similarity's iterated closest points.
    nonrigid : bool
        Follow the similarity with the non-rigid fit (else the structure keeps its shape).
    nonrigid_iterations : int
        Rounds of the non-rigid fit.
    stiffness : (int, int)
        Passes of averaging over the mesh applied to the closest-point forces, at the first
        and at the last round of the non-rigid fit (fewer passes: a more local fit).
    sample_mm : float
        Spacing of the label surface's points.
    max_distance_mm : float
        Pairs of points farther apart than this are not matched (neither in the similarity
        nor in the non-rigid fit).
    min_voxels : int
        A label with fewer voxels on the grid is refused (it tells nothing of a shape).
    keep_out : bool
        After the transfer, the vertices of other structures (not bones) that lie inside a
        constrained label are moved out of it, half a voxel beyond its surface
        (:func:`keep_out`): the harmonic field keeps structures apart only to within its
        grid's voxels.
    found : {"auto", "none", "bone"}
        Constraints the scan gives by itself: ``bone``, on a CT, every bone fitted onto the
        scan's own bone (:func:`ct_bone_mask`, :func:`bone_targets`) unless a label holds it
        already; ``none``; ``auto``: per contrast, where it measured better (:data:`FOUND`).
    bone_hu : float
        CT bone: voxels above this (HU), closed and filled (the marrow), are bone.
    bone_reach_mm : float
        CT bone: a bone's share of the scan's bone is what lies within this of where the
        transfer put it (and nearer to it than to any other bone).
    replace : bool
        On a scan placed from its content (:mod:`.placement`): when the constrained
        structures' fits moved them along the body by at least ``replace_min_mm`` on average
        from where the transfer put them, the placement is moved by as much and the
        registration and the transfer are made again (:func:`mri_anatomy.pipeline.run`).
        Off by default: measured through the whole chain it helped where the placement was
        far off and hurt where it was right (CHAOS with the liver held, kidneys and spleen:
        case_08 0.37 -> 0.44, case_01 0.15 -> 0.18, case_19 0.59 -> 0.30, case_03 0.26 ->
        0.12; the CT torso with its bones held to its own bone, 21 structures: 0.487 ->
        0.484): one organ's fit says more of its own shape than of where the body lies.
    replace_min_mm : float
        The least mean shift along the body that moves the placement.
    scale_range : (float, float)
        A similarity whose scale falls outside is fitted again without a scale (the right
        ribs of the CT torso, seen at their tips, shrank to 0.15 of their size).
    max_residual_mm : float
        A fit whose residual is larger is not held (recorded as refused): the transfer places
        that structure as it would without it.
    """

    rigid_iterations: int = 30
    nonrigid: bool = True
    nonrigid_iterations: int = 40
    stiffness: tuple[int, int] = (60, 2)
    sample_mm: float = 2.0
    max_distance_mm: float = 30.0
    min_voxels: int = 20
    keep_out: bool = True
    found: str = "auto"
    bone_hu: float = 100.0
    bone_reach_mm: float = 10.0
    replace: bool = False
    replace_min_mm: float = 5.0
    scale_range: tuple[float, float] = (0.8, 1.25)
    max_residual_mm: float = 3.0

    def __post_init__(self):
        if self.rigid_iterations < 1 or self.nonrigid_iterations < 1:
            raise ValueError("rigid_iterations and nonrigid_iterations must be at least 1")
        if len(self.stiffness) != 2 or min(self.stiffness) < 0:
            raise ValueError(f"stiffness must be two pass counts >= 0, got {self.stiffness}")
        if not self.sample_mm > 0 or not self.max_distance_mm > 0:
            raise ValueError("sample_mm and max_distance_mm must be positive")
        if self.found not in ("auto", "none", "bone"):
            raise ValueError(f"found must be 'auto', 'none' or 'bone', got {self.found!r}")
        if not 0 < self.scale_range[0] <= 1.0 <= self.scale_range[1]:
            raise ValueError(f"scale_range must hold 1, got {self.scale_range}")
        if not self.bone_reach_mm > 0:
            raise ValueError(f"bone_reach_mm must be positive, got {self.bone_reach_mm}")


@dataclass(frozen=True, eq=False, repr=False)
class ConstraintTarget:
    """One structure's label on the subject: its voxels (``mask`` on the label map's grid,
    ``affine``), its surface (open where the field of view cuts it), which label ids it is,
    and where it comes from (``origin``: ``labels``, a label map given; ``scan bone``, a CT's
    own bone, :func:`bone_targets`)."""

    name: str
    mask: NDArray[np.bool_]
    affine: NDArray[np.float64]
    surface: Surface
    label_ids: tuple[int, ...]
    origin: str = "labels"

    def inside_grid(self, points: NDArray, *, margin_voxels: float = 1.0) -> NDArray[np.bool_]:
        """Which points lie inside the label map's field of view, ``margin_voxels`` in from
        its faces (where the label map can say whether they are in the structure)."""
        inv = np.linalg.inv(self.affine)
        ijk = points @ inv[:3, :3].T + inv[:3, 3]
        return np.all((ijk >= margin_voxels - 0.5)
                      & (ijk <= np.asarray(self.mask.shape) - 0.5 - margin_voxels), axis=1)

    def __repr__(self) -> str:
        return (f"ConstraintTarget({self.name!r}: labels {list(self.label_ids)}, "
                f"{int(self.mask.sum())} voxels)")


def constraint_targets(labels: LabelVolume | str | os.PathLike,
                       name_map: Mapping[str, list] | str | os.PathLike, reference=None, *,
                       params: ConstraintParams | None = None,
                       source: str | os.PathLike | None = None) -> dict[str, ConstraintTarget]:
    """The constraints a label map gives: for each structure of ``name_map`` (structure ->
    label ids or names, or the path of a map file in the format of ``validate --map``) that
    ``reference`` has (all when it is None), its label's voxels and surface. A structure whose
    labels are absent from the map, or hold fewer than ``params.min_voxels``, is left out
    (e.g. a structure outside the field of view); a map none of whose structures the
    reference has, or whose labels are all absent, is refused naming its file (``source``:
    what the labels are called in messages)."""
    from .validate import labels_and_map

    params = params or ConstraintParams()
    source_labels = str(source) if source is not None else \
        str(labels) if isinstance(labels, (str, os.PathLike)) else "labels"
    source_map = str(name_map) if isinstance(name_map, (str, os.PathLike)) else "name map"
    labels, table = labels_and_map(labels, name_map)
    if reference is not None:
        known = set(reference.names)
        unknown = [n for n in table if n not in known]
        table = {n: ids for n, ids in table.items() if n in known}
        if not table:
            raise InputError(source_map, f"none of its structures is in the reference "
                                         f"{reference.name!r} (e.g. {unknown[:3]})")
    out = {}
    for name, ids in table.items():
        mask = np.isin(labels.data, ids)
        if int(mask.sum()) < params.min_voxels:
            continue
        try:
            surface = mask_surface(mask, labels.affine, largest=False)
        except ValueError:
            continue
        out[name] = ConstraintTarget(name, mask, np.asarray(labels.affine, float), surface,
                                     tuple(int(i) for i in ids))
    if not out:
        raise InputError(source_labels, f"holds none of the labels {source_map} names for the "
                                        f"constrained structures (at least "
                                        f"{params.min_voxels} voxels each)")
    return out


@dataclass(frozen=True, eq=False, repr=False)
class ConstraintFit:
    """A reference structure fitted onto its label (:func:`fit_constraint`).

    Attributes
    ----------
    name : str
    points : (N, 3) array
        The fitted positions (subject RAS mm) of the reference structure's vertices.
    similarity : (4, 4) array
        The similarity fitted first (reference RAS mm -> subject RAS mm).
    residual_mm : float
        Mean distance, both ways, between the fitted mesh and the label's surface (the mesh's
        vertices inside the label map's field of view to the surface, the surface's points to
        the mesh).
    rigid_residual_mm : float
        The same after the similarity alone.
    coverage : float
        Share of the fitted structure's vertices inside the label map's field of view.
    scale : float
        The similarity's scale.
    label_ids : tuple of int
    seconds : float
    origin : str
        The target's (:class:`ConstraintTarget`).
    shift_mm : (3,) or None
        How far the fit moved the structure's centre from where the transfer alone put it
        (set by :func:`~mri_anatomy.transfer.transfer`).
    """

    name: str
    points: NDArray[np.float64]
    similarity: NDArray[np.float64]
    residual_mm: float
    rigid_residual_mm: float
    coverage: float
    scale: float
    label_ids: tuple[int, ...]
    seconds: float
    origin: str = "labels"
    shift_mm: tuple[float, float, float] | None = None

    def to_dict(self) -> dict:
        return {"origin": self.origin, "residual_mm": round(self.residual_mm, 3),
                "shift_mm": None if self.shift_mm is None else
                [round(float(v), 2) for v in self.shift_mm],
                "rigid_residual_mm": round(self.rigid_residual_mm, 3),
                "coverage": round(self.coverage, 4), "scale": round(self.scale, 4),
                "label_ids": list(self.label_ids), "seconds": round(self.seconds, 3)}

    def __repr__(self) -> str:
        return (f"ConstraintFit({self.name!r}: residual {self.residual_mm:.2f} mm, coverage "
                f"{self.coverage:.0%})")


def _outer(mesh: Surface, *, step_mm: float = 1.5, stored: bool = False) -> NDArray[np.bool_]:
    """The vertices on the outside of a structure's solid (within two voxels of ``step_mm``
    of its outside): all of a closed mesh's; of a mesh made of parts that share walls
    (BodyParts3D's liver is its segments), not the walls inside. With ``stored``, kept in
    the disk cache by the mesh's geometry (a reference's own mesh: the same in every run,
    0.3-3 s of winding numbers each for BodyParts3D's bones)."""
    from .transfer import Grid

    x = mesh.points_ras_mm
    f = np.asarray(mesh.faces)
    # one closed piece (every vertex in it), every edge between two triangles: no wall inside,
    # all outside
    if is_closed(mesh) and not vertex_components(mesh).any():
        return np.ones(len(x), bool)
    key = None
    if stored:
        digest = hashlib.sha256(np.ascontiguousarray(x, np.float64).tobytes())
        digest.update(np.ascontiguousarray(f, np.int64).tobytes())
        key = f"outer {digest.hexdigest()} {step_mm!r}"
        hit = load_arrays("constraint_outer", key)
        if hit is not None and hit.get("outer", np.zeros(0)).shape == (len(x),):
            return hit["outer"].astype(bool)
    grid = Grid.around(x, step_mm, 3 * step_mm)
    ijk = np.clip(grid.ijk(x), 0, np.asarray(grid.shape) - 1)
    # the solid where the answer reads it alone: each vertex's voxel and those within reach
    # of it (voxelize's voxels there, to the bit; a skeleton's band, not its whole box)
    reach = 2.0 * step_mm
    marked = np.zeros(int(np.prod(grid.shape)), bool)       # np.unique's, marking the grid
    for o in _ball(reach, step_mm):
        marked[np.ravel_multi_index(tuple((ijk + o).T), grid.shape, mode="clip")] = True
    band = np.flatnonzero(marked)
    del marked
    solid = np.zeros(grid.shape, bool)
    solid.flat[band] = voxelize_at(mesh, grid.affine, grid.shape,
                                   np.column_stack(np.unravel_index(band, grid.shape)))
    outer = _near_outside(solid, ijk, reach, step_mm)
    outer = outer if outer.sum() >= 4 else np.ones(len(x), bool)
    if key is not None:
        store_arrays("constraint_outer", key, {"outer": outer})
    return outer


def _near_outside(solid: NDArray[np.bool_], ijk: NDArray, reach_mm: float, step_mm: float
                  ) -> NDArray[np.bool_]:
    """Whether each voxel ``ijk`` (N, 3) of ``solid`` (a grid of ``step_mm`` cubes) lies
    within ``reach_mm`` of a voxel outside it: ``distance_transform_edt(solid,
    sampling=step_mm)[ijk] <= reach_mm``, the same to the bit (the same offsets, their
    lengths computed as the transform computes them), read at those voxels only: the whole
    transform of a skeleton's box takes seconds."""
    ijk = np.asarray(ijk, np.int64)
    near = ~solid[tuple(ijk.T)]
    shape = np.asarray(solid.shape)
    for o in _ball(reach_mm, step_mm):
        at = ijk + o
        ok = np.all((at >= 0) & (at < shape), axis=1) & ~near
        near[ok] = ~solid[tuple(at[ok].T)]
    return near


def _ball(reach_mm: float, step_mm: float) -> NDArray[np.int64]:
    """The voxel offsets (K, 3) within ``reach_mm`` of a voxel on a grid of ``step_mm``
    cubes, their lengths computed as :func:`scipy.ndimage.distance_transform_edt` computes
    its distances."""
    r = int(np.ceil(reach_mm / step_mm))
    d = np.arange(-r, r + 1)
    offsets = np.stack(np.meshgrid(d, d, d, indexing="ij"), -1).reshape(-1, 3)
    length = np.sqrt(((offsets.astype(np.float64) * step_mm) ** 2).sum(axis=1))
    return offsets[length <= reach_mm]


def _adjacency(mesh: Surface, use: NDArray, *, k: int = 6):
    """The neighbours of the vertices ``use`` among themselves: the mesh's edges, and each
    one's ``k`` nearest in space (a mesh made of parts has no edges between them; space
    does)."""
    import scipy.sparse as sp

    n = len(use)
    row = np.full(mesh.n_points, -1)
    row[use] = np.arange(n)
    f = row[mesh.faces]
    f = f[(f >= 0).all(axis=1)]
    rows = [f[:, 0], f[:, 1], f[:, 2]]
    cols = [f[:, 1], f[:, 2], f[:, 0]]
    k = int(min(k, n - 1))
    if k >= 1:
        _, j = cKDTree(mesh.points_ras_mm[use]).query(mesh.points_ras_mm[use], k=k + 1,
                                                      workers=kd_workers(n))
        rows.append(np.repeat(np.arange(n), k))
        cols.append(j[:, 1:].ravel())
    r, c = np.concatenate(rows), np.concatenate(cols)
    adj = sp.csr_matrix((np.ones(len(r)), (r, c)), shape=(n, n))
    return ((adj + adj.T) > 0).astype(float).tocsr()


class _Pairs:
    """Closest points between a moving mesh's vertices and a label's surface points, both
    ways: the vertices inside the field of view to their nearest surface point, every surface
    point to its nearest vertex; pairs beyond ``gate`` mm left out."""

    def __init__(self, target: ConstraintTarget, sample_mm: float):
        from .register import _grid_subsample

        pts = target.surface.points_ras_mm
        self.points = pts[_grid_subsample(pts, sample_mm)]
        self.tree = cKDTree(self.points)
        self.target = target

    def __call__(self, y: NDArray, gate: float, use: NDArray):
        """Pairs of the vertices ``use`` (indices) only."""
        d_back, i = cKDTree(y[use]).query(self.points,
                                          workers=kd_workers(len(self.points)))
        return self._pairs(y, gate, use, d_back, i)

    def mapped(self, x: NDArray, m: NDArray, gate: float, use: NDArray, tree: cKDTree):
        """The pairs at ``y = m(x)`` for a similarity ``m`` (4 x 4: a rotation times one
        scale, and a translation), ``tree`` holding ``x[use]``: a similarity keeps which
        vertex is nearest to a point, so each surface point's is found among the unmoved
        vertices from the point mapped back (one tree for every round of a rigid fit, not one
        a round), its distance scaled by the similarity's."""
        a = m[:3, :3]
        y = x @ a.T + m[:3, 3]
        back = np.linalg.solve(a, (self.points - m[:3, 3]).T).T
        d, i = tree.query(back, workers=kd_workers(len(back)))
        return self._pairs(y, gate, use, d * np.cbrt(abs(np.linalg.det(a))), i)

    def _pairs(self, y, gate, use, d_back, i):
        inside = use[self.target.inside_grid(y[use])]
        d_fwd, j = self.tree.query(y[inside], workers=kd_workers(len(inside)))
        keep = d_fwd <= gate
        fwd_v, fwd_p = inside[keep], self.points[j[keep]]
        keep = d_back <= gate
        back_v, back_p = use[i[keep]], self.points[keep]
        return fwd_v, fwd_p, back_v, back_p, d_fwd, d_back

    def residual(self, mesh: Surface, use: NDArray) -> float:
        """Mean of the two one-way mean distances between ``mesh`` and the label's surface
        (exact, to the triangles; no gate): from the mesh's vertices ``use`` inside the field
        of view, and from the surface's points."""
        y = mesh.points_ras_mm[use]
        inside = self.target.inside_grid(y)
        d_fwd = closest_points(self.target.surface, y[inside]).distance if inside.any() \
            else np.zeros(1)
        d_back = closest_points(mesh, self.points).distance
        return 0.5 * (float(d_fwd.mean()) + float(d_back.mean()))


def fit_constraint(reference_mesh: Surface, start: NDArray, target: ConstraintTarget,
                   params: ConstraintParams | None = None, *,
                   store_outer: bool = True) -> ConstraintFit:
    """Fit a reference structure onto its label's surface.

    ``reference_mesh`` is the structure in the reference's space, ``start`` (N, 3) where the
    transfer puts its vertices in the subject (the first guess). A similarity is fitted by
    iterated closest points, both ways (:class:`_Pairs`), from ``reference_mesh`` onto the
    label; then, with ``params.nonrigid``, a displacement per vertex: at each round every
    vertex is pulled by its closest-point pairs, the pulls are averaged over its nearest
    neighbours (``stiffness`` passes, decreasing) and added. Only the vertices on the outside
    of the structure's solid are matched (:func:`_outer`); the others follow them. Which
    vertices those are is kept in the disk cache (``store_outer``: for a reference's own
    mesh, the same in every run; not for a mesh made for one subject).
    """
    params = params or ConstraintParams()
    t0 = time.perf_counter()
    x = reference_mesh.points_ras_mm
    start = np.asarray(start, float)
    pairs = _Pairs(target, params.sample_mm)
    outer = np.flatnonzero(_outer(reference_mesh, stored=store_outer))
    m = fit_similarity(x, start)
    gate = params.max_distance_mm
    tree = cKDTree(x[outer])
    for it in range(params.rigid_iterations):
        fwd_v, fwd_p, back_v, back_p, d_fwd, d_back = pairs.mapped(x, m, gate, outer, tree)
        if len(fwd_v) + len(back_v) < 4:
            break
        before = m, gate
        src = np.vstack([x[fwd_v], x[back_v]])
        dst = np.vstack([fwd_p, back_p])
        # each direction weighs as much as the other, whatever their counts
        w = np.concatenate([np.full(len(fwd_v), 0.5 / max(len(fwd_v), 1)),
                            np.full(len(back_v), 0.5 / max(len(back_v), 1))])
        m = fit_similarity(src, dst, w)
        if not params.scale_range[0] <= np.cbrt(np.linalg.det(m[:3, :3])) <= \
                params.scale_range[1]:
            # a part seen too little to tell a size (ribs cut by the field of view): the
            # structure keeps its own
            m = fit_similarity(src, dst, w, scale=False)
        # the gate closes in on the match as it improves: three times the median distance,
        # no tighter than 5 mm
        med = np.median(np.concatenate([d_fwd, d_back])) if len(d_fwd) + len(d_back) else gate
        gate = float(np.clip(3.0 * med, 5.0, params.max_distance_mm))
        if gate == before[1] and np.array_equal(m, before[0]):
            break           # every later round would find the same pairs and fit the same
    y = x @ m[:3, :3].T + m[:3, 3]
    rigid = residual = pairs.residual(reference_mesh.with_points(y), outer)
    if params.nonrigid:
        fitted = _nonrigid(reference_mesh, y, outer, pairs, params, gate)
        rest = np.setdiff1d(np.arange(len(x)), outer)
        moved = y.copy()
        moved[outer] = fitted
        if len(rest):                       # the walls inside follow the outside
            moved[rest] += _idw(y[outer], fitted - y[outer], y[rest])
        y = moved
        residual = pairs.residual(reference_mesh.with_points(y), outer)
    scale = float(np.cbrt(abs(np.linalg.det(m[:3, :3]))))
    coverage = float(target.inside_grid(y, margin_voxels=0.0).mean())
    return ConstraintFit(target.name, y, m, residual, rigid, coverage, scale, target.label_ids,
                         time.perf_counter() - t0, target.origin)


def _nonrigid(mesh: Surface, y_all: NDArray, use: NDArray, pairs: _Pairs,
              params: ConstraintParams, gate: float) -> NDArray:
    """The vertices ``use`` of ``mesh`` (the reference's), from ``y_all[use]``, pulled onto
    the label; returns their positions."""
    adj = _adjacency(mesh, use)
    degree = np.asarray(adj.sum(axis=1)).ravel() + 1.0
    n = params.nonrigid_iterations
    first, last = params.stiffness
    y_all = y_all.copy()
    row = np.full(len(y_all), -1)
    row[use] = np.arange(len(use))
    for it in range(n):
        passes = int(round(first * (last / max(first, 1)) ** (it / max(n - 1, 1)))) \
            if first > 0 and last > 0 else int(round(first + (last - first) * it / max(n - 1, 1)))
        fwd_v, fwd_p, back_v, back_p, _, _ = pairs(y_all, gate, use)
        y = y_all[use]
        pull = np.zeros_like(y)
        weight = np.zeros(len(y))
        np.add.at(pull, row[fwd_v], fwd_p - y_all[fwd_v])
        np.add.at(weight, row[fwd_v], 1.0)
        np.add.at(pull, row[back_v], back_p - y_all[back_v])
        np.add.at(weight, row[back_v], 1.0)
        # averaged over the mesh: the weighted mean pull of each vertex's neighbourhood
        # (vertices with no pair take their neighbours')
        both = np.column_stack([pull, weight])      # one product a pass for the two
        for _ in range(passes):
            both = (both + adj @ both) / degree[:, None]
        pull, weight = both[:, :3], both[:, 3]
        step = pull / np.maximum(weight, 1e-9)[:, None]
        step[weight < 1e-9] = 0.0
        y_all[use] = y + step
    return y_all[use]


def displacement_inside(reference_mesh: Surface, fitted: NDArray, centres: NDArray, *,
                        k: int = 8) -> NDArray:
    """The displacement (fitted - reference) of a structure's vertices carried to points
    ``centres`` inside it, by inverse-distance weights of the ``k`` nearest vertices."""
    x = reference_mesh.points_ras_mm
    return _idw(x, np.asarray(fitted, float) - x, centres, k=k)


def _idw(points: NDArray, values: NDArray, queries: NDArray, *, k: int = 8) -> NDArray:
    """``values`` at ``points`` carried to ``queries`` by inverse-square-distance weights of
    the ``k`` nearest."""
    k = int(min(k, len(points)))
    d, i = cKDTree(points).query(queries, k=k, workers=kd_workers(len(queries)))
    d, i = d.reshape(len(queries), k), i.reshape(len(queries), k)
    w = 1.0 / np.maximum(d, 1e-3) ** 2
    w /= w.sum(axis=1, keepdims=True)
    return np.einsum("nk,nkc->nc", w, values[i])


def overlap_report(structures, targets: Mapping[str, ConstraintTarget], *,
                   min_share: float = 0.01) -> dict:
    """How much of each transferred structure lies inside each constrained label: for each
    constraint, the structures (other than itself) with at least ``min_share`` of their
    volume inside its label, by that share; and the largest share. The share is of the
    structure's whole volume (its mesh's, or its voxels on the label map's grid where those
    are more): a muscle the field of view cuts at its origin on a bone is not scored by that
    origin alone."""
    if not targets:
        return {}
    out, worst = {}, 0.0
    for affine, shape, held in _by_grid(targets):
        voxel_mm3 = abs(float(np.linalg.det(affine[:3, :3])))
        names = list(held)
        # the held labels as one index image where they do not overlap (a label map's, or
        # the CT bone's partition), each structure's voxels counted per label at once
        index = np.zeros(shape, np.int32)
        for i, name in enumerate(names, 1):
            index[held[name]] = i
        disjoint = int(np.count_nonzero(index)) == sum(int(m.sum()) for m in held.values())
        others = [s for s in structures if s.name not in targets]
        voxels = thread_imap(
            lambda s: np.flatnonzero(voxelize(s.mesh, affine, shape, centres=True)), others)
        for s, inside in zip(others, voxels):
            if not inside.size:
                continue
            total = max(float(inside.size), abs(s.mesh.volume_mm3()) / voxel_mm3)
            if disjoint:
                counts = np.bincount(index.ravel()[inside], minlength=len(names) + 1)[1:]
            else:
                counts = [int(held[n].ravel()[inside].sum()) for n in names]
            for name, count in zip(names, counts):
                share = float(count) / total
                if share >= min_share:
                    out.setdefault(name, {})[s.name] = round(share, 4)
                worst = max(worst, share)
    return {"by_constraint": out, "max_share": round(worst, 4)}


def _by_grid(targets: Mapping[str, ConstraintTarget]) -> list[tuple]:
    """The targets grouped by the grid they lie on: (affine, shape, {name: mask})."""
    groups: list[tuple] = []
    for name, t in targets.items():
        for affine, shape, held in groups:
            if shape == t.mask.shape and np.allclose(affine, t.affine):
                held[name] = t.mask
                break
        else:
            groups.append((t.affine, t.mask.shape, {name: t.mask}))
    return groups


def keep_out(structures, targets: Mapping[str, ConstraintTarget], *,
             margin_voxels: float = 0.5) -> tuple[tuple, dict]:
    """The structures with every vertex that lies inside a constrained label (other than its
    own) moved out of it: along the gradient of the labels' signed distance, to
    ``margin_voxels`` beyond their surface. Bones are left as they are (a bone is rigid: one
    inside a constrained label is reported by :func:`overlap_report`, not bent). Returns the
    structures and, per structure moved, how many of its vertices were."""
    structures, moved = tuple(structures), {}
    for affine, shape, masks in _by_grid(targets):
        held = np.zeros(shape, bool)
        for m in masks.values():
            held |= m
        structures, more = _keep_out(structures, set(targets), held, affine, margin_voxels)
        for name, n in more.items():
            moved[name] = moved.get(name, 0) + n
    return structures, moved


_KEEP_OUT_PAD = 8


def _keep_out(structures, names, held, affine, margin_voxels):
    from dataclasses import replace

    from scipy import ndimage

    spacing = np.linalg.norm(affine[:3, :3], axis=0)
    # Everything below is computed on the labels' bounding box grown by _KEEP_OUT_PAD voxels,
    # and is the same there as on the whole grid: the nearest voxel out of the labels is
    # within the box (its border is out of them), the smoothing and the gradient reach 4
    # voxels, and beyond the box the distance is positive, so that no vertex there is inside.
    box = mask_box(held, _KEEP_OUT_PAD)
    if box is None:
        return tuple(structures), {}
    lo = np.array([b.start for b in box])
    held = held[box]
    shape = held.shape
    sdf = (ndimage.distance_transform_edt(~held, sampling=spacing)
           - ndimage.distance_transform_edt(held, sampling=spacing)).astype(np.float32)
    sdf = ndimage.gaussian_filter(sdf, 0.7)
    grad_ijk = np.stack(np.gradient(sdf), axis=-1)          # mm per voxel step
    a_inv = np.linalg.inv(affine)
    # d sdf / d world = (d ijk / d world)^T d sdf / d ijk
    grad = grad_ijk @ a_inv[:3, :3]
    step = margin_voxels * float(spacing.min())
    out, moved = [], {}
    for s in structures:
        if s.name in names or s.tissue_class == "bone":
            out.append(s)
            continue
        p = s.mesh.points_ras_mm
        ijk = p @ a_inv[:3, :3].T + a_inv[:3, 3] - lo
        on = np.all((ijk >= 0) & (ijk <= np.asarray(shape) - 1), axis=1)
        if not on.any():
            out.append(s)
            continue
        d = np.full(len(p), np.inf)
        d[on] = ndimage.map_coordinates(sdf, ijk[on].T, order=1)
        inside = np.flatnonzero(d < 0)
        if not len(inside):
            out.append(s)
            continue
        g = np.stack([ndimage.map_coordinates(grad[..., c], ijk[inside].T, order=1)
                      for c in range(3)], axis=1)
        g /= np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-9)
        q = p.copy()
        q[inside] += (step - d[inside])[:, None] * g
        out.append(replace(s, mesh=s.mesh.with_points(q)))
        moved[s.name] = int(len(inside))
    return tuple(out), moved


def ct_bone_mask(data: NDArray, body: NDArray[np.bool_], *, hu: float = 100.0
                 ) -> NDArray[np.bool_]:
    """A CT's bone: the voxels of ``body`` above ``hu``, closed over a voxel, their holes
    filled (the marrow: in 3-D and in every axial slice), opened over a voxel (the partial
    volume of calcified vessels and contrast). Measured on the CT torso of ../shared/data
    (3 mm voxels) against the union of its TotalSegmentator bone labels: Dice 0.86 at 100 HU
    (0.84 at 120, 0.56 at 200)."""
    from scipy import ndimage

    m = (np.asarray(data) > hu) & np.asarray(body, bool)
    m = ndimage.binary_closing(m, iterations=1)
    for k in range(m.shape[2]):
        m[:, :, k] = ndimage.binary_fill_holes(m[:, :, k])
    m = ndimage.binary_fill_holes(m)
    return ndimage.binary_opening(m, iterations=1)


def bone_targets(bone: NDArray[np.bool_], affine: NDArray, starts: Mapping[str, Surface],
                 params: ConstraintParams | None = None, *, anchors=None
                 ) -> tuple[dict[str, ConstraintTarget], dict[str, NDArray]]:
    """Each bone's own part of a scan's bone mask (``bone`` on the grid ``affine``), as
    constraint targets (with no label ids), and where each bone starts its fit from.

    The bones (``starts``: name -> its mesh where the transfer put it) are first moved
    together by one similarity: that of the ``anchors`` (names; all by default) onto the
    scan's bone near them (the skeleton's shape, spine and pelvis at once, tells where it lies
    better than any bone alone); then each
    bone's part is the voxels within ``params.bone_reach_mm`` of it and nearer to it than to
    any other. A bone whose part has fewer than ``params.min_voxels`` voxels is left out.
    """
    params = params or ConstraintParams()
    names = list(starts)
    if not names:
        return {}, {}
    owner = _partition(bone, affine, starts, params.bone_reach_mm, anchors)
    anchors = [n for n in names if anchors is None or n in anchors]
    near = np.isin(owner, [names.index(n) for n in anchors])
    moved = {n: starts[n].points_ras_mm for n in names}
    if anchors and int(near.sum()) >= params.min_voxels:
        try:
            surface = mask_surface(near, affine, largest=False)
        except ValueError:
            surface = None
        if surface is not None:
            offset = np.cumsum([0] + [starts[n].n_points for n in anchors[:-1]])
            union = Surface(np.vstack([starts[n].points_ras_mm for n in anchors]),
                            np.vstack([starts[n].faces + o for n, o in zip(anchors, offset)]))
            whole = ConstraintTarget("skeleton", near, np.asarray(affine, float), surface, ())
            fit = fit_constraint(union, union.points_ras_mm, whole,
                                 replace(params, nonrigid=False), store_outer=False)
            m = fit.similarity
            moved = {n: starts[n].points_ras_mm @ m[:3, :3].T + m[:3, 3] for n in names}
            owner = _partition(bone, affine, {n: starts[n].with_points(moved[n])
                                              for n in names}, params.bone_reach_mm, anchors)
    out = {}
    for k, name in enumerate(names):
        mask = owner == k
        if int(mask.sum()) < params.min_voxels:
            continue
        try:
            surface = mask_surface(mask, affine, largest=False)
        except ValueError:
            continue
        out[name] = ConstraintTarget(name, mask, np.asarray(affine, float), surface, (),
                                     origin="scan bone")
    return out, {n: moved[n] for n in out}


def _partition(bone: NDArray[np.bool_], affine: NDArray, starts: Mapping[str, Surface],
               reach: float, first=None) -> NDArray[np.int32]:
    """Which of ``starts`` (by its index) each voxel of ``bone`` belongs to: the nearest
    within ``reach`` mm; -1 for none. The bones named in ``first`` share the voxels near them
    first; the others share what is left."""
    from scipy import ndimage

    affine = np.asarray(affine, float)
    spacing = np.linalg.norm(affine[:3, :3], axis=0)
    shape = bone.shape
    pad = np.ceil(reach / spacing).astype(int) + 1
    nearest = np.full(shape, np.inf, np.float32)
    owner = np.full(shape, -1, np.int32)
    names = list(starts)
    inv = np.linalg.inv(affine)
    order = sorted(range(len(names)), key=lambda n: first is not None and names[n] not in first)

    def distance(n):
        """The box around bone ``n`` and each voxel's distance to it there; None beyond the
        grid."""
        ijk = starts[names[n]].points_ras_mm @ inv[:3, :3].T + inv[:3, 3]
        lo = np.maximum(np.floor(ijk.min(0)).astype(int) - pad, 0)
        hi = np.minimum(np.ceil(ijk.max(0)).astype(int) + pad + 1, shape)
        if np.any(hi <= lo):
            return None
        corner = np.eye(4)
        corner[:3, 3] = lo
        inside = voxelize(starts[names[n]], affine @ corner, tuple(int(v) for v in hi - lo))
        if not inside.any():
            return None
        return (tuple(slice(a, b) for a, b in zip(lo, hi)),
                ndimage.distance_transform_edt(~inside, sampling=spacing).astype(np.float32))

    claimed = None
    # each bone's distances on every core; shared out one bone after another, in order
    for n, got in zip(order, thread_imap(distance, order)):
        if claimed is None and first is not None and names[n] not in first:
            claimed = owner >= 0                   # what the first ones took is theirs
        if got is None:
            continue
        box, d = got
        closer = (d < nearest[box]) & (d <= reach) & bone[box]
        if claimed is not None:
            closer &= ~claimed[box]
        nearest[box][closer] = d[closer]
        owner[box][closer] = n
    return owner
