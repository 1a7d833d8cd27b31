"""Where on the body is this scan? The reference placed on a scan by the scan's own content.

A scan covers a band of the body, and the skin of a trunk band is nearly a tube: where the band
lies along the body is barely told by its shape. What the band holds is: bones, lungs, liver,
kidneys, the bladder, each at its height. So the reference is drawn as an image of the scan's
contrast (:func:`render_reference`: its tissue classes with an intensity model per contrast)
and the scan is scored against it at every height of the reference, over a few scales, with
the band's centre on the body's centre across the axis (:func:`place_reference`):

1. **coarse**: every height of the reference 10 mm apart (the whole body), axial scales 0.85 to
   1.15, the in-plane scale from the body's outline (a band of the thighs alone, whose content
   tells neither scale and whose outline is as much its fat's as its own: both scales from the
   depth of what lies inside the fat); scored by normalised mutual information
   between the scan's intensities and the reference's tissue classes (it does not assume equal
   intensities, nor even an intensity model: a class is a bin), minus the skin's distance;
2. **fine**: around the best few, heights 2 mm apart, in-plane shifts and small rotations about
   the body axis, by the same score;
3. the best and the runner-up (a placement more than 40 mm away along the axis) are recorded
   with their scores and a confidence (the best's margin over the runner-up, in units of the
   score's spread over the heights), and the spread along the body of the heights that score
   as well within the score's own sampling noise (:func:`_axis_spread`); a placement whose
   confidence is low or whose spread is wide is said to be ambiguous.

The result is a similarity with separate in-plane and axial scales (reference RAS mm -> scan RAS
mm), the registration's initial alignment (:mod:`.register`).
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from ._cache import load_arrays, store_arrays
from .affines import apply_affine
from .anatomy import ReferenceAnatomy
from .volume import Volume

__all__ = ["CLASSES", "INTENSITY_MODELS", "PlaceParams", "Placement", "place_reference",
           "placed_classes", "placement_scan", "reference_classes", "render_reference"]

#: the reference's tissue classes as drawn (index = class id)
CLASSES = ("air", "skin", "fat", "soft", "muscle", "bone", "lung", "liver", "spleen", "kidney",
           "heart", "fluid", "bowel", "stomach", "brain")
CLASS_ID = {name: i for i, name in enumerate(CLASSES)}

#: nominal intensity of each class per contrast: t1 (fat = 1), t2fs (fat-suppressed T2, fluid
#: = 1), dixon (fat fraction), ct (HU), fat (a fat-only image)
INTENSITY_MODELS = {
    "t1": dict(air=0.0, skin=0.45, fat=1.0, soft=0.40, muscle=0.30, bone=0.55, lung=0.03,
               liver=0.45, spleen=0.33, kidney=0.33, heart=0.22, fluid=0.08, bowel=0.38,
               stomach=0.30, brain=0.5),
    "t2fs": dict(air=0.0, skin=0.45, fat=0.10, soft=0.35, muscle=0.22, bone=0.18, lung=0.04,
                 liver=0.30, spleen=0.60, kidney=0.62, heart=0.30, fluid=1.0, bowel=0.50,
                 stomach=0.60, brain=0.50),
    "dixon": dict(air=0.0, skin=0.10, fat=0.92, soft=0.15, muscle=0.03, bone=0.50, lung=0.0,
                  liver=0.04, spleen=0.01, kidney=0.01, heart=0.0, fluid=0.0, bowel=0.05,
                  stomach=0.03, brain=0.0),
    "ct": dict(air=-1000.0, skin=30.0, fat=-100.0, soft=25.0, muscle=50.0, bone=450.0,
               lung=-850.0, liver=60.0, spleen=48.0, kidney=35.0, heart=40.0, fluid=8.0,
               bowel=32.0, stomach=20.0, brain=35.0),
    "fat": dict(air=0.0, skin=0.05, fat=1.0, soft=0.1, muscle=0.03, bone=0.5, lung=0.0,
                liver=0.04, spleen=0.01, kidney=0.01, heart=0.0, fluid=0.0, bowel=0.05,
                stomach=0.03, brain=0.0),
}

# organ names -> class (the first key found in the name); other organs are soft tissue
_ORGAN_CLASSES = (("liver", "liver"), ("spleen", "spleen"), ("kidney", "kidney"),
                  ("heart", "heart"), ("bladder", "fluid"), ("gallbladder", "fluid"),
                  ("intestine", "bowel"), ("colon", "bowel"), ("bowel", "bowel"),
                  ("stomach", "stomach"), ("brain", "brain"), ("lung", "lung"),
                  ("trachea", "air"), ("bronch", "air"))


def structure_class(structure) -> str:
    """The drawn class of a reference structure (by tissue class, organs by name)."""
    if structure.tissue_class in ("bone", "muscle"):
        return structure.tissue_class
    if structure.tissue_class == "organ":
        name = structure.name.lower()
        for key, cls in _ORGAN_CLASSES:
            if key in name:
                return cls
    return "soft"


# =============================================================================================
# the reference as an image
# =============================================================================================
def reference_classes(reference: ReferenceAnatomy, affine: NDArray, shape, *,
                      fatmap=None, skin_mm: float = 2.0, fat_mm: float = 25.0,
                      body: NDArray[np.bool_] | None = None) -> NDArray[np.uint8]:
    """The reference's tissue classes (:data:`CLASSES`) on a grid (``affine``: voxel -> RAS
    mm, ``shape``).

    Inside the skin (or ``body``, a mask on the grid, when given): the structures (bones
    last: they win where meshes overlap), ``skin`` the outer ``skin_mm`` (at least the
    outermost voxels), ``fat`` between the skin and the skin eroded by ``fatmap`` (its
    thickness at the closest skin point's (u,v)) or, without one, the space no structure
    fills within ``fat_mm`` of the skin; ``lung`` where the reference has lungs or, when it
    has none (BodyParts3D), the space no structure fills inside the rib cage above the
    diaphragm; ``soft`` the rest.
    """
    from .mesh_ops import voxelize

    affine = np.asarray(affine, float)
    shape = tuple(int(n) for n in shape[:3])
    spacing = np.linalg.norm(affine[:3, :3], axis=0)
    if body is None:
        body = voxelize(reference.skin, affine, shape, centres=True)
    else:
        body = np.asarray(body, bool)
        if body.shape != shape:
            raise ValueError(f"the body mask {body.shape} is not on the grid {shape}")
    out = np.zeros(shape, np.uint8)
    out[body] = CLASS_ID["soft"]
    filled = np.zeros(shape, bool)
    masks = {}
    corners = apply_affine(affine, np.array(np.meshgrid(*[(0, n - 1) for n in shape],
                                                       indexing="ij")).reshape(3, -1).T)
    box = corners.min(0) - spacing.max(), corners.max(0) + spacing.max()
    for s in sorted(reference.structures, key=lambda s: s.tissue_class == "bone"):
        lo, hi = s.mesh.bounds_ras_mm
        if np.any(lo > box[1]) or np.any(hi < box[0]):     # off the grid
            continue
        inside = voxelize(s.mesh, affine, shape, centres=True) & body
        if not inside.any():
            continue
        cls = structure_class(s)
        out[inside] = CLASS_ID[cls]
        filled |= inside
        masks[s.name] = inside
    if not any(structure_class(s) == "lung" for s in reference.structures):
        lungs = _lungs(reference, masks, affine, shape) & body & ~filled
        out[lungs] = CLASS_ID["lung"]
        filled |= lungs
    depth = ndimage.distance_transform_edt(body, sampling=spacing)
    if fatmap is not None:
        from scipy.spatial import cKDTree

        inner = np.flatnonzero(body & (depth <= skin_mm + 100.0))
        pts = apply_affine(affine, np.column_stack(np.unravel_index(inner, shape)))
        skin = reference.skin
        _, j = cKDTree(skin.points_ras_mm).query(pts, workers=-1)
        tau = fatmap.sample(np.asarray(skin.point_data["uv"], float)[j])
        fat = np.zeros(shape, bool)
        fat.flat[inner[depth.flat[inner] <= skin_mm + tau]] = True
        out[fat & ~(filled & (out == CLASS_ID["bone"]))] = CLASS_ID["fat"]
    else:
        out[body & ~filled & (depth <= fat_mm)] = CLASS_ID["fat"]
    # the skin: its outer skin_mm, at least the outermost voxels (a coarse grid's)
    out[body & (depth <= max(skin_mm, float(spacing.min())))] = CLASS_ID["skin"]
    return out


def _lungs(reference, masks: dict, affine, shape) -> NDArray[np.bool_]:
    """The space inside the rib cage (its convex hull slice by slice) above the diaphragm."""
    from skimage.morphology import convex_hull_image

    cage = np.zeros(shape, bool)
    for s in reference.structures:
        name = s.name.lower()
        if s.name in masks and ("rib" in name or "sternum" in name or "thoracic" in name
                                or "costal" in name):
            cage |= masks[s.name]
    dia = next((masks[n] for n in masks if "diaphragm" in n.lower()), None)
    if not cage.any() or dia is None:
        return np.zeros(shape, bool)
    axis = int(np.argmax(np.abs(np.asarray(affine)[2, :3])))  # the superior voxel axis
    up = np.asarray(affine)[2, axis] > 0
    cage = np.moveaxis(cage, axis, -1)
    dia = np.moveaxis(dia, axis, -1)
    k = np.arange(cage.shape[-1])
    # the dome's height over each column (the nearest column's where the dome is absent)
    has = dia.any(-1)
    top = np.where(has, (np.where(dia, k, -1).max(-1) if up else
                         np.where(dia, k, cage.shape[-1]).min(-1)), 0)
    if not has.any():
        return np.zeros(shape, bool)
    idx = ndimage.distance_transform_edt(~has, return_distances=False, return_indices=True)
    top = top[tuple(idx)]
    above = (k[None, None, :] > top[..., None]) if up else (k[None, None, :] < top[..., None])
    lungs = np.zeros(cage.shape, bool)
    for z in np.flatnonzero(cage.any((0, 1))):
        sl = cage[..., z]
        if sl.sum() >= 8:
            lungs[..., z] = convex_hull_image(sl)
    lungs &= above
    return np.moveaxis(lungs, -1, axis)


def render_reference(reference: ReferenceAnatomy, grid, contrast: str, fatmap=None, *,
                     classes: NDArray | None = None, skin_mm: float = 2.0) -> Volume:
    """The reference drawn as an image of ``contrast`` on ``grid`` (a Volume, or ``(affine,
    shape)``): each class (:func:`reference_classes`) at its nominal intensity
    (:data:`INTENSITY_MODELS`), blurred over half a voxel. ``classes`` reuses a drawing."""
    affine, shape = (grid.affine, grid.shape[:3]) if isinstance(grid, Volume) else grid
    if contrast not in INTENSITY_MODELS:
        raise ValueError(f"contrast must be one of {tuple(INTENSITY_MODELS)}, got {contrast!r}")
    if classes is None:
        classes = reference_classes(reference, affine, shape, fatmap=fatmap, skin_mm=skin_mm)
    model = INTENSITY_MODELS[contrast]
    lut = np.array([model[c] for c in CLASSES], np.float32)
    return Volume(ndimage.gaussian_filter(lut[classes], 0.5), np.asarray(affine, float))


# =============================================================================================
# placement
# =============================================================================================
@dataclass(frozen=True)
class PlaceParams:
    """Parameters of :func:`place_reference` (the ``place`` section of a config).

    Parameters
    ----------
    method : {"auto", "image", "skin"}
        ``auto``: placed from the image when the scan's body covers less than ``partial`` of
        the reference's height (a whole body is placed by the skin's moments); ``image``:
        always; ``skin``: never (the registration's own start, ``register.init``).
    step_mm : float
        Grid of the reference's drawing and of the scan's sampling.
    scales : tuple of float
        Axial scales tried (reference -> subject); the in-plane scale is the ratio of the
        bodies' depths (anterior-posterior extent, which a field of view cuts last).
    height_step_mm : float
        Heights tried in the coarse pass.
    similarity : {"nmi", "correlation_ratio"}
        Of the scan's intensities and the reference's classes, over the scan's inner body
        (inside the subcutaneous fat and the superficial muscles, where the organs and bones
        tell the height). Measured on the CT torso and the ten CHAOS scans: "nmi" placed 11
        of 11 within 35 mm along the axis, "correlation_ratio" 9 of 11.
    skin_weight : float
        Weight of the outline's disagreement (share of the scan's body the reference calls
        air, per 0.1) in the score. Measured: 0.02 put 4 of the 10 CHAOS scans 100 mm or more
        too low (a trunk band's outline prefers the lower abdomen); hence 0.
    ambiguous : float
        A confidence below this is said to be ambiguous.
    ambiguous_spread_mm : float
        So is a placement whose heights that score as well as the best, within the score's
        sampling noise, spread over more than this along the body (subject mm). Measured
        (``benchmarks/bench_placement.py``): of the 40 phantom bands, 2 of the 8 placed more
        than 10 mm off are so named (the obese pelvis on Dixon, 104 and 39 mm off), 3 of the 32
        within; of the CT torso and the ten CHAOS scans, 3 of the 7 off (CHAOS 05, 08, 15) and 1
        of the 4 within; with the confidence alone, none.
    partial : float
        ``auto`` places from the image a scan whose body spans less than this share of the
        reference's height.
    samples : int
        Scan voxels scored per candidate (a fixed random subset of the inner body).
    refine : {"auto", "affine", "none"}
        ``affine``: the best placement refined by an affine image registration of the
        reference drawn in the scan's contrast (:func:`render_reference`'s intensity model)
        onto the scan, by Mattes mutual information over the scan's body (SimpleITK); kept
        only when it moves the band less than ``refine_limit_mm`` and scales it by less than
        25 %. ``none``: the search's similarity. ``auto``: ``affine`` for CT, whose
        intensities (HU) the model knows, ``none`` for MR. Measured through the whole chain
        (``benchmarks/bench_real.py``): on the CT torso the mean Dice rose from 0.39 to 0.42;
        on the ten CHAOS scans it fell (case_10 0.52 to 0.30; 4 better, 5 worse).
    refine_limit_mm : float
        The most the refinement may move the band's centre.
    """

    method: str = "auto"
    step_mm: float = 5.0
    scales: tuple[float, ...] = (0.85, 0.92, 1.0, 1.08, 1.16)
    height_step_mm: float = 10.0
    similarity: str = "nmi"
    skin_weight: float = 0.0
    ambiguous: float = 0.25
    ambiguous_spread_mm: float = 30.0
    partial: float = 0.85
    samples: int = 30_000
    refine: str = "auto"
    refine_limit_mm: float = 60.0

    def __post_init__(self):
        if self.method not in ("auto", "image", "skin"):
            raise ValueError(f"method must be auto, image or skin, got {self.method!r}")
        if self.refine not in ("auto", "affine", "none"):
            raise ValueError(f"refine must be auto, affine or none, got {self.refine!r}")
        if self.similarity not in ("nmi", "correlation_ratio"):
            raise ValueError(f"similarity must be nmi or correlation_ratio, got "
                             f"{self.similarity!r}")
        for name in ("step_mm", "height_step_mm", "samples", "refine_limit_mm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)!r}")
        if not self.scales or any(not s > 0 for s in self.scales):
            raise ValueError(f"scales must be positive, got {self.scales}")
        if not self.skin_weight >= 0:
            raise ValueError(f"skin_weight must be >= 0, got {self.skin_weight!r}")
        if not self.ambiguous_spread_mm >= 0:
            raise ValueError(f"ambiguous_spread_mm must be >= 0 (inf: never), got "
                             f"{self.ambiguous_spread_mm!r}")


@dataclass(frozen=True)
class Placement:
    """Where the reference lies on the scan.

    Attributes
    ----------
    transform : (4, 4) array
        Reference RAS mm -> scan RAS mm.
    height_mm : float
        The reference height (superior axis, mm) at the scan's band centre.
    score, runner_up_score : float
    runner_up_height_mm : float
    confidence : float
        (best - runner-up) over the spread of the best scores per height.
    ambiguous : bool
        The confidence under ``PlaceParams.ambiguous`` or the spread over
        ``ambiguous_spread_mm``.
    candidates : (N, 3) array
        Coarse heights, best scale's score at each, and that scale: for a figure.
    refined : str
        ``affine`` when the image registration refined the search's placement, else
        ``none`` (not asked for), or why it was not kept.
    search_transform : (4, 4) array
        The search's similarity (before the refinement).
    seconds : float
    reference : ReferenceAnatomy
        The reference placed (in memory only, for the figure).
    spread_mm : float
        How far apart along the body the coarse heights lie that score within the score's
        sampling noise of the best (:func:`_axis_spread`).
    """

    transform: NDArray[np.float64]
    height_mm: float
    score: float
    runner_up_height_mm: float
    runner_up_score: float
    confidence: float
    ambiguous: bool
    contrast: str
    candidates: NDArray[np.float64] = field(repr=False, default_factory=lambda: np.zeros((0, 3)))
    refined: str = "none"
    search_transform: NDArray[np.float64] | None = field(repr=False, default=None)
    seconds: float = 0.0
    reference: ReferenceAnatomy | None = field(repr=False, default=None, compare=False)
    spread_mm: float = 0.0

    def to_dict(self) -> dict:
        return {"transform": np.asarray(self.transform).tolist(), "height_mm": self.height_mm,
                "score": self.score, "runner_up_height_mm": self.runner_up_height_mm,
                "runner_up_score": self.runner_up_score, "confidence": self.confidence,
                "ambiguous": self.ambiguous, "spread_mm": round(self.spread_mm, 1),
                "contrast": self.contrast,
                "refined": self.refined,
                "search_transform": None if self.search_transform is None else
                np.asarray(self.search_transform).tolist(),
                "seconds": round(self.seconds, 3)}


class _Drawing:
    """The reference's classes on an axis-aligned RAS grid, kept per reference and step."""

    _cache: dict = {}

    def __init__(self, reference: ReferenceAnatomy, step: float):
        lo, hi = reference.skin.bounds_ras_mm
        lo, hi = lo - 2 * step, hi + 2 * step
        shape = tuple(int(n) for n in np.ceil((hi - lo) / step) + 1)
        self.affine = np.diag([step, step, step, 1.0])
        self.affine[:3, 3] = lo
        self.inverse = np.linalg.inv(self.affine)
        # the drawing of a whole reference takes up to 30 s (BodyParts3D), the same in every
        # process: kept on disk by what it is drawn from (the anatomy's geometry, the grid)
        key = f"drawing {reference.digest} {step!r} {shape}"
        stored = load_arrays("reference_drawing", key)
        if stored is None or "classes" not in stored:
            self.classes = reference_classes(reference, self.affine, shape)
            store_arrays("reference_drawing", key, {"classes": self.classes})
        else:
            self.classes = stored["classes"]
        self.shape = shape
        self._rendered: dict = {}              # contrast -> the drawing as a SimpleITK image
        body = self.classes > 0
        k = np.arange(shape[2])
        self.heights = lo[2] + step * k
        # the body's in-plane centre and extent per height
        ii, jj = np.meshgrid(lo[0] + step * np.arange(shape[0]),
                             lo[1] + step * np.arange(shape[1]), indexing="ij")
        # the trunk (or both legs) alone, not the arms: the pieces of each cross-section at
        # least 0.4 of the largest (a thigh is as large as the other, an arm or a hand a
        # sixth of the trunk or less)
        trunk = np.zeros_like(body)
        self.pieces = np.zeros(shape[2], np.int64)          # the thick pieces per height
        for z in np.flatnonzero(body.any((0, 1))):
            self.pieces[z] = _thick_pieces(body[..., z])
            pieces, count = ndimage.label(body[..., z])
            if count > 1:
                sizes = np.bincount(pieces.ravel())[1:]
                trunk[..., z] = np.isin(pieces, 1 + np.flatnonzero(sizes >= 0.4 * sizes.max()))
            else:
                trunk[..., z] = body[..., z]
        n = trunk.sum((0, 1)).astype(float)
        with np.errstate(invalid="ignore", divide="ignore"):
            self.cx = (trunk * ii[..., None]).sum((0, 1)) / n
            self.cy = (trunk * jj[..., None]).sum((0, 1)) / n
        # the trunk's depth (anterior-posterior extent): a field of view cuts the sides first;
        # and the depth of what lies inside its subcutaneous fat
        y = lo[1] + step * np.arange(shape[1])
        self.depth = _depth_per_height(trunk, y, step)
        self.lean_depth = _depth_per_height(
            trunk & (self.classes != CLASS_ID["skin"]) & (self.classes != CLASS_ID["fat"]), y,
            step)

    def rendered(self, contrast: str):
        """The drawing in ``contrast`` (its intensity model), as a SimpleITK image."""
        cache = self._rendered
        if contrast not in cache:
            from .itk import volume_to_sitk

            lut = np.array([INTENSITY_MODELS[contrast][c] for c in CLASSES], np.float32)
            image = Volume(ndimage.gaussian_filter(lut[self.classes], 1.0), self.affine)
            cache[contrast] = volume_to_sitk(image, "the reference's drawing")
        return cache[contrast]

    @classmethod
    def of(cls, reference, step):
        key = (id(reference), reference.name, float(step))
        hit = cls._cache.get(key)
        if hit is None or hit[0] is not reference:
            cls._cache.clear()
            hit = cls._cache[key] = (reference, cls(reference, step))
        return hit[1]

    def sample(self, points: NDArray) -> NDArray[np.int64]:
        ijk = np.rint(apply_affine(self.inverse, points)).astype(np.int64)
        ok = np.all((ijk >= 0) & (ijk < self.shape), axis=1)
        out = np.zeros(len(points), np.int64)
        out[ok] = self.classes[ijk[ok, 0], ijk[ok, 1], ijk[ok, 2]]
        return out


def _depth_per_height(mask: NDArray[np.bool_], y: NDArray, step: float) -> NDArray[np.float64]:
    """Per height (the last axis) of ``mask``, its extent along the second axis (whose
    coordinates are ``y``, ``step`` mm apart; a voxel's size added); NaN where it holds
    nothing."""
    rows = mask.any(0)                            # (y, z): the rows it holds
    has = rows.any(0)
    first = np.argmax(rows, 0)
    last = mask.shape[1] - 1 - np.argmax(rows[::-1], 0)
    return np.where(has, y[last] - y[first] + step, np.nan)


def _thick_pieces(section: NDArray[np.bool_], sampling=None) -> int:
    """How many thick pieces a cross-section of the body has: the pieces of its core (where
    it is at least 0.6 as deep, from its outline, as at its deepest) that are at least 0.4
    of the largest. 1 for the trunk (an arm is too thin to have a core), 2 for the legs,
    touching or not (the core of two thighs that touch parts where they meet)."""
    if not section.any():
        return 0
    depth = ndimage.distance_transform_edt(np.pad(section, 1), sampling=sampling)[1:-1, 1:-1]
    pieces, count = ndimage.label(depth >= 0.6 * depth.max())
    if count < 2:
        return int(count)
    sizes = np.bincount(pieces.ravel())[1:]
    return int(np.sum(sizes >= 0.4 * sizes.max()))


#: How far the share of a candidate band's heights that hold two thick pieces (the legs) may
#: differ from the scan's own. The thigh bands' whole body scores best where the thighs
#: touch, at their top: looked for wherever more than half the band was legs, 8 of the 10
#: phantom thigh bands of ``bench_placement.py --bands 40`` were matched 17-147 mm too near
#: the reference's hips; with 0.1, 6 of them, 35-63 mm; with 0.03, 8 of them, 21-49 mm.
_LEGS_SHARE_TOLERANCE = 0.1


def _legs_share(body: NDArray[np.bool_], affine: NDArray) -> float:
    """The share of the axial cross-sections of ``body`` (along the voxel axis nearest the
    superior one) that have two thick pieces (the legs)."""
    m = np.asarray(affine, float)[:3, :3]
    spacing = np.linalg.norm(m, axis=0)
    axis = int(np.argmax(np.abs(m[2]) / spacing))
    sections = np.moveaxis(np.asarray(body, bool), axis, -1)
    sampling = np.delete(spacing, axis)
    counts = [_thick_pieces(sections[..., k], sampling) for k in range(sections.shape[-1])
              if sections[..., k].sum() >= 20]
    return float(np.mean(np.asarray(counts) >= 2)) if counts else 0.0


def _legs(body: NDArray[np.bool_], affine: NDArray) -> bool:
    """Whether most axial cross-sections of ``body`` have two thick pieces: a band of the
    legs alone."""
    return _legs_share(body, affine) > 0.5


def _intensity_bins(values: NDArray, n: int = 24) -> NDArray:
    """The inner edges of ``n`` bins of equal counts of ``values``."""
    return np.quantile(values, np.linspace(0, 1, n + 1)[1:-1])


def _nmi(a_bins: NDArray, b: NDArray, na: int, nb: int) -> float:
    """Normalised mutual information (H(A) + H(B)) / H(A, B) of two label arrays."""
    joint = np.bincount(a_bins * nb + b, minlength=na * nb).astype(float)
    joint /= joint.sum()
    pa = joint.reshape(na, nb).sum(1)
    pb = joint.reshape(na, nb).sum(0)

    def h(p):
        p = p[p > 0]
        return -float(np.sum(p * np.log(p)))

    return (h(pa) + h(pb)) / max(h(joint), 1e-12)


def _correlation_ratio(a_bins: NDArray, b: NDArray, nb: int) -> float:
    """How much of the variance of ``a_bins`` (intensity ranks) the classes ``b`` explain."""
    a = a_bins.astype(float)
    n = np.bincount(b, minlength=nb).astype(float)
    s1 = np.bincount(b, a, minlength=nb)
    s2 = np.bincount(b, a * a, minlength=nb)
    within = float(np.sum(s2 - np.divide(s1 ** 2, n, out=np.zeros(nb), where=n > 0)))
    total = float(np.sum(a * a) - a.sum() ** 2 / len(a))
    return 1.0 - within / max(total, 1e-12)


def _similarity(scale_xy: float, scale_z: float, angle: float, centre_ref, centre_subj):
    """Reference -> subject: scale (in-plane, axial) and rotate about the superior axis around
    ``centre_ref``, then put it on ``centre_subj``."""
    c, s = np.cos(angle), np.sin(angle)
    lin = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ np.diag(
        [scale_xy, scale_xy, scale_z])
    m = np.eye(4)
    m[:3, :3] = lin
    m[:3, 3] = np.asarray(centre_subj, float) - lin @ np.asarray(centre_ref, float)
    return m


def placement_scan(image, contrast: str) -> tuple[Volume, str]:
    """The image a scan is placed on, and its contrast: a Dixon pair's (``{"fat": Volume,
    "water": Volume}``) fat image, ``"fat"``; any other scan itself.

    Measured on the twelve Dixon bands of ``benchmarks/bench_placement.py`` (4 x 4 x 4-7 mm
    voxels, segmented as Dixon), within 10 mm along the body: the fat image 7 (median error
    1.3 mm), the fat fraction 7 (2.3 mm), the water image 6 (12.6 mm). Each fails the thigh
    bands; the water image alone placed the obese pelvis of 62 mm within 25 mm (the fat image
    104 mm off).
    """
    if isinstance(image, Mapping):
        return image["fat"], "fat"
    return image, contrast


def place_reference(reference: ReferenceAnatomy, scan: Volume, contrast: str, *,
                    body: NDArray[np.bool_] | None = None,
                    inner: NDArray[np.bool_] | None = None,
                    lean: NDArray[np.bool_] | None = None, params: PlaceParams | None = None
                    ) -> Placement:
    """Place ``reference`` on ``scan`` (a band of the body) from the scan's content.

    Parameters
    ----------
    reference : ReferenceAnatomy
    scan : Volume
        The scan (for Dixon: its fat image with ``contrast="fat"``, as :func:`mri_anatomy.run`
        places it, :func:`placement_scan`; or the fat fraction).
    contrast : str
        For the record (the score does not assume an intensity model).
    body : bool array on the scan's grid, optional
        The body (the segmentation's); else a threshold of the scan.
    inner : bool array on the scan's grid, optional
        Where the score looks: the segmentation's inner body (inside the subcutaneous fat
        and the superficial muscles); else the body.
    lean : bool array on the scan's grid, optional
        The body inside its subcutaneous fat (the segmentation's inner body and muscle): on
        a band of the legs alone, the scales are its depth's ratio to the reference's.
    params : PlaceParams
    """
    params = params or PlaceParams()
    t0 = time.perf_counter()
    step = params.step_mm
    drawing = _Drawing.of(reference, step)
    data = np.asarray(scan.data, np.float32)
    if data.ndim > 3:
        data = data[..., 0]
    if body is None:
        body = data > np.percentile(data, 60)
    # the scan on a coarse sampling: voxels every ~step mm
    spacing = np.asarray(scan.spacing, float)
    stride = np.maximum(1, np.round(step / spacing)).astype(int)
    smooth = ndimage.uniform_filter(data, size=tuple(stride)) if stride.max() > 1 else data
    sl = tuple(slice(s // 2, None, s) for s in stride)
    ijk = np.column_stack([g.ravel() for g in np.meshgrid(
        *[np.arange(n)[s] for n, s in zip(data.shape, sl)], indexing="ij")])
    values = smooth[sl].ravel()
    pts = apply_affine(scan.affine, ijk)
    # the samples: the inner body (the outline of a band is nearly a tube anywhere, and the
    # subcutaneous fat and the superficial muscles are much the same at every height)
    legs_share = _legs_share(body, scan.affine)
    legs = legs_share > 0.5
    near = (body if inner is None or legs else inner & body)[sl].ravel()
    keep = np.flatnonzero(near)
    rng = np.random.default_rng(0)
    if len(keep) > params.samples:
        keep = np.sort(rng.choice(keep, params.samples, replace=False))
    if not len(keep):
        raise ValueError("no body to place the reference on (the body mask is empty)")
    pts, values = pts[keep], values[keep]
    # the intensities in 24 bins of equal counts (ranks: no intensity model assumed)
    na, nb = 24, len(CLASSES)
    a_bins = np.searchsorted(_intensity_bins(values, na), values)

    # the subject's band: its centre and extent along the superior axis, its outline per height
    allb = apply_affine(scan.affine, np.argwhere(body[sl]) * stride + stride // 2)
    z_lo, z_hi = float(allb[:, 2].min()), float(allb[:, 2].max())
    band = z_hi - z_lo
    centre_subj = np.array([allb[:, 0].mean(), allb[:, 1].mean(), 0.5 * (z_lo + z_hi)])
    depth_subj = _mean_depth(body, scan)
    heights = drawing.heights
    valid = np.isfinite(drawing.cx)

    # a band of the thighs alone: their content changes little along them, so neither their
    # outline's depth (the subcutaneous fat's, as much as the thigh's) nor the content tells
    # the scale; both scales are the ratio of what lies inside the fat, the reference's and
    # the scan's (the presets' bodies keep their proportions)
    by_lean = lean is not None and legs and bool((np.asarray(lean, bool) & body).any())
    if by_lean:
        depth_lean = _mean_depth(np.asarray(lean, bool) & body, scan)
    scales = (1.0,) if by_lean else params.scales

    def ref_band(h, sz):
        if by_lean:                  # the band's heights in the reference at its own scale
            lean_band = ref_band_of(h, 1.0, drawing.lean_depth, depth_lean)
            return None if lean_band is None else \
                ref_band_of(h, lean_band[1], drawing.lean_depth, depth_lean)
        return ref_band_of(h, sz, drawing.depth, depth_subj)

    def ref_band_of(h, sz, depths, depth):
        half = 0.5 * band / sz
        sel = valid & (heights >= h - half) & (heights <= h + half) & np.isfinite(depths)
        if sel.sum() < 2:
            return None
        c = np.array([np.mean(drawing.cx[sel]), np.mean(drawing.cy[sel]), h])
        return c, depth / max(float(np.mean(depths[sel])), 1.0)

    def score(h, sz, angle=0.0, shift=(0.0, 0.0), sxy_factor=1.0, part=slice(None)):
        rb = ref_band(h, sz)
        if rb is None:
            return -np.inf, None
        c, sxy = rb
        if by_lean:
            sz = sxy * sxy_factor
        m = _similarity(sxy * sxy_factor, sz, angle, c,
                        centre_subj + np.array([shift[0], shift[1], 0.0]))
        cls = drawing.sample(apply_affine(np.linalg.inv(m), pts[part]))
        value = _nmi(a_bins[part], cls, na, nb) if params.similarity == "nmi" else \
            _correlation_ratio(a_bins[part], cls, nb)
        if params.skin_weight:
            # the outline: scan body voxels the reference calls air
            value -= params.skin_weight * 10.0 * np.mean(cls == 0)
        return value, m

    lo_h = heights[valid].min() + 0.3 * band
    hi_h = heights[valid].max() - 0.3 * band
    coarse_h = np.arange(lo_h, hi_h + 1e-6, params.height_step_mm)
    if legs:
        # the share of the heights each candidate's band covers that hold two thick pieces,
        # as near the scan's own share as the tolerance allows (a band that is all thigh is
        # not looked for where its top would reach the hips)
        covers = valid & (np.abs(heights[None, :] - coarse_h[:, None]) <= 0.5 * band)
        share = (covers & (drawing.pieces >= 2)).sum(1) / np.maximum(covers.sum(1), 1)
        ok = np.abs(share - legs_share) <= _LEGS_SHARE_TOLERANCE
        if not np.any(ok):
            ok = share > 0.5
        if np.any(ok):
            coarse_h = coarse_h[ok]
    table = np.full((len(coarse_h), len(scales)), -np.inf)
    for i, h in enumerate(coarse_h):
        for j, sz in enumerate(scales):
            table[i, j] = score(h, sz)[0]
    per_h = table.max(1)
    order = np.argsort(per_h)[::-1]
    best_i = int(order[0])
    far = np.abs(coarse_h - coarse_h[best_i]) > 40.0
    runner_i = int(order[np.flatnonzero(far[order])[0]]) if far.any() else best_i
    # fine: around the best and the runner-up
    best = (-np.inf, None, None)
    for i0 in dict.fromkeys([best_i, runner_i]):
        j0 = int(np.argmax(table[i0]))
        cand = _refine(score, coarse_h[i0], scales[j0], params.height_step_mm)
        if cand[0] > best[0]:
            best = cand
    # the runner-up: the best coarse height more than 40 mm from the placement's
    far = np.isfinite(per_h) & (np.abs(coarse_h - best[2]) > 40.0)
    runner_i = int(np.flatnonzero(far)[np.argmax(per_h[far])]) if far.any() else best_i
    finite = per_h[np.isfinite(per_h)]
    spread = float(np.std(finite)) if finite.size > 1 else 1.0
    conf = float((best[0] - per_h[runner_i]) / max(spread, 1e-9)) if far.any() else \
        float("inf")
    if by_lean:                       # each height's axial scale: its lean depth's ratio
        axial = [np.nan if (b := ref_band(h, 1.0)) is None else b[1] for h in coarse_h]
    else:
        axial = np.asarray(scales)[np.argmax(table, 1)]
    candidates = np.column_stack([coarse_h, per_h, axial])
    spread_mm = _axis_spread(score, coarse_h, per_h, table, scales, len(pts))
    if by_lean:                       # the heights' spread in the scan: its axial scale's
        spread_mm *= float(np.linalg.norm(best[1][:3, 2]))
    transform, refined = best[1], "none"
    if params.refine == "affine" or (params.refine == "auto" and contrast == "ct"):
        transform, refined = _refine_affine(drawing, scan, data, body, best[1], contrast,
                                            params.refine_limit_mm)
    ambiguous = conf < params.ambiguous or spread_mm > params.ambiguous_spread_mm
    return Placement(transform, float(best[2]), float(best[0]), float(coarse_h[runner_i]),
                     float(per_h[runner_i]), conf, bool(ambiguous), contrast,
                     candidates, refined, best[1], time.perf_counter() - t0, reference,
                     spread_mm)


def _axis_spread(score, heights, per_h, table, scales, n: int, parts: int = 4) -> float:
    """How far apart along the body (subject mm) the coarse heights lie that score within
    the score's own sampling noise of the best: the best coarse candidate scored on ``parts``
    disjoint subsets of the ``n`` samples gives that noise (the subsets' spread over the
    square root of ``parts``: the whole set's), and the heights within two of it of the best
    are as likely. A band whose content changes little along the body (a thigh between the
    hip and the knee) scores much the same over centimetres, and its confidence (the margin
    over the runner-up, in units of the scores' spread over every height) does not say so."""
    i, j = np.unravel_index(int(np.argmax(table)), table.shape)
    values = [score(heights[i], scales[j], part=slice(q, None, parts))[0] for q in range(parts)]
    noise = float(np.std(values, ddof=1)) / np.sqrt(parts)
    near = np.isfinite(per_h) & (per_h >= per_h[i] - 2.0 * noise)
    return float((heights[near].max() - heights[near].min()) * scales[j])


def _refine_affine(drawing: _Drawing, scan: Volume, data: NDArray, body: NDArray[np.bool_],
                   m: NDArray, contrast: str, limit_mm: float) -> tuple[NDArray, str]:
    """The placement ``m`` refined by an affine registration (Mattes mutual information,
    SimpleITK) of the reference drawn in ``contrast`` onto the scan over its body; ``m`` kept
    (with the reason) when the contrast has no intensity model or the result moves the band's
    centre more than ``limit_mm`` or scales it by more than 25 %."""
    if contrast not in INTENSITY_MODELS:
        return m, f"none (no intensity model for {contrast!r})"
    from .affines import LPS_TO_RAS
    from .itk import execute_registration, sitk_module, volume_to_sitk

    sitk = sitk_module()
    fixed = volume_to_sitk(Volume(data, scan.affine), "the scan")
    mask = volume_to_sitk(Volume(body.astype(np.uint8), scan.affine), "the scan's body")
    centre = apply_affine(scan.affine, np.array([ndimage.center_of_mass(body)]))[0]
    # ITK's transform maps the fixed image's points (the scan, LPS) to the moving one's
    flip = LPS_TO_RAS
    t = flip @ np.linalg.inv(m) @ flip
    c = flip[:3, :3] @ centre
    tx = sitk.AffineTransform(3)
    tx.SetCenter(c.tolist())
    tx.SetMatrix(t[:3, :3].ravel().tolist())
    tx.SetTranslation((t[:3, 3] + t[:3, :3] @ c - c).tolist())
    reg = sitk.ImageRegistrationMethod()
    reg.SetMetricAsMattesMutualInformation(32)
    reg.SetMetricSamplingStrategy(reg.RANDOM)
    reg.SetMetricSamplingPercentage(0.1, seed=1)
    reg.SetMetricFixedMask(mask)
    reg.SetInterpolator(sitk.sitkLinear)
    reg.SetOptimizerAsRegularStepGradientDescent(learningRate=4.0, minStep=0.05,
                                                 numberOfIterations=100,
                                                 relaxationFactor=0.6,
                                                 gradientMagnitudeTolerance=1e-6)
    reg.SetOptimizerScalesFromPhysicalShift()
    reg.SetShrinkFactorsPerLevel([4, 2])
    reg.SetSmoothingSigmasPerLevel([2, 1])
    reg.SmoothingSigmasAreSpecifiedInPhysicalUnitsOff()
    reg.SetInitialTransform(tx, inPlace=True)
    try:
        execute_registration(reg, sitk.Cast(fixed, sitk.sitkFloat32),
                             drawing.rendered(contrast))
    except RuntimeError as err:                 # e.g. too few samples inside the mask
        return m, f"none (the registration failed: {str(err).strip().splitlines()[-1]})"
    a = np.asarray(tx.GetMatrix(), float).reshape(3, 3)
    cc = np.asarray(tx.GetCenter(), float)
    t = np.eye(4)
    t[:3, :3] = a
    t[:3, 3] = np.asarray(tx.GetTranslation(), float) + cc - a @ cc
    refined = np.linalg.inv(flip @ t @ flip)
    # where the band's centre moves in the scan (the reference point at it, before and after)
    moved = np.linalg.norm(apply_affine(refined @ np.linalg.inv(m), centre[None])[0] - centre)
    ratio = np.abs(np.linalg.det(refined[:3, :3]) / np.linalg.det(m[:3, :3])) ** (1 / 3)
    if not np.all(np.isfinite(refined)) or moved > limit_mm or not 0.8 < ratio < 1.25:
        return m, f"none (the registration moved the band {moved:.0f} mm, scaled it {ratio:.2f})"
    return refined, "affine"


def _refine(score, h0, s0, step, *, rounds: int = 60):
    """Coordinate search around a coarse candidate: height (within one coarse ``step``),
    axial scale, in-plane scale (within 10 % of the bodies' depth ratio), in-plane shift,
    rotation about the axis (within 6 degrees), each tried both ways and the first gain taken;
    all steps halved when none gains, until the height's step is under 0.5 mm (or after
    ``rounds`` moves). Stopped after four moves, as it was, it left a phantom pelvis band
    10-25 mm off, and the smallest change to the reference's drawing turned it; run to
    convergence it lands within 7 mm. With the in-plane scale and the rotation free to 25 %
    and 12 degrees, converged, case_10 of CHAOS went 80 mm off at both limits."""
    x = {"h": h0, "sz": s0, "f": 1.0, "dx": 0.0, "dy": 0.0, "a": 0.0}
    steps = {"h": step / 2, "sz": 0.04, "f": 0.04, "dx": 8.0, "dy": 8.0, "a": np.radians(4)}
    limits = {"h": (h0 - step, h0 + step), "sz": (0.7, 1.4), "f": (0.9, 1.1),
              "a": (-np.radians(6), np.radians(6))}

    def value(p):
        return score(p["h"], p["sz"], p["a"], (p["dx"], p["dy"]), p["f"])

    cur, m = value(x)
    for _ in range(rounds):
        improved = False
        for key in ("h", "sz", "dx", "dy", "f", "a"):
            for sign in (1.0, -1.0):
                trial = dict(x)
                trial[key] = x[key] + sign * steps[key]
                lo, hi = limits.get(key, (-np.inf, np.inf))
                if not lo <= trial[key] <= hi:
                    continue
                v, mt = value(trial)
                if v > cur:
                    x, cur, m, improved = trial, v, mt, True
                    break
            if improved:
                break
        if not improved:
            if steps["h"] < 0.5:
                break
            steps = {k: v / 2 for k, v in steps.items()}
    return cur, m, x["h"]


def placed_classes(reference: ReferenceAnatomy, scan: Volume, placement: Placement, *,
                   fatmap=None) -> NDArray[np.uint8]:
    """The placed reference's classes on the scan's grid (the reference drawn on the grid that
    the placement's inverse maps the scan's voxels to)."""
    grid = np.linalg.inv(np.asarray(placement.transform, float)) @ np.asarray(scan.affine)
    return reference_classes(reference, grid, scan.shape[:3], fatmap=fatmap)


def _mean_depth(body: NDArray[np.bool_], scan: Volume) -> float:
    """The body's median anterior-posterior extent (mm) over the slices across the superior
    axis that hold it (a voxel's size added: the extent of voxel centres is one short)."""
    a = np.asarray(scan.affine)[:3, :3]
    axis = int(np.argmax(np.abs(a[2]) / np.linalg.norm(a, axis=0)))
    depths = []
    for k in range(body.shape[axis]):
        ij = np.argwhere(np.take(body, k, axis=axis))
        if len(ij) < 20:
            continue
        y = apply_affine(scan.affine, np.insert(ij, axis, k, axis=1))[:, 1]
        depths.append(np.ptp(y))
    voxel = float(np.min(np.linalg.norm(a, axis=0)))
    return float(np.median(depths)) + voxel if depths else 1.0
