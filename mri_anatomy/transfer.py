"""Anatomy transfer: erosion, harmonic interpolation, bone registration, warping (paper,
sections 5, 7 and 8).

The stages, each callable alone:

1. :func:`erode_skin` — the target skin (the reference skin registered onto it) moved inward by
   the fat depth read from a :class:`~mri_anatomy.fatmap.FatMap` at each vertex's (u,v), plus
   the skin's own thickness, along smoothed inward normals; foldovers of the eroded skin are
   counted (triangles whose normal turns over).
2. :func:`skin_field` — the displacement from the reference's own eroded skin (its skin less
   its skin thickness and, where the reference models one, its fat) to the target's eroded
   skin, fixed on the voxels the reference's eroded skin crosses and filled inside by Laplace's
   equation (:mod:`.interpolate`).
3. :func:`fit_bones` — one affine transform per bone, fitted to where the field moves its
   vertices (springs to their interpolated positions); axial bones get a transform that keeps
   them symmetric about the sagittal plane.
4. :func:`final_field` — Laplace again, with the eroded skin and the registered bones' voxels
   as boundary; every other structure is warped through it (:func:`warp_anatomy`).

:func:`transfer` chains them into a :class:`TransferResult`.
"""

from __future__ import annotations

import dataclasses
import threading
import time
import weakref
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from ._parallel import thread_imap, thread_map
from .affines import fit_affine, fit_similarity
from .anatomy import Plane, ReferenceAnatomy, Structure
from .constraints import (
    ConstraintFit,
    ConstraintParams,
    ConstraintTarget,
    bone_targets,
    displacement_inside,
    fit_constraint,
    keep_out,
    overlap_report,
)
from .field import DisplacementField, domain_jacobian
from .interpolate import HarmonicParams, harmonic_fill
from .mesh_ops import closest_points, surface_samples, voxelize, voxelize_box
from .surface import Surface
from .volume import LabelVolume, Volume, mask_box

if TYPE_CHECKING:
    from .fatmap import FatMap

__all__ = ["BoneFit", "FinalField", "Grid", "SkinField", "TransferParams", "TransferResult",
           "anatomy_labels", "erode_along_forest", "erode_skin", "erosion_depth", "final_field",
           "fit_bones",
           "skin_field", "transfer", "transfer_checks", "warp_anatomy"]


@dataclass(frozen=True)
class TransferParams:
    """Parameters of the transfer.

    Parameters
    ----------
    grid_mm : float or None
        Voxel size of the interpolation grid (isotropic, in the reference's space). ``None``:
        4 mm (:data:`GRID_MM`); :func:`mri_anatomy.pipeline.run` takes the scan's finest
        voxel size where that is coarser (the fields are smooth: a coarse scan gains nothing
        from a finer grid, and the cost grows as the cube of the ratio).
    skin_mm : float or None
        Skin thickness of the target (added to the fat depth when eroding), where the fat map
        has no skin texture of its own (one whose skin was read on the image,
        :class:`~mri_anatomy.fatmap.FatMap`, is eroded by it). ``None``: 2 mm
        (:data:`SKIN_MM`); :func:`mri_anatomy.pipeline.run` takes the segmentation's
        ``skin_mm``, so that the skin the fat was measured under is the skin eroded.
    reference_skin_mm : float
        Skin thickness of the reference.
    reference_fat : {"gap", "lean"}
        The reference's own fat (:func:`reference_fat_thickness`), where its skin carries none
        as ``thickness_mm`` (the phantom's, true, is taken either way). "lean", as the paper
        has it ("our source model includes almost no fat"): none. "gap": the gap from the
        skin to the nearest muscle or bone, at most ``reference_fat_max_mm``; the gap alone
        overestimates it wherever the atlas leaves a muscle out (BodyParts3D has no rectus
        abdominis, no latissimus dorsi), and a lean body's fat is thin. Measured through the
        whole chain with the BodyParts3D reference (``benchmarks/bench_real.py``; the CT
        torso's 21 structures, the ten CHAOS scans' four organs), mean Dice: "lean" CT 0.510,
        CHAOS 0.614; "gap" up to 5 / 7 / 10 / 20 mm, CT 0.517 / 0.517 / 0.521 / 0.512;
        10 mm, CHAOS 0.611: 37 of the 40 organs as well placed or better (medians over the
        ten: liver 0.754 -> 0.768, kidneys R/L 0.593/0.681 -> 0.685/0.693, spleen 0.503 ->
        0.521), but case_08's spleen and left kidney sent off by the organ search (0.40/0.73
        -> 0/0.01); on CT the muscles gained most (erector spinae 0.33/0.34 -> 0.40/0.41,
        gluteus maximus 0.47/0.42 -> 0.52/0.52; gluteus medius 0.39/0.39 -> 0.26/0.32); a
        uniform 10 mm, CT 0.514. Uncapped (80 mm), the pelvic structures of the CT torso fell (0.35
        against 0.39, measured before the CT's bone was held).
    reference_fat_max_mm : float
        The thickest fat "gap" gives the reference.
    normal_smoothing : int
        Averaging passes over the mesh applied to the normals the erosion follows.
    margin_mm : float
        Grid margin around the reference's skin.
    harmonic : HarmonicParams
    register_bones : bool
        Fit an affine per bone (else bones are warped by the first field, like any structure).
    symmetric_axial : bool
        Axial bones keep sagittal symmetry.
    repair_rounds : int
        Rounds of foldover repair on the final field (:func:`final_field`); 0 only reports.
    erosion : {"normals", "forest"}
        How a scan target's skin is eroded: along smoothed inward normals (:func:`erode_skin`),
        or along its forest of shortest paths as the paper does (:func:`erode_along_forest`;
        needs the scan's forest). Measured against the true fat/muscle boundary, the normals
        came closer: on a gynoid phantom's pelvis (2 mm voxels) 0.63 against 1.13 mm mean
        distance, on the CT torso of ../shared/data 4.3 against 5.1 mm (a branch is a chain
        of voxel steps, longer than the depth it crosses). A target known by its skin mesh
        alone has no forest: normals.
    bone_model : {"affine", "similarity"}
        The transform fitted to each bone: a general affine, as the paper does, or a
        similarity (rotation, translation, one scale), which can neither shear nor squash a
        bone (axial bones keep their symmetry either way).
    """

    grid_mm: float | None = None
    skin_mm: float | None = None
    reference_skin_mm: float = 2.0
    normal_smoothing: int = 4
    margin_mm: float = 12.0
    harmonic: HarmonicParams = field(default_factory=HarmonicParams)
    register_bones: bool = True
    symmetric_axial: bool = True
    bone_model: str = "affine"
    reference_fat: str = "gap"
    reference_fat_max_mm: float = 10.0
    repair_rounds: int = 4
    erosion: str = "normals"

    def __post_init__(self):
        if self.grid_mm is not None and not self.grid_mm > 0:
            raise ValueError(f"grid_mm must be positive, got {self.grid_mm}")
        if (self.skin_mm is not None and self.skin_mm < 0) or self.reference_skin_mm < 0:
            raise ValueError("skin thicknesses must not be negative")
        if self.bone_model not in ("affine", "similarity"):
            raise ValueError(f"bone_model must be 'affine' or 'similarity', got "
                             f"{self.bone_model!r}")
        if self.repair_rounds < 0:
            raise ValueError(f"repair_rounds must not be negative, got {self.repair_rounds}")
        if self.erosion not in ("normals", "forest"):
            raise ValueError(f"erosion must be 'normals' or 'forest', got {self.erosion!r}")
        if self.reference_fat not in ("lean", "gap"):
            raise ValueError(f"reference_fat must be 'lean' or 'gap', got "
                             f"{self.reference_fat!r}")
        if not 0 <= self.reference_fat_max_mm < np.inf:
            raise ValueError(f"reference_fat_max_mm must be a finite length >= 0, got "
                             f"{self.reference_fat_max_mm!r}")

    def with_defaults(self) -> "TransferParams":
        """These parameters with ``None`` replaced by the defaults of a target known by
        nothing but itself (:data:`GRID_MM`, :data:`SKIN_MM`)."""
        return dataclasses.replace(
            self, grid_mm=GRID_MM if self.grid_mm is None else self.grid_mm,
            skin_mm=SKIN_MM if self.skin_mm is None else self.skin_mm)


#: the interpolation grid (mm) and the target's skin thickness (mm) where nothing sets them
GRID_MM = 4.0
SKIN_MM = 2.0


# =============================================================================================
# 1. erosion
# =============================================================================================
def _vertex_neighbours(surface: Surface):
    import scipy.sparse as sp

    f = surface.faces
    rows = np.concatenate([f[:, 0], f[:, 1], f[:, 2], f[:, 1], f[:, 2], f[:, 0]])
    cols = np.concatenate([f[:, 1], f[:, 2], f[:, 0], f[:, 0], f[:, 1], f[:, 2]])
    adj = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(surface.n_points,) * 2)
    adj.data[:] = 1.0
    return adj


def smoothed_normals(surface: Surface, passes: int, *, adjacency=None) -> NDArray:
    """Vertex normals averaged ``passes`` times over each vertex's ring, unit length
    (``adjacency``: the surface's vertex adjacency, where the caller has it)."""
    n = surface.vertex_normals()
    if passes <= 0:
        return n
    adj = _vertex_neighbours(surface) if adjacency is None else adjacency
    for _ in range(passes):
        n = n + adj @ n
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return n


def erosion_depth(fatmap: FatMap, uv: NDArray, skin_mm: float) -> NDArray[np.float64]:
    """How deep (mm) the registered skin is eroded at reference (u,v) points: the fat map's
    fat and its skin texture where it has one (the skin read on the image with the fat), else
    ``skin_mm``."""
    skin = fatmap.sample_skin(uv)
    return np.maximum(fatmap.sample(uv), 0.0) + (skin_mm if skin is None else skin)


def _depths(skin: Surface, depth_mm) -> NDArray:
    depth = np.asarray(depth_mm, dtype=float).reshape(-1)
    if depth.shape != (skin.n_points,):
        raise ValueError(f"one depth per vertex: {skin.n_points} vertices, got {depth.shape}")
    if not np.isfinite(depth).all() or (depth < 0).any():
        raise ValueError("depths must be finite and not negative")
    return depth


def _erosion_report(skin: Surface, eroded: Surface, depth: NDArray, where) -> dict:
    """Triangles of the eroded skin turned over (their normal against the original's), over
    the vertices ``where`` (all by default): their number, share, and share of the skin's
    area (a mesh's slivers, a fraction of a millimetre across, turn over when their corners
    move a fraction of a millimetre apart: on the phantom reference 9 % of the triangles over
    a pelvis scan, 0.9 % of the area); and the depths there."""
    sel = np.ones(skin.n_points, bool) if where is None else np.asarray(where, bool)
    faces = sel[skin.faces].all(axis=1)
    flipped = np.einsum("ij,ij->i", skin.face_normals()[faces], eroded.face_normals()[faces]) < 0
    area = skin.face_areas()[faces]
    # crossed: eroded vertices that came nearer to another part of the skin than their own
    # depth (less 10 % and half a millimetre), i.e. past the skin's medial axis, where the
    # eroded skin runs into itself (between the thighs, under an arm; a sphere eroded past its
    # centre, which turns no triangle over); on a fixed sample of 20 000 where there are more
    moved = np.flatnonzero(sel & (depth > 0))
    if len(moved) > 20_000:
        moved = np.sort(np.random.default_rng(0).choice(moved, 20_000, replace=False))
    near = closest_points(skin, eroded.points_ras_mm[moved]).distance
    crossed = near < 0.9 * depth[moved] - 0.5
    share = float(crossed.mean()) * float((sel & (depth > 0)).sum()) / max(int(sel.sum()), 1) \
        if len(moved) else 0.0
    d = depth[sel] if sel.any() else depth
    return {"folded_triangles": int(flipped.sum()),
            "folded_share": float(flipped.mean()) if len(flipped) else 0.0,
            "folded_area_share": float(area[flipped].sum() / area.sum()) if len(area) else 0.0,
            "crossed_share": share, "crossed_checked": int(len(moved)),
            "depth_median_mm": float(np.median(d)), "depth_max_mm": float(d.max())}


def erode_skin(skin: Surface, depth_mm: NDArray, *, normal_smoothing: int = 4,
               where: NDArray | None = None) -> tuple[Surface, dict]:
    """Move each vertex of ``skin`` inward by ``depth_mm`` along smoothed normals (the
    transfer's default for every target; :func:`erode_along_forest` follows a scan's forest).

    Returns the eroded surface and a report: how many triangles turned over (their normal
    points against the original's), the share of them, and the depth statistics; over the
    vertices ``where`` (a mask; all by default), e.g. those on a target's skin.
    """
    depth = _depths(skin, depth_mm)
    normals = smoothed_normals(skin, normal_smoothing)
    eroded = skin.with_points(skin.points_ras_mm - depth[:, None] * normals)
    return eroded, {"method": "normals", **_erosion_report(skin, eroded, depth, where)}


def erode_along_forest(skin: Surface, depth_mm: NDArray, forest, *, normal_smoothing: int = 4,
                       where: NDArray | None = None, chunk: int = 20_000
                       ) -> tuple[Surface, dict]:
    """Move each vertex of ``skin`` inward by ``depth_mm`` following the forest of shortest
    paths (paper, section 5): from the nearest skin voxel that roots a tree, along that tree's
    branch to its deepest voxel (:meth:`~.thickness.ThicknessForest.branches`) for that arc
    length, and on along the smoothed inward normal for what is left of the depth beyond the
    branch's end.
    Vertices farther than two voxels from every skin voxel with a tree (no fat there) move
    along the normal. The offsets are then averaged ``normal_smoothing`` times
    over each vertex's ring, as the normals are: a branch is a chain of voxel steps.

    ``forest`` is the target scan's :class:`~.thickness.ThicknessForest`, ``skin`` the
    reference skin registered onto that scan's skin. Returns the eroded surface and the report
    of :func:`erode_skin`, with the share of the vertices ``where`` that followed a branch.
    """
    from scipy.spatial import cKDTree

    depth = _depths(skin, depth_mm)
    adj = _vertex_neighbours(skin)
    normals = smoothed_normals(skin, normal_smoothing, adjacency=adj)
    offsets = -depth[:, None] * normals
    pts = skin.points_ras_mm
    spacing = np.linalg.norm(forest.affine[:3, :3], axis=0)
    deepest = forest.deepest()
    # the nearest skin voxel that roots a tree (its neighbours' fat may all have gone to it)
    rooted = np.flatnonzero(deepest >= 0)
    near, their_voxel = np.zeros(0, np.int64), np.zeros(0, np.int64)
    if len(rooted):
        found_d, k = cKDTree(forest.skin_points_ras()[rooted]).query(
            pts, distance_upper_bound=2.0 * float(spacing.max()), workers=-1)
        near = np.flatnonzero(np.isfinite(found_d))
        their_voxel = rooted[k[near]]
    followed = np.zeros(skin.n_points, bool)
    voxels, row_of = np.unique(their_voxel, return_inverse=True)
    a3, t3 = forest.affine[:3, :3], forest.affine[:3, 3]
    for lo in range(0, len(voxels), chunk):
        rows = forest.branches(voxels[lo:lo + chunk], deepest=deepest)
        ok = rows >= 0
        ijk = np.stack(np.unravel_index(np.maximum(rows, 0), forest.shape), axis=-1)
        path = ijk @ a3.T + t3                                  # (u, L, 3)
        seg = np.linalg.norm(np.diff(path, axis=1), axis=2) * ok[:, 1:]
        arc = np.concatenate([np.zeros((len(rows), 1)), np.cumsum(seg, axis=1)], axis=1)
        arc[~ok] = np.inf
        total = np.where(ok, arc, -np.inf).max(axis=1)
        mine = (row_of >= lo) & (row_of < lo + chunk)
        v, r = near[mine], row_of[mine] - lo
        has = ok[r, 1]
        v, r = v[has], r[has]
        a = np.minimum(depth[v], total[r])
        # the segment [j - 1, j] of the branch that holds arc length a
        j = np.clip((arc[r] <= a[:, None]).sum(axis=1), 1, rows.shape[1] - 1)
        j = np.minimum(j, ok[r].sum(axis=1) - 1)
        a0, a1 = arc[r, j - 1], arc[r, j]
        t = np.clip((a - a0) / np.maximum(a1 - a0, 1e-12), 0.0, 1.0)[:, None]
        at = path[r, j - 1] + t * (path[r, j] - path[r, j - 1])
        offsets[v] = at - path[r, 0] - (depth[v] - a)[:, None] * normals[v]
        followed[v] = True
    if normal_smoothing > 0:
        degree = np.asarray(adj.sum(axis=1)).ravel()[:, None] + 1.0
        for _ in range(normal_smoothing):
            offsets = (offsets + adj @ offsets) / degree
    eroded = skin.with_points(pts + offsets)
    sel = np.ones(skin.n_points, bool) if where is None else np.asarray(where, bool)
    report = {"method": "forest", **_erosion_report(skin, eroded, depth, where),
              "followed_branch_share": float(followed[sel].mean()) if sel.any() else 0.0}
    return eroded, report


# =============================================================================================
# 2. the skin field
# =============================================================================================
@dataclass(frozen=True, eq=False)
class Grid:
    """The interpolation grid: axis-aligned, isotropic, in the reference's RAS mm.

    ``affine`` is its voxel-to-RAS matrix (``step_mm`` on the diagonal), ``shape`` its size.
    """

    affine: NDArray[np.float64]
    shape: tuple[int, int, int]

    @classmethod
    def around(cls, points: NDArray, step_mm: float, margin_mm: float) -> "Grid":
        """The grid of ``step_mm`` voxels that holds ``points`` with ``margin_mm`` around."""
        lo = points.min(0) - margin_mm
        hi = points.max(0) + margin_mm
        shape = tuple(int(v) for v in np.ceil((hi - lo) / step_mm).astype(int) + 1)
        affine = np.diag([step_mm, step_mm, step_mm, 1.0])
        affine[:3, 3] = lo
        return cls(affine, shape)

    def slab(self, z_lo: float, z_hi: float, *, align: int = 1) -> tuple["Grid", slice]:
        """The part of this grid whose voxel centres lie between heights ``z_lo`` and
        ``z_hi`` (RAS mm; at least one slice), on the same voxel centres, its first slice
        moved down to a multiple of ``align``; and its slice of this grid's third axis."""
        k = (np.array([z_lo, z_hi]) - self.affine[2, 3]) / self.step_mm
        k0 = int(np.clip(np.ceil(k[0]), 0, self.shape[2] - 1))
        k0 -= k0 % align
        k1 = int(np.clip(np.floor(k[1]) + 1, k0 + 1, self.shape[2]))
        affine = self.affine.copy()
        affine[2, 3] += k0 * self.step_mm
        return Grid(affine, (self.shape[0], self.shape[1], k1 - k0)), slice(k0, k1)

    @property
    def step_mm(self) -> float:
        return float(self.affine[0, 0])

    def ijk(self, points_ras_mm: NDArray) -> NDArray[np.int64]:
        """The voxel nearest each point (N, 3); may lie outside the grid."""
        return np.rint((points_ras_mm - self.affine[:3, 3]) / self.step_mm).astype(np.int64)

    def centres(self, flat: NDArray) -> NDArray[np.float64]:
        """RAS mm centres of the voxels of flat indices ``flat``."""
        ijk = np.column_stack(np.unravel_index(flat, self.shape))
        return ijk * self.step_mm + self.affine[:3, 3]


def _splat(grid: Grid, points: NDArray, values: NDArray) -> tuple[NDArray, NDArray]:
    """Mean of ``values`` per voxel the points fall in: (fixed mask, (I, J, K, 3) values)."""
    ijk = grid.ijk(points)
    ok = np.all((ijk >= 0) & (ijk < grid.shape), axis=1)
    flat = np.ravel_multi_index(ijk[ok].T, grid.shape)
    size = int(np.prod(grid.shape))
    count = np.bincount(flat, minlength=size)
    out = np.zeros((size, 3))
    for c in range(3):
        out[:, c] = np.bincount(flat, values[ok, c], minlength=size)
    fixed = count > 0
    out[fixed] /= count[fixed, None]
    return fixed.reshape(grid.shape), out.reshape(grid.shape + (3,))


def reference_fat_thickness(reference: ReferenceAnatomy, *,
                            skin_mm: float = TransferParams.reference_skin_mm,
                            smoothing: int = 10, model: str = TransferParams.reference_fat,
                            max_mm: float = TransferParams.reference_fat_max_mm) -> NDArray:
    """The reference's own fat under each skin vertex: its ``thickness_mm`` when the skin
    carries one (the phantom's, true); else, with ``model="lean"``, none (the paper's lean
    source), and with ``model="gap"`` the distance from the skin to the nearest muscle or bone
    less the skin's thickness, at most ``max_mm``, smoothed over the mesh (0 without muscles
    and bones). A mesh atlas such as BodyParts3D models no fat layer, but it leaves muscles
    out too (latissimus dorsi, rectus abdominis), and there the gap is no fat: hence the cap
    (:class:`TransferParams`, ``reference_fat``, for what each measured)."""
    skin = reference.skin
    if "thickness_mm" in skin.point_data:
        return np.asarray(skin.point_data["thickness_mm"], float)
    if model == "lean":
        return np.zeros(skin.n_points)
    inner = [s.mesh for s in reference.structures if s.tissue_class in ("muscle", "bone")]
    if not inner:
        return np.zeros(skin.n_points)
    pts = np.vstack([m.points_ras_mm for m in inner])
    offset = np.cumsum([0] + [m.n_points for m in inner[:-1]])
    faces = np.vstack([m.faces + o for m, o in zip(inner, offset)])
    depth = closest_points(Surface(pts, faces), skin.points_ras_mm).distance - skin_mm
    depth = np.clip(depth, 0.0, max_mm)
    adj = _vertex_neighbours(skin)
    degree = np.asarray(adj.sum(axis=1)).ravel() + 1.0
    for _ in range(smoothing):
        depth = (depth + adj @ depth) / degree
    return depth


#: each reference skin's eroded skins, by the parameters that make them: a reference
#: transferred into many targets (a cohort, or the same target twice) erodes its skin once,
#: and the same surface object lets :func:`~.mesh_ops.voxelize` reuse its domain
_ERODED_REFERENCE: "weakref.WeakKeyDictionary[Surface, dict]" = weakref.WeakKeyDictionary()
_ERODED_REFERENCE_LOCK = threading.Lock()


def reference_eroded_skin(reference: ReferenceAnatomy, params: TransferParams) -> Surface:
    """The reference skin moved inward by its own fat (:func:`reference_fat_thickness`) and
    skin thickness; the same surface for the same reference skin and parameters."""
    skin = reference.skin
    key = (params.reference_skin_mm, params.reference_fat, params.reference_fat_max_mm,
           params.normal_smoothing)
    with _ERODED_REFERENCE_LOCK:
        hit = _ERODED_REFERENCE.get(skin, {}).get(key)
    if hit is not None:
        return hit
    fat = reference_fat_thickness(reference, skin_mm=params.reference_skin_mm,
                                  model=params.reference_fat,
                                  max_mm=params.reference_fat_max_mm)
    eroded, _ = erode_skin(skin, fat + params.reference_skin_mm,
                           normal_smoothing=params.normal_smoothing)
    with _ERODED_REFERENCE_LOCK:
        return _ERODED_REFERENCE.setdefault(skin, {}).setdefault(key, eroded)


@dataclass(frozen=True, eq=False, repr=False)
class SkinField:
    """The first harmonic field (:func:`skin_field`): the displacement from the reference's
    eroded skin to the target's, and what the final field reuses.

    Attributes
    ----------
    field : DisplacementField
        On ``grid``, in the reference's space.
    grid : Grid
    fixed : (I, J, K) bool array
        The voxels the eroded skin fixes (within the domain).
    fixed_values : (I, J, K, 3) array
        Their displacement (mm).
    domain : (I, J, K) bool array
        Where Laplace's equation was solved: the reference's interior over the target's band.
    report : dict
        The solver's figures, for people and JSON.
    nearest : (I, J, K) int array, optional
        On ``whole``: the flat index of each voxel's nearest domain voxel
        (:func:`nearest_in`), by which the fields on this domain take values outside it;
        ``None``: computed when needed.
    whole : Grid, optional
        The grid the fields are on (the reference's box), of which ``grid``, where they are
        solved, is the slab of slices ``rows`` (``None``: ``grid`` itself, all its slices).
    rows : slice, optional
    """

    field: DisplacementField
    grid: Grid
    fixed: NDArray[np.bool_]
    fixed_values: NDArray[np.float64]
    domain: NDArray[np.bool_]
    report: dict
    nearest: NDArray[np.int64] | None = None
    whole: Grid | None = None
    rows: slice | None = None

    def spread(self, values: NDArray) -> DisplacementField:
        """Displacements solved on ``grid`` (I, J, K, 3) as a field on the whole grid, each
        voxel beyond the domain given its nearest domain voxel's (as if the whole grid had
        been solved)."""
        return _spread(values, self.domain, self.whole or self.grid, self.rows or slice(None),
                       self.nearest)

    def __repr__(self) -> str:
        return (f"SkinField({'x'.join(map(str, self.grid.shape))} voxels of "
                f"{self.grid.step_mm:g} mm, {int(self.fixed.sum())} fixed, "
                f"{int(self.domain.sum())} in the domain)")


def skin_field(reference: ReferenceAnatomy, eroded_target: Surface, params: TransferParams,
               *, overlap: NDArray | None = None, band_mm: tuple | None = None,
               eroded_reference: Surface | None = None) -> SkinField:
    """The harmonic field moving the reference's eroded skin onto the target's.

    ``eroded_target`` is the eroded registered reference skin (same vertices as the
    reference's skin, on the target); ``overlap`` marks the reference skin vertices that lie
    on the target's skin (all by default). Only their triangles fix the field, and the domain
    is the reference's interior over the heights they span (a target cut by its field of view
    transfers that band; the cut faces carry no flux); parts of the domain that no fixed voxel
    reaches (a reference's arms beside a target scanned without them) are left out. Outside
    the domain the field takes its nearest value. ``band_mm`` (low, high), the heights in
    the reference's frame that the target's field of view covers, bounds the band further.
    The field is solved on the slab of the reference's box over that band (a few voxels
    beyond), and given on the whole box.
    """
    from scipy import ndimage

    params = params.with_defaults()
    eroded_ref = eroded_reference or reference_eroded_skin(reference, params)
    disp_v = eroded_target.points_ras_mm - eroded_ref.points_ras_mm
    overlap = np.ones(eroded_ref.n_points, bool) if overlap is None else np.asarray(overlap)
    grid = Grid.around(reference.skin.points_ras_mm, params.grid_mm, params.margin_mm)
    # the reference's eroded skin where it meets the target, sampled finer than the voxels,
    # carrying the displacement
    if band_mm is not None:
        height = reference.skin.points_ras_mm[:, 2]
        overlap = overlap & (height >= band_mm[0]) & (height <= band_mm[1])
    faces_ok = overlap[eroded_ref.faces].all(axis=1)
    if faces_ok.sum() < 10:
        raise ValueError("the registered reference skin does not overlap the target's")
    part = Surface(eroded_ref.points_ras_mm, eroded_ref.faces[faces_ok])
    pts, face, bary = surface_samples(part, 0.5 * params.grid_mm)
    values = np.einsum("nk,nkc->nc", bary, disp_v[part.faces[face]])
    # the field is solved on the slab of the grid that the samples span (two voxels beyond,
    # so that the pieces joined below are those of the whole grid; its first slice on the
    # solver's block lattice, so that the solution is the whole grid's to the bit); the
    # reference's interior is voxelized on the whole grid (kept for the next target) and cut
    # to it. The fields are on the whole grid (:meth:`SkinField.spread`)
    whole = grid
    grid, rows = whole.slab(pts[:, 2].min() - 2 * params.grid_mm,
                            pts[:, 2].max() + 2 * params.grid_mm, align=_SOLVER_BLOCKS)
    fixed, fixed_values = _splat(grid, pts, values)
    domain = np.ascontiguousarray(voxelize(eroded_ref, whole.affine, whole.shape)[:, :, rows])
    # the band of heights the overlap spans
    z = grid.affine[2, 3] + grid.affine[2, 2] * np.arange(grid.shape[2])
    lo, hi = np.percentile(pts[:, 2], [1, 99])  # a few stray matches do not widen the band
    domain[:, :, (z < lo) | (z > hi)] = False
    # keep the pieces that touch fixed voxels
    pieces, _ = ndimage.label(domain | fixed)
    keep = np.zeros(pieces.max() + 1, bool)
    keep[np.unique(pieces[fixed])] = True
    keep[0] = False
    domain = keep[pieces]
    res = harmonic_fill(fixed_values, fixed, domain, (params.grid_mm,) * 3,
                        params=params.harmonic)
    whole_domain = np.zeros(whole.shape, bool)
    whole_domain[:, :, rows] = domain
    nearest = nearest_in(whole_domain)
    report = {"unknowns": res.unknowns, "iterations": res.iterations,
              "error_estimate_mm": res.error_estimate, "seconds": sum(res.seconds.values()),
              "unreached_voxels": res.unreached,
              "grid_shape": list(whole.shape), "solved_shape": list(grid.shape),
              "grid_mm": params.grid_mm,
              "fixed_voxels": int(fixed.sum()), "domain_voxels": int(domain.sum())}
    return SkinField(_spread(res.values, domain, whole, rows, nearest), grid, fixed & domain,
                     fixed_values, domain, report, nearest, whole, rows)


def _spread(values: NDArray, domain: NDArray[np.bool_], whole: Grid, rows: slice,
            nearest: NDArray | None) -> DisplacementField:
    """:meth:`SkinField.spread`: ``values`` and ``domain`` on the slab ``rows`` of ``whole``,
    extended over it by ``nearest`` (:func:`nearest_in` of the domain on ``whole``)."""
    on_whole = np.zeros(whole.shape, bool)
    on_whole[:, :, rows] = domain
    out = np.zeros(whole.shape + values.shape[3:], np.float32)
    out[:, :, rows] = values
    if nearest is None:
        nearest = nearest_in(on_whole)
    return DisplacementField(Volume(_extend(out, nearest), whole.affine), on_whole)


#: the blocks of the harmonic solver's coarsest levels along an axis (2 x 2 x 2 blocks per
#: level, :func:`~.interpolate.harmonic_fill`'s hierarchy; six levels): a slab that starts on
#: a multiple of it is solved as the whole grid is
_SOLVER_BLOCKS = 64


def nearest_in(domain: NDArray[np.bool_]) -> NDArray[np.int64] | None:
    """For each voxel of the grid, the flat index of the nearest voxel of ``domain``
    (Euclidean, in voxels: the transfer's grids are isotropic); ``None`` where every voxel
    or none is in it."""
    from scipy import ndimage

    if domain.all() or not domain.any():
        return None
    ijk = ndimage.distance_transform_edt(~domain, return_distances=False, return_indices=True)
    flat = np.ravel_multi_index(tuple(ijk), domain.shape)
    return flat.astype(np.int32) if domain.size < 2 ** 31 else flat


def _extend(values: NDArray, nearest: NDArray[np.int64] | None) -> NDArray:
    """Values (I, J, K, ...) outside the domain replaced by those of its nearest voxel
    (``nearest``, from :func:`nearest_in`)."""
    if nearest is None:
        return values
    shape = nearest.shape
    flat = values.reshape(-1, *values.shape[len(shape):])
    return flat[nearest.ravel()].reshape(values.shape)


# =============================================================================================
# 3. bones
# =============================================================================================
def _symmetric_affine(x: NDArray, y: NDArray, plane_ref: Plane, plane_tgt: Plane, *,
                      similarity: bool = False) -> NDArray:
    """The least-squares affine x -> y that maps mirror images about the reference's sagittal
    plane to mirror images about the target's: in frames whose first axis is each plane's
    normal (origin on the plane) the linear part does not mix that axis with the others and
    the translation has no component along it. With ``similarity`` it is moreover a rotation
    about the normal and one scale (a bone keeps its shape)."""
    def frame(plane: Plane) -> NDArray:
        n = plane.normal
        a = np.array([0.0, 0.0, 1.0]) if abs(n[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
        u = np.cross(a, n)
        u /= np.linalg.norm(u)
        v = np.cross(n, u)
        f = np.eye(4)
        f[:3, :3] = np.stack([n, u, v])  # rows: world -> frame
        f[:3, 3] = -f[:3, :3] @ plane.point
        return f

    fr, ft = frame(plane_ref), frame(plane_tgt)
    xl = x @ fr[:3, :3].T + fr[:3, 3]
    yl = y @ ft[:3, :3].T + ft[:3, 3]
    m = np.eye(4)
    if similarity:
        xm, ym = xl[:, 1:].mean(0), yl[:, 1:].mean(0)
        xc, yc = xl[:, 1:] - xm, yl[:, 1:] - ym
        u, _, vt = np.linalg.svd(yc.T @ xc)
        r = u @ np.diag([1.0, np.sign(np.linalg.det(u @ vt)) or 1.0]) @ vt
        scale = ((xl[:, 0] @ yl[:, 0] + np.sum(yc * (xc @ r.T)))
                 / max(xl[:, 0] @ xl[:, 0] + np.sum(xc ** 2), 1e-12))
        m[0, 0] = scale
        m[1:3, 1:3] = scale * r
        m[1:3, 3] = ym - scale * r @ xm
        return np.linalg.inv(ft) @ m @ fr
    m[0, 0] = (xl[:, 0] @ yl[:, 0]) / max(xl[:, 0] @ xl[:, 0], 1e-12)   # x' = a x
    other = fit_affine(xl[:, 1:], yl[:, 1:]) if len(x) > 3 else np.eye(3)
    m[1:3, 1:3] = other[:2, :2]
    m[1:3, 3] = other[:2, 2]
    return np.linalg.inv(ft) @ m @ fr


@dataclass(frozen=True, eq=False)
class BoneFit:
    """One bone's transform (:func:`fit_bones`): ``affine`` (4x4, reference RAS mm -> target
    RAS mm), the ``model`` fitted (``affine``, ``similarity``, or ``symmetric`` for an axial
    bone kept symmetric about the sagittal plane, ``symmetric-similarity`` with both), the
    ``vertices`` it was fitted on (those in the field's domain) and the RMS distance
    ``residual_mm`` between where the transform and the field put them."""

    name: str
    affine: NDArray[np.float64]
    model: str
    vertices: int
    residual_mm: float

    def apply(self, points_ras_mm: NDArray) -> NDArray[np.float64]:
        return np.asarray(points_ras_mm, float) @ self.affine[:3, :3].T + self.affine[:3, 3]


def fit_bones(reference: ReferenceAnatomy, fld: DisplacementField, params: TransferParams,
              *, target_plane: Plane | None = None) -> dict[str, BoneFit]:
    """One transform per bone (reference RAS -> target RAS), fitted to where ``fld`` moves
    the bone's vertices; axial bones symmetric about the sagittal planes (the target's plane
    is the reference's moved by the field when not given). A bone mostly beyond the field's
    domain gets none (the field moves it)."""
    bones = reference.of_class("bone")
    plane_ref = reference.sagittal_plane
    if target_plane is None and bones:
        # the target's midsagittal plane: the reference's, carried by the field
        p0 = plane_ref.point
        n0 = plane_ref.normal
        moved = fld.warp(np.stack([p0, p0 + 20 * n0, p0 - 20 * n0]))
        target_plane = Plane(moved[0], moved[1] - moved[2])
    similarity = params.bone_model == "similarity"
    out = {}
    for bone in bones:
        x = bone.mesh.points_ras_mm
        inside = _in_domain(fld, x)
        if inside.mean() < 0.5:  # mostly beyond the field's domain: left to the field
            continue
        x = x[inside]
        y = fld.warp(x)
        if bone.axial and params.symmetric_axial:
            m = _symmetric_affine(x, y, plane_ref, target_plane, similarity=similarity)
            model = "symmetric-similarity" if similarity else "symmetric"
        elif similarity:
            m, model = fit_similarity(x, y), "similarity"
        else:
            m, model = fit_affine(x, y), "affine"
        fit = x @ m[:3, :3].T + m[:3, 3]
        residual = float(np.sqrt(np.mean(np.sum((fit - y) ** 2, axis=1))))
        out[bone.name] = BoneFit(bone.name, m, model, int(len(x)), residual)
    return out


def _in_domain(fld: DisplacementField, points: NDArray) -> NDArray[np.bool_]:
    ijk = np.rint((points - fld.affine[:3, 3]) @ np.linalg.inv(fld.affine[:3, :3]).T)
    ijk = ijk.astype(np.int64)
    ok = np.all((ijk >= 0) & (ijk < fld.shape), axis=1)
    out = np.zeros(len(points), bool)
    out[ok] = fld.domain[tuple(ijk[ok].T)]
    return out


# =============================================================================================
# 4. the final field and the warp
# =============================================================================================
@dataclass(frozen=True, eq=False, repr=False)
class FinalField:
    """The final harmonic field (:func:`final_field`): ``field`` fixed on the eroded skin and
    the registered bones, foldovers repaired; ``report`` the solver's and the repair's
    figures."""

    field: DisplacementField
    report: dict

    def __repr__(self) -> str:
        repair = self.report.get("repair", {})
        return (f"FinalField({self.report.get('unknowns')} unknowns, "
                f"{repair.get('folded_voxels_after')} folded voxels left)")


def final_field(reference: ReferenceAnatomy, skin: SkinField, bones: dict[str, BoneFit],
                params: TransferParams, *, initial: DisplacementField | None = None,
                held: Mapping[str, ConstraintFit] | None = None) -> FinalField:
    """Laplace again, fixed on the eroded skin's voxels (``skin``), on every registered
    bone's voxels (their transform's displacement) and on every constrained structure's
    voxels (``held``: the displacement of its fitted vertices, carried inside it by
    :func:`~.constraints.displacement_inside`); then foldovers repaired
    (:func:`_release_folds`)."""
    from scipy import ndimage

    params = params.with_defaults()
    grid, domain = skin.grid, skin.domain
    # each structure voxelized on the whole grid (as every structure is, and kept so) and cut
    # to the slab solved
    whole, rows = skin.whole or grid, skin.rows or slice(None)
    fixed = skin.fixed.copy()
    values = skin.fixed_values.copy()
    for name, fit in bones.items():
        inside = voxelize(reference.structure(name).mesh, whole.affine, whole.shape)
        flat = np.flatnonzero(inside[:, :, rows])
        c = grid.centres(flat)
        values.reshape(-1, 3)[flat] = fit.apply(c) - c
        fixed.ravel()[flat] = True
    for name, fit in (held or {}).items():
        # the voxels inside it, less its rim (two held structures side by side, or one
        # beside the eroded skin, would meet voxel to voxel, each with its own displacement:
        # a fold), unless that leaves too little of a thin one
        mesh = reference.structure(name).mesh
        inside = voxelize(mesh, whole.affine, whole.shape, centres=True)
        core = np.zeros_like(inside)
        box = mask_box(inside, 1)           # the erosion of the whole grid, on the box
        if box is not None:
            core[box] = ndimage.binary_erosion(inside[box])
        flat = np.flatnonzero((core if core.sum() >= 0.3 * inside.sum() else inside)
                              [:, :, rows])
        c = grid.centres(flat)
        values.reshape(-1, 3)[flat] = displacement_inside(mesh, fit.points, c)
        fixed.ravel()[flat] = True
    fixed &= domain
    res = harmonic_fill(values, fixed, domain, (params.grid_mm,) * 3, params=params.harmonic,
                        initial=None if initial is None
                        else initial.displacement.data[:, :, rows])
    report = {"unknowns": res.unknowns, "iterations": res.iterations,
              "error_estimate_mm": res.error_estimate, "seconds": sum(res.seconds.values()),
              "unreached_voxels": res.unreached}
    filled, repair = _release_folds(res.values, values, fixed, domain, grid, params)
    report["repair"] = repair
    return FinalField(skin.spread(filled), report)


#: how far (voxels) past the voxels it frees a repair round solves again, and the largest share
#: of the domain it solves so (:func:`_release_folds`)
_REPAIR_MARGIN = 16
_REPAIR_LOCAL_SHARE = 0.1


def _release_folds(filled: NDArray, values: NDArray, fixed: NDArray, domain: NDArray,
                   grid: Grid, params: TransferParams) -> tuple[NDArray, dict]:
    """Repair foldovers of a harmonic field by releasing constraints.

    Laplace's equation fills a domain smoothly, so the voxels where the field folds
    (Jacobian determinant <= 0) lie on or next to its fixed voxels: two sheets of the eroded
    skin within a voxel of each other that move apart, or a registered bone against the skin.
    Each round frees the fixed voxels within ``round`` voxels of a fold: the constraint there
    becomes the average of its neighbours. Up to ``params.repair_rounds`` rounds; the report
    says how many voxels were freed and the foldovers before and after, and what is left is
    reported by the caller, not hidden.

    Where the voxels within :data:`_REPAIR_MARGIN` of those a round frees are a small part of
    the domain (:data:`_REPAIR_LOCAL_SHARE`), the round solves again only there, the rest held
    as it is: freeing a constraint moves the field little farther away (on the demo's phantom
    at most 0.9 mm beyond 8 voxels, 0.19 beyond 16). Once the rounds have said which voxels to
    free, the whole domain is solved again with them free, so the field returned is the
    harmonic fill of its own constraints and the foldovers counted are that field's; where
    some remain, the rounds left go on over the whole domain. Where the folds are many (the
    CT torso's: 2359 voxels, the margin 59 % of the domain) every round is over the whole
    domain, as before. The demo's phantom (85 folded voxels, four rounds, 7 % of the domain):
    7.9 s solving the whole domain each round, 3.8 s so, the same 373 voxels freed and the
    fields within 0.004 mm.
    """
    from scipy import ndimage

    where = np.flatnonzero(domain)
    spacing = (params.grid_mm,) * 3
    budget = _REPAIR_LOCAL_SHARE * len(where)

    def folds(v):
        out = np.zeros(domain.shape, bool)
        out.ravel()[where[domain_jacobian(v, domain, grid.affine) <= 0]] = True
        return out

    def whole(v):
        return harmonic_fill(values, fixed, domain, spacing, params=params.harmonic,
                             initial=v).values

    def local(v, region):
        """``v`` solved again near ``region``; None where that is no small part."""
        box = mask_box(region, _REPAIR_MARGIN + 1)
        if box is None:
            return v
        near = ndimage.binary_dilation(region[box], iterations=_REPAIR_MARGIN) & domain[box]
        if near.sum() > budget:
            return None
        out = v.copy()
        out[box] = harmonic_fill(v[box], (fixed[box] | ~near) & domain[box], domain[box],
                                 spacing, params=params.harmonic, initial=v[box]).values
        return out

    bad = folds(filled)
    report = {"folded_voxels_before": int(bad.sum()), "released_voxels": 0, "rounds": 0}
    fixed = fixed.copy()
    exact = True                 # whether ``filled`` is the whole domain's fill of ``fixed``
    near_only = True
    for r in range(params.repair_rounds):
        if not bad.any():
            if exact:
                break
            filled, exact = whole(filled), True     # the rounds' choice, over the whole domain
            near_only = False
            bad = folds(filled)
            if not bad.any():
                break
        region = ndimage.binary_dilation(bad, iterations=r + 1) & fixed
        fixed &= ~region
        report["released_voxels"] += int(region.sum())
        report["rounds"] = r + 1
        near = local(filled, region) if near_only else None
        if near is None:
            filled, exact = whole(filled), True
        else:
            filled, exact = near, False
        bad = folds(filled)
    if not exact:
        filled = whole(filled)
        bad = folds(filled)
    report["folded_voxels_after"] = int(bad.sum())
    return filled, report


def warp_anatomy(reference: ReferenceAnatomy, fld: DisplacementField,
                 bones: dict[str, BoneFit] | None = None, *,
                 held: Mapping[str, ConstraintFit] | None = None) -> tuple[Structure, ...]:
    """Every structure of the reference moved into the target: constrained ones (``held``)
    to their fitted vertices, bones with registered transforms by them, everything else
    through the field."""
    out = []
    for s in reference.structures:
        if held and s.name in held:
            mesh = s.mesh.with_points(held[s.name].points)
        elif bones and s.name in bones:
            m = bones[s.name].affine
            pts = s.mesh.points_ras_mm @ m[:3, :3].T + m[:3, 3]
            faces = s.mesh.faces if np.linalg.det(m[:3, :3]) > 0 else s.mesh.faces[:, ::-1]
            mesh = Surface(pts, faces, s.mesh.point_data)
        else:
            mesh = s.mesh.with_points(fld.warp(s.mesh.points_ras_mm))
        out.append(Structure(s.name, s.tissue_class, mesh, side=s.side, mirror=s.mirror,
                             axial=s.axial, label=s.label))
    return tuple(out)


# =============================================================================================
# the chain
# =============================================================================================
def _reference_band(registration) -> tuple[float, float]:
    """The heights (reference frame) of the target's field of view: its box's corners taken
    back through the registration's global affine."""
    lo, hi = np.asarray(registration.subject_bounds_ras_mm, float)
    corners = np.array(np.meshgrid(*zip(lo, hi), indexing="ij")).reshape(3, -1).T
    m = np.asarray(registration.global_affine, float)
    back = (corners - m[:3, 3]) @ np.linalg.inv(m[:3, :3]).T
    return float(back[:, 2].min()), float(back[:, 2].max())


@dataclass(frozen=True, repr=False)
class TransferResult:
    """The transfer (:func:`transfer`).

    Attributes
    ----------
    anatomy : ReferenceAnatomy
        The reference's structures in the target (RAS mm); its skin is the registered
        reference skin, its ``surfaces["eroded_skin"]`` the eroded one.
    eroded_skin : Surface
        The registered reference skin moved inward by the fat and the skin.
    erosion : dict
        The eroded skin's checks (turned-over triangles, vertices past the medial axis).
    skin_field : SkinField
        The first field (eroded skins only).
    final : FinalField
        The final field (eroded skin and registered bones).
    bones : dict of str to BoneFit
        The registered bones' transforms (a constrained bone's is among ``constraints``).
    diagnostics : dict
        For people and JSON: the erosion, both solves, the foldovers of both fields.
    timings : dict
        Seconds per step.
    constraints : dict of str to ConstraintFit
        The constrained structures' fits onto their labels.
    """

    anatomy: ReferenceAnatomy
    eroded_skin: Surface
    erosion: dict
    skin_field: SkinField
    final: FinalField
    bones: dict
    diagnostics: dict
    timings: dict
    constraints: dict = field(default_factory=dict)

    @property
    def field(self) -> DisplacementField:
        """The final displacement field."""
        return self.final.field

    @property
    def bone_affines(self) -> dict[str, NDArray]:
        """Each registered bone's 4x4 affine (reference RAS mm -> target RAS mm)."""
        return {name: fit.affine for name, fit in self.bones.items()}

    def __repr__(self) -> str:
        f = self.diagnostics.get("foldovers", {})
        return (f"TransferResult({len(self.anatomy.structures)} structures, "
                f"{len(self.bones)} registered bones, Jacobian min "
                f"{f.get('jacobian_min')}, {sum(self.timings.values()):.1f} s)")


def transfer(reference: ReferenceAnatomy, registration, fatmap, params: TransferParams | None
             = None, *, forest=None,
             constraints: Mapping[str, ConstraintTarget] | None = None,
             constraint_params: ConstraintParams | None = None,
             scan_bone: tuple[NDArray, NDArray] | None = None) -> TransferResult:
    """Transfer ``reference`` into the target its skin was registered onto.

    Parameters
    ----------
    reference : ReferenceAnatomy
    registration : SkinRegistration
        The reference skin registered onto the target skin (:func:`~.register.register_skin`).
    fatmap : FatMap
        The target's fat thickness in the reference's (u,v) space.
    params : TransferParams
        ``None`` fields take :meth:`TransferParams.with_defaults`
        (:func:`mri_anatomy.pipeline.run` sets them from the scan).
    forest : ThicknessForest, optional
        A scan target's forest of shortest paths, which the erosion follows with
        ``params.erosion="forest"`` (:func:`erode_along_forest`); else it follows smoothed
        inward normals (:func:`erode_skin`).
    constraints : mapping of str to ConstraintTarget, optional
        Structures the subject's own labels show (:func:`~.constraints.constraint_targets`).
        Each is fitted onto its label from where the first field (a bone: its affine fit)
        puts it (:func:`~.constraints.fit_constraint`, with ``constraint_params``) and held
        as a boundary of the final field; where bones are constrained, the others are fitted
        to a field that holds those already, so that they follow them.
    scan_bone : (mask, affine), optional
        The target scan's own bone (:func:`~.constraints.ct_bone_mask`): every bone that
        ``constraints`` does not name is held to its part of it, where it has one
        (:func:`~.constraints.bone_targets`, from where its affine fit, or the first field
        for a bone the field of view cuts, puts it).
    """
    params = (params or TransferParams()).with_defaults()
    if params.erosion == "forest" and forest is None:
        raise ValueError("erosion='forest' needs the target scan's forest (forest=...); a "
                         "target known by its skin mesh alone is eroded along normals")
    t = {}
    t0 = time.perf_counter()
    uv = np.asarray(reference.skin.point_data["uv"])
    depth = erosion_depth(fatmap, uv, params.skin_mm)
    overlap = registration.overlap
    if params.erosion == "forest":
        eroded, erosion = erode_along_forest(registration.deformed, depth, forest,
                                             normal_smoothing=params.normal_smoothing,
                                             where=overlap)
    else:
        eroded, erosion = erode_skin(registration.deformed, depth,
                                     normal_smoothing=params.normal_smoothing, where=overlap)
    t["erode_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    first = skin_field(reference, eroded, params, overlap=overlap,
                       band_mm=_reference_band(registration))
    t["skin_field_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    bones = fit_bones(reference, first.field, params) if params.register_bones else {}
    t["bones_s"] = time.perf_counter() - t0
    fits: dict[str, ConstraintFit] = {}
    refused: dict[str, str] = {}
    constraints = dict(constraints or {})
    if scan_bone is not None:
        t0 = time.perf_counter()
        # every bone not named by a label: from its affine fit, or where the field puts it
        # (a bone the field of view cuts has none)
        starts = {}
        for bone in reference.of_class("bone"):
            if bone.name in constraints:
                continue
            x = bone.mesh.points_ras_mm
            starts[bone.name] = bone.mesh.with_points(
                bones[bone.name].apply(x) if bone.name in bones else first.field.warp(x))
        found, found_starts = bone_targets(scan_bone[0], scan_bone[1], starts,
                                           constraint_params, anchors=set(bones))
        constraints.update(found)
        t["scan_bone_s"] = time.perf_counter() - t0
    else:
        found_starts = {}
    if constraints:
        t0 = time.perf_counter()
        owns = {}
        for name in constraints:
            x = reference.structure(name).mesh.points_ras_mm
            owns[name] = bones[name].apply(x) if name in bones else first.field.warp(x)

        def fitted(name):
            return fit_constraint(reference.structure(name).mesh,
                                  found_starts.get(name, owns[name]), constraints[name],
                                  constraint_params)

        # each structure's fit is its own: on every core
        for name, fit in zip(constraints, thread_map(fitted, constraints)):
            own = owns[name]
            if fit.residual_mm > (constraint_params or ConstraintParams()).max_residual_mm:
                refused[name] = (f"fit residual {fit.residual_mm:.1f} mm (coverage "
                                 f"{fit.coverage:.0%}): not held")
                continue
            fits[name] = dataclasses.replace(
                fit, shift_mm=tuple(float(v) for v in fit.points.mean(0) - own.mean(0)))
        t["constraints_s"] = time.perf_counter() - t0
        held_bones = {n: f for n, f in fits.items()
                      if reference.structure(n).tissue_class == "bone"}
        if params.register_bones and held_bones:
            # the other bones fitted again, to a field that holds the constrained bones (a
            # constrained organ moves the organs around it, not the skeleton)
            t0 = time.perf_counter()
            held = final_field(reference, first, {}, dataclasses.replace(params, repair_rounds=0),
                               initial=first.field, held=held_bones)
            bones = {n: b for n, b in fit_bones(reference, held.field, params).items()
                     if n not in fits}
            t["bones_s"] += time.perf_counter() - t0
    t0 = time.perf_counter()
    if bones or fits:
        final = final_field(reference, first, bones, params, initial=first.field, held=fits)
    else:
        final = FinalField(first.field, first.report)
    t["final_field_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    structures = warp_anatomy(reference, final.field, bones, held=fits)
    kept_out = {}
    if fits and (constraint_params or ConstraintParams()).keep_out:
        structures, kept_out = keep_out(structures, {n: constraints[n] for n in fits})
    t["warp_s"] = time.perf_counter() - t0
    moved_plane = final.field.warp(np.stack([reference.sagittal_plane.point,
                                             reference.sagittal_plane.point
                                             + 20 * reference.sagittal_plane.normal]))
    anatomy = ReferenceAnatomy(
        f"{reference.name} -> target", registration.deformed, structures,
        Plane(moved_plane[0], moved_plane[1] - moved_plane[0]),
        surfaces={"eroded_skin": eroded}, provenance={"transferred_from": reference.name},
        licence=reference.licence)
    diagnostics = {"erosion": erosion, "skin_field": first.report, "final_field": final.report,
                   "foldovers": final.field.foldovers(),
                   "foldovers_skin_field": first.field.foldovers()}
    if fits or refused:
        t0 = time.perf_counter()
        diagnostics["constraints"] = {
            "structures": {n: f.to_dict() for n, f in fits.items()}, "refused": refused,
            "overlap": overlap_report(structures, {n: constraints[n] for n in fits}),
            "moved_out_vertices": kept_out}
        t["overlap_s"] = time.perf_counter() - t0
    return TransferResult(anatomy, eroded, erosion, first, final, bones, diagnostics, t,
                          constraints=fits)


# =============================================================================================
# what the transfer gives beyond the meshes
# =============================================================================================
def anatomy_labels(structures, affine, shape) -> LabelVolume:
    """The structures voxelized on a grid: soft tissue and organs first, bones last (they win
    where meshes overlap); ids from the structures' labels when they have them."""
    order = sorted(structures, key=lambda s: (s.tissue_class == "bone", s.name))
    data = np.zeros(shape, np.int16)
    names = {0: "background"}
    used = {int(s.label) for s in structures if s.label}
    next_id = max(used, default=0) + 1
    # each structure's voxels on its own box of the grid, not as a mask of the whole grid
    insides = thread_imap(lambda s: voxelize_box(s.mesh, affine, shape, centres=True), order)
    for s, (box, inside) in zip(order, insides):
        sid = int(s.label) if s.label else next_id
        if not s.label:
            next_id += 1
        if box is not None:
            data[box][inside] = sid
            names[sid] = s.name
    present = np.bincount(data.ravel(), minlength=max(names) + 1) > 0
    return LabelVolume(data, affine, {i: n for i, n in names.items() if i == 0 or present[i]})


def _straightness(structure) -> float:
    """RMS distance (mm) of a bone's vertices from its principal axis: bending shows as growth
    over the reference's."""
    p = structure.mesh.points_ras_mm
    c = p - p.mean(0)
    axis = np.linalg.eigh(c.T @ c)[1][:, -1]
    return float(np.sqrt(np.mean(np.sum((c - np.outer(c @ axis, axis)) ** 2, axis=1))))


def transfer_checks(reference: ReferenceAnatomy, result: TransferResult, *,
                    body: LabelVolume | None = None) -> dict:
    """What the transfer did to the anatomical rules: per-bone straightness (RMS off-axis
    spread, before and after), the trunk's symmetry residual, structures outside the skin."""
    out = dict(result.diagnostics)
    bones = {}
    for s in result.anatomy.of_class("bone"):
        bones[s.name] = {"registered": s.name in result.bones,
                         "off_axis_rms_mm": _straightness(s),
                         "reference_off_axis_rms_mm": _straightness(reference.structure(s.name))}
    out["bones"] = bones
    plane = result.anatomy.sagittal_plane
    axial = [s for s in result.anatomy.structures if s.axial]
    if axial:
        res = [float(closest_points(s.mesh, plane.reflect(s.mesh.points_ras_mm)).distance.mean())
               for s in axial]
        out["axial_symmetry_residual_mm"] = float(np.mean(res))
    if body is not None:
        inv = np.linalg.inv(body.affine)
        outside = {}
        for s in result.anatomy.structures:
            ijk = np.rint(s.mesh.points_ras_mm @ inv[:3, :3].T + inv[:3, 3]).astype(int)
            ok = np.all((ijk >= 0) & (ijk < body.shape), axis=1)
            if ok.any():
                share = 1.0 - float((body.data[tuple(ijk[ok].T)] > 0).mean())
                if share > 0.01:
                    outside[s.name] = share
        out["structures_outside_skin"] = outside
    return out
