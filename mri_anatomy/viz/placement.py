"""The placement of a reference on a scan, as a figure: the scan with the placed reference's
tissue-class contours, the reference drawn in the scan's contrast on the same slices, and the
placement's score along the reference's height (best and runner-up marked)."""

from __future__ import annotations

import numpy as np

from ..placement import CLASSES, Placement, placed_classes, render_reference
from ..volume import LabelVolume, Volume
from .slices import display_window, plot_slice

__all__ = ["plot_placement"]

#: the drawn classes' colours, by the tissue class that colours them elsewhere
_DRAWN = {"bone": "bone", "lung": "lung", "liver": "organ", "spleen": "organ",
          "kidney": "organ", "heart": "organ", "stomach": "organ", "fluid": "other",
          "muscle": "muscle"}


def plot_placement(scan: Volume, reference, placement: Placement, *, classes=None,
                   title: str | None = None):
    """A figure: three rows of the scan (axial, coronal, sagittal through the band's centre)
    with the placed reference's contours, the reference drawn in the scan's contrast, and the
    score along the height. ``classes``: the placed classes on the scan's grid
    (:func:`~mri_anatomy.placement.placed_classes`), drawn when not given."""
    import matplotlib.pyplot as plt

    if classes is None:
        classes = placed_classes(reference, scan, placement)
    names = {i: c for i, c in enumerate(CLASSES) if c in _DRAWN}
    labels = LabelVolume(np.where(np.isin(classes, list(names)), classes, 0).astype(np.int16),
                         scan.affine, {0: "background", **names})
    contrast = placement.contrast if placement.contrast in ("t1", "t2fs", "ct", "dixon",
                                                            "fat") else "t1"
    drawn = render_reference(reference, scan, contrast, classes=classes)
    centre = scan.ijk_to_ras((np.asarray(scan.shape[:3]) - 1) / 2.0)
    fig, axes = plt.subplots(2, 4, figsize=(19, 9.5), constrained_layout=True)
    views = [("axial", centre[2]), ("coronal", centre[1]), ("sagittal", centre[0])]
    window = display_window(scan)
    for col, (view, pos) in enumerate(views):
        plot_slice(axes[0, col], scan, view, labels=labels, position_mm=pos, window=window,
                   classes=_DRAWN, linewidth=1.0, title=f"scan, {view}")
        plot_slice(axes[1, col], drawn, view, labels=labels, position_mm=pos,
                   classes=_DRAWN, linewidth=0.6,
                   title=f"reference drawn as {contrast}, {view}")
    ax = axes[0, 3]
    c = placement.candidates
    if len(c):
        ax.plot(c[:, 0], c[:, 1], color="#333333", lw=1.2)
    ax.axvline(placement.height_mm, color="#e0282e", lw=2,
               label=f"best: {placement.height_mm:.0f} mm")
    ax.axvline(placement.runner_up_height_mm, color="#ff9f1c", lw=1.5, ls="--",
               label=f"runner-up: {placement.runner_up_height_mm:.0f} mm")
    ax.set_xlabel("reference height at the scan's centre (mm, superior)")
    ax.set_ylabel("score (NMI)")
    ax.legend(loc="best", fontsize=9)
    ax.set_title(f"confidence {placement.confidence:.2f}"
                 + (" (ambiguous)" if placement.ambiguous else ""))
    axes[1, 3].axis("off")
    from matplotlib.lines import Line2D

    from ..tissue_classes import CLASS_COLORS

    handles = [Line2D([], [], color=CLASS_COLORS[_DRAWN[c]], lw=2.5, label=c)
               for c in _DRAWN]
    axes[1, 3].legend(handles=handles, loc="center", title="placed reference", fontsize=10)
    fig.suptitle(title or "placement of the reference on the scan")
    return fig
