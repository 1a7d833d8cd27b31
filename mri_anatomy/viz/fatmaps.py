"""A fat map drawn as a picture: the (u,v) texture, v up, with a colour bar in mm."""

from __future__ import annotations

import textwrap

import numpy as np
from scipy import ndimage

from ..fatmap import FatMap
from ..uv_atlas import CHARTS

__all__ = ["plot_fatmap"]


def plot_fatmap(fatmap: FatMap, *, title: str | None = None, vmax: float | None = None,
                ax=None, layer: str = "fat"):
    """The map (v up) in millimetres, what was filled in far from any measurement dimmed, the
    atlas charts named when the reference uses the segment atlas. ``layer="skin"`` draws the
    map's skin texture instead (where the skin was read on the image). Returns the figure."""
    import matplotlib.pyplot as plt

    if layer not in ("fat", "skin"):
        raise ValueError(f"layer must be 'fat' or 'skin', got {layer!r}")
    if layer == "skin" and fatmap.skin_mm is None:
        raise ValueError("this fat map has no skin texture (its skin was not read)")
    tex = fatmap.texture_mm if layer == "fat" else fatmap.skin_mm
    if vmax is not None:
        top = float(vmax)
    elif fatmap.measured.any():
        top = float(np.percentile(tex[fatmap.measured], 99))
    else:
        top = float(tex.max())
    if ax is None:
        fig, ax = plt.subplots(figsize=(7.5, 6.4), constrained_layout=True)
    else:
        fig = ax.figure
    image = ax.imshow(tex, origin="lower", extent=(0, 1, 0, 1),
                      cmap="plasma" if layer == "fat" else "viridis", vmin=0,
                      vmax=max(top, 1e-3), interpolation="nearest")
    # dim what was filled in far from any measurement (not the thin gaps between the rows a
    # sliced scan leaves)
    near = ndimage.binary_closing(fatmap.measured, structure=np.ones((7, 7), bool),
                                  border_value=0) | fatmap.measured
    shade = np.where(near, 0.0, 0.55)
    ax.imshow(np.dstack([np.ones_like(tex)] * 3 + [shade]), origin="lower",
              extent=(0, 1, 0, 1), interpolation="nearest")
    if fatmap.provenance.get("atlas") == "segment":
        for name, (u0, u1) in CHARTS.items():
            ax.add_patch(plt.Rectangle((u0, 0), u1 - u0, 1, fill=False, lw=0.6, ec="white",
                                       alpha=0.6))
            ax.text(0.5 * (u0 + u1), 1.01, name.replace("_", "\n"), ha="center", va="bottom",
                    fontsize=7)
    ax.set_xlabel("u")
    ax.set_ylabel("v")
    text = title or (f"{layer} thickness on {fatmap.reference or 'the reference'}'s (u,v) "
                     f"(dimmed: filled in, not measured)")
    # a long title on lines of its own: on one line it ran past the figure's edges
    ax.set_title(textwrap.fill(text, 72), fontsize=9, pad=22)
    fig.colorbar(image, ax=ax, shrink=0.85, label=f"{layer} thickness (mm)")
    return fig
