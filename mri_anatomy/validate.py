"""Validation of a reconstruction (paper, section 9): the transferred structures compared with a
reference segmentation, structure by structure and slice by slice.

:func:`compare` takes a result (or any transferred anatomy), a label map and a name map to a
:class:`~mri_anatomy.result.Comparison`: each structure is voxelised on the label map's grid (a
voxel is in when its centre is), then :func:`compare_labels` gives the metrics of
:mod:`.metrics` (Dice, mean symmetric surface distance, Hausdorff 95, volume difference) and
:func:`per_slice_metrics` the same Dice and surface distance on each axial slice, in 2-D with the
slice's in-plane spacing. A name map (:func:`load_name_map`, ``sample_configs/validate_map_*.yaml``)
says which label ids of the reference segmentation each reconstructed structure is compared
with. The labels may lie on another grid than the scan (another voxel size, orientation, crop):
everything is compared in world coordinates, and :func:`check_overlap` refuses labels that
cannot be the scan's. The pictures and the report are drawn by :mod:`mri_anatomy.viz`.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from .anatomy import ReferenceAnatomy
from .config import load_config
from .errors import InputError
from .io import load_labels
from .mesh_ops import voxelize
from .metrics import compare_masks, voxel_spacing
from .result import Comparison, PipelineResult
from .surface import Surface
from .tissue_classes import tissue_class_of
from .volume import LabelVolume, Volume, mask_box

__all__ = ["as_meshes", "check_name_map", "check_overlap", "cohort_rows", "cohort_table",
           "compare", "compare_labels", "labels_and_map", "load_name_map", "per_slice_metrics"]


def compare(reconstruction, labels: LabelVolume | str | os.PathLike,
            name_map: Mapping[str, list] | str | os.PathLike) -> Comparison:
    """A reconstruction against a label map, structure by structure and slice by slice.

    Parameters
    ----------
    reconstruction : PipelineResult, ReferenceAnatomy or mapping
        A transfer's result (its structures), a transferred anatomy, or a mapping of name to
        a Structure, a Surface or ``(Surface, tissue class)``.
    labels : LabelVolume or path
        The reference segmentation (on any grid overlapping the reconstruction).
    name_map : mapping or path
        Structure name -> label ids (or names, resolved through the labels' names); a path
        is read by :func:`load_name_map`.
    """
    source = name_map if isinstance(name_map, (str, os.PathLike)) else "name map"
    labels, name_map = labels_and_map(labels, name_map)
    meshes = as_meshes(reconstruction)
    wanted = [name for name in name_map if name in meshes]
    if not wanted:
        raise InputError(source, f"none of its structures is among the reconstruction's "
                                 f"({len(meshes)} structures, e.g. {sorted(meshes)[:5]})")
    masks = {name: voxelize(meshes[name][0], labels.affine, labels.shape, centres=True)
             for name in wanted}
    truth = {name: np.isin(labels.data, name_map[name]) for name in wanted}
    # a structure neither the labels nor the reconstruction has on the labels' grid (outside
    # their field of view) says nothing: it is not scored (Dice would call it a perfect 1)
    outside = tuple(n for n in wanted if not masks[n].any() and not truth[n].any())
    wanted = [n for n in wanted if n not in outside]
    spacing = voxel_spacing(labels.affine)
    metrics = {n: compare_masks(masks[n], truth[n], spacing) for n in wanted}
    per_slice = {n: per_slice_metrics(masks[n], truth[n], labels.affine) for n in wanted}
    with np.errstate(all="ignore"):
        mean = {c: float(np.nanmean([m[c] for m in metrics.values()]))
                if any(np.isfinite(m[c]) for m in metrics.values()) else float("nan")
                for c in ("dice", "assd_mm", "hd95_mm", "centroid_distance_mm")}
    return Comparison(metrics, per_slice, mean, {n: name_map[n] for n in wanted}, labels,
                      {n: meshes[n] for n in wanted}, outside)


def labels_and_map(labels: LabelVolume | str | os.PathLike,
                   name_map: Mapping[str, list] | str | os.PathLike
                   ) -> tuple[LabelVolume, dict[str, list[int]]]:
    """A label map (read when a path) and a name map resolved against it: structure -> label
    ids (names given resolved through the labels' names; a path read by
    :func:`load_name_map`)."""
    source = name_map if isinstance(name_map, (str, os.PathLike)) else "name map"
    if isinstance(labels, (str, os.PathLike)):
        labels = load_labels(labels)
    if isinstance(name_map, (str, os.PathLike)):
        return labels, load_name_map(name_map, labels)
    return labels, _resolve_names(name_map, labels, source)


def as_meshes(reconstruction) -> dict[str, tuple[Surface, str]]:
    """``{name: (surface, tissue class)}`` from a result (its transferred structures), an
    anatomy, or a mapping of name to a Structure, a Surface (class from the name) or
    ``(Surface, class)``."""
    if reconstruction is None:
        return {}
    if isinstance(reconstruction, PipelineResult):
        if reconstruction.anatomy is None:
            raise ValueError("this result holds no transferred anatomy to compare (a fat map "
                             "only): run it with a reference that has structures")
        reconstruction = reconstruction.anatomy
    if isinstance(reconstruction, ReferenceAnatomy):
        reconstruction = {s.name: s for s in reconstruction.structures}
    out = {}
    for name, item in reconstruction.items():
        if isinstance(item, tuple):
            out[name] = item
        elif isinstance(item, Surface):
            out[name] = (item, tissue_class_of(name))
        else:                                  # a Structure
            out[name] = (item.mesh, item.tissue_class)
    return out


def _resolve_names(table: Mapping, labels: LabelVolume | None, source
                   ) -> dict[str, list[int]]:
    by_name = {} if labels is None else {n: i for i, n in labels.names.items()}
    out = {}
    for name, value in table.items():
        ids = []
        for item in value if isinstance(value, (list, tuple)) else [value]:
            if isinstance(item, bool):
                raise InputError(source, f"structure {name!r}: {item!r} is not a label")
            if isinstance(item, (int, np.integer)):
                ids.append(int(item))
            elif isinstance(item, str) and item in by_name:
                ids.append(int(by_name[item]))
            elif isinstance(item, str):
                raise InputError(source, f"structure {name!r}: no label named {item!r} in the "
                                         f"label map")
            else:
                raise InputError(source, f"structure {name!r}: {item!r} is not a label id or "
                                         f"name")
        out[str(name)] = ids
    return out


def load_name_map(path: str | os.PathLike, labels: LabelVolume | None = None
                  ) -> dict[str, list[int]]:
    """Read a name map: YAML with a ``structures:`` mapping of reconstructed structure name to
    the label ids (integers) or label names (resolved through ``labels``' names) of the
    reference segmentation it is compared with."""
    return _resolve_names(_name_table(path), labels, path)


def check_name_map(path: str | os.PathLike) -> None:
    """Refuse, naming the file, a name map that no label map could make sense of (not YAML,
    no ``structures:`` mapping, entries that are neither label ids nor names), before the
    label maps it will be read against are known."""
    for name, value in _name_table(path).items():
        for item in value if isinstance(value, list) else [value]:
            if isinstance(item, bool) or not isinstance(item, (int, str)):
                raise InputError(path, f"structure {name!r}: {item!r} is not a label id or "
                                       f"name")


def _name_table(path: str | os.PathLike) -> dict:
    path = Path(path)
    table = load_config(path, sections=("structures", "labels")).get("structures")
    if not table:
        raise InputError(path, "a name map needs a 'structures:' mapping of structure name to "
                               "label ids or names")
    return table


def compare_labels(reconstruction: Mapping[str, NDArray], reference: LabelVolume,
                   name_map: Mapping[str, list[int]]) -> dict[str, dict]:
    """Per structure of ``name_map`` found in ``reconstruction`` (masks on ``reference``'s
    grid), the metrics of :func:`~.metrics.compare_masks` against the union of its label ids.
    """
    spacing = voxel_spacing(reference.affine)
    out = {}
    for name, ids in name_map.items():
        if name not in reconstruction:
            continue
        out[name] = compare_masks(reconstruction[name], np.isin(reference.data, ids), spacing)
    return out



#: the per-structure figures of a cohort's table: key of ``Comparison.metrics``, heading, scale
#: and format of a cell
COHORT_COLUMNS = (("dice", "Dice", 1.0, "{:.3f}"),
                  ("assd_mm", "mean surface distance (mm)", 1.0, "{:.1f}"),
                  ("centroid_distance_mm", "centroid distance (mm)", 1.0, "{:.1f}"),
                  ("volume_difference_rel", "volume difference, (reconstruction - labels) / "
                   "labels (%)", 100.0, "{:+.0f}"))


def cohort_rows(comparisons: Mapping[str, Comparison]) -> list[dict]:
    """One row per subject and structure of a cohort's comparisons (``{subject: Comparison}``):
    ``subject``, ``structure`` and the figures of :data:`COHORT_COLUMNS` (for a CSV or a
    DataFrame: ``pandas.DataFrame(cohort_rows(c))``)."""
    return [{"subject": subject, "structure": name,
             **{key: float(m.get(key, np.nan)) for key, *_ in COHORT_COLUMNS}}
            for subject, comparison in comparisons.items()
            for name, m in comparison.metrics.items()]


def cohort_table(comparisons: Mapping[str, Comparison]) -> str:
    """A cohort's comparisons (``{subject: Comparison}``) as text: for each figure of
    :data:`COHORT_COLUMNS` (Dice, mean surface distance, centroid distance, volume
    difference) a table of subjects by structures with each subject's mean, then per structure
    the median, the least and the most over the subjects. A structure a subject's comparison
    did not score (outside its labels' field of view) reads ``n/a``."""
    rows = cohort_rows(comparisons)
    if not rows:
        return "(no comparisons)"
    structures = list(dict.fromkeys(r["structure"] for r in rows))
    by = {(r["subject"], r["structure"]): r for r in rows}
    width = max(10, *(len(s) + 2 for s in structures))
    first = max(8, *(len(str(s)) + 2 for s in comparisons))
    out = []
    for key, heading, scale, fmt in COHORT_COLUMNS:
        def cell(v):
            return f"{fmt.format(v) if np.isfinite(v) else 'n/a':>{width}s}"

        def table_row(label, values):
            return f"{str(label):{first}s}" + "".join(cell(v) for v in values)

        out += [heading, table_row("subject", []) + "".join(f"{s:>{width}s}" for s in
                                                             (*structures, "mean"))]
        grid = np.array([[by[(subject, s)][key] * scale if (subject, s) in by else np.nan
                          for s in structures] for subject in comparisons])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)     # all-NaN columns: n/a
            for subject, values in zip(comparisons, grid):
                out.append(table_row(subject, [*values, np.nanmean(values)]))
            for label, fn in (("median", np.nanmedian), ("least", np.nanmin),
                              ("most", np.nanmax)):
                out.append(table_row(label, fn(grid, axis=0)))
        out.append("")
    return "\n".join(out).rstrip()

def _axial_axis(affine: NDArray) -> int:
    """The voxel axis closest to the world's superior axis."""
    m = np.asarray(affine, float)[:3, :3]
    return int(np.argmax(np.abs(m[2]) / np.linalg.norm(m, axis=0)))


def per_slice_metrics(a: NDArray[np.bool_], b: NDArray[np.bool_], affine: NDArray) -> dict:
    """Dice and mean symmetric surface distance (mm, 2-D in the slice with its in-plane
    spacing) on every axial slice of the grid where either mask has voxels; the slice's
    height is the world z of its centre. Returns arrays ``z_mm``, ``dice``, ``assd_mm``
    (nan where one of the two is empty on that slice), ``voxels``, ``reference_voxels``."""
    axis = _axial_axis(affine)
    spacing = np.asarray(voxel_spacing(affine))
    a = np.moveaxis(np.asarray(a, bool), axis, -1)
    b = np.moveaxis(np.asarray(b, bool), axis, -1)
    # in the plane, the two masks' box and a voxel around it (the same distances, the
    # slices' transforms on the box alone)
    box = mask_box(a | b, 1)
    if box is not None:
        a, b = a[box[0], box[1]], b[box[0], box[1]]
    in_plane = tuple(spacing[[i for i in range(3) if i != axis]])
    ks = np.flatnonzero((a | b).any(axis=(0, 1)))
    centre = np.zeros(3)
    rows = {"z_mm": [], "dice": [], "assd_mm": [], "voxels": [], "reference_voxels": []}
    cross = ndimage.generate_binary_structure(2, 1)
    for k in ks:
        sa, sb = a[..., k], b[..., k]
        na, nb = int(sa.sum()), int(sb.sum())
        centre[:] = 0
        centre[axis] = k
        rows["z_mm"].append(float((np.asarray(affine)[:3, :3] @ centre + affine[:3, 3])[2]))
        rows["dice"].append(2.0 * int((sa & sb).sum()) / (na + nb))
        if na and nb:
            ea = sa & ~ndimage.binary_erosion(sa, cross, border_value=0)
            eb = sb & ~ndimage.binary_erosion(sb, cross, border_value=0)
            da = ndimage.distance_transform_edt(~eb, sampling=in_plane)[ea]
            db = ndimage.distance_transform_edt(~ea, sampling=in_plane)[eb]
            rows["assd_mm"].append(float((da.sum() + db.sum()) / (da.size + db.size)))
        else:
            rows["assd_mm"].append(float("nan"))
        rows["voxels"].append(na)
        rows["reference_voxels"].append(nb)
    return {k: np.asarray(v) for k, v in rows.items()}


def check_overlap(labels: LabelVolume, image: Volume, labels_source, image_source, *,
                  min_share: float = 0.5) -> float:
    """Refuse labels that cannot be this image's: their grids may differ (voxel size,
    orientation, crop: everything here compares in world coordinates), but at least
    ``min_share`` of the labelled voxels must lie within the image's field of view. Returns
    that share; raises :class:`InputError` naming both files."""
    flat = np.flatnonzero(labels.data)
    if not flat.size:
        raise InputError(labels_source, "holds no labelled voxel")
    flat = flat[:: max(1, flat.size // 200_000)]
    ijk = np.column_stack(np.unravel_index(flat, labels.shape)).astype(float)
    world = ijk @ labels.affine[:3, :3].T + labels.affine[:3, 3]
    inv = np.linalg.inv(image.affine)
    inside = np.all(np.abs(world @ inv[:3, :3].T + inv[:3, 3] - (np.asarray(image.shape[:3])
                                                                 - 1) / 2)
                    <= np.asarray(image.shape[:3]) / 2, axis=1)
    share = float(inside.mean())
    if share < min_share:
        raise InputError(labels_source, f"only {100 * share:.0f}% of its labelled voxels lie "
                                        f"in the field of view of {image_source}: labels of "
                                        f"another scan, or another coordinate frame?")
    return share
