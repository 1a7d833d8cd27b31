"""The phantom body: the lean envelope as a mesh, true distances to it, and the label painting.

Fat and skin are defined with true distances: a point outside the lean envelope (the muscle
fascia) at distance ``d`` from its closest fascia point ``f`` is subcutaneous fat when
``d <= t(f)`` and skin when ``t(f) < d <= t(f) + skin_mm``, where ``t`` is the subject's fat
thickness function. So the fat under every skin point is exactly ``t`` thick, measured along the
fascia's normal, and that is the phantom's true thickness.

Distances come from the fascia mesh: the nearest vertex and the tangent plane at it (the vertex's
normal is the exact gradient of the implicit envelope), which is accurate to well under 0.1 mm
where the surface is smoother than a few mm.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from functools import cached_property, lru_cache

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from ._anatomy import Anatomy
from ._params import PhantomParams
from ._sdf import rotation
from ._structures import abdominal_cavity, vertebra_table

Array = np.ndarray

# label ids of the fillers (structures start at 10)
BACKGROUND, SKIN, SUBCUTANEOUS_FAT, VISCERAL_FAT, SOFT_TISSUE = 0, 1, 2, 3, 4
FILLER_NAMES = {BACKGROUND: "background", SKIN: "skin", SUBCUTANEOUS_FAT: "subcutaneous_fat",
                VISCERAL_FAT: "visceral_fat", SOFT_TISSUE: "soft_tissue"}

#: intensity tissues (the tissue map's codes)
TISSUES = ("air", "skin", "fat", "visceral_fat", "soft_tissue", "muscle", "cortical_bone",
           "marrow", "disc", "csf", "cord", "lung", "heart", "liver", "spleen", "kidney", "urine",
           "bowel", "stomach", "blood", "brain", "airway", "cartilage", "table")
TISSUE_CODE = {name: i for i, name in enumerate(TISSUES)}
_STRUCTURE_TISSUE = {"air": "airway"}

_MESH_STEP = 4.0  # fascia mesh grid (mm); vertices are then projected onto the surface


class PhantomBody:
    """A phantom subject in its body frame, with its pose in the scanner.

    Parameters
    ----------
    params : PhantomParams
    """

    def __init__(self, params: PhantomParams | None = None):
        self.params = params or PhantomParams()
        self.anatomy = Anatomy(self.params)

    @classmethod
    def shared(cls, params: PhantomParams | None = None) -> "PhantomBody":
        """The body of ``params``, one of the last four built this way in the process: a body
        is not changed after it is built, and its fascia (1-4 s to build) is then built once
        for every subject and reference of the same phantom."""
        return _shared_body(params or PhantomParams())

    # ---- pose -------------------------------------------------------------------------------
    @cached_property
    def body_center(self) -> Array:
        """Body-frame point placed at ``shift_mm`` in the world (top of L4, on the midline)."""
        l4 = next(v for v in vertebra_table() if v["name"] == "L4")
        return self.anatomy.to_body(np.array([[0.0, 0.0, l4["z1"]]]))[0]

    @cached_property
    def world_from_body(self) -> Array:
        """4x4 rigid transform from the body frame to world RAS mm."""
        rot = rotation(*self.params.rotation_deg)
        m = np.eye(4)
        m[:3, :3] = rot
        m[:3, 3] = np.asarray(self.params.shift_mm) - rot @ self.body_center
        return m

    @cached_property
    def body_from_world(self) -> Array:
        return np.linalg.inv(self.world_from_body)

    def to_world(self, q: Array) -> Array:
        return q @ self.world_from_body[:3, :3].T + self.world_from_body[:3, 3]

    def to_body(self, p: Array) -> Array:
        return p @ self.body_from_world[:3, :3].T + self.body_from_world[:3, 3]

    def landmarks(self) -> dict[str, Array]:
        """World RAS mm of named points: vertebral body centres (``"L3"``, ``"T8"``...),
        joints (``"hip_right"``...), and ``"sagittal"`` (a point of the midsagittal plane)."""
        out = {}
        for v in vertebra_table():
            out[v["name"]] = self.to_world(self.anatomy.to_body(
                np.array([[0.0, v["yc"], v["zc"]]])))[0]
        for name, point in self.anatomy.joints.items():
            if not name.startswith(("arm_dir", "forearm_dir")):
                out[name] = self.to_world(point[None])[0]
        out["sagittal"] = self.to_world(self.body_center[None])[0]
        return out

    # ---- the fascia (lean envelope) as a mesh ------------------------------------------------
    def fascia_in(self, lo: Array | None = None, hi: Array | None = None) -> "_Fascia":
        """The fascia within a body-frame box (the whole body by default), cached: the whole
        body's for good (every structure's mesh reads it), the last five boxes besides."""
        lo, hi, key = self._fascia_box(lo, hi)
        cache = self.__dict__.setdefault("_fascia_cache", {})
        if key not in cache:
            whole = self._fascia_box(None, None)[2]
            boxes = [k for k in cache if k != whole]
            if len(boxes) > 4:
                cache.pop(boxes[0])
            step = _MESH_STEP
            cache[key] = _Fascia.build(self.anatomy, lo, np.maximum(hi, lo + 4 * step), step)
        return cache[key]

    def _fascia_box(self, lo: Array | None, hi: Array | None) -> tuple[Array, Array, tuple]:
        """A box clipped to the body and snapped outward to the fascia's coarse lattice
        (every box's grid values are then the whole body's), and its cache key."""
        body_lo, body_hi = self.anatomy.bounds
        lo = body_lo if lo is None else np.maximum(lo, body_lo)
        hi = body_hi if hi is None else np.minimum(hi, body_hi)
        step = 2 * _MESH_STEP
        lo = body_lo + np.floor((lo - body_lo) / step) * step
        hi = body_lo + np.ceil((hi - body_lo) / step) * step
        return lo, hi, tuple(np.round(np.concatenate([lo, hi]), 3))

    @property
    def fascia(self) -> tuple[Array, Array, Array]:
        """The whole lean envelope's surface: vertices, outward unit normals, triangles
        (body frame)."""
        f = self.fascia_in()
        return f.verts, f.normals, f.faces

    def lean_depth(self, q: Array, *, fascia: "_Fascia", true_from: float = -2.0,
                   true_to: float = 10.0) -> tuple[Array, Array]:
        """Signed distance to the fascia (negative inside) and the closest fascia point.

        The distance is true (mesh-based, see the module notes) for points from ``true_from``
        to ``true_to`` mm of the fascia, and there the closest point is returned; elsewhere it
        is the envelope's distance-like implicit function and the closest point is NaN. Labels
        only need true distances where truth is measured: the fat and the skin.
        """
        g = fascia.value_interp(q)
        depth = g.astype(np.float64)
        foot = np.full((len(q), 3), np.nan)
        cand = np.flatnonzero((g > true_from - 3.0) & (g < 1.3 * true_to + 4.0))
        if cand.size and len(fascia.verts):
            bound = max(abs(true_from), abs(true_to)) + 3.0
            dist, idx = fascia.tree.query(q[cand], k=1, distance_upper_bound=bound)
            near = np.isfinite(dist)
            where, i = cand[near], idx[near]
            plane = np.einsum("ij,ij->i", q[where] - fascia.verts[i], fascia.normals[i])
            depth[where] = plane
            foot[where] = q[where] - plane[:, None] * fascia.normals[i]
        return depth, foot

    def fat_thickness_at(self, foot: Array) -> Array:
        """True fat thickness at fascia points (body frame, mm)."""
        return self.anatomy.fat_thickness(foot)

    def true_thickness(self, points_ras_mm) -> Array:
        """True fat thickness (mm) at the fascia point closest to each world point."""
        q = self.to_body(np.asarray(points_ras_mm, dtype=float).reshape(-1, 3))
        f = self.fascia_in()
        _, idx = f.tree.query(q, k=1, workers=-1)
        plane = np.einsum("ij,ij->i", q - f.verts[idx], f.normals[idx])
        return self.fat_thickness_at(q - plane[:, None] * f.normals[idx])

    # ---- true correspondence between subjects (trunk) ----------------------------------------
    def trunk_coordinates(self, points_ras_mm) -> tuple[Array, Array]:
        """Anatomical coordinates of skin points over the trunk: the height of their fascia
        foot in the reference man's frame (``z / s``, mm) and its angle on the trunk's
        superellipse cross-section (radians; 0 towards the subject's right, pi/2 anterior).

        Every phantom's lean trunk is the reference man's scaled per height, so two subjects'
        points with equal coordinates are the same anatomical point: the truth a skin
        registration is measured against. Valid between the hips and the armpits.
        """
        q = self.to_body(np.asarray(points_ras_mm, dtype=float).reshape(-1, 3))
        f = self.fascia_in()
        _, idx = f.tree.query(q, k=1, workers=-1)
        plane = np.einsum("ij,ij->i", q - f.verts[idx], f.normals[idx])
        foot = q - plane[:, None] * f.normals[idx]
        x, y, z = foot.T
        a, yc, b, _ = self.anatomy.trunk_profile(z)
        a = a * (1.0 + 0.5 * self.params.asymmetry * np.tanh(x / 40.0))
        return z / self.anatomy.s, np.arctan2((y - yc) / b, x / a)

    def trunk_point(self, z_ref: Array, angle: Array) -> Array:
        """World RAS mm of the lean trunk's surface at anatomical coordinates (the inverse of
        :meth:`trunk_coordinates` on the fascia, asymmetry aside)."""
        z = np.asarray(z_ref, float) * self.anatomy.s
        a, yc, b, pw = self.anatomy.trunk_profile(z)
        c, s = np.cos(angle), np.sin(angle)
        r = (np.abs(c) ** pw + np.abs(s) ** pw) ** (-1.0 / pw)
        return self.to_world(np.column_stack([a * r * c, yc + b * r * s, z]))

    # ---- painting ---------------------------------------------------------------------------
    @cached_property
    def label_names(self) -> dict[int, str]:
        names = dict(FILLER_NAMES)
        names.update({st.label: st.name for st in self.anatomy.structures})
        return names

    def paint(self, points_ras_mm: Array) -> dict[str, Array]:
        """Label, tissue and true thickness at world points.

        Returns
        -------
        dict with ``label`` (int16), ``tissue`` (uint8 codes of :data:`TISSUES`),
        ``thickness_mm`` (float32: the true fat thickness under each skin or fat point, else 0)
        and ``depth_mm`` (float32: signed distance to the fascia, clipped).
        """
        points = np.asarray(points_ras_mm, dtype=float).reshape(-1, 3)
        if not len(points):
            raise ValueError("no points to paint")
        reach = self.anatomy.max_outer_mm + 2.0
        # the points' world box, in the body frame (the pose may rotate it)
        lo_w, hi_w = points.min(0), points.max(0)
        box = np.array(np.meshgrid(*zip(lo_w, hi_w), indexing="ij")).reshape(3, -1).T
        box_body = self.to_body(box)
        fascia = self.fascia_in(box_body.min(0) - reach - 40, box_body.max(0) + reach + 40)
        chunk = 1 << 19
        starts = range(0, len(points), chunk)
        with ThreadPoolExecutor(max_workers=min(len(starts), os.cpu_count() or 1)) as pool:
            parts = list(pool.map(lambda i: self._paint_chunk(points[i:i + chunk], fascia,
                                                              reach), starts))
        return {k: np.concatenate([c[k] for c in parts]) for k in parts[0]}

    def _paint_chunk(self, points: Array, fascia: "_Fascia", reach: float) -> dict[str, Array]:
        p = self.params
        q = self.to_body(points)
        n = len(q)
        outer_max = self.anatomy.max_outer_mm
        depth, foot = self.lean_depth(q, fascia=fascia, true_from=-2.0, true_to=outer_max + 1)
        label = np.zeros(n, np.int16)
        tissue = np.zeros(n, np.uint8)
        thickness = np.zeros(n, np.float32)

        outside = np.flatnonzero((depth > 0) & (depth <= outer_max))
        if outside.size:
            tau = self.fat_thickness_at(foot[outside])
            d = depth[outside]
            fat = d <= tau
            skin = ~fat & (d <= tau + p.skin_mm)
            label[outside[fat]] = SUBCUTANEOUS_FAT
            tissue[outside[fat]] = TISSUE_CODE["fat"]
            label[outside[skin]] = SKIN
            tissue[outside[skin]] = TISSUE_CODE["skin"]
            keep = fat | skin
            thickness[outside[keep]] = tau[keep]

        inside = np.flatnonzero(depth <= 0)
        if inside.size:
            cavity = self._in_abdominal_cavity(q[inside], depth[inside])
            label[inside] = np.where(cavity, VISCERAL_FAT, SOFT_TISSUE)
            tissue[inside] = np.where(cavity, TISSUE_CODE["visceral_fat"],
                                      TISSUE_CODE["soft_tissue"])
            qi, di = q[inside], depth[inside]
            x, y, z = (np.ascontiguousarray(c) for c in qi.T)
            for st in self.anatomy.structures:
                sel = np.flatnonzero((z >= st.lo[2]) & (z <= st.hi[2]) & (x >= st.lo[0])
                                     & (x <= st.hi[0]) & (y >= st.lo[1]) & (y <= st.hi[1]))
                if not sel.size:
                    continue
                phi = st.sdf(qi[sel], di[sel])
                hit = phi <= 0
                if not hit.any():
                    continue
                where = inside[sel[hit]]
                label[where] = st.label
                if st.tissue == "bone":
                    tissue[where] = np.where(phi[hit] > -st.cortex_mm,
                                             TISSUE_CODE["cortical_bone"], TISSUE_CODE["marrow"])
                else:
                    tissue[where] = TISSUE_CODE[_STRUCTURE_TISSUE.get(st.tissue, st.tissue)]
        return {"label": label, "tissue": tissue, "thickness_mm": thickness,
                "depth_mm": depth.astype(np.float32)}

    def _in_abdominal_cavity(self, q: Array, depth: Array) -> Array:
        """The visceral fat region (see :func:`._structures.abdominal_cavity`)."""
        return abdominal_cavity(self.anatomy.to_ref(q), depth) <= 0


class _Fascia:
    """The fascia mesh over a box, with the implicit function's grid and a KD-tree."""

    def __init__(self, lo, step, grid, verts, normals, faces):
        self.lo, self.step, self.grid = lo, step, grid
        self.verts, self.normals, self.faces = verts, normals, faces
        self.tree = cKDTree(verts) if len(verts) else cKDTree(np.zeros((1, 3)) + 1e9)

    @classmethod
    def build(cls, anatomy: Anatomy, lo: Array, hi: Array, step: float) -> "_Fascia":
        from skimage.measure import marching_cubes

        shape = np.round((hi - lo) / step).astype(int) + 1
        coarse_shape = shape // 2 + 1
        axes = [lo[i] + 2 * step * np.arange(coarse_shape[i]) for i in range(3)]
        pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        g_coarse = anatomy.lean_value(pts).reshape(coarse_shape).astype(np.float32)
        # upsample to the fine grid, then evaluate exactly near the surface
        grid = np.ascontiguousarray(_upsample2(g_coarse)[:shape[0], :shape[1], :shape[2]])
        near = np.flatnonzero(np.abs(grid) < 2.5 * step)
        ijk = np.column_stack(np.unravel_index(near, grid.shape))
        grid.flat[near] = anatomy.lean_value(lo + ijk * step)
        if grid.min() >= 0 or grid.max() <= 0:
            empty = np.zeros((0, 3))
            return cls(lo, step, grid, empty, empty, np.zeros((0, 3), np.int64))
        verts, faces, _, _ = marching_cubes(grid, level=0.0, spacing=(step,) * 3,
                                            allow_degenerate=False)
        # vertices interpolate exact values 4 mm apart: within ~0.05 mm of the surface
        verts = verts + lo
        grad = _gradient(anatomy.lean_value, verts)
        normals = grad / np.maximum(np.linalg.norm(grad, axis=1, keepdims=True), 1e-12)
        return cls(lo, step, grid, verts, normals, faces.astype(np.int64))

    def value_interp(self, q: Array) -> Array:
        """The envelope's implicit function, trilinearly interpolated (cheap; for signs and
        prefilters). Outside the box it reads as far outside."""
        ijk = ((q - self.lo) / self.step).T
        return ndimage.map_coordinates(self.grid, ijk, order=1, mode="constant", cval=1e3)


def _gradient(fn, pts: Array, h: float = 0.2) -> Array:
    """Forward-difference gradient of an implicit function at points of its zero set."""
    n = len(pts)
    offsets = np.vstack([np.zeros(3), np.eye(3) * h])
    values = fn((pts[None, :, :] + offsets[:, None, :]).reshape(-1, 3)).reshape(4, n)
    return (values[1:] - values[0]).T / h


def _upsample2(a: Array) -> Array:
    """Linear upsampling by two along every axis (new samples halfway between old ones)."""
    for axis in range(a.ndim):
        a = np.moveaxis(a, axis, 0)
        out = np.empty((2 * a.shape[0] - 1,) + a.shape[1:], a.dtype)
        out[0::2] = a
        out[1::2] = 0.5 * (a[:-1] + a[1:])
        a = np.moveaxis(out, 0, axis)
    return np.ascontiguousarray(a)


@lru_cache(maxsize=4)
def _shared_body(params: PhantomParams) -> PhantomBody:
    return PhantomBody(params)


def default_body() -> PhantomBody:
    """The lean reference subject."""
    return PhantomBody(PhantomParams())


def sagittal_plane(body: PhantomBody) -> dict:
    """The subject's midsagittal plane in world RAS mm: a point on it and its unit normal."""
    point = body.to_world(body.body_center[None])[0]
    normal = body.world_from_body[:3, :3] @ np.array([1.0, 0.0, 0.0])
    return {"point_ras_mm": point.tolist(), "normal": normal.tolist()}
