"""Pictures of a cohort: the subcutaneous fat of many subjects by side and by height, and their
reconstructions against their labels, structure by structure and along each structure's height.

Each takes a mapping of subject name to what one subject's run gives (``result.summary``, a
:class:`~mri_anatomy.result.Comparison`), so that a notebook's loop over subjects draws them in
one call. A subject is a point (its own colour and marker, named in the legend while there are
twelve or fewer); the box over the points is the cohort's quartiles.
"""

from __future__ import annotations

from collections.abc import Mapping

import matplotlib.pyplot as plt
import numpy as np

from ..result import Comparison

__all__ = ["plot_cohort_metrics", "plot_cohort_per_slice", "plot_fat_cohort"]

SIDES = ("anterior", "right", "posterior", "left")
HEIGHTS = ("inferior", "middle", "superior")
_MARKERS = "osD^vP*Xhp<>"
#: subjects beyond which the points are not named in a legend
LEGEND_MAX = 12


def _count(n: int) -> str:
    return f"{n} subject{'' if n == 1 else 's'}"


def _subject_styles(subjects) -> dict:
    cmap = plt.get_cmap("tab10" if len(subjects) <= 10 else "tab20")
    return {s: dict(color=cmap(i % cmap.N), marker=_MARKERS[i % len(_MARKERS)])
            for i, s in enumerate(subjects)}


def _boxes_and_points(ax, columns: list[list[float]], names: list[str], subjects, styles, *,
                      across: bool = False):
    """A box per column over the subjects' values (NaN left out) and each subject's point,
    spread a little sideways so that equal values stay visible. ``across``: the columns as
    rows (the values along x, the names readable however many)."""
    finite = [[v for v in col if np.isfinite(v)] for col in columns]
    at = np.arange(len(columns), dtype=float)
    style = dict(positions=at, widths=0.55, showfliers=False,
                 medianprops=dict(color="#333333"), boxprops=dict(color="#777777"),
                 whiskerprops=dict(color="#777777"), capprops=dict(color="#777777"))
    data = [f if f else [np.nan] for f in finite]
    if across:
        try:
            ax.boxplot(data, orientation="horizontal", **style)
        except TypeError:          # Matplotlib before 3.10
            ax.boxplot(data, vert=False, **style)
    else:
        ax.boxplot(data, **style)
    spread = np.linspace(-0.18, 0.18, len(subjects)) if len(subjects) > 1 else np.zeros(1)
    for j, subject in enumerate(subjects):
        values = [col[j] for col in columns]
        where = at + spread[j]
        x, y = (values, where) if across else (where, values)
        ax.scatter(x, y, s=22, zorder=3, label=str(subject), edgecolor="white",
                   linewidth=0.4, **styles[subject])
    if across:
        ax.set_yticks(at, names)
        ax.invert_yaxis()                 # the first column on top
        ax.grid(axis="x", alpha=0.3)
    else:
        ax.set_xticks(at, names)
        ax.grid(axis="y", alpha=0.3)


def plot_fat_cohort(summaries: Mapping[str, Mapping], *, title: str | None = None):
    """The median subcutaneous fat thickness of each subject by side of the body and by third
    of the scanned height (``{subject: result.summary}``, as
    :func:`~mri_anatomy.thickness.thickness_summary` gives it), with the cohort's quartiles.
    A subject with no fat found on a side has no point there."""
    subjects = list(summaries)
    styles = _subject_styles(subjects)
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.2), constrained_layout=True,
                             gridspec_kw=dict(width_ratios=(1.0, 4.0, 3.0)))

    def median(summary, part, name):
        value = summary.get(part, {}).get(name, {}).get("median_mm") if part else \
            summary.get("overall", {}).get("median_mm")
        return float(value) if value is not None else np.nan

    for ax, part, names in ((axes[0], None, ["overall"]), (axes[1], "by_side", list(SIDES)),
                            (axes[2], "by_height", list(HEIGHTS))):
        columns = [[median(summaries[s], part, n) for s in subjects] for n in names]
        _boxes_and_points(ax, columns, names, subjects, styles)
        ax.set_ylim(bottom=0)
    axes[0].set_ylabel("median fat thickness under the skin (mm)")
    axes[1].set_title("by side of the body")
    axes[2].set_title("by third of the scanned height")
    if len(subjects) <= LEGEND_MAX:
        axes[2].legend(fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5))
    fig.suptitle(title or f"subcutaneous fat of {_count(len(subjects))}")
    return fig


def plot_cohort_metrics(comparisons: Mapping[str, Comparison], *, title: str | None = None):
    """Each structure's Dice, mean surface distance and volume difference over a cohort
    (``{subject: Comparison}``): a point per subject, the quartiles as a box. Up to eight
    structures stand side by side; more are drawn as rows, one per structure."""
    subjects = list(comparisons)
    styles = _subject_styles(subjects)
    structures = list(dict.fromkeys(n for c in comparisons.values() for n in c.metrics))
    across = len(structures) > 8
    size = (14.0, 1.6 + 0.3 * len(structures)) if across else (13.6, 4.4)
    fig, axes = plt.subplots(1, 3, figsize=size, constrained_layout=True, sharey=across)
    panels = (("dice", 1.0, "Dice"), ("assd_mm", 1.0, "mean surface distance (mm)"),
              ("volume_difference_rel", 100.0, "volume difference (%, reconstruction - "
                                                "labels)"))
    short = [n.split("_", 1)[-1] for n in structures]
    for ax, (key, scale, label) in zip(axes, panels):
        columns = [[float(comparisons[s].metrics[n][key]) * scale
                    if n in comparisons[s].metrics else np.nan for s in subjects]
                   for n in structures]
        _boxes_and_points(ax, columns, short, subjects, styles, across=across)
        if across:
            ax.set_xlabel(label)
        else:
            ax.set_ylabel(label)
            ax.tick_params(axis="x", labelrotation=30)
    limits = ((axes[0].set_xlim, axes[1].set_xlim, axes[2].axvline) if across else
              (axes[0].set_ylim, axes[1].set_ylim, axes[2].axhline))
    limits[0](0, 1)
    limits[1](0, None)
    limits[2](0.0, color="#333333", lw=0.8)
    if len(subjects) <= LEGEND_MAX:
        axes[2].legend(fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5))
    fig.suptitle(title or f"reconstruction against the labels, {_count(len(subjects))}")
    return fig


def plot_cohort_per_slice(comparisons: Mapping[str, Comparison], *, title: str | None = None,
                          bins: int = 10):
    """Dice slice by slice over a cohort: a panel per structure, a curve per subject against
    the slice's place along the structure's labelled height (0 its lowest labelled slice, 1
    its highest; slices beyond them, where only the reconstruction has voxels, lie outside
    0-1), and the cohort's median in ``bins`` bins of that height (black). Where along the
    organ the reconstructions drift, read across subjects of different sizes."""
    subjects = list(comparisons)
    styles = _subject_styles(subjects)
    structures = list(dict.fromkeys(n for c in comparisons.values() for n in c.per_slice))
    ncols = min(4, max(1, len(structures)))
    nrows = int(np.ceil(len(structures) / ncols))
    fig, axes = plt.subplots(nrows, ncols, figsize=(3.6 * ncols + 1.6, 3.6 * nrows),
                             constrained_layout=True, squeeze=False, sharey=True)
    edges = np.linspace(0.0, 1.0, bins + 1)
    for ax, name in zip(axes.ravel(), structures):
        pooled = []
        for subject in subjects:
            rows = comparisons[subject].per_slice.get(name)
            if rows is None or not len(rows["z_mm"]):
                continue
            z, dice = np.asarray(rows["z_mm"], float), np.asarray(rows["dice"], float)
            labelled = z[np.asarray(rows["reference_voxels"]) > 0]
            if not labelled.size:
                continue
            lo, hi = labelled.min(), labelled.max()
            place = (z - lo) / (hi - lo) if hi > lo else np.zeros_like(z)
            order = np.argsort(place)
            ax.plot(dice[order], place[order], lw=1.0, alpha=0.8, label=str(subject),
                    color=styles[subject]["color"])
            pooled.append((place, dice))
        if pooled:
            place = np.concatenate([p for p, _ in pooled])
            dice = np.concatenate([d for _, d in pooled])
            which = np.digitize(place, edges[1:-1])
            inside = (place >= 0) & (place <= 1)
            med = [np.median(dice[inside & (which == b)]) if (inside & (which == b)).any()
                   else np.nan for b in range(bins)]
            ax.plot(med, 0.5 * (edges[1:] + edges[:-1]), color="black", lw=2.2,
                    label="median")
        ax.axhspan(0.0, 1.0, color="#eeeeee", zorder=0)
        ax.set_xlim(0, 1)
        ax.set_title(name)
        ax.set_xlabel("Dice per slice")
        ax.grid(alpha=0.3)
    for ax in axes[:, 0]:
        ax.set_ylabel("place along the labelled height\n(0 lowest slice, 1 highest)")
    for ax in axes.ravel()[len(structures):]:
        ax.set_visible(False)
    if len(subjects) <= LEGEND_MAX:
        handles, labels = axes.ravel()[0].get_legend_handles_labels()
        fig.legend(handles, labels, fontsize=7, loc="outside right center")
    fig.suptitle(title or f"Dice slice by slice, {_count(len(subjects))}")
    return fig
