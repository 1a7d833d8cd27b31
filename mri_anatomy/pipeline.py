"""Chains of stages, as the commands run them. No stage logic lives here.

``fatmap``: scan -> tissue labels (:mod:`.segment`) -> shortest-path forest and thickness per
skin voxel (:mod:`.thickness`) -> a summary by body region; ``write_fatmap`` writes it all.
"""

from __future__ import annotations

import csv
import io
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .io import atomic_files, atomic_path, save_labels, save_volume, write_json
from .provenance import provenance
from .segment import SegmentParams, segment
from .thickness import ForestParams, ThicknessForest, thickness_forest
from .volume import LabelVolume, Volume

__all__ = ["FatmapParams", "FatmapResult", "fatmap", "thickness_summary", "write_fatmap"]

FATMAP_DONE = "fatmap.json"


@dataclass(frozen=True)
class FatmapParams:
    """The fat-map stage: segmentation, then the forest."""

    segment: SegmentParams = field(default_factory=SegmentParams)
    forest: ForestParams = field(default_factory=ForestParams)


@dataclass(frozen=True, eq=False)
class FatmapResult:
    """Tissue labels, the forest, its thickness volume and summary, and stage timings."""

    labels: LabelVolume
    forest: ThicknessForest
    thickness: Volume
    summary: dict
    timings: dict
    params: FatmapParams


def fatmap(image: Volume | Mapping[str, Volume], *,
           params: FatmapParams = FatmapParams()) -> FatmapResult:
    """Segment a scan and measure the subcutaneous fat under every skin voxel."""
    t0 = time.perf_counter()
    labels = segment(image, params=params.segment)
    t1 = time.perf_counter()
    forest = thickness_forest(labels, params=params.forest)
    t2 = time.perf_counter()
    timings = {"segment_s": round(t1 - t0, 3), "forest_s": round(t2 - t1, 3)}
    return FatmapResult(labels, forest, forest.thickness_volume(),
                        thickness_summary(forest, labels), timings, params)


def _stats(values: np.ndarray) -> dict:
    if not values.size:
        return {"n": 0}
    p = np.percentile(values, [10, 25, 50, 75, 90])
    return {"n": int(values.size), "mean_mm": float(values.mean()), "p10_mm": float(p[0]),
            "p25_mm": float(p[1]), "median_mm": float(p[2]), "p75_mm": float(p[3]),
            "p90_mm": float(p[4]), "max_mm": float(values.max())}


def thickness_summary(forest: ThicknessForest, labels: LabelVolume) -> dict:
    """Thickness statistics over the skin voxels with fat under them: overall, by side of the
    body (anterior, posterior, right, left: the angle around the body's centre in each axial
    slice) and by third of the scanned height (inferior, middle, superior)."""
    t = forest.thickness_mm
    with_fat = t > 0
    pts = forest.skin_points_ras()
    body = labels.data > 0
    out = {"skin_voxels": int(forest.n_skin),
           "skin_voxels_with_fat": int(with_fat.sum()),
           "fat_voxels": int(forest.n_fat),
           "fat_volume_ml": float(forest.n_fat * abs(np.linalg.det(labels.affine[:3, :3]))
                                  / 1000.0),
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


def _table(forest: ThicknessForest) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["i", "j", "k", "x_mm", "y_mm", "z_mm", "thickness_mm", "own_tree"])
    ijk = forest.skin_ijk()
    pts = forest.skin_points_ras()
    for (i, j, k), (x, y, z), t, rooted in zip(ijk, pts, forest.thickness_mm, forest.rooted):
        writer.writerow([i, j, k, f"{x:.2f}", f"{y:.2f}", f"{z:.2f}", f"{t:.3f}", int(rooted)])
    return buf.getvalue()


def write_fatmap(result: FatmapResult, out_dir: str | os.PathLike, *, image: Volume,
                 inputs=(), command: list[str] | None = None, title: str = "fat thickness"
                 ) -> dict[str, Path]:
    """Write a fat map: ``tissue_labels.nii.gz``, ``thickness_mm.nii.gz`` (on the scan's
    grid), ``skin_thickness.csv`` (one row per skin voxel: voxel, RAS mm, thickness),
    ``fatmap_slices.png`` and ``fatmap.json`` (summary, timings, provenance), written last."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .viz.slices import plot_thickness

    out = Path(out_dir)
    (out / FATMAP_DONE).unlink(missing_ok=True)
    with atomic_files(out, last=(FATMAP_DONE,)) as tmp:
        save_labels(result.labels, tmp / "tissue_labels.nii.gz")
        save_volume(result.thickness, tmp / "thickness_mm.nii.gz")
        with atomic_path(tmp / "skin_thickness.csv") as csv_path:
            csv_path.write_text(_table(result.forest), encoding="utf-8")
        fig = plot_thickness(image, result.labels, result.forest, title=title)
        with atomic_path(tmp / "fatmap_slices.png") as png:
            fig.savefig(png, dpi=90, format="png")
        plt.close(fig)
        write_json(tmp / FATMAP_DONE, {
            "summary": result.summary,
            "timings": result.timings,
            "grid": {"shape": list(result.labels.shape),
                     "spacing_mm": list(result.labels.spacing),
                     "axcodes": "".join(result.labels.axcodes),
                     "affine": result.labels.affine.tolist()},
            "provenance": provenance(parameters=result.params, inputs=inputs, command=command,
                                     step="fatmap"),
        })
    return {name: out / name for name in ("tissue_labels.nii.gz", "thickness_mm.nii.gz",
                                          "skin_thickness.csv", "fatmap_slices.png",
                                          FATMAP_DONE)}
