"""Fat thickness from the image's intensities: the interfaces located within the voxel.

The forest (:mod:`mri_anatomy.thickness`) decides which fat belongs to which skin point and how
deep it reaches, to the voxel. Its lengths are voxel-centre lengths of a label map, so the
thickness depends on the voxel size: a voxel half fat and half muscle is one or the other. Here
each skin point's layer is read again along the body's inward normal, on the image itself
(trilinear), and its two interfaces are placed where the intensity crosses halfway between the
tissues on either side (for a layer thicker than the point spread, the crossing of a blurred
step is the step):

- the body's edge ``o``: halfway between air and the darker of fat and the tissue under it
  (for T1, CT, the fat fraction and a fat-suppressed T2 alike, what borders air is brighter);
- the fascia ``p``: halfway between the fat and the tissue under it, the first crossing beyond
  the skin on the way in (the levels are local: smooth maps of the segmented fat and of the
  tissue just under it, so a bias field moves them with it).

The fat thickness is ``p - o`` less the skin's thickness, which is what the layer lacks of the fat's
signal near the edge over the fat's level less the skin's; the skin's level is read where rows
resolve the skin, else from the moments of the profile's slope (:func:`_skin_share`), which hold
whatever the point spread. On CT, whose skin is bright against the fat and whose air is a thousand
HU darker, the halfway crossing at the edge is too unsure for that: the skin's inner face is read
from the slope's moments alone (:func:`_lengths_from_moments`). On a fat-suppressed T2, whose skin
is a bright ridge between the air and the dark fat, the skin's level is solved for too, from four
moments (:func:`_lengths_from_ridge`). The thickness is read under every
skin voxel, as deep as the trees near it reach; those whose profile shows no fat (a layer thinner
than the voxel, where the image cannot tell the two interfaces apart) keep the forest's value.

The fascia is looked for within a voxel of where the labels end the layer along the same row
(:func:`_label_interfaces`): the segmentation says, to the voxel, where the layer ends, and the
image places the interface within that voxel. A crossing farther from it belongs to something
else: on a real CT the septa and the membranous layer across the fat cross the halfway level,
and the first crossing ended the layer there (the CT torso, 3 mm: the first crossing more than
a voxel from the labels' fascia on 30 % of the rows, 16 voxels short at the 5th percentile; the
BodyParts3D transfer's mean Dice over 21 structures 0.534 read so, 0.558 read near the labels,
0.562 with the labels' lengths; the layered trunk with a 1 mm septum at 1 mm voxels, CT: the
fat's error 5.8 / 13.1 mm at the median and 90th percentile, 0.24 / 0.72 read near the labels).
On the layered trunk without one, 99.7 % of the rows (T1 at 3 mm) cross within a voxel of the
labels anyway, and every figure of ``benchmarks/bench_thickness.py --accuracy`` is within
0.01 mm of the reading anywhere along the row but T2-FS at 1 x 1 x 5 mm (0.20 / 0.51 ->
0.24 / 0.56). Where the labels show no layer along a row (one thinner than the voxel), the
image's first crossing is taken.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage
from scipy.spatial import cKDTree

from .tissue_classes import SKIN, SUBCUTANEOUS_FAT
from .volume import LabelVolume, Volume, mask_box

__all__ = ["profile_thickness", "read_on_image", "scan_signal", "skin_read_labels",
           "subvoxel_forest"]

#: the contrasts whose interfaces are read on the image by default, and those whose skin is
_IMAGE_CONTRASTS = ("t1", "dixon")
_SKIN_CONTRASTS = ("t1", "dixon", "t2fs", "ct")
#: the contrasts whose skin reads about as the tissue under the fat (CT's dermis and muscle)
_LEAN_SKIN_CONTRASTS = ("ct",)
#: the contrasts whose skin is a bright ridge between two darker tissues (the air, the
#: suppressed fat): a row that seems to resolve it reads the blurred ridge's top, below the
#: skin's level, so its level is read from the slope's moments alone (:func:`_skin_share`)
_RIDGE_SKIN_CONTRASTS = ("t2fs",)

#: the thickest skin looked for (and measured)
_SKIN_MAX_MM = 5.0
#: how far from the labels' fascia (voxels along the row) the image's is looked for
_NEAR_LABELS = 1.0
#: what :func:`_interfaces` reads along each row
_READINGS = ("po", "deficit", "share", "o", "edge_m0", "edge_m1", "edge_m2", "edge_m3",
             "fascia_m0", "fascia_m1", "fascia_m2")


def read_on_image(params, contrast: str) -> tuple[bool, bool]:
    """Whether ``params`` (:class:`~mri_anatomy.thickness.ForestParams`) read the interfaces
    on the image for ``contrast``, and the skin's thickness with them."""
    image = params.interfaces == "image" or (params.interfaces == "auto"
                                             and contrast in _IMAGE_CONTRASTS)
    skin = params.skin_from == "image" or (params.skin_from == "auto"
                                           and contrast in _SKIN_CONTRASTS)
    return image, image and skin


def subvoxel_forest(forest, labels: LabelVolume, image, contrast: str, *, skin_mm: float = 2.0
                    ) -> tuple[object, LabelVolume, dict]:
    """``forest`` with its thickness read on the image where its params say so
    (:func:`read_on_image`), ``labels`` with the skin so read (:func:`skin_read_labels`), and
    a record of what was: ``{"interfaces": ..., "skin": ..., "read_share": ...}``."""
    on_image, skin = read_on_image(forest.params, contrast)
    if not on_image or min(forest.shape) < 3:
        return forest, labels, {"interfaces": "labels"}
    skin_read = np.full(forest.n_skin, np.nan) if skin else None
    depth = np.full(forest.n_skin, np.nan)
    thickness, measured = profile_thickness(forest, labels, image, contrast, skin_mm=skin_mm,
                                            measure_skin=skin, skin_out=skin_read,
                                            depth_out=depth)
    record = {"interfaces": "image", "skin": "image" if skin else f"constant {skin_mm:g} mm",
              "read_share": round(float(measured.mean()), 4) if measured.size else 0.0}
    if skin and np.isfinite(skin_read).any():
        p10, p50, p90 = np.nanpercentile(skin_read, [10, 50, 90])
        record["skin_mm"] = {"median": round(float(p50), 3), "p10": round(float(p10), 3),
                             "p90": round(float(p90), 3)}
        labels, moved = skin_read_labels(labels, forest.skin_index, depth, skin_read,
                                         thickness)
        record["skin_voxels_to_fat"] = int(moved)
    return (dataclasses.replace(forest, thickness_mm=thickness, skin_mm=skin_read), labels,
            record)


def skin_read_labels(labels: LabelVolume, skin_index: NDArray[np.int64], depth: NDArray,
                     skin_mm: NDArray, thickness_mm: NDArray) -> tuple[LabelVolume, int]:
    """``labels`` with each skin voxel (flat ``skin_index``) whose centre lies in the fat
    under the skin as read on the image labelled subcutaneous fat; and how many were.

    The segmentation's skin is a shell of constant depth from an edge placed to the voxel.
    With the edge read within the voxel (``depth``: the centre's depth under it along the
    normal) and the skin's own thickness (``skin_mm``), a centre deeper than the skin and
    shallower than the fascia (``skin_mm + thickness_mm``) is in the fat. On the layered
    trunk (T1, 3 mm voxels), 2401 of the 32 067 fat voxels had been labelled skin; read so,
    2385 of them are fat again, and 656 of 4054 skin voxels are taken for fat: the
    subcutaneous fat's Dice went 0.950 to 0.979; on the demo's phantom (a 2 mm skin, 3.9 x
    3.9 x 4.7 mm voxels) 0.870 to 0.984. The voxels stay roots of the forest: the skin's
    surface points, whose thickness is the layer's under them.
    """
    flat = labels.data.reshape(-1)
    with np.errstate(invalid="ignore"):
        fat = (depth > skin_mm) & (depth < skin_mm + thickness_mm) & (thickness_mm > 0)
    fat &= flat[skin_index] == SKIN
    if not fat.any():
        return labels, 0
    data = labels.data.copy()
    np.put(data, skin_index[fat], SUBCUTANEOUS_FAT)
    return dataclasses.replace(labels, data=data), int(fat.sum())


def scan_signal(image: Volume | Mapping[str, Volume], contrast: str) -> tuple[NDArray, NDArray]:
    """The signal the interfaces are read on, and the one the body's edge is read on: the
    image itself; for Dixon the fat fraction (the bias field cancels in it) and the sum of
    the pair."""
    if contrast == "dixon":
        f = np.asarray(image["fat"].data, np.float32)
        w = np.asarray(image["water"].data, np.float32)
        total = f + w
        return f / np.maximum(total, 1e-6 * max(float(total.max()), 1e-12)), total
    vol = image[contrast] if isinstance(image, Mapping) else image
    data = np.asarray(vol.data, np.float32)
    if data.ndim > 3:
        data = data[..., 0]
    return data, data


def _level_at(signal: NDArray, mask: NDArray[np.bool_], sigma_vox, ijk: NDArray
              ) -> NDArray[np.float64]:
    """The mean of ``signal`` over ``mask`` near each voxel ``ijk`` (Gaussian weights of
    ``sigma_vox``; the global median where the mask is far), computed on blocks of about a
    third of sigma: the level varies slowly, and the full grid's filters took 12 s of 18 on
    256x256x200.

    The blocks are those of the whole grid, summed and filtered on the part of it that the
    points' filters reach (the points' box and the filter's radius, two blocks more): every
    block a point's value is read from sees the same blocks as on the whole grid, so the
    values are the whole grid's to the bit, at the memory of that part."""
    sigma_vox = np.asarray(sigma_vox, float)
    block = np.maximum(1, np.floor(sigma_vox / 3.0)).astype(int)
    sigma_blocks = sigma_vox / block
    # ndimage's Gaussian reaches int(truncate * sigma + 0.5) samples (truncate 4)
    reach = (np.floor(4.0 * sigma_blocks + 0.5).astype(int) + 2) * block
    ijk = np.asarray(ijk)
    lo = np.maximum(ijk.min(0) - reach, 0) // block * block if len(ijk) else \
        np.zeros(3, int)
    hi = -(-(ijk.max(0) + 1 + reach) // block) * block if len(ijk) else np.asarray(mask.shape)
    hi = np.where(hi >= mask.shape, mask.shape, hi)
    part = tuple(slice(int(a), int(b)) for a, b in zip(lo, hi))
    m_part = mask[part]
    pad = [(0, (-n) % b) for n, b in zip(m_part.shape, block)]
    shape = []
    for n, b in zip(np.add(m_part.shape, [p[1] for p in pad]), block):
        shape += [n // b, b]

    def blocks(a):
        return (np.pad(a, pad) if any(p[1] for p in pad) else a).reshape(shape).sum(
            axis=(1, 3, 5))

    num = ndimage.gaussian_filter(
        blocks(np.where(m_part, signal[part], np.float32(0)).astype(np.float32, copy=False)),
        sigma_blocks)
    den = ndimage.gaussian_filter(blocks(m_part.astype(np.float32)), sigma_blocks)
    fallback = float(np.median(signal[mask])) if mask.any() else 0.0
    # the whole grid's block coordinates less the part's first block (a whole number: the
    # same interpolation weights)
    coords = ((ijk + 0.5) / block - 0.5).T - (lo // block)[:, None]
    n_at = ndimage.map_coordinates(num, coords, order=1, mode="nearest")
    d_at = ndimage.map_coordinates(den, coords, order=1, mode="nearest")
    small = d_at <= 1e-3 * float(np.prod(block))
    return np.where(small, fallback, n_at / np.where(small, 1.0, d_at))


def _pure_fat(signal: NDArray, sat: NDArray[np.bool_], under: NDArray[np.bool_],
              inside: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """Where the fat's own level is read: voxels a voxel deep in fat, subcutaneous or not.

    The segmented fat's mean is no fat level where the layer is a voxel or two thick: its
    voxels share their signal with the skin and the muscle (on a lean trunk at 3.5 mm, a mean
    of 0.69 of the fat's), and a half level between it and the tissue under it lies too low,
    so the fascia reads a millimetre or more too deep. The core of the subcutaneous fat is
    pure; where it is too thin to have one, the core of all the fat the image shows inside
    the body (visceral, intermuscular, marrow of fat signal) is, and the local level takes
    both.
    """
    core = ndimage.binary_erosion(sat)
    if core.sum() > 100:
        return core
    if under.any():             # which side of the fat's level the fat lies: the tissue's
        fat, tissue = (float(np.median(signal[m])) for m in (sat, under))
        bright = inside & (np.sign(fat - tissue) * (signal - fat) > 0)
        core |= ndimage.binary_erosion(bright)
    return core if core.sum() > 100 else sat


def profile_thickness(forest, labels: LabelVolume, image: Volume | Mapping[str, Volume],
                      contrast: str, *, skin_mm: float = 2.0, level_sigma_mm: float = 20.0,
                      step_voxels: float = 0.2, measure_skin: bool = False,
                      bound: bool = True,
                      skin_out: NDArray[np.float64] | None = None,
                      depth_out: NDArray[np.float64] | None = None
                      ) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """The fat thickness under each skin voxel of ``forest`` (its ``skin_index`` order), read
    on the image (see the module notes); and which were (the others keep the forest's).

    Parameters
    ----------
    forest : ThicknessForest
        Of ``labels``.
    labels : LabelVolume
        The segmentation (:func:`mri_anatomy.segment`) the forest was made from.
    image : Volume, or the Dixon pair
    contrast : str
        The segmentation's (``t1``, ``dixon``, ``ct``, ``t2fs``, ``fat``).
    skin_mm : float
        The skin's thickness, taken off the distance from the body's edge to the fascia.
    level_sigma_mm : float
        Reach of the local tissue levels.
    step_voxels : float
        The profile's sampling step, in voxels (of the smallest spacing).
    measure_skin : bool
        Read the skin's thickness too (else ``skin_mm`` everywhere).
    bound : bool
        Look for the fascia within a voxel of where the labels end the layer along the row
        (see the module notes), else take the first crossing along it.
    skin_out : (K,) float array, optional
        Filled with the skin's thickness where it was read (and where a skin voxel took a
        neighbour's reading); left as it is elsewhere.
    depth_out : (K,) float array, optional
        Filled with the depth of the skin voxel's centre under the body's edge, along the
        normal (mm; negative outside the edge) where the layer was read; left as it is
        elsewhere.
    """
    signal, edge_signal = scan_signal(image, contrast)
    affine = np.asarray(labels.affine, float)
    m = affine[:3, :3]
    spacing = np.linalg.norm(m, axis=0)
    sigma_vox = level_sigma_mm / spacing
    sat = labels.mask("subcutaneous_fat")
    skin = labels.mask("skin")
    body = labels.data > 0
    thickness = np.asarray(forest.thickness_mm, float).copy()
    measured = np.zeros(len(thickness), bool)
    if not sat.any() or not forest.n_skin:
        return thickness, measured
    # the masks on the body's box and the air its dilations reach (the same voxels: the
    # dilations reach three voxels, and outside the box nothing is body)
    box = mask_box(body, 4)
    sat_b, skin_b, body_b = sat[box], skin[box], body[box]
    # the tissue just under the fat: 2-3 voxels past it, inside the body, not skin
    grown1 = ndimage.binary_dilation(sat_b, iterations=1)
    grown3 = ndimage.binary_dilation(sat_b, iterations=3)
    under_b = grown3 & ~grown1 & body_b & ~skin_b & ~sat_b
    under_b = under_b if under_b.sum() > 100 else body_b & ~sat_b & ~skin_b
    core_b = _pure_fat(signal[box], sat_b, under_b, body_b & ~skin_b)
    outside = ndimage.binary_dilation(body_b, iterations=3) & ~ndimage.binary_dilation(body_b)
    air = float(np.median(edge_signal[box][outside])) if outside.any() else 0.0
    del grown1, grown3, outside
    under, core = np.zeros(body.shape, bool), np.zeros(body.shape, bool)
    under[box], core[box] = under_b, core_b

    # the body's inward normal: the gradient of the smoothed body mask (in mm), on blocks of
    # two voxels (the full grid's filter and gradient took a second on 256x256x200)
    # every skin voxel, not only those that root a tree: a fat layer thinner than the voxel
    # is often not segmented at all, or held by a neighbour's tree, and the image still shows
    # it (the layered trunk with 2-5 mm of fat at 3 mm voxels: 33 % of the skin voxels over
    # more than 2 mm of fat read 0 mm from the roots alone on T1, 12 % so; Dixon 5.4 and 1.3)
    roots = np.arange(forest.n_skin)
    ijk = np.column_stack(np.unravel_index(forest.skin_index[roots], forest.shape))
    coarse = ndimage.zoom(body.astype(np.float32), 0.5, order=1, grid_mode=True,
                          mode="grid-constant")
    factor = np.asarray(body.shape) / np.asarray(coarse.shape)
    smooth = ndimage.gaussian_filter(coarse, 1.5 * spacing.min() / (spacing * factor))
    at = ((ijk + 0.5) / factor - 0.5).T
    grad_vox = np.column_stack([ndimage.map_coordinates(np.gradient(smooth, axis=a), at,
                                                        order=1, mode="nearest") / factor[a]
                                for a in range(3)])
    g = grad_vox @ np.linalg.inv(m)                           # d/dx = M^-T d/d(ijk)
    norm = np.linalg.norm(g, axis=1)
    ok = norm > 1e-6
    roots, ijk, g, norm = roots[ok], ijk[ok], g[ok], norm[ok]
    inward = g / norm[:, None]                                   # up the mask: into the body
    step_mm = step_voxels * float(spacing.min())
    # a voxel's extent along each normal
    voxel = np.max(np.abs(inward @ (m / spacing)) * spacing, axis=1)
    # the variance of a voxel's box along each normal (a cube's is the same along any)
    box_variance = np.sum((inward @ (m / spacing) * spacing) ** 2, axis=1) / 12.0
    depth = np.zeros(forest.n_skin)
    if forest.n_fat:
        pos = np.searchsorted(forest.skin_index, forest.root)
        np.maximum.at(depth, pos, forest.straight_mm)
    # past the body's edge by the margin the skin's integral takes there (one image only)
    single = signal is edge_signal
    lean_skin = measure_skin and single and contrast in _LEAN_SKIN_CONTRASTS
    ridge_skin = measure_skin and single and contrast in _RIDGE_SKIN_CONTRASTS
    margin = 3.0 if single else 0.0
    air_prof = air if single else 0.0
    lo = -(2.0 + margin) * float(spacing.max())
    inv = np.linalg.inv(affine)
    centre = (affine[:3, :3] @ ijk.T.astype(float) + affine[:3, 3:4]).T
    # the layer's floor may lie deeper than the root's own tree reaches (a neighbour's tree
    # may hold the fat under it): read as deep as the deepest of the 48 trees nearest
    k = min(48, len(roots))
    _, near = cKDTree(centre).query(centre, k=k, workers=-1)
    local = depth[roots][near.reshape(len(roots), k)].max(1)
    # where none of them has a tree (a patch of fat the labels missed: 17 % of the skin voxels
    # over fat at 0.8 x 0.8 x 6 mm), as deep as the deepest tree
    local[local <= 0] = depth.max()
    reach = local + 3.0 * float(spacing.max())
    lv = {"fat": _level_at(signal, core, sigma_vox, ijk),
          "under": _level_at(signal, under, sigma_vox, ijk),
          "edge_fat": _level_at(edge_signal, sat, sigma_vox, ijk) if not single else None,
          "edge_under": _level_at(edge_signal, under, sigma_vox, ijk) if not single else None}
    if single:
        lv["edge_fat"] = _level_at(signal, sat, sigma_vox, ijk)
        lv["edge_under"] = lv["under"]
    read = {key: np.full(len(roots), np.nan) for key in _READINGS}
    # the skin voxels whose row crosses the labels' subcutaneous fat
    over_fat = np.zeros(forest.n_skin, bool)
    # chunks of roots of about the same reach, each read as deep as it needs
    order = np.argsort(reach, kind="stable")
    for start in range(0, len(roots), 4096):
        sl = order[start:start + 4096]
        n_steps = int(np.ceil((reach[sl].max() - lo) / step_mm)) + 1
        s = lo + step_mm * np.arange(n_steps)
        pts = centre[sl, None, :] + s[None, :, None] * inward[sl, None, :]   # (n, S, 3)
        coords = (pts @ inv[:3, :3].T + inv[:3, 3]).reshape(-1, 3).T
        prof = ndimage.map_coordinates(signal, coords, order=1, mode="nearest").reshape(
            pts.shape[:2])
        eprof = prof if single else ndimage.map_coordinates(
            edge_signal, coords, order=1, mode="nearest").reshape(pts.shape[:2])
        labelled = _label_interfaces(s, ndimage.map_coordinates(
            labels.data, coords, order=0, mode="nearest").reshape(pts.shape[:2]), voxel[sl]) \
            if bound else None
        if labelled is not None:
            over_fat[roots[sl]] = np.isfinite(labelled[1])
        for key, values in _interfaces(
                s, prof, eprof, lv["fat"][sl], lv["under"][sl], lv["edge_fat"][sl],
                lv["edge_under"][sl], air, reach[sl], voxel[sl], margin, air_prof,
                moments="lean" if lean_skin else "ridge" if ridge_skin else "sparse",
                labelled=labelled).items():
            read[key][sl] = values
    o = read["o"]
    if lean_skin:
        out, skin_read = _lengths_from_moments(read, air, lv["fat"], lv["under"], centre,
                                               skin_mm)
    elif ridge_skin and (ridged := _lengths_from_ridge(read, air, lv["fat"], lv["under"],
                                                       centre, skin_mm, box_variance)) is not None:
        # the edge as the moments place it: the halfway crossing of a ridge's blur lies
        # outside it
        out, skin_read, edge = ridged
        o = np.where(np.isfinite(edge), o + edge, o)
    else:
        level = _skin_share(read, lv["fat"], resolved=contrast not in _RIDGE_SKIN_CONTRASTS) \
            if measure_skin and single else None
        out, skin_read = _lengths(read["po"], read["deficit"], lv["fat"], lv["under"], skin_mm,
                                  level, measure_skin)
    good = np.isfinite(out)
    thickness[roots[good]] = out[good]
    measured[roots[good]] = True
    if skin_out is not None and measure_skin:
        skin_out[roots[good]] = skin_read[good]
    if depth_out is not None:
        depth_out[roots[good]] = -o[good]
    # a skin voxel not read so takes the nearest one's that was, within the skin layer: one
    # with no tree of its own (the forest leaves some of them 0 over fat, where no rooted
    # neighbour lay near enough), one whose profile showed no fat where the forest found some,
    # or one over the labels' fat whose profile crossed nowhere near their fascia
    rest = np.flatnonzero(~measured & (~np.asarray(forest.rooted) | (thickness > 0)
                                       | over_fat))
    if len(rest) and measured.any():
        xyz = forest.skin_points_ras()
        dist, near = cKDTree(xyz[measured]).query(xyz[rest], workers=-1)
        close = dist <= 2.5 * float(spacing.max())
        thickness[rest[close]] = thickness[np.flatnonzero(measured)[near[close]]]
        if skin_out is not None and measure_skin:
            skin_out[rest[close]] = skin_out[np.flatnonzero(measured)[near[close]]]
    return thickness, measured


def _label_interfaces(s: NDArray, lab: NDArray, voxel: NDArray
                      ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per row of the labels ``lab`` sampled along the profile (nearest voxel), where the
    labels end the subcutaneous fat that begins under the skin (from the body's edge to the
    thickest skin and a voxel more, as :func:`_interfaces` looks for the fat): the fascia,
    halfway between the samples either side (NaN where the fat runs on to the row's end), and
    the run's deepest sample (NaN where the row shows no such fat)."""
    body = lab > 0
    idx = np.arange(len(s))[None, :]
    e = np.argmax(body, 1)
    edge = np.where(body.any(1), s[e], -np.inf)
    sat = lab == SUBCUTANEOUS_FAT
    window = (idx >= e[:, None]) & (s[None, :] <= (edge + _SKIN_MAX_MM + 2.5 * voxel)[:, None])
    first, seen = _longest_run(sat, window)
    after = ~sat & (idx > first[:, None])
    ended = after.any(1)
    j = np.where(ended, np.argmax(after, 1), len(s))
    fascia = np.where(seen & ended, 0.5 * (s[np.maximum(j - 1, 0)] + s[np.minimum(j, len(s) - 1)]),
                      np.nan)
    return fascia, np.where(seen, s[j - 1], np.nan)


def _crossing_near(s: NDArray, above: NDArray[np.bool_], values: NDArray, level: NDArray,
                   near: NDArray, reach: NDArray) -> NDArray[np.float64]:
    """Per row, the place where ``above`` turns False (going along the row) nearest ``near``
    and within ``reach`` of it, the crossing of ``level`` placed linearly between the samples;
    NaN where there is none."""
    n = len(above)
    mid = 0.5 * (s[1:] + s[:-1])
    turn = above[:, :-1] & ~above[:, 1:]
    with np.errstate(invalid="ignore"):
        dist = np.abs(mid[None, :] - near[:, None])
        dist = np.where(turn & (dist <= reach[:, None]), dist, np.inf)
    j = np.argmin(dist, 1) + 1
    has = np.isfinite(dist[np.arange(n), j - 1])
    return np.where(has, _placed(s, values, level, j), np.nan)


def _placed(s: NDArray, values: NDArray, level: NDArray, j: NDArray[np.int64]
            ) -> NDArray[np.float64]:
    """Per row, where ``values`` crosses ``level`` between samples ``j - 1`` and ``j``
    (linearly; at a sample where the two are equal)."""
    rows = np.arange(len(values))
    v0, v1 = values[rows, j - 1], values[rows, j]
    frac = np.clip((v0 - level) / np.where(np.abs(v0 - v1) > 1e-12, v0 - v1, 1.0), 0.0, 1.0)
    return s[j - 1] + frac * (s[j] - s[j - 1])


def _crossing(s: NDArray, above: NDArray[np.bool_], values: NDArray, level: NDArray,
              start: NDArray[np.int64]) -> NDArray[np.float64]:
    """Per row, the first position at or after ``start`` where ``above`` turns False, with
    the crossing of ``level`` placed linearly between the samples; NaN where it does not."""
    k = above.shape[1]
    idx = np.arange(k)[None, :]
    turn = (~above) & (idx > start[:, None])
    has = turn.any(1)
    j = np.where(has, np.argmax(turn, 1), 1)
    return np.where(has, _placed(s, values, level, j), np.nan)


def _longest_run(mask: NDArray[np.bool_], window: NDArray[np.bool_]):
    """Per row, the start of the longest run of ``mask`` that starts inside ``window``, and
    whether there is one."""
    n, k = mask.shape
    starts = mask & ~np.concatenate([np.zeros((n, 1), bool), mask[:, :-1]], 1)
    run = np.cumsum(starts, 1) * mask                 # 1, 2, ... per run of the row; 0 off
    ids = (np.arange(n)[:, None] * (k + 1) + run)[mask]
    length = np.bincount(ids, minlength=n * (k + 1)).reshape(n, k + 1)
    length[:, 0] = 0
    rows, cols = np.nonzero(starts)
    first = np.full((n, k + 1), -1)
    first[rows, run[rows, cols]] = cols
    ok = np.zeros((n, k + 1), bool)
    ok[rows, run[rows, cols]] = window[rows, cols]
    length = np.where(ok, length, 0)
    best = np.argmax(length, 1)
    found = length[np.arange(n), best] > 0
    return np.where(found, first[np.arange(n), best], 0), found


def _integral(s: NDArray, prof: NDArray, ends: NDArray) -> NDArray[np.float64]:
    """Per row, the trapezoid integral of ``prof`` over ``s`` from ``s[0]`` to each of the
    row's ``ends`` (n, m)."""
    cum = np.concatenate([np.zeros((len(prof), 1)),
                          np.cumsum(0.5 * (prof[:, 1:] + prof[:, :-1]) * np.diff(s), 1)], 1)
    x = np.clip(ends, s[0], s[-1])
    j = np.clip(np.searchsorted(s, x) - 1, 0, len(s) - 2)
    rows = np.arange(len(prof))[:, None]
    frac = (x - s[j]) / (s[j + 1] - s[j])
    v0 = prof[rows, j]
    v1 = prof[rows, j + 1]
    return cum[rows, j] + (s[j + 1] - s[j]) * (v0 * frac + 0.5 * (v1 - v0) * frac ** 2)


def _resolved_share(read: dict) -> float | None:
    """The median skin-to-fat share of the rows that resolve the skin (``read["share"]``),
    where 5 % of them (and 50) do; else None."""
    share = read["share"]
    if np.isfinite(share).sum() >= max(50, 0.05 * len(share)):
        return float(np.nanmedian(share))
    return None


def _fascia_variance(read: dict, rows: NDArray[np.bool_]) -> float:
    """The point spread's variance along the rows: the median variance of the fascia's slope
    over ``rows``."""
    f0, f1, f2 = (read[key][rows] for key in ("fascia_m0", "fascia_m1", "fascia_m2"))
    return float(np.median(f2 / f0 - (f1 / f0) ** 2))


def _skin_share(read: dict, fat: NDArray, resolved: bool = True) -> float | None:
    """The skin's level as a share of the fat's, on one image; None where it cannot be read.

    Where 5 % of the rows (and 50) resolve the skin (``read["share"]``; on the layered
    trunk 12-17 % at 0.8-2 mm voxels, 1.5 % at 3 mm), their median, unless not ``resolved``
    (:data:`_RIDGE_SKIN_CONTRASTS`: on T2-FS at 2 mm, the skin so read was 1.74 mm too
    thick at the median, 1.46 from the moments, and the fat 0.92 / 1.74 mm off against 0.73
    / 1.51; neither is a measure of the skin). Elsewhere the skin is
    thinner than the blur, and its level is read from the moments of the profile's slope
    (:func:`_interfaces`): a step of height ``h`` at ``a``, blurred by any symmetric point
    spread of variance ``v``, has mass ``h``, first moment ``h a`` and second ``h (a^2 +
    v)``. The fascia is one step: ``v`` is the variance of its slope. The layer from the air
    to the fat is two, at the edge ``o`` and under the skin at ``o + s``; with ``o`` read
    (halfway crossing) and ``v``, its moments give ``(F - S) s`` and ``(F - S) s^2``, so the
    skin ``s`` and its level ``S``, per row; the share is the median of ``S / F``. On the
    layered trunk (T1, dermis at 0.45 of the fat), four grids each: 0.445-0.464 at 3 mm,
    0.413-0.475 at 4 mm; the tissue under the fat, which stood in before, reads 0.30, and
    the skin read 0.4-0.6 mm thin. The moments are taken on the slope, not against the
    tissues' local levels: a level 2 % off moved the fascia's variance by a fifth.
    """
    share = _resolved_share(read) if resolved else None
    if share is not None:
        return share
    ok = np.isfinite(read["edge_m0"]) & np.isfinite(read["fascia_m0"]) & \
        (np.abs(read["fascia_m0"]) > 1e-6) & np.isfinite(read["o"])
    if ok.sum() < 50:
        return None
    m0, m1, m2, o = (read[key][ok] for key in ("edge_m0", "edge_m1", "edge_m2", "o"))
    variance = _fascia_variance(read, ok)
    with np.errstate(divide="ignore", invalid="ignore"):
        lack = m1 - m0 * o                                          # (F - S) s
        skin = (m2 - m0 * (o ** 2 + variance) - 2.0 * o * lack) / lack
        shares = 1.0 - lack / (skin * fat[ok])
    good = np.isfinite(shares) & (skin > 0.3) & (skin < _SKIN_MAX_MM + 1.0)
    return float(np.median(shares[good])) if good.sum() >= 50 else None


def _lengths_from_moments(read: dict, air: float, fat: NDArray, under: NDArray,
                          centre: NDArray, skin_mm: float, neighbours: int = 96,
                          share: float | None = None,
                          variance: float | NDArray | None = None,
                          edge_out: NDArray | None = None):
    """The fat's and the skin's thickness per row from the moments of the profile's slope over
    the layer from the air into the fat (:func:`_interfaces` with ``moments="lean"``), for a skin
    whose level lies near the tissue's under the fat (CT's dermis and muscle).

    The layer is two steps, air ``A`` to skin ``S`` at the edge ``e`` and skin to fat ``F`` at
    ``u = e + s``, blurred by a point spread of variance ``v`` (the fascia's, as in
    :func:`_skin_share`): its slope has mass ``m0 = a + b`` (``a = S - A``, ``b = F - S``),
    first moment ``m1 = a e + b u`` and second ``m2 = a (e^2 + v) + b (u^2 + v)``. With
    ``Q = m2 - m0 v`` and ``e = (m1 - b u) / a``, ``u`` is the root of
    ``b m0 u^2 - 2 b m1 u + m1^2 - a Q = 0`` that leaves a skin ``u - e`` of 0.3 mm or more,
    and the fat runs from ``u`` to the fascia. The halfway crossing at the edge, and the
    signal the layer lacks (:func:`_lengths`), do not serve where the skin is bright against
    the fat and the air far darker (CT: a step of 1000 HU up, one of 130 down): a tenth of a
    millimetre of error in the edge moves the skin read so six times as far (on the layered
    trunk, CT at 3 mm: median and 90th percentile of the fat's error 2.02/3.09 mm with the skin
    read so, 0.74/1.76 with a constant 2 mm skin, 0.34/0.80 read here).

    ``S`` is the profile's level mid-skin where enough rows resolve the skin (as
    :func:`_skin_share` reads it: 19 HU on the layered trunk at 1 mm, whose dermis is 30 and
    muscle 50), else the tissue's under the fat (the skin then reads 7 % thin). One row's
    moments carry the noise of the whole layer, which varies slowly: the depth of the skin's
    inner face under the edge's halfway crossing (``u - o``) and the skin are the medians of
    the ``neighbours`` nearest rows solved (``centre``: the rows' points, mm); rows not solved
    take them too. Where fewer than 50 rows are solved, the skin is ``skin_mm``.

    ``share`` and ``variance`` (one, or one per row), where given, stand for the level read as
    above and the fascia's variance (:func:`_lengths_from_ridge` solves its own); ``edge_out``
    is filled with the edge's offset from the halfway crossing (``e - o``, the same medians)
    where the lengths are read.
    """
    po, o = read["po"], read["o"]
    m0, m1, m2, f0 = (read[key] for key in ("edge_m0", "edge_m1", "edge_m2", "fascia_m0"))
    constant = _lengths(po, None, None, None, skin_mm, None, False)
    with np.errstate(divide="ignore", invalid="ignore"):
        ok = np.isfinite(f0) & (np.abs(f0) > 1e-6)
        if ok.sum() < 50:
            return constant
        if variance is None:
            variance = _fascia_variance(read, ok)
        if share is None:
            share = _resolved_share(read)
        level = under if share is None else share * fat
        a = level - air
        b = m0 - a
        c2, c1, c0 = b * m0, -2.0 * b * m1, m1 ** 2 - a * (m2 - m0 * variance)
        disc = np.sqrt(c1 ** 2 - 4.0 * c2 * c0)
        roots = np.stack([(-c1 - disc) / (2.0 * c2), (-c1 + disc) / (2.0 * c2)])
        edges = (m1 - b * roots) / a
        skins = roots - edges
        fit = np.isfinite(skins) & (skins >= 0.3) & (skins <= _SKIN_MAX_MM + 1.0)
    # of two roots that fit, the one whose edge lies nearer the halfway crossing
    pick = np.where(fit[0] & fit[1], np.abs(edges[1] - o) < np.abs(edges[0] - o),
                    fit[1]).astype(int)
    rows = np.arange(len(po))
    solved = np.flatnonzero(fit[pick, rows] & np.isfinite(po))
    if len(solved) < 50:
        return constant
    inner = (roots[pick, rows] - o)[solved]
    skin = skins[pick, rows][solved]
    k = min(neighbours, len(solved))
    _, near = cKDTree(centre[solved]).query(centre, k=k, workers=-1)
    near = near.reshape(len(po), k)
    t = po - np.median(inner[near], axis=1)
    good = np.isfinite(t)
    if edge_out is not None:
        edge_out[good] = np.median((edges[pick, rows] - o)[solved][near], axis=1)[good]
    return (np.where(good, np.maximum(t, 0.0), np.nan),
            np.where(good, np.median(skin[near], axis=1), np.nan))


def _lengths_from_ridge(read: dict, air: float, fat: NDArray, under: NDArray, centre: NDArray,
                        skin_mm: float, box_variance: NDArray | None = None,
                        neighbours: int = 96, smooth: int = 16):
    """The fat's and the skin's thickness per row for a skin that is a bright ridge between
    the air and a suppressed fat (:data:`_RIDGE_SKIN_CONTRASTS`): no row reads its level (the
    blurred top lies below it), and the signal its layer lacks of the fat's is an excess. None
    where the image does not resolve it (fewer than 50 rows solved: the layered trunk at 4 mm
    voxels), and the caller reads it as on T1.

    The skin's level is solved for, from the moments of the profile's slope over the layer
    from the air into the fat (:func:`_interfaces` with ``moments="ridge"``): two steps, at
    the edge ``e`` and the skin's inner face ``u``, blurred by a symmetric point spread of
    variance ``v``, so the moments less the spread's terms are the power sums ``a e^k +
    b u^k`` (k = 0..3; :func:`_two_steps`), which give ``e``, ``u`` and the step ``a`` from
    the air to the skin. The solve is not linear in the moments, and one row's carry the noise
    of the whole layer (the layered trunk, T2-FS at 1 mm: solved row by row, the skin read
    1.3 mm too thick), so each row's moments, about its edge's halfway crossing, are the
    medians of its ``neighbours`` nearest rows' (``centre``: the rows' points, mm) before the
    solve, and the skin's level is their median share of the fat's (the layered trunk: 4.36,
    4.33, 4.06 at 1, 2, 3 mm voxels; 0.45 over a fat of 0.10 and its noise). With that level
    the lengths are read as for CT (:func:`_lengths_from_moments`). ``v`` is pooled over the
    rows' fascia steps about their halfway crossings (each row's variance about its own
    centroid is biased low by the centroid's noise: 0.35 mm^2 at 1 mm, where a nearly
    noiseless image reads 0.43; pooled 0.42), over rows whose voxel box is about as long along
    their normal (``box_variance``, :func:`_pooled_variance`: one pool on a cubic grid; by
    groups, at 0.8 x 0.8 x 6 mm the fat read 0.36 / 0.82 -> 0.26 / 0.68 mm off, at 1 x 1 x 5
    0.24 / 0.57 -> 0.20 / 0.51). The fascia of a suppressed fat is a step of
    about a sixth of T1's against the same noise: the thickness is the median of the
    ``smooth`` nearest rows' (at 2 mm voxels, a radius of about 4 mm; the median error 0.33 ->
    0.20 mm, the 90th percentile 0.79 -> 0.48; at 3 mm 0.49 / 1.19 -> 0.26 / 0.66).
    """
    po, o = read["po"], read["o"]
    m0, m1, m2, m3, f0, f1, f2 = (read[key] for key in (
        "edge_m0", "edge_m1", "edge_m2", "edge_m3", "fascia_m0", "fascia_m1", "fascia_m2"))
    rows = np.flatnonzero(np.isfinite(m0) & np.isfinite(f0) & np.isfinite(po) &
                          (np.abs(f0) > 1e-6))
    if len(rows) < 50:
        return None
    p = (po + o)[rows]
    f0, f1, f2 = f0[rows], f1[rows] - p * f0[rows], \
        f2[rows] - 2.0 * p * f1[rows] + p ** 2 * f0[rows]
    variance = _pooled_variance(f0, f1, f2, None if box_variance is None else
                                box_variance[rows], box_variance)
    row_variance = variance[rows] if np.ndim(variance) else variance
    x = o[rows]
    mu = np.stack([m0[rows], m1[rows] - x * m0[rows],
                   m2[rows] - 2.0 * x * m1[rows] + x ** 2 * m0[rows],
                   m3[rows] - 3.0 * x * m2[rows] + 3.0 * x ** 2 * m1[rows] - x ** 3 * m0[rows]])
    mu = _neighbour_median(mu, centre[rows], neighbours)
    with np.errstate(divide="ignore", invalid="ignore"):
        e, u = _two_steps(*mu, row_variance)
        shares = (air + (mu[1] - mu[0] * u) / (e - u)) / fat[rows]
    good = np.isfinite(shares) & (u - e >= 0.3) & (u - e <= _SKIN_MAX_MM + 1.0)
    if good.sum() < 50:
        return None
    edge = np.full(len(po), np.nan)
    t, skin = _lengths_from_moments(read, air, fat, under, centre, skin_mm, neighbours,
                                    share=float(np.median(shares[good])), variance=variance,
                                    edge_out=edge)
    read_ = np.flatnonzero(np.isfinite(t))
    if smooth > 1 and len(read_) >= smooth:
        t[read_] = _neighbour_median(t[read_][None], centre[read_], smooth)[0]
    return t, skin, edge


def _pooled_variance(f0, f1, f2, box=None, box_of=None, groups: int = 8, least: int = 500):
    """The point spread's variance along the rows: the fascia steps' slope moments ``f0..f2``
    (each row's about its halfway crossing) pooled over rows whose voxel box is about as long
    along their normal (``box``: its variance there; up to ``groups`` quantile groups of
    ``least`` rows or more), and given at the rows ``box_of`` (their boxes' variance) by
    theirs, linearly between the groups' medians; a float where the box is the same along
    every normal (a cubic grid) or ``box`` is None."""
    def pooled(sel):
        a, b, c = f0[sel].sum(), f1[sel].sum(), f2[sel].sum()
        return float(c / a - (b / a) ** 2)

    k = 0 if box is None or np.ptp(box) <= 1e-3 * np.max(box) else \
        int(min(groups, len(box) // least))
    if k < 2:
        return pooled(slice(None))
    edges = np.quantile(box, np.linspace(0.0, 1.0, k + 1))
    which = np.clip(np.searchsorted(edges, box, side="right") - 1, 0, k - 1)
    kept = [g for g in range(k) if np.any(which == g)]
    values = np.array([pooled(which == g) for g in kept])
    mid = np.array([np.median(box[which == g]) for g in kept])
    return np.interp(box_of, mid, values)


def _neighbour_median(values: NDArray, points: NDArray, k: int, chunk: int = 32768
                      ) -> NDArray[np.float64]:
    """Per row of ``values`` (m, n), the median over each of the ``n`` ``points``' ``k``
    nearest (itself among them), in chunks of points (m x chunk x k at a time)."""
    k = min(k, len(points))
    tree = cKDTree(points)
    out = np.empty(values.shape)
    for start in range(0, len(points), chunk):
        sl = slice(start, start + chunk)
        _, near = tree.query(points[sl], k=k, workers=-1)
        near = near.reshape(-1, k)
        for i, row in enumerate(values):
            out[i, sl] = np.median(row[near], axis=1)
    return out


def _two_steps(m0, mu1, mu2, mu3, variance):
    """The two positions ``e < u`` of two blurred steps whose slope has the moments ``m0``,
    ``mu1..mu3`` (about any origin, the positions then about it too) under a symmetric point
    spread of ``variance``: with ``q_k = a e^k + b u^k`` (``q_0 = m0``, ``q_1 = mu1``,
    ``q_2 = mu2 - m0 variance``, ``q_3 = mu3 - 3 variance mu1``), ``e`` and ``u`` are the roots
    of ``x^2 = c_1 x + c_0``, where ``[[q_0, q_1], [q_1, q_2]] (c_0, c_1) = (q_2, q_3)``."""
    q2 = mu2 - m0 * variance
    q3 = mu3 - 3.0 * variance * mu1
    det = m0 * q2 - mu1 ** 2
    c0 = (q2 ** 2 - mu1 * q3) / det
    c1 = (m0 * q3 - mu1 * q2) / det
    disc = np.sqrt(c1 ** 2 + 4.0 * c0)
    return 0.5 * (c1 - disc), 0.5 * (c1 + disc)


def _lengths(po, deficit, fat, under, skin_mm, share, measure_skin):
    """The fat's and the skin's thickness per row from the edge-to-fascia length ``po`` and
    the signal the layer lacks of the fat's (``deficit``, mm times the fat's level).

    The skin is ``deficit / (fat - skin level)``; its level is ``share`` times the row's fat
    level (:func:`_skin_share`), or where that is None the tissue under the fat (a fat
    fraction's skin is about as lean as the muscle, and its air is noise; on T1 the dermis
    reads brighter than the muscle: taken as lean, the skin read 0.45 mm thin at 1-3 mm
    voxels).
    """
    if not measure_skin:
        skin = np.full(len(po), float(skin_mm))
    else:
        level = under if share is None else share * fat
        skin = np.clip(deficit / np.where(np.abs(fat - level) > 0, fat - level, 1.0), 0.5,
                       _SKIN_MAX_MM)
    t = po - skin
    ok = np.isfinite(t)
    return np.where(ok, np.maximum(t, 0.0), np.nan), np.where(ok, skin, np.nan)


def _interfaces(s, prof, eprof, fat, under, edge_fat, edge_under, air, reach, voxel,
                margin=0.0, air_prof=0.0, moments="sparse", labelled=None):
    """Along each row's profile (:data:`_READINGS`): the length from the body's edge to the
    fascia (``po``; see the module notes), the signal the layer lacks of the fat's
    (``deficit``, :func:`_lengths`), the skin's share of the fat's level where the profile
    resolves the skin (``share``), the edge's position on the profile (``o``, its ``s``), and
    the moments the skin's level is read from where none does (:func:`_skin_share`, or with
    ``moments`` ``"lean"`` :func:`_lengths_from_moments`, ``"ridge"``
    :func:`_lengths_from_ridge`); NaN where the profile shows no fat (the share: where it does
    not resolve the skin)."""
    n = len(prof)
    # the body's edge: going in, the first crossing of halfway from air to the tissue that
    # reads nearest air
    tissue = np.where(np.abs(edge_fat - air) < np.abs(edge_under - air), edge_fat, edge_under)
    sign = np.sign(tissue - air)[:, None]
    rows = np.arange(n)
    for _ in range(2):
        # then halfway from air to what the profile reads a voxel inside that crossing
        edge_level = 0.5 * (air + tissue)
        outside = sign * (eprof - edge_level[:, None]) < 0
        o = _crossing(s, outside, sign * eprof, sign[:, 0] * edge_level, np.zeros(n, np.int64))
        inside = np.searchsorted(s, np.nan_to_num(o, nan=s[0]) + voxel)
        tissue = np.where(np.isfinite(o), eprof[rows, np.minimum(inside, len(s) - 1)], tissue)
    # the fat: nearer the fat level than the tissue under it, inside the body's edge (not
    # "not below the edge's level": a fat-suppressed fat reads darker than that level, which
    # lies halfway from the air to the bright skin)
    fat_sign = np.sign(fat - under)[:, None]
    half = 0.5 * (fat + under)
    is_fat = (fat_sign * (prof - half[:, None]) > 0) & \
        (s[None, :] >= np.nan_to_num(o, nan=np.inf)[:, None])
    # the fat layer: the longest run of fat samples that begins under the skin (from the
    # edge to the thickest skin and a voxel more; a run that begins deeper is fat among the
    # organs, and a short one at the edge is the blur of air and a bright skin, as in CT)
    idx = np.arange(len(s))
    o_safe = np.nan_to_num(o, nan=np.inf)
    window = (s[None, :] >= o_safe[:, None]) & \
        (s[None, :] <= (o_safe + _SKIN_MAX_MM + 1.5 * voxel)[:, None])
    first, seen = _longest_run(is_fat, window)
    above = is_fat | (idx[None, :] < first[:, None])
    p = _crossing(s, above, fat_sign * prof, fat_sign[:, 0] * half, first)
    if labelled is not None:
        # where the labels end the layer along the row (:func:`_label_interfaces`), the
        # first crossing if it lies within a voxel of their fascia, else the crossing nearest
        # it within a voxel, else none (the row then takes a neighbour's reading); where the
        # labels' layer runs on to the row's end, the first crossing past a voxel short of it
        fascia_l, deepest = labelled
        near = _crossing_near(s, above, fat_sign * prof, fat_sign[:, 0] * half, fascia_l,
                              _NEAR_LABELS * voxel)
        past = np.searchsorted(s, np.nan_to_num(deepest, nan=-np.inf) - voxel)
        beyond = _crossing(s, above, fat_sign * prof, fat_sign[:, 0] * half,
                           np.maximum(first, past - 1))
        with np.errstate(invalid="ignore"):
            agrees = np.abs(p - fascia_l) <= _NEAR_LABELS * voxel
        p = np.where(np.isfinite(fascia_l), np.where(agrees, p, near),
                     np.where(np.isfinite(deepest), beyond, p))
    # the skin: what the layer from the edge lacks of the fat's signal, J = I_skin s +
    # I_fat (q - o - s). On one image ``q`` lies two voxels into the fat (past the skin's
    # blur), not at the fascia: the fat's level there is a local mean, within a percent
    # where a bias field shades the image, and an integral to the fascia multiplies its
    # error by the whole layer (on the layered trunk at 1 mm voxels, T1, the skin read
    # 0.25 mm thick too many so, its 90th percentile error 0.84 mm; the fat's 0.72). Where
    # the fat is too thin for a ``q`` two voxels short of the fascia, and on a fat fraction
    # (no bias field in it; read to ``q``, its skin at 1 mm read 0.2 mm thinner), the
    # integral runs to the fascia, and on one image ``margin`` past it, counting the tissue
    # under the fat there at its level. On one image the integral starts ``margin`` before
    # the edge too, where the point spread carries the layer's signal (without, at 3 mm
    # voxels the skin read 0.9 mm thick too many), and counts the air there at its level; a
    # fat fraction is no mixture of its neighbours at an edge: there it stops at the edge.
    po = p - o
    w = margin * voxel
    o0 = np.nan_to_num(o)
    start = s[np.minimum(first, len(s) - 1)]
    q = start + 2.0 * voxel
    one_image = margin > 0
    near_edge = one_image & (q <= np.nan_to_num(p, nan=-np.inf) - 2.0 * voxel)
    end = np.where(near_edge, q, np.nan_to_num(p) + w)
    integral = np.diff(_integral(s, prof, np.column_stack([o0 - w, end])), axis=1)[:, 0]
    # fat up to ``q``, or fat to the fascia and the tissue under it ``margin`` past it
    expected = np.where(near_edge, fat * (q - o0), fat * np.nan_to_num(po) + under * w)
    deficit = expected + air_prof * w - integral
    # the skin's level, where the edge lies 1.5 voxels and 3 mm or more before the fat
    # begins (and no more than the thickest skin): the profile halfway between them (the
    # blur of the air on one side and of the fat on the other about cancel there), as a
    # share of the fat's. On coarser voxels the skin is never that wide: what is, is blur
    # (at 3 mm the share read so made the skin 0.2 mm too thick)
    apparent = start - o
    wide = seen & np.isfinite(o) & (apparent >= np.maximum(1.5 * voxel, 3.0)) & \
        (apparent <= _SKIN_MAX_MM)
    j = np.clip(np.searchsorted(s, 0.5 * (np.nan_to_num(o) + start)), 0, len(s) - 1)
    share = np.where(wide, prof[rows, j] / np.where(fat != 0, fat, 1.0), np.nan)
    bad = ~seen | ~np.isfinite(po) | (p > reach) | (np.abs(fat - under) <= 0)
    # the moments the skin's level is read from where no row resolves it (:func:`_skin_share`),
    # of the profile's slope (no level assumed: a blurred step of height h at a has mass h,
    # first moment h a and second h (a^2 + v)): over the layer from before the edge to ``q``,
    # and over the fascia's step, 2 voxels either side of it, on rows where the two do not
    # meet; on every fourth row (a median over the body's: on 256x256x200 they took 0.4 s
    # of 3.9 on all). With ``moments="lean"`` (:func:`_lengths_from_moments`), on every row,
    # the layer's to 4 voxels past ``q`` (where the fat allows: the blur of the skin's step
    # into the fat is all counted) and the fascia's 3 voxels either side (a variance of the
    # slope cut at 2 voxels read the skin 0.2-0.5 mm thin at 2-3 mm voxels, CT). With
    # ``"ridge"`` (:func:`_lengths_from_ridge`) the layer's third moment too, to 1.5 voxels
    # past ``q``: the higher moments weigh the far end of the window, where the fat's own
    # slope (a bias field's) and the tail of the skin's step pull the other way (the layered
    # trunk, T2-FS at 3 mm: the skin's level solved at 5.24, 4.70, 4.06 and 3.62 times the
    # fat's to 0, 1, 1.5 and 2 voxels past ``q``; 4.3 is true)
    full = moments != "sparse"
    every = slice(None, None, 1 if full else 4)
    half_fascia = (3.0 if full else 2.0) * voxel
    mid = 0.5 * (s[1:] + s[:-1])
    slope = np.diff(prof[every], axis=1)
    p0 = np.nan_to_num(p)

    def slope_moments(lo_, hi_, orders):
        inside = (mid[None, :] >= lo_[every, None]) & (mid[None, :] <= hi_[every, None])
        out = np.full((orders, n), np.nan)
        out[:, every] = [((mid[None, :] ** k) * slope * inside).sum(1) for k in range(orders)]
        return out

    past_q = {"sparse": 0.0, "lean": 4.0, "ridge": 1.5}[moments]
    hi = np.maximum(q, np.minimum(p0 - half_fascia, q + past_q * voxel))
    edge = slope_moments(o0 - w, hi, 4 if moments == "ridge" else 3)
    e0, e1, e2 = edge[:3]
    e3 = edge[3] if moments == "ridge" else np.full(n, np.nan)
    f0, f1, f2 = slope_moments(p0 - half_fascia, p0 + half_fascia, 3)
    clean = near_edge & ~bad & (q + half_fascia <= p0)
    return {"po": np.where(bad, np.nan, po), "deficit": np.where(bad, np.nan, deficit),
            "share": share, "o": np.where(bad, np.nan, o),
            **{key: np.where(clean, value, np.nan) for key, value in
               (("edge_m0", e0), ("edge_m1", e1), ("edge_m2", e2), ("edge_m3", e3),
                ("fascia_m0", f0),
                ("fascia_m1", f1), ("fascia_m2", f2))}}
