"""Chains of stages, as the commands run them. No stage logic lives here.

``fatmap``: scan -> tissue labels (:mod:`.segment`) -> shortest-path forest and thickness per
skin voxel (:mod:`.thickness`) -> a summary by body region; with a reference anatomy, also the
subject's skin surface -> registration of the reference skin onto it (:mod:`.register`) -> the
thickness baked into the reference's (u,v) texture (:mod:`.fatmap`). ``write_fatmap`` writes it
all.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .fatmap import FatMap, bake_fatmap
from .io import atomic_files, atomic_path, save_labels, save_surface, save_volume, write_json
from .provenance import provenance
from .register import (RegisterParams, SkinRegistration, control_spacing_for, correspondence,
                       register_skin)
from .segment import SegmentParams, segment
from .surface import Surface
from .thickness import ForestParams, ThicknessForest, thickness_forest
from .transfer import TransferParams
from .volume import LabelVolume, Volume

__all__ = ["FatmapParams", "FatmapResult", "check_fatmap_memory", "fatmap", "resolve_reference",
           "thickness_summary", "write_fatmap"]

FATMAP_DONE = "fatmap.json"


@dataclass(frozen=True)
class FatmapParams:
    """The fat-map stage: segmentation, the forest, and (with a reference) registration and
    the texture of ``texture_size`` texels square."""

    segment: SegmentParams = field(default_factory=SegmentParams)
    forest: ForestParams = field(default_factory=ForestParams)
    register: RegisterParams = field(default_factory=RegisterParams)
    texture_size: int = 512


@dataclass(frozen=True, eq=False)
class FatmapResult:
    """Tissue labels, the forest, its thickness volume and summary, and stage timings."""

    labels: LabelVolume
    forest: ThicknessForest
    thickness: Volume
    summary: dict
    timings: dict
    params: FatmapParams
    registration: SkinRegistration | None = None
    uv: np.ndarray | None = None
    fatmap: FatMap | None = None
    reference_name: str | None = None
    skin: Surface | None = None


#: peak resident memory of the fat map per voxel of the scan, with the registration and the
#: (u,v) bake (``benchmarks/bench_memory.py``: 28 B/voxel on a 512x512x400 whole-body scan, 2.8
#: GB), with a margin; plus what the interpreter and the libraries hold
FATMAP_BYTES_PER_VOXEL = 34
FATMAP_BASE_BYTES = 600 * 2 ** 20


def check_fatmap_memory(shape, source, *, limit_bytes: int | None = None) -> int:
    """Refuse up front a scan whose fat map would not fit in memory (``limit_bytes``; default
    80 % of this machine's, or of a dask worker's limit when run as a task), instead of
    being killed part way. Returns the estimate (bytes); raises InputError naming ``source``."""
    from .errors import InputError
    from .io._volumes import _memory_bytes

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
            total = _memory_bytes()
            limit_bytes = int(0.8 * total) if total else None
    if limit_bytes and need > limit_bytes:
        raise InputError(source, f"a fat map of its {'x'.join(str(int(n)) for n in shape[:3])} "
                                 f"voxels needs about {need / 2 ** 30:.1f} GiB, more than "
                                 f"{where} allows ({limit_bytes / 2 ** 30:.1f} GiB); crop it "
                                 f"or resample it to coarser voxels")
    return need


def fatmap(image: Volume | Mapping[str, Volume], *, params: FatmapParams = FatmapParams(),
           reference=None) -> FatmapResult:
    """Segment a scan and measure the subcutaneous fat under every skin voxel; with a
    ``reference`` (:class:`~mri_anatomy.reference.ReferenceAnatomy`), register its skin onto
    the subject's and bake the thickness into the reference's (u,v) texture."""
    from .mesh_ops import mask_surface

    t0 = time.perf_counter()
    labels = segment(image, params=params.segment)
    t1 = time.perf_counter()
    forest = thickness_forest(labels, params=params.forest)
    t2 = time.perf_counter()
    timings = {"segment_s": round(t1 - t0, 3), "forest_s": round(t2 - t1, 3)}
    summary = thickness_summary(forest, labels)
    if reference is None:
        return FatmapResult(labels, forest, forest.thickness_volume(), summary, timings, params)
    skin = mask_surface(labels.data > 0, labels.affine)
    register = params.register
    if register.control_spacing_mm is None:
        register = dataclasses.replace(
            register, control_spacing_mm=control_spacing_for(labels.spacing))
    registration = register_skin(reference, skin, register)
    t3 = time.perf_counter()
    corr = correspondence(registration, forest.skin_points_ras())
    atlas = "segment" if "atlas_chart" in reference.skin.point_data else "own"
    texture = bake_fatmap(corr.uv, forest.thickness_mm, size=params.texture_size,
                          reference=reference.name,
                          provenance={"atlas": atlas, "reference": reference.name,
                                      "reference_provenance": dict(reference.provenance),
                                      "registration": registration.diagnostics})
    t4 = time.perf_counter()
    timings.update(register_s=round(t3 - t2, 3), bake_s=round(t4 - t3, 3))
    summary["registration"] = {k: v for k, v in registration.diagnostics.items()
                               if k not in ("timings",)}
    summary["fatmap"] = texture.stats()
    return FatmapResult(labels, forest, forest.thickness_volume(), summary, timings, params,
                        registration, corr.uv, texture, reference.name, skin)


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


def _table(forest: ThicknessForest, uv: np.ndarray | None = None) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["i", "j", "k", "x_mm", "y_mm", "z_mm", "thickness_mm", "own_tree"]
                    + (["u", "v"] if uv is not None else []))
    ijk = forest.skin_ijk()
    pts = forest.skin_points_ras()
    uvs = uv if uv is not None else [()] * len(pts)
    for (i, j, k), (x, y, z), t, rooted, c in zip(ijk, pts, forest.thickness_mm, forest.rooted,
                                                 uvs):
        writer.writerow([i, j, k, f"{x:.2f}", f"{y:.2f}", f"{z:.2f}", f"{t:.3f}", int(rooted)]
                        + [f"{v:.5f}" for v in c])
    return buf.getvalue()


def write_fatmap(result: FatmapResult, out_dir: str | os.PathLike, *, image: Volume,
                 inputs=(), command: list[str] | None = None, title: str = "fat thickness"
                 ) -> dict[str, Path]:
    """Write a fat map: ``tissue_labels.nii.gz``, ``thickness_mm.nii.gz`` (on the scan's
    grid), ``skin_thickness.csv`` (one row per skin voxel: voxel, RAS mm, thickness, and its
    reference (u,v) when registered), ``fatmap_slices.png`` and ``fatmap.json`` (summary,
    timings, provenance), written last. With a reference: ``fatmap.npz`` and ``fatmap.png``
    (the texture), ``subject_skin.vtp`` and ``reference_skin_registered.vtp``."""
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
            csv_path.write_text(_table(result.forest, result.uv), encoding="utf-8")
        if result.fatmap is not None:
            result.fatmap.save(tmp / "fatmap.npz")
            result.fatmap.save_png(tmp / "fatmap.png",
                                   title=f"{title} on {result.reference_name}'s (u,v) "
                                         f"(dimmed: filled in, not measured)")
            reg = result.registration
            save_surface(reg.deformed, tmp / "reference_skin_registered.vtp")
            save_surface(result.skin, tmp / "subject_skin.vtp")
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
    names = ["tissue_labels.nii.gz", "thickness_mm.nii.gz", "skin_thickness.csv",
             "fatmap_slices.png", FATMAP_DONE]
    if result.fatmap is not None:
        names += ["fatmap.npz", "fatmap.png", "subject_skin.vtp",
                  "reference_skin_registered.vtp"]
    return {name: out / name for name in names}


def resolve_reference(spec: str | os.PathLike, *, structures: bool = False,
                      step_mm: float = 2.0):
    """``"phantom"`` (the built-in lean phantom; its structure meshes, of ``step_mm``, only
    when ``structures``: a fat map needs the skin alone) or a path: a folder of meshes with a
    manifest, or a ``reference:`` config."""
    from .reference import load_reference, phantom_reference

    if str(spec) == "phantom":
        return phantom_reference(structures=structures, step_mm=step_mm)
    return load_reference(spec)


# =============================================================================================
# transfer: scan (or skin mesh + fat map) -> the reference's anatomy in the target
# =============================================================================================
TRANSFER_DONE = "transfer.json"


@dataclass(frozen=True)
class TransferPipelineParams:
    """The transfer command: the fat-map stage (for a scan target) and the transfer."""

    fatmap: FatmapParams = field(default_factory=FatmapParams)
    transfer: TransferParams = field(default_factory=TransferParams)


def label_volume(structures, affine, shape) -> LabelVolume:
    """The structures voxelized on a grid: soft tissue and organs first, bones last (they win
    where meshes overlap); ids from the structures' labels when they have them."""
    from .mesh_ops import voxelize

    order = sorted(structures, key=lambda s: (s.tissue_class == "bone", s.name))
    data = np.zeros(shape, np.int16)
    names = {0: "background"}
    used = {int(s.label) for s in structures if s.label}
    next_id = max(used, default=0) + 1
    for s in order:
        sid = int(s.label) if s.label else next_id
        if not s.label:
            next_id += 1
        inside = voxelize(s.mesh, affine, shape, centres=True)
        if inside.any():
            data[inside] = sid
            names[sid] = s.name
    return LabelVolume(data, affine, {i: n for i, n in names.items()
                                      if i == 0 or (data == i).any()})


def _colour_tables(labels: LabelVolume, classes: dict[str, str]) -> tuple[str, str]:
    """3D Slicer (.ctbl) and ITK-SNAP label description texts, colours by tissue class."""
    from matplotlib.colors import to_rgb

    from .tissue_classes import CLASS_COLORS

    slicer = ["# Color table written by mri_anatomy (3D Slicer: id name R G B A)"]
    snap = ["# ITK-SNAP Label Description File (written by mri_anatomy)",
            "# IDX   -R-  -G-  -B-  -A--  VIS MSH  LABEL"]
    snap.append('    0     0    0    0     0  0  0    "Clear Label"')
    for i, name in sorted(labels.names.items()):
        if i == 0:
            continue
        r, g, b = (int(round(255 * c)) for c in to_rgb(CLASS_COLORS.get(classes.get(name, ""),
                                                                      CLASS_COLORS["other"])))
        slicer.append(f"{i} {name} {r} {g} {b} 255")
        snap.append(f"{i:5d} {r:5d} {g:4d} {b:4d}  1.00  1  1    \"{name}\"")
    return "\n".join(slicer) + "\n", "\n".join(snap) + "\n"


def _straightness(structure) -> float:
    """RMS distance (mm) of a bone's vertices from its principal axis: bending shows as growth
    over the reference's."""
    p = structure.mesh.points_ras_mm
    c = p - p.mean(0)
    axis = np.linalg.eigh(c.T @ c)[1][:, -1]
    return float(np.sqrt(np.mean(np.sum((c - np.outer(c @ axis, axis)) ** 2, axis=1))))


def transfer_diagnostics(reference, result, *, body: LabelVolume | None = None) -> dict:
    """What the transfer did to the anatomical rules: per-bone straightness (RMS off-axis
    spread, before and after), the trunk's symmetry residual, structures outside the skin."""
    from .mesh_ops import closest_points

    out = dict(result.diagnostics)
    bones = {}
    for s in result.anatomy.of_class("bone"):
        bones[s.name] = {"registered": s.name in result.bone_affines,
                         "off_axis_rms_mm": _straightness(s),
                         "reference_off_axis_rms_mm": _straightness(reference.structure(s.name))}
    out["bones"] = bones
    plane = result.anatomy.sagittal_plane
    axial = [s for s in result.anatomy.structures if s.axial]
    if axial:
        res = [float(closest_points(s.mesh, plane.reflect(s.mesh.points_ras_mm)).distance.mean())
               for s in axial]
        out["axial_symmetry_residual_mm"] = float(np.mean(res))
    if body is not None:
        inv = np.linalg.inv(body.affine)
        outside = {}
        for s in result.anatomy.structures:
            ijk = np.rint(s.mesh.points_ras_mm @ inv[:3, :3].T + inv[:3, 3]).astype(int)
            ok = np.all((ijk >= 0) & (ijk < body.shape), axis=1)
            if ok.any():
                share = 1.0 - float((body.data[tuple(ijk[ok].T)] > 0).mean())
                if share > 0.01:
                    outside[s.name] = share
        out["structures_outside_skin"] = outside
    return out


def write_transfer(reference, result, out_dir: str | os.PathLike, *, image: Volume | None,
                   fat: FatmapResult | None = None, params=None, inputs=(),
                   command: list[str] | None = None) -> dict[str, Path]:
    """Write a transfer: every structure as ``meshes/<name>.vtp`` and ``.ply`` (RAS mm), the
    eroded skin, the registered reference skin, and for a scan target a label volume on the
    scan's grid with 3D Slicer and ITK-SNAP colour tables, the fat map (``fatmap.npz``) and
    the subject's skin; per-bone affines, diagnostics, timings and provenance in
    ``transfer.json`` (written last)."""
    out = Path(out_dir)
    (out / TRANSFER_DONE).unlink(missing_ok=True)
    files = {}
    with atomic_files(out, last=(TRANSFER_DONE,)) as tmp:
        for s in result.anatomy.structures:
            save_surface(s.mesh, tmp / "meshes" / f"{s.name}.vtp")
            save_surface(s.mesh, tmp / "meshes" / f"{s.name}.ply")
        save_surface(result.eroded_skin, tmp / "eroded_skin.vtp")
        save_surface(result.anatomy.skin, tmp / "skin_registered.vtp")
        body = fat.labels if fat is not None else None
        if fat is not None and fat.fatmap is not None:
            fat.fatmap.save(tmp / "fatmap.npz")
            save_surface(fat.skin, tmp / "subject_skin.vtp")
        if image is not None:
            labels = label_volume(result.anatomy.structures, image.affine, image.shape[:3])
            save_labels(labels, tmp / "transferred_labels.nii.gz")
            classes = {s.name: s.tissue_class for s in result.anatomy.structures}
            slicer, snap = _colour_tables(labels, classes)
            from .io import write_text

            write_text(tmp / "transferred_labels.ctbl", slicer)
            write_text(tmp / "transferred_labels_itksnap.txt", snap)
            files["labels"] = out / "transferred_labels.nii.gz"
        diagnostics = transfer_diagnostics(reference, result, body=body)
        timings = dict(result.timings)
        if fat is not None:
            timings.update(fat.timings)
        write_json(tmp / TRANSFER_DONE, {
            "reference": reference.name,
            "structures": [s.name for s in result.anatomy.structures],
            "bone_affines": {k: np.asarray(v).tolist() for k, v in result.bone_affines.items()},
            "diagnostics": diagnostics,
            "registration": None if fat is None or fat.registration is None
            else fat.registration.diagnostics,
            "timings": timings,
            "provenance": provenance(parameters=params, inputs=inputs, command=command,
                                     step="transfer"),
        })
    files.update(record=out / TRANSFER_DONE, meshes=out / "meshes")
    return files
