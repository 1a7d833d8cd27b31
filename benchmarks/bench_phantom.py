"""Phantom generation: wall time and peak memory for a few grids (prints figures; no asserts).

    python benchmarks/bench_phantom.py [--shapes 128,128,160 256,256,200]
    python benchmarks/bench_phantom.py --meshes 3 [--preset gynoid]

``--meshes STEP``: every structure's mesh at STEP mm, its depth read on the whole body's
fascia (now) against each structure's own box of it (before 2026-12-21), one structure at a
time in this process: both times, their ratio, the structures whose triangles differ and the
largest vertex difference.
"""

from __future__ import annotations

import argparse
import resource
import time

from mri_anatomy.phantom import PhantomBody, PhantomParams, ScanParams, make_subject


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def compare_meshes(preset: str, step: float) -> None:
    import numpy as np

    from mri_anatomy.phantom import structure_mesh

    body = PhantomBody(PhantomParams.preset(preset))
    reach = body.anatomy.max_outer_mm + 2.0
    body.fascia_in()
    seconds = {"box": 0.0, "whole": 0.0}
    worst, differ = 0.0, []
    for st in body.anatomy.structures:
        t0 = time.perf_counter()
        box = structure_mesh(body, st.name, step_mm=step,
                             fascia=body.fascia_in(st.lo - reach - 40, st.hi + reach + 40))
        t1 = time.perf_counter()
        whole = structure_mesh(body, st.name, step_mm=step)
        t2 = time.perf_counter()
        seconds["box"] += t1 - t0
        seconds["whole"] += t2 - t1
        if (box is None) != (whole is None):
            differ.append(st.name)
        elif box is not None:
            if box.faces.shape != whole.faces.shape or not np.array_equal(box.faces, whole.faces):
                differ.append(st.name)
            else:
                worst = max(worst, float(np.abs(box.points_ras_mm - whole.points_ras_mm).max()))
    print(f"{preset} meshes at {step:g} mm, {len(body.anatomy.structures)} structures: "
          f"each box's fascia {seconds['box']:.1f} s, the whole body's {seconds['whole']:.1f} s "
          f"(ratio {seconds['whole'] / seconds['box']:.2f}); triangles differ: "
          f"{differ or 'none'}; largest vertex difference elsewhere {worst:.4f} mm")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--shapes", nargs="+", default=["128,128,160"])
    parser.add_argument("--preset", default="android")
    parser.add_argument("--meshes", type=float, metavar="STEP",
                        help="compare the structure meshes' two fascia instead")
    args = parser.parse_args(argv)
    if args.meshes:
        compare_meshes(args.preset, args.meshes)
        return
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
