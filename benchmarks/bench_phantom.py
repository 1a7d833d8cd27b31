"""Phantom generation: wall time and peak memory for a few grids (prints figures; no asserts).

    python benchmarks/bench_phantom.py [--shapes 128,128,160 256,256,200]
"""

from __future__ import annotations

import argparse
import resource
import time

from mri_anatomy.phantom import PhantomBody, PhantomParams, ScanParams, make_subject


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--shapes", nargs="+", default=["128,128,160"])
    parser.add_argument("--preset", default="android")
    args = parser.parse_args(argv)
    for text in args.shapes:
        shape = tuple(int(v) for v in text.split(","))
        for contrast in ("t1", "ct"):
            t0 = time.perf_counter()
            body = PhantomBody(PhantomParams.preset(args.preset))
            subject = make_subject(scan=ScanParams(contrast=contrast, shape=shape), body=body)
            dt = time.perf_counter() - t0
            n = subject.labels.data.size
            print(f"{args.preset:8s} {contrast:5s} {shape}: {dt:6.2f} s, "
                  f"{n / dt / 1e6:5.2f} Mvoxel/s, peak RSS {peak_rss_mb():7.0f} MB")


if __name__ == "__main__":
    main()
