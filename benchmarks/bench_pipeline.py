"""The whole pipeline on phantom subjects, stage by stage: segmentation, forest, skin
registration, fat map, transfer (erosion, the two fields, bones, warp).

    python benchmarks/bench_pipeline.py                       # 64x31x171 whole body, 256x256x200
    python benchmarks/bench_pipeline.py --grids 64,31,171:whole --repeat 5  # the first, 5 times

The first grid is the paper's 64x171x31 (width x height x depth) as a scan of the whole body
(x, y = depth, z = height); the second a trunk scan. The reference (the built-in lean phantom
with every structure's mesh) is built once, before the clock starts, as a user's cached
reference would be. Subjects start from landmark pairs (as the paper starts by hand); the run is
`mri_anatomy.pipeline.run`, whose interpolation grid follows the scan (its voxel size, 4 mm at
finest). Prints seconds per stage and in all; asserts nothing. The paper: about five minutes in
all.
"""

from __future__ import annotations

import argparse
import time


def main(argv=None):
    from mri_anatomy.params import PipelineParams
    from mri_anatomy.phantom import PhantomBody, PhantomParams, ScanParams, make_subject
    from mri_anatomy.pipeline import run
    from mri_anatomy.reference import phantom_reference
    from mri_anatomy.register import RegisterParams

    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--grids", nargs="+", default=["64,31,171:whole", "256,256,200:trunk"])
    parser.add_argument("--preset", default="gynoid")
    parser.add_argument("--mesh-step", type=float, default=3.0)
    parser.add_argument("--repeat", type=int, default=1,
                        help="run each subject this many times; prints every run, then the "
                             "best and the median (this machine's timings vary by 10-20 %%)")
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    reference = phantom_reference(structures=True, step_mm=args.mesh_step)
    print(f"reference: {reference} in {time.perf_counter() - t0:.1f} s (not counted)")
    names = ("L1", "L5", "T10", "hip_right", "hip_left")
    ref_marks = PhantomBody(PhantomParams()).landmarks()
    for text in args.grids:
        grid, _, region = text.partition(":")
        shape = tuple(int(v) for v in grid.split(","))
        subject = make_subject(PhantomParams.preset(args.preset),
                               ScanParams(contrast="t1", shape=shape, region=region or "trunk"))
        marks = subject.body.landmarks()
        register = RegisterParams(init="landmarks",
                                  landmarks_reference=tuple(tuple(ref_marks[n]) for n in names),
                                  landmarks_subject=tuple(tuple(marks[n]) for n in names))
        totals = []
        for _ in range(max(1, args.repeat)):
            t0 = time.perf_counter()
            result = run(subject.image, reference=reference, contrast="t1",
                         params=PipelineParams(register=register))
            total = time.perf_counter() - t0
            totals.append(total)
            stages = {k.replace("_s", ""): v for k, v in result.timings.items()}
            spacing = "x".join(f"{s:.1f}" for s in subject.image.spacing)
            fold = result.diagnostics["transfer"]["foldovers"]
            print(f"{'x'.join(map(str, shape))} ({spacing} mm, {region}): total {total:.1f} s; "
                  + ", ".join(f"{k} {v:.1f}" for k, v in stages.items())
                  + f"; Jacobian min {fold['jacobian_min']:.2f}")
        if len(totals) > 1:
            print(f"{'x'.join(map(str, shape))}: best {min(totals):.1f} s, median "
                  f"{sorted(totals)[len(totals) // 2]:.1f} s of {len(totals)} runs")

if __name__ == "__main__":
    main()
