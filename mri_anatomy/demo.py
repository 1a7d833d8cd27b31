"""The built-in demo: runs on the phantom, with no data and no network."""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .io import atomic_files, atomic_path, save_labels, save_volume, write_json
from .phantom import PhantomParams, ScanParams, make_subject
from .pipeline import FatmapParams, fatmap, write_fatmap
from .segment import SegmentParams
from .provenance import provenance

__all__ = ["DemoParams", "run_demo"]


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
    structures' contours, and run the fat-map stage on it (segmentation and the forest),
    comparing the measured fat thickness with the truth. Returns the written files by role."""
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
        # the fat-map stage on the subject's scan, checked against the phantom's truth
        result = fatmap(subject.images if params.contrast == "dixon" else subject.image,
                        params=FatmapParams(segment=SegmentParams(contrast=params.contrast)))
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
        write_json(tmp / "demo.json", {
            "subject": repr(subject),
            "fat_thickness_vs_truth": check,
            "timings": timings,
            "provenance": provenance(parameters={"demo": params, "phantom": subject.params,
                                                 "scan": subject.scan},
                                     command=command, step="demo"),
        })
    files = {"figure": out / "demo_slices.png", "labels": out / "labels.nii.gz",
             "record": out / "demo.json", "fatmap": out / "fatmap" / "fatmap_slices.png"}
    files.update({name: out / f"{name}.nii.gz" for name in subject.images})
    return files
