"""The built-in demo: runs on the phantom, with no data and no network."""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .io import atomic_files, atomic_path, save_labels, save_volume, write_json
from .phantom import PhantomBody, PhantomParams, ScanParams, make_subject
from .pipeline import FatmapParams, fatmap, write_fatmap, write_transfer
from .provenance import provenance
from .reference import phantom_reference
from .register import RegisterParams
from .segment import SegmentParams
from .transfer import transfer

__all__ = ["DemoParams", "run_demo"]

LANDMARKS = ("L1", "L5", "T10", "hip_right", "hip_left")
#: the structures the demo transfers (the trunk's bones, organs and large muscles)
STRUCTURES = ("vertebrae_T12", "vertebrae_L1", "vertebrae_L2", "vertebrae_L3", "vertebrae_L4",
              "vertebrae_L5", "sacrum", "hip_left", "hip_right", "liver", "kidney_left",
              "kidney_right", "spleen", "stomach", "iliopsoas_left", "iliopsoas_right",
              "autochthon_left", "autochthon_right")


@dataclass(frozen=True)
class DemoParams:
    """What the demo scans: a phantom preset on a grid over the trunk."""

    preset: str = "android"
    contrast: str = "t1"
    shape: tuple[int, int, int] = (192, 128, 160)
    region: str = "trunk"
    seed: int = 0


def run_demo(out_dir: str | os.PathLike, params: DemoParams = DemoParams(), *,
             command: list[str] | None = None) -> dict[str, Path]:
    """Generate a phantom subject, write its scan and labels, draw its slices with the true
    structures' contours, and run the fat-map stage on it (segmentation, the forest, the
    registration of the built-in reference skin and the fat map in its (u,v) space), then
    transfer the reference's trunk anatomy into it, comparing the measured fat thickness and
    the transferred labels with the truth. Returns the written files by role."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .viz import plot_views

    out = Path(out_dir)
    timings = {}
    t0 = time.perf_counter()
    subject = make_subject(PhantomParams.preset(params.preset),
                           ScanParams(contrast=params.contrast, shape=params.shape,
                                      region=params.region, seed=params.seed))
    timings["phantom_s"] = round(time.perf_counter() - t0, 3)
    marks = subject.body.landmarks()
    views = [("coronal", marks["L3"][1] + 10.0), ("sagittal", marks["sagittal"][0]),
             ("axial", marks["T9"][2]), ("axial", marks["L3"][2]),
             ("axial", marks["hip_right"][2]), ("axial", marks["hip_right"][2] - 120.0)]
    # contours of every structure, the skin and the subcutaneous fat (not of the fillers)
    shown = [i for i, name in subject.labels.names.items()
             if name not in ("background", "visceral_fat", "soft_tissue")]
    t0 = time.perf_counter()
    fig = plot_views(subject.image, views, labels=subject.labels, label_ids=shown,
                     title=f"phantom '{params.preset}', {params.contrast.upper()}, true contours")
    (out / "demo.json").unlink(missing_ok=True)
    with atomic_files(out, last=("demo.json",)) as tmp:
        with atomic_path(tmp / "demo_slices.png") as png:
            fig.savefig(png, dpi=90, format="png")
        plt.close(fig)
        timings["figure_s"] = round(time.perf_counter() - t0, 3)
        for name, vol in subject.images.items():
            save_volume(vol, tmp / f"{name}.nii.gz")
        save_labels(subject.labels, tmp / "labels.nii.gz")
        # the fat-map stage on the subject's scan, registered to the built-in reference and
        # started from landmark pairs (the paper initialises by hand; the phantom knows where
        # its vertebrae and hips are), checked against the phantom's truth
        t0 = time.perf_counter()
        reference = phantom_reference(structures=STRUCTURES, step_mm=3.0)
        timings["reference_s"] = round(time.perf_counter() - t0, 3)
        ref_marks = PhantomBody(PhantomParams()).landmarks()
        register = RegisterParams(
            init="landmarks",
            landmarks_reference=tuple(tuple(ref_marks[n]) for n in LANDMARKS),
            landmarks_subject=tuple(tuple(marks[n]) for n in LANDMARKS))
        result = fatmap(subject.images if params.contrast == "dixon" else subject.image,
                        params=FatmapParams(segment=SegmentParams(contrast=params.contrast),
                                            register=register),
                        reference=reference)
        timings.update(result.timings)
        write_fatmap(result, tmp / "fatmap", image=subject.image,
                     title=f"phantom '{params.preset}', measured fat thickness")
        true_t = subject.thickness.data.ravel()[result.forest.skin_index]
        with_fat = true_t > 0
        error = np.abs(result.forest.thickness_mm[with_fat] - true_t[with_fat])
        check = {"skin_voxels_with_fat": int(with_fat.sum()),
                 "median_abs_error_mm": float(np.median(error)) if error.size else None,
                 "p90_abs_error_mm": float(np.percentile(error, 90)) if error.size else None,
                 "largest_spacing_mm": float(max(subject.labels.spacing))}
        # the fat map sampled back at the skin voxels' reference (u,v), against the truth
        back = result.fatmap.sample(result.uv)[with_fat]
        map_error = np.abs(back - true_t[with_fat])
        check["fatmap_round_trip_median_abs_error_mm"] = float(np.median(map_error))
        check["registration_mean_distance_mm"] = \
            result.registration.diagnostics["mean_distance_mm"]
        # the reference's anatomy transferred into the subject, against its true labels
        moved = transfer(reference, result.registration, result.fatmap, forest=result.forest)
        timings.update({k: round(v, 3) for k, v in moved.timings.items()})
        written = write_transfer(reference, moved, tmp / "transfer", image=subject.image,
                                 fat=result)
        from .io import load_labels

        labels = load_labels(written["labels"])
        dice = {}
        truth_ids = {name: i for i, name in subject.labels.names.items()}
        for i, name in labels.names.items():
            if i and name in truth_ids:
                a, b = labels.data == i, subject.labels.data == truth_ids[name]
                dice[name] = round(float(2 * (a & b).sum() / max(a.sum() + b.sum(), 1)), 3)
        fig = plot_views(subject.image, views[:4], labels=labels,
                         title=f"phantom '{params.preset}': the lean reference's anatomy "
                               f"transferred (contours)")
        with atomic_path(tmp / "transfer_slices.png") as png:
            fig.savefig(png, dpi=90, format="png")
        plt.close(fig)
        transfer_check = {"dice_vs_truth": dice,
                          "foldovers": moved.diagnostics["foldovers"]}
        write_json(tmp / "demo.json", {
            "subject": repr(subject),
            "fat_thickness_vs_truth": check,
            "transfer_vs_truth": transfer_check,
            "timings": timings,
            "provenance": provenance(parameters={"demo": params, "phantom": subject.params,
                                                 "scan": subject.scan},
                                     command=command, step="demo"),
        })
    files = {"figure": out / "demo_slices.png", "labels": out / "labels.nii.gz",
             "record": out / "demo.json", "fatmap": out / "fatmap" / "fatmap_slices.png",
             "texture": out / "fatmap" / "fatmap.png",
             "transfer": out / "transfer_slices.png"}
    files.update({name: out / f"{name}.nii.gz" for name in subject.images})
    return files
