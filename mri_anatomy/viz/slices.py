"""Axial, coronal and sagittal views of a volume with label contours, in world coordinates.

Every view is sampled on a plane of the RAS world (not on the voxel grid), so flipped, permuted,
oblique and anisotropic grids are all displayed the right way up with the right aspect. The image
axes are in mm and carry orientation letters. ``convention="radiological"`` puts the patient's
right on the viewer's left (as radiologists read); ``"neurological"`` the other way round.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from ..tissue_classes import CLASS_COLORS, SKIN, SUBCUTANEOUS_FAT, tissue_class_of
from ..volume import LabelVolume, Volume

__all__ = ["VIEWS", "SlicePlane", "make_plane", "plot_orthogonal", "plot_slice", "plot_thickness",
           "plot_views", "sample_plane"]

VIEWS = ("axial", "coronal", "sagittal")


@dataclass(frozen=True)
class SlicePlane:
    """A world-aligned plane: which RAS axis is fixed, where, and the pixel grid on it."""

    view: str
    position_mm: float
    u_axis: int          # world axis along image columns
    v_axis: int          # world axis along image rows (top to bottom)
    u_mm: np.ndarray     # world coordinate of each column
    v_mm: np.ndarray     # world coordinate of each row

    def points_ras(self) -> np.ndarray:
        """RAS mm of every pixel centre, shape (rows, cols, 3)."""
        fixed = {"axial": 2, "coronal": 1, "sagittal": 0}[self.view]
        pts = np.zeros((len(self.v_mm), len(self.u_mm), 3))
        pts[..., fixed] = self.position_mm
        pts[..., self.u_axis] = self.u_mm[None, :]
        pts[..., self.v_axis] = self.v_mm[:, None]
        return pts

    @property
    def extent(self):
        """For ``imshow``: left, right, bottom, top in the plane's mm."""
        du = (self.u_mm[1] - self.u_mm[0]) / 2 if len(self.u_mm) > 1 else 0.5
        dv = (self.v_mm[1] - self.v_mm[0]) / 2 if len(self.v_mm) > 1 else 0.5
        return (self.u_mm[0] - du, self.u_mm[-1] + du, self.v_mm[-1] + dv, self.v_mm[0] - dv)

    def letters(self) -> dict[str, str]:
        """Orientation letters at the image's left, right, top and bottom."""
        pos = {0: "R", 1: "A", 2: "S"}
        neg = {0: "L", 1: "P", 2: "I"}
        u_inc = self.u_mm[-1] > self.u_mm[0]
        return {"left": (neg if u_inc else pos)[self.u_axis],
                "right": (pos if u_inc else neg)[self.u_axis],
                "top": pos[self.v_axis], "bottom": neg[self.v_axis]}


def make_plane(volume: Volume, view: str, *, position_mm: float | None = None,
               convention: str = "radiological", pixel_mm: float | None = None) -> SlicePlane:
    """The plane of ``view`` through ``position_mm`` (default: the volume's centre)."""
    if view not in VIEWS:
        raise ValueError(f"view must be one of {VIEWS}, got {view!r}")
    if convention not in ("radiological", "neurological"):
        raise ValueError(f"convention must be 'radiological' or 'neurological', got "
                         f"{convention!r}")
    corners = volume.corners_ras()
    lo, hi = corners.min(0), corners.max(0)
    pixel = pixel_mm or min(volume.spacing)
    fixed = {"axial": 2, "coronal": 1, "sagittal": 0}[view]
    u_axis, v_axis = {"axial": (0, 1), "coronal": (0, 2), "sagittal": (1, 2)}[view]
    position = 0.5 * (lo[fixed] + hi[fixed]) if position_mm is None else float(position_mm)

    def axis(a, descending):
        n = max(int(np.ceil((hi[a] - lo[a]) / pixel)), 2)
        values = lo[a] + pixel * (np.arange(n) + 0.5)
        return values[::-1] if descending else values

    if u_axis == 0:  # x: radiological shows the patient's right (+x) on the viewer's left
        u = axis(0, descending=(convention == "radiological"))
    else:            # y in sagittal views: anterior on the left
        u = axis(1, descending=True)
    v = axis(v_axis, descending=True)  # anterior or superior at the top
    return SlicePlane(view, position, u_axis, v_axis, u, v)


def sample_plane(volume: Volume, plane: SlicePlane, *, order: int = 1,
                 cval: float = np.nan) -> np.ndarray:
    """Values of ``volume`` on the plane's pixels (``order=0`` for labels); ``cval`` outside."""
    ijk = volume.ras_to_ijk(plane.points_ras())
    coords = np.moveaxis(ijk, -1, 0)
    data = volume.data
    if data.dtype.kind in "biu" and order == 0:
        out = ndimage.map_coordinates(data.astype(np.int32), coords, order=0, mode="constant",
                                      cval=0)
        return out
    return ndimage.map_coordinates(data.astype(np.float32), coords, order=order,
                                   mode="constant", cval=cval)


def _label_colors(labels: LabelVolume, classes: dict[str, str] | None):
    out = {}
    for i, name in labels.names.items():
        if i == 0:
            continue
        cls = (classes or {}).get(name) or tissue_class_of(name)
        out[i] = (cls, CLASS_COLORS.get(cls, CLASS_COLORS["other"]))
    return out


def draw_label_contours(ax, labels: LabelVolume, plane: SlicePlane, *, label_ids=None,
                        classes: dict[str, str] | None = None, linewidth: float = 0.9,
                        linestyle="-") -> set[str]:
    """The contours of each label (of ``label_ids``, all by default) on a slice plane, in the
    colour of its tissue class; returns the classes drawn."""
    from skimage.measure import find_contours

    lab = sample_plane(labels, plane, order=0)
    colors = _label_colors(labels, classes)
    wanted = None if label_ids is None else {int(i) for i in label_ids}
    u, v = plane.u_mm, plane.v_mm
    drawn = set()
    for i in np.unique(lab):
        if i == 0 or i not in colors or (wanted is not None and int(i) not in wanted):
            continue
        cls, color = colors[i]
        for c in find_contours(np.pad(lab == i, 1).astype(np.float32), 0.5):
            rows, cols = c[:, 0] - 1, c[:, 1] - 1
            ax.plot(np.interp(cols, np.arange(len(u)), u), np.interp(rows, np.arange(len(v)), v),
                    color=color, lw=linewidth, ls=linestyle)
        drawn.add(cls)
    return drawn


def plot_slice(ax, volume: Volume, view: str, *, labels: LabelVolume | None = None,
               position_mm: float | None = None, convention: str = "radiological",
               classes: dict[str, str] | None = None, window: tuple[float, float] | None = None,
               label_ids=None, linewidth: float = 0.9, title: str | None = None):
    """Draw one view on a Matplotlib axis; returns the tissue classes drawn."""
    plane = make_plane(volume, view, position_mm=position_mm, convention=convention)
    img = sample_plane(volume, plane, order=1)
    finite = img[np.isfinite(img)]
    if window is None:
        window = (float(np.percentile(finite, 0.5)), float(np.percentile(finite, 99.5))) \
            if finite.size else (0.0, 1.0)
    ax.set_facecolor("black")
    ax.imshow(np.nan_to_num(img, nan=window[0]), cmap="gray", vmin=window[0], vmax=window[1],
              extent=plane.extent, interpolation="bilinear")
    drawn = set()
    if labels is not None:
        drawn = draw_label_contours(ax, labels, plane, label_ids=label_ids, classes=classes,
                                    linewidth=linewidth)
    letters = plane.letters()
    style = dict(color="yellow", fontsize=11, fontweight="bold", ha="center", va="center",
                 transform=ax.transAxes)
    ax.text(0.03, 0.5, letters["left"], **style)
    ax.text(0.97, 0.5, letters["right"], **style)
    ax.text(0.5, 0.97, letters["top"], **style)
    ax.text(0.5, 0.03, letters["bottom"], **style)
    ax.set_xlim(plane.extent[0], plane.extent[1])
    ax.set_ylim(plane.extent[2], plane.extent[3])
    names = {0: "x", 1: "y", 2: "z"}
    ax.set_xlabel(f"{names[plane.u_axis]} (mm, RAS)")
    ax.set_ylabel(f"{names[plane.v_axis]} (mm, RAS)")
    fixed = {"axial": "z", "coronal": "y", "sagittal": "x"}[view]
    ax.set_title(title or f"{view}, {fixed} = {plane.position_mm:.1f} mm")
    return drawn


def display_window(volume: Volume) -> tuple[float, float]:
    """The grey-level window a volume is shown with: its 0.5th to 99.5th percentiles (of every
    second voxel along each axis)."""
    sample = np.asarray(volume.data, dtype=np.float32)[::2, ::2, ::2]
    return float(np.percentile(sample, 0.5)), float(np.percentile(sample, 99.5))


def panel_grid(n: int, *, ncols: int = 3, panel_size=(5.2, 5.2), legend_width: float = 1.8):
    """A figure of ``n`` panels in rows of ``ncols`` (the unused ones hidden), room on the
    right for a legend or colour bar: ``(fig, axes)``, axes a flat array of ``n``."""
    import matplotlib.pyplot as plt

    nrows = int(np.ceil(n / ncols))
    fig, axes = plt.subplots(nrows, ncols, figsize=(panel_size[0] * ncols + legend_width,
                                                    panel_size[1] * nrows),
                             constrained_layout=True, squeeze=False)
    for ax in axes.ravel()[n:]:
        ax.set_visible(False)
    return fig, axes.ravel()[:n]


def plot_views(volume: Volume, views, *, labels: LabelVolume | None = None,
               convention: str = "radiological", classes: dict[str, str] | None = None,
               title: str | None = None, window=None, ncols: int = 3, panel_size=(5.2, 5.2),
               label_ids=None):
    """A figure of several views, ``views`` being ``(view, position_mm)`` pairs (position
    ``None``: the volume's centre), with a legend of the tissue classes drawn."""
    from matplotlib.lines import Line2D

    views = list(views)
    fig, axes = panel_grid(len(views), ncols=ncols, panel_size=panel_size)
    window = window or display_window(volume)
    drawn = set()
    for ax, (view, pos) in zip(axes, views):
        drawn |= plot_slice(ax, volume, view, labels=labels, position_mm=pos,
                            convention=convention, classes=classes, window=window,
                            label_ids=label_ids)
    if drawn:
        handles = [Line2D([], [], color=CLASS_COLORS[c], lw=2.5, label=c)
                   for c in CLASS_COLORS if c in drawn]
        fig.legend(handles=handles, loc="outside right center", title="contours",
                   facecolor="#222222", labelcolor="white", title_fontproperties={"size": 10})
    side = "patient's right on the left" if convention == "radiological" else \
        "patient's right on the right"
    fig.suptitle(f"{title + ' - ' if title else ''}{convention} convention ({side})")
    return fig


def plot_orthogonal(volume: Volume, *, labels: LabelVolume | None = None,
                    center_ras=None, convention: str = "radiological",
                    classes: dict[str, str] | None = None, title: str | None = None,
                    window=None):
    """Axial, coronal and sagittal views through ``center_ras`` (default: the centre)."""
    center = volume.ijk_to_ras((np.asarray(volume.shape) - 1) / 2.0) if center_ras is None \
        else np.asarray(center_ras, dtype=float)
    views = [(v, center[{"axial": 2, "coronal": 1, "sagittal": 0}[v]]) for v in VIEWS]
    return plot_views(volume, views, labels=labels, convention=convention, classes=classes,
                      title=title, window=window)


def plot_thickness(volume: Volume, labels: LabelVolume, thickness, *, views=None,
                   convention: str = "radiological", title: str = "fat thickness",
                   panel_size=(5.2, 5.2), vmax: float | None = None):
    """Slices with the subcutaneous fat coloured by the thickness under the skin (mm): each fat
    voxel takes the colour of its tree's root. ``thickness`` is the thickness volume of a
    result (:meth:`~mri_anatomy.thickness.ThicknessForest.thickness_volume`) or the forest
    itself. Axial views at a quarter, half and three quarters of the scanned height, a coronal
    and a sagittal view through the centre."""
    if hasattr(thickness, "thickness_volume"):
        thickness = thickness.thickness_volume()
    shown = np.isin(labels.data, (SKIN, SUBCUTANEOUS_FAT)) & (thickness.data > 0)
    overlay = Volume(np.where(shown, thickness.data, -1.0).astype(np.float32), volume.affine)
    corners = volume.corners_ras()
    lo, hi = corners.min(0), corners.max(0)
    mid = 0.5 * (lo + hi)
    if views is None:
        views = [("axial", lo[2] + f * (hi[2] - lo[2])) for f in (0.25, 0.5, 0.75)] + \
            [("coronal", mid[1]), ("sagittal", mid[0])]
    values = thickness.data[(labels.data == SKIN) & (thickness.data > 0)]
    top = vmax or (float(np.percentile(values, 99)) if values.size else 1.0)
    fig, axes = panel_grid(len(views), panel_size=panel_size, legend_width=1.5)
    window = display_window(volume)
    image = None
    for ax, (view, pos) in zip(axes, views):
        plot_slice(ax, volume, view, position_mm=pos, convention=convention, window=window)
        plane = make_plane(volume, view, position_mm=pos, convention=convention)
        colour = sample_plane(overlay, plane, order=0, cval=-1.0)
        image = ax.imshow(np.ma.masked_less(colour, 0.0), cmap="plasma", vmin=0, vmax=top,
                          extent=plane.extent, interpolation="nearest", alpha=0.85)
    if image is not None:
        bar = fig.colorbar(image, ax=list(axes), shrink=0.8)
        bar.set_label("subcutaneous fat thickness\nunder the skin (mm)")   # fits a small figure
    fig.suptitle(f"{title} - {convention} convention")
    return fig
