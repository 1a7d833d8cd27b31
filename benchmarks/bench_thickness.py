"""Segmentation and shortest-path forest on phantoms: voxel counts, wall time, peak memory, and
the ratio against a straightforward baseline run in the same process (scipy's csgraph Dijkstra
on an explicitly built 26-neighbour graph).

    python benchmarks/bench_thickness.py                    # 256x256x200
    python benchmarks/bench_thickness.py --sizes 256,256,200 512,512,400 --baseline-max 4e6
    python benchmarks/bench_thickness.py --accuracy         # every voxel size and contrast
    python benchmarks/bench_thickness.py --accuracy --voxels 3,3,3 --contrasts t1 ct

Prints figures; asserts nothing (the targets are in the issue tracker: the forest on 256x256x200
in <= 3 s, on 512x512x400 in <= 30 s within 6 GB, on a 2-core machine).

``--accuracy``: the layered trunk of :mod:`mri_anatomy.phantom.layers` (skin 1.2-3.5 mm, fat
6-29 mm whose truth is the distance from the skin's inner surface to the fascia surface,
partial volume, point spread, bias field, noise; an oblique, flipped grid), segmented and
measured as ``fatmap`` does, for each voxel size and contrast: the subcutaneous fat's Dice
against the voxel-centre truth (of the labels ``fatmap`` writes, and of the segmentation's
alone), and per skin voxel the error of each thickness estimator (median and 90th percentile
of its absolute value, its median: the bias), and the share of skin voxels given 0 mm over
more than 2 mm of true fat.
"""

from __future__ import annotations

import argparse
import gc
import itertools
import resource
import time
import tracemalloc

import numpy as np


def peak(fn, *args, **kwargs):
    """Run ``fn``; return its result, wall time (s) and peak traced memory (MB)."""
    gc.collect()
    tracemalloc.start()
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    dt = time.perf_counter() - t0
    _, top = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return out, dt, top / 2 ** 20


def csgraph_forest(skin, fat, affine):
    """The baseline: build the 26-neighbour graph explicitly and run scipy's Dijkstra from all
    skin voxels at once (``min_only``), which also gives each voxel's nearest root."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import dijkstra

    nodes = np.flatnonzero(skin | fat)
    index = np.full(skin.size, -1, np.int64)
    index[nodes] = np.arange(len(nodes))
    ijk = np.column_stack(np.unravel_index(nodes, skin.shape))
    rows, cols, weights = [], [], []
    for step in itertools.product((-1, 0, 1), repeat=3):
        if not any(step):
            continue
        nb = ijk + step
        ok = np.all((nb >= 0) & (nb < skin.shape), axis=1)
        tgt = index[np.ravel_multi_index(nb[ok].T, skin.shape)]
        src = np.flatnonzero(ok)
        keep = (tgt >= 0)
        keep[keep] = fat.flat[nodes[tgt[keep]]]
        rows.append(src[keep])
        cols.append(tgt[keep])
        weights.append(np.full(keep.sum(), np.linalg.norm(affine[:3, :3] @ np.array(step))))
    graph = csr_matrix((np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))),
                       shape=(len(nodes), len(nodes)))
    roots = index[np.flatnonzero(skin)]
    return dijkstra(graph, indices=roots, min_only=True, return_predecessors=True)


VOXELS = ("1,1,1", "2,2,2", "3,3,3", "4,4,4", "1,1,5", "0.8,0.8,6")
#: the forest's own lengths (``thickness_from``, ``interfaces: labels``), and ``image``: the
#: interfaces read on the image (``interfaces: image``; the skin as ``skin_from: auto``)
ESTIMATORS = ("fascia", "path", "euclidean", "image")


def accuracy(voxels=VOXELS, contrasts=("t1", "dixon", "ct", "t2fs"), estimators=ESTIMATORS,
             length_mm: float = 60.0) -> list[dict]:
    """The accuracy table (see the module notes): one row per voxel size, contrast and
    estimator."""
    from mri_anatomy.phantom.layers import LayeredTrunk
    from mri_anatomy.segment import SegmentParams, segment
    from mri_anatomy.subvoxel import subvoxel_forest
    from mri_anatomy.thickness import ForestParams, thickness_forest

    body = LayeredTrunk()
    truth = body.truth()
    rows = []
    print(f"{'voxels mm':>11} {'contrast':>8} {'SAT Dice':>8} {'segment':>7} {'estimator':>9} | "
          f"{'median':>6} {'p90':>6} {'bias':>6} {'0 mm':>6}")
    for text in voxels:
        spacing = tuple(float(v) for v in text.split(","))
        scan = body.scan(spacing_mm=spacing, rotation_deg=(4.0, -3.0, 10.0), flip=(1,),
                         length_mm=length_mm, supersample=3 if min(spacing) >= 2 else 2,
                         truth=truth)
        true_sat = scan.labels.mask("subcutaneous_fat")
        for contrast in contrasts:
            image = scan.image(contrast)
            labels = segment(image, params=SegmentParams(contrast=contrast))
            # the labels ``fatmap`` writes: the segmentation's, with the skin read on the
            # image where the contrast's default reads it
            _, written, _ = subvoxel_forest(thickness_forest(labels), labels, image, contrast)
            seg_dice, dice = (
                2.0 * (m & true_sat).sum() / max(m.sum() + true_sat.sum(), 1)
                for m in (labels.mask("subcutaneous_fat"), written.mask("subcutaneous_fat")))
            for name in estimators:
                if name == "image":
                    forest = thickness_forest(labels, params=ForestParams(interfaces="image"))
                    forest, _, _ = subvoxel_forest(forest, labels, image, contrast)
                else:
                    forest = thickness_forest(labels, params=ForestParams(thickness_from=name))
                true = truth.at(forest.skin_points_ras())
                err = forest.thickness_mm - true
                row = {"voxels_mm": spacing, "contrast": contrast, "sat_dice": float(dice),
                       "segment_sat_dice": float(seg_dice),
                       "estimator": name, "median_abs_mm": float(np.median(np.abs(err))),
                       "p90_abs_mm": float(np.percentile(np.abs(err), 90)),
                       "bias_mm": float(np.median(err)),
                       "zero_share": float(np.mean((forest.thickness_mm == 0) & (true > 2.0)))}
                rows.append(row)
                print(f"{'x'.join(f'{v:g}' for v in spacing):>11} {contrast:>8} {dice:8.3f} "
                      f"{seg_dice:7.3f} "
                      f"{name:>9} | {row['median_abs_mm']:6.2f} {row['p90_abs_mm']:6.2f} "
                      f"{row['bias_mm']:+6.2f} {row['zero_share']:6.3f}", flush=True)
    return rows


def main(argv=None):
    from mri_anatomy.phantom import PhantomParams, ScanParams, make_subject
    from mri_anatomy.segment import SegmentParams, segment
    from mri_anatomy.thickness import thickness_forest

    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", nargs="+", default=["256,256,200"])
    parser.add_argument("--preset", default="obese")
    parser.add_argument("--region", default="abdomen")
    parser.add_argument("--baseline-max", type=float, default=4e6,
                        help="run the baseline only up to this many fat voxels")
    parser.add_argument("--accuracy", action="store_true",
                        help="the accuracy table on the layered trunk instead of the timing")
    parser.add_argument("--voxels", nargs="+", default=list(VOXELS))
    parser.add_argument("--contrasts", nargs="+", default=["t1", "dixon", "ct", "t2fs"])
    parser.add_argument("--estimators", nargs="+", default=list(ESTIMATORS))
    args = parser.parse_args(argv)
    if args.accuracy:
        accuracy(args.voxels, args.contrasts, args.estimators)
        return
    print(f"{'grid':>14} {'voxels':>10} {'fat vox':>10} {'skin vox':>9} | "
          f"{'segment s':>9} {'MB':>7} | {'forest s':>8} {'MB':>7} | {'baseline s':>10} "
          f"{'MB':>7} {'ratio':>6}")
    for text in args.sizes:
        shape = tuple(int(v) for v in text.split(","))
        subject = make_subject(PhantomParams.preset(args.preset, arms=False),
                               ScanParams(contrast="t1", shape=shape, region=args.region))
        image = subject.image
        del subject
        labels, t_seg, m_seg = peak(segment, image, params=SegmentParams(contrast="t1"))
        forest, t_for, m_for = peak(thickness_forest, labels)
        # timed again untraced (tracemalloc hooks every allocation); best of the two
        t0 = time.perf_counter()
        thickness_forest(labels)
        t_for = min(t_for, time.perf_counter() - t0)
        n_fat, n_skin = forest.n_fat, forest.n_skin
        base = "-"
        if n_fat <= args.baseline_max:
            (dist, _, _), t_base, m_base = peak(csgraph_forest, labels.data == 1,
                                                labels.data == 2, labels.affine)
            reached = np.isfinite(dist).sum() - n_skin
            assert reached == n_fat, (reached, n_fat)  # the same forest
            base = f"{t_base:10.2f} {m_base:7.0f} {t_base / t_for:6.1f}x"
        print(f"{'x'.join(map(str, shape)):>14} {np.prod(shape):>10} {n_fat:>10} {n_skin:>9} | "
              f"{t_seg:9.2f} {m_seg:7.0f} | {t_for:8.2f} {m_for:7.0f} | {base}")
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak resident memory of the whole run: {rss:.0f} MB")


if __name__ == "__main__":
    main()
