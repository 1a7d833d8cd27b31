"""The pictures of a result and of a comparison, as the files a result folder holds: PNG bytes
by file name, and the validation report's HTML page. The writers (:mod:`mri_anatomy.io`) take
them as bytes; nothing here computes a figure the numbers do not already hold."""

from __future__ import annotations

import base64
import html
import io
from collections.abc import Mapping

import matplotlib.pyplot as plt
import numpy as np
from PIL import Image

from ..result import Comparison, FatEditResult, PipelineResult
from ..volume import Volume
from .fatmaps import plot_fatmap
from .overlays import (
    legend,
    plot_montage,
    plot_overlay,
    plot_per_slice,
    plot_transfer,
    slice_positions,
)
from .render3d import render_surfaces
from .slices import display_window, panel_grid, plot_thickness

__all__ = ["comparison_figures", "fat_edit_figures", "figure_png", "plot_comparison",
           "report_html", "result_figures"]


def figure_png(fig, *, dpi: int = 90) -> bytes:
    """A Matplotlib figure as PNG bytes; the figure is closed."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    return buf.getvalue()


def result_figures(result: PipelineResult, *, title: str | None = None) -> dict[str, bytes]:
    """The pictures of a result: ``fatmap_slices.png`` (the scan with its fat coloured by
    thickness), ``fatmap.png`` (the (u,v) map; ``skinmap.png``, its skin, where the skin was
    read on the image), ``placement.png`` (the placed reference's
    classes on the scan, the reference drawn in its contrast, the score along the height)
    and ``transfer_slices.png`` (the transferred
    structures, the registered and the eroded skin on the scan), those the result has;
    ``title`` names the subject (a file, a subject id)."""
    out = {}
    scan = result.scan
    of = f" of {title}" if title else ""
    if scan is not None and result.tissue_labels is not None and result.thickness is not None:
        out["fatmap_slices.png"] = figure_png(plot_thickness(
            scan, result.tissue_labels, result.thickness, title=f"fat thickness{of}"))
    if result.fatmap is not None:
        out["fatmap.png"] = figure_png(plot_fatmap(
            result.fatmap, title=f"fat thickness{of} on {result.reference}'s (u,v) (dimmed: "
                                 f"filled in, not measured)"), dpi=100)
        if result.fatmap.skin_mm is not None:
            out["skinmap.png"] = figure_png(plot_fatmap(
                result.fatmap, layer="skin", title=f"skin thickness{of} read on the image, on "
                f"{result.reference}'s (u,v) (dimmed: filled in, not measured)"), dpi=100)
    if scan is not None and result.placement is not None and \
            result.placement.reference is not None:
        from .placement import plot_placement

        out["placement.png"] = figure_png(plot_placement(
            scan, result.placement.reference, result.placement,
            title=f"placement of {result.reference}{' on ' + title if title else ''}"), dpi=70)
    if scan is not None and result.anatomy is not None:
        out["transfer_slices.png"] = figure_png(plot_transfer(
            scan, result.anatomy.structures, registered_skin=result.registered_skin,
            eroded_skin=result.eroded_skin, title=title or result.reference))
    return out


def fat_edit_figures(edit: FatEditResult) -> dict[str, bytes]:
    """The pictures of a fat edit: ``fatmap.png`` and ``skin_thickness.png`` (the skin
    coloured by the fat, off screen; where OpenGL is missing, ``skin_thickness.txt`` says
    why: a picture must not lose the map)."""
    out = {"fatmap.png": figure_png(plot_fatmap(edit.fatmap, title="edited fat map"),
                                    dpi=100)}
    try:
        rgb = render_surfaces({"skin": edit.skin}, opacity={"skin": 1.0},
                              scalars="thickness_mm",
                              title="fat thickness (mm) set by the editor")
        buf = io.BytesIO()
        Image.fromarray(rgb).save(buf, format="PNG")
        out["skin_thickness.png"] = buf.getvalue()
    except Exception as err:  # noqa: BLE001 - no OpenGL here
        out["skin_thickness.txt"] = f"3-D view not rendered: {err}\n".encode()
    return out


def _label_classes(comparison: Comparison) -> dict[str, str]:
    """Each compared label's tissue class, from the structure it is compared with (a label map
    may name its labels ``label_5`` only)."""
    names = comparison.labels.names if comparison.labels is not None else {}
    return {names.get(i, f"label_{i}"): comparison.meshes[s][1]
            for s, ids in comparison.name_map.items() if s in comparison.meshes for i in ids}


def plot_comparison(comparison: Comparison, volume: Volume | None = None, *,
                    view: str = "axial", n: int = 5, convention: str = "radiological",
                    title: str | None = None):
    """A comparison slice by slice, in one figure: ``n`` slices of ``view`` with the
    reconstruction's contours (solid) and the labels' (dashed) on ``volume`` (default: the
    label map), and a last panel with each structure's Dice against the slice's height.
    ``title`` (a subject's name, say) heads the figure's own."""
    labels = comparison.labels
    if labels is None:
        raise ValueError("this comparison was read from a folder: it holds no label map to draw")
    backdrop = volume if volume is not None else Volume(labels.data.astype(np.float32),
                                                        labels.affine)
    ids = sorted({i for name in comparison.metrics for i in comparison.name_map[name]})
    meshes = dict(comparison.meshes)
    pts = np.vstack([m.points_ras_mm for m, _ in meshes.values()])
    positions = slice_positions(backdrop, view, n, pts)
    fig, axes = panel_grid(n + 1, ncols=3, panel_size=(4.6, 4.6), legend_width=2.2)
    window = display_window(backdrop)
    drawn = set()
    classes = _label_classes(comparison)
    for ax, pos in zip(axes[:-1], positions):
        drawn |= plot_overlay(ax, backdrop, view, position_mm=pos, meshes=meshes, labels=labels,
                              label_ids=ids, convention=convention, window=window,
                              label_classes=classes)
    ax = axes[-1]
    cmap = plt.get_cmap("tab20")
    for i, (name, rows) in enumerate(comparison.per_slice.items()):
        ax.plot(rows["dice"], rows["z_mm"], color=cmap(i % 20), lw=1.2, label=name)
    ax.set_xlim(0, 1)
    ax.set_xlabel("Dice per slice")
    ax.set_ylabel("slice height z (mm, RAS)")
    ax.grid(alpha=0.3)
    ax.set_title("Dice by slice height")
    if len(comparison.per_slice) <= 24:
        ax.legend(fontsize=6 if len(comparison.per_slice) > 8 else 7, loc="lower left",
                  ncol=1 if len(comparison.per_slice) <= 8 else 2, framealpha=0.8)
    legend(fig, drawn, meshes=True, labels=True)
    fig.suptitle(f"{title + ': ' if title else ''}"
                 f"reconstruction (solid) against the labels (dashed): mean Dice "
                 f"{comparison.mean.get('dice', float('nan')):.2f}, mean surface distance "
                 f"{comparison.mean.get('assd_mm', float('nan')):.1f} mm; {convention} "
                 f"convention")
    return fig


def comparison_figures(comparison: Comparison, backdrop: Volume | None = None, *,
                       convention: str = "radiological", source: str = "",
                       labels_source: str = "", render3d: bool = True) -> dict[str, bytes]:
    """The validation report's files: ``axial.png``, ``coronal.png`` (overlays: solid the
    reconstruction, dashed the labels), ``per_slice.png``, ``render3d.png`` (off screen, when
    OpenGL is there) and ``report.html`` (all of them, with the tables). ``backdrop`` is the
    scan to draw on (default: the label map itself)."""
    labels = comparison.labels
    if backdrop is None or backdrop.data.ndim != 3:
        backdrop = Volume(labels.data.astype(np.float32), labels.affine)
    meshes = dict(comparison.meshes)
    ids = sorted({i for name in comparison.metrics for i in comparison.name_map[name]})
    classes = _label_classes(comparison)
    pngs = {
        "axial.png": figure_png(plot_montage(backdrop, "axial", n=9, meshes=meshes,
                                             labels=labels, label_ids=ids,
                                             convention=convention, title="axial slices",
                                             label_classes=classes), dpi=80),
        "coronal.png": figure_png(plot_montage(backdrop, "coronal", n=3, meshes=meshes,
                                               labels=labels, label_ids=ids,
                                               convention=convention, title="coronal slices",
                                               label_classes=classes), dpi=80),
        "per_slice.png": figure_png(plot_per_slice(
            comparison.per_slice, title="Dice and surface distance by slice height"), dpi=80),
    }
    if render3d:
        try:  # a 3-D view of the reconstruction, off screen; the report stands without it
            rgb = render_surfaces({n: m for n, (m, _) in meshes.items()},
                                  classes={n: c for n, (_, c) in meshes.items()},
                                  window_size=(700, 800),
                                  title="reconstruction, anterior view")
            buf = io.BytesIO()
            Image.fromarray(rgb).save(buf, format="PNG")
            pngs["render3d.png"] = buf.getvalue()
        except Exception:  # noqa: BLE001 - no OpenGL here: no 3-D view, said in the report
            pass
    pngs["report.html"] = report_html(comparison, pngs, source=source,
                                      labels_source=labels_source,
                                      convention=convention).encode("utf-8")
    return pngs


def _fmt(v) -> str:
    return "" if v is None or (isinstance(v, float) and not np.isfinite(v)) else \
        (f"{v:.3f}" if isinstance(v, float) else str(v))


def report_html(comparison: Comparison, pngs: Mapping[str, bytes], *, source: str = "",
                labels_source: str = "", convention: str = "radiological") -> str:
    """The validation report: the per-structure table and the pictures, one HTML page."""
    def img(key, alt):
        data = base64.b64encode(pngs[key]).decode()
        return f'<img alt="{alt}" src="data:image/png;base64,{data}" style="max-width:100%">'

    columns = Comparison.COLUMNS
    metrics, means = comparison.metrics, comparison.mean
    head = "".join(f"<th>{html.escape(c)}</th>" for c in ["structure", *columns])
    body = "".join(
        "<tr><td>" + html.escape(name) + "</td>"
        + "".join(f"<td>{_fmt(m[c])}</td>" for c in columns) + "</tr>"
        for name, m in metrics.items())
    mean_row = ("<tr><th>mean</th>" + "".join(
        f"<th>{_fmt(means.get(c))}</th>" for c in columns) + "</tr>")
    render = img("render3d.png", "3-D view") if "render3d.png" in pngs else \
        "<p>(not rendered: no off-screen OpenGL on this machine)</p>"
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>mri_anatomy validation</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:1400px}}
table{{border-collapse:collapse}}td,th{{border:1px solid #bbb;padding:3px 8px;text-align:right}}
td:first-child{{text-align:left}}</style></head><body>
<h1>Reconstruction against the reference segmentation</h1>
<p>Transfer: <code>{html.escape(str(source))}</code>; labels:
<code>{html.escape(str(labels_source))}</code>. Distances in mm; volumes in mL; Dice and
surface distances as defined in <code>mri_anatomy.metrics</code>. Slices in {convention}
convention; solid contours: reconstruction, dashed: reference labels.</p>
<h2>Per structure</h2><table><tr>{head}</tr>{body}{mean_row}</table>
<h2>Slice by slice</h2>{img("per_slice.png", "per-slice Dice and surface distance")}
<h2>Axial slices</h2>{img("axial.png", "axial overlays")}
<h2>Coronal slices</h2>{img("coronal.png", "coronal overlays")}
<h2>3-D view</h2>{render}
</body></html>
"""
