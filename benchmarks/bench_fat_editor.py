"""The fat editor's speed: precomputing the weights for a whole-body skin, and recombining them
after a parameter change.

    python benchmarks/bench_fat_editor.py [--grid-mm 12] [--texture-size 512]

The skin is the built-in reference's (about 150 000 vertices: more than the 100 000 of the
target) with all its bones grouped into the editor's default handles. Prints the precompute's
stages, the recombination (the handles' baked textures summed with the new parameters) and,
as the baseline run in the same process, what a change would cost without the baked textures:
the per-vertex thickness baked into a texture again. Targets: precompute <= 60 s, recombine
<= 50 ms. Asserts nothing.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main(argv=None):
    from mri_anatomy.fat_editor import WeightsParams, bone_handles, fat_weights
    from mri_anatomy.fatmap import bake_fatmap
    from mri_anatomy.phantom import PhantomBody, PhantomParams
    from mri_anatomy.reference import phantom_reference

    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--grid-mm", type=float, default=12.0)
    parser.add_argument("--texture-size", type=int, default=512)
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args(argv)
    bones = [s.name for s in PhantomBody(PhantomParams()).anatomy.structures
             if s.tissue_class == "bone"]
    t0 = time.perf_counter()
    ref = phantom_reference(structures=bones, step_mm=4.0)
    print(f"reference: {ref.skin.n_points} skin vertices, {len(bones)} bones, built in "
          f"{time.perf_counter() - t0:.1f} s (not counted)")
    handles = bone_handles(ref.of_class("bone"))
    t0 = time.perf_counter()
    fw = fat_weights(ref.skin, handles, reference=ref.name,
                     params=WeightsParams(grid_mm=args.grid_mm, texture_size=args.texture_size))
    pre = time.perf_counter() - t0
    s = fw.report["seconds"]
    print(f"precompute: {pre:.1f} s for {len(handles)} handles on a {args.grid_mm:g} mm grid "
          f"({fw.report['unknowns']} unknowns, {fw.report['iterations']} ADMM iterations): "
          f"weights {s['weights']:.1f} s, skin {s['skin']:.1f} s, bake {s['bake']:.1f} s "
          f"(target <= 60 s)")
    rng = np.random.default_rng(0)
    params = [rng.uniform(0.0, 0.5, len(handles)) for _ in range(args.repeats)]
    t0 = time.perf_counter()
    for p in params:
        fw.fatmap(p)
    fast = (time.perf_counter() - t0) / args.repeats
    t0 = time.perf_counter()
    for p in params[:3]:
        bake_fatmap(fw.uv, fw.thickness(p), size=args.texture_size, reference=ref.name)
    slow = (time.perf_counter() - t0) / 3
    t0 = time.perf_counter()
    for p in params:
        fw.thickness(p)
    vertex = (time.perf_counter() - t0) / args.repeats
    print(f"recombine: {1000 * fast:.1f} ms per change for a {args.texture_size}^2 fat map "
          f"(target <= 50 ms); per-vertex thickness alone {1000 * vertex:.1f} ms; baseline "
          f"(bake the vertices again) {1000 * slow:.0f} ms: {slow / fast:.0f}x")


if __name__ == "__main__":
    main()
