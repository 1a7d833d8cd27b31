"""Fat thickness under the skin: the paper's forest of shortest paths (section 5).

Every skin voxel is the root of a tree. Shortest paths run from the skin through subcutaneous fat
voxels only, over the 26-neighbour grid with edge lengths in mm from the scan's affine (so
anisotropic and oblique voxels are measured as they are). Each fat voxel joins the tree of its
nearest root; a root's fat thickness is the largest distance to a voxel of its tree.

The forest is computed by Dijkstra's algorithm with a bucket queue whose bucket width is the
shortest edge length: every voxel in the current bucket is final (no path through an unsettled
voxel can be shorter), so whole buckets are relaxed at once with array operations. The result is
the exact Dijkstra forest, without building a graph.

Two distances are kept per fat voxel: the path length along the tree (the sum of its edge
lengths) and the straight distance to its root. A 26-neighbour path overestimates the straight
distance by up to 8 % between the lattice directions; ``thickness_from="euclidean"`` (the default)
measures each tree by the straight distance from its root to its farthest voxel, which is the
thickness of a fat layer whose trees run along its normal; ``"path"`` uses the path length, as a
literal reading of the paper.

A skin voxel that roots no fat because another skin voxel lies between it and the fat (a skin
more than one voxel thick) takes the thickness of the nearest skin voxel that does, within the
skin layer: its fat is the same fat. A skin voxel with no fat under it gets 0.
"""

from __future__ import annotations

import itertools
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from .volume import LabelVolume, Volume, inner_face, mask_box

__all__ = ["ForestParams", "ThicknessForest", "fat_forest", "reachable_fat", "thickness_forest",
           "thickness_summary"]


@dataclass(frozen=True)
class ForestParams:
    """Parameters of the shortest-path forest.

    Parameters
    ----------
    thickness_from : {"euclidean", "path"}
        How a tree's size is measured (see the module notes).
    max_depth_mm : float or None
        Fat farther than this from every root (along the paths) is left out of the forest.
    inherit_mm : float or None
        How far into the skin layer a skin voxel without a tree looks for one that has a tree
        (default: 2.5 x the largest voxel spacing).
    interfaces : {"auto", "labels", "image"}
        Where the lengths come from, once the forest has said which fat is whose: ``labels``, the
        forest's own (``thickness_from``: voxel lengths of the label map); ``image``, the skin/fat
        and fat/muscle interfaces read on the image along the normal, within the voxel
        (:func:`mri_anatomy.subvoxel.profile_thickness`); ``auto`` (the default): ``image`` for
        ``t1`` and ``dixon``, ``labels`` for the others. Measured on the layered trunk
        (``benchmarks/bench_thickness.py --accuracy``; skin 1.2-3.5 mm, fat 6.7-29 mm) at 3 mm
        voxels, median and 90th percentile of the absolute error: T1 2.30/3.49 mm with the labels,
        0.24/0.57 with the image (at 1 mm 0.10/0.28, at 2 mm 0.18/0.43, at 4 mm 0.33/0.81); Dixon
        0.89/2.22 and 0.17/0.42; CT 0.95/2.64 and 0.34/0.81 (its skin read too: 1 mm 0.12/0.33, 2 mm
        0.25/0.58), but on the real CT torso (3 mm) the BodyParts3D transfer's mean Dice over 21
        structures was 0.534 with the image against 0.563 with the labels (2026-12-24; earlier
        0.544 against 0.562); with the fascia sought within a voxel of the labels' (the
        septa across its fat had ended the layer early on 30 % of the rows), 0.558 against
        0.562, so CT keeps the labels. On the phantom of
        :mod:`mri_anatomy.phantom` (a constant 2 mm skin), T1: lean at 3.5 x 3.5 x 6 mm (2.9 mm of
        fat) 0.88/2.34 with the labels, 0.82/2.67 with the image; obese at 3 mm 2.21/11.3 and
        0.91/2.11; android at 3.5 x 3.5 x 6 mm 2.59/4.60 and 0.87/2.36. T2-FS (fat darker than the
        edge's level, halfway from the air to the bright skin), read on the image with its skin
        solved from four moments of the slope (:func:`mri_anatomy.subvoxel._lengths_from_ridge`):
        1 mm 0.14/0.37, 2 mm 0.20/0.48, 3 mm 0.26/0.66, 1 x 1 x 5 mm 0.24/0.57, 0.8 x 0.8 x 6 mm
        0.36/0.82, against 0.60/1.26, 0.62/1.59, 0.87/4.05, 0.56/1.42 and 0.72/13.8 with the
        labels (2026-12-24); but on the ten CHAOS scans (``benchmarks/bench_real.py``, 1.25 x 1.25
        x 7.7 mm) the reading ran past the labels' 30 mm cap (median 9-14 mm against 6) and the
        four organs' mean Dice was 0.626 with the image against 0.648 with the labels (earlier,
        with the skin's level from three moments, 0.553 against 0.612), so T2-FS keeps the
        labels.
    skin_from : {"auto", "image", "constant"}
        With ``interfaces: image``, the skin's thickness (taken off the edge-to-fascia length):
        ``image``, what the layer lacks of the fat's signal, the skin's level read where the image
        resolves the skin (T1 at about 2 mm and finer), else from the moments of the profile's slope
        on one image (:mod:`mri_anatomy.subvoxel`), and on Dixon's fat fraction taken as the tissue
        under the fat's; on CT, whose bright skin and dark air make the signal the layer lacks
        six times as sensitive to the edge as to the skin, the skin's inner face is read from the
        slope's moments alone (:func:`mri_anatomy.subvoxel._lengths_from_moments`); ``constant``,
        the segmentation's ``skin_mm``; ``auto``: ``image`` (on T2-FS, whose skin is a bright
        ridge between the air and the suppressed fat, its level is solved for with its place: at
        3 mm the skin reads 0.11/0.32 mm off, where from three moments it read 1.5-1.7 mm too
        thick). At 3 mm voxels: T1 0.24/0.57 mm with the skin read
        (0.47/0.90 with its level taken as the tissue's under the fat), 0.51/1.10 with 2 mm;
        Dixon 0.17/0.42 and 0.53/1.40; CT 0.34/0.80 and 0.74/1.76 (read from what the layer
        lacks, 2.02/3.09).
    """

    thickness_from: str = "fascia"
    max_depth_mm: float | None = None
    inherit_mm: float | None = None
    interfaces: str = "auto"
    skin_from: str = "auto"

    def __post_init__(self):
        if self.interfaces not in ("auto", "image", "labels"):
            raise ValueError(f"interfaces must be 'auto', 'image' or 'labels', got "
                             f"{self.interfaces!r}")
        if self.skin_from not in ("auto", "image", "constant"):
            raise ValueError(f"skin_from must be 'auto', 'image' or 'constant', got "
                             f"{self.skin_from!r}")
        if self.thickness_from not in ("euclidean", "path", "fascia"):
            raise ValueError(f"thickness_from must be 'euclidean', 'path' or 'fascia', got "
                             f"{self.thickness_from!r}")
        for name in ("max_depth_mm", "inherit_mm"):
            value = getattr(self, name)
            if value is not None and not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be positive, got {value!r}")


@dataclass(frozen=True, eq=False, repr=False)
class ThicknessForest:
    """The forest of shortest paths from the skin through the fat, on a scan's grid.

    All voxel references are flat indices into the grid (``np.ravel_multi_index`` of ``ijk``,
    C order).

    Attributes
    ----------
    shape, affine : the grid
    fat_index : (F,) int32 (int64 on grids of 2**31 voxels or more), the fat voxels reached
        from the skin (sorted)
    root : (F,) int32 or int64, each fat voxel's root skin voxel
    predecessor : (F,) int32 or int64, the previous voxel on its path (a fat voxel, or the root)
    path_mm : (F,) float32, path length from the root along the tree
    straight_mm : (F,) float32, straight distance to the root
    skin_index : (K,) int64, every skin voxel (sorted)
    thickness_mm : (K,) float64, fat thickness under each skin voxel (0 where there is none)
    rooted : (K,) bool, whether the skin voxel roots a tree of its own
    params : ForestParams
    skin_mm : (K,) float64 or None, the skin's own thickness under each skin voxel where the
        image was read for it (:mod:`mri_anatomy.subvoxel`; NaN where it was not), else None
    """

    shape: tuple[int, int, int]
    affine: NDArray[np.float64]
    fat_index: NDArray[np.integer]
    root: NDArray[np.integer]
    predecessor: NDArray[np.integer]
    path_mm: NDArray[np.float32]
    straight_mm: NDArray[np.float32]
    skin_index: NDArray[np.int64]
    thickness_mm: NDArray[np.float64]
    rooted: NDArray[np.bool_]
    params: ForestParams = field(default_factory=ForestParams)
    skin_mm: NDArray[np.float64] | None = None

    def __post_init__(self):
        for name in ("fat_index", "root", "predecessor", "path_mm", "straight_mm", "skin_index",
                     "thickness_mm", "rooted", "skin_mm"):
            if getattr(self, name) is None:
                continue
            arr = np.asarray(getattr(self, name)).view()
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def n_fat(self) -> int:
        return len(self.fat_index)

    @property
    def n_skin(self) -> int:
        return len(self.skin_index)

    def skin_ijk(self) -> NDArray[np.int64]:
        return np.column_stack(np.unravel_index(self.skin_index, self.shape))

    def skin_points_ras(self) -> NDArray[np.float64]:
        """RAS mm of every skin voxel centre, shape (K, 3)."""
        ijk = self.skin_ijk().astype(float)
        return ijk @ self.affine[:3, :3].T + self.affine[:3, 3]

    def thickness_volume(self, *, trees: bool = True) -> Volume:
        """Fat thickness (mm) on the scan's grid: at every skin voxel its own, and (with
        ``trees``) at every fat voxel of the forest its tree's (the skin point's it belongs
        to); 0 elsewhere."""
        data = np.zeros(int(np.prod(self.shape)), np.float32)
        if trees and len(self.fat_index):
            data[self.fat_index] = self.thickness_mm[np.searchsorted(self.skin_index,
                                                                     self.root)]
        data[self.skin_index] = self.thickness_mm
        return Volume(data.reshape(self.shape), self.affine)

    def depth_volume(self, *, kind: str = "path") -> Volume:
        """Distance from the skin (mm) at every fat voxel of the forest, 0 elsewhere."""
        values = {"path": self.path_mm, "straight": self.straight_mm}[kind]
        data = np.zeros(int(np.prod(self.shape)), np.float32)
        data[self.fat_index] = values
        return Volume(data.reshape(self.shape), self.affine)

    def root_volume(self) -> Volume:
        """Each forest voxel's root (flat skin index), -1 elsewhere: the trees, for display."""
        data = np.full(int(np.prod(self.shape)), -1, np.int64)
        data[self.fat_index] = self.root
        data[self.skin_index] = self.skin_index
        return Volume(data.reshape(self.shape), self.affine)

    def tree(self, skin_voxel: int) -> NDArray[np.int64]:
        """Flat indices of the fat voxels in the tree of a skin voxel."""
        return self.fat_index[self.root == skin_voxel]

    def path(self, fat_voxel: int) -> list[int]:
        """The voxels from a fat voxel back to its root (flat indices, root last)."""
        out = [int(fat_voxel)]
        where = np.searchsorted(self.fat_index, fat_voxel)
        if where >= self.n_fat or self.fat_index[where] != fat_voxel:
            raise KeyError(f"voxel {fat_voxel} is not in the forest")
        while True:
            prev = int(self.predecessor[where])
            out.append(prev)
            where = np.searchsorted(self.fat_index, prev)
            if where >= self.n_fat or self.fat_index[where] != prev:
                return out  # reached the root

    def deepest(self) -> NDArray[np.int64]:
        """For each skin voxel (in ``skin_index`` order), the fat voxel of its tree farthest
        from it along the tree (flat index; -1 where it roots no tree)."""
        pos = np.searchsorted(self.skin_index, self.root)
        order = np.lexsort((self.path_mm, pos))
        last = np.ones(len(order), bool)
        last[:-1] = pos[order][1:] != pos[order][:-1]
        out = np.full(self.n_skin, -1, np.int64)
        out[pos[order][last]] = self.fat_index[order][last]
        return out

    def branches(self, skin_positions, *, deepest: NDArray | None = None) -> NDArray[np.int64]:
        """The path from each of the given skin voxels (positions in ``skin_index``) to the
        deepest voxel of its tree (:meth:`deepest`, or ``deepest`` as it returned it): flat
        indices, root first, one row per skin voxel, padded with -1 (a row of the root alone
        where it roots no tree)."""
        skin_positions = np.asarray(skin_positions, np.int64)
        cur = (self.deepest() if deepest is None else deepest)[skin_positions]
        rows = [np.where(cur >= 0, cur, self.skin_index[skin_positions])]
        # the rows still on a path, and where their current voxel lies in fat_index; every
        # voxel on a path is a fat voxel of the forest but the root that ends it
        live = np.flatnonzero(cur >= 0)
        where = np.searchsorted(self.fat_index, cur[live])
        while len(live):
            prev = np.full(len(cur), -1, np.int64)
            prev[live] = self.predecessor[where]
            rows.append(prev)
            w = np.searchsorted(self.fat_index, prev[live])
            inside = (w < self.n_fat) & (self.fat_index[np.minimum(w, self.n_fat - 1)]
                                          == prev[live])
            live, where = live[inside], w[inside]
        # each row runs leaf -> root (the root alone where there is no tree), then -1: turn
        # its valid prefix round
        out = np.stack(rows, axis=1)
        n = (out >= 0).sum(axis=1)
        src = n[:, None] - 1 - np.arange(out.shape[1])
        return np.where(src >= 0, np.take_along_axis(out, np.maximum(src, 0), axis=1), -1)

    def __repr__(self) -> str:
        t = self.thickness_mm[self.thickness_mm > 0]
        stats = (f"median {np.median(t):.1f} mm, max {t.max():.1f} mm" if t.size else "no fat")
        return (f"ThicknessForest({self.n_skin} skin voxels, {self.n_fat} fat voxels, "
                f"{int(self.rooted.sum())} trees; thickness {stats})")


def _offsets(affine: NDArray) -> tuple[NDArray, NDArray]:
    steps = np.array([d for d in itertools.product((-1, 0, 1), repeat=3) if any(d)])
    lengths = np.linalg.norm(steps @ np.asarray(affine)[:3, :3].T, axis=1)
    return steps, lengths


def _shortest_paths(skin: NDArray[np.bool_], fat: NDArray[np.bool_], affine: NDArray,
                    limit: float, *, trees: bool = True):
    """Dijkstra from every skin voxel through the fat voxels (bucket queue, see the module).

    Returns ``(skin_index, fat_all, dist, root, pred)``: the flat indices of the skin and fat
    voxels, and per node (skin first, then fat) its distance (inf where not reached), its root
    (position in ``skin_index``) and its predecessor (node number), both -1 for unreached fat.
    Node numbers are int32 whenever they fit. Without ``trees`` only the distances are kept
    (``root`` and ``pred`` are None).
    """
    shape = skin.shape
    skin_index = np.flatnonzero(skin)
    fat_all = np.flatnonzero(fat)
    n_roots, n_fat = len(skin_index), len(fat_all)
    steps, lengths = _offsets(affine)
    delta = float(lengths.min())

    # padded grid: a one-voxel margin means no neighbour ever wraps around an edge
    padded = tuple(n + 2 for n in shape)
    small = int(np.prod(padded)) < 2**31 - 1 and n_roots + n_fat < 2**31 - 1
    index_type = np.int32 if small else np.int64  # halves the memory traffic of the gathers
    strides = np.array([padded[1] * padded[2], padded[2], 1], dtype=np.int64)
    node_pos = np.empty(n_roots + n_fat, dtype=index_type)
    for first, flat in ((0, skin_index), (n_roots, fat_all)):
        for sl in _chunks(len(flat)):
            ijk = np.unravel_index(flat[sl], shape)
            node_pos[first + sl.start:first + sl.stop] = \
                (ijk[0] + 1) * strides[0] + (ijk[1] + 1) * strides[1] + (ijk[2] + 1)
    lookup = np.full(int(np.prod(padded)), -1, dtype=index_type)
    lookup[node_pos[n_roots:]] = np.arange(n_roots, n_roots + n_fat, dtype=index_type)
    offsets = (steps @ strides).astype(index_type)

    dist = np.full(n_roots + n_fat, np.inf)
    dist[:n_roots] = 0.0
    root = pred = None
    if trees:
        root = np.full(n_roots + n_fat, -1, dtype=index_type)
        root[:n_roots] = np.arange(n_roots, dtype=index_type)
        pred = np.full(n_roots + n_fat, -1, dtype=index_type)
    is_open = np.zeros(n_roots + n_fat, dtype=bool)
    is_open[:n_roots] = True
    open_nodes = np.arange(n_roots, dtype=index_type)
    bucket_end = delta * (1 - 1e-9)

    def candidates(pos, d_band, band, chunk):
        """Relaxations of one bucket along some offsets, against the bucket's start state."""
        out = []
        for off, w in chunk:
            nb = lookup[pos + off]
            ok = nb >= 0
            if not ok.any():
                out.append(None)
                continue
            tgt = nb[ok]
            cand = d_band[ok] + w
            better = (cand < dist[tgt]) & (cand <= limit)
            out.append((tgt[better], cand[better], band[ok][better]) if better.any() else None)
        return out

    workers = min(2, os.cpu_count() or 1)
    pairs = list(zip(offsets, lengths))
    chunks = [pairs[i::workers] for i in range(workers)]
    order = [i for c in range(workers) for i in range(c, len(pairs), workers)]
    pool = ThreadPoolExecutor(max_workers=workers) if workers > 1 else None
    try:
        while open_nodes.size:
            d_open = dist[open_nodes]
            in_band = d_open < bucket_end
            if not in_band.any():
                bucket_end = float(d_open.min()) + delta * (1 - 1e-9)
                continue
            band = open_nodes[in_band]
            open_nodes = open_nodes[~in_band]
            is_open[band] = False
            pos = node_pos[band]
            d_band = dist[band]
            if pool is not None and len(band) > 4096:
                parts = list(pool.map(lambda c: candidates(pos, d_band, band, c), chunks))
            else:
                parts = [candidates(pos, d_band, band, c) for c in chunks]
            found = [None] * len(pairs)
            for slot, result in zip(order, (r for part in parts for r in part)):
                found[slot] = result
            updated = []
            for result in found:  # applied in offset order: the same forest as one at a time
                if result is None:
                    continue
                tgt, cand, src = result
                better = cand < dist[tgt]  # an earlier offset may have come closer since
                tgt, cand, src = tgt[better], cand[better], src[better]
                dist[tgt] = cand
                if trees:
                    root[tgt] = root[src]
                    pred[tgt] = src
                fresh = tgt[~is_open[tgt]]  # one offset never reaches a voxel twice
                is_open[fresh] = True
                updated.append(fresh)
            if updated:
                open_nodes = np.concatenate([open_nodes, *updated])
            bucket_end += delta
    finally:
        if pool is not None:
            pool.shutdown()
    return skin_index, fat_all, dist, root, pred


def _chunks(n: int, size: int = 1 << 21):
    return (slice(i, min(i + size, n)) for i in range(0, n, size))


def _masks(skin, fat, affine):
    skin = np.asarray(skin, dtype=bool)
    fat = np.asarray(fat, dtype=bool)
    if skin.shape != fat.shape or skin.ndim != 3:
        raise ValueError(f"skin and fat must be 3-D masks of one shape, got {skin.shape} and "
                         f"{fat.shape}")
    return skin, fat & ~skin, np.asarray(affine, dtype=np.float64)


def reachable_fat(skin: NDArray[np.bool_], fat: NDArray[np.bool_], affine, *,
                  max_depth_mm: float | None = None) -> NDArray[np.bool_]:
    """The ``fat`` voxels joined to a ``skin`` voxel by a path through fat no longer than
    ``max_depth_mm`` (the voxels :func:`fat_forest` would put in its trees), as a mask; without
    the trees' bookkeeping, so at a fraction of the forest's memory."""
    skin, fat, affine = _masks(skin, fat, affine)
    limit = np.inf if max_depth_mm is None else float(max_depth_mm)
    _, fat_all, dist, _, _ = _shortest_paths(skin, fat, affine, limit, trees=False)
    out = np.zeros(skin.shape, dtype=bool)
    out.flat[fat_all[np.isfinite(dist[len(dist) - len(fat_all):])]] = True
    return out


def fat_forest(skin: NDArray[np.bool_], fat: NDArray[np.bool_], affine, *,
               params: ForestParams = ForestParams()) -> ThicknessForest:
    """The shortest-path forest from ``skin`` voxels through ``fat`` voxels.

    Parameters
    ----------
    skin, fat : (I, J, K) bool arrays
        Roots and the voxels paths may cross. A voxel in both counts as skin.
    affine : (4, 4) array
        The grid's voxel-to-RAS affine: edge lengths are ``|A @ step|`` in mm.
    params : ForestParams

    Returns
    -------
    ThicknessForest
    """
    skin, fat, affine = _masks(skin, fat, affine)
    shape = skin.shape
    limit = np.inf if params.max_depth_mm is None else float(params.max_depth_mm)
    skin_index, fat_all, dist, root, pred = _shortest_paths(skin, fat, affine, limit)
    n_roots = len(skin_index)
    reached = np.flatnonzero(np.isfinite(dist[n_roots:]))
    path_mm = dist[n_roots + reached].astype(np.float32)
    del dist
    root_local = root[n_roots + reached]
    del root
    # predecessors as flat grid indices (a skin voxel's, or a reached fat voxel's)
    flat_type = np.int32 if root_local.dtype == np.int32 else np.int64
    pred_node = pred[n_roots + reached]
    del pred
    pred_flat = np.empty(len(pred_node), flat_type)
    from_skin = pred_node < n_roots
    pred_flat[from_skin] = skin_index[pred_node[from_skin]]
    pred_flat[~from_skin] = fat_all[pred_node[~from_skin] - n_roots]
    del pred_node, from_skin
    fat_index = fat_all[reached].astype(flat_type)
    del fat_all, reached
    root_flat = skin_index[root_local].astype(flat_type)
    straight = _straight_mm(fat_index, root_flat, shape, affine)

    rooted = np.zeros(n_roots, dtype=bool)
    rooted[root_local] = True
    # a tree is complete when it reaches the fascia: one of its deeper voxels touches the
    # tissue under the fat (voxels high in their tree that touch non-fat meet a speck of it)
    deepest = np.zeros(n_roots, np.float32)
    if len(root_local):
        np.maximum.at(deepest, root_local, straight)
    deep = np.flatnonzero(straight >= _DEEP_SHARE * deepest[root_local])
    voxel, mid, face = _fascia_interface(fat_index[deep], skin, fat, shape, affine)
    interface = (deep[voxel], mid, face)
    complete = np.zeros(n_roots, dtype=bool)
    complete[root_local[interface[0]]] = True
    thickness = np.zeros(n_roots)
    if params.thickness_from == "fascia":
        thickness, complete = _to_fascia(root_local, straight, interface, rooted, fat_index,
                                         skin_index, shape, affine)
    elif len(root_local):
        np.maximum.at(thickness, root_local,
                      straight if params.thickness_from == "euclidean" else path_mm)
    thickness = _from_complete_trees(thickness, rooted, complete, skin_index, shape, affine,
                                     params)
    return ThicknessForest(shape, affine, fat_index, root_flat, pred_flat, path_mm, straight,
                           skin_index, thickness, rooted, params)


def _straight_mm(fat_index, root_flat, shape, affine) -> NDArray[np.float32]:
    """Straight distance (mm) from each fat voxel to its root, chunk by chunk."""
    out = np.empty(len(fat_index), np.float32)
    m = affine[:3, :3]
    for sl in _chunks(len(fat_index)):
        step = np.subtract(np.unravel_index(fat_index[sl], shape),
                           np.unravel_index(root_flat[sl], shape))
        offset = m @ step
        out[sl] = np.sqrt(np.einsum("ij,ij->j", offset, offset))
    return out


#: a fascia voxel lies at least this share of its tree's depth below the root
_DEEP_SHARE = 0.6
#: fascia interface points averaged per root
_K_NEAREST = 24


def _to_fascia(root_local, straight, fascia, rooted, fat_index, skin_index, shape, affine):
    """Distance from each root to the fascia.

    The fascia is where fat meets the tissue under it: the midpoints between fascia voxels and
    their inner face neighbours (those deep in their tree: see :func:`fat_forest`). A root's
    thickness is the distance to a plane fitted to the nearest of these points that belong to
    its own tree or to trees rooted close by (under a curved skin the perpendicular foot often
    falls in a neighbour's tree) and face the root, less half a lattice step on the skin's side
    (the root's centre lies that far above the skin-fat interface, on average).

    Returns the thickness per skin voxel and which roots were measured so; the others keep the
    depth of their own tree, to be filled in from their neighbours.
    """
    from scipy.spatial import cKDTree

    fascia_voxel, mid_ijk, face_ijk = fascia
    n_roots = len(skin_index)
    out = np.zeros(n_roots)
    deepest = np.zeros(n_roots)
    np.maximum.at(deepest, root_local, straight)
    out[rooted] = deepest[rooted]
    measured = np.zeros(n_roots, dtype=bool)
    if not len(fascia_voxel):
        return out, measured
    m = affine[:3, :3]
    spacing = np.linalg.norm(m, axis=0)
    points = mid_ijk @ m.T
    faces = face_ijk @ m.T
    faces /= np.linalg.norm(faces, axis=1, keepdims=True)
    point_root = root_local[fascia_voxel]
    skin_xyz = np.column_stack(np.unravel_index(skin_index, shape)).astype(float) @ m.T
    roots = np.flatnonzero(rooted)
    k = min(_K_NEAREST, len(points))
    # sliding-midpoint splits: on lattice points (ties everywhere) twice as fast to query
    tree = cKDTree(points, balanced_tree=False, compact_nodes=False)
    axes = m / spacing  # unit voxel axes in world coordinates
    for sl in _chunks(len(roots), 1 << 16):  # (n, k, 3) arrays a chunk of roots at a time
        part = roots[sl]
        value, found = _fascia_plane(tree, k, skin_xyz[part], points, faces, skin_xyz,
                                     point_root, deepest[part], spacing, axes)
        out[part[found]] = value[found]
        measured[part[found]] = True
    return out, measured


def _fascia_plane(tree, k, xyz, points, faces, skin_xyz, point_root, deepest, spacing, axes):
    """Distance from roots at ``xyz`` to the fascia plane fitted near each (see _to_fascia);
    returns the distances and whether each root found fascia points."""
    dist, idx = tree.query(xyz, k=k, workers=-1)
    if k == 1:
        dist, idx = dist[:, None], idx[:, None]
    shift = skin_xyz[point_root[idx]] - xyz[:, None, :]
    lateral2 = np.einsum("nkc,nkc->nk", shift, shift)
    del shift
    # faces seen from the root: the floor of the layer, not a side wall where the fat ends
    rel = points[idx] - xyz[:, None, :]
    facing = np.einsum("nkc,nkc->nk", rel, faces[idx]) > 0.3 * dist
    ok = (lateral2 <= np.maximum(4.0 * spacing.max(), 0.5 * dist) ** 2) & facing & \
        (dist >= _DEEP_SHARE * deepest[:, None])
    count = ok.sum(axis=1)
    found = count > 0
    mean = np.where(found, (dist * ok).sum(axis=1) / np.maximum(count, 1), 0.0)
    # the fascia near each root as a plane fitted to its points: the distance to that plane
    weight = ok / np.maximum(count, 1)[:, None]
    centre = np.einsum("nk,nkc->nc", weight, rel)
    scatter = np.einsum("nk,nki,nkj->nij", weight, rel, rel, optimize=True) - \
        centre[:, :, None] * centre[:, None, :]
    _, vectors = np.linalg.eigh(scatter)
    normal = vectors[:, :, 0]
    planar = count >= 6
    to_plane = np.abs(np.einsum("nc,nc->n", centre, normal))
    mean = np.where(planar, to_plane, mean)
    # half a voxel along the direction to the fascia, on the skin's side
    nearest = np.where(planar[:, None], normal, points[idx[:, 0]] - xyz)
    unit = nearest / np.maximum(np.linalg.norm(nearest, axis=1, keepdims=True), 1e-12)
    # voxel centres step through the layer by the largest projection of a voxel edge on its
    # normal; a root's centre lies on average half such a step above the skin-fat interface
    half = 0.5 * np.max(np.abs(unit @ axes) * spacing, axis=1)
    return np.maximum(mean - half, 0.0), found


def _fascia_interface(fat_index, skin, fat, shape, affine, min_ml: float = 2.0):
    """The fat voxels that touch the tissue under the fascia, and the interface midpoints.

    Returns ``(voxel, midpoint_ijk, face_ijk)``: for every face where a fat voxel meets a voxel
    that is neither fat nor skin and lies in a large region of such voxels (the tissue under
    the fascia, not a speck of noise enclosed by the fat), the fat voxel's position in
    ``fat_index``, the face centre in (fractional) voxel indices, and the step from the fat
    voxel through that face.
    """
    from scipy import ndimage

    # on the box of the skin and the fat and a voxel around it: beyond it all is the tissue
    # the box's margin belongs to, one region with it, larger than min_ml wherever the
    # margin's smallest face is (otherwise on the whole grid)
    voxel_ml = 1e-3 * abs(np.linalg.det(np.asarray(affine)[:3, :3]))
    whole = tuple(slice(0, k) for k in shape)
    box = mask_box(skin | fat, 1) or whole
    face = inner_face(box, shape)
    if face is not None and face * voxel_ml < min_ml:
        box = whole
    origin = np.array([b.start for b in box])
    inner = ~(skin[box] | fat[box])
    labels, n = ndimage.label(inner)
    if n > 1:
        sizes = np.bincount(labels.ravel()) * voxel_ml
        big = sizes >= min_ml
        big[0] = False
        inner = big[labels]
    ijk = np.unravel_index(fat_index, shape)
    voxels, mids, faces = [], [], []
    for axis in range(3):
        for step in (-1, 1):
            nb = list(ijk)
            nb[axis] = nb[axis] + step
            inside = np.flatnonzero((nb[axis] >= 0) & (nb[axis] < shape[axis]))
            hit = inside[inner[tuple(c[inside] - o for c, o in zip(nb, origin))]]
            mid = np.column_stack([c[hit] for c in ijk]).astype(float)
            mid[:, axis] += 0.5 * step
            face = np.zeros((len(hit), 3))
            face[:, axis] = step
            voxels.append(hit)
            mids.append(mid)
            faces.append(face)
    return np.concatenate(voxels), np.vstack(mids), np.vstack(faces)


def _from_complete_trees(thickness, rooted, complete, skin_index, shape, affine, params):
    """Fill in the skin voxels that have no complete tree of their own.

    A root whose tree does not reach the fascia (its fat column was shared out among the trees
    of its neighbours, as happens under a convex skin, where columns converge) takes the
    thickness of the nearest complete tree's root within ``4 x`` the largest spacing; then a skin
    voxel that roots no tree (deeper skin voxels stand between it and the fat) takes the value
    of the nearest rooted skin voxel within ``inherit_mm``, the skin layer. Skin voxels with no
    fat under them keep 0.
    """
    from scipy.spatial import cKDTree

    spacing = np.linalg.norm(affine[:3, :3], axis=0)
    reach = params.inherit_mm if params.inherit_mm is not None else 2.5 * spacing.max()
    ijk = np.column_stack(np.unravel_index(skin_index, shape)).astype(float)
    xyz = ijk @ affine[:3, :3].T
    out = thickness.copy()

    def take(takers, donors, bound):
        if not takers.size or not donors.size:
            return
        dist, idx = cKDTree(xyz[donors], balanced_tree=False, compact_nodes=False).query(
            xyz[takers], k=1, distance_upper_bound=bound)
        ok = np.isfinite(dist)
        out[takers[ok]] = out[donors[idx[ok]]]

    pending = np.flatnonzero(rooted & ~complete)
    donors = np.flatnonzero(complete)
    for radius in (2.0, 4.0, 8.0, 16.0):  # nearest complete tree, looking farther each time
        if not pending.size:
            break
        before = out[pending].copy()
        take(pending, donors, radius * spacing.max())
        pending = pending[out[pending] == before]
    take(np.flatnonzero(~rooted), np.flatnonzero(rooted), reach)
    return out


def thickness_forest(labels: LabelVolume, *, skin: str = "skin", fat: str = "subcutaneous_fat",
                     params: ForestParams = ForestParams()) -> ThicknessForest:
    """The forest from a tissue label map (e.g. the output of :func:`mri_anatomy.segment`)."""
    return fat_forest(labels.mask(skin), labels.mask(fat), labels.affine, params=params)


def _stats(values: np.ndarray) -> dict:
    if not values.size:
        return {"n": 0}
    p = np.percentile(values, [10, 25, 50, 75, 90])
    return {"n": int(values.size), "mean_mm": float(values.mean()), "p10_mm": float(p[0]),
            "p25_mm": float(p[1]), "median_mm": float(p[2]), "p75_mm": float(p[3]),
            "p90_mm": float(p[4]), "max_mm": float(values.max())}


def thickness_summary(forest: ThicknessForest, labels: LabelVolume, *,
                      fat: str = "subcutaneous_fat") -> dict:
    """Thickness statistics over the skin voxels with fat under them: overall, by side of the
    body (anterior, posterior, right, left: the angle around the body's centre in each axial
    slice) and by third of the scanned height (inferior, middle, superior); and the volume of
    the ``fat`` the labels hold."""
    t = forest.thickness_mm
    with_fat = t > 0
    pts = forest.skin_points_ras()
    body = labels.data > 0
    # the fat the labels hold: the forest's, and skin voxels whose centre the image shows to
    # lie under the skin (:func:`mri_anatomy.subvoxel.skin_read_labels`)
    n_fat = int(np.count_nonzero(labels.mask(fat)))
    out = {"skin_voxels": int(forest.n_skin),
           "skin_voxels_with_fat": int(with_fat.sum()),
           "fat_voxels": n_fat,
           "fat_volume_ml": float(n_fat * abs(np.linalg.det(labels.affine[:3, :3])) / 1000.0),
           "overall": _stats(t[with_fat])}
    if not with_fat.any():
        return out
    # body centre per axial level, from the body's voxels (world z bins of one slab each)
    body_pts = labels.ijk_to_ras(np.argwhere(body)[:: max(1, body.sum() // 200000)])
    z_edges = np.linspace(pts[:, 2].min(), pts[:, 2].max() + 1e-6, 11)
    which = np.clip(np.digitize(pts[:, 2], z_edges) - 1, 0, 9)
    body_bin = np.clip(np.digitize(body_pts[:, 2], z_edges) - 1, 0, 9)
    centres = np.array([body_pts[body_bin == b, :2].mean(0) if (body_bin == b).any()
                        else body_pts[:, :2].mean(0) for b in range(10)])
    rel = pts[:, :2] - centres[which]
    angle = np.degrees(np.arctan2(rel[:, 0], rel[:, 1]))  # 0 anterior, +90 the subject's right
    sides = {"anterior": np.abs(angle) <= 45, "right": (angle > 45) & (angle < 135),
             "posterior": np.abs(angle) >= 135, "left": (angle < -45) & (angle > -135)}
    out["by_side"] = {name: _stats(t[with_fat & m]) for name, m in sides.items()}
    thirds = np.digitize(pts[:, 2], np.quantile(pts[:, 2], [1 / 3, 2 / 3]))
    out["by_height"] = {name: _stats(t[with_fat & (thirds == i)])
                        for i, name in enumerate(("inferior", "middle", "superior"))}
    return out
