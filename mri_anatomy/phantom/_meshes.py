"""Meshes of the phantom's structures and skin surfaces, in world RAS mm.

A structure's mesh is the zero level set of the same function that paints its labels (its own
implicit function, clipped to the body and with the structures painted after it removed), so
mesh and labels agree to the mesh's grid step.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from skimage.measure import marching_cubes

from ..surface import Surface
from ._body import PhantomBody, _upsample2

Array = np.ndarray

#: the three skin-related surfaces every phantom has
SKIN_SURFACES = ("skin", "skin_inner", "fascia")


def _grid(lo: Array, hi: Array, step: float):
    shape = np.maximum(np.ceil((hi - lo) / step).astype(int) + 3, 3)
    origin = lo - step
    axes = [origin[i] + step * np.arange(shape[i]) for i in range(3)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    return origin, shape, pts


def _to_surface(body: PhantomBody, phi: Array, origin: Array, step: float) -> Surface | None:
    if phi.min() > 0 or phi.max() <= 0:
        return None
    verts, faces, _, _ = marching_cubes(phi, level=0.0, spacing=(step,) * 3,
                                        allow_degenerate=False)
    return Surface(body.to_world(verts + origin), faces.astype(np.int64))


def _effective_sdf(body: PhantomBody, index: int, fascia=None):
    """The function whose zero set bounds structure ``index`` as painted: its own implicit
    function, clipped to the body, minus every structure painted after it.

    The depth below the fascia is read on ``fascia`` (default: the whole body's, built once
    and shared by every structure; the same grid values as a box of it, whose own build
    cost each structure a tenth of a second)."""
    structures = body.anatomy.structures
    st = structures[index]
    later = [o for o in structures[index + 1:]
             if np.all(o.lo <= st.hi) and np.all(o.hi >= st.lo)]
    fascia = body.fascia_in() if fascia is None else fascia

    def fn(q):
        depth, _ = body.lean_depth(q, fascia=fascia, true_from=-2.0,
                                   true_to=body.anatomy.max_outer_mm + 1)
        phi = np.maximum(st.sdf(q, depth), depth)
        x, y, z = (np.ascontiguousarray(c) for c in q.T)
        for o in later:
            sel = np.flatnonzero((z >= o.lo[2]) & (z <= o.hi[2]) & (x >= o.lo[0])
                                 & (x <= o.hi[0]) & (y >= o.lo[1]) & (y <= o.hi[1])
                                 & (phi <= 6.0))
            if sel.size:
                phi[sel] = np.maximum(phi[sel], -o.sdf(q[sel], depth[sel]))
        return phi

    return fn


def _narrow_band(fn, lo: Array, hi: Array, step: float):
    """``fn`` on a grid of ``step`` over the box, exact only within a band around its zero set
    (elsewhere interpolated from a grid twice as coarse), which is all marching cubes needs."""
    origin, shape, _ = _grid(lo, hi, step)
    coarse_shape = shape // 2 + 1
    axes = [origin[i] + 2 * step * np.arange(coarse_shape[i]) for i in range(3)]
    coarse = fn(np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3))
    coarse = coarse.reshape(coarse_shape).astype(np.float32)
    phi = np.ascontiguousarray(_upsample2(coarse)[:shape[0], :shape[1], :shape[2]])
    band = np.flatnonzero(np.abs(phi) < 3.0 * step)
    if band.size:
        ijk = np.column_stack(np.unravel_index(band, shape))
        phi.flat[band] = fn(origin + ijk * step)
    return origin, phi


def structure_mesh(body: PhantomBody, name: str, *, step_mm: float = 1.5,
                   fascia=None) -> Surface | None:
    """Mesh of one structure (world RAS mm), or None when it is empty. ``fascia``: see
    :func:`_effective_sdf` (``benchmarks/bench_phantom.py`` passes each structure's box)."""
    structures = body.anatomy.structures
    index = next((i for i, st in enumerate(structures) if st.name == name), None)
    if index is None:
        raise KeyError(f"no structure {name!r}; known: {[st.name for st in structures]}")
    st = structures[index]
    fn = _effective_sdf(body, index, fascia)

    def clipped(q):
        # the painting keeps a structure to its box (``_body``): so does its mesh, closed by
        # the box's faces where the function reaches them, not left open there
        return np.maximum(fn(q), np.max(np.maximum(st.lo - q, q - st.hi), axis=1))

    origin, phi = _narrow_band(clipped, st.lo, st.hi, step_mm)
    return _to_surface(body, phi, origin, step_mm)


def skin_meshes(body: PhantomBody) -> dict[str, Surface]:
    """The outer skin, the skin's inner surface (top of the fat) and the fascia (bottom of the
    fat), world RAS mm. ``skin`` and ``skin_inner`` carry ``thickness_mm``, the true fat
    thickness under each vertex."""
    fascia = body.fascia_in()
    outer_max = body.anatomy.max_outer_mm
    lo, step, grid = fascia.lo, fascia.step, fascia.grid
    q_idx = np.flatnonzero((grid > -3.0) & (grid < 1.3 * (outer_max + 1) + 4.0))
    ijk = np.column_stack(np.unravel_index(q_idx, grid.shape))
    q = lo + ijk * step
    depth, foot = body.lean_depth(q, fascia=fascia, true_from=-3.0, true_to=outer_max + 1)
    known = np.isfinite(foot[:, 0])
    tau = np.zeros(len(q))
    tau[known] = body.fat_thickness_at(foot[known])
    out = {}
    for name, offset in (("skin", body.params.skin_mm), ("skin_inner", 0.0)):
        phi = np.ascontiguousarray(np.where(grid > 0, 1e3, -1e3), dtype=np.float32)
        phi.flat[q_idx] = np.where(known, depth - tau - offset, np.sign(depth) * 1e3)
        surf = _to_surface(body, phi, lo, step)
        out[name] = surf.with_point_data(thickness_mm=body.true_thickness(surf.points_ras_mm))
    verts, _, faces = fascia.verts, fascia.normals, fascia.faces
    out["fascia"] = Surface(body.to_world(verts), faces).with_point_data(
        thickness_mm=body.fat_thickness_at(verts))
    return out


def all_meshes(body: PhantomBody, *, step_mm: float = 1.5, names=None) -> dict[str, Surface]:
    """Meshes of the skin surfaces and of every structure (or of ``names``), world RAS mm.

    Structures absent from the subject (none in the built-in anatomy) are left out.
    """
    wanted = None if names is None else set(names)
    out = {}
    if wanted is None or wanted & set(SKIN_SURFACES):
        for name, surf in skin_meshes(body).items():
            if wanted is None or name in wanted:
                out[name] = surf
    names = [st.name for st in body.anatomy.structures if wanted is None or st.name in wanted]
    body.fascia_in()  # build the shared fascia once, before the threads
    with ThreadPoolExecutor(max_workers=os.cpu_count() or 1) as pool:
        meshes = list(pool.map(lambda n: structure_mesh(body, n, step_mm=step_mm), names))
    out.update({n: m for n, m in zip(names, meshes) if m is not None})
    return out
