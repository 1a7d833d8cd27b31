"""Contours of meshes and label maps over a scan's slices (paper, Fig. 9), in world coordinates.

:func:`mesh_section` cuts a mesh by a slice's world plane (each triangle crossing it gives a
segment, in the plane's mm), so contours of meshes land on the scan wherever its grid is flipped,
oblique or anisotropic: the scan itself is resampled on the same world plane (:mod:`.slices`).
:func:`plot_overlay` draws one slice with mesh contours (solid) and label-map contours (dashed)
coloured by tissue class, a legend and the orientation letters, in radiological or neurological
convention; :func:`plot_montage` many slices; :func:`slice_viewer` a slider over slices in a
notebook (a montage where ipywidgets is not installed); :func:`plot_transfer` a transfer's
structures with the registered skin (green) and the eroded skin (beige) as the paper draws them;
:func:`plot_per_slice` the per-slice metrics of a comparison against the slice's height.
"""

from __future__ import annotations

from collections.abc import Mapping

import matplotlib.pyplot as plt
import numpy as np
from matplotlib import patheffects
from matplotlib.lines import Line2D
from numpy.typing import NDArray

from ..progress import in_notebook
from ..surface import Surface
from ..tissue_classes import CLASS_COLORS
from ..validate import as_meshes
from ..volume import LabelVolume, Volume
from .slices import VIEWS, display_window, draw_label_contours, make_plane, panel_grid, plot_slice

__all__ = ["legend", "mesh_section", "plot_montage", "plot_overlay", "plot_per_slice",
           "plot_transfer", "slice_positions", "slice_viewer"]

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


def plot_overlay(ax, volume: Volume, view: str = "axial", *, position_mm: float | None = None,
                 meshes=None, labels: LabelVolume | None = None, label_ids=None,
                 convention: str = "radiological", window=None, linewidth: float = 1.2,
                 title: str | None = None, label_classes=None) -> set[str]:
    """One slice of ``volume`` with the contours of ``meshes`` (solid; a mapping of name to a
    Structure, a Surface or ``(Surface, tissue class)``) and of ``labels`` (dashed), coloured
    by tissue class (a label's from its name, or from ``label_classes``: label name -> class).
    Returns the tissue classes drawn."""
    drawn = plot_slice(ax, volume, view, position_mm=position_mm, convention=convention,
                       window=window, title=title)
    plane = make_plane(volume, view, position_mm=position_mm, convention=convention)
    if labels is not None:
        drawn |= draw_label_contours(ax, labels, plane, label_ids=label_ids,
                                     classes=label_classes, linewidth=0.8 * linewidth,
                                     linestyle=(0, (3, 2)))
    for _, (mesh, cls) in as_meshes(meshes).items():
        seg = mesh_section(mesh, plane)
        if len(seg):
            colour = CLASS_COLORS.get(cls, CLASS_COLORS["other"])
            # one path of NaN-separated segments, not a collection of thousands: the outline
            # is stroked once per structure (ten times faster to draw, the same picture)
            xy = np.concatenate([seg, np.full((len(seg), 1, 2), np.nan)], axis=1).reshape(-1, 2)
            ax.add_line(Line2D(xy[:, 0], xy[:, 1], color=colour, linewidth=linewidth,
                               path_effects=outline(linewidth)))
            drawn.add(cls)
    return drawn


def outline(linewidth: float) -> list:
    """A thin dark edge under a contour, so that a white (bone) or beige line stays readable
    over bright tissue."""
    return [patheffects.Stroke(linewidth=linewidth + 1.0, foreground="black", alpha=0.7),
            patheffects.Normal()]


_SHOWN = {"skin": "registered skin", "eroded": "eroded skin"}


def legend(fig, drawn: set[str], *, meshes: bool, labels: bool):
    """A legend of the tissue classes ``drawn`` and of the line styles, right of the panels."""
    handles = [Line2D([], [], color=CLASS_COLORS[c], lw=2.5, label=_SHOWN.get(c, c))
               for c in CLASS_COLORS if c in drawn]
    if meshes:
        handles.append(Line2D([], [], color="white", lw=1.5, label="reconstruction (solid)"))
    if labels:
        handles.append(Line2D([], [], color="white", lw=1.2, ls=(0, (3, 2)),
                              label="reference labels (dashed)"))
    if handles:
        fig.legend(handles=handles, loc="outside right center", title="contours",
                   facecolor="#222222", labelcolor="white", title_fontproperties={"size": 10})


def slice_positions(volume: Volume, view: str, n: int, within: NDArray | None = None) -> list:
    """``n`` positions (mm) of ``view`` slices evenly through the volume's extent, or through
    the part of it that the points ``within`` (N, 3) span."""
    corners = volume.corners_ras()
    axis = _FIXED[view]
    lo, hi = corners[:, axis].min(), corners[:, axis].max()
    if within is not None and len(within):
        lo, hi = max(lo, within[:, axis].min()), min(hi, within[:, axis].max())
    return list(lo + (hi - lo) * (np.arange(n) + 0.5) / n)


def plot_montage(volume: Volume, view: str = "axial", *, n: int = 9, positions=None,
                 meshes=None, labels: LabelVolume | None = None, label_ids=None,
                 convention: str = "radiological", ncols: int = 3, panel_size=(4.6, 4.6),
                 title: str | None = None, label_classes=None):
    """A figure of ``n`` slices of ``view`` evenly through the reconstruction's extent (the
    meshes' when given, else the volume's), or at ``positions`` (mm), with a legend."""

    if view not in VIEWS:
        raise ValueError(f"view must be one of {VIEWS}, got {view!r}")
    m = as_meshes(meshes)
    if positions is None:
        pts = np.vstack([s.points_ras_mm for s, _ in m.values()]) if m else None
        positions = slice_positions(volume, view, n, pts)
    positions = list(positions)
    fig, axes = panel_grid(len(positions), ncols=ncols, panel_size=panel_size,
                           legend_width=2.2)
    window = display_window(volume)
    drawn = set()
    for ax, pos in zip(axes, positions):
        drawn |= plot_overlay(ax, volume, view, position_mm=pos, meshes=m, labels=labels,
                              label_ids=label_ids, convention=convention, window=window,
                              label_classes=label_classes)
    legend(fig, drawn, meshes=bool(m), labels=labels is not None)
    side = "patient's right on the left" if convention == "radiological" else \
        "patient's right on the right"
    fig.suptitle(f"{title + ' - ' if title else ''}{convention} convention ({side})")
    return fig


def slice_viewer(volume: Volume, view: str = "axial", *, meshes=None,
                 labels: LabelVolume | None = None, label_ids=None,
                 convention: str = "radiological", n_static: int = 6):
    """In a notebook, a slider over the slices of ``view`` with the contours drawn; where
    ipywidgets is not installed, a static montage of ``n_static`` slices (returned; in a
    notebook it is shown once, as the cell's value, not a second time as an open figure)."""
    try:
        import ipywidgets as widgets
    except ImportError:
        fig = plot_montage(volume, view, n=n_static, meshes=meshes, labels=labels,
                           label_ids=label_ids, convention=convention)
        if in_notebook():
            plt.close(fig)
        return fig
    m = as_meshes(meshes)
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
            legend(fig, drawn, meshes=bool(m), labels=labels is not None)
            plt.show()

    slider = widgets.FloatSlider(value=0.5 * (lo + hi), min=lo, max=hi, step=step,
                                 description=f"{'zyx'[2 - axis]} (mm)", continuous_update=False)
    slider.observe(lambda change: show(change["new"]), names="value")
    show(slider.value)
    return widgets.VBox([slider, out])


def plot_per_slice(per_slice: Mapping[str, Mapping], *, title: str | None = None):
    """Dice and surface distance against the slice's height, one line per structure, so that
    one sees where a reconstruction drifts."""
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


def plot_transfer(volume: Volume, structures, *, registered_skin: Surface | None = None,
                  eroded_skin: Surface | None = None, views=None, labels: LabelVolume | None
                  = None, label_ids=None, convention: str = "radiological",
                  title: str | None = None):
    """A transfer on its scan, as the paper's Fig. 9 draws it: each transferred structure's
    contour in its tissue class's colour, the registered reference skin green and the eroded
    skin beige (and, when given, the contours of ``labels``, dashed).

    ``structures`` is a mapping of name to Structure (or ``(Surface, class)``), or a sequence
    of Structures; ``views`` are ``(view, position_mm)`` pairs (default: three axial slices
    through the transferred structures' extent, a coronal and a sagittal one through their
    centre)."""
    if not isinstance(structures, Mapping):
        structures = {s.name: s for s in structures}
    meshes = as_meshes(structures)
    if registered_skin is not None:
        meshes["registered skin"] = (registered_skin, "skin")
    if eroded_skin is not None:
        meshes["eroded skin"] = (eroded_skin, "eroded")
    if views is None:
        inner = [m for name, (m, _) in meshes.items() if name not in ("registered skin",
                                                                     "eroded skin")]
        pts = np.vstack([m.points_ras_mm for m in inner]) if inner else None
        axial = slice_positions(volume, "axial", 3, pts)
        centre = pts.mean(0) if pts is not None else volume.ijk_to_ras(
            (np.asarray(volume.shape[:3]) - 1) / 2.0)
        views = [("axial", z) for z in axial] + [("coronal", centre[1]),
                                                ("sagittal", centre[0])]
    views = list(views)
    fig, axes = panel_grid(len(views), ncols=3, panel_size=(4.8, 4.8), legend_width=2.2)
    window = display_window(volume)
    drawn = set()
    for ax, (view, pos) in zip(axes, views):
        drawn |= plot_overlay(ax, volume, view, position_mm=pos, meshes=meshes, labels=labels,
                              label_ids=label_ids, convention=convention, window=window)
    legend(fig, drawn, meshes=True, labels=labels is not None)
    side = "patient's right on the left" if convention == "radiological" else \
        "patient's right on the right"
    fig.suptitle(f"{title + ' - ' if title else ''}transferred structures, registered skin "
                 f"(green), eroded skin (beige); {convention} convention ({side})")
    return fig
