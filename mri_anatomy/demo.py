"""The built-in demo: runs on the phantom, with no data and no network.

A phantom subject is generated and scanned; :func:`mri_anatomy.pipeline.run` measures its fat,
registers the built-in reference (started from landmark pairs: the paper initialises by hand,
and the phantom knows where its vertebrae and hips are), bakes the fat map and transfers the
reference's trunk anatomy; the measured thickness, the fat map and the transferred structures
are then checked against the phantom's truth."""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .io import check_folder, save_labels, save_result, save_volume, whole_folder, write_record
from .metrics import dice
from .params import PipelineParams
from .phantom import PhantomBody, PhantomParams, ScanParams, make_subject
from .pipeline import run
from .progress import Stages
from .provenance import provenance
from .reference import phantom_reference
from .register import RegisterParams
from .segment import SegmentParams
from .validate import compare
from .viz import figure_png, plot_comparison, plot_views, result_figures

__all__ = ["DemoParams", "run_demo"]

LANDMARKS = ("L1", "L5", "T10", "hip_right", "hip_left")
#: the structures the demo transfers (the trunk's bones, organs and large muscles)
STRUCTURES = ("vertebrae_T12", "vertebrae_L1", "vertebrae_L2", "vertebrae_L3", "vertebrae_L4",
              "vertebrae_L5", "sacrum", "hip_left", "hip_right", "liver", "kidney_left",
              "kidney_right", "spleen", "stomach", "iliopsoas_left", "iliopsoas_right",
              "autochthon_left", "autochthon_right")


#: the fewest voxels along an axis on which the demo's chain has a body to work on
MIN_SHAPE = 16


@dataclass(frozen=True)
class DemoParams:
    """What the demo scans: a phantom preset on a grid over the trunk."""

    preset: str = "android"
    contrast: str = "t1"
    shape: tuple[int, int, int] = (192, 128, 160)
    region: str = "trunk"
    seed: int = 0

    def __post_init__(self):
        shape = tuple(self.shape)
        if len(shape) != 3 or min(shape) < MIN_SHAPE:
            raise ValueError(f"--shape {','.join(map(str, shape))}: the demo's phantom needs at "
                             f"least {MIN_SHAPE} voxels along each axis")


def run_demo(out_dir: str | os.PathLike, params: DemoParams = DemoParams(), *,
             command: list[str] | None = None, progress: Stages | bool | str = "auto"
             ) -> dict[str, Path]:
    """Generate a phantom subject and run the whole chain on it; write, whole, into
    ``out_dir``: the scan and its labels, ``demo_slices.png`` (the true contours),
    ``result/`` (the run's result folder: fat map, transfer, their pictures),
    ``comparison.png`` (the transferred structures against the true ones, slice by slice) and
    ``result.json`` (the checks against the truth, parameters, versions, timings). Returns the
    written files by role.

    ``progress``: as :func:`mri_anatomy.pipeline.run`'s (the demo's own stages, the
    phantom's, the reference's, the figures' and the writing, are on the same bar and in the
    same records)."""
    out = check_folder(out_dir)
    stages = progress if isinstance(progress, Stages) else Stages(progress)
    try:
        return _run_demo(out, params, command, stages)
    finally:
        stages.close()


def _run_demo(out: Path, params: DemoParams, command, stages: Stages) -> dict[str, Path]:
    stages.expect(4)
    # the reference is built beside the phantom (neither needs the other; on a cold cache
    # each takes about 5 s, and together about 8 on two cores): the "reference" stage is the
    # wait for it once the phantom is made
    with ThreadPoolExecutor(max_workers=1) as pool:
        building = pool.submit(phantom_reference, structures=STRUCTURES, step_mm=3.0)
        with stages.stage("phantom", "generating the phantom subject"):
            subject = make_subject(PhantomParams.preset(params.preset),
                                   ScanParams(contrast=params.contrast, shape=params.shape,
                                              region=params.region, seed=params.seed))
        with stages.stage("reference", "building the reference"):
            reference = building.result()
    timings = {f"{r['stage']}_s": r["seconds"] for r in stages.records[-2:]}
    marks, ref_marks = subject.body.landmarks(), PhantomBody(PhantomParams()).landmarks()
    chain = PipelineParams(
        segment=SegmentParams(contrast=params.contrast),
        register=RegisterParams(init="landmarks",
                                landmarks_reference=tuple(tuple(ref_marks[n]) for n in LANDMARKS),
                                landmarks_subject=tuple(tuple(marks[n]) for n in LANDMARKS)))
    result = run(subject.images if params.contrast == "dixon" else subject.image,
                 reference=reference, params=chain, progress=stages)
    timings.update(result.timings)
    # the measured thickness and the fat map sampled back at each skin voxel's (u,v), against
    # the truth
    voxels = result.skin_voxels
    true_t = subject.thickness.data[tuple(voxels.ijk.T)]
    with_fat = true_t > 0
    error = np.abs(voxels.thickness_mm[with_fat] - true_t[with_fat])
    map_error = np.abs(result.fatmap.sample(voxels.uv[with_fat]) - true_t[with_fat])
    check = {"skin_voxels_with_fat": int(with_fat.sum()),
             "median_abs_error_mm": float(np.median(error)) if error.size else None,
             "p90_abs_error_mm": float(np.percentile(error, 90)) if error.size else None,
             "largest_spacing_mm": float(max(subject.labels.spacing)),
             "fatmap_round_trip_median_abs_error_mm": float(np.median(map_error))
             if map_error.size else None,
             "registration_mean_distance_mm":
                 result.diagnostics["registration"]["mean_distance_mm"],
             # the subcutaneous fat the run's labels hold, against the phantom's
             "subcutaneous_fat_dice": round(dice(result.tissue_labels.mask("subcutaneous_fat"),
                                                 subject.labels.mask("subcutaneous_fat")), 4)}
    # the transferred anatomy against the phantom's true labels
    truth_ids = {name: [i] for i, name in subject.labels.names.items() if name in STRUCTURES}
    stages.expect(3)
    with stages.stage("compare", "comparing with the phantom's truth"):
        comparison = compare(result, subject.labels, truth_ids)
    marks_views = [("coronal", marks["L3"][1] + 10.0), ("sagittal", marks["sagittal"][0]),
                   ("axial", marks["T9"][2]), ("axial", marks["L3"][2]),
                   ("axial", marks["hip_right"][2]), ("axial", marks["hip_right"][2] - 120.0)]
    # contours of every structure, the skin and the subcutaneous fat (not of the fillers)
    shown = [i for i, name in subject.labels.names.items()
             if name not in ("background", "visceral_fat", "soft_tissue")]
    with stages.stage("figures", "drawing the figures"):
        pictures = {
            "demo_slices.png": figure_png(plot_views(
                subject.image, marks_views, labels=subject.labels, label_ids=shown,
                title=f"phantom '{params.preset}', {params.contrast.upper()}, true contours")),
            "comparison.png": figure_png(plot_comparison(comparison, subject.image)),
        }
        figures = result_figures(result, title=f"phantom '{params.preset}'")
    timings.update({f"{r['stage']}_s": r["seconds"] for r in stages.records[-2:]})
    with stages.stage("write", "writing the outputs"), whole_folder(out) as tmp:
        for name, data in pictures.items():
            (tmp / name).write_bytes(data)
        for name, vol in subject.images.items():
            save_volume(vol, tmp / f"{name}.nii.gz")
        save_labels(subject.labels, tmp / "labels.nii.gz")
        save_result(result, tmp / "result", figures=figures, command=command)
        write_record(tmp, "demo", {
            "subject": repr(subject),
            "fat_thickness_vs_truth": check,
            "transfer_vs_truth": {
                "dice_vs_truth": {n: round(float(m["dice"]), 3)
                                  for n, m in comparison.metrics.items()},
                "assd_mm_vs_truth": {n: round(float(m["assd_mm"]), 2)
                                     for n, m in comparison.metrics.items()},
                "foldovers": result.diagnostics["transfer"]["foldovers"]},
            "timings": timings,
        }, provenance=provenance(parameters={"demo": params, "phantom": subject.params,
                                             "scan": subject.scan},
                                 command=command, step="demo"))
    files = {"figure": out / "demo_slices.png", "labels": out / "labels.nii.gz",
             "record": out / "result.json", "result": out / "result",
             "comparison": out / "comparison.png",
             "fatmap": out / "result" / "fatmap_slices.png",
             "texture": out / "result" / "fatmap.png",
             "transfer": out / "result" / "transfer_slices.png"}
    files.update({name: out / f"{name}.nii.gz" for name in subject.images})
    return files
