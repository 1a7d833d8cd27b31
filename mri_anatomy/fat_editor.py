"""The fat editor (paper, section 6): bounded biharmonic weights from the bones, and fat maps as
their linear combination with one parameter per bone.

For a character with no scan, an artist sets the fat around each bone with a few numbers and
the editor spreads them smoothly over the skin. As the paper does (after Jacobson et al. 2011
and Kavan & Sorkine 2012), the target's interior is voxelised on a regular grid, the bones
(the transferred ones, or any handles a user adds: a point or a segment with a name) fix the
weights on their voxels (1 for the bone's own weight, 0 for the others), and each weight
minimises the biharmonic energy ``½ wᵀ L M⁻¹ L w`` (``L`` the grid's Laplacian with no flux
through the body's surface, ``M`` the voxels' volumes) subject to ``0 <= w <= 1``.

Solver. The bounds make each weight a convex quadratic programme; it is solved by ADMM
(splitting ``w = z`` with ``z`` in the box), whose linear step ``(Q + ρI) x = b`` is the same
for every bone and every iteration: one sparse factorisation serves all of them, and all
bones are solved together. The weights are then divided by their sum at every voxel (the
partition of unity, as Jacobson et al. normalise). ``WeightsParams.bounded=False`` gives the
unbounded biharmonic weights (one solve; they sum to one by themselves but dip below 0).

Reading them on the skin: each skin vertex takes the inverse-distance mean of the nearest
domain voxels' weights. A fat map is then ``t(x) = d(x) · Σ_j w_j(x) p_j`` with ``d(x)`` the
distance from the skin vertex to the nearest bone surface and ``p_j`` the bone's parameter as
a fraction of it (the paper's "0.4 for the pelvis and sacrum, 0 for the skull"), or, with
``unit: mm``, ``t(x) = Σ_j w_j(x) p_j`` in millimetres. The result is a
:class:`~mri_anatomy.fatmap.FatMap` in the reference's (u,v) space. Baking is linear, so each
bone's term is baked once into a texture and a parameter change recombines textures (a few
milliseconds), not vertices.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import os
import re
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy import ndimage
from scipy.sparse.linalg import splu
from scipy.spatial import cKDTree

from .config import load_params
from .errors import InputError
from .fatmap import FatMap, bake_fatmap
from .mesh_ops import voxelize
from .result import FatEditResult
from .surface import Surface

__all__ = ["BONE_GROUPS", "EditorOptions", "EditorParams", "FatWeights", "Handle",
           "WeightsParams", "bone_handles", "bounded_biharmonic_weights", "edit_fat",
           "edit_fatmap", "fat_weights", "load_editor_params"]

#: Default handles: the reference's bones grouped by region (one weight per group), by name
#: patterns of the phantom, TotalSegmentator and BodyParts3D.
BONE_GROUPS = {
    "skull": r"skull|mandible|cranium",
    "spine_cervical": r"vertebrae_C|vert_cervical|atlas|axis",
    "spine_thoracic": r"vertebrae_T|vert_thoracic",
    "spine_lumbar": r"vertebrae_L|vert_lumbar",
    "sacrum": r"sacrum|coccyx",
    "pelvis": r"hip|pelvis|ilium|ischium|pubis",
    "sternum": r"sternum",
    "ribs_left": r"rib.*(left|_L\b|_L$)|costal.*_L",
    "ribs_right": r"rib.*(right|_R\b|_R$)|costal.*_R",
    "shoulder_left": r"(clavic|scapul).*(left|_L\b|_L$)",
    "shoulder_right": r"(clavic|scapul).*(right|_R\b|_R$)",
    "arm_left": r"(humerus|radius|ulna).*(left|_L\b|_L$)",
    "arm_right": r"(humerus|radius|ulna).*(right|_R\b|_R$)",
    "hand_left": r"(hand|carpal|phalan).*(left|_L\b|_L$)",
    "hand_right": r"(hand|carpal|phalan).*(right|_R\b|_R$)",
    "thigh_left": r"(femur|patella).*(left|_L\b|_L$)",
    "thigh_right": r"(femur|patella).*(right|_R\b|_R$)",
    "leg_left": r"(tibia|fibula).*(left|_L\b|_L$)",
    "leg_right": r"(tibia|fibula).*(right|_R\b|_R$)",
    "foot_left": r"(foot|tarsal|calcane|talus).*(left|_L\b|_L$)",
    "foot_right": r"(foot|tarsal|calcane|talus).*(right|_R\b|_R$)",
}


@dataclass(frozen=True)
class Handle:
    """A handle of the weights: a named set of points (RAS mm) inside the body whose voxels the
    weight is fixed on; a bone's surface points, or a fictional bone (a point, or a segment
    sampled along its length)."""

    name: str
    points_ras_mm: NDArray

    @classmethod
    def segment(cls, name: str, a, b, *, step_mm: float = 2.0) -> "Handle":
        a, b = np.asarray(a, float), np.asarray(b, float)
        n = max(int(np.ceil(np.linalg.norm(b - a) / step_mm)), 1) + 1
        return cls(name, a + np.linspace(0.0, 1.0, n)[:, None] * (b - a))

    @classmethod
    def point(cls, name: str, p) -> "Handle":
        return cls(name, np.asarray(p, float).reshape(1, 3))


def bone_handles(bones, *, groups: Mapping[str, str] | None = BONE_GROUPS) -> list[Handle]:
    """Handles from bone structures (objects with ``name`` and ``mesh``): one per group of
    ``groups`` (name -> regular expression on bone names; bones no group matches keep their
    own handle), or one per bone when ``groups`` is None."""
    members: dict[str, list] = {}
    for bone in bones:
        key = bone.name
        if groups:
            for group, pattern in groups.items():
                if re.search(pattern, bone.name, flags=re.IGNORECASE):
                    key = group
                    break
        members.setdefault(key, []).append(bone.mesh.points_ras_mm)
    return [Handle(k, np.vstack(v)) for k, v in members.items()]


@dataclass(frozen=True)
class WeightsParams:
    """Parameters of :func:`fat_weights`.

    Parameters
    ----------
    grid_mm : float
        Voxel size of the grid the weights are solved on.
    bounded : bool
        Impose ``0 <= w <= 1`` (ADMM); else the unbounded biharmonic weights.
    iterations : int
        ADMM iterations at most.
    tol : float
        ADMM stops when the largest change of a weight and the largest bound violation of
        the linear step are both below it.
    neighbours : int
        Domain voxels averaged (inverse distance) to read a weight at a skin vertex.
    texture_size : int
        Texels per side of the fat maps.
    max_depth_mm : float
        The skin-to-bone depth the fractions multiply is capped here (a skin far from every
        handle, such as a limb whose bones were not transferred, would otherwise get a depth
        that means nothing).
    """

    grid_mm: float = 12.0
    bounded: bool = True
    iterations: int = 300
    tol: float = 1e-3
    neighbours: int = 8
    texture_size: int = 512
    max_depth_mm: float = 80.0

    def __post_init__(self):
        if not self.max_depth_mm > 0:
            raise ValueError(f"max_depth_mm must be positive, got {self.max_depth_mm}")
        if not self.grid_mm > 0:
            raise ValueError(f"grid_mm must be positive, got {self.grid_mm}")
        if self.iterations < 1 or self.neighbours < 1 or self.texture_size < 2:
            raise ValueError("iterations and neighbours must be >= 1, texture_size >= 2")
        if not self.tol > 0:
            raise ValueError(f"tol must be positive, got {self.tol}")


def _grid_laplacian(domain: NDArray[np.bool_], h: float) -> sp.csr_matrix:
    """The graph Laplacian (positive semi-definite) over the domain voxels, 6 neighbours,
    ``1/h²``; no flux to voxels outside."""
    idx = np.flatnonzero(domain)
    number = np.full(domain.size, -1, np.int64)
    number[idx] = np.arange(len(idx))
    rows, cols = [], []
    coords = np.unravel_index(idx, domain.shape)
    strides = np.array([domain.shape[1] * domain.shape[2], domain.shape[2], 1])
    for axis in range(3):
        ok = coords[axis] + 1 < domain.shape[axis]
        nb = number[idx[ok] + strides[axis]]
        keep = nb >= 0
        rows.append(np.arange(len(idx))[ok][keep])
        cols.append(nb[keep])
    r = np.concatenate(rows)
    c = np.concatenate(cols)
    n = len(idx)
    adj = sp.coo_matrix((np.ones(len(r)), (r, c)), shape=(n, n)).tocsr()
    adj = adj + adj.T
    degree = np.asarray(adj.sum(axis=1)).ravel()
    return ((sp.diags(degree) - adj) / h ** 2).tocsr()


def bounded_biharmonic_weights(domain: NDArray[np.bool_], handles: Sequence[NDArray[np.bool_]],
                               h: float, *, bounded: bool = True, iterations: int = 300,
                               tol: float = 1e-3, normalise: bool = True
                               ) -> tuple[NDArray, dict]:
    """Weights (n_domain_voxels, n_handles), in ``np.flatnonzero(domain)`` order, of handles
    given as voxel masks (each within ``domain``, disjoint); see the module's docstring.
    Returns the weights and a report (iterations, largest bound violation before
    normalising, seconds)."""
    t0 = time.perf_counter()
    idx = np.flatnonzero(domain)
    n, k = len(idx), len(handles)
    owner = np.full(domain.size, -1, np.int64)
    for j, m in enumerate(handles):
        cells = np.flatnonzero(np.asarray(m) & domain)
        if not len(cells):
            raise ValueError(f"handle {j} has no voxel in the domain")
        if (owner[cells] >= 0).any():
            raise ValueError(f"handle {j} overlaps another handle")
        owner[cells] = j
    own = owner[idx]
    fixed = own >= 0
    free = ~fixed
    lap = _grid_laplacian(domain, h)
    # L^T M^-1 L with M = h^3 I; a constant factor does not move the minimum: scaled to O(1)
    q = (lap.T @ lap).tocsr() * h ** 4
    qff = q[free][:, free].tocsc()
    qfc = q[free][:, fixed]
    bc = np.zeros((int(fixed.sum()), k))
    bc[np.arange(len(bc)), own[fixed]] = 1.0
    rhs = -(qfc @ bc)                              # (n_free, k)
    report = {"unknowns": int(free.sum()), "handles": k}
    if not bounded:
        w_free = splu(qff).solve(rhs)
        report["iterations"] = 0
    else:
        # ρ of the order of Q's diagonal: (Q + ρI) is then well conditioned (its spectrum
        # lies within [ρ, λmax + ρ], a few units wide), so a few conjugate-gradient steps
        # from the last iterate solve each linear step; the smooth part of the answer comes
        # from the unbounded weights, solved exactly once, that the iterations start from
        rho = float(qff.diagonal().mean())
        a = (qff + rho * sp.identity(qff.shape[0], format="csc")).tocsr()
        x = splu(qff).solve(rhs)
        z = np.clip(x, 0.0, 1.0)
        u = np.zeros_like(z)
        it = 0
        for it in range(1, iterations + 1):
            x = _cg(a, rhs + rho * (z - u), x, tol=0.1 * tol)
            z_new = np.clip(x + u, 0.0, 1.0)
            u += x - z_new
            change = float(np.abs(z_new - z).max())
            z = z_new
            if change < tol and float(np.abs(x - z).max()) < tol:
                break
        w_free = z
        report["iterations"] = it
        report["primal_residual"] = float(np.abs(x - z).max())
    weights = np.zeros((n, k))
    weights[fixed] = bc
    weights[free] = w_free
    report["min_before_normalising"] = float(weights.min())
    report["max_before_normalising"] = float(weights.max())
    if not normalise:
        report["seconds"] = time.perf_counter() - t0
        return weights, report
    weights = np.clip(weights, 0.0, None)
    total = weights.sum(axis=1, keepdims=True)
    weights /= np.where(total > 0, total, 1.0)
    report["seconds"] = time.perf_counter() - t0
    return weights, report


def _cg(a: sp.csr_matrix, b: NDArray, x: NDArray, *, tol: float, max_iter: int = 50
        ) -> NDArray:
    """Conjugate gradients on every column of ``b`` at once (``a`` symmetric positive
    definite), from ``x``, until each column's largest residual is below ``tol``."""
    x = x.copy()
    r = b - a @ x
    p = r.copy()
    rr = np.einsum("ij,ij->j", r, r)
    for _ in range(max_iter):
        if np.abs(r).max() < tol:
            break
        ap = a @ p
        alpha = rr / np.maximum(np.einsum("ij,ij->j", p, ap), 1e-300)
        x += alpha * p
        r -= alpha * ap
        rr_new = np.einsum("ij,ij->j", r, r)
        p = r + (rr_new / np.maximum(rr, 1e-300)) * p
        rr = rr_new
    return x


@dataclass(frozen=True, repr=False)
class FatWeights:
    """Precomputed weights of the handles on a skin's vertices, the depth from each vertex to
    the nearest handle surface, and each handle's term baked into the (u,v) texture."""

    names: tuple[str, ...]
    vertex_weights: NDArray        # (V, H), rows sum to 1
    depth_mm: NDArray              # (V,)
    uv: NDArray                    # (V, 2)
    basis_fraction: NDArray        # (H, S, S): bake of depth * w_j
    basis_mm: NDArray              # (H, S, S): bake of w_j
    coverage: NDArray              # (S, S)
    reference: str
    report: dict

    def __repr__(self) -> str:
        return (f"FatWeights({len(self.names)} handles on {len(self.depth_mm)} skin vertices, "
                f"texture {self.coverage.shape[0]}x{self.coverage.shape[1]})")

    def parameters(self, values: Mapping[str, float], *, default: float = 0.0,
                   unused: list | None = None) -> NDArray:
        """The parameter vector from a mapping of handle names or glob patterns (``"hip_*"``,
        ``"*"``) to values; later entries win. A key that matches no handle is an error, or,
        given a list ``unused``, appended to it (a generic parameter file that names a skull
        for a target scanned without one)."""
        p = np.full(len(self.names), float(default))
        for key, value in values.items():
            hit = [i for i, n in enumerate(self.names) if fnmatch.fnmatchcase(n, key)]
            if not hit:
                if unused is None:
                    raise KeyError(f"no handle named or matching {key!r}; handles: "
                                   f"{list(self.names)}")
                unused.append(key)
            p[hit] = float(value)
        return p

    def thickness(self, values: Mapping[str, float] | NDArray, *, unit: str = "fraction"
                  ) -> NDArray:
        """Fat thickness (mm) at every skin vertex for the parameters."""
        p = values if isinstance(values, np.ndarray) else self.parameters(values)
        t = self.vertex_weights @ p
        return t * self.depth_mm if unit == "fraction" else t

    def fatmap(self, values: Mapping[str, float] | NDArray, *, unit: str = "fraction",
               provenance: Mapping | None = None) -> FatMap:
        """The fat map for the parameters: the handles' baked textures recombined."""
        if unit not in ("fraction", "mm"):
            raise ValueError(f"unit must be 'fraction' or 'mm', got {unit!r}")
        p = values if isinstance(values, np.ndarray) else self.parameters(values)
        basis = self.basis_fraction if unit == "fraction" else self.basis_mm
        texture = np.tensordot(p.astype(np.float32), basis, axes=1)
        prov = {"fat_editor": {"parameters": dict(zip(self.names, map(float, p))),
                               "unit": unit, "weights": self.report}, **(provenance or {})}
        return FatMap(np.maximum(texture, 0.0), self.coverage, reference=self.reference,
                      provenance=prov)


def fat_weights(skin: Surface, handles: Sequence[Handle], *, reference: str = "",
                params: WeightsParams | None = None) -> FatWeights:
    """Precompute the editor's weights for ``skin`` (a mesh with ``uv`` point data: the
    reference skin registered onto the target) and ``handles``."""
    params = params or WeightsParams()
    if "uv" not in skin.point_data:
        raise ValueError("the skin has no 'uv' point data (register the reference skin onto "
                         "the target first)")
    if not handles:
        raise ValueError("no handles (bones) to compute weights from")
    t0 = time.perf_counter()
    h = params.grid_mm
    lo = skin.points_ras_mm.min(0) - 2 * h
    hi = skin.points_ras_mm.max(0) + 2 * h
    shape = tuple(int(v) for v in np.ceil((hi - lo) / h).astype(int) + 1)
    affine = np.diag([h, h, h, 1.0])
    affine[:3, 3] = lo
    domain = voxelize(skin, affine, shape, centres=True)
    masks, claimed = [], np.zeros(shape, bool)
    for handle in handles:
        ijk = np.rint((handle.points_ras_mm - lo) / h).astype(np.int64)
        ijk = ijk[np.all((ijk >= 0) & (ijk < shape), axis=1)]
        m = np.zeros(shape, bool)
        m[tuple(ijk.T)] = True
        m &= domain & ~claimed
        if not m.any():   # a handle thinner than a voxel or outside: its nearest domain voxel
            dom_idx = np.argwhere(domain & ~claimed)
            c = (handle.points_ras_mm.mean(0) - lo) / h
            m.ravel()[np.ravel_multi_index(dom_idx[np.argmin(((dom_idx - c) ** 2).sum(1))],
                                           shape)] = True
        claimed |= m
        masks.append(m)
    # pieces of the body that no handle reaches (an arm apart from the trunk whose bones alone
    # were transferred) have no weights: they are left out, and their skin takes the weights
    # of the nearest voxels that have them
    pieces, _ = ndimage.label(domain)
    keep = np.unique(pieces[claimed])
    domain &= np.isin(pieces, keep[keep > 0])
    weights, report = bounded_biharmonic_weights(domain, masks, h, bounded=params.bounded,
                                                 iterations=params.iterations, tol=params.tol)
    t1 = time.perf_counter()
    centres = np.argwhere(domain) * h + lo
    dist, nb = cKDTree(centres).query(skin.points_ras_mm, k=params.neighbours, workers=-1)
    dist = dist.reshape(len(dist), -1)
    nb = nb.reshape(len(nb), -1)
    inv = 1.0 / np.maximum(dist, 1e-6 * h)
    vw = np.einsum("vk,vkh->vh", inv, weights[nb]) / inv.sum(axis=1, keepdims=True)
    vw /= vw.sum(axis=1, keepdims=True)
    all_points = np.vstack([hd.points_ras_mm for hd in handles])
    depth, _ = cKDTree(all_points).query(skin.points_ras_mm, workers=-1)
    depth = np.minimum(depth, params.max_depth_mm)
    t2 = time.perf_counter()
    uv = np.asarray(skin.point_data["uv"], float)
    size = params.texture_size
    frac, mm, coverage = [], [], None
    for j in range(len(handles)):
        a = bake_fatmap(uv, depth * vw[:, j], size=size, reference=reference)
        b = bake_fatmap(uv, vw[:, j], size=size, reference=reference)
        frac.append(a.texture_mm)
        mm.append(b.texture_mm)
        coverage = a.coverage
    t3 = time.perf_counter()
    report.update(grid_shape=list(shape), grid_mm=h, domain_voxels=int(domain.sum()),
                  skin_vertices=skin.n_points,
                  seconds={"weights": t1 - t0, "skin": t2 - t1, "bake": t3 - t2})
    return FatWeights(tuple(hd.name for hd in handles), vw.astype(np.float32),
                      depth.astype(np.float32), uv, np.stack(frac), np.stack(mm), coverage,
                      reference, report)


def edit_fatmap(fatmap: FatMap, weights: FatWeights, scale: Mapping[str, float] | NDArray
                ) -> FatMap:
    """A scan-derived fat map scaled per region: each texel multiplied by ``Σ_j w_j s_j`` (the
    handles' weights in the texture, ``s_j`` the scale of handle ``j``; 1 where not given)."""
    s = scale if isinstance(scale, np.ndarray) else weights.parameters(scale, default=1.0)
    if fatmap.shape != weights.coverage.shape:
        raise ValueError(f"the fat map is {fatmap.shape} texels, the weights "
                         f"{weights.coverage.shape}: bake both at one texture size")
    factor = np.tensordot(s.astype(np.float32), weights.basis_mm, axes=1)
    record = {**fatmap.provenance,
              "fat_editor": {"scale": dict(zip(weights.names, map(float, s)))}}
    return FatMap(fatmap.texture_mm * factor, fatmap.coverage, reference=fatmap.reference,
                  provenance=record, skin_mm=fatmap.skin_mm)


@dataclass(frozen=True)
class EditorOptions:
    """How the editor's parameters read: ``unit`` ``fraction`` (of the skin-to-bone depth) or
    ``mm``; ``groups`` ``default`` (the bones grouped by :data:`BONE_GROUPS`) or ``per_bone``."""

    unit: str = "fraction"
    groups: str = "default"

    def __post_init__(self):
        if self.unit not in ("fraction", "mm"):
            raise ValueError(f"unit must be 'fraction' or 'mm', got {self.unit!r}")
        if self.groups not in ("default", "per_bone"):
            raise ValueError(f"groups must be 'default' or 'per_bone', got {self.groups!r}")


@dataclass(frozen=True)
class EditorParams:
    """An editor parameter file (``sample_configs/fat_editor_*.yaml``).

    Parameters
    ----------
    parameters : dict of str to float
        Handle name or glob pattern -> value >= 0 (later entries win).
    editor : EditorOptions
    handles : dict
        Fictional bones: ``name: [x, y, z]`` (a point) or ``name: [[x, y, z], [x, y, z]]`` (a
        segment), RAS mm.
    weights : WeightsParams
    """

    parameters: dict[str, float] = field(default_factory=dict)
    editor: EditorOptions = field(default_factory=EditorOptions)
    handles: dict[str, tuple[float, ...] | tuple[tuple[float, ...], ...]] = \
        field(default_factory=dict)
    weights: WeightsParams = field(default_factory=WeightsParams)

    def __post_init__(self):
        if not self.parameters:
            raise ValueError("needs a 'parameters:' mapping of bone (or handle) names to "
                             "numbers")
        for k, v in self.parameters.items():
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"parameters: {k!r} must be a number >= 0, got {v!r}")
        for name, value in self.handles.items():
            arr = np.asarray(value, dtype=float)
            if arr.shape not in ((3,), (2, 3)) or not np.isfinite(arr).all():
                raise ValueError(f"handles: {name!r} must be a point [x, y, z] or a segment "
                                 f"[[x, y, z], [x, y, z]] in RAS mm")

    def handle_list(self) -> list[Handle]:
        """The fictional bones as handles."""
        out = []
        for name, value in self.handles.items():
            arr = np.asarray(value, dtype=float)
            out.append(Handle.point(name, arr) if arr.shape == (3,)
                       else Handle.segment(name, arr[0], arr[1]))
        return out


def load_editor_params(path: str | os.PathLike, *, texture_size: int | None = None
                       ) -> EditorParams:
    """Read an editor parameter file (:class:`EditorParams`), strictly (unknown keys, wrong
    types, repeated keys refused naming the file and the key); ``texture_size`` overrides
    ``weights.texture_size``."""
    params = load_params(EditorParams, path)
    if texture_size:
        params = dataclasses.replace(params, weights=dataclasses.replace(
            params.weights, texture_size=int(texture_size)))
    return params


def edit_fat(skin: Surface, bones, params: EditorParams, *, reference: str = "",
             source: str | os.PathLike = "parameters") -> FatEditResult:
    """The fat map that ``params`` set around ``bones`` (structures with ``name`` and
    ``mesh``), on ``skin`` (the reference skin registered onto the target, with its ``uv``):
    the weights (:func:`fat_weights`) combined with the parameters. Parameters that name no
    handle of this target are listed (all of them unknown is an error naming ``source``)."""
    groups = None if params.editor.groups == "per_bone" else BONE_GROUPS
    handles = bone_handles(bones, groups=groups) + params.handle_list()
    fw = fat_weights(skin, handles, reference=reference, params=params.weights)
    unused: list[str] = []
    p = fw.parameters(params.parameters, unused=unused)
    if len(unused) == len(params.parameters):
        raise InputError(source, f"none of its parameters names a handle of this target; "
                                 f"handles: {list(fw.names)}")
    unit = params.editor.unit
    thickness = fw.thickness(p, unit=unit)
    painted = Surface(skin.points_ras_mm, skin.faces,
                      {**skin.point_data, "thickness_mm": thickness.astype(np.float32)})
    notes = [f"{source}: no handle for {unused} in this target (ignored); handles: "
             f"{list(fw.names)}"] if unused else []
    return FatEditResult(fw.fatmap(p, unit=unit), painted, dict(zip(fw.names, map(float, p))),
                         unit, unused, notes, fw.report, reference, params, fw)
