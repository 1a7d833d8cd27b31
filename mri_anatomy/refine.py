"""Image-driven refinement of a transferred anatomy: what the transfer put where the skin, the
fat and the bones told it, moved by what the scan shows inside the body.

Two methods (:class:`RefineParams`):

``organs``
    Each organ of the transferred anatomy that the scan covers (at least 200 voxels inside its
    body) is first looked for, when ``search_mm`` > 0 (``auto``: 45 mm for fat-suppressed T2,
    :data:`SEARCH`; none elsewhere), among the translations up to it (:func:`search_organ`:
    every candidate scored, coarse to fine, by the mutual information of the organ's mask and
    its surroundings with the scan), then moved from there by its own registration: its mask
    (blurred over 0.7 voxel) onto the scan, by Mattes mutual information within
    ``margin_mm`` of it (SimpleITK, both images cropped around it). The organ is first
    fitted by a similarity (translation, rotation and one scale, about its centroid); a
    similarity whose scale leaves ``scale_range``, or that is refused, gives way to a
    translation alone. A move longer than ``max_shift_mm`` from the search's place, or one
    that moves the organ into the others (``max_overlap`` more of its voxels inside them than
    before), is refused and the organ stays where the search put it. Then each organ is
    scaled about its centroid and moved up to 10 mm where the search's score prefers it
    (``rescale``; ``auto``: scales 1-1.4 for CT and fat-suppressed T2, :data:`RESCALE`), and on
    CT each muscle too (``rescale_classes``).
    Hollow organs (``hollow``: the stomach, the bowel, the bladder, the oesophagus), whose
    shape is their content's, are left where the transfer put them. The organs move as
    solids; the bones, muscles and skin stay the transfer's.
``bspline``
    The transferred anatomy drawn as an image on the scan's grid (:func:`~.placement.
    reference_classes` inside the scan's own body), each tissue class at the scan's own median
    intensity where the drawing puts it (``intensities="scan"``) or at the contrast's nominal
    one (``"model"``), registered onto the scan by a smooth B-spline deformation (control
    points ``mesh_mm`` apart, Mattes mutual information inside the body); every structure's
    vertices follow it, so the transfer's field followed by this one is the final map. Its
    Jacobian determinant over the body is reported, and a deformation whose minimum falls below
    ``min_jacobian`` is refused. Beyond the scan's grid the displacement fades to zero over
    ``mesh_mm``, so structures outside the field of view are not torn at its edge.

Measured on the transferred anatomies of ``benchmarks/bench_real.py`` (BodyParts3D reference,
default options otherwise; mean Dice of the structures scored):

==================  ========  ==========================================  ===============
                    transfer  ``organs``                                  ``bspline``
==================  ========  ==========================================  ===============
CHAOS, ten scans    0.362     0.398 translations only (10 of 10 better    0.382 (6 of 10
                              or equal; without the overlap check 0.389,  better)
                              the spleen pulled off in 3 of them);
                              0.421 with the similarity (scale 0.9-1.1;
                              0.416 with 0.85-1.15, case_13's liver
                              grown by 13 %)
CT torso, 21        0.487     0.492 translations only (the stomach pulled 0.373 (before
(its own bone held)           off); 0.508 with the similarity and the     the CT's bone)
                              hollow organs left (liver 0.65 -> 0.73,
                              kidneys 0.56/0.43 -> 0.66/0.65)
==================  ========  ==========================================  ===============

The search (``search_mm: 45``), measured with every voxelisation by winding numbers
(:func:`~.mesh_ops.voxelize`, ``by="winding"``; that alone moved the placement of some scans:
CHAOS 0.436 -> 0.407 scored the same way): CHAOS 0.407 -> 0.554 (liver 0.66 -> 0.74, kidneys
0.35/0.47 -> 0.54/0.63, spleen 0.15 -> 0.31; median centroid distances 26/35/17/38 ->
13/10/5/32 mm); CT torso 0.510 -> 0.520 (spleen 0.26 -> 0.61, liver 0.77 -> 0.81, gallbladder
0.20 -> 0). On a phantom CT cohort (``tests/test_batch.py``), whose organs the transfer put
well, it moved some off (mean surface distance 9.2 mm against < 8). Hence ``search_mm: auto``
searches for fat-suppressed T2 only (:data:`SEARCH`). Measured again with the neighbours'
starts (below; 2026-12-21): the CT torso 0.510 without a search, 0.517 / 0.541 / 0.515 with 20
/ 30 / 45 mm (the spleen 0.27 -> 0.60 from 30 mm on; the gallbladder 0.20 -> 0.55 up to 30 mm,
0 at 45; the pancreas 0.05 -> 0); with the lumbar vertebrae and the hips held to their labels,
30 mm gave 0.503 against 0.514 over the twelve other scored structures; on the phantom CT cohort
of ``tests/test_batch.py`` 30 mm moved the kidneys 10-15 mm off (mean Dice 0.464, under its
0.5), on score gains (0.002-0.015) within those of the real CT's organs (0.005-0.037). One real
CT, a result that turns on the reach, and no score margin that tells a true move from a false
one: CT keeps no search.

Each organ's search is its own, and a kidney the transfer left 60 mm off (the placement of
case_01, 02 and 08 lands 44-67 mm low) is out of its reach: the search put it 80-94 mm off.
The organs share most of what moved them (the subject's proportions, the breath), so after
the first registrations each organ also starts from its neighbours' moves (``neighbours``, the
default; the other organs' centroid translations and the partner's mirrored, each refined by
a search around it; :func:`_neighbours_starts`), kept where the search's score prefers it to
its own. On the same transferred anatomies of the ten CHAOS scans: 0.533 -> 0.612 (case_01
0.53 -> 0.67, case_02 0.37 -> 0.70, case_08 0.28 -> 0.61; case_03 0.48 -> 0.46 and case_20
0.56 -> 0.55 the only losses); kidneys 0.44/0.56 -> 0.61/0.64, spleen 0.40 -> 0.45, liver
0.74 either way; median centroid distances 13/10/5/15 mm; a few seconds more per scan (the
organ masks kept as the organs move, each score built once). CT, without a search, is not
concerned.

The transfer leaves the real organs smaller than they are (the CT torso's kidneys at 69-61 %,
its spleen at 55 % of their labels' volume; the CHAOS kidneys and spleens 28-65 % short), and
the registration's similarity does not restore them: its metric, the Mattes mutual information
of the organ's mask with the scan, is as well satisfied by a smaller organ inside the organ's
image (it shrank the CT's kidneys by 4-9 % more). So after the registrations each organ is
rescaled (``rescale``, :func:`_rescale`): the scales from 1 to 1.4, every 0.05, and the
translations up to 10 mm, scored by the search's score (inside and surroundings together: a
mask too small puts organ in its surroundings), twice in turn, a move into the other organs
refused. Measured through the whole chain (``benchmarks/bench_real.py``; 2026-12-22): the CT
torso 0.518 -> 0.540 (spleen 0.35 -> 0.67, scaled by 1.35 and moved 18 mm; kidneys
0.67/0.65 -> 0.73/0.71; pancreas 0.03 -> 0.06; nothing else moved), with its lumbar
vertebrae and hips held to their labels 0.502 -> 0.535 over the twelve other scored
structures; the ten CHAOS scans 0.592 -> 0.623 (8 of 10 better, case_01 and case_08 0.002 and
0.004 worse; mean liver 0.73 -> 0.75, kidneys R/L 0.60/0.62 -> 0.62/0.66, spleen 0.42 ->
0.47; kidneys scaled by 1.10-1.25 on case_03, 15 and 20, case_20's left 0.56 -> 0.75, case_10's
spleen moved 0.27 -> 0.56). Scales under 1 measured worse on CHAOS (0.85-1.4: its spleens and
livers shrunk by 0.85-0.95, case_02 0.713 -> 0.688) and changed nothing on CT. On CT the
muscles the scan covers are rescaled too, after the organs (``rescale_classes``): the CT torso
0.540 -> 0.562 (iliopsoas 0.58/0.51 -> 0.68/0.65, gluteus medius 0.26/0.32 -> 0.38/0.39, gluteus
maximus 0.52/0.52 -> 0.54/0.52, each moved 9-18 mm at scale 1; the erector spinae, less than
half of whose surroundings the scan covers, has no score and stays), with the lumbar
vertebrae and hips held 0.535 -> 0.569 over the twelve other structures; registered by the
organs' Mattes registration instead, they measured worse (0.502 -> 0.483, the left iliopsoas
0.58 -> 0.31).
The CHAOS scans have no muscle labels, so MR rescales the organs only. The refinement of the CT
torso takes 27 s (4.6 s with neither, 10.3 s with the organs alone): the muscles' scores, one
winding-number voxelisation each, 11 s, and their searches 9 s.

hence ``method="auto"``: ``organs`` for fat-suppressed T2 and CT (:data:`AUTO`), ``none`` for
the contrasts where it did not measure better or was not measured on real scans.
"""

from __future__ import annotations

import time
from collections.abc import Collection
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from ._parallel import thread_imap, thread_map
from .anatomy import ReferenceAnatomy, Structure
from .field import trilinear
from .placement import _intensity_bins, _nmi
from .surface import Surface
from .volume import Volume

__all__ = ["AUTO", "RESCALE", "RESCALE_CLASSES", "SEARCH", "RefineParams", "Refinement",
           "refine_anatomy", "search_organ"]

#: ``method: auto`` per contrast: where a refinement measured better through the whole chain
AUTO = {"t2fs": "organs", "ct": "organs"}

#: ``search_mm: auto`` per contrast (``organs``): where the search measured better through the
#: whole chain (the module's notes); elsewhere no search
SEARCH = {"t2fs": 45.0}

#: ``rescale: auto`` per contrast (``organs``): the scales tried after the registrations,
#: where that measured better through the whole chain (the module's notes); elsewhere none
RESCALE = {"ct": (1.0, 1.4), "t2fs": (1.0, 1.4)}

#: ``rescale_classes: auto`` per contrast: the tissue classes rescaled, where the muscles'
#: rescale measured better on a real scan's labels (elsewhere the organs only)
RESCALE_CLASSES = {"ct": ("organ", "muscle")}

#: organs whose shape is their content's: ``organs`` leaves them where the transfer put them
HOLLOW = ("organ_stomach", "organ_small_intestine", "organ_large_intestine", "organ_bladder",
          "organ_esophagus")


@dataclass(frozen=True)
class RefineParams:
    """Parameters of :func:`refine_anatomy` (the ``refine`` section of a config).

    Parameters
    ----------
    method : {"auto", "none", "organs", "bspline"}
        ``organs``: each organ translated onto the scan by its own registration;
        ``bspline``: the whole anatomy deformed by one B-spline registration; ``none``: the
        transfer's anatomy as it is; ``auto``: per contrast, as measured (:data:`AUTO`).
    margin_mm : float
        ``organs``: how far around the organ its registration looks.
    search_mm : float or "auto"
        ``organs``: each organ is first looked for among the translations up to this far
        (:func:`search_organ`): where its mask, and the scan within ``margin_mm`` around it,
        read most alike (normalised mutual information of the two regions and the scan's
        intensities); its registration starts there. 0: no search. ``auto`` (the default):
        per contrast, as measured (:data:`SEARCH`: 45 mm for fat-suppressed T2, better on
        the ten CHAOS scans; none for CT, where it measured worse on a phantom cohort and
        little better on the CT torso).
    neighbours : bool
        ``organs``, with a search: after every organ's search and registration, each also
        tries the moves its neighbours took (the other organs' centroid translations, and
        the mirror image of its partner's), refined by a search around it (up to 7 mm a
        side), and is registered again from the one the search's score prefers to its own
        (two rounds).
    max_shift_mm : float
        ``organs``: a registration that moves the organ further than this from where it
        starts (the search's place) is refused.
    max_overlap : float
        ``organs``: a translation that puts this much more of the organ's voxels inside the
        other organs (where they were) is refused.
    scale_range : (float, float)
        ``organs``: the similarity's scale accepted; beyond it the organ is translated only
        (``(1, 1)``: translations only).
    rescale : (float, float), "auto" or None
        ``organs``: after the registrations, each organ is scaled about its centroid by the
        one of the scales from the first to the second, every 0.05, and translated up to
        10 mm, that the search's score (:func:`search_organ`'s: the mutual information of
        the organ's inside and its surroundings with the scan) prefers to where it is, the
        scale and the translation in turn, twice; a move into the other organs is refused
        as a registration's is. The registration's own scale (``scale_range``) comes from a
        metric that a smaller organ inside its image satisfies as well as a larger one (it
        shrank the CT torso's kidneys, left at 61-69 % of their labels' volume by the
        transfer, by 4-9 % more). ``auto`` (the default): per contrast, as measured
        (:data:`RESCALE`: 1-1.4 for CT and fat-suppressed T2; scales under 1 measured worse
        on the CHAOS scans); ``None`` or ``"none"``: none.
    rescale_classes : tuple of {"organ", "muscle"}, or "auto"
        ``organs``, with ``rescale``: the tissue classes rescaled; the muscles (those the
        scan covers, not held) after the organs, each refused where it would move into the
        others as the organs are. ``auto`` (the default): per contrast (:data:`RESCALE_CLASSES`:
        the muscles too for CT, measured better on the CT torso's labels; elsewhere, where
        no real scan's muscle labels measured it, the organs only).
    hollow : tuple of str
        ``organs``: organs not registered (their shape is their content's).
    mesh_mm : float
        ``bspline``: spacing of the control points (measured on the CHAOS scans: 100 mm gave
        0.33 on six scans where 150 mm gave 0.36; finer meshes fold).
    iterations : int
        Gradient descent iterations per resolution level (two levels: a quarter and half the
        scan's resolution).
    max_step_mm : float
        The most a control point moves in one iteration.
    samples : float
        Share of the body's voxels the metric samples (at random, fixed seed).
    intensities : {"scan", "model"}
        Each class drawn at the scan's median intensity where the drawing puts it, or at the
        contrast's nominal one (measured on six CHAOS scans: 0.36 and 0.33).
    min_jacobian : float
        A deformation whose Jacobian determinant falls below this anywhere in the body is
        refused.
    """

    method: str = "auto"
    margin_mm: float = 15.0
    search_mm: float | str = "auto"
    neighbours: bool = True
    max_shift_mm: float = 30.0
    max_overlap: float = 0.1
    scale_range: tuple[float, float] = (0.9, 1.1)
    rescale: tuple[float, float] | str | None = "auto"
    rescale_classes: tuple[str, ...] | str = "auto"
    hollow: tuple[str, ...] = HOLLOW
    mesh_mm: float = 150.0
    iterations: int = 40
    max_step_mm: float = 2.0
    samples: float = 0.2
    intensities: str = "scan"
    min_jacobian: float = 0.2

    def __post_init__(self):
        if self.method not in ("auto", "none", "organs", "bspline"):
            raise ValueError(f"method must be auto, none, organs or bspline, got "
                             f"{self.method!r}")
        if self.intensities not in ("scan", "model"):
            raise ValueError(f"intensities must be scan or model, got {self.intensities!r}")
        for name in ("mesh_mm", "iterations", "max_step_mm", "margin_mm", "max_shift_mm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)!r}")
        if self.search_mm != "auto" and not (isinstance(self.search_mm, (int, float))
                                             and self.search_mm >= 0):
            raise ValueError(f"search_mm must be auto or a distance >= 0 (0: no search), got "
                             f"{self.search_mm!r}")
        if not 0 < self.samples <= 1:
            raise ValueError(f"samples must be a share in (0, 1], got {self.samples!r}")
        if not 0 <= self.max_overlap <= 1:
            raise ValueError(f"max_overlap must be a share in [0, 1], got {self.max_overlap!r}")
        lo, hi = self.scale_range
        if not 0 < lo <= 1 <= hi:
            raise ValueError(f"scale_range must hold 1 between two positive bounds, got "
                             f"{self.scale_range!r}")
        object.__setattr__(self, "scale_range", (float(lo), float(hi)))
        if self.rescale in ("none", None):
            object.__setattr__(self, "rescale", None)
        elif self.rescale != "auto":
            try:
                lo, hi = (float(v) for v in self.rescale)
            except (TypeError, ValueError):
                lo = hi = float("nan")
            if not 0 < lo <= 1 <= hi:
                raise ValueError(f"rescale must be auto, none or two scales about 1 (e.g. "
                                 f"[0.85, 1.4]), got {self.rescale!r}")
            object.__setattr__(self, "rescale", (lo, hi))
        if self.rescale_classes != "auto":
            classes = (self.rescale_classes,) if isinstance(self.rescale_classes, str) \
                else tuple(self.rescale_classes)
            if not classes or not set(classes) <= {"organ", "muscle"}:
                raise ValueError(f"rescale_classes must be auto or some of organ, muscle, got "
                                 f"{self.rescale_classes!r}")
            object.__setattr__(self, "rescale_classes", classes)
        object.__setattr__(self, "hollow", tuple(self.hollow))
        if not 0 < self.min_jacobian < 1:
            raise ValueError(f"min_jacobian must be in (0, 1), got {self.min_jacobian!r}")


@dataclass(frozen=True)
class Refinement:
    """What :func:`refine_anatomy` did.

    Attributes
    ----------
    applied : bool
        Whether the anatomy was moved.
    reason : str
        ``"applied"``, or why not.
    displacement : Volume or None
        The refinement's displacement (RAS mm, shape (I, J, K, 3)) on the scan's grid: a point
        ``p`` of the transferred anatomy goes to ``p + d(p)``.
    jacobian_min, jacobian_max : float
        Of the deformation over the scan's body.
    metric_before, metric_after : float
        Mattes mutual information (ITK's sign: lower is better) before and after.
    intensities : dict
        The intensity each drawn class was given.
    translations, transforms : dict
        ``organs``: each organ registered -> its centroid's move (mm) and its map (4 x 4,
        RAS mm; a point ``p`` goes to ``A p``), ``None`` where refused.
    refused : dict
        ``organs``: why an organ's fits were refused (an organ that stayed where its search
        put it, or one translated after its similarity was refused).
    searched : dict
        ``organs``: each organ searched for -> the translation (mm) where its registration
        started.
    search_mm : float
        ``organs``: how far the search looked (``search_mm: auto`` resolved; 0: no search).
    taken_from : dict
        ``organs``: each organ whose registration started from a neighbour's move
        (``neighbours``) -> that neighbour.
    seconds : float
    """

    applied: bool
    reason: str
    displacement: Volume | None = field(default=None, repr=False)
    jacobian_min: float = float("nan")
    jacobian_max: float = float("nan")
    metric_before: float = float("nan")
    metric_after: float = float("nan")
    intensities: dict = field(default_factory=dict)
    seconds: float = 0.0
    fade_mm: float = 150.0
    translations: dict = field(default_factory=dict)
    transforms: dict = field(default_factory=dict)
    refused: dict = field(default_factory=dict)
    searched: dict = field(default_factory=dict)
    search_mm: float = 0.0
    taken_from: dict = field(default_factory=dict)
    rescaled: dict = field(default_factory=dict)

    def at(self, points_ras_mm) -> NDArray[np.float64]:
        """The displacement at points (N, 3): trilinear inside the scan's grid, the nearest
        edge value faded to zero over ``fade_mm`` beyond it."""
        pts = np.asarray(points_ras_mm, float).reshape(-1, 3)
        if self.displacement is None or not self.applied:
            return np.zeros_like(pts)
        d = self.displacement
        ijk = (pts - d.affine[:3, 3]) @ np.linalg.inv(d.affine[:3, :3]).T
        out = trilinear(d.data, ijk)
        n = np.asarray(d.shape[:3]) - 1
        beyond = (np.clip(ijk, 0, n) - ijk) * np.asarray(d.spacing)[:3]
        fade = np.clip(1.0 - np.linalg.norm(beyond, axis=1) / self.fade_mm, 0.0, 1.0)
        return out * (fade * fade * (3 - 2 * fade))[:, None]     # smooth step to zero

    def warp(self, points_ras_mm) -> NDArray[np.float64]:
        """Points of the transferred anatomy moved by the refinement."""
        pts = np.asarray(points_ras_mm, float).reshape(-1, 3)
        return pts + self.at(pts)

    def to_dict(self) -> dict:
        return {"applied": self.applied, "reason": self.reason,
                "jacobian_min": self.jacobian_min, "jacobian_max": self.jacobian_max,
                "metric_before": self.metric_before, "metric_after": self.metric_after,
                "intensities": {k: float(v) for k, v in self.intensities.items()},
                "translations_mm": {k: (np.round(v, 2).tolist() if v is not None else None)
                                    for k, v in self.translations.items()},
                "scales": {k: (round(float(np.cbrt(abs(np.linalg.det(v[:3, :3])))), 4)
                               if v is not None else None)
                           for k, v in self.transforms.items()},
                "refused": dict(self.refused),
                "searched_mm": {k: np.round(v, 2).tolist() for k, v in self.searched.items()},
                "search_mm": float(self.search_mm),
                "taken_from": dict(self.taken_from),
                "rescaled": dict(self.rescaled),
                "seconds": round(self.seconds, 3)}


def refine_anatomy(anatomy: ReferenceAnatomy, scan: Volume, body: NDArray[np.bool_],
                   contrast: str, params: RefineParams | None = None, *,
                   held: Collection[str] = ()) -> tuple[ReferenceAnatomy, Refinement]:
    """``anatomy`` (transferred into ``scan``) refined by the scan's image inside ``body``
    (a mask on the scan's grid), by ``params.method``. The structures named in ``held``
    (constrained to the subject's own labels, :mod:`.constraints`) stay where they are.

    Returns the anatomy (the same object when nothing was applied) and the record.
    """
    from .itk import execute_registration, sitk_module, volume_to_sitk
    from .placement import CLASSES, reference_classes

    params = params or RefineParams()
    t0 = time.perf_counter()
    method = params.method
    if method == "auto":
        method = AUTO.get(contrast, "none")
    if method == "none":
        return anatomy, Refinement(False, "none (not asked for)" if params.method == "none"
                                   else f"none (auto: not measured better for {contrast})")
    body = np.asarray(body, bool)
    data = np.asarray(scan.data, np.float32)
    if data.ndim > 3:
        data = data[..., 0]
    if body.shape != data.shape or body.sum() < 1000:
        return anatomy, Refinement(False, "none (the scan's body is too small to register on)",
                                   seconds=time.perf_counter() - t0)
    if method == "organs":
        if params.search_mm == "auto":
            params = replace(params, search_mm=SEARCH.get(contrast, 0.0))
        if params.rescale == "auto":
            params = replace(params, rescale=RESCALE.get(contrast))
        if params.rescale_classes == "auto":
            params = replace(params, rescale_classes=RESCALE_CLASSES.get(contrast, ("organ",)))
        return _refine_organs(anatomy, scan, body, data, params, t0, set(held))
    classes = reference_classes(anatomy, scan.affine, data.shape, body=body)
    lut = _intensities(classes, data, contrast, params.intensities)
    drawn = ndimage.gaussian_filter(lut[classes], 0.7)
    sitk = sitk_module()
    fixed = sitk.Cast(volume_to_sitk(Volume(drawn, scan.affine), "the anatomy's drawing"),
                      sitk.sitkFloat32)
    moving = sitk.Cast(volume_to_sitk(Volume(data, scan.affine), "the scan"), sitk.sitkFloat32)
    inner = ndimage.binary_erosion(body, iterations=1)
    mask = volume_to_sitk(Volume(inner.astype(np.uint8), scan.affine), "the scan's body")
    extent = np.asarray(fixed.GetSize()) * np.asarray(fixed.GetSpacing())
    mesh = [max(1, int(round(e / params.mesh_mm))) for e in extent]
    tx = sitk.BSplineTransformInitializer(fixed, mesh, 3)
    reg = sitk.ImageRegistrationMethod()
    reg.SetMetricAsMattesMutualInformation(32)
    reg.SetMetricSamplingStrategy(reg.RANDOM)
    reg.SetMetricSamplingPercentage(params.samples, seed=1)
    reg.SetMetricFixedMask(mask)
    reg.SetInterpolator(sitk.sitkLinear)
    reg.SetOptimizerAsGradientDescent(learningRate=1.0, numberOfIterations=params.iterations,
                                      estimateLearningRate=reg.EachIteration,
                                      maximumStepSizeInPhysicalUnits=params.max_step_mm)
    reg.SetOptimizerScalesFromPhysicalShift()
    reg.SetShrinkFactorsPerLevel([4, 2])
    reg.SetSmoothingSigmasPerLevel([2, 1])
    reg.SetInitialTransform(tx, inPlace=True)
    names = dict(zip(CLASSES, lut.tolist()))
    try:
        before = reg.MetricEvaluate(fixed, moving)
        execute_registration(reg, fixed, moving)
    except RuntimeError as err:                 # e.g. too few samples inside the mask
        return anatomy, Refinement(False, f"none (the registration failed: "
                                          f"{str(err).strip().splitlines()[-1]})",
                                   intensities=names, seconds=time.perf_counter() - t0)
    after = reg.GetMetricValue()
    field_img = sitk.TransformToDisplacementField(
        tx, sitk.sitkVectorFloat64, fixed.GetSize(), fixed.GetOrigin(), fixed.GetSpacing(),
        fixed.GetDirection())
    jac = np.transpose(sitk.GetArrayFromImage(
        sitk.DisplacementFieldJacobianDeterminant(field_img)), (2, 1, 0))[body]
    # ITK's vectors are LPS on an array (k, j, i, 3): to RAS on (i, j, k, 3)
    disp = np.transpose(sitk.GetArrayFromImage(field_img), (2, 1, 0, 3)) * np.array(
        [-1.0, -1.0, 1.0])
    displacement = Volume(disp.astype(np.float32), scan.affine)
    jmin, jmax = float(jac.min()), float(jac.max())
    common = dict(displacement=displacement, jacobian_min=jmin, jacobian_max=jmax,
                  metric_before=float(before), metric_after=float(after), intensities=names,
                  fade_mm=params.mesh_mm)
    if not np.isfinite(disp).all() or jmin < params.min_jacobian:
        return anatomy, Refinement(False, f"none (the deformation's Jacobian falls to "
                                          f"{jmin:.2f} in the body, below {params.min_jacobian})",
                                   seconds=time.perf_counter() - t0, **common)
    record = Refinement(True, "applied", seconds=0.0, **common)
    moved = tuple(s if s.name in held else Structure(
        s.name, s.tissue_class, s.mesh.with_points(record.warp(s.mesh.points_ras_mm)),
        side=s.side, mirror=s.mirror, axial=s.axial, label=s.label)
        for s in anatomy.structures)
    surfaces = {k: v.with_points(record.warp(v.points_ras_mm))
                for k, v in anatomy.surfaces.items()}
    refined = _rebuilt(anatomy, moved, surfaces, "bspline")
    return refined, replace(record, seconds=time.perf_counter() - t0)


def _intensities(classes: NDArray, data: NDArray, contrast: str, how: str) -> NDArray:
    """The intensity of each class: the scan's median where the drawing puts it (classes
    with fewer than 50 voxels, or every class with ``how="model"``, from the contrast's
    nominal intensities, mapped onto the scan's range by a line fitted to the classes
    measured)."""
    from .placement import CLASSES, INTENSITY_MODELS

    model = np.array([INTENSITY_MODELS.get(contrast, INTENSITY_MODELS["t1"])[c]
                      for c in CLASSES], np.float32)
    counts = np.bincount(classes.ravel(), minlength=len(CLASSES))
    measured = np.full(len(CLASSES), np.nan, np.float32)
    inside = classes > 0
    order = np.argsort(classes[inside], kind="stable")
    values = data[inside][order]
    starts = np.concatenate([[0], np.cumsum(counts[1:])])
    for c in range(1, len(CLASSES)):
        if counts[c] >= 50:
            measured[c] = np.median(values[starts[c - 1]:starts[c]])
    ok = np.isfinite(measured)
    if ok.sum() >= 2 and np.ptp(model[ok]) > 0:
        a, b = np.polyfit(model[ok], measured[ok], 1)
    else:
        a, b = 1.0, 0.0
    mapped = (a * model + b).astype(np.float32)
    mapped[0] = float(np.percentile(data[~inside], 50)) if (~inside).any() else mapped[0]
    return mapped if how == "model" else np.where(ok, measured, mapped).astype(np.float32)


def _refine_organs(anatomy, scan, body, data, params, t0, held=frozenset()):
    """Each organ looked for by :func:`search_organ` (``search_mm``), then moved by its own
    registration (:func:`_register_organs`); then, with ``params.neighbours``, each tries
    the moves its neighbours took (:func:`_neighbours_starts`) and is registered again from
    the one its search's score prefers. A refused organ stays where its search put it."""
    from .mesh_ops import voxelize

    affine = np.asarray(scan.affine, float)
    # each organ's voxels where it is now (name -> mask), kept up to date as organs move
    organs = [s for s in anatomy.structures if s.tissue_class == "organ"]
    masks = dict(zip([s.name for s in organs], thread_map(
        lambda s: voxelize(s.mesh, affine, body.shape, centres=True) & body, organs)))
    wanted = [s.name for s in anatomy.structures if s.name in masks and s.name not in held
              and s.name not in params.hollow and masks[s.name].sum() >= 200]
    searched, taken_from, scores, edges = {}, {}, {}, None
    if params.search_mm > 0:
        edges = _intensity_bins(data[body])
        for name in wanted:
            scores[name] = _organ_score(anatomy.structure(name).mesh, scan, body, data, edges,
                                        params.margin_mm)
            searched[name] = _search(scores[name], params.search_mm)
    moves, why = _register_organs(anatomy, wanted, searched, masks, scan, body, data, params)
    sources = set(wanted)                   # whose moves the others have not tried yet
    for _ in range(2 if scores and params.neighbours and len(wanted) > 1 else 0):
        better = _neighbours_starts(anatomy, moves, sources, scores)
        if not better:
            break
        sources = set(better)
        for name, (start, other) in better.items():
            searched[name], taken_from[name] = start, other
        again, why_again = _register_organs(anatomy, list(better), searched, masks, scan,
                                            body, data, params)
        moves.update(again)
        for name in better:
            why.pop(name, None)
        why.update(why_again)
    rescaled, surfaces = {}, {}
    if params.rescale is not None:
        if edges is None:
            edges = _intensity_bins(data[body])
        rescaled = _rescale_organs(anatomy, wanted, moves, masks, scan, body, data, edges,
                                   params, why, surfaces)
        if "muscle" in params.rescale_classes:
            # then the muscles the scan covers; the organs stay where their rescale left them
            box = _world_box(scan)
            muscles = [s for s in anatomy.structures if s.tissue_class == "muscle"
                       and s.name not in held and _meets(s.mesh.bounds_ras_mm, box)]
            masks.update(zip([m.name for m in muscles], thread_map(
                lambda m: voxelize(m.mesh, affine, body.shape, centres=True) & body, muscles)))
            names = [m.name for m in muscles if masks[m.name].sum() >= 200]
            moves.update({n: np.eye(4) for n in names})
            rescaled.update(_rescale_organs(anatomy, names, moves, masks, scan, body, data,
                                            edges, params, why, surfaces))
    moves = {n: None if np.allclose(m, np.eye(4)) else m for n, m in moves.items()}
    out = tuple(_moved(s, moves[s.name], surfaces.get(s.name))
                if moves.get(s.name) is not None else s for s in anatomy.structures)
    translations = {n: None if m is None else _centroid_shift(anatomy.structure(n), m)
                    for n, m in moves.items()}
    applied = any(v is not None for v in moves.values())
    refined = _rebuilt(anatomy, out, dict(anatomy.surfaces), "organs") if applied \
        else anatomy
    return refined, Refinement(applied, "applied" if applied else "none (no organ moved)",
                               translations=translations, transforms=moves, refused=why,
                               searched=searched, search_mm=float(params.search_mm),
                               taken_from=taken_from, rescaled=rescaled,
                               seconds=time.perf_counter() - t0)


def _world_box(scan: Volume) -> NDArray[np.float64]:
    """The box (2, 3: lowest and highest corner, RAS mm) of the scan's voxel centres."""
    n = np.asarray(scan.shape[:3]) - 1
    corners = np.array(np.meshgrid(*[(0, k) for k in n], indexing="ij")).reshape(3, -1).T
    world = corners @ np.asarray(scan.affine, float)[:3, :3].T + np.asarray(scan.affine)[:3, 3]
    return np.stack([world.min(0), world.max(0)])


def _meets(a, b) -> bool:
    """Whether two boxes (2, 3 arrays: lowest and highest corner) meet."""
    return bool(np.all(a[0] <= b[1]) and np.all(a[1] >= b[0]))


def _rescale_organs(anatomy, names, moves, masks, scan, body, data, edges, params, why,
                    surfaces=None):
    """Each structure of ``names`` (organs, or muscles), where its registration left it
    (``moves``: name -> 4 x 4 map from ``anatomy``), scaled about its centroid and translated
    where the search's score (:func:`_organ_score`) prefers (:func:`_rescale`: the scales of
    ``params.rescale`` every 0.05, translations up to 10 mm), unless that moves it into the
    others of ``masks`` (the share of its voxels inside them grows by more than
    ``params.max_overlap``; ``why`` records the refusal). ``moves`` and ``masks`` are updated,
    and ``surfaces`` (when given) with each rescaled structure's mesh.

    Returns name -> {"scale", "shift_mm", "score_gain"} of the structures rescaled."""
    from .mesh_ops import voxelize

    lo, hi = params.rescale
    scales = np.round(np.arange(lo, hi + 1e-6, 0.05), 3)
    affine = np.asarray(scan.affine, float)
    taken = np.zeros(body.shape, np.int16)
    for own in masks.values():
        taken += own

    def searched(name):
        at = _moved(anatomy.structure(name), moves[name])
        score = _organ_score(at.mesh, scan, body, data, edges, params.margin_mm)
        scale, t = _rescale(score, scales)
        return at, scale, t, score(t, scale) - score(np.zeros(3))

    # each structure's search reads its own move alone, so they run at once; what each
    # search finds is then taken in order, where it does not move into those already taken
    out = {}
    for name, (at, scale, t, gain) in zip(names, thread_imap(searched, names)):
        if not np.isfinite(gain) or gain <= 0:
            continue
        centre = at.mesh.points_ras_mm.mean(0)
        m = np.eye(4)
        m[:3, :3] *= scale
        m[:3, 3] = (1.0 - scale) * centre + t
        surface = at.mesh.with_points(at.mesh.points_ras_mm * scale + m[:3, 3])
        moved = voxelize(surface, affine, body.shape, centres=True) & body
        own = masks[name]
        others = (taken - own) > 0
        before = float((own & others).sum()) / max(int(own.sum()), 1)
        after = float((moved & others).sum()) / max(int(moved.sum()), 1)
        if after > before + params.max_overlap:
            why[name] = (why.get(name, "") + "; " if name in why else "") + \
                f"rescaled by {scale:.2f}: into another structure ({before:.0%} -> {after:.0%})"
            continue
        moves[name] = m @ moves[name]
        taken += moved.astype(np.int16) - own
        masks[name] = moved
        if surfaces is not None:
            surfaces[name] = surface
        out[name] = {"scale": scale, "shift_mm": np.round(t, 2).tolist(),
                     "score_gain": round(float(gain), 5)}
    return out


def _register_organs(anatomy, names, starts, masks, scan, body, data, params):
    """The organs ``names`` of ``anatomy``, each translated to its start (``starts``: name ->
    translation, mm; none: where it is), registered onto the scan: a similarity, or a
    translation where the similarity's scale leaves ``scale_range`` or it is refused. A
    registration is refused when it moves the organ's centroid further than
    ``max_shift_mm`` from its start, or when it moves the organ into the others (where
    ``masks``, name -> voxels, puts them; an organ without a start is where its mask is):
    the share of its voxels inside another organ grows by more than ``max_overlap``.
    ``masks`` is updated with where each organ ends.

    Returns (name -> its whole map from ``anatomy``: the start's translation, then the
    registration; name -> why a fit was refused).
    """
    from .itk import sitk_module
    from .mesh_ops import voxelize

    sitk = sitk_module()
    spacing = np.asarray(scan.spacing, float)[:3]
    affine = np.asarray(scan.affine, float)
    first = {n: _translation(starts.get(n, np.zeros(3))) for n in names}
    at = {n: _moved(anatomy.structure(n), first[n]) for n in names}
    for name in set(names) & set(starts):
        masks[name] = voxelize(at[name].mesh, affine, body.shape, centres=True) & body
    taken = np.zeros(body.shape, np.int16)              # how many organs hold each voxel
    for own in masks.values():
        taken += own
    lo, hi = params.scale_range
    kinds = ("similarity", "translation") if (lo, hi) != (1.0, 1.0) else ("translation",)
    moves, why = {}, {}
    for name in names:
        s, own = at[name], masks[name]
        moves[name] = first[name]
        if own.sum() < 200:
            continue
        # all of it on a box around the organ, as far as it may look and move
        idx = np.argwhere(own)
        pad = np.ceil((params.margin_mm + params.max_shift_mm) / spacing).astype(int) + 2
        box = tuple(slice(max(a - p, 0), b + 1 + p) for a, b, p in
                    zip(idx.min(0), idx.max(0), pad))
        corner = np.eye(4)
        corner[:3, 3] = [b.start for b in box]
        own, others = own[box], (taken[box] - own[box]) > 0
        reasons = []
        images = _organ_images(sitk, own, body[box], data[box], affine @ corner, spacing,
                               params)
        for kind in kinds:
            move = _organ_transform(sitk, images, kind)
            if move is None or not np.isfinite(move).all():
                reasons.append(f"{kind}: the registration failed")
                continue
            points = s.mesh.points_ras_mm @ move[:3, :3].T + move[:3, 3]
            shift = np.linalg.norm(points.mean(0) - s.mesh.points_ras_mm.mean(0))
            scale = float(np.cbrt(abs(np.linalg.det(move[:3, :3]))))
            if shift > params.max_shift_mm:
                reasons.append(f"{kind}: too far ({shift:.0f} mm)")
                continue
            if not lo - 1e-6 <= scale <= hi + 1e-6:
                reasons.append(f"{kind}: scale {scale:.2f} outside {lo}-{hi}")
                continue
            # the share of the organ inside the others, before and after the move
            moved = voxelize(s.mesh.with_points(points), affine @ corner, own.shape,
                             centres=True)
            before = float((own & others).sum()) / own.sum()
            after = float((moved & others).sum()) / max(int(moved.sum()), 1)
            if after > before + params.max_overlap:
                reasons.append(f"{kind}: into another organ ({before:.0%} -> {after:.0%})")
                continue
            moves[name] = move @ first[name]
            # where it ends (the box holds it: it moved at most max_shift_mm)
            masks[name] = np.zeros(body.shape, bool)
            masks[name][box] = moved & body[box]
            break
        if reasons:
            why[name] = "refused (" + "; ".join(reasons) + ")"
    return moves, why


#: How far apart (their centroids in the reference, mm) two organs may lie to share their
#: moves (:func:`_neighbours_starts`): the two kidneys lie 122 mm apart in BodyParts3D, a
#: kidney and the spleen 61-167, the heart 134-239 from the abdominal organs. On CHAOS
#: case_19 the left kidney took the heart's move, 217 mm from it (the heart's top of the
#: field of view had moved it 44 mm), and landed 47 mm off, Dice 0.
_NEIGHBOURS_MM = 150.0


def _neighbours_starts(anatomy, moves, sources, scores, reach_mm=_NEIGHBOURS_MM):
    """For each organ of ``scores`` (name -> its search's score, :func:`_organ_score`), the
    moves its neighbours of ``sources`` took (``moves``: name -> 4 x 4 map), as starts: each
    neighbour's centroid translation (and its mirror image across the sagittal plane for
    the organ's own partner, as the other kidney), each more than 5 mm from the organ's own
    and from the others, refined by a search around it (every 5 mm, then 2 mm, up to 7 mm a side;
    the best of all the neighbours' moves by their raw score alone lost a kidney that an
    adrenal's move found on case_08 of CHAOS). Where one scores better than the organ's own
    move, it is the organ's new start.

    An organ's own search is local to it; the neighbours share what moved them all (the
    subject's proportions, the breath). Measured on the ten CHAOS scans: a kidney that the
    transfer left 60 mm off, beyond the search's reach, is found again from the other's move.

    A neighbour is an organ whose centroid lies within ``reach_mm`` of the organ's in the
    reference (:data:`_NEIGHBOURS_MM`).

    Returns name -> (the new start, mm; the neighbour whose move it came from).
    """
    shifts = {n: _centroid_shift(anatomy.structure(n), m) for n, m in moves.items()}
    centres = {n: anatomy.structure(n).mesh.points_ras_mm.mean(0) for n in shifts}
    normal = np.asarray(anatomy.sagittal_plane.normal, float)
    better = {}
    for name, score in scores.items():
        own = shifts.get(name, np.zeros(3))
        best = score(own)
        starts = []                                      # (start, neighbour)
        near = [o for o in sorted(sources & set(shifts) - {name}) if name not in centres or
                np.linalg.norm(centres[o] - centres[name]) <= reach_mm]
        for other in near:
            shift = shifts[other]
            mirrored = shift - 2 * (shift @ normal) * normal
            for start in (shift, mirrored) if other == anatomy.structure(name).mirror \
                    else (shift,):
                if all(np.linalg.norm(start - t) > 5.0 for t in [own, *(x[0] for x in starts)]):
                    starts.append((start, other))
        for start, other in starts:
            found = start + _search(score, 14.0, start, ((5.0, 5.0), (2.0, 2.0)))
            value = score(found)
            if value > best + 1e-4:
                best, better[name] = value, (found, other)
    return better


def _centroid_shift(s: Structure, m: NDArray) -> NDArray[np.float64]:
    """How far the map ``m`` moves the centroid of ``s`` (mm)."""
    c = s.mesh.points_ras_mm.mean(0)
    return c @ m[:3, :3].T + m[:3, 3] - c


def search_organ(mesh, scan: Volume, body: NDArray[np.bool_], params: RefineParams | None = None,
                 *, data: NDArray | None = None, edges: NDArray | None = None,
                 samples: int = 10_000) -> NDArray[np.float64]:
    """The translation (RAS mm, at most ``params.search_mm`` long) that puts an organ
    (``mesh``, transferred into ``scan``) where the scan reads most like it: the normalised
    mutual information of two regions, the organ's inside and the ``margin_mm`` around it,
    with the scan's intensities (in 24 bins of equal counts over ``body``; no intensity
    model assumed), on samples of a 2.5 mm lattice. Candidates every 15 mm within the
    reach, then every 5 and 2 mm around the best; a candidate that takes the organ mostly
    out of the scan's body is not scored. A global search, where the registration that
    follows is local: an organ the transfer left 40 mm off (the kidneys of a supine
    breath-hold scan sit higher and further back than the reference's) is found again."""
    params = params or RefineParams()
    data = np.asarray(scan.data, np.float32) if data is None else data
    if data.ndim > 3:
        data = data[..., 0]
    if edges is None:
        edges = _intensity_bins(data[body])
    if params.search_mm == "auto":
        raise ValueError("search_organ needs a distance (search_mm), not auto: auto is chosen "
                         "per contrast by refine_anatomy (SEARCH)")
    score = _organ_score(mesh, scan, body, data, edges, params.margin_mm, samples)
    return _search(score, params.search_mm)


def _organ_score(mesh, scan, body, data, edges, margin, samples=10_000):
    """The search's score of an organ (``mesh``) scaled by ``s`` about the centroid of its
    vertices and translated by ``t`` (mm): a function of ``t`` and ``s`` (default 1),
    ``-inf`` where the organ is mostly out of the scan's body (:func:`search_organ`)."""
    from .mesh_ops import voxelize

    step = 2.5
    pts = mesh.points_ras_mm
    lo = pts.min(0) - margin - 2 * step
    shape = tuple(int(v) for v in np.ceil((pts.max(0) + margin + 2 * step - lo) / step) + 1)
    grid = np.diag([step, step, step, 1.0])
    grid[:3, 3] = lo
    own = voxelize(mesh, grid, shape, centres=True, by="winding")
    near = ndimage.distance_transform_edt(~own, sampling=step) <= margin
    idx = np.argwhere(near)
    if len(idx) > samples:
        idx = idx[np.random.default_rng(0).choice(len(idx), samples, replace=False)]
    points = idx * step + lo
    inside = own[tuple(idx.T)].astype(np.int64)
    enough = inside.sum() >= 20
    to_ijk = np.linalg.inv(np.asarray(scan.affine, float))
    centre = pts.mean(0)
    # the samples as voxel indices, relative to the centroid's: scaled and moved by
    # ``s * rel + at(t)``, one array per axis
    rel = np.ascontiguousarray(((points - centre) @ to_ijk[:3, :3].T).T)
    origin = centre @ to_ijk[:3, :3].T + to_ijk[:3, 3]
    lookup = _Lookup(data, body)
    # a search asks for many a candidate again (the rounds of :func:`_rescale` and the
    # lattices of its levels overlap): each is computed once
    known: dict[tuple[float, ...], float] = {}

    def score(t, s=1.0):
        t = np.asarray(t, float)
        key = (*t.tolist(), float(s))
        if key not in known:
            known[key] = _score(t, s)
        return known[key]

    def _score(t, s):
        if not enough:
            return -np.inf
        ijk = s * rel + (origin + to_ijk[:3, :3] @ t)[:, None]
        ok = lookup.in_body(ijk)
        if ok.sum() < 0.5 * len(inside) or inside[ok].sum() < 0.3 * inside.sum():
            return -np.inf
        values = lookup.linear(ijk)[ok].astype(np.float64)
        # the bin: how many edges lie below (np.searchsorted's, twice as fast on 23 edges)
        bins = np.count_nonzero(values[None, :] > edges[:, None], axis=0)
        return _nmi(bins, inside[ok], len(edges) + 1, 2)

    return score


class _Lookup:
    """A scan's intensities (``data``) and body mask (``body``, on its grid) read at voxel
    indices (3, N arrays, fractional), as the search's score reads them ten thousand points at
    a time: by flat indices into the arrays, a few times faster than fancy indexing and
    :func:`scipy.ndimage.map_coordinates` (whose values, order 1 and mode ``constant``,
    :meth:`linear` gives to the bit)."""

    def __init__(self, data: NDArray, body: NDArray[np.bool_]):
        self.data, self.strides = _flat(data)
        self.body, strides = _flat(body)
        if not np.array_equal(strides, self.strides):          # one index for both
            self.data, self.strides = _flat(np.ascontiguousarray(data))
            self.body = _flat(np.ascontiguousarray(body))[0]
        self.last = [int(n) - 1 for n in data.shape[:3]]
        self.strides = [int(v) for v in self.strides]

    def in_body(self, ijk: NDArray) -> NDArray[np.bool_]:
        """Whether each point's nearest voxel is on the grid and in the body."""
        r = np.rint(ijk).astype(np.int64)
        ok = np.ones(ijk.shape[1], bool)
        flat = np.zeros(ijk.shape[1], np.int64)
        for k, (last, stride) in enumerate(zip(self.last, self.strides)):
            ok &= (r[k] >= 0) & (r[k] <= last)
            flat += np.clip(r[k], 0, last) * stride
        return ok & self.body[flat]

    def linear(self, ijk: NDArray) -> NDArray[np.float32]:
        """Trilinear interpolation of ``data`` at each point, 0 where a point is off the grid
        (between the last voxel's centre and its face, too)."""
        on = np.ones(ijk.shape[1], bool)
        for k, last in enumerate(self.last):
            on &= (ijk[k] >= 0) & (ijk[k] <= last)
        corners, weights = [], []                 # per axis: the two voxels, and their weights
        for k, (last, stride) in enumerate(zip(self.last, self.strides)):
            x = np.where(on, ijk[k], 0.0)
            f = np.floor(x)
            w = x - f
            low = f.astype(np.int64)
            corners.append((low * stride, np.minimum(low + 1, last) * stride))
            weights.append((1 - w, w))
        out = np.zeros(ijk.shape[1])
        for a in (0, 1):
            for b in (0, 1):
                ab = corners[0][a] + corners[1][b]
                wab = weights[0][a] * weights[1][b]
                for c in (0, 1):
                    out += wab * weights[2][c] * self.data[ab + corners[2][c]]
        out[~on] = 0.0
        return out.astype(np.float32)


def _flat(a: NDArray) -> tuple[NDArray, NDArray[np.int64]]:
    """``a`` as one dimension in its memory's order (a view where ``a`` is C or Fortran
    contiguous, as a scan's array is, else a copy), and each axis's stride in elements."""
    if not (a.flags.c_contiguous or a.flags.f_contiguous):
        a = np.ascontiguousarray(a)
    return a.ravel(order="K"), np.asarray(a.strides, np.int64) // a.itemsize


def _search(score, reach: float, start=None,
            levels=((15.0, None), (5.0, 10.0), (2.0, 4.0))) -> NDArray[np.float64]:
    """The translation (within ``reach`` mm of ``start``, relative to it) that ``score``
    prefers: candidates on a lattice ``levels[0]`` (spacing, half-width; ``None``: the
    reach), then on each finer lattice around the best (by default every 15 mm, then every 5
    and 2 mm)."""
    start = np.zeros(3) if start is None else np.asarray(start, float)
    best = np.zeros(3)
    for spacing_mm, half in levels:
        half = reach if half is None else half
        axis = np.arange(0.0, half + 1e-6, spacing_mm)
        axis = np.concatenate([-axis[:0:-1], axis])          # symmetric about the best
        cands = best + np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
        cands = cands[np.linalg.norm(cands, axis=1) <= reach + 1e-6]
        scores = np.array([score(start + t) for t in cands])
        if not np.isfinite(scores).any():
            break
        best = cands[int(np.argmax(scores))]
    return best


def _rescale(score, scales, reach: float = 10.0, rounds: int = 2
             ) -> tuple[float, NDArray[np.float64]]:
    """The scale (one of ``scales``) and the translation (mm) that ``score`` (a function of
    ``t`` and ``s``, :func:`_organ_score`) prefers, from (0, 1): the scale at the current
    translation, then the translation (:func:`_search`, up to ``reach`` around it, every 5
    then 2 mm) at that scale, ``rounds`` times."""
    scale, t = 1.0, np.zeros(3)
    for _ in range(rounds):
        values = [score(t, x) for x in scales]
        if not np.isfinite(values).any():
            break
        scale = float(scales[int(np.argmax(values))])
        t = t + _search(lambda u: score(u, scale), reach, t, ((5.0, 10.0), (2.0, 4.0)))
    return scale, t


def _translation(t) -> NDArray:
    out = np.eye(4)
    out[:3, 3] = t
    return out


def _moved(s: Structure, m: NDArray, made: Surface | None = None) -> Structure:
    """``s`` with its mesh mapped by ``m`` (4 x 4, RAS mm); the mesh is ``made`` (a surface
    already made of ``s``'s mesh) where that has the same vertices: a muscle rescaled from
    where it was has (its scale and translation applied alike), and what was voxelized of it
    is not voxelized again (the CT torso's labels: 3.5 s)."""
    points = s.mesh.points_ras_mm @ m[:3, :3].T + m[:3, 3]
    same = made is not None and np.array_equal(made.points_ras_mm, points)
    return Structure(s.name, s.tissue_class, made if same else s.mesh.with_points(points),
                     side=s.side, mirror=s.mirror, axial=s.axial, label=s.label)


def _organ_images(sitk, own, body, data, affine, spacing, params):
    """What an organ's registration reads: its mask ``own`` blurred (the fixed image), the
    scan around it (``data``, ``own`` and ``body`` on one grid, ``affine``), the region within
    ``margin_mm`` of it (the metric's mask), the share of that region sampled, and the organ's
    centroid (RAS mm)."""
    from .itk import volume_to_sitk

    near = (ndimage.distance_transform_edt(~own, sampling=spacing) <= params.margin_mm) & body
    idx = np.argwhere(near)
    pad = np.ceil(params.max_shift_mm / spacing).astype(int) + 2
    box = [tuple(slice(max(a - p, 0), b + 1 + p) for a, b, p in
                 zip(idx.min(0), idx.max(0), q)) for q in (np.zeros(3, int), pad)]

    def image(values, sl, what):
        shift = np.eye(4)
        shift[:3, 3] = [b.start for b in sl]
        return sitk.Cast(volume_to_sitk(Volume(np.ascontiguousarray(values[sl]),
                                               affine @ shift), what),
                         sitk.sitkFloat32 if values.dtype != bool else sitk.sitkUInt8)

    fixed = image(ndimage.gaussian_filter(own.astype(np.float32), 0.7), box[0], "the organ")
    moving = image(data, box[1], "the scan around the organ")
    mask = image(near, box[0], "the organ's region")
    centre = affine[:3, :3] @ np.argwhere(own).mean(0) + affine[:3, 3]
    return fixed, moving, mask, min(1.0, 20_000 / max(int(near.sum()), 1)), centre


def _organ_transform(sitk, images, kind):
    """The map (4 x 4, RAS mm) that registers an organ's mask onto the scan (``images``, from
    :func:`_organ_images`) by Mattes MI: a ``"translation"`` or a ``"similarity"`` about the
    organ's centroid; ``None`` when the registration fails."""
    from .itk import execute_registration

    fixed, moving, mask, samples, centre = images
    if kind == "translation":
        tx = sitk.TranslationTransform(3)
    else:
        tx = sitk.Similarity3DTransform()
        tx.SetCenter((centre * _LPS).tolist())
    reg = sitk.ImageRegistrationMethod()
    reg.SetMetricAsMattesMutualInformation(32)
    reg.SetMetricFixedMask(mask)
    reg.SetMetricSamplingStrategy(reg.RANDOM)
    reg.SetMetricSamplingPercentage(samples, seed=1)
    reg.SetInterpolator(sitk.sitkLinear)
    reg.SetOptimizerAsRegularStepGradientDescent(2.0, 0.05, 100)
    if kind != "translation":
        reg.SetOptimizerScalesFromPhysicalShift()
    reg.SetShrinkFactorsPerLevel([2, 1])
    reg.SetSmoothingSigmasPerLevel([1, 0])
    reg.SetInitialTransform(tx, inPlace=True)
    try:
        execute_registration(reg, fixed, moving)
    except RuntimeError:
        return None
    # ITK maps the organ's (fixed) points p to the scan's: M (p - c) + c + t, in LPS
    if kind == "translation":
        m, c, t = np.eye(3), np.zeros(3), np.asarray(tx.GetOffset(), float)
    else:
        m = np.asarray(tx.GetMatrix(), float).reshape(3, 3)
        c, t = np.asarray(tx.GetCenter(), float), np.asarray(tx.GetTranslation(), float)
    lps = np.diag(_LPS)
    out = np.eye(4)
    out[:3, :3] = lps @ m @ lps
    out[:3, 3] = lps @ (c + t - m @ c)
    return out


#: RAS <-> LPS (ITK's physical frame)
_LPS = np.array([-1.0, -1.0, 1.0])


def _rebuilt(anatomy: ReferenceAnatomy, structures, surfaces, how: str) -> ReferenceAnatomy:
    """``anatomy`` with its structures and surfaces replaced, the refinement recorded."""
    return ReferenceAnatomy(anatomy.name, anatomy.skin, tuple(structures),
                            anatomy.sagittal_plane, surfaces=surfaces,
                            provenance={**anatomy.provenance, "refined": how},
                            licence=anatomy.licence)
