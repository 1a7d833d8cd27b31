"""Validation of a reconstruction (paper, Fig. 9): transferred structures drawn as contours over
the scan's slices, and compared with a reference segmentation, structure by structure and slice
by slice.

Overlays
    :func:`mesh_section` cuts a mesh by a slice's world plane (each triangle crossing it gives a
    segment, in the plane's mm), so contours of meshes land on the scan wherever its grid is
    flipped, oblique or anisotropic: the scan itself is resampled on the same world plane
    (:mod:`.viz.slices`). :func:`plot_overlay` draws one slice with mesh contours (solid) and
    label-map contours (dashed) coloured by tissue class after the paper's Fig. 9, a legend and
    the orientation letters, in radiological or neurological convention; :func:`plot_montage`
    many slices; :func:`slice_viewer` a slider over slices in a notebook (a montage where
    ipywidgets is not installed).

Comparison
    :func:`compare_labels` gives per structure the metrics of :mod:`.metrics` (Dice, mean
    symmetric surface distance, Hausdorff 95, volume difference); :func:`per_slice_metrics`
    the same Dice and surface distance on each axial slice, in 2-D with the slice's in-plane
    spacing, plotted by :func:`plot_per_slice` against the slice's height. A name map
    (:func:`load_name_map`, ``sample_configs/validate_map_*.yaml``) says which label ids of the
    reference segmentation each reconstructed structure is compared with.

:func:`validate_result` reads a ``mri-anatomy transfer`` output folder and writes
``report.html``, ``metrics.csv``, ``per_slice.csv`` and ``metrics.json``.
"""

from __future__ import annotations

import base64
import html
import io
import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from .errors import InputError, MissingInputError
from .metrics import compare_masks, voxel_spacing
from .surface import Surface
from .tissue_classes import CLASS_COLORS, tissue_class_of
from .viz.slices import (VIEWS, display_window, draw_label_contours, make_plane, panel_grid,
                         plot_slice)
from .volume import LabelVolume, Volume

__all__ = ["check_overlap", "compare_labels", "load_name_map", "mesh_section", "per_slice_metrics",
           "plot_montage", "plot_overlay", "plot_per_slice", "slice_viewer", "validate_result"]

_FIXED = {"axial": 2, "coronal": 1, "sagittal": 0}


# =============================================================================================
# overlays
# =============================================================================================
def mesh_section(surface: Surface, plane) -> NDArray:
    """The segments where ``surface`` crosses a slice's world plane, (M, 2, 2): for each
    segment its two ends as (u, v) in the plane's mm (its image columns' and rows' world
    coordinates). A vertex exactly on the plane counts as above it, so no segment is doubled.
    """
    axis = _FIXED[plane.view]
    p = surface.points_ras_mm
    f = surface.faces
    if not len(f):
        return np.zeros((0, 2, 2))
    side = p[:, axis] >= plane.position_mm
    s = side[f]
    crossing = s.any(axis=1) & ~s.all(axis=1)
    tri = f[crossing]
    st = s[crossing]
    # the odd vertex out of each crossing triangle, and the two others
    lone = np.where(st.sum(axis=1) == 1, np.argmax(st, axis=1), np.argmin(st, axis=1))
    rows = np.arange(len(tri))
    a = tri[rows, lone]
    b = tri[rows, (lone + 1) % 3]
    c = tri[rows, (lone + 2) % 3]

    def cut(i, j):
        di = p[i, axis] - plane.position_mm
        dj = p[j, axis] - plane.position_mm
        t = di / np.where(di == dj, 1.0, di - dj)
        q = p[i] + t[:, None] * (p[j] - p[i])
        return q[:, [plane.u_axis, plane.v_axis]]

    return np.stack([cut(a, b), cut(a, c)], axis=1)


def _as_meshes(meshes) -> dict[str, tuple[Surface, str]]:
    """``{name: (surface, tissue class)}`` from Structures, Surfaces or (surface, class)."""
    out = {}
    for name, item in (meshes or {}).items():
        if isinstance(item, tuple):
            out[name] = item
        elif isinstance(item, Surface):
            out[name] = (item, tissue_class_of(name))
        else:                                 # a reference Structure
            out[name] = (item.mesh, item.tissue_class)
    return out


def plot_overlay(ax, volume: Volume, view: str = "axial", *, position_mm: float | None = None,
                 meshes=None, labels: LabelVolume | None = None, label_ids=None,
                 convention: str = "radiological", window=None, linewidth: float = 1.2,
                 title: str | None = None) -> set[str]:
    """One slice of ``volume`` with the contours of ``meshes`` (solid; a mapping of name to a
    Structure, a Surface or ``(Surface, tissue class)``) and of ``labels`` (dashed), coloured
    by tissue class. Returns the tissue classes drawn."""
    from matplotlib.collections import LineCollection

    drawn = plot_slice(ax, volume, view, position_mm=position_mm, convention=convention,
                       window=window, title=title)
    plane = make_plane(volume, view, position_mm=position_mm, convention=convention)
    if labels is not None:
        drawn |= draw_label_contours(ax, labels, plane, label_ids=label_ids,
                                     linewidth=0.8 * linewidth, linestyle=(0, (3, 2)))
    for _, (mesh, cls) in _as_meshes(meshes).items():
        seg = mesh_section(mesh, plane)
        if len(seg):
            colour = CLASS_COLORS.get(cls, CLASS_COLORS["other"])
            ax.add_collection(LineCollection(seg, colors=colour, linewidths=linewidth))
            drawn.add(cls)
    return drawn


def _legend(fig, drawn: set[str], *, meshes: bool, labels: bool):
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=CLASS_COLORS[c], lw=2.5, label=c)
               for c in CLASS_COLORS if c in drawn]
    if meshes:
        handles.append(Line2D([], [], color="white", lw=1.5, label="reconstruction (solid)"))
    if labels:
        handles.append(Line2D([], [], color="white", lw=1.2, ls=(0, (3, 2)),
                              label="reference labels (dashed)"))
    if handles:
        fig.legend(handles=handles, loc="outside right center", title="contours",
                   facecolor="#222222", labelcolor="white", title_fontproperties={"size": 10})


def _positions(volume: Volume, view: str, n: int, within: NDArray | None = None) -> list:
    corners = volume.corners_ras()
    axis = _FIXED[view]
    lo, hi = corners[:, axis].min(), corners[:, axis].max()
    if within is not None and len(within):
        lo, hi = max(lo, within[:, axis].min()), min(hi, within[:, axis].max())
    return list(lo + (hi - lo) * (np.arange(n) + 0.5) / n)


def plot_montage(volume: Volume, view: str = "axial", *, n: int = 9, positions=None,
                 meshes=None, labels: LabelVolume | None = None, label_ids=None,
                 convention: str = "radiological", ncols: int = 3, panel_size=(4.6, 4.6),
                 title: str | None = None):
    """A figure of ``n`` slices of ``view`` evenly through the reconstruction's extent (the
    meshes' when given, else the volume's), or at ``positions`` (mm), with a legend."""

    if view not in VIEWS:
        raise ValueError(f"view must be one of {VIEWS}, got {view!r}")
    m = _as_meshes(meshes)
    if positions is None:
        pts = np.vstack([s.points_ras_mm for s, _ in m.values()]) if m else None
        positions = _positions(volume, view, n, pts)
    positions = list(positions)
    fig, axes = panel_grid(len(positions), ncols=ncols, panel_size=panel_size,
                           legend_width=2.2)
    window = display_window(volume)
    drawn = set()
    for ax, pos in zip(axes, positions):
        drawn |= plot_overlay(ax, volume, view, position_mm=pos, meshes=m, labels=labels,
                              label_ids=label_ids, convention=convention, window=window)
    _legend(fig, drawn, meshes=bool(m), labels=labels is not None)
    side = "patient's right on the left" if convention == "radiological" else \
        "patient's right on the right"
    fig.suptitle(f"{title + ' - ' if title else ''}{convention} convention ({side})")
    return fig


def slice_viewer(volume: Volume, view: str = "axial", *, meshes=None,
                 labels: LabelVolume | None = None, label_ids=None,
                 convention: str = "radiological", n_static: int = 6):
    """In a notebook, a slider over the slices of ``view`` with the contours drawn; where
    ipywidgets is not installed, a static montage of ``n_static`` slices (returned)."""
    import matplotlib.pyplot as plt

    try:
        import ipywidgets as widgets
    except ImportError:
        return plot_montage(volume, view, n=n_static, meshes=meshes, labels=labels,
                            label_ids=label_ids, convention=convention)
    m = _as_meshes(meshes)
    axis = _FIXED[view]
    corners = volume.corners_ras()
    lo, hi = float(corners[:, axis].min()), float(corners[:, axis].max())
    step = float(min(volume.spacing))
    window = display_window(volume)
    out = widgets.Output()

    def show(position_mm):
        with out:
            out.clear_output(wait=True)
            fig, ax = plt.subplots(figsize=(7.5, 6.5), constrained_layout=True)
            drawn = plot_overlay(ax, volume, view, position_mm=position_mm, meshes=m,
                                 labels=labels, label_ids=label_ids, convention=convention,
                                 window=window)
            _legend(fig, drawn, meshes=bool(m), labels=labels is not None)
            plt.show()

    slider = widgets.FloatSlider(value=0.5 * (lo + hi), min=lo, max=hi, step=step,
                                 description=f"{'zyx'[2 - axis]} (mm)", continuous_update=False)
    slider.observe(lambda change: show(change["new"]), names="value")
    show(slider.value)
    return widgets.VBox([slider, out])


# =============================================================================================
# comparison
# =============================================================================================
def load_name_map(path: str | os.PathLike, labels: LabelVolume | None = None
                  ) -> dict[str, list[int]]:
    """Read a name map: YAML with a ``structures:`` mapping of reconstructed structure name to
    the label ids (integers) or label names (resolved through ``labels``' names) of the
    reference segmentation it is compared with."""
    from .config import load_config

    path = Path(path)
    config = load_config(path, sections=("structures", "labels"))
    table = config.get("structures")
    if not table:
        raise InputError(path, "a name map needs a 'structures:' mapping of structure name to "
                               "label ids or names")
    by_name = {} if labels is None else {n: i for i, n in labels.names.items()}
    out = {}
    for name, value in table.items():
        items = value if isinstance(value, list) else [value]
        ids = []
        for item in items:
            if isinstance(item, bool):
                raise InputError(path, f"structure {name!r}: {item!r} is not a label")
            if isinstance(item, int):
                ids.append(int(item))
            elif isinstance(item, str) and item in by_name:
                ids.append(int(by_name[item]))
            elif isinstance(item, str):
                raise InputError(path, f"structure {name!r}: no label named {item!r} in the "
                                       f"label map")
            else:
                raise InputError(path, f"structure {name!r}: {item!r} is not a label id or name")
        out[str(name)] = ids
    return out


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


def _axial_axis(affine: NDArray) -> int:
    """The voxel axis closest to the world's superior axis."""
    m = np.asarray(affine, float)[:3, :3]
    return int(np.argmax(np.abs(m[2]) / np.linalg.norm(m, axis=0)))


def per_slice_metrics(a: NDArray[np.bool_], b: NDArray[np.bool_], affine: NDArray) -> dict:
    """Dice and mean symmetric surface distance (mm, 2-D in the slice with its in-plane
    spacing) on every axial slice of the grid where either mask has voxels; the slice's
    height is the world z of its centre. Returns arrays ``z_mm``, ``dice``, ``assd_mm``
    (nan where one of the two is empty on that slice), ``voxels``, ``reference_voxels``."""
    from scipy import ndimage

    axis = _axial_axis(affine)
    spacing = np.asarray(voxel_spacing(affine))
    a = np.moveaxis(np.asarray(a, bool), axis, -1)
    b = np.moveaxis(np.asarray(b, bool), axis, -1)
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


def plot_per_slice(per_slice: Mapping[str, Mapping], *, title: str | None = None):
    """Dice and surface distance against the slice's height, one line per structure, so that
    one sees where a reconstruction drifts."""
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(13, 5.5), sharey=True,
                                      constrained_layout=True)
    cmap = plt.get_cmap("tab20")
    for i, (name, rows) in enumerate(per_slice.items()):
        colour = cmap(i % 20)
        left.plot(rows["dice"], rows["z_mm"], color=colour, lw=1.3, label=name)
        right.plot(rows["assd_mm"], rows["z_mm"], color=colour, lw=1.3)
    left.set_xlim(0, 1)
    left.set_xlabel("Dice per slice")
    right.set_xlabel("mean surface distance per slice (mm)")
    left.set_ylabel("slice height z (mm, RAS; superior up)")
    for ax in (left, right):
        ax.grid(alpha=0.3)
    if per_slice:
        fig.legend(loc="outside right center", fontsize=8, title="structure")
    fig.suptitle(title or "slice by slice")
    return fig


# =============================================================================================
# the command
# =============================================================================================
def _png(fig) -> bytes:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80)
    plt.close(fig)
    return buf.getvalue()


def _fmt(v) -> str:
    return "" if v is None or (isinstance(v, float) and not np.isfinite(v)) else \
        (f"{v:.3f}" if isinstance(v, float) else str(v))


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


def validate_result(result_dir: str | os.PathLike, labels_path: str | os.PathLike,
                    map_path: str | os.PathLike, out_dir: str | os.PathLike, *,
                    image_path: str | os.PathLike | None = None,
                    convention: str = "radiological", command: list[str] | None = None
                    ) -> dict[str, Path]:
    """Compare a transfer's structures (``result_dir/meshes/*.vtp``) with a reference
    segmentation and write ``report.html`` (overlays, per-slice plots, tables),
    ``metrics.csv``, ``per_slice.csv`` and ``metrics.json`` (written last, with provenance).

    The meshes are voxelised on the reference segmentation's grid. The overlays are drawn on
    ``image_path`` when given, else on the scan the transfer recorded as its input when it
    still exists, else on the segmentation itself.
    """
    import json

    from .io import atomic_files, load_labels, load_surface, load_volume, write_json, write_text
    from .mesh_ops import voxelize
    from .provenance import provenance

    result_dir, out = Path(result_dir), Path(out_dir)
    record_path = result_dir / "transfer.json"
    if not record_path.exists():
        raise MissingInputError(record_path, "not a transfer output folder (no transfer.json)")
    try:
        record = json.loads(record_path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise InputError(record_path, f"cannot read it: {err}") from err
    labels = load_labels(labels_path)
    name_map = load_name_map(map_path, labels)
    meshes, masks = {}, {}
    for name in name_map:
        path = result_dir / "meshes" / f"{name}.vtp"
        if path.exists():
            mesh = load_surface(path)
            meshes[name] = (mesh, tissue_class_of(name))
            masks[name] = voxelize(mesh, labels.affine, labels.shape, centres=True)
    if not meshes:
        raise InputError(map_path, f"none of its structures is among the meshes of "
                                   f"{result_dir / 'meshes'}")
    metrics = compare_labels(masks, labels, name_map)
    slices = {name: per_slice_metrics(masks[name], np.isin(labels.data, name_map[name]),
                                      labels.affine) for name in metrics}
    image = None
    candidates = [image_path] if image_path else [
        i.get("path") for i in record.get("provenance", {}).get("inputs", [])]
    for c in candidates:
        if c and Path(c).exists():
            try:
                image = load_volume(c)
                check_overlap(labels, image, labels_path, c)
                break
            except InputError:
                image = None
                if image_path:
                    raise
    backdrop = image if image is not None and image.data.ndim == 3 else \
        Volume(labels.data.astype(np.float32), labels.affine)
    ids = sorted({i for name in metrics for i in name_map[name]})
    figs = {
        "axial": plot_montage(backdrop, "axial", n=9, meshes=meshes, labels=labels,
                              label_ids=ids, convention=convention, title="axial slices"),
        "coronal": plot_montage(backdrop, "coronal", n=3, meshes=meshes, labels=labels,
                                label_ids=ids, convention=convention, title="coronal slices"),
        "per_slice": plot_per_slice(slices, title="Dice and surface distance by slice height"),
    }
    pngs = {k: _png(f) for k, f in figs.items()}
    try:  # a 3-D view of the reconstruction, off screen; the report stands without it
        from PIL import Image

        from .viz.render3d import render_surfaces

        rgb = render_surfaces({n: m for n, (m, _) in meshes.items()},
                              classes={n: c for n, (_, c) in meshes.items()},
                              window_size=(700, 800), title="reconstruction, anterior view")
        buf = io.BytesIO()
        Image.fromarray(rgb).save(buf, format="PNG")
        pngs["render3d"] = buf.getvalue()
    except Exception:  # noqa: BLE001 — no OpenGL here: no 3-D view, said in the report
        pass
    columns = ["dice", "assd_mm", "hd95_mm", "volume_ml", "reference_volume_ml",
               "volume_difference_ml", "volume_difference_rel"]
    csv = ["structure," + ",".join(columns)]
    csv += [name + "," + ",".join(_fmt(m[c]) for c in columns) for name, m in metrics.items()]
    slice_csv = ["structure,z_mm,dice,assd_mm,voxels,reference_voxels"]
    for name, rows in slices.items():
        for j in range(len(rows["z_mm"])):
            slice_csv.append(f"{name},{rows['z_mm'][j]:.2f},{_fmt(float(rows['dice'][j]))},"
                             f"{_fmt(float(rows['assd_mm'][j]))},{rows['voxels'][j]},"
                             f"{rows['reference_voxels'][j]}")
    means = {c: float(np.nanmean([m[c] for m in metrics.values()])) for c in
             ("dice", "assd_mm", "hd95_mm")}
    report = _html(metrics, means, columns, pngs, result_dir, labels_path, convention)
    files = {}
    (out / "metrics.json").unlink(missing_ok=True)  # a failed rerun leaves no stale record
    with atomic_files(out, last=("metrics.json",)) as tmp:
        write_text(tmp / "metrics.csv", "\n".join(csv) + "\n")
        write_text(tmp / "per_slice.csv", "\n".join(slice_csv) + "\n")
        write_text(tmp / "report.html", report)
        for k, data in pngs.items():
            (tmp / f"{k}.png").write_bytes(data)
        write_json(tmp / "metrics.json", {
            "structures": metrics, "mean": means,
            "definitions": "see mri_anatomy.metrics: Dice, ASSD pooled over both surfaces' "
                           "voxels, Hausdorff 95 = larger directed 95th percentile, mm",
            "provenance": provenance(parameters={"convention": convention,
                                                 "name_map": name_map},
                                     inputs=[p for p in (labels_path, map_path, record_path,
                                                         image_path) if p],
                                     command=command, step="validate"),
        })
    files.update({k: out / n for k, n in (("report", "report.html"), ("csv", "metrics.csv"),
                                          ("per_slice", "per_slice.csv"),
                                          ("record", "metrics.json"))})
    return files


def _html(metrics, means, columns, pngs, result_dir, labels_path, convention) -> str:
    def img(key, alt):
        data = base64.b64encode(pngs[key]).decode()
        return f'<img alt="{alt}" src="data:image/png;base64,{data}" style="max-width:100%">'

    head = "".join(f"<th>{html.escape(c)}</th>" for c in ["structure"] + columns)
    body = "".join(
        "<tr><td>" + html.escape(name) + "</td>"
        + "".join(f"<td>{_fmt(m[c])}</td>" for c in columns) + "</tr>"
        for name, m in metrics.items())
    mean_row = ("<tr><th>mean</th>" + "".join(
        f"<th>{_fmt(means.get(c))}</th>" for c in columns) + "</tr>")
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>mri_anatomy validation</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:1400px}}
table{{border-collapse:collapse}}td,th{{border:1px solid #bbb;padding:3px 8px;text-align:right}}
td:first-child{{text-align:left}}</style></head><body>
<h1>Reconstruction against the reference segmentation</h1>
<p>Transfer: <code>{html.escape(str(result_dir))}</code>; labels:
<code>{html.escape(str(labels_path))}</code>. Distances in mm; volumes in mL; Dice and
surface distances as defined in <code>mri_anatomy.metrics</code>. Slices in {convention}
convention; solid contours: reconstruction, dashed: reference labels.</p>
<h2>Per structure</h2><table><tr>{head}</tr>{body}{mean_row}</table>
<h2>Slice by slice</h2>{img("per_slice", "per-slice Dice and surface distance")}
<h2>Axial slices</h2>{img("axial", "axial overlays")}
<h2>Coronal slices</h2>{img("coronal", "coronal overlays")}
<h2>3-D view</h2>{img("render3d", "3-D view") if "render3d" in pngs else
                  "<p>(not rendered: no off-screen OpenGL on this machine)</p>"}
</body></html>
"""
