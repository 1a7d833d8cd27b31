"""Skin and subcutaneous fat segmentation from T1-weighted MRI, Dixon fat/water, or CT.

The output is a :class:`~mri_anatomy.volume.LabelVolume` on the scan's grid with the ids of
:data:`~mri_anatomy.tissue_classes.TISSUE_LABELS`: background, skin, subcutaneous fat, inner body,
and muscle where it can be told apart.

Steps, for every contrast:

1. **Body mask**: a robust threshold (on the bias-corrected T1 signal, on the Dixon fat + water
   signal, or at -250 HU), an opening that cuts thin bridges (a scanner table, a blanket, an arm
   resting on the trunk through a seam of skin is *kept*: arms are body), the connected parts
   larger than ``min_part_ml``, holes filled slice by slice and in 3-D (lungs, bowel gas).
2. **Skin**: the outer shell of the body, ``skin_mm`` thick, measured with the real spacing. Faces
   where the body is cut by the field of view are not skin: beyond the image the body is assumed
   to go on.
3. **Fat**: fat-bright voxels (T1 above the fat/soft-tissue threshold of a three-class Otsu; Dixon
   fat fraction above ``fat_fraction``; CT in the adipose window). **Subcutaneous** fat is the fat
   reached from the skin through fat, within ``max_fat_depth_mm`` of it, so visceral fat (behind
   the abdominal wall) and marrow (behind bone and muscle) stay apart.
4. **Muscle**: inner-body voxels of soft-tissue signal (T1 middle class; Dixon fat fraction below
   ``muscle_fraction``; CT -29..150 HU) within ``muscle_depth_mm`` of the subcutaneous fat: the
   superficial muscles that wrap the body. Deeper soft tissue (organs) is inner body.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from .affines import voxel_sizes
from .errors import InputError
from .itk import volume_to_sitk
from .sanity import NO_BODY
from .thickness import reachable_fat
from .tissue_classes import INNER_BODY, MUSCLE, SKIN, SUBCUTANEOUS_FAT, TISSUE_LABELS
from .volume import LabelVolume, Volume, inner_face, mask_box

__all__ = ["SegmentParams", "body_mask", "recognise_contrast", "segment", "skin_shell"]

CONTRASTS = ("auto", "t1", "dixon", "ct", "fat", "t2fs")

#: the deepest subcutaneous fat per contrast (mm from the skin, along paths through fat), where
#: ``SegmentParams.max_fat_depth_mm`` is left None
MAX_FAT_DEPTH_MM = {"default": 90.0, "t2fs": 30.0}


@dataclass(frozen=True)
class SegmentParams:
    """Parameters of skin and fat segmentation.

    Parameters
    ----------
    contrast : {"auto", "t1", "dixon", "ct", "fat", "t2fs"}
        ``auto``: recognised from the image (:func:`recognise_contrast`; ``dixon`` for a fat
        and water pair). ``fat`` is a fat-only image (a Dixon fat image on its own, a
        fat-selective sequence): muscle and skin read almost as dark as air there, so the
        skin is the dark tissue
        between the body's edge and the fat, up to ``dermis_mm`` deep. ``t2fs`` is a
        fat-suppressed T2 (T2-SPIR, STIR): fat reads dark, darker than muscle, and the skin
        and the body's outline stay visible.
    bias_correction : bool
        N4 bias-field correction (SimpleITK) before thresholding MRI signals.
    skin_mm : float
        Thickness of the skin shell.
    min_part_ml : float
        Body parts (connected components) smaller than this are noise and are dropped.
    opening_mm : float
        Radius of the opening that cuts thin bridges to non-body objects (a table).
    max_fat_depth_mm : float or None
        Subcutaneous fat is no farther than this from the skin (along paths through fat).
        ``None``: :data:`MAX_FAT_DEPTH_MM` for the contrast (:attr:`fat_depth_mm`): 90 mm,
        30 mm for ``t2fs``, where muscle reads nearly as dark as fat and the fat runs on
        into the paraspinal muscles and the diaphragm. Measured on the ten CHAOS T2-SPIR scans
        (``benchmarks/bench_real.py``): the four organs' mean Dice 0.328 with 90 mm, 0.36
        with 30 mm (a subject with more than 30 mm of fat is read as 30 mm).
    muscle_depth_mm : float
        Muscle is soft tissue within this distance of the subcutaneous fat or skin.
    wall_gap_mm : float
        Gaps in the muscle wall up to this wide are closed before the fat inside the wall is
        told from the fat outside it (0 turns this off).
    fat_threshold : float or None
        Override the automatic fat threshold (T1 signal units).
    fat_fraction, muscle_fraction : float
        Dixon fat-fraction limits for fat and for muscle.
    ct_body_hu, ct_fat_hu, ct_muscle_hu
        CT thresholds (Hounsfield units).
    """

    contrast: str = "auto"
    bias_correction: bool = True
    skin_mm: float = 2.0
    min_part_ml: float = 15.0
    opening_mm: float = 3.0
    max_fat_depth_mm: float | None = None
    muscle_depth_mm: float = 30.0
    wall_gap_mm: float = 20.0
    dermis_mm: float = 10.0
    fat_threshold: float | None = None
    fat_fraction: float = 0.5
    muscle_fraction: float = 0.3
    ct_body_hu: float = -250.0
    ct_fat_hu: tuple[float, float] = (-190.0, -30.0)
    ct_muscle_hu: tuple[float, float] = (-29.0, 150.0)

    def __post_init__(self):
        if self.contrast not in CONTRASTS:
            raise ValueError(f"contrast must be one of {CONTRASTS}, got {self.contrast!r}")
        for name in ("skin_mm", "max_fat_depth_mm", "muscle_depth_mm", "dermis_mm"):
            value = getattr(self, name)
            if value is None and name == "max_fat_depth_mm":
                continue
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be positive, got {value!r}")
        for name in ("min_part_ml", "opening_mm", "wall_gap_mm"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be >= 0, got {value!r}")
        for name in ("fat_fraction", "muscle_fraction"):
            if not 0 < getattr(self, name) < 1:
                raise ValueError(f"{name} must be in (0, 1), got {getattr(self, name)!r}")
        for name in ("ct_fat_hu", "ct_muscle_hu"):
            lo, hi = (float(v) for v in getattr(self, name))
            if not lo < hi:
                raise ValueError(f"{name} must be (low, high) with low < high")
            object.__setattr__(self, name, (lo, hi))

    @property
    def fat_depth_mm(self) -> float:
        """``max_fat_depth_mm``, or the contrast's default when it is ``None``."""
        if self.max_fat_depth_mm is not None:
            return float(self.max_fat_depth_mm)
        return MAX_FAT_DEPTH_MM.get(self.contrast, MAX_FAT_DEPTH_MM["default"])


# --------------------------------------------------------------------------------------------
# building blocks
# --------------------------------------------------------------------------------------------
def _slice_axis(affine) -> int:
    """The voxel axis closest to the world's superior-inferior axis."""
    a = np.asarray(affine)[:3, :3]
    return int(np.argmax(np.abs(a[2]) / np.linalg.norm(a, axis=0)))


def _ball(radius_mm: float, spacing) -> np.ndarray:
    r = np.maximum(np.floor(radius_mm / np.asarray(spacing)), 0).astype(int)
    grids = np.ogrid[tuple(slice(-n, n + 1) for n in r)]
    dist2 = sum((g * s) ** 2 for g, s in zip(grids, spacing))
    return dist2 <= radius_mm ** 2 + 1e-9


def _fill_holes(mask: np.ndarray, axis: int, *, frame: np.ndarray | None = None
                ) -> np.ndarray:
    """Holes filled in every slice across ``axis`` and then in 3-D.

    ``frame`` marks the image border where the body is cut by the field of view: there the
    slice is taken to continue as body, so a dark region closed off by tissue and a cut edge
    (a muscle at the side of a partial field of view) is a hole, while one open to air at the
    border is not.
    """
    moved = np.moveaxis(np.asarray(mask, dtype=bool), axis, 0)
    if frame is None:
        slices = fill_holes(moved, axes=(1, 2))
    else:
        slices = _fill_framed(moved, np.moveaxis(frame, axis, 0))
    return fill_holes(np.moveaxis(slices, 0, axis))


def _fill_framed(moved: np.ndarray, fr: np.ndarray) -> np.ndarray:
    """Each slice's holes (the first axis: slices), the image border taken as body where the
    ``fr`` says tissue is cut there (see :func:`_fill_holes`). On the slices' box of ``moved``
    and a voxel around it where, in every slice, each of the border's sides beyond the box
    has air on it: the air around the box is then open to it, as in the whole slice;
    otherwise on the whole slices."""
    n = moved.shape
    whole = tuple(slice(0, k) for k in n)
    box = mask_box(moved, 1) or whole
    box = whole[:1] + box[1:]
    # each side of the border the box stops short of, slice by slice
    sides = [(fr[:, 0, :], box[1].start > 0), (fr[:, -1, :], box[1].stop < n[1]),
             (fr[:, :, 0], box[2].start > 0), (fr[:, :, -1], box[2].stop < n[2])]
    if not all(np.all(~side.all(axis=1)) for side, cut in sides if cut):
        box = whole
    part, fpart = moved[box], fr[box]
    padded = np.pad(part, ((0, 0), (1, 1), (1, 1)))
    # the border's ring: the frame where the box reaches the image's side, air where it does
    # not (open to the air around the box)
    if box[1].start == 0:
        padded[:, 0, 1:-1] = fpart[:, 0]
    if box[1].stop == n[1]:
        padded[:, -1, 1:-1] = fpart[:, -1]
    if box[2].start == 0:
        padded[:, 1:-1, 0] = fpart[:, :, 0]
    if box[2].stop == n[2]:
        padded[:, 1:-1, -1] = fpart[:, :, -1]
    out = np.zeros(moved.shape, dtype=bool)
    out[box] = fill_holes(padded, axes=(1, 2))[:, 1:-1, 1:-1] | part
    return out


def fill_holes(mask: np.ndarray, *, axes=None) -> np.ndarray:
    """``ndimage.binary_fill_holes`` in one labelling: the background that is connected
    (through faces, along ``axes``) to the array's border along ``axes`` stays; the rest is
    filled. ``axes=None``: every axis (3-D holes); ``axes=(1, 2)`` on a stack of slices: each
    slice's own 2-D holes, all at once. The same voxels as ``binary_fill_holes`` (which
    floods the background from the border by repeated dilation), at a fraction of the time;
    labelled on the mask's box and a voxel around it (the background beyond it is one with
    that voxel, and open to the border).
    """
    mask = np.asarray(mask, dtype=bool)
    box = mask_box(mask, 1)
    if box is None:
        return mask.copy()
    out = np.zeros(mask.shape, dtype=bool)
    out[box] = _fill_holes_all(mask[box], axes)
    return out


def _fill_holes_all(mask: np.ndarray, axes) -> np.ndarray:
    axes = tuple(range(mask.ndim)) if axes is None else tuple(axes)
    centre = (1,) * mask.ndim
    structure = np.zeros((3,) * mask.ndim, dtype=bool)
    structure[centre] = True
    for a in axes:
        for end in (0, 2):
            idx = list(centre)
            idx[a] = end
            structure[tuple(idx)] = True
    labels, n = ndimage.label(~mask, structure=structure)
    if n == 0:
        return mask.copy()
    outside = np.zeros(n + 1, dtype=bool)
    for a in axes:
        for end in (0, -1):
            outside[np.take(labels, end, axis=a)] = True
    outside[0] = False             # the mask itself
    return ~outside[labels]


def _border(shape) -> np.ndarray:
    b = np.zeros(shape, dtype=bool)
    b[[0, -1]] = True
    b[:, [0, -1]] = True
    b[:, :, [0, -1]] = True
    return b


def body_mask(candidate: np.ndarray, affine, *, opening_mm: float = 3.0,
              min_part_ml: float = 15.0, frame: np.ndarray | None = None) -> np.ndarray:
    """Body from a thresholded mask: opened, parts of at least ``min_part_ml`` kept (all of
    them: arms are body), holes filled (``frame``: see :func:`_fill_holes`)."""
    spacing = voxel_sizes(affine)
    mask = np.asarray(candidate, dtype=bool)
    if opening_mm > 0 and opening_mm >= spacing.min():
        mask = _open(mask, opening_mm, spacing, _slice_axis(affine))
    box = mask_box(mask)
    if box is None:
        return mask
    labels, n = ndimage.label(mask[box])
    sizes = np.bincount(labels.ravel())[1:] * float(np.prod(spacing)) / 1000.0
    keep = np.zeros(n + 1, dtype=bool)
    keep[1:] = sizes >= min(min_part_ml, sizes.max())
    mask = np.zeros(mask.shape, dtype=bool)
    mask[box] = keep[labels]
    return _fill_holes(mask, _slice_axis(affine), frame=frame)


#: the largest ball (voxels) the opening erodes and dilates by; past it, distance maps are
#: faster and use less memory (the offsets ndimage keeps grow with the ball)
_BALL_VOXELS = 9 ** 3


def _open(mask: np.ndarray, radius_mm: float, sampling, axis: int = 2) -> np.ndarray:
    """Morphological opening by a ball of ``radius_mm``, the image border not eroding: the
    voxels of thresholded distance maps (``distance_transform_edt(mask) > radius_mm``, then
    of its complement ``<= radius_mm``). For a ball of a few voxels across (up to
    :data:`_BALL_VOXELS`) by erosion and dilation with the ball of voxel offsets, the same
    voxels at a twentieth of the time (a 256x256x200 scan: 7.7 s -> 0.34 s); for a larger
    one (fine voxels) by the distance maps themselves, slab by slab along ``axis``."""
    ball = _ball(radius_mm, sampling)
    if ball.size <= _BALL_VOXELS:
        eroded = ndimage.binary_erosion(mask, structure=ball, border_value=1)
        return ndimage.binary_dilation(eroded, structure=ball)
    sampling = np.asarray(sampling, float)

    def opening(part, part_sampling):
        eroded = ndimage.distance_transform_edt(part, sampling=part_sampling) > radius_mm
        return ndimage.distance_transform_edt(~eroded, sampling=part_sampling) <= radius_mm

    return _by_slabs(opening, mask, sampling, axis, 2.0 * radius_mm)


#: the voxels of a slab :func:`_by_slabs` works on (its distance maps: some 20 bytes a voxel)
_SLAB_VOXELS = 1 << 23


def _by_slabs(fn, mask: np.ndarray, sampling, axis: int, reach_mm: float,
              slab: int | None = None) -> np.ndarray:
    """``fn(part, part_sampling)`` applied to slabs of ``slab`` slices along ``axis`` (by
    default as many as hold :data:`_SLAB_VOXELS`, at least 24), each with ``reach_mm`` (plus
    a slice) of neighbours on both sides, and stitched: the same result as on the whole
    volume for an ``fn`` whose value at a voxel depends only on the voxels within
    ``reach_mm`` of it, at the memory of one slab."""
    sampling = np.asarray(sampling, float)
    overlap = int(np.ceil(reach_mm / sampling[axis])) + 1
    if slab is None:
        per_slice = max(1, mask.size // max(1, mask.shape[axis]))
        slab = max(24, _SLAB_VOXELS // per_slice - 2 * overlap)
    m = np.moveaxis(mask, axis, 0)
    part_sampling = np.concatenate([[sampling[axis]], np.delete(sampling, axis)])
    out = np.zeros(m.shape, dtype=bool)
    for start in range(0, m.shape[0], slab):
        stop = min(start + slab, m.shape[0])
        lo, hi = max(0, start - overlap), min(m.shape[0], stop + overlap)
        part = m[lo:hi]
        if not part[start - lo:stop - lo].any():
            continue
        out[start:stop] = fn(part, part_sampling)[start - lo:stop - lo]
    return np.moveaxis(out, 0, axis)


def _close(mask: np.ndarray, radius_mm: float, sampling) -> np.ndarray:
    """Morphological closing by a ball of ``radius_mm`` (exact, through distance maps); the
    image border does not erode."""
    pad = int(np.ceil(radius_mm / np.min(sampling))) + 1
    padded = np.pad(mask, pad)
    dilated = ndimage.distance_transform_edt(~padded, sampling=sampling) <= radius_mm
    closed = ndimage.distance_transform_edt(dilated, sampling=sampling) > radius_mm
    return closed[tuple(slice(pad, -pad) for _ in range(mask.ndim))]


def _cavity(soft: np.ndarray, affine, radius_mm: float) -> np.ndarray:
    """Inside the muscle wall: soft tissue closed over gaps up to ``2 x radius_mm`` in each
    axial slice, holes filled. Fat in here is not subcutaneous (visceral, intermuscular).
    Slice by slice (2-D distance maps), so the memory is a slice's, not the volume's; each on
    its soft tissue's box and a voxel of air around it (the closing pads its own margin, the
    air around the box is open to the slice's border: the same voxels)."""
    if radius_mm <= 0 or not soft.any():
        return np.zeros(soft.shape, dtype=bool)
    axis = _slice_axis(affine)
    sampling = np.delete(voxel_sizes(affine), axis)
    out = np.zeros(soft.shape, dtype=bool)
    src, dst = np.moveaxis(soft, axis, 0), np.moveaxis(out, axis, 0)
    for k in range(src.shape[0]):
        box = mask_box(src[k], 1)
        if box is not None:
            dst[k][box] = ndimage.binary_fill_holes(_close(src[k][box], radius_mm, sampling))
    return out


def refine_edge(body: np.ndarray, signal: np.ndarray, *, band_voxels: int = 2) -> np.ndarray:
    """Move the body's outer edge to where the signal is halfway between the air outside and
    the tissue just inside (the partial-volume midpoint), within ``band_voxels`` of the first
    guess.

    A threshold chosen to find the body robustly (low, to keep dark tissue) is not the one that
    puts its edge in the right place. The tissue level is first read a few voxels inside the
    guess, then, once more, on the outermost layer of the refined body (the skin).
    """
    if body.all() or not body.any():
        return body
    # on the body's box and the air around it that the dilations reach (and a voxel more):
    # the erosions and dilations are the whole grid's there, the air's level is read on the
    # whole grid
    box = mask_box(body, band_voxels + 2)
    part, values = body[box], signal[box]
    air_values = _every_nth(signal, box, ndimage.binary_dilation(part,
                                                                 iterations=band_voxels + 1), 7)
    if not air_values.size:
        return body
    air = float(np.median(air_values))
    grown = ndimage.binary_dilation(part, iterations=band_voxels)
    core = ndimage.binary_erosion(part, iterations=band_voxels, border_value=1)
    band = grown & ~core
    inner = ndimage.binary_erosion(part, iterations=1, border_value=1)
    ring = inner & ~ndimage.binary_erosion(part, iterations=3, border_value=1)
    if not ring.any():
        return body
    refined = core | (band & (values > 0.5 * (float(np.median(values[ring])) + air)))
    outer = refined & ~ndimage.binary_erosion(refined, iterations=1, border_value=1)
    if outer.any():
        skin = float(np.percentile(values[outer], 75))
        refined = core | (band & (values > 0.5 * (skin + air)))
    out = np.zeros(body.shape, dtype=bool)
    out[box] = refined
    return out


def _every_nth(values: np.ndarray, box, held: np.ndarray, n: int) -> np.ndarray:
    """``values[~mask][::n]`` for the mask that is ``held`` on ``box`` and false elsewhere,
    without the whole grid's mask or the values it selects: slab by slab along the first
    axis (the grid's C order)."""
    out, seen = [], 0
    rows = max(1, (1 << 22) // max(1, int(np.prod(values.shape[1:]))))
    for i0 in range(0, values.shape[0], rows):
        i1 = min(i0 + rows, values.shape[0])
        keep = np.ones((i1 - i0,) + values.shape[1:], dtype=bool)
        lo, hi = max(i0, box[0].start), min(i1, box[0].stop)
        if lo < hi:
            keep[(slice(lo - i0, hi - i0),) + tuple(box[1:])] = \
                ~held[lo - box[0].start:hi - box[0].start]
        at = np.flatnonzero(keep)
        out.append(values[i0:i1].reshape(-1)[at[(-seen) % n::n]])
        seen += len(at)
    return np.concatenate(out)


def beyond_view(body: np.ndarray, *, margin_voxels: int = 3) -> np.ndarray:
    """Background that is only a thin strip along the image border (at most ``margin_voxels``
    wide and not next to wider air): zeros a scanner pads a field of view with beside a body
    that it cuts. Treated as more body, not as air, so that no skin is drawn there."""
    band = np.zeros(body.shape, dtype=bool)
    for axis, n in enumerate(body.shape):
        if n > 2 * margin_voxels:      # a slab a few voxels thick has no strip of its own
            strip = [slice(None)] * 3
            for part in (slice(None, margin_voxels), slice(-margin_voxels, None)):
                strip[axis] = part
                band[tuple(strip)] = True
    background = ~body
    air = background & ~band
    if not (background & band).any():
        return np.zeros(body.shape, dtype=bool)
    near_air = ndimage.binary_dilation(air, iterations=margin_voxels, mask=background)
    return background & band & ~near_air


def skin_shell(body: np.ndarray, affine, skin_mm: float,
               beyond: np.ndarray | None = None) -> np.ndarray:
    """The outer ``skin_mm`` of the body. Where the body reaches the edge of the image (or a
    strip ``beyond`` the view) it is taken to continue, so cut faces get no skin.

    The depth of a body voxel is its distance to the nearest voxel outside the body (the
    Euclidean distance transform, through the spacing). The nearest outside voxel always
    touches the body, so the distances are taken from a KD-tree over those voxels, and only
    on the band of body voxels that can lie within the skin (and their neighbours, for the
    map's gradient): the same values as a full distance map and its gradient, which needed
    some 60 bytes a voxel, in about 20.
    """
    spacing = voxel_sizes(affine)
    # the deepest voxel kept lies at most half a lattice step (at most the largest spacing)
    # below the skin's depth
    reach = skin_mm + 0.5 * spacing.max()
    # a voxel more than k 26-neighbour steps from the outside is more than `reach` mm deep
    steps = int(np.ceil(reach / spacing.min())) + 1
    # how far from the body (voxels) anything counts: the erosion's steps, the distances'
    # search (below). On the body's box grown by that, what lies beyond it changes nothing
    search = reach + 1.01 * spacing.max()
    margin = max(steps, int(np.ceil(search / spacing.min()))) + 2
    shell = np.zeros(body.shape, dtype=bool)
    box = mask_box(body, margin)
    if box is not None:
        whole = body[box] if beyond is None else body[box] | beyond[box]
        shell[box] = _skin_shell_on(body[box], whole, spacing, affine, skin_mm, reach, steps,
                                    search, np.array([s.start for s in box]))
    return shell


def _skin_shell_on(body, whole, spacing, affine, skin_mm: float, reach: float, steps: int,
                   search: float, origin) -> np.ndarray:
    """:func:`skin_shell` on a box whose first voxel is ``origin`` of the grid (positions
    taken from the grid's, so the distances are the grid's to the bit)."""
    from scipy.spatial import cKDTree

    padded = np.pad(whole, 1, mode="edge")
    cube = np.ones((3, 3, 3), dtype=bool)
    deep = ndimage.binary_erosion(padded, structure=cube, iterations=steps, border_value=1)
    band = padded & ~deep & np.pad(body, 1)      # body voxels (not those beyond the view)
    del deep
    outside = ~padded & ndimage.binary_dilation(padded, structure=cube)
    shell = np.zeros(body.shape, dtype=bool)
    if band.any() and outside.any():
        # a lattice's points: a tree split at the middle of each box, not at the median, is
        # built and searched faster (1.4 times on CHAOS's 1.25 x 1.25 x 7.7 mm voxels; with
        # the bound below, the search 4.8 times)
        tree = cKDTree((np.argwhere(outside) + origin) * spacing, balanced_tree=False,
                       compact_nodes=False)
        del outside
        # the distance map on the band and its neighbours (0 outside the body), enough for
        # the same central differences as a full map's gradient. A voxel deeper than `reach`
        # is dropped below, and a neighbour of one kept is at most a voxel's spacing deeper
        # (the distance to a set changes by no more than the step): the search stops there
        # (inf beyond), every value used the same as a full map's
        wanted = ndimage.binary_dilation(band, structure=cube) & padded
        distance = np.zeros(padded.shape)
        distance[wanted] = tree.query((np.argwhere(wanted) + origin) * spacing, workers=-1,
                                      distance_upper_bound=search)[0]
        del wanted
        flat = np.flatnonzero(band)
        depth = distance.ravel()[flat]
        near = depth <= reach
        flat, depth = flat[near], depth[near]
        strides = np.array(padded.strides) // padded.itemsize
        grad = np.stack([(distance.ravel()[flat + st] - distance.ravel()[flat - st]) / (2 * h)
                         for st, h in zip(strides, spacing)], axis=1)
        del distance
        # the body's edge lies between the outermost voxel centres and the air's: on average
        # half a lattice step outside them, the step being the largest projection of a voxel
        # edge on the surface's normal (a voxel edge for an axis-aligned surface, less for an
        # oblique one)
        unit = grad / np.maximum(np.linalg.norm(grad, axis=1, keepdims=True), 1e-9)
        axes = np.asarray(affine, dtype=float)[:3, :3] / spacing
        step = np.max(np.abs(unit @ axes) * spacing, axis=1)
        keep = flat[depth - 0.5 * step <= skin_mm]
        idx = np.column_stack(np.unravel_index(keep, padded.shape)) - 1
        shell[tuple(idx.T)] = True
    outermost = body & ~ndimage.binary_erosion(padded, iterations=1)[1:-1, 1:-1, 1:-1]
    return shell | outermost


def _skin(body, affine, params):
    return skin_shell(body, affine, params.skin_mm, beyond_view(body))


def _n4(vol: Volume, mask: np.ndarray, *, shrink: int = 6) -> np.ndarray:
    """N4 bias-field corrected copy of a scalar volume (SimpleITK).

    The field is fitted on a grid ``shrink`` times coarser (it is smooth) and interpolated back,
    which keeps the correction to a few seconds for a whole-body scan.
    """
    import SimpleITK as sitk

    data = np.asarray(vol.data, np.float32)
    factor = [max(1, min(shrink, n // 16)) for n in data.shape]
    small = data[::factor[0], ::factor[1], ::factor[2]]
    small_mask = mask[::factor[0], ::factor[1], ::factor[2]]
    affine = vol.affine.copy()
    affine[:3, :3] = affine[:3, :3] * np.asarray(factor, dtype=float)
    kept = [a for a in range(3) if data.shape[a] > 1]
    if len(kept) < 2:
        return data.copy()
    if len(kept) == 3:
        image = sitk.Cast(volume_to_sitk(Volume(np.ascontiguousarray(small), affine),
                                         "n4.nii"), sitk.sitkFloat32)
        mask_img = volume_to_sitk(Volume(np.ascontiguousarray(small_mask).astype(np.uint8),
                                         affine), "mask.nii")
        mask_img.CopyInformation(image)
    else:
        # N4 fits a B-spline over every axis of its image, and an axis one voxel long (a single
        # slice) has none to fit: such an image is corrected in the two dimensions it has
        spacing = np.sqrt((affine[:3, :3] ** 2).sum(axis=0))
        flat = tuple(a for a in range(3) if a not in kept)

        def image_of(values):
            img = sitk.GetImageFromArray(np.ascontiguousarray(np.squeeze(values, flat).T))
            img.SetSpacing([float(spacing[a]) for a in kept])
            return img

        image = sitk.Cast(image_of(small), sitk.sitkFloat32)
        mask_img = image_of(small_mask.astype(np.uint8))
    n4 = sitk.N4BiasFieldCorrectionImageFilter()
    n4.SetMaximumNumberOfIterations([30, 20, 10])
    n4.Execute(image, mask_img)
    log_field = sitk.GetArrayFromImage(n4.GetLogBiasFieldAsImage(image)).T.reshape(small.shape)
    # the field back on the full grid: linear interpolation one axis at a time (the same as
    # trilinear), the last axis slab by slab, so that no full-size float64 array is made
    field = np.asarray(log_field, np.float32)
    for axis in (0, 1):
        field = _linear_upsample(field, axis, data.shape[axis], factor[axis])
    out = np.empty(data.shape, np.float32)
    slab = max(1, (1 << 22) // max(1, data.shape[1] * data.shape[2]))
    for start in range(0, data.shape[0], slab):
        part = _linear_upsample(field[start:start + slab], 2, data.shape[2], factor[2])
        np.exp(part, out=part)
        np.divide(data[start:start + slab], part, out=out[start:start + slab])
    return out


def _linear_upsample(values: np.ndarray, axis: int, n: int, factor: int) -> np.ndarray:
    """Samples ``i / factor`` (i < n) of ``values`` along ``axis``, linearly interpolated,
    clamped at the ends (``ndimage.map_coordinates(order=1, mode="nearest")`` on that axis)."""
    last = values.shape[axis] - 1
    x = np.minimum(np.arange(n) / factor, last)
    lo = np.floor(x).astype(np.intp)
    hi = np.minimum(lo + 1, last)
    shape = [1] * values.ndim
    shape[axis] = n
    t = (x - lo).astype(np.float32).reshape(shape)
    out = np.take(values, lo, axis=axis)
    out *= 1 - t
    out += t * np.take(values, hi, axis=axis)
    return out


def _mr_levels(signal: np.ndarray, *, ignore_zeros: bool = False) -> tuple[float, float]:
    """Body threshold and air level of a magnitude MR image.

    On a log-intensity histogram, air (noise, or zeros where the scanner masks it) is the
    lowest mode; the threshold is the deepest valley between it and the next mode of tissue.
    This holds when soft tissue is dark (fat-weighted sequences) and when the field of view
    holds little air. Without a separate air mode, Otsu's threshold on log intensity is used.
    """
    from skimage.filters import threshold_otsu

    sample = np.maximum(signal[::2, ::2, ::2].ravel(), 0)
    if ignore_zeros:
        # voxels set to 0 (by the scanner or a preprocessing) are air, but as a spike with
        # empty bins above it they make the "valley" right at zero, under the noise, where a
        # fat-suppressed image's fat reads: the histogram is of the rest (not for T1 or fat
        # images, whose darkest tissue, muscle, may read at the noise: there the gap is right)
        zero = sample <= 1e-3 * max(float(np.percentile(sample, 99)), 1e-12)
        if 0.01 < zero.mean() < 0.99:
            sample = sample[~zero]
    logs = np.log1p(sample)
    hist, edges = np.histogram(logs, bins=160)
    hist = np.pad(ndimage.gaussian_filter1d(hist.astype(float), 2.0, mode="constant"), 1)
    centers = np.pad(0.5 * (edges[1:] + edges[:-1]), 1, mode="edge")
    tall = hist.max() * 0.01
    peaks = [i for i in range(1, len(hist) - 1)
             if hist[i] >= hist[i - 1] and hist[i] > hist[i + 1] and hist[i] > tall]
    t = None
    if len(peaks) >= 2:
        first = peaks[0]
        second = max(peaks[1:], key=lambda i: hist[i])  # the main tissue mode
        valley = first + int(np.argmin(hist[first:second + 1]))
        if hist[valley] < 0.5 * min(hist[first], hist[second]):
            t = float(np.expm1(centers[valley]))
    if t is None:
        t = float(np.expm1(threshold_otsu(logs)))
    return t, t


def _subcutaneous(skin: np.ndarray, fat: np.ndarray, affine, max_depth_mm: float) -> np.ndarray:
    return reachable_fat(skin, fat, affine, max_depth_mm=max_depth_mm)


def _assemble(body, skin, fat, soft, affine, params) -> np.ndarray:
    """The label map from the body and its tissue masks (the skin inside the body), worked out
    on the body's box and a voxel of air around it: each step's value at a voxel depends on
    the voxels near it, and the air beyond the box is all alike (a 256 x 256 x 200 trunk:
    37 % of the grid; 3.9 -> 1.6 s). The same labels as on the whole grid; see
    :func:`_box_fill_exact` for the one step whose sizes could differ."""
    labels = np.zeros(body.shape, np.uint8)
    box = mask_box(body, 1)
    if box is None:
        return labels
    voxel_ml = float(np.prod(voxel_sizes(affine))) / 1000.0
    # specks of noise inside the fat are fat (holes under 0.5 ml)
    hole_max = max(int(0.5 / voxel_ml), 1)
    if not _box_fill_exact(box, body.shape, hole_max):
        box = (slice(None),) * body.ndim
    labels[box] = _assemble_on(body[box], skin[box], fat[box], soft[box], affine, params,
                               hole_max)
    return labels


def _box_fill_exact(box, shape, hole_max: int) -> bool:
    """Whether holes of up to ``hole_max`` voxels are filled alike on the box as on the grid.
    The background components inside the box are the grid's, cut by it: those reaching a
    face of the box inside the grid are smaller there. Each of them holds that face's whole
    layer of air (the box's margin), so where every such face is larger than ``hole_max``,
    none is taken for a hole."""
    face = inner_face(box, shape)
    return face is None or face > hole_max


def _assemble_on(body, skin, fat, soft, affine, params, hole_max: int) -> np.ndarray:
    from skimage.morphology import remove_small_holes

    fat = remove_small_holes(fat & body, max_size=hole_max)
    # the wall is soft tissue away from the skin: partial-volume voxels under the skin must not
    # let the closing bridge the subcutaneous fat itself
    under_skin = ndimage.binary_dilation(skin, iterations=2) & ~skin
    cavity = _cavity(soft & body & ~skin & ~under_skin & ~fat, affine, params.wall_gap_mm / 2)
    subq = _subcutaneous(skin, fat & ~skin & ~cavity, affine, params.fat_depth_mm)
    labels = np.zeros(body.shape, np.uint8)
    labels[body] = INNER_BODY
    labels[subq] = SUBCUTANEOUS_FAT
    labels[skin] = SKIN
    inner = labels == INNER_BODY
    if inner.any():
        shallow = _within_depth(inner, voxel_sizes(affine), params.muscle_depth_mm,
                                _slice_axis(affine))
        labels[shallow & soft] = MUSCLE
    return labels


def _within_depth(mask: np.ndarray, spacing, limit_mm: float, axis: int) -> np.ndarray:
    """The voxels of ``mask`` at most ``limit_mm`` from a voxel outside it (the image's border
    does not count as outside), slab by slab (see :func:`_by_slabs`)."""

    def shallow(part, part_sampling):
        depth = ndimage.distance_transform_edt(np.pad(part, 1, mode="edge"),
                                               sampling=part_sampling)[1:-1, 1:-1, 1:-1]
        return part & (depth <= limit_mm)

    return _by_slabs(shallow, mask, spacing, axis, limit_mm)


# --------------------------------------------------------------------------------------------
# the three contrasts
# --------------------------------------------------------------------------------------------
#: the fewest voxels of body whose histogram the tissue thresholds can split
MIN_BODY_VOXELS = 100


class _TooLittleBody(Exception):
    """The body found is too small to threshold; :func:`segment` names the image."""


def _mr_body(signal: np.ndarray, raw: np.ndarray, affine, params):
    """The body, and the frame of tissue cut off at the image border (see _fill_holes).
    Raises _TooLittleBody where it holds under MIN_BODY_VOXELS voxels."""
    t_body, t_air = _mr_levels(signal, ignore_zeros=params.contrast == "t2fs")
    frame = signal > t_air  # the image border where tissue, not air, is cut off
    body = body_mask(signal > t_body, affine, opening_mm=params.opening_mm,
                     min_part_ml=params.min_part_ml, frame=frame)
    body = _fill_holes(refine_edge(body, raw), _slice_axis(affine), frame=frame)
    n = int(np.count_nonzero(body))
    if n < MIN_BODY_VOXELS:
        raise _TooLittleBody(NO_BODY if n == 0 else
                             f"the body found is only {n} voxels: too few to tell its tissues "
                             f"apart (does the body fill the whole image, with no air around "
                             f"it?)")
    return body, frame


def _mode(values: np.ndarray, bins: int = 64) -> float:
    """The peak of a lightly smoothed histogram of ``values``."""
    hist, edges = np.histogram(values, bins=bins)
    i = int(np.argmax(ndimage.gaussian_filter1d(hist.astype(float), 1.5)))
    return float(0.5 * (edges[i] + edges[i + 1]))


def _fat_threshold(values: np.ndarray) -> float:
    """Halfway between the muscle and the fat peaks of the body's T1 histogram, where a voxel
    half muscle and half fat (one on the fascia) falls. The fat peak is the mode of the upper
    class of a three-class Otsu split; the muscle peak is the mode between 0.15 and 0.6 of it
    (muscle reads about a third of fat on T1)."""
    from skimage.filters import threshold_multiotsu

    mode = _mode
    t_high = threshold_multiotsu(values, classes=3)[1]
    bright = values[values > t_high]
    if bright.size < 10:
        return float(t_high)
    fat = mode(bright)
    soft = values[(values > 0.15 * fat) & (values < 0.6 * fat)]
    if soft.size < 10:
        return float(t_high)
    return float(0.5 * (mode(soft) + fat))


def _mr_signal(vol: Volume, params: SegmentParams, *, edge_after_n4: bool = True):
    """The body of an MR image and its signal, bias-corrected when asked. The body is found
    first; with ``edge_after_n4`` its edge is placed again on the corrected signal (not for
    fat-only images, where the skin reads dark and N4's field says little near it)."""
    raw = np.asarray(vol.data, np.float32)
    signal = ndimage.gaussian_filter(raw, 0.6)
    body, frame = _mr_body(signal, raw, vol.affine, params)
    if params.bias_correction:
        raw = _n4(vol, body)
        signal = ndimage.gaussian_filter(raw, 0.6)
        if edge_after_n4:
            body = _fill_holes(refine_edge(body, raw), _slice_axis(vol.affine), frame=frame)
    return signal, body


def _segment_t1(vol: Volume, params: SegmentParams) -> np.ndarray:
    signal, body = _mr_signal(vol, params)
    values = signal[body]
    if params.fat_threshold is not None:
        t_fat = float(params.fat_threshold)
    else:
        t_fat = _fat_threshold(values[:: max(1, values.size // 400000)])
    skin = _skin(body, vol.affine, params)
    # soft tissue (muscle, organs) reads 0.12 to ~0.6 of fat on T1; darker is bone, air, fluid
    fat_level = float(np.median(values[values > t_fat])) if (values > t_fat).any() else t_fat
    soft = (signal > 0.12 * fat_level) & (signal <= t_fat)
    return _assemble(body, skin, signal > t_fat, soft, vol.affine, params)


def _segment_fat_image(vol: Volume, params: SegmentParams) -> np.ndarray:
    from skimage.filters import threshold_otsu

    signal, body = _mr_signal(vol, params, edge_after_n4=False)
    values = signal[body]
    # in double precision: Otsu squares differences of intensities, which single precision
    # overflows for values beyond 1e19
    t_fat = float(params.fat_threshold) if params.fat_threshold is not None else \
        float(threshold_otsu(values[:: max(1, values.size // 400000)].astype(np.float64)))
    fat = body & (signal > t_fat)
    # the skin: the outer shell, and the dark tissue from the edge to the fat beneath it
    beyond = beyond_view(body)
    shell = skin_shell(body, vol.affine, params.skin_mm, beyond)
    edge = body & ~ndimage.binary_erosion(np.pad(body | beyond, 1, mode="edge"))[1:-1, 1:-1,
                                                                              1:-1]
    skin = shell | reachable_fat(edge, body & ~fat, vol.affine, max_depth_mm=params.dermis_mm)
    skin &= ~fat
    return _assemble(body, skin, fat, body & ~fat, vol.affine, params)


def _segment_t2fs(vol: Volume, params: SegmentParams) -> np.ndarray:
    """Fat-suppressed T2: the body from the air/tissue valley (as T1); fat the darkest tissue
    class of the body: below halfway between the modes of the lower and the middle classes
    of a three-class Otsu split of its log signal (or ``fat_threshold``), above a third of
    the fat mode; soft tissue the rest."""
    from skimage.filters import threshold_multiotsu

    signal, body = _mr_signal(vol, params)
    values = signal[body]
    values = values[:: max(1, values.size // 400000)]
    logs = np.log1p(np.maximum(values, 0))
    t_low, t_high = threshold_multiotsu(logs, classes=3)
    fat_level = float(np.expm1(_mode(logs[logs < t_low])))
    if params.fat_threshold is not None:
        t_fat = float(params.fat_threshold)
    else:
        # halfway between the fat and the soft-tissue modes (a voxel half fat, half muscle)
        soft_level = float(np.expm1(_mode(logs[(logs >= t_low) & (logs < t_high)])))
        t_fat = 0.5 * (fat_level + soft_level)
    skin = _skin(body, vol.affine, params)
    # darker than a third of fat is air, cortical bone or flowing blood, not fat
    floor = 0.35 * fat_level
    if params.fat_threshold is None:
        # the tissue the subcutaneous fat borders (2-3 voxels past it) may be brighter than
        # muscle (fascia, organs): the threshold is halfway to what is really there
        subq = reachable_fat(skin, body & ~skin & (signal < t_fat) & (signal > floor),
                             vol.affine, max_depth_mm=params.fat_depth_mm)
        near = ndimage.binary_dilation(subq | skin, iterations=3) & \
            ~ndimage.binary_dilation(subq | skin, iterations=1) & body
        if near.sum() > 100:
            t_fat = 0.5 * (fat_level + float(np.median(signal[near])))
    fat = body & (signal < t_fat) & (signal > floor)
    # the skin reads bright: the voxel under it, half skin and half fat, is fat when darker
    # than halfway between the two. The skin's level is its shell's brightest tenth: the
    # shell's voxels share theirs with the air and the fat (the layered trunk at 3 mm: median
    # 198 against 272, and with the median's level 1586 fat voxels under the skin were muscle)
    under = ndimage.binary_dilation(skin) & body & ~skin
    skin_level = float(np.percentile(signal[skin], 90)) if skin.any() else t_fat
    fat |= under & (signal < 0.5 * (fat_level + max(skin_level, t_fat))) & (signal > floor)
    fat |= _between_skin_and_fat(skin, fat, body & (signal > floor))
    soft = body & ~fat
    return _assemble(body, skin, fat, soft, vol.affine, params)


def _between_skin_and_fat(skin: np.ndarray, fat: np.ndarray, tissue: np.ndarray,
                          layers: int = 2) -> np.ndarray:
    """The voxels of ``tissue`` in the ``layers`` voxels under ``skin`` that have fat beside
    them deeper than themselves: what lies between the skin and the subcutaneous fat. The
    muscle lies under the fat, never between the fat and the skin, so such a voxel is the
    fat's or the skin's.

    On CT the skin (dermis) reads as the muscle does. Where it is thicker than the
    segmentation's shell, its deeper part was labelled the tissue under the fat and stood
    between the shell and the fat: on the layered trunk at 1 mm, 15 % of the true skin
    (4424 of 29 276 voxels), and the trees of the skin voxels above it started late or not at
    all (the default estimator's 90th percentile 17.7 mm on a 60 mm trunk). One layer taken
    as skin: 192, and 1.20 mm.

    On a fat-suppressed image such a voxel holds part of the bright skin with the dark fat,
    or is skin where the skin is thicker than its shell, and reads as bright as muscle; it is
    taken as fat. On the
    layered trunk (skin 1.2-3.5 mm) at 3 mm, 1874 fat voxels under the skin read as muscle,
    5.8 % of the fat, and the trees of the skin voxels above them had no fat to start in (at
    1 mm, 22 % of the skin voxels over more than 2 mm of fat read 0 mm); taken so, 229, and
    the fat's Dice went 0.950 to 0.965 (1 mm 0.957 to 0.981). Taken from the deepest layer
    up, so that a voxel is fat when the one under it became fat."""
    depth = ndimage.distance_transform_cdt(~skin, metric="chessboard")
    fat = fat & ~skin
    out = np.zeros_like(fat)
    for d in range(layers, 0, -1):
        deeper = ndimage.binary_dilation((fat | out) & (depth > d), structure=np.ones((3,) * 3))
        out |= (depth == d) & tissue & ~fat & deeper
    return out


def _segment_dixon(fat_img: Volume, water_img: Volume, params: SegmentParams) -> np.ndarray:
    if not fat_img.same_grid(water_img):
        raise ValueError("Dixon fat and water images must be on the same grid")
    f = ndimage.gaussian_filter(np.asarray(fat_img.data, np.float32), 0.6)
    w = ndimage.gaussian_filter(np.asarray(water_img.data, np.float32), 0.6)
    signal = f + w
    raw = np.asarray(fat_img.data, np.float32) + np.asarray(water_img.data, np.float32)
    body, _ = _mr_body(signal, raw, fat_img.affine, params)
    fraction = f / np.maximum(signal, 1e-6)  # the bias field cancels in the ratio
    tissue = signal > _mr_levels(signal)[0]
    skin = _skin(body, fat_img.affine, params)
    fat = tissue & (fraction > params.fat_fraction)
    soft = tissue & (fraction < params.muscle_fraction)
    return _assemble(body, skin, fat, soft, fat_img.affine, params)


def _segment_ct(ct: Volume, params: SegmentParams) -> np.ndarray:
    raw = np.asarray(ct.data, np.float32)
    hu = ndimage.gaussian_filter(raw, 0.7)
    frame = hu > -500.0
    body = body_mask(hu > params.ct_body_hu, ct.affine, opening_mm=params.opening_mm,
                     min_part_ml=params.min_part_ml, frame=frame)
    body = _fill_holes(refine_edge(body, raw), _slice_axis(ct.affine), frame=frame)
    skin = _skin(body, ct.affine, params)
    lo, hi = params.ct_fat_hu
    fat = (hu >= lo) & (hu <= hi)
    # under a skin thinner than the voxel, the smoothing spreads the air's thousand HU through
    # it: the fat beneath reads below the fat's range (the layered trunk at 3 mm: 576 of its
    # 22 455 fat voxels, -208 HU smoothed, -125 raw; fat Dice 0.968). Under the skin (not on
    # the edge) the voxel's own value decides: 88 left, 0.975. A voxel under the skin darker
    # than fat by its own value too is the air and the skin blurred (the real ct_abdomen_small,
    # lying on a pad: TotalSegmentator's fat starts a voxel deeper), not fat.
    under = ndimage.binary_dilation(skin) & body & ~skin & ~ndimage.binary_dilation(~body)
    fat |= under & (hu < lo) & (raw >= lo) & (raw <= hi)
    m_lo, m_hi = params.ct_muscle_hu
    soft = (hu >= m_lo) & (hu <= m_hi)
    # CT's skin reads as the muscle does: where it is thicker than the shell, what lies
    # between the shell and the fat is skin (see _between_skin_and_fat)
    skin = skin | _between_skin_and_fat(skin, fat, body & soft, layers=1)
    return _assemble(body, skin, fat, soft, ct.affine, params)


def recognise_contrast(image: Volume | Mapping[str, Volume]) -> tuple[str, dict]:
    """The contrast of a scan, from the image: ``dixon`` for a fat and water pair; ``ct``
    when a share of it reads below -500 (air in Hounsfield units: MR magnitudes are not
    negative); else MRI, ``t1`` when the layer under the skin (3-12 mm deep: subcutaneous
    fat) ranks in the upper half of the body's intensities, ``t2fs`` (fat-suppressed) when in
    the lower half. Returns the contrast and the evidence (for the record)."""
    if isinstance(image, Mapping):
        return "dixon", {"images": sorted(image)}
    data = np.asarray(image.data, np.float32)
    if data.ndim > 3:
        data = data[..., 0]
    step = tuple(max(1, n // 96) for n in data.shape)
    sub = data[tuple(slice(None, None, s) for s in step)]
    finite = sub[np.isfinite(sub)]
    p1, p99 = (float(v) for v in np.percentile(finite, [1, 99])) if finite.size else (0, 0)
    air = float(np.mean(finite < -500.0)) if finite.size else 0.0
    if air > 0.01 and p1 < -500.0:
        return "ct", {"share_below_-500": round(air, 3), "p1": p1, "p99": p99}
    from skimage.filters import threshold_otsu

    logs = np.log1p(np.maximum(np.nan_to_num(sub), 0))
    t_body = float(np.expm1(threshold_otsu(logs.ravel()))) if np.ptp(logs) > 0 else 0.0
    body = ndimage.binary_fill_holes(ndimage.binary_opening(sub > t_body, iterations=1))
    spacing = np.asarray(image.spacing, float) * np.asarray(step)
    depth = ndimage.distance_transform_edt(np.pad(body, 1), sampling=spacing)[1:-1, 1:-1, 1:-1]
    shell = body & (depth >= 3.0) & (depth <= 12.0)
    tissue = np.sort(sub[body & (depth > 3.0)])
    if shell.sum() < 50 or tissue.size < 200:
        return "t1", {"reason": "too little body to tell; T1 assumed"}
    # where the layer under the skin ranks among the body's intensities: fat is the
    # brightest tissue of a T1, the darkest of a fat-suppressed image
    rank = float(np.searchsorted(tissue, np.median(sub[shell])) / tissue.size)
    return ("t1" if rank >= 0.5 else "t2fs"), {"under_skin_rank": round(rank, 3)}


def segment(image: Volume | Mapping[str, Volume], *,
            params: SegmentParams = SegmentParams(),
            source: str | os.PathLike = "image") -> LabelVolume:
    """Tissue labels (background, skin, subcutaneous fat, inner body, muscle) of a scan.

    Parameters
    ----------
    image : Volume, or mapping with ``"fat"`` and ``"water"`` Volumes for Dixon
    params : SegmentParams
        ``params.contrast`` says what the image is.
    source : str or os.PathLike
        What the errors name (the scan's file).

    Returns
    -------
    LabelVolume
        On the image's grid, ids and names of :data:`TISSUE_LABELS`.

    Raises
    ------
    InputError
        Naming ``source``, where an MR image holds no body, or one too small (under
        :data:`MIN_BODY_VOXELS` voxels) to tell its tissues apart.
    """
    try:
        return _segment(image, params)
    except _TooLittleBody as exc:
        raise InputError(source, str(exc)) from None


def _segment(image, params: SegmentParams) -> LabelVolume:
    if params.contrast == "auto":
        from dataclasses import replace

        params = replace(params, contrast=recognise_contrast(image)[0])
    if params.contrast == "dixon":
        if not isinstance(image, Mapping) or not {"fat", "water"} <= set(image):
            raise ValueError("Dixon segmentation needs a mapping with 'fat' and 'water' images")
        ref = image["fat"]
        data = _segment_dixon(image["fat"], image["water"], params)
    else:
        ref = image[params.contrast] if isinstance(image, Mapping) else image
        if ref.n_components != 1:
            raise ValueError(f"segmentation needs a scalar image, got {ref.n_components} "
                             f"components")
        data = {"t1": _segment_t1, "ct": _segment_ct, "fat": _segment_fat_image,
                "t2fs": _segment_t2fs}[
            params.contrast](ref, params)
    return LabelVolume(data, ref.affine, TISSUE_LABELS)
