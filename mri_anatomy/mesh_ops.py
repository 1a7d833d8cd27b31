"""Mesh operations the stages share: surfaces of masks, closest points on triangles, open
boundaries, welding.

Everything is in RAS mm and works on :class:`~mri_anatomy.surface.Surface`.
"""

from __future__ import annotations

import hashlib
import threading
import weakref
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from .errors import InputError
from .surface import Surface
from .volume import Volume, mask_box

__all__ = ["ClosestPoints", "boundary_edges", "boundary_vertices", "closest_points", "is_closed",
           "kd_workers", "mask_surface", "skin_surface", "voxelize", "voxelize_at",
           "voxelize_box", "weld", "winding_inside", "winding_numbers", "winding_tree",
           "winds_around"]

#: below this many queries a k-d tree answers in the calling thread: starting the threads of
#: ``workers=-1`` costs about 0.3 ms a query, more than a thousand points take (measured on
#: 2 cores; break-even near 3000 points)
_KD_THREADED = 4096


def kd_workers(n_queries: int) -> int:
    """The ``workers`` to give :meth:`scipy.spatial.cKDTree.query` for ``n_queries`` points:
    every core for many, the calling thread for few (a mesh's ICP asks for a few thousand
    hundreds of times). The answers are the same either way."""
    return -1 if n_queries >= _KD_THREADED else 1


def mask_surface(mask: Volume | NDArray, affine: NDArray | None = None, *,
                 smooth_voxels: float = 0.7, largest: bool = True) -> Surface:
    """The boundary of a binary mask as a triangle mesh in RAS mm, normals outward.

    The mask is blurred a little (``smooth_voxels``, a Gaussian sigma in voxels per axis, so the
    result follows the voxel grid's real spacing) and cut at one half. Where the mask touches
    the edge of the array the mesh stays open: the cut faces of a field of view are not surface.
    ``largest`` keeps the largest connected piece.
    """
    from scipy import ndimage
    from skimage.measure import marching_cubes

    if isinstance(mask, Volume):
        affine, mask = mask.affine, mask.data
    data = np.asarray(mask, dtype=bool)
    if affine is None:
        raise ValueError("mask_surface needs an affine (or a Volume)")
    if not data.any() or data.all():
        raise ValueError("the mask is empty or full: it has no boundary")
    # on the mask's bounding box, padded beyond the blur's reach (the same surface as on the
    # whole grid: a box's edge is the array's only where the mask reaches the array's)
    reach = int(4.0 * float(np.max(smooth_voxels)) + 0.5) + 2 if np.max(smooth_voxels) > 0 \
        else 1
    box = []
    for axis in range(3):
        hit = np.flatnonzero(data.any(axis=tuple(a for a in range(3) if a != axis)))
        box.append(slice(max(int(hit[0]) - reach, 0), min(int(hit[-1]) + 1 + reach,
                                                          data.shape[axis])))
    field = data[tuple(box)].astype(np.float32)
    if np.max(smooth_voxels) > 0:
        field = ndimage.gaussian_filter(field, smooth_voxels, mode="nearest")
    verts, faces, _, _ = marching_cubes(field, level=0.5, allow_degenerate=False)
    verts = verts + [b.start for b in box]
    affine = np.asarray(affine, dtype=float)
    points = verts @ affine[:3, :3].T + affine[:3, 3]
    # marching cubes orients faces towards increasing values (inward here) in index space;
    # a left-handed affine flips them once more
    if np.linalg.det(affine[:3, :3]) > 0:
        faces = faces[:, ::-1]
    surface = Surface(points, faces.astype(np.int64))
    return largest_component(surface) if largest else surface


def vertex_components(surface: Surface) -> NDArray[np.int64]:
    """The connected piece (by the triangles' edges) each vertex belongs to, numbered from 0;
    a vertex no triangle uses is a piece of its own."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    f = np.asarray(surface.faces)
    n = surface.n_points
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]]]) if len(f) else np.zeros((0, 2), int)
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    return connected_components(graph, directed=False)[1]


def largest_component(surface: Surface) -> Surface:
    """The connected piece with the most triangles (vertices renumbered)."""

    f = surface.faces
    if not len(f):
        return surface
    face_comp = vertex_components(surface)[f[:, 0]]
    keep_comp = np.bincount(face_comp).argmax()
    return _subset_faces(surface, face_comp == keep_comp)


def _subset_faces(surface: Surface, keep: NDArray[np.bool_]) -> Surface:
    faces = surface.faces[keep]
    used = np.unique(faces)
    new = np.full(surface.n_points, -1, np.int64)
    new[used] = np.arange(len(used))
    data = {k: np.asarray(v)[used] for k, v in surface.point_data.items()}
    return Surface(surface.points_ras_mm[used], new[faces], data)


def boundary_vertices(surface: Surface) -> NDArray[np.bool_]:
    """Which vertices lie on an open boundary (an edge used by one triangle only)."""
    out = np.zeros(surface.n_points, dtype=bool)
    out[boundary_edges(surface).ravel()] = True
    return out


def weld(surface: Surface, *, tol_mm: float = 1e-6, by: tuple[str, ...] = ()) -> Surface:
    """Merge vertices closer than ``tol_mm`` that also agree on the point arrays in ``by``
    (``by=("uv",)`` welds a triangle soup but keeps its texture seams). Degenerate triangles
    left by the merge are dropped."""
    pts = surface.points_ras_mm
    key = [np.round(pts / tol_mm).astype(np.int64)]
    for name in by:
        arr = np.asarray(surface.point_data[name], dtype=float).reshape(surface.n_points, -1)
        key.append(np.round(arr * 1e6).astype(np.int64))
    key = np.column_stack(key)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    # keep the vertices in their first-occurrence order (a welded mesh comes back unchanged)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    first = first[order]
    faces = rank[inverse.ravel()][surface.faces]
    ok = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 2] != faces[:, 0])
    data = {k: np.asarray(v)[first] for k, v in surface.point_data.items()}
    return Surface(pts[first], faces[ok], data)


def skin_surface(surface: Surface, source, *, what: str = "skin mesh",
                 min_share: float = 0.1) -> tuple[Surface, list[str]]:
    """A loaded skin mesh made fit to register onto, or :class:`InputError` naming ``source``.

    Repaired, each repair described in the notes returned: vertices at the same position
    merged (a triangle soup), duplicate triangles dropped, pieces with less than ``min_share``
    of the largest piece's area dropped, and the winding reversed when the normals point
    inward (negative volume about the centroid). Accepted, with a note: a skin open along the
    edges where a field of view cut it. Refused: edges shared by more than two triangles
    (non-manifold), neighbouring triangles wound against each other, pieces of comparable
    size (two bodies?), no volume enclosed.

    Returns the surface and the notes.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    notes: list[str] = []
    n_in = surface.n_points
    surface = weld(surface, tol_mm=1e-6)
    if surface.n_points < n_in:
        notes.append(f"merged {n_in - surface.n_points} duplicate vertices")
    faces = surface.faces
    _, first = np.unique(np.sort(faces, axis=1), axis=0, return_index=True)
    if len(first) < len(faces):
        notes.append(f"dropped {len(faces) - len(first)} duplicate triangles")
        surface = _subset_faces(surface, np.isin(np.arange(len(faces)), first))
        faces = surface.faces
    if len(faces) < 4:
        raise InputError(source, f"the {what} has {len(faces)} triangles: it encloses nothing")
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    undirected, counts = np.unique(np.sort(directed, axis=1), axis=0, return_counts=True)
    if (counts > 2).any():
        raise InputError(source, f"the {what} is not manifold: {int((counts > 2).sum())} edges "
                                 f"are shared by more than two triangles")
    _, same_way = np.unique(directed, axis=0, return_counts=True)
    if (same_way > 1).any():
        raise InputError(source, f"the {what}'s triangles are not wound consistently: "
                                 f"{int((same_way > 1).sum())} edges are run the same way by "
                                 f"both their triangles")
    n = surface.n_points
    graph = coo_matrix((np.ones(len(undirected)), (undirected[:, 0], undirected[:, 1])),
                       shape=(n, n))
    n_pieces, comp = connected_components(graph, directed=False)
    if n_pieces > 1:
        area = Surface(surface.points_ras_mm, faces).face_areas()
        piece_area = np.bincount(comp[faces[:, 0]], weights=area, minlength=n_pieces)
        order = np.argsort(piece_area)[::-1]
        if piece_area[order[1]] >= min_share * piece_area[order[0]]:
            raise InputError(source, f"the {what} has {n_pieces} disconnected pieces, the two "
                                     f"largest of comparable area ({piece_area[order[0]]:.0f} "
                                     f"and {piece_area[order[1]]:.0f} mm^2): give one body")
        notes.append(f"dropped {n_pieces - 1} small disconnected pieces "
                     f"({piece_area[order[1:]].sum():.0f} mm^2 in all)")
        surface = _subset_faces(surface, comp[faces[:, 0]] == order[0])
    border = len(boundary_edges(surface))
    if border:
        notes.append(f"open along {border} edges (a skin cut by the field of view is)")
    # signed volume of the cone from the centroid: the enclosed volume for a closed mesh, and
    # of the right sign for a body open where a field of view cut it
    p = surface.points_ras_mm - surface.points_ras_mm.mean(axis=0)
    t = p[surface.faces]
    volume = float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6.0)
    scale = float(np.ptp(p, axis=0).max())
    if not abs(volume) > 1e-6 * scale ** 3:
        raise InputError(source, f"the {what} encloses no volume")
    if volume < 0:
        notes.append("reversed the triangles' winding (the normals pointed inward)")
        surface = Surface(surface.points_ras_mm, surface.faces[:, ::-1], surface.point_data)
    return surface, notes


def boundary_edges(surface: Surface) -> NDArray[np.int64]:
    """The edges (vertex pairs, sorted) that border one triangle only."""
    f = np.asarray(surface.faces, np.int64)
    if not len(f):
        return np.zeros((0, 2), np.int64)
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    # one integer an edge, in the rows' lexicographic order (np.unique over rows sorts as
    # much, 5-10 times slower)
    n = int(f.max()) + 1
    unique, counts = np.unique(edges[:, 0] * n + edges[:, 1], return_counts=True)
    single = unique[counts == 1]
    return np.column_stack([single // n, single % n])


@dataclass(frozen=True)
class ClosestPoints:
    """Closest points on a surface: ``points`` (N, 3), ``face`` (N,), barycentric weights of
    the face's three vertices ``bary`` (N, 3), and ``distance`` (N,), all in RAS mm."""

    points: NDArray[np.float64]
    face: NDArray[np.int64]
    bary: NDArray[np.float64]
    distance: NDArray[np.float64]

    def interpolate(self, surface: Surface, values: NDArray) -> NDArray:
        """Per-vertex ``values`` of ``surface`` at these points (barycentric)."""
        values = np.asarray(values, dtype=float)
        corner = values[surface.faces[self.face]]          # (N, 3, ...)
        w = self.bary.reshape(self.bary.shape + (1,) * (corner.ndim - 2))
        return (corner * w).sum(axis=1)


def closest_points(surface: Surface, queries: NDArray, *, k: int = 12,
                   chunk: int = 20_000) -> ClosestPoints:
    """Exact closest point on ``surface`` to each query, among the ``k`` triangles whose
    centroids are nearest (exact wherever triangles are smaller than the distance to them, as
    on the meshes of this toolkit)."""
    q = np.asarray(queries, dtype=float).reshape(-1, 3)
    tri = surface.points_ras_mm[surface.faces]            # (M, 3, 3)
    tree = cKDTree(tri.mean(axis=1))
    k = int(min(k, len(tri)))
    out_p = np.empty_like(q)
    out_f = np.empty(len(q), np.int64)
    out_b = np.empty((len(q), 3))
    for start in range(0, len(q), chunk):
        sl = slice(start, start + chunk)
        _, cand = tree.query(q[sl], k=k, workers=kd_workers(len(q[sl])))
        cand = cand.reshape(len(q[sl]), k)
        p, b = _point_triangle(q[sl, None, :], tri[cand])
        d2 = np.einsum("nkc,nkc->nk", p - q[sl, None, :], p - q[sl, None, :])
        best = d2.argmin(axis=1)
        rows = np.arange(len(best))
        out_p[sl], out_f[sl], out_b[sl] = p[rows, best], cand[rows, best], b[rows, best]
    return ClosestPoints(out_p, out_f, out_b, np.linalg.norm(out_p - q, axis=1))


def _point_triangle(p: NDArray, tri: NDArray) -> tuple[NDArray, NDArray]:
    """Closest point on triangles ``tri`` (..., 3, 3) to points ``p`` (..., 3) and its
    barycentric weights (Ericson, *Real-Time Collision Detection*, 5.1.5), vectorised."""
    a, b, c = tri[..., 0, :], tri[..., 1, :], tri[..., 2, :]
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    bp = p - b
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    cp = p - c
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    eps = 1e-30

    def ratio(num, den):
        return num / np.where(np.abs(den) > eps, den, eps)

    # the point as a + v ab + w ac: inside the face, then the edge regions, then the vertex
    # regions (later assignments win, as in Ericson's order)
    denom = va + vb + vc
    v, w = ratio(vb, denom), ratio(vc, denom)
    t_ab, t_ac = ratio(d1, d1 - d3), ratio(d2, d2 - d6)
    t_bc = ratio(d4 - d3, (d4 - d3) + (d5 - d6))
    zero, one = np.zeros_like(v), np.ones_like(v)
    for cond, vv, ww in (((vc <= 0) & (d1 >= 0) & (d3 <= 0), t_ab, zero),
                         ((vb <= 0) & (d2 >= 0) & (d6 <= 0), zero, t_ac),
                         ((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), 1 - t_bc, t_bc),
                         ((d1 <= 0) & (d2 <= 0), zero, zero),
                         ((d3 >= 0) & (d4 <= d3), one, zero),
                         ((d6 >= 0) & (d5 <= d6), zero, one)):
        v = np.where(cond, vv, v)
        w = np.where(cond, ww, w)
    point = a + v[..., None] * ab + w[..., None] * ac
    return point, np.stack([1 - v - w, v, w], -1)


def surface_samples(surface: Surface, step_mm: float) -> tuple[NDArray, NDArray, NDArray]:
    """Points on every triangle no farther apart than about ``step_mm``: positions, their
    triangle and barycentric weights. A triangle whose edges are all shorter than the step is
    sampled at its corners, and a vertex shared by such triangles once."""
    tri = surface.points_ras_mm[surface.faces]
    longest = np.max(np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2), axis=1)
    subdiv = np.maximum(1, np.ceil(longest / step_mm)).astype(np.int64)
    pts, faces, barys = [], [], []
    for n in np.unique(subdiv):
        sel = np.flatnonzero(subdiv == n)
        if n == 1:  # triangles smaller than the step: their corners, each vertex once
            corners = surface.faces[sel].ravel()
            vertex, first = np.unique(corners, return_index=True)
            pts.append(surface.points_ras_mm[vertex])
            faces.append(sel[first // 3])
            barys.append(np.eye(3)[first % 3])
            continue
        i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
        keep = i + j <= n
        b = np.column_stack([i[keep], j[keep]]) / n
        bary = np.column_stack([1 - b.sum(1), b])                      # (S, 3)
        p = np.einsum("sk,tkc->tsc", bary, tri[sel]).reshape(-1, 3)
        pts.append(p)
        faces.append(np.repeat(sel, len(bary)))
        barys.append(np.tile(bary, (len(sel), 1)))
    return np.vstack(pts), np.concatenate(faces), np.vstack(barys)


def _sample_voxels(surface: Surface, affine: NDArray, step: float = 0.5) -> NDArray[np.int64]:
    """The voxels (indices on the grid of ``affine``, each once, possibly off the grid) of the
    points :func:`surface_samples` puts on ``surface`` mapped into the grid's index space, at
    ``step`` voxels: the same points, made and rounded group by group and marked in a box of
    the surface's voxels, without their triangles and weights or the whole list of them (most
    voxels hold many). The step is the voxel's along each axis, so a grid of thick slices is
    sampled as finely as its voxels need, not as its finest axis's millimetres would ask (at
    1.25 x 1.25 x 7.7 mm, six times fewer samples)."""
    faces = np.asarray(surface.faces)
    if not len(faces):
        return np.zeros((0, 3), np.int64)
    to_ijk = np.linalg.inv(affine[:3, :3]).T
    points = (surface.points_ras_mm - affine[:3, 3]) @ to_ijk
    used = np.zeros(len(points), bool)
    used[faces.ravel()] = True
    corners = points[used]
    # every sample is a convex combination of corners: its voxel is in their box (one voxel
    # of margin for the rounding)
    lo = np.floor(corners.min(0)).astype(np.int64) - 1
    marked = np.zeros(tuple(np.ceil(corners.max(0)).astype(np.int64) + 2 - lo), bool)
    tri = points[faces]
    longest = np.max(np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2), axis=1)
    subdiv = np.maximum(1, np.ceil(longest / step)).astype(np.int64)
    for n in np.unique(subdiv):
        sel = np.flatnonzero(subdiv == n)
        if n == 1:
            used[:] = False
            used[faces[sel].ravel()] = True
            p = points[used]
        else:
            i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
            keep = i + j <= n
            b = np.column_stack([i[keep], j[keep]]) / n
            bary = np.column_stack([1 - b.sum(1), b])
            # surface_samples' einsum, term by term in its order (the same values; einsum
            # over three terms is twice as slow)
            t = tri[sel]
            p = bary[None, :, 0, None] * t[:, None, 0, :]
            for k in (1, 2):
                p += bary[None, :, k, None] * t[:, None, k, :]
            p = p.reshape(-1, 3)
        marked[tuple((np.rint(p).astype(np.int64) - lo).T)] = True
    return np.argwhere(marked) + lo


class _Voxelized(dict):
    """The voxelisations made of one surface's geometry: (grid, options) -> the bounding
    box's bits (a dict that can be weakly referenced)."""


#: voxelisations already made, per geometry (its vertices and triangles: a surface is frozen,
#: so its voxels on a grid do not change), shared by every surface of that geometry that is
#: alive and gone with the last of them. The transfer's labels and its overlap report
#: voxelize the same structures on the same grid (on a CT at 0.8 mm, 38 s of winding numbers
#: each); a structure that the refinement rescaled is voxelized there, then rebuilt by its
#: whole move into another surface of the same vertices (the CT torso's muscles: 3.5 s).
_VOXELIZED: "weakref.WeakKeyDictionary[Surface, _Voxelized]" = weakref.WeakKeyDictionary()
_GEOMETRIES: "weakref.WeakValueDictionary[bytes, _Voxelized]" = weakref.WeakValueDictionary()
_VOXELIZED_LOCK = threading.Lock()


def _voxelized(surface: Surface) -> _Voxelized:
    """The voxelisations of ``surface``'s geometry (found by the digest of its vertices and
    triangles, computed once per surface)."""
    with _VOXELIZED_LOCK:
        made = _VOXELIZED.get(surface)
    if made is not None:
        return made
    digest = hashlib.blake2b(digest_size=20)
    for a in (surface.points_ras_mm, surface.faces):
        digest.update(repr((a.dtype.str, a.shape)).encode())
        digest.update(np.ascontiguousarray(a).data)
    key = digest.digest()
    with _VOXELIZED_LOCK:
        made = _GEOMETRIES.get(key)
        if made is None:
            made = _GEOMETRIES[key] = _Voxelized()
        return _VOXELIZED.setdefault(surface, made)


def voxelize(surface: Surface, affine: NDArray, shape: tuple[int, int, int], *,
             centres: bool = False, by: str = "winding") -> NDArray[np.bool_]:
    """Voxels of a grid inside a surface (or touched by it).

    ``by="winding"`` (the default): a closed surface in one piece is filled as ``"fill"``
    does; any other (a triangle soup, holes, several parts, which may overlap: BodyParts3D's
    liver is 940 open pieces) by its generalized winding number (:func:`winding_inside`),
    which a filling of its marks gets wrong: they leak through the holes, and the walls
    between overlapping parts split the inside (the liver kept 984 of 1903 ml on case_19 of
    CHAOS). ``by="fill"``: the surface is sampled finer than the voxels, its voxels marked
    (and closed over one voxel), and the enclosed cavities filled; where the marking still
    leaks in 3-D, each slice is filled in 2-D along each axis and a voxel is inside when two
    of the three say so.

    With ``centres`` a voxel the surface touches is kept only when its centre lies inside
    (on the inner side of the closest point's normal, interpolated from the vertex normals):
    the voxelisation a label map or an overlap measure wants, with the mesh's volume; without
    it the result is conservative (every touched voxel), as a solver's domain wants.

    A surface voxelized again on the same grid with the same options, or another surface of
    the same vertices and triangles, gets a copy of the first result."""
    shape = tuple(int(n) for n in shape)
    box, part = voxelize_box(surface, affine, shape, centres=centres, by=by)
    out = np.zeros(shape, dtype=bool)
    if box is not None:
        out[box] = part
    return out


def voxelize_box(surface: Surface, affine: NDArray, shape: tuple[int, int, int], *,
                 centres: bool = False, by: str = "winding"
                 ) -> tuple[tuple[slice, ...] | None, NDArray[np.bool_] | None]:
    """What :func:`voxelize` gives, as the smallest box of the grid that holds its voxels
    and the mask on that box (``(None, None)`` where no voxel is inside): a structure's
    voxels without a mask of the whole grid."""
    affine = np.asarray(affine, float)
    shape = tuple(int(n) for n in shape)
    if by not in ("fill", "winding"):
        raise ValueError(f"by must be fill or winding, got {by!r}")
    key = (affine.tobytes(), shape, bool(centres), by)
    made = _voxelized(surface)
    with _VOXELIZED_LOCK:
        hit = made.get(key)
    if hit is None:
        hit = _pack(*_voxelize(surface, affine, shape, centres, by))
        with _VOXELIZED_LOCK:
            made[key] = hit
    return _unpack(hit)


def voxelize_at(surface: Surface, affine: NDArray, shape: tuple[int, int, int],
                voxels: NDArray) -> NDArray[np.bool_]:
    """What :func:`voxelize` (``by="winding"``, without ``centres``) gives at ``voxels``
    (M, 3 indices on the grid), to the bit, computed there alone where the surface is not
    one closed piece: a thin band around a skeleton's surface costs its band, not its whole
    box. ``False`` off the grid."""
    affine = np.asarray(affine, float)
    shape = tuple(int(n) for n in shape)
    voxels = np.asarray(voxels, np.int64).reshape(-1, 3)
    ijk = _sample_voxels(surface, affine)
    ok = np.all((ijk >= 0) & (ijk < shape), axis=1)
    if not ok.any() or not len(voxels):
        return np.zeros(len(voxels), bool)
    if is_closed(surface) and vertex_components(surface).max() == 0:
        whole = voxelize(surface, affine, shape)
        on = np.all((voxels >= 0) & (voxels < shape), axis=1)
        out = np.zeros(len(voxels), bool)
        out[on] = whole[tuple(voxels[on].T)]
        return out
    return _soup_inside(surface, affine, shape, ijk[ok], ijk.min(0) - 2, ijk.max(0) + 3,
                        False, at=voxels)


def _pack(box: tuple[slice, ...] | None, part: NDArray[np.bool_] | None):
    """A mask on the box ``box`` of a grid as its bounding box on the grid and its bits."""
    inner = None if box is None else mask_box(part)
    if inner is None:
        return None, None, ()
    part = part[inner]
    box = tuple(slice(b.start + i.start, b.start + i.stop) for b, i in zip(box, inner))
    return box, np.packbits(part, axis=None), part.shape


def _unpack(packed) -> tuple[tuple[slice, ...] | None, NDArray[np.bool_] | None]:
    box, bits, part_shape = packed
    if bits is None:
        return None, None
    n = int(np.prod(part_shape))
    return box, np.unpackbits(bits, count=n).astype(bool).reshape(part_shape)


def _voxelize(surface: Surface, affine: NDArray, shape: tuple[int, int, int], centres: bool,
              by: str) -> tuple[tuple[slice, ...] | None, NDArray[np.bool_] | None]:
    """:func:`voxelize` on the part of the grid the surface's box covers: that part's box
    and its mask (``(None, None)`` where the surface misses the grid)."""
    from scipy import ndimage

    ijk = _sample_voxels(surface, affine)
    ok = np.all((ijk >= 0) & (ijk < shape), axis=1)
    if not ok.any():
        return None, None
    # work in the surface's own box (two voxels of margin), not on the whole grid, and beyond
    # the grid where the surface leaves it: a structure cut by the field of view is filled
    # whole, then cropped
    lo = ijk.min(0) - 2
    hi = ijk.max(0) + 3
    if by == "winding" and (not is_closed(surface) or vertex_components(surface).max() > 0):
        return _soup_inside(surface, affine, shape, ijk[ok], lo, hi, centres)
    box = tuple(int(b - a) for a, b in zip(lo, hi))
    shell = np.zeros(box, dtype=bool)
    shell[tuple((ijk - lo).T)] = True
    shell = ndimage.binary_closing(shell, iterations=1) | shell
    filled = ndimage.binary_fill_holes(shell)
    if filled.sum() < 1.5 * shell.sum():
        votes = np.zeros(box, np.uint8)
        for axis in range(3):
            moved = np.moveaxis(shell, axis, 0)
            votes += np.moveaxis(np.stack([ndimage.binary_fill_holes(s) for s in moved]), 0,
                                 axis)
        filled = (votes >= 2) | shell
    # the part of the box on the grid
    g_lo = np.maximum(lo, 0)
    g_hi = np.minimum(hi, shape)
    inner = tuple(slice(int(a - o), int(b - o)) for a, b, o in zip(g_lo, g_hi, lo))
    filled, shell = filled[inner], shell[inner]
    if centres:
        filled &= ~_outside_centres(surface, shell, g_lo, affine)
    return tuple(slice(int(a), int(b)) for a, b in zip(g_lo, g_hi)), filled


def is_closed(surface: Surface) -> bool:
    """Whether every edge of ``surface`` borders exactly two triangles (a closed manifold,
    or several)."""
    f = np.asarray(surface.faces, np.int64)
    if len(f) < 4:
        return False
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    key = np.sort(edges[:, 0] * (int(f.max()) + 1) + edges[:, 1])    # one integer an edge
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1], True])
    return bool((np.diff(starts) == 2).all())


def winding_numbers(surface: Surface, points: NDArray) -> NDArray[np.float64]:
    """The generalized winding number of ``surface`` at ``points`` (N, 3; RAS mm): how many
    times the surface wraps around each point, signed so that its inside reads positive. It
    is 1 inside a closed surface and 0 outside, and for a triangle soup with holes a smooth
    vote that still reads about 1 inside (Jacobson, Kavan, Sorkine-Hornung, SIGGRAPH 2013;
    libigl's fast hierarchical evaluation, Barill et al. 2018)."""
    points = np.ascontiguousarray(np.asarray(points, float).reshape(-1, 3))
    if not len(points) or not len(surface.faces):
        return np.zeros(len(points))
    w = winding_tree(surface).winding_number(points)
    return w if surface.volume_mm3() >= 0 else -w


#: :func:`winds_around` reads the winding number first at a lower accuracy of libigl's
#: hierarchy (``accuracy_scale`` 1.25, against its default 2: far clusters of triangles taken
#: by their expansion from 1.25 of their radius on, not 2; 2.5 times faster), and again at
#: the default where that reading lies within ``_CLOSE`` of half a turn. Measured on every
#: structure of BodyParts3D and of the phantom reference (17 million points: a grid over each
#: one's box, and points scattered about its surface), the first reading was never more than
#: 0.11 off the default's: the answer at half a turn is the default's at every point.
_ROUGH, _CLOSE = 1.25, 0.3


def winds_around(surface: Surface, points: NDArray, *, tree=None) -> NDArray[np.bool_]:
    """Whether ``surface`` winds around each of ``points`` (N, 3; RAS mm) at least half a
    turn: ``winding_numbers(surface, points) >= 0.5``, read at a lower accuracy first
    (:data:`_ROUGH`) and at the full one only where that reading is near half a turn.
    ``tree``: the surface's hierarchy (:func:`winding_tree`), when the caller asks again."""
    points = np.ascontiguousarray(np.asarray(points, float).reshape(-1, 3))
    if not len(points) or not len(surface.faces):
        return np.zeros(len(points), bool)
    tree = winding_tree(surface) if tree is None else tree
    sign = 1.0 if surface.volume_mm3() >= 0 else -1.0
    w = sign * tree.winding_number(points, _ROUGH)
    close = np.flatnonzero(np.abs(w - 0.5) < _CLOSE)
    if len(close):
        w[close] = sign * tree.winding_number(np.ascontiguousarray(points[close]))
    return w >= 0.5


def winding_tree(surface: Surface):
    """libigl's hierarchy of ``surface``'s triangles for its winding numbers (about 200 bytes
    a triangle: built for the queries at hand, not kept with the surface)."""
    import igl

    tree = igl.FastWindingNumberBVH()
    tree.init(np.ascontiguousarray(surface.points_ras_mm, float),
              np.ascontiguousarray(surface.faces, np.int64))
    return tree


def winding_inside(surface: Surface, affine: NDArray, lo, hi, *,
                   exact: NDArray[np.bool_] | None = None,
                   at: NDArray | None = None) -> NDArray[np.bool_]:
    """The voxels of the box ``lo:hi`` (voxel indices on the grid of ``affine``) whose centres
    ``surface`` winds around at least half a turn (:func:`winds_around`).

    The winding number is evaluated on a lattice of every few voxels (about 3 mm), and again
    exactly in each cell whose corners disagree and at the voxels of ``exact`` (a mask on the
    box: those the surface touches, where a part thinner than a cell, or a cavity, may hide
    between the corners).

    With ``at`` (M, 3 indices on the box), the answer at those voxels alone, the same as the
    whole box's there, from the lattice's nodes at the corners of their cells only (a band
    around a skeleton's surface, not its whole box)."""
    affine = np.asarray(affine, float)
    lo, hi = np.asarray(lo, int), np.asarray(hi, int)
    box = tuple(int(v) for v in hi - lo)
    spacing = np.linalg.norm(affine[:3, :3], axis=0)
    stride = np.clip(np.floor(3.0 / spacing), 2, 4).astype(int)
    nodes = [np.unique(np.r_[np.arange(0, n, s), n - 1]) for n, s in zip(box, stride)]

    tree = None                      # the surface's hierarchy, built at the first query

    def inside(ijk):
        nonlocal tree
        if tree is None and len(ijk) and len(surface.faces):
            tree = winding_tree(surface)
        return winds_around(surface, (ijk + lo) @ affine[:3, :3].T + affine[:3, 3], tree=tree)

    if at is not None:
        return _winding_inside_at(inside, nodes, box, np.asarray(at, np.int64), exact)
    lattice = np.stack(np.meshgrid(*nodes, indexing="ij"), -1).reshape(-1, 3)
    node_in = inside(lattice).reshape([len(n) for n in nodes])
    if min(node_in.shape) > 1:      # each cell: all of its corners in, or all out
        a, b, c = (n - 1 for n in node_in.shape)
        corners = [node_in[i:a + i, j:b + j, k:c + k] for i in (0, 1) for j in (0, 1)
                   for k in (0, 1)]
        all_in = np.logical_and.reduce(corners)
        any_in = np.logical_or.reduce(corners)
        cell = [np.clip(np.searchsorted(n, np.arange(b), side="right") - 1, 0, len(n) - 2)
                for n, b in zip(nodes, box)]
        out = all_in[np.ix_(*cell)]
        unsure = out != any_in[np.ix_(*cell)]
    else:                           # a box one voxel thick: every voxel exactly
        out = np.zeros(box, bool)
        unsure = np.ones(box, bool)
    if exact is not None:
        unsure |= exact
    # the nodes are known (an eighth of the voxels where the cells disagree, at every other)
    out[np.ix_(*nodes)] = node_in
    unsure[np.ix_(*nodes)] = False
    idx = np.argwhere(unsure)
    out[tuple(idx.T)] = inside(idx)
    return out


def _winding_inside_at(inside, nodes, box, voxels, exact):
    """:func:`winding_inside` at ``voxels`` (M, 3 on the box) alone: the lattice's nodes
    evaluated at the corners of their cells only."""
    if min(len(n) for n in nodes) > 1:
        cell = np.column_stack([
            np.clip(np.searchsorted(n, voxels[:, k], side="right") - 1, 0, len(n) - 2)
            for k, n in enumerate(nodes)])
        dims = tuple(len(n) for n in nodes)
        first = np.ravel_multi_index(tuple(cell.T), dims)
        steps = [int(np.ravel_multi_index(d, dims)) for d in np.ndindex(2, 2, 2)]
        marked = np.zeros(int(np.prod(dims)), bool)     # np.unique's, marking the lattice
        for d in steps:
            marked[first + d] = True
        corners = np.flatnonzero(marked)
        node_in = np.zeros(dims, bool).ravel()
        node_in[corners] = inside(np.column_stack(
            [n[c] for n, c in zip(nodes, np.unravel_index(corners, dims))]))
        corner_in = np.stack([node_in[first + d] for d in steps])
        out = corner_in.all(axis=0)
        unsure = out != corner_in.any(axis=0)
    else:
        out = np.zeros(len(voxels), bool)
        unsure = np.ones(len(voxels), bool)
    if exact is not None:
        unsure |= exact[tuple(voxels.T)]
    out[unsure] = inside(voxels[unsure])
    return out


def _soup_inside(surface, affine, shape, ijk, lo, hi, centres, at=None):
    """:func:`_voxelize` for a surface that is not closed: the winding number on the grid's
    part of the box ``lo:hi``, plus the voxels the surface touches (``ijk``) unless
    ``centres`` (that part's box and its mask). With ``at`` (M, 3 voxels of the grid), the
    answer at those alone."""
    g_lo, g_hi = np.maximum(lo, 0), np.minimum(hi, shape)
    touched = np.zeros(tuple(int(v) for v in g_hi - g_lo), bool)
    touched[tuple((ijk - g_lo).T)] = True
    if at is not None:
        at = np.asarray(at, np.int64)
        on = np.all((at >= g_lo) & (at < g_hi), axis=1)
        out = np.zeros(len(at), bool)
        local = at[on] - g_lo
        out[on] = winding_inside(surface, affine, g_lo, g_hi, exact=touched, at=local)
        if not centres:
            out[on] |= touched[tuple(local.T)]
        return out
    filled = winding_inside(surface, affine, g_lo, g_hi, exact=touched)
    if not centres:
        filled |= touched
    return tuple(slice(int(a), int(b)) for a, b in zip(g_lo, g_hi)), filled


def _outside_centres(surface: Surface, shell: NDArray, lo: NDArray, affine: NDArray
                     ) -> NDArray[np.bool_]:
    """Of the ``shell`` voxels (a box whose first voxel is ``lo`` on the grid of ``affine``),
    those whose centre lies outside ``surface``."""
    idx = np.argwhere(shell)
    centre = (idx + lo) @ affine[:3, :3].T + affine[:3, 3]
    cp = closest_points(surface, centre)
    normals = surface.vertex_normals()
    n = np.einsum("nk,nkc->nc", cp.bary, normals[surface.faces[cp.face]])
    outward = 1.0 if surface.volume_mm3() >= 0 else -1.0
    out = np.zeros(shell.shape, dtype=bool)
    out[tuple(idx.T)] = outward * np.einsum("nc,nc->n", centre - cp.points, n) > 0
    return out
