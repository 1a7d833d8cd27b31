"""Result folders: a :class:`~mri_anatomy.result.PipelineResult` written down and read back,
and a :class:`~mri_anatomy.result.Comparison` (a validation report).

A folder is written whole (:func:`~mri_anatomy.io.whole_folder`): built beside its target and
swapped in, so no file of an earlier run survives in it and a failed or interrupted run leaves
the earlier result as it was. The files (RAS mm everywhere; volumes on the scan's grid):

==============================  =========================================================
file                            contents
==============================  =========================================================
``result.json``                 the record: format, kind (``fatmap`` or ``transfer``),
                                reference, thickness summary, diagnostics, bone affines,
                                structures, timings, the scan's grid, the files, provenance
``params.yaml``                 the resolved parameters (``--config`` reproduces the run)
``tissue_labels.nii.gz``        0 background, 1 skin, 2 subcutaneous fat, 3 inner body,
                                4 muscle (+ ``.labels.json``)
``thickness_mm.nii.gz``         fat thickness (mm) under each skin voxel and along its tree
``skin_thickness.csv``          one row per skin voxel: i, j, k, x_mm, y_mm, z_mm,
                                thickness_mm, own_tree (skin_mm where the skin was
                                read on the image; u, v with a reference)
``subject_skin.vtp``            the subject's skin surface
``registered_skin.vtp``         the reference skin registered onto it (point data ``uv``)
``fatmap.npz``                  the thickness (mm per texel) in the reference's (u,v) space
``anatomy.yaml``                the transferred anatomy's manifest (a reference folder)
``meshes/<name>.vtp``, ``.ply`` every transferred structure
``eroded_skin.vtp``             the registered skin eroded by the fat and the skin
``transferred_labels.nii.gz``   the transferred structures on the scan's grid, with colour
                                tables for 3D Slicer (``.ctbl``) and ITK-SNAP
                                (``_itksnap.txt``)
``*.png``                       the pictures (slices, the fat map), when given
==============================  =========================================================

A validation report folder (kind ``validation``) holds ``metrics.csv`` (per structure),
``per_slice.csv`` (per structure and axial slice), its pictures and ``report.html``.
"""

from __future__ import annotations

import csv
import io
import os
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np

from ..config import dump_config, from_mapping, load_params, to_plain
from ..errors import InputError
from ..params import PipelineParams
from ..provenance import provenance
from ..result import Comparison, FatEditResult, PipelineResult, SkinVoxels
from ..tissue_classes import CLASS_COLORS
from ..volume import LabelVolume
from ._atomic import whole_folder, write_text
from ._fatmaps import load_fatmap, save_fatmap
from ._records import read_record, write_record
from ._references import read_saved_reference, write_reference
from ._surfaces import load_surface, save_surface
from ._volumes import load_labels, load_volume, save_labels, save_volume

__all__ = ["load_report", "load_result", "save_fat_edit", "save_report", "save_result"]

PARAMS = "params.yaml"
TABLE_COLUMNS = ("i", "j", "k", "x_mm", "y_mm", "z_mm", "thickness_mm", "own_tree")


def _write_table(voxels: SkinVoxels, path: Path) -> None:
    write_text(path, _table(voxels))


def _parts():
    """The result's fields that are one file each: (field, file, writer, reader, kind)."""
    return (("tissue_labels", "tissue_labels.nii.gz", save_labels, load_labels, "volume"),
            ("thickness", "thickness_mm.nii.gz", save_volume, load_volume, "volume"),
            ("skin_voxels", "skin_thickness.csv", _write_table, _read_table, "volume"),
            ("subject_skin", "subject_skin.vtp", save_surface, load_surface, "mesh"),
            ("fatmap", "fatmap.npz", save_fatmap, load_fatmap, "map"))


def save_result(result: PipelineResult, folder: str | os.PathLike, *,
                figures: Mapping[str, bytes] | None = None, inputs: Iterable = (),
                command: list[str] | None = None) -> Path:
    """Write ``result`` into ``folder`` (the files of the module's table; ``figures``: file
    name -> PNG or HTML bytes), whole. ``inputs`` (paths) are recorded with their checksums,
    and ``folder`` may not hold one of them. Returns the folder."""
    inputs = [Path(p) for p in inputs if p is not None]
    with whole_folder(folder, inputs=inputs) as tmp:
        write_text(tmp / PARAMS, dump_config(result.params))
        files = [PARAMS]
        for field, name, write, _, _ in _parts():
            if getattr(result, field) is not None:
                write(getattr(result, field), tmp / name)
                files.append(name)
        if result.anatomy is not None:
            write_reference(result.anatomy, tmp, skin_file="registered_skin.vtp",
                            surface_files={"eroded_skin": "eroded_skin.vtp"},
                            suffixes=(".vtp", ".ply"), manifest="anatomy.yaml")
            files += ["anatomy.yaml", "registered_skin.vtp", "meshes/"]
            if "eroded_skin" in result.anatomy.surfaces:
                files.append("eroded_skin.vtp")
        elif result.registered_skin is not None:
            save_surface(result.registered_skin, tmp / "registered_skin.vtp")
            files.append("registered_skin.vtp")
        if result.eroded_skin is not None and "eroded_skin.vtp" not in files:
            save_surface(result.eroded_skin, tmp / "eroded_skin.vtp")
            files.append("eroded_skin.vtp")
        if result.transferred_labels is not None:
            labels = result.transferred_labels
            save_labels(labels, tmp / "transferred_labels.nii.gz")
            classes = {s.name: s.tissue_class for s in result.structures.values()}
            slicer, snap = colour_tables(labels, classes)
            write_text(tmp / "transferred_labels.ctbl", slicer)
            write_text(tmp / "transferred_labels_itksnap.txt", snap)
            files += ["transferred_labels.nii.gz", "transferred_labels.ctbl",
                      "transferred_labels_itksnap.txt"]
        files += _figures(tmp, figures)
        grid = result.tissue_labels
        write_record(tmp, result.kind, {
            "reference": result.reference,
            "summary": dict(result.summary),
            "diagnostics": dict(result.diagnostics),
            "structures": list(result.structures),
            "bone_affines": {k: np.asarray(v).tolist() for k, v in result.bone_affines.items()},
            "timings": dict(result.timings),
            "grid": None if grid is None else {
                "shape": list(grid.shape), "spacing_mm": list(grid.spacing),
                "axcodes": "".join(grid.axcodes), "affine": grid.affine.tolist()},
            "files": files,
        }, provenance={**provenance(parameters=result.params, inputs=inputs, command=command,
                                    step=result.kind),
                       "requested_parameters": to_plain(result.requested)})
    return Path(folder)


def load_result(folder: str | os.PathLike, *, volumes: bool = True, meshes: bool = True
                ) -> PipelineResult:
    """Read a folder written by :func:`save_result` (refused, naming it, when it is not one).

    The stages' own objects (the forest, the registration, the fields) and the scan are not
    in the folder: those fields are ``None``. ``volumes=False`` leaves the volumes and the
    table unread, ``meshes=False`` the surfaces and the anatomy (``None`` too): the record
    alone, for a cohort's summary."""
    folder = Path(folder)
    record = read_record(folder, kinds=("fatmap", "transfer"))
    params = load_params(PipelineParams, folder / PARAMS)
    requested = record.get("provenance", {}).get("requested_parameters")
    if requested is not None:
        requested = from_mapping(PipelineParams, requested, source=folder / "result.json")

    def maybe(name, reader, wanted=True):
        path = folder / name
        return reader(path) if wanted and path.exists() else None

    anatomy = maybe("anatomy.yaml", read_saved_reference, meshes)
    registered = anatomy.skin if anatomy is not None else maybe("registered_skin.vtp",
                                                                load_surface, meshes)
    return PipelineResult(
        params, requested, reference=record.get("reference"),
        **{field: maybe(name, read, {"volume": volumes, "mesh": meshes}.get(kind, True))
           for field, name, _, read, kind in _parts()},
        summary=record.get("summary") or {},
        registered_skin=registered,
        anatomy=anatomy,
        eroded_skin=None if anatomy is None else anatomy.surfaces.get("eroded_skin"),
        transferred_labels=maybe("transferred_labels.nii.gz", load_labels, volumes),
        bone_affines={k: np.asarray(v, float) for k, v in
                      (record.get("bone_affines") or {}).items()},
        diagnostics=record.get("diagnostics") or {},
        timings=record.get("timings") or {},
        folder=folder, provenance=record.get("provenance") or {})


def save_report(comparison: Comparison, folder: str | os.PathLike, *,
                figures: Mapping[str, bytes] | None = None, inputs: Iterable = (),
                command: list[str] | None = None, parameters=None) -> Path:
    """Write a validation report, whole: ``metrics.csv``, ``per_slice.csv``, ``figures``
    (the pictures and ``report.html``) and the record (kind ``validation``: metrics, means,
    name map, provenance)."""
    inputs = [Path(p) for p in inputs if p is not None]
    with whole_folder(folder, inputs=inputs) as tmp:
        columns = Comparison.COLUMNS
        rows = ["structure," + ",".join(columns)]
        rows += [name + "," + ",".join(_fmt(m[c]) for c in columns)
                 for name, m in comparison.metrics.items()]
        write_text(tmp / "metrics.csv", "\n".join(rows) + "\n")
        rows = ["structure,z_mm,dice,assd_mm,voxels,reference_voxels"]
        for name, s in comparison.per_slice.items():
            for j in range(len(s["z_mm"])):
                rows.append(f"{name},{float(s['z_mm'][j]):.2f},{_fmt(float(s['dice'][j]))},"
                            f"{_fmt(float(s['assd_mm'][j]))},{int(s['voxels'][j])},"
                            f"{int(s['reference_voxels'][j])}")
        write_text(tmp / "per_slice.csv", "\n".join(rows) + "\n")
        files = ["metrics.csv", "per_slice.csv"] + _figures(tmp, figures)
        write_record(tmp, "validation", {
            "structures": {k: dict(v) for k, v in comparison.metrics.items()},
            "mean": dict(comparison.mean), "name_map": dict(comparison.name_map),
            "outside_field_of_view": list(comparison.outside),
            "definitions": "see mri_anatomy.metrics: Dice, ASSD pooled over both surfaces' "
                           "voxels, Hausdorff 95 = larger directed 95th percentile, mm",
            "files": files,
        }, provenance=provenance(parameters=parameters, inputs=inputs, command=command,
                                 step="validate"))
    return Path(folder)


def load_report(folder: str | os.PathLike) -> Comparison:
    """Read a validation report written by :func:`save_report` (its label map and meshes are
    not in it: ``labels`` is ``None``, ``meshes`` empty)."""
    folder = Path(folder)
    record = read_record(folder, kinds=("validation",))
    per_slice: dict[str, dict[str, list]] = {}
    try:
        with open(folder / "per_slice.csv", newline="", encoding="utf-8") as fh:
            for row in csv.DictReader(fh):
                s = per_slice.setdefault(row["structure"], {k: [] for k in (
                    "z_mm", "dice", "assd_mm", "voxels", "reference_voxels")})
                for k in s:
                    s[k].append(float(row[k]) if row[k] != "" else float("nan"))
    except (OSError, KeyError, ValueError) as exc:
        raise InputError(folder / "per_slice.csv", f"cannot read it: {exc}") from None
    return Comparison(record["structures"],
                      {n: {k: np.asarray(v) for k, v in s.items()} for n, s in per_slice.items()},
                      record["mean"], record["name_map"],
                      outside=tuple(record.get("outside_field_of_view", ())))


def save_fat_edit(edit: FatEditResult, folder: str | os.PathLike, *,
                  figures: Mapping[str, bytes] | None = None, inputs: Iterable = (),
                  command: list[str] | None = None) -> Path:
    """Write a fat edit, whole: ``fatmap.npz``, ``skin_thickness.vtp`` (the skin with the
    thickness set), ``params.yaml`` (the editor's parameters; ``--params`` takes it back),
    ``figures`` and the record (kind ``fat-edit``)."""
    inputs = [Path(p) for p in inputs if p is not None]
    with whole_folder(folder, inputs=inputs) as tmp:
        save_fatmap(edit.fatmap, tmp / "fatmap.npz")
        save_surface(edit.skin, tmp / "skin_thickness.vtp")
        files = ["fatmap.npz", "skin_thickness.vtp"]
        if edit.params is not None:
            write_text(tmp / PARAMS, dump_config(edit.params))
            files.append(PARAMS)
        files += _figures(tmp, figures)
        t = np.asarray(edit.skin.point_data["thickness_mm"], float)
        write_record(tmp, "fat-edit", {
            "reference": edit.reference, "handles": list(edit.parameters),
            "parameters": dict(edit.parameters), "unit": edit.unit,
            "unused_parameters": list(edit.unused), "notes": list(edit.notes),
            "thickness_mm": {"median": float(np.median(t)), "max": float(t.max())},
            "weights": dict(edit.weights_report), "files": files,
        }, provenance=provenance(parameters=edit.params, inputs=inputs, command=command,
                                 step="fat-edit"))
    return Path(folder)


# =============================================================================================
# pieces
# =============================================================================================
def _figures(tmp: Path, figures: Mapping[str, bytes] | None) -> list[str]:
    names = []
    for name, data in (figures or {}).items():
        path = tmp / name
        if path.resolve().parent != tmp.resolve() and tmp.resolve() not in path.resolve().parents:
            raise ValueError(f"figure {name!r} would land outside the result folder")
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
        names.append(name)
    return names


def _fmt(v) -> str:
    return "" if v is None or (isinstance(v, float) and not np.isfinite(v)) else \
        (f"{v:.3f}" if isinstance(v, float) else str(v))


def _table(voxels: SkinVoxels) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    skins = voxels.skin_mm is not None
    writer.writerow(list(TABLE_COLUMNS) + (["skin_mm"] if skins else [])
                    + (["u", "v"] if voxels.uv is not None else []))
    uvs = voxels.uv if voxels.uv is not None else [()] * len(voxels)
    skin = voxels.skin_mm if skins else [None] * len(voxels)
    for (i, j, k), (x, y, z), t, own, sk, c in zip(voxels.ijk, voxels.points_ras_mm,
                                                   voxels.thickness_mm, voxels.own_tree, skin,
                                                   uvs):
        writer.writerow([i, j, k, f"{x:.2f}", f"{y:.2f}", f"{z:.2f}", f"{t:.3f}", int(own)]
                        + ([] if sk is None else [f"{sk:.3f}"]) + [f"{v:.5f}" for v in c])
    return buf.getvalue()


def _read_table(path: Path) -> SkinVoxels:
    try:
        with open(path, encoding="utf-8") as fh:
            header = fh.readline().strip().split(",")
            data = np.loadtxt(fh, delimiter=",", ndmin=2)
    except (OSError, ValueError) as exc:
        raise InputError(path, f"cannot read this table: {exc}") from None
    if tuple(header[:8]) != TABLE_COLUMNS:
        raise InputError(path, f"not a skin thickness table (columns {header})")
    if data.size == 0:
        data = np.zeros((0, len(header)))
    column = {name: i for i, name in enumerate(header)}
    skin = data[:, column["skin_mm"]] if "skin_mm" in column else None
    uv = data[:, [column["u"], column["v"]]] if {"u", "v"} <= set(column) else None
    return SkinVoxels(data[:, :3].astype(np.int64), data[:, 3:6], data[:, 6],
                      data[:, 7].astype(bool), uv, skin)


def colour_tables(labels: LabelVolume, classes: Mapping[str, str]) -> tuple[str, str]:
    """3D Slicer (``.ctbl``) and ITK-SNAP label description texts for ``labels``, coloured
    by the tissue class of each name (``classes``)."""
    slicer = ["# Color table written by mri_anatomy (3D Slicer: id name R G B A)"]
    snap = ["# ITK-SNAP Label Description File (written by mri_anatomy)",
            "# IDX   -R-  -G-  -B-  -A--  VIS MSH  LABEL",
            '    0     0    0    0     0  0  0    "Clear Label"']
    for i, name in sorted(labels.names.items()):
        if i == 0:
            continue
        colour = CLASS_COLORS.get(classes.get(name, ""), CLASS_COLORS["other"])
        r, g, b = (int(colour.lstrip("#")[k:k + 2], 16) for k in (0, 2, 4))
        slicer.append(f"{i} {name} {r} {g} {b} 255")
        snap.append(f"{i:5d} {r:5d} {g:4d} {b:4d}  1.00  1  1    \"{name}\"")
    return "\n".join(slicer) + "\n", "\n".join(snap) + "\n"
