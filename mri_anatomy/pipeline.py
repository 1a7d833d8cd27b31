"""The chain of stages: the one place where stages meet and where every default that depends on
the scan is decided.

:func:`run` takes a scan (or a skin mesh with its fat map) to a :class:`~.result.PipelineResult`:

1. segmentation (:mod:`.segment`) -> the forest of shortest paths and the thickness under every
   skin voxel (:mod:`.thickness`) -> its summary by body region;
2. with a reference: the subject's skin surface -> for a scan of part of the body, the
   reference placed on it from the scan's content (:mod:`.placement`) -> the reference skin
   registered onto it from there (:mod:`.register`) -> the thickness baked into the
   reference's (u,v) texture (:mod:`.fatmap`);
3. when a transfer is asked for: erosion, harmonic fields, bone fits, warp (:mod:`.transfer`),
   and the transferred structures voxelised on the scan's grid.

:func:`resolve_params` decides the defaults that depend on the scan (the interpolation grid and
the registration's control spacing from its voxel size, the transfer's skin thickness from the
segmentation's, how far a skin voxel looks for a tree) so that a call from Python and a command
give the same result. The commands (:mod:`.cli`, :mod:`.batch`, the demo, the fat editor) parse,
load, call :func:`run` once and save (:func:`mri_anatomy.io.save_result`).
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Mapping

import numpy as np

from .affines import coarse_step_mm
from .anatomy import ReferenceAnatomy
from .constraints import FOUND, constraint_targets, ct_bone_mask
from .errors import InputError
from .fat_editor import EditorParams, edit_fat
from .fatmap import FatMap, bake_fatmap
from .io import total_memory_bytes
from .mesh_ops import mask_surface, skin_surface
from .params import PipelineParams
from .placement import place_reference, placement_scan
from .progress import Stages
from .reference import get_reference
from .refine import refine_anatomy
from .register import CONTROL_SPACING_MM, correspondence, register_skin
from .result import FatEditResult, PipelineResult, SkinVoxels
from .sanity import check_body, check_dixon_order, check_signal, fat_notes
from .segment import segment
from .subvoxel import subvoxel_forest
from .surface import Surface
from .thickness import thickness_forest, thickness_summary
from .tissue_classes import INNER_BODY, MUSCLE
from .transfer import GRID_MM, anatomy_labels, transfer_checks
from .transfer import transfer as transfer_anatomy
from .volume import Volume

__all__ = ["FATMAP_BASE_BYTES", "FATMAP_BYTES_PER_VOXEL", "check_fatmap_memory", "fat_edit",
           "resolve_params", "run"]

#: peak resident memory of the fat map per voxel of the scan, with the registration and the
#: (u,v) bake (``benchmarks/bench_memory.py``: 28 B/voxel on a 512x512x400 whole-body scan, 2.8
#: GB), with a margin; plus what the interpreter and the libraries hold
FATMAP_BYTES_PER_VOXEL = 34
FATMAP_BASE_BYTES = 600 * 2 ** 20

#: a CT of a body holds fat, darker than this (HU); MR magnitudes never are
CT_FAT_HU_MAX = -50.0

#: how far a skin voxel looks for a tree when its own has none, in largest voxel spacings
INHERIT_VOXELS = 2.5


def check_fatmap_memory(shape, source, *, limit_bytes: int | None = None) -> int:
    """Refuse up front a scan whose fat map would not fit in memory (``limit_bytes``; default
    80 % of this machine's, or of a dask worker's limit when run as a task), instead of
    being killed part way. Returns the estimate (bytes); raises InputError naming ``source``."""
    voxels = float(np.prod([int(n) for n in shape[:3]], dtype=np.float64))
    need = int(FATMAP_BASE_BYTES + FATMAP_BYTES_PER_VOXEL * voxels)
    where = "this machine"
    if limit_bytes is None:
        try:
            from distributed import get_worker

            worker_limit = get_worker().memory_manager.memory_limit
        except (ImportError, ValueError, AttributeError):
            worker_limit = None
        if worker_limit:
            limit_bytes, where = int(0.8 * worker_limit), "this dask worker"
        else:
            total = total_memory_bytes()
            limit_bytes = int(0.8 * total) if total else None
    if limit_bytes and need > limit_bytes:
        raise InputError(source, f"a fat map of its {'x'.join(str(int(n)) for n in shape[:3])} "
                                 f"voxels needs about {need / 2 ** 30:.1f} GiB, more than "
                                 f"{where} allows ({limit_bytes / 2 ** 30:.1f} GiB); crop it "
                                 f"or resample it to coarser voxels")
    return need


def resolve_params(params: PipelineParams, *, spacing=None) -> PipelineParams:
    """``params`` with every field left ``None`` decided, for a scan of voxel ``spacing``
    (mm; ``None`` for a target known by its skin mesh alone):

    - ``transfer.grid_mm``: the scan's finest voxel size, no finer than 4 mm (the fields are
      smooth; on a coarse scan a finer grid only costs);
    - ``register.control_spacing_mm``: the same, no finer than 8 mm (a subject sampled at
      11 mm gives nothing for controls 8 mm apart to fit);
    - ``transfer.skin_mm``: the segmentation's ``skin_mm`` (the skin the fat was measured
      under is the skin eroded);
    - ``forest.inherit_mm``: 2.5 times the scan's largest voxel size.
    """
    register, transfer_p, forest = params.register, params.transfer, params.forest
    if register.control_spacing_mm is None:
        register = dataclasses.replace(register, control_spacing_mm=CONTROL_SPACING_MM
                                       if spacing is None else
                                       coarse_step_mm(spacing, finest_mm=CONTROL_SPACING_MM))
    if transfer_p.grid_mm is None:
        transfer_p = dataclasses.replace(transfer_p, grid_mm=GRID_MM if spacing is None else
                                         coarse_step_mm(spacing, finest_mm=GRID_MM))
    if transfer_p.skin_mm is None:
        transfer_p = dataclasses.replace(transfer_p, skin_mm=params.segment.skin_mm)
    if forest.inherit_mm is None and spacing is not None:
        forest = dataclasses.replace(forest, inherit_mm=INHERIT_VOXELS
                                     * float(max(float(s) for s in spacing)))
    return dataclasses.replace(params, register=register, transfer=transfer_p, forest=forest)


def run(target: Volume | Mapping[str, Volume] | Surface, *,
        reference: ReferenceAnatomy | str | os.PathLike | None = None,
        params: PipelineParams | None = None, contrast: str | None = None,
        fatmap: FatMap | None = None, transfer: bool | None = None,
        constraints=None, source: str | os.PathLike = "target",
        progress: Stages | bool | str = "auto") -> PipelineResult:
    """Fat map, and with a reference the registration, the (u,v) fat map and the transfer.

    Parameters
    ----------
    target : Volume, mapping or Surface
        A scan (for Dixon: ``{"fat": Volume, "water": Volume}``), or a skin mesh (RAS mm) of a
        target with no scan, which needs ``fatmap``.
    reference : ReferenceAnatomy or str, optional
        The reference anatomy, or what names one (:func:`~.reference.get_reference`:
        ``"phantom"``, a folder of meshes, a reference config). Without one: the fat map in
        the scan's space only.
    params : PipelineParams
        Every stage's parameters; fields left ``None`` are decided from the scan
        (:func:`resolve_params`), and the result records them decided.
    contrast : str, optional
        Shorthand for ``params.segment.contrast`` (auto, t1, dixon, ct, fat, t2fs); ``auto``
        (the default) recognises it from the image, and a contrast given that the image
        contradicts is noted in ``diagnostics["notes"]``.
    fatmap : FatMap, optional
        The target's fat map on ``reference`` (a skin mesh target's; for a scan, used instead
        of the one measured).
    transfer : bool, optional
        Transfer the reference's structures into the target. Default: when the reference has
        structures (a fat map alone with ``False``).
    constraints : (labels, name map) or mapping of str to ConstraintTarget, optional
        The subject's own labels for some structures, held by the transfer
        (:mod:`.constraints`): a label map (LabelVolume or path) and a name map in the
        format of ``validate --map`` (mapping or path), or the targets
        :func:`~.constraints.constraint_targets` made of them.
    source : str or path
        What the target is called in error messages (its file).
    progress : Stages, bool or "auto"
        Show the stages as they go (one bar; ``"auto"``: in a notebook, or on a terminal's
        stderr), or a :class:`~.progress.Stages` to report to. Each stage's time and peak
        memory are recorded in ``diagnostics["stages"]``.
    """
    stages = progress if isinstance(progress, Stages) else Stages(progress)
    try:
        return _run(target, reference, params, contrast, fatmap, transfer, constraints, source,
                    stages)
    finally:
        stages.close()


def _run(target, reference, params, contrast, fatmap, transfer, constraints, source,
         stages: Stages) -> PipelineResult:
    params = params or PipelineParams()
    if contrast is not None:
        params = params.updated({"segment": {"contrast": contrast}}, source="contrast")
    if isinstance(reference, (str, os.PathLike)):
        # a fat map alone needs the skin; placing a partial scan by its content, the structures
        # too (coarser meshes do for that)
        reference = get_reference(reference, structures=transfer is not False
                                  or params.place.method != "skin",
                                  step_mm=2.0 if transfer is not False else 4.0)
    if reference is None and (transfer or fatmap is not None):
        raise ValueError("a transfer, or a given fat map, needs a reference")
    if transfer is None:
        transfer = reference is not None and bool(reference.structures)
    if transfer and not reference.structures:
        raise InputError(reference.name, "the reference holds no structures to transfer")
    if fatmap is not None and fatmap.reference != reference.name:
        raise InputError(source, f"its fat map was baked on reference {fatmap.reference!r}, "
                                 f"not {reference.name!r}")
    timings: dict[str, float] = {}
    stages.expect((0 if isinstance(target, Surface) else 2) + (2 if reference else 0) +
                  (3 if transfer else 0))
    if isinstance(target, Surface):
        if fatmap is None:
            raise InputError(source, "a skin mesh target needs a fat map (its fat thickness in "
                                     "the reference's (u,v) space)")
        if reference is None:
            raise ValueError("a skin mesh target needs a reference")
        if params.transfer.erosion == "forest":
            raise InputError(source, "transfer: erosion: forest follows a scan's forest of "
                                     "shortest paths; a skin mesh target has none (use normals)")
        resolved = resolve_params(params)
        skin, repairs = skin_surface(target, source)
        parts = {"subject_skin": skin, "fatmap": fatmap}
        diagnostics = {"target_repairs": repairs}
        scan = None
    else:
        scan = target if isinstance(target, Volume) else target["fat"]
        check_fatmap_memory(scan.shape, source)
        signal = check_signal(scan, source)
        if isinstance(target, Mapping):
            check_signal(target["water"], f"{source} (its water image)")
        resolved = resolve_params(params, spacing=scan.spacing)
        resolved, told = _contrast(target, resolved, source)
        flat = min(scan.shape[:3]) < 3 and resolved.forest.thickness_from == "fascia"
        if flat:
            # a scan one or two slices thick has no fascia surface to fit planes to
            resolved = resolved.updated({"forest": {"thickness_from": "euclidean"}},
                                        source="a scan under three slices thick")
        parts, diagnostics = _fatmap(target, resolved, reference, fatmap, timings, source,
                                     stages)
        diagnostics["contrast"] = told
        if flat:
            diagnostics.setdefault("notes", []).append(
                f"the scan is {min(scan.shape[:3])} voxel(s) thick: the fat's thickness is the "
                f"straight distance to the deepest voxel of each tree (forest: thickness_from: "
                f"euclidean), not to a fascia surface")
        diagnostics["checks"] = {**signal, **diagnostics.get("checks", {})}
        if told.get("note"):
            diagnostics.setdefault("notes", []).insert(0, told["note"])
        skin = parts.get("subject_skin")
    if reference is None:
        diagnostics["stages"] = stages.records
        return PipelineResult(resolved, params, scan=scan, timings=timings,
                              diagnostics=diagnostics, **parts)
    registration = parts.get("registration")
    if registration is None:                      # a skin mesh target
        t0 = time.perf_counter()
        with stages.stage("register", "registering the reference skin"):
            registration = parts["registration"] = register_skin(reference, skin,
                                                                 resolved.register)
        timings["register_s"] = round(time.perf_counter() - t0, 3)
    parts["registered_skin"] = registration.deformed
    diagnostics["registration"] = {k: v for k, v in registration.diagnostics.items()
                                   if k != "timings"}
    if constraints is not None and not transfer:
        raise ValueError("constraints are held by the transfer: give transfer=True")
    if transfer:
        targets = _constraints(constraints, reference, scan, resolved, source)
        found = resolved.constrain.found
        if found == "auto":
            found = FOUND.get(resolved.segment.contrast, "none")
        scan_bone = None
        if found == "bone" and scan is not None and parts.get("tissue_labels") is not None:
            data = np.asarray(scan.data)
            scan_bone = (ct_bone_mask(data[..., 0] if data.ndim > 3 else data,
                                      parts["tissue_labels"].data > 0,
                                      hu=resolved.constrain.bone_hu), scan.affine)
        with stages.stage("transfer", "transferring the anatomy (harmonic fields, bones)"):
            moved = transfer_anatomy(reference, registration, parts["fatmap"],
                                     resolved.transfer, forest=parts.get("forest"),
                                     constraints=targets, constraint_params=resolved.constrain,
                                     scan_bone=scan_bone)
        placement = parts.get("placement")
        replaced = None
        if moved.constraints and placement is not None and resolved.constrain.replace:
            # the placement along the body corrected by what the constraints say, and the
            # registration and the transfer made again from there
            shift = _held_shift(moved, placement)
            replaced = {"shift_mm": round(shift, 2), "applied": False}
            if abs(shift) >= resolved.constrain.replace_min_mm:
                axis = np.asarray(placement.transform, float)[:3, 2]
                move = np.eye(4)
                move[:3, 3] = shift * axis / np.linalg.norm(axis)
                parts.update(_register_and_bake(reference, skin, parts["forest"],
                                                parts["skin_voxels"], resolved,
                                                move @ placement.transform, fatmap, timings))
                registration = parts["registration"]
                moved = transfer_anatomy(reference, registration, parts["fatmap"],
                                         resolved.transfer, forest=parts.get("forest"),
                                         constraints=targets,
                                         constraint_params=resolved.constrain,
                                         scan_bone=scan_bone)
                replaced.update(applied=True, shift_after_mm=round(
                    _held_shift(moved, placement), 2))
                diagnostics["registration"] = {
                    k: v for k, v in registration.diagnostics.items() if k != "timings"}
                diagnostics["fatmap"] = parts["fatmap"].stats()
        timings.update({k: round(v, 3) for k, v in moved.timings.items()})
        labels = parts.get("tissue_labels")
        anatomy = moved.anatomy
        if scan is not None and labels is not None and resolved.refine.method != "none":
            with stages.stage("refine", "refining the organs on the image"):
                anatomy, refinement = refine_anatomy(anatomy, scan, labels.data > 0,
                                                     resolved.segment.contrast,
                                                     resolved.refine, held=moved.constraints)
            diagnostics["refinement"] = refinement.to_dict()
            if refinement.applied and refinement.displacement is not None:
                # the transfer's field followed by the refinement's: one map, still invertible
                diagnostics["refinement"]["foldovers_composed"] = \
                    moved.field.then(refinement.at).foldovers()
            timings["refine_s"] = round(refinement.seconds, 3)
            parts["refinement"] = refinement
        t0 = time.perf_counter()
        with stages.stage("labels", "voxelising the structures, checking the transfer"):
            if scan is not None:
                parts["transferred_labels"] = anatomy_labels(anatomy.structures, scan.affine,
                                                             scan.shape[:3])
            diagnostics["transfer"] = transfer_checks(reference, moved, body=labels)
        if "constraints" in diagnostics["transfer"]:
            diagnostics["constraints"] = diagnostics["transfer"].pop("constraints")
            if replaced is not None:
                diagnostics["constraints"]["placement"] = replaced
        timings["labels_s"] = round(time.perf_counter() - t0, 3)
        parts.update(anatomy=anatomy, eroded_skin=moved.eroded_skin,
                     bone_affines=moved.bone_affines, transfer=moved)
    diagnostics["stages"] = stages.records
    return PipelineResult(resolved, params, reference=reference.name, diagnostics=diagnostics,
                          timings=timings, scan=scan, **parts)


def _constraints(constraints, reference: ReferenceAnatomy, scan: Volume | None,
                 params: PipelineParams, source) -> dict | None:
    """The constraint targets of :func:`run`'s ``constraints`` (None for none), their labels
    checked against the scan's field of view."""
    if constraints is None:
        return None
    if isinstance(constraints, Mapping):
        return dict(constraints) or None
    labels, name_map = constraints
    if isinstance(labels, (str, os.PathLike)):
        from .io import load_labels

        labels_source, labels = labels, load_labels(labels)
    else:
        labels_source = "constraint labels"
    if scan is not None:
        from .validate import check_overlap

        check_overlap(labels, scan, labels_source, source)
    return constraint_targets(labels, name_map, reference, params=params.constrain,
                              source=labels_source)


def _check_contrast(image, given: str, seen: str, evidence: dict, source) -> None:
    """Refuse a contrast the image cannot be: CT given for an image with nothing as dark as
    fat in Hounsfield units (MR magnitudes, or a CT stored without its rescale intercept),
    and an MR contrast given for an image a share of which reads as air in HU."""
    if given == "ct":
        scan = image["fat"] if isinstance(image, Mapping) else image
        lowest = float(np.min(np.asarray(scan.data)))
        if lowest > CT_FAT_HU_MAX:
            raise InputError(source, f"--contrast ct was given, but its lowest value is "
                                     f"{lowest:g}: a CT in Hounsfield units reads about -1000 "
                                     f"in air and -100 in fat; is it MRI (leave --contrast "
                                     f"out), or a CT stored without its rescale intercept?")
    elif given in ("t1", "t2fs", "fat", "dixon") and seen == "ct":
        raise InputError(source, f"--contrast {given} was given, but "
                                 f"{100 * evidence['share_below_-500']:.0f}% of it reads below "
                                 f"-500, as air in a CT does (MR magnitudes are not negative); "
                                 f"leave --contrast out or give --contrast ct")


def _contrast(image, params: PipelineParams, source) -> tuple[PipelineParams, dict]:
    """The segmentation's contrast decided (``auto``: recognised from the image; with it the
    deepest subcutaneous fat, when left ``None``), and what
    the image says of it: a note when an explicit contrast is not what the image looks like
    (a CT read as MRI, a fat-suppressed image read as T1)."""
    from .segment import recognise_contrast

    given = params.segment.contrast
    seen, evidence = recognise_contrast(image)
    _check_contrast(image, given, seen, evidence, source)
    told = {"used": seen if given == "auto" else given, "recognised": seen,
            "evidence": evidence, "given": given}
    if given == "auto":
        params = dataclasses.replace(params, segment=dataclasses.replace(params.segment,
                                                                         contrast=seen))
    elif given != seen and not (given == "fat" and seen == "t1") and \
            "reason" not in evidence:
        told["note"] = (f"--contrast {given} was given, but the image looks like {seen} "
                        f"({', '.join(f'{k} {v}' for k, v in evidence.items())}); the fat "
                        f"map may be wrong (leave --contrast out to have it recognised)")
    if params.segment.max_fat_depth_mm is None:         # the contrast's own, recorded
        params = dataclasses.replace(params, segment=dataclasses.replace(
            params.segment, max_fat_depth_mm=params.segment.fat_depth_mm))
    return params, told


def _fatmap(image, params: PipelineParams, reference: ReferenceAnatomy | None,
            given: FatMap | None, timings: dict, source, stages: Stages) -> tuple[dict, dict]:
    """The fat-map stage of a scan: its parts of the result, and diagnostics. A segmentation
    that found no body, or Dixon images given the wrong way round, are refused naming
    ``source``; an implausible fat map is noted."""
    t0 = time.perf_counter()
    with stages.stage("segment", "segmenting skin and fat"):
        labels = segment(image, params=params.segment, source=source)
        checks = check_body(labels.data > 0, labels.affine, source)
        if params.segment.contrast == "dixon":
            checks.update(check_dixon_order(image["fat"], image["water"], labels.data > 0,
                                            source))
    t1 = time.perf_counter()
    with stages.stage("forest", "measuring the fat (forest of shortest paths)"):
        forest = thickness_forest(labels, params=params.forest)
        forest, labels, read = subvoxel_forest(forest, labels, image, params.segment.contrast,
                                               skin_mm=params.segment.skin_mm)
    t2 = time.perf_counter()
    timings.update(segment_s=round(t1 - t0, 3), forest_s=round(t2 - t1, 3))
    summary = thickness_summary(forest, labels)
    voxels = SkinVoxels(forest.skin_ijk(), forest.skin_points_ras(), forest.thickness_mm,
                        forest.rooted, skin_mm=forest.skin_mm)
    parts = {"tissue_labels": labels, "thickness": forest.thickness_volume(),
             "skin_voxels": voxels, "summary": summary, "forest": forest}
    notes = fat_notes(summary)
    diagnostics = {"checks": checks, "thickness": read, **({"notes": notes} if notes else {})}
    if reference is None:
        return parts, diagnostics
    with stages.stage("place", "placing the reference from the image"):
        skin = mask_surface(labels.data > 0, labels.affine)
        placement = _placement(image, labels, skin, reference, params)
    t_place = time.perf_counter()
    timings["place_s"] = round(t_place - t2, 3)
    parts.update(subject_skin=skin, placement=placement)
    with stages.stage("register", "registering the reference skin, baking the fat map"):
        parts.update(_register_and_bake(reference, skin, forest, voxels, params,
                                        None if placement is None else placement.transform,
                                        given, timings))
    diagnostics["fatmap"] = parts["fatmap"].stats()
    if placement is not None:
        diagnostics["placement"] = placement.to_dict()
        if placement.ambiguous:
            diagnostics.setdefault("notes", []).append(
                f"the placement along the body is ambiguous (confidence "
                f"{placement.confidence:.2f}: {placement.height_mm:.0f} mm, runner-up "
                f"{placement.runner_up_height_mm:.0f} mm of the reference's height; heights "
                f"as good over {placement.spread_mm:.0f} mm); check "
                f"placement.png, or give register: init: landmarks")
    return parts, diagnostics


def _register_and_bake(reference: ReferenceAnatomy, skin: Surface, forest, voxels: SkinVoxels,
                       params: PipelineParams, initial, given: FatMap | None,
                       timings: dict) -> dict:
    """The reference skin registered onto the subject's from ``initial`` (a placement, or
    None), and the thickness baked into its (u,v) texture (unless ``given``): the parts of
    the result they make."""
    t0 = time.perf_counter()
    registration = register_skin(reference, skin, params.register, initial=initial)
    t1 = time.perf_counter()
    corr = correspondence(registration, forest.skin_points_ras())
    if given is None:
        atlas = "segment" if "atlas_chart" in reference.skin.point_data else "own"
        given = bake_fatmap(corr.uv, forest.thickness_mm, skin_mm=forest.skin_mm,
                            size=params.fatmap.texture_size,
                            min_weight=params.fatmap.min_weight, reference=reference.name,
                            provenance={"atlas": atlas, "reference": reference.name,
                                        "reference_provenance": dict(reference.provenance)})
    timings.update(register_s=round(timings.get("register_s", 0.0) + t1 - t0, 3),
                   bake_s=round(timings.get("bake_s", 0.0) + time.perf_counter() - t1, 3))
    return {"registration": registration, "fatmap": given,
            "skin_voxels": dataclasses.replace(voxels, uv=corr.uv)}


def _held_shift(moved, placement) -> float:
    """How far (mm) the constrained structures moved along the body from where the transfer
    alone put them: the mean of their shifts along the placement's superior axis, weighted
    by their vertices, over those the scan covers at least half of."""
    axis = np.asarray(placement.transform, float)[:3, 2]
    axis = axis / np.linalg.norm(axis)
    shifts, weights = [], []
    for fit in moved.constraints.values():
        if fit.shift_mm is None or fit.coverage < 0.5:
            continue
        shifts.append(float(np.dot(fit.shift_mm, axis)))
        weights.append(len(fit.points))
    return float(np.average(shifts, weights=weights)) if shifts else 0.0


def _placement(image, labels, skin: Surface, reference: ReferenceAnatomy,
               params: PipelineParams):
    """The reference placed from the scan's content (:func:`.placement.place_reference`)
    when ``place.method`` is ``image``, or ``auto`` with ``register.init: auto`` and a scan
    whose body covers less than ``place.partial`` of the reference's height; else None (and
    None for a reference without bones or organs: its skin alone tells no height)."""
    place = params.place
    if place.method == "skin" or (place.method == "auto" and params.register.init != "auto"):
        return None
    if not any(s.tissue_class in ("bone", "organ") for s in reference.structures):
        return None                 # a skin alone says nothing of the height: the skin search
    if place.method == "auto":
        height = np.ptp(reference.skin.points_ras_mm[:, 2])
        if np.ptp(skin.points_ras_mm[:, 2]) >= place.partial * height:
            return None
    scan, contrast = placement_scan(image, params.segment.contrast)
    return place_reference(reference, scan, contrast, body=labels.data > 0,
                           inner=labels.data == INNER_BODY,
                           lean=np.isin(labels.data, (INNER_BODY, MUSCLE)), params=place)


def fat_edit(target: PipelineResult | Surface, params: EditorParams, *,
             reference: ReferenceAnatomy | str | os.PathLike = "phantom",
             source: str | os.PathLike = "target",
             params_source: str | os.PathLike = "parameters") -> FatEditResult:
    """A fat map from the editor's parameters (paper, section 6) for a transferred target (a
    result, e.g. read from a ``transfer`` folder: its registered skin and bones) or a skin
    mesh: ``reference``'s bones are then registered and transferred into it with no fat (the
    fat is what is being made) and the editor works on those."""
    notes: list[str] = []
    if isinstance(target, Surface):
        if not isinstance(reference, ReferenceAnatomy):
            reference = get_reference(reference, structures=True, tissue_classes=("bone",),
                                      step_mm=4.0)
        target = run(target, reference=reference, fatmap=FatMap.zeros(reference.name),
                     transfer=True, source=source)
        notes += [f"{source}: {n}" for n in target.diagnostics.get("target_repairs", [])]
    if target.registered_skin is None or "uv" not in target.registered_skin.point_data:
        raise InputError(source, "holds no registered reference skin with (u,v) (not a "
                                 "transfer result?)")
    bones = [s for s in target.structures.values() if s.tissue_class == "bone"]
    if not bones:
        raise InputError(source, "no bones to take as the editor's handles")
    edit = edit_fat(target.registered_skin, bones, params, reference=target.reference or "",
                    source=params_source)
    return dataclasses.replace(edit, notes=notes + edit.notes)
