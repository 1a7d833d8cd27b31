"""The segmentation of a phantom scan against the previous implementation of its morphology, run
in the same process on the same input: the opening by distance maps, slab by slab, and the holes
filled slice by slice with ``ndimage.binary_fill_holes``. Prints the wall times, their ratio and
whether the labels are the same (they must be: the new morphology is exact).

    python benchmarks/bench_segment.py                        # 256x256x200 trunk, T1
    python benchmarks/bench_segment.py --shape 512,512,400 --contrast ct

Prints figures; asserts nothing (the target is in the issue tracker: the fat map of a
512x512x400 scan in 60 s, of which the segmentation was 210 s).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from contextlib import contextmanager

import numpy as np
from scipy import ndimage

from mri_anatomy import segment as seg
from mri_anatomy.params import PipelineParams
from mri_anatomy.phantom import PhantomParams, ScanParams, make_subject


def previous_open(mask, radius_mm, sampling):
    """The opening as it was: two distance maps, slab by slab along the last axis."""
    def opening(part, part_sampling):
        eroded = ndimage.distance_transform_edt(part, sampling=part_sampling) > radius_mm
        return ndimage.distance_transform_edt(~eroded, sampling=part_sampling) <= radius_mm

    return seg._by_slabs(opening, mask, sampling, 2, 2.0 * radius_mm)


def previous_fill_holes(mask, axis, *, frame=None):
    """The holes as they were filled: binary_fill_holes slice by slice, then in 3-D."""
    out = mask.copy()
    moved = np.moveaxis(out, axis, 0)
    framed = None if frame is None else np.moveaxis(frame, axis, 0)
    for k in range(moved.shape[0]):
        sl = moved[k]
        if framed is None:
            moved[k] = ndimage.binary_fill_holes(sl)
            continue
        fr = framed[k]
        padded = np.pad(sl, 1)
        padded[0, 1:-1], padded[-1, 1:-1] = fr[0], fr[-1]
        padded[1:-1, 0], padded[1:-1, -1] = fr[:, 0], fr[:, -1]
        padded[[0, 0, -1, -1], [0, -1, 0, -1]] = fr[[0, 0, -1, -1], [0, -1, 0, -1]]
        moved[k] = ndimage.binary_fill_holes(padded)[1:-1, 1:-1] | sl
    return ndimage.binary_fill_holes(out)


@contextmanager
def previous_morphology():
    kept = seg._open, seg._fill_holes
    seg._open, seg._fill_holes = previous_open, previous_fill_holes
    try:
        yield
    finally:
        seg._open, seg._fill_holes = kept


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shape", default="256,256,200")
    parser.add_argument("--contrast", default="t1", choices=["t1", "t2fs", "ct", "dixon"])
    parser.add_argument("--preset", default="android")
    args = parser.parse_args()
    shape = tuple(int(n) for n in args.shape.split(","))
    subject = make_subject(PhantomParams.preset(args.preset),
                           ScanParams(contrast=args.contrast, shape=shape, region="trunk"))
    image = subject.images if args.contrast == "dixon" else subject.image
    params = dataclasses.replace(PipelineParams().segment, contrast=args.contrast,
                                 max_fat_depth_mm=90.0)
    with previous_morphology():
        t0 = time.perf_counter()
        before = seg.segment(image, params=params)
        t_before = time.perf_counter() - t0
    t0 = time.perf_counter()
    after = seg.segment(image, params=params)
    t_after = time.perf_counter() - t0
    same = np.array_equal(before.data, after.data)
    print(f"segmentation of a {'x'.join(map(str, shape))} {args.contrast} phantom "
          f"({np.prod(shape) / 1e6:.1f} M voxels)")
    print(f"  previous morphology: {t_before:6.1f} s")
    print(f"  now:                 {t_after:6.1f} s   ratio {t_after / t_before:.2f}   labels "
          f"identical: {same}")

if __name__ == "__main__":
    main()
