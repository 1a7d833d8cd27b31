"""Skin registration: a reference skin deformed onto a subject's skin (paper, section 4).

Three steps, as the paper does them:

1. an initial alignment: from the two skins' moments, from a search along the body axis for a
   subject whose field of view covers only part of the body, or from the user (a 4x4 transform
   or landmark pairs, since the paper initialises by hand when poses differ);
2. iterative closest points with a global similarity, then a global (regularised) affine;
3. iterative closest points with a smooth as-rigid-as-possible deformation: shape matching
   (Mueller et al. 2005) on overlapping clusters of the reference skin whose radius (the
   stiffness) decreases over the iterations.

Correspondences go both ways (each reference point to its closest subject point, and each
subject point to its closest reference point), point-to-plane, and are rejected when too far,
when the normals disagree, or when they land on the open border of a subject skin cut by the
field of view: such a subject registers its overlapping part only, and the rest of the reference
follows rigidly from its neighbours.

Estimating is apart from applying: :func:`register_skin` returns a :class:`SkinDeformation`
that maps any point near the reference skin; :func:`correspondence` gives every subject point
its reference (u,v) and its reference position.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from .affines import apply_affine, fit_similarity
from .mesh_ops import boundary_vertices, closest_points, kd_workers
from .surface import Surface

__all__ = ["Correspondence", "RegisterParams", "SkinDeformation", "SkinRegistration",
           "correspondence", "initial_alignment", "register_skin"]

INIT_METHODS = ("auto", "moments", "search", "identity", "transform", "landmarks")
#: the initial method recorded when :func:`register_skin` is given a placement's transform
IMAGE_INIT = "image"


@dataclass(frozen=True)
class RegisterParams:
    """Parameters of :func:`register_skin`.

    Parameters
    ----------
    init : {"auto", "moments", "search", "identity", "transform", "landmarks"}
        ``auto``: ``moments`` when the subject skin spans most of the reference's height, else
        ``search`` (slide the reference along its superior axis, over a few scales, for the
        best fit of the subject's partial skin). ``transform`` uses ``transform`` (4x4,
        reference RAS to subject RAS); ``landmarks`` fits a similarity to the point pairs
        ``landmarks_reference`` -> ``landmarks_subject``.
    similarity_iterations, affine_iterations : int
        Global ICP steps.
    hold_axis : bool or None
        Keep the initial alignment's scale and position along the body's superior axis during
        the global fit (and no shear with it). A skin cut by the field of view is nearly a
        tube: it does not say how tall the body is nor, well, where along it the scan lies, and
        a fatter subject would otherwise be fitted by stretching and sliding the reference.
        ``None``: held unless the initial method was ``moments`` (a whole body).
    radii_mm : tuple of float
        Shape-matching cluster radii, largest (stiffest) first.
    iterations_per_radius : int
    control_spacing_mm : float or None
        The reference skin is driven by a subsample of its vertices this far apart. ``None``:
        8 mm, or the scan's finest voxel size where that is coarser
        (:func:`~mri_anatomy.pipeline.resolve_params`): a
        subject sampled at 11 mm gives nothing for controls 8 mm apart to fit (on the
        64x31x171 whole-body phantom the registration took a quarter less time and the
        transferred structures moved by less than 0.1 mm).
    max_distance_mm : float
        Correspondences farther apart are never used.
    normal_cos : float
        Minimum cosine between the normals of a correspondence.
    border_mm : float
        Subject points this close to an open border of its skin do not attract.
    affine_regularisation : float
        Pull of the global affine towards the similarity (0: free affine).
    converged_mm : float
        A global fit whose step moves the controls less than this (RMS) has converged: the
        similarity steps give way to the affine ones, and those end.
    """

    init: str = "auto"
    transform: tuple[float, ...] | tuple[tuple[float, ...], ...] | None = None
    landmarks_reference: tuple[tuple[float, float, float], ...] = ()
    landmarks_subject: tuple[tuple[float, float, float], ...] = ()
    similarity_iterations: int = 12
    affine_iterations: int = 8
    hold_axis: bool | None = None
    radii_mm: tuple[float, ...] = (160.0, 80.0, 40.0, 20.0)
    iterations_per_radius: int = 6
    control_spacing_mm: float | None = None
    max_distance_mm: float = 40.0
    normal_cos: float = 0.5
    border_mm: float = 6.0
    affine_regularisation: float = 0.05
    search_scales: tuple[float, ...] = (0.88, 0.94, 1.0, 1.06, 1.12)
    converged_mm: float = 0.05

    def __post_init__(self):
        if self.init not in INIT_METHODS:
            raise ValueError(f"init must be one of {INIT_METHODS}, got {self.init!r}")
        if self.init == "transform":
            m = np.asarray(self.transform, dtype=float) if self.transform is not None else None
            if m is None or m.size != 16 or not np.isfinite(m).all():
                raise ValueError("init='transform' needs transform: a 4x4 matrix (16 numbers)")
        if self.init == "landmarks":
            a = np.asarray(self.landmarks_reference, float).reshape(-1, 3)
            b = np.asarray(self.landmarks_subject, float).reshape(-1, 3)
            if len(a) < 3 or a.shape != b.shape:
                raise ValueError("init='landmarks' needs at least 3 pairs: landmarks_reference "
                                 "and landmarks_subject of the same length")
        if not self.radii_mm or any(r <= 0 for r in self.radii_mm):
            raise ValueError(f"radii_mm must be positive, got {self.radii_mm}")
        for name in ("control_spacing_mm", "max_distance_mm", "border_mm"):
            value = getattr(self, name)
            if value is None and name == "control_spacing_mm":
                continue
            try:
                positive = bool(value > 0)
            except TypeError:
                positive = False
            if not positive:
                raise ValueError(f"{name} must be positive, got {value!r}")
        if not self.converged_mm >= 0:
            raise ValueError(f"converged_mm must be >= 0 (0: run every step), got "
                             f"{self.converged_mm!r}")

    @property
    def controls_mm(self) -> float:
        """The control spacing in use (``control_spacing_mm``, or the default's 8 mm)."""
        return float(self.control_spacing_mm or CONTROL_SPACING_MM)


#: the control spacing of :class:`RegisterParams` where neither it nor a scan sets one
CONTROL_SPACING_MM = 8.0


# =============================================================================================
# the deformation: a global affine, then blended rigid cluster transforms
# =============================================================================================
@dataclass(frozen=True)
class SkinDeformation:
    """A smooth map of RAS mm points near the reference skin onto the subject.

    ``x -> y = A x + b`` (the global affine), then ``y -> sum_c w_c(y) (R_c y + t_c) /
    sum_c w_c(y)`` with ``w_c(y) = (1 - |y - m_c|^2 / r^2)^2`` over the clusters ``c`` (centred
    at ``m_c``) within ``radius`` of ``y`` (the nearest cluster's transform where none is).
    """

    affine: NDArray[np.float64]
    centres: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3)))
    rotations: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3, 3)))
    translations: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3)))
    radius: float = 0.0

    def apply(self, points: NDArray) -> NDArray:
        """Deformed positions of ``points`` (N, 3), RAS mm."""
        y = apply_affine(self.affine, points)
        if not len(self.centres):
            return y
        blend = _blend_matrix(*self._weights(y), len(self.centres))
        return _blended_apply(blend, self.rotations, self.translations, y)

    def rotate(self, points: NDArray, vectors: NDArray) -> NDArray:
        """Directions (normals) at ``points`` carried by the deformation, unit length."""
        a = self.affine[:3, :3]
        v = np.asarray(vectors, float) @ np.linalg.inv(a)  # normals transform by A^-T
        y = apply_affine(self.affine, points)
        if len(self.centres):
            blend = _blend_matrix(*self._weights(y), len(self.centres))
            v = _blended_apply(blend, self.rotations, None, v)
        return v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)

    def _weights(self, y: NDArray, k: int = 24) -> tuple[NDArray, NDArray]:
        tree = cKDTree(self.centres)
        k = min(k, len(self.centres))
        d, idx = tree.query(y, k=k, workers=kd_workers(len(y)))
        d, idx = d.reshape(len(y), k), idx.reshape(len(y), k)
        w = np.clip(1.0 - (d / self.radius) ** 2, 0.0, None) ** 2
        none = w.sum(1) <= 0
        w[none, 0] = 1.0  # the nearest cluster carries points beyond every radius
        return w / w.sum(1, keepdims=True), idx


def _blend_matrix(weights: NDArray, idx: NDArray, n_clusters: int):
    """The blend weights (N, K) of clusters ``idx`` (N, K) as a sparse (N, clusters) matrix."""
    import scipy.sparse as sp

    k = weights.shape[1]
    return sp.csr_matrix((weights.ravel(), idx.ravel(), np.arange(0, len(weights) * k + 1, k)),
                         shape=(len(weights), n_clusters))


def _blended_apply(blend, rotations: NDArray, translations: NDArray | None,
                   x: NDArray) -> NDArray:
    """``sum_c w_c (R_c x + t_c)`` for each point: the blended rotation ``sum_c w_c R_c`` (one
    sparse product) applied to ``x``, plus the blended translation."""
    rot = np.asarray(blend @ rotations.reshape(len(rotations), 9)).reshape(-1, 3, 3)
    out = np.einsum("nij,nj->ni", rot, x)
    if translations is not None:
        out += np.asarray(blend @ translations)
    return out


# =============================================================================================
# fits
# =============================================================================================
def _affine_fit(x: NDArray, y: NDArray, w: NDArray, toward: NDArray, mu: float) -> NDArray:
    """Weighted least-squares affine x -> y, pulled towards the linear part of ``toward``."""
    ws = w.sum()
    mx, my = (w @ x) / ws, (w @ y) / ws
    xc, yc = x - mx, y - my
    sxx = (xc * w[:, None]).T @ xc / ws
    syx = (yc * w[:, None]).T @ xc / ws
    sigma2 = np.trace(sxx) / 3.0
    a = (syx + mu * sigma2 * toward[:3, :3]) @ np.linalg.inv(sxx + mu * sigma2 * np.eye(3))
    m = np.eye(4)
    m[:3, :3] = a
    m[:3, 3] = my - a @ mx
    return m


def _hold_axis(m: NDArray, x: NDArray, y: NDArray, w: NDArray, axis: NDArray,
               init: NDArray) -> NDArray:
    """The affine ``m`` with the initial alignment's stretch and position along ``up``: no
    shear between ``up`` and the plane across it (polar decomposition ``M = R S``), the
    translation refitted across it only. ``axis``: the reference's superior direction."""
    scale = float(np.linalg.norm(init[:3, :3] @ axis))
    up = init[:3, :3] @ axis / scale
    u_, _, vt = np.linalg.svd(m[:3, :3])
    rot = u_ @ vt
    stretch = rot.T @ m[:3, :3]
    stretch = 0.5 * (stretch + stretch.T)
    p = np.eye(3) - np.outer(axis, axis)
    lin = rot @ (p @ stretch @ p + scale * np.outer(axis, axis))
    ws = w.sum()
    mx = (w @ x) / ws
    out = np.eye(4)
    out[:3, :3] = lin
    out[:3, 3] = (w @ y) / ws - lin @ mx
    # where the pairs' centre goes along the axis: where the initial alignment put it
    out[:3, 3] += up * ((apply_affine(init, mx[None])[0] - apply_affine(out, mx[None])[0]) @ up)
    return out


def _cluster_fit(rest: NDArray, target: NDArray, weight: NDArray, member: NDArray,
                 member_w: NDArray, n_clusters: int) -> tuple[NDArray, NDArray, NDArray]:
    """Weighted rigid fit per cluster: ``rest`` (P, 3) -> ``target`` (P, 3) with pair
    weights, pairs belonging to clusters ``member`` (P, K) with weights ``member_w``.
    Returns the clusters' rest centroids, rotations and target centroids."""
    import scipy.sparse as sp

    wk = member_w * weight[:, None]
    # per-cluster weighted sums of per-pair values, as one sparse product (the pair x cluster
    # matrix built row by row as it is stored, then read transposed)
    k = member.shape[1]
    sums = sp.csr_matrix((wk.ravel(), member.ravel(), np.arange(0, len(rest) * k + 1, k)),
                         shape=(len(rest), n_clusters)).T
    tot = np.asarray(sums.sum(axis=1)).ravel()
    safe = np.maximum(tot, 1e-12)

    def csum(values):
        return np.asarray(sums @ values)

    m_rest = csum(rest) / safe[:, None]
    m_tgt = csum(target) / safe[:, None]
    outer = (target[:, :, None] * rest[:, None, :]).reshape(len(rest), 9)
    cov = csum(outer).reshape(n_clusters, 3, 3) / safe[:, None, None] - \
        m_tgt[:, :, None] * m_rest[:, None, :]
    u, _, vt = np.linalg.svd(cov)
    det = np.sign(np.linalg.det(u @ vt))
    det[det == 0] = 1.0
    u[:, :, 2] *= det[:, None]
    rot = u @ vt
    rot[tot <= 1e-9] = np.eye(3)
    return m_rest, rot, m_tgt


# =============================================================================================
# correspondences
# =============================================================================================
class _Subject:
    """The subject skin with what the fit asks of it: KD-tree, normals, open border."""

    def __init__(self, surface: Surface, border_mm: float, n_samples: int = 25_000,
                 seed: int = 0):
        self.surface = surface
        self.points = surface.points_ras_mm
        self.normals = surface.vertex_normals()
        self.tree = cKDTree(self.points)
        border = boundary_vertices(surface)
        self.border = np.zeros(len(self.points), dtype=bool)
        if border.any():
            near = cKDTree(self.points[border]).query(self.points, distance_upper_bound=border_mm,
                                                       workers=-1)[0]
            self.border = np.isfinite(near)
        rng = np.random.default_rng(seed)
        inner = np.flatnonzero(~self.border)
        self.samples = inner if len(inner) <= n_samples else \
            np.sort(rng.choice(inner, n_samples, replace=False))


def _pairs(subject: _Subject, p: NDArray, n: NDArray, params: RegisterParams, gate: float):
    """Point-to-plane correspondences both ways for current control points ``p`` with
    normals ``n``: (control index, target position, weight), and the forward distances."""
    d, j = subject.tree.query(p, distance_upper_bound=gate, workers=kd_workers(len(p)))
    found = np.isfinite(d)
    j = np.where(found, j, 0)
    s, ns = subject.points[j], subject.normals[j]
    target = p - ns * np.einsum("nc,nc->n", p - s, ns)[:, None]
    ok = found & (np.einsum("nc,nc->n", n, ns) > params.normal_cos) & ~subject.border[j]
    ctrl = [np.flatnonzero(ok)]
    tgts = [target[ok]]
    # backward: subject samples to their closest control point
    q = subject.points[subject.samples]
    nq = subject.normals[subject.samples]
    tree = cKDTree(p)
    d2, i2 = tree.query(q, distance_upper_bound=gate, workers=kd_workers(len(q)))
    ok2 = np.isfinite(d2)
    i2 = np.where(ok2, i2, 0)
    ok2 &= np.einsum("nc,nc->n", n[i2], nq) > params.normal_cos
    i2, q, nq = i2[ok2], q[ok2], nq[ok2]
    ctrl.append(i2)
    tgts.append(p[i2] + nq * np.einsum("nc,nc->n", q - p[i2], nq)[:, None])
    return np.concatenate(ctrl), np.vstack(tgts), d[ok]


def _gate(distances: NDArray, params: RegisterParams, floor: float) -> float:
    if not len(distances):
        return params.max_distance_mm
    return float(np.clip(3.0 * np.median(distances), floor, params.max_distance_mm))


# =============================================================================================
# initial alignment
# =============================================================================================
def _grid_subsample(points: NDArray, spacing: float) -> NDArray:
    """Indices of one point per cube of ``spacing`` (the one nearest the cube's centre)."""
    cell = np.floor(points / spacing).astype(np.int64)
    centre = (cell + 0.5) * spacing
    d = ((points - centre) ** 2).sum(1)
    order = np.lexsort((d, cell[:, 2], cell[:, 1], cell[:, 0]))
    c = cell[order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = np.any(c[1:] != c[:-1], axis=1)
    return np.sort(order[first])


def initial_alignment(reference: Surface, subject: Surface, params: RegisterParams,
                      *, superior: NDArray = (0.0, 0.0, 1.0)) -> tuple[NDArray, str]:
    """The starting 4x4 transform (reference RAS -> subject RAS) and the method used."""
    method = params.init
    if method == "transform":
        return np.asarray(params.transform, float).reshape(4, 4), method
    if method == "landmarks":
        a = np.asarray(params.landmarks_reference, float).reshape(-1, 3)
        b = np.asarray(params.landmarks_subject, float).reshape(-1, 3)
        return fit_similarity(a, b), method
    if method == "identity":
        return np.eye(4), method
    up = np.asarray(superior, float) / np.linalg.norm(superior)
    r_pts, s_pts = reference.points_ras_mm, subject.points_ras_mm
    if method == "auto":
        r_ext = np.ptp(r_pts @ up)
        s_ext = np.ptp(s_pts @ up)
        method = "moments" if s_ext >= 0.85 * r_ext else "search"
    if method == "moments":
        return _moments(r_pts, s_pts), method
    return _search(r_pts, s_pts, up, params), method


def _moments(r: NDArray, s: NDArray) -> NDArray:
    """Centroids, principal axes (the proper rotation nearest the identity among the axes'
    sign choices: both bodies lie roughly along the scanner's axes) and scale."""
    mr, ms = r.mean(0), s.mean(0)
    cr, cs = np.cov((r - mr).T), np.cov((s - ms).T)
    er, vr = np.linalg.eigh(cr)
    es, vs = np.linalg.eigh(cs)
    best, best_tr = np.eye(3), -np.inf
    for signs in np.array(np.meshgrid(*[[-1, 1]] * 3)).reshape(3, -1).T:
        rot = (vs * signs) @ vr.T
        if np.linalg.det(rot) > 0 and np.trace(rot) > best_tr:
            best, best_tr = rot, np.trace(rot)
    scale = np.sqrt(es.sum() / er.sum())
    m = np.eye(4)
    m[:3, :3] = scale * best
    m[:3, 3] = ms - scale * best @ mr
    return m


def _search(r: NDArray, s: NDArray, up: NDArray, params: RegisterParams) -> NDArray:
    """Slide (and scale) the reference along ``up`` to the subject's partial skin: for each
    candidate, centre the reference's matching band on the subject in the other two axes and
    score the trimmed mean distance from subject points to the reference."""
    rng = np.random.default_rng(0)
    s_sub = s[rng.choice(len(s), min(len(s), 4000), replace=False)]
    r_sub = r[_grid_subsample(r, 6.0)]
    h_s, h_r = s_sub @ up, r_sub @ up
    best = (np.inf, None)
    for scale in params.search_scales:
        rs = r_sub * scale
        tree = cKDTree(rs)
        hr = h_r * scale
        lo, hi = hr.min() - h_s.min(), hr.max() - h_s.max()
        if hi < lo:
            lo = hi = 0.5 * (lo + hi)
        for step, centre in ((10.0, None), (2.0, "refine")):
            if centre is None:
                shifts = np.arange(lo, hi + step, step)
            else:
                if best[1] is None or best[1][0] != scale:
                    continue
                shifts = best[1][1] + np.arange(-10.0, 10.0 + step, step)
            for dz in shifts:
                band = (hr >= h_s.min() + dz) & (hr <= h_s.max() + dz)
                if band.sum() < 50:
                    continue
                # the subject moved by +shift onto the reference (reference -> subject is
                # -shift): dz along the axis, and across it the band's centre onto the
                # subject's
                off = rs[band].mean(0) - s_sub.mean(0)
                off -= (off @ up) * up
                shift = off + dz * up
                d, _ = tree.query(s_sub + shift, workers=kd_workers(len(s_sub)))
                score = np.mean(np.sort(d)[: int(0.9 * len(d))])
                if score < best[0]:
                    best = (score, (scale, dz, shift))
    if best[1] is None:
        return _moments(r, s)
    scale, _, shift = best[1]
    m = np.eye(4)
    m[:3, :3] = scale * np.eye(3)
    m[:3, 3] = -shift
    return m


# =============================================================================================
# the registration
# =============================================================================================
@dataclass(frozen=True, repr=False)
class SkinRegistration:
    """The result of :func:`register_skin`.

    Attributes
    ----------
    deformation : SkinDeformation
        The map of points near the reference skin onto the subject.
    deformed : Surface
        The reference skin (all its point arrays, ``uv`` included) on the subject.
    reference_skin : Surface
        The reference skin as it was given.
    params : RegisterParams
    init_method : str
        The initial alignment used (``moments``, ``search``, ``identity``, ``transform``,
        ``landmarks``; ``auto`` resolved).
    initial_transform, global_affine : (4, 4) arrays
        Reference RAS mm -> subject RAS mm: the initial alignment, and the global (similarity,
        then regularised affine) fit that the shape matching starts from.
    subject_bounds_ras_mm : (2, 3) array
        The subject skin's bounding box (low corner, high corner): its field of view.
    overlap : (N,) bool array
        Which reference skin vertices lie on the subject's skin (within ``max_distance_mm``,
        facing the same way, off its open border).
    distance_mm : (N,) array
        How far each reference skin vertex is from the subject's skin (inf when not measured).
    diagnostics : dict
        For people and JSON: distances over the overlap, the share of the reference that
        overlaps the subject, the initial method, the timings.
    """

    deformation: SkinDeformation
    deformed: Surface
    reference_skin: Surface
    params: RegisterParams
    init_method: str
    initial_transform: NDArray[np.float64]
    global_affine: NDArray[np.float64]
    subject_bounds_ras_mm: NDArray[np.float64]
    overlap: NDArray[np.bool_]
    distance_mm: NDArray[np.float64]
    diagnostics: dict

    def __repr__(self) -> str:
        d = self.diagnostics
        return (f"SkinRegistration(init={self.init_method}, mean distance "
                f"{d['mean_distance_mm']:.2f} mm over {100 * d['overlap_share']:.0f}% of the "
                f"reference, {d['seconds']:.1f} s)")


def register_skin(reference, subject: Surface, params: RegisterParams | None = None, *,
                  initial: NDArray | None = None) -> SkinRegistration:
    """Deform a reference skin onto a subject's skin.

    Parameters
    ----------
    reference : ReferenceAnatomy or Surface
        The reference (its skin) in RAS mm.
    subject : Surface
        The subject's skin in RAS mm (e.g. :func:`mri_anatomy.mesh_ops.mask_surface` of a
        segmentation's body); open where a field of view cuts it.
    params : RegisterParams
    initial : (4, 4) array, optional
        The initial alignment (reference RAS -> subject RAS), e.g. a placement from the
        scan's content (:func:`mri_anatomy.placement.place_reference`): used instead of
        ``params.init`` and recorded as ``image``; the axis is held (``hold_axis``).
    """
    params = params or RegisterParams()
    t0 = time.perf_counter()
    skin = reference.skin if hasattr(reference, "skin") else reference
    superior = np.array([0.0, 0.0, 1.0])
    subj = _Subject(subject, params.border_mm)
    ctrl = _grid_subsample(skin.points_ras_mm, params.controls_mm)
    x0 = skin.points_ras_mm[ctrl]
    n0 = skin.vertex_normals()[ctrl]
    if initial is not None:
        init, method = np.asarray(initial, float), IMAGE_INIT
    else:
        init, method = initial_alignment(skin, subject, params, superior=superior)
    # only the reference near the subject takes part (the rest follows its nearest cluster)
    lo, hi = subject.bounds_ras_mm
    margin = 0.5 * max(params.radii_mm) + params.max_distance_mm
    near = np.all((apply_affine(init, x0) >= lo - margin) & (apply_affine(init, x0) <= hi + margin),
                  axis=1)
    if near.sum() >= 100:
        ctrl, x0, n0 = ctrl[near], x0[near], n0[near]
    timings = {"init": time.perf_counter() - t0}
    floor = 2.0 * params.controls_mm

    # --- global similarity, then regularised affine ------------------------------------------
    hold = params.hold_axis if params.hold_axis is not None else method != "moments"
    m = init
    gate = params.max_distance_mm
    steps = ["similarity"] * params.similarity_iterations + ["affine"] * params.affine_iterations
    it = 0
    while it < len(steps):
        p = apply_affine(m, x0)
        n = SkinDeformation(m).rotate(x0, n0)
        i, tgt, dist = _pairs(subj, p, n, params, gate)
        if len(i) < 10:
            break
        gate = _gate(dist, params, floor)
        w = np.ones(len(i))
        if steps[it] == "similarity":
            m = fit_similarity(x0[i], tgt)
        else:
            m = _affine_fit(x0[i], tgt, w, m, params.affine_regularisation)
        if hold:
            m = _hold_axis(m, x0[i], tgt, w, superior, init)
        # converged: the controls moved less than params.converged_mm (RMS); on to the next
        # kind of fit
        moved = np.sqrt(np.mean(np.sum((apply_affine(m, x0) - p) ** 2, axis=1)))
        if moved < params.converged_mm:
            it = steps.index("affine") if steps[it] == "similarity" and "affine" in steps \
                else len(steps)
        else:
            it += 1
    timings["global"] = time.perf_counter() - t0 - timings["init"]

    # --- shape matching with decreasing cluster radius ----------------------------------------
    y0 = apply_affine(m, x0)               # rest positions of the controls
    ny0 = SkinDeformation(m).rotate(x0, n0)
    deformation = SkinDeformation(m)
    p, n = y0, ny0
    floor_sm = max(2.0, 0.5 * params.controls_mm)
    for radius in params.radii_mm:
        centres = y0[_grid_subsample(y0, radius / 2.0)]
        k = min(24, len(centres))
        d, member = cKDTree(centres).query(y0, k=k, workers=kd_workers(len(y0)))
        d, member = d.reshape(len(y0), k), member.reshape(len(y0), k)
        member_w = np.clip(1.0 - (d / radius) ** 2, 0.0, None) ** 2
        blend_w = member_w.copy()
        blend_w[blend_w.sum(1) <= 0, 0] = 1.0
        blend_w /= blend_w.sum(1, keepdims=True)
        blend = _blend_matrix(blend_w, member, len(centres))
        for _ in range(params.iterations_per_radius):
            i, tgt, dist = _pairs(subj, p, n, params, gate)
            gate = _gate(dist, params, floor_sm)
            # data pairs, plus a weak pull to the current shape that keeps clusters without
            # data (outside the field of view) moving with their neighbours
            rest = np.vstack([y0[i], y0])
            target = np.vstack([tgt, p])
            weight = np.concatenate([np.ones(len(i)), np.full(len(y0), 0.02)])
            mem = np.vstack([member[i], member])
            mem_w = np.vstack([member_w[i], member_w])
            m_rest, rot, m_tgt = _cluster_fit(rest, target, weight, mem, mem_w, len(centres))
            shift = m_tgt - np.einsum("cij,cj->ci", rot, m_rest)
            # the clusters act on the rest positions y0, whose weights are known
            p = _blended_apply(blend, rot, shift, y0)
            n = _blended_apply(blend, rot, None, ny0)
            n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        deformation = SkinDeformation(m, centres, rot, shift, radius)
    timings["shape_matching"] = time.perf_counter() - t0 - timings["init"] - timings["global"]

    deformed = skin.with_points(deformation.apply(skin.points_ras_mm))
    diagnostics, overlap, distance = _diagnostics(deformed, subj, params)
    diagnostics.update(init=method, initial_transform=init.tolist(), global_affine=m.tolist(),
                       subject_bounds_ras_mm=subject.bounds_ras_mm.tolist(),
                       controls=int(len(ctrl)), control_spacing_mm=params.controls_mm,
                       seconds=time.perf_counter() - t0,
                       timings=timings)
    return SkinRegistration(deformation, deformed, skin, params, method, init, m,
                            np.asarray(subject.bounds_ras_mm, float), overlap, distance,
                            diagnostics)


def _diagnostics(deformed: Surface, subj: _Subject, params: RegisterParams) -> dict:
    """Distances between the deformed reference and the subject over their overlap: the
    reference points whose closest subject point is off the subject's open border, faces the
    same way and lies within ``max_distance_mm`` (what the subject does not have, such as
    the arms of a scan without them, is not overlap)."""
    lo, hi = subj.surface.bounds_ras_mm
    pts = deformed.points_ras_mm
    near = np.flatnonzero(np.all((pts >= lo - params.max_distance_mm)
                                 & (pts <= hi + params.max_distance_mm), axis=1))
    fwd = closest_points(subj.surface, pts[near])
    tri_border = subj.border[subj.surface.faces[fwd.face]].any(axis=1)
    n_ref = deformed.vertex_normals()[near]
    n_sub = fwd.interpolate(subj.surface, subj.normals)
    n_sub /= np.maximum(np.linalg.norm(n_sub, axis=1, keepdims=True), 1e-12)
    facing = np.einsum("nc,nc->n", n_ref, n_sub) > params.normal_cos
    overlap = ~tri_border & facing & (fwd.distance < params.max_distance_mm)
    # subject to reference: the subject points off the border that the fit used (all of
    # them, or a fixed sample of 25 000)
    back = closest_points(deformed, subj.points[subj.samples])
    d_f = fwd.distance[overlap]
    overlap_all = np.zeros(len(pts), dtype=bool)
    overlap_all[near[overlap]] = True
    distance_all = np.full(len(pts), np.inf)
    distance_all[near] = fwd.distance
    return {
        "mean_distance_mm": float(d_f.mean()) if d_f.size else float("nan"),
        "median_distance_mm": float(np.median(d_f)) if d_f.size else float("nan"),
        "p95_distance_mm": float(np.percentile(d_f, 95)) if d_f.size else float("nan"),
        "subject_to_reference_mean_mm": float(back.distance.mean()),
        "subject_to_reference_p95_mm": float(np.percentile(back.distance, 95)),
        "overlap_share": float(overlap.sum() / len(pts)),
    }, overlap_all, distance_all


# =============================================================================================
# correspondence
# =============================================================================================
@dataclass(frozen=True)
class Correspondence:
    """For each subject point: the reference skin's ``uv`` there, the reference position
    (``reference_points``, on the undeformed reference skin), the distance to the deformed
    reference skin, and the face and barycentric weights it falls in."""

    uv: NDArray[np.float64]
    reference_points: NDArray[np.float64]
    distance_mm: NDArray[np.float64]
    face: NDArray[np.int64]
    bary: NDArray[np.float64]


def correspondence(registration: SkinRegistration, points: NDArray, *,
                   seam_uv: float = 0.05) -> Correspondence:
    """Reference (u,v) and reference positions of subject points (RAS mm), through their
    closest points on the deformed reference skin.

    A triangle whose corners' (u,v) lie more than ``seam_uv`` apart straddles a texture seam
    (or two charts): its points take the (u,v) of their nearest corner instead of a blend."""
    cp = closest_points(registration.deformed, np.asarray(points, float))
    ref = registration.reference_skin
    if "uv" in ref.point_data:
        uv_v = np.asarray(ref.point_data["uv"], float)
        uv = cp.interpolate(ref, uv_v)
        # a triangle across a chart's seam or between charts: its corners' uv are far apart,
        # and between them lies another part of the texture; take the nearest corner's
        corners = uv_v[ref.faces[cp.face]]
        seam = np.ptp(corners, axis=1).max(axis=1) > seam_uv
        uv[seam] = corners[seam, cp.bary[seam].argmax(axis=1)]
    else:
        uv = np.full((len(cp.face), 2), np.nan)
    rest = cp.interpolate(ref, ref.points_ras_mm)
    return Correspondence(uv, rest, cp.distance, cp.face, cp.bary)
