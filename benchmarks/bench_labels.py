"""The label map of a transfer (``transfer.anatomy_labels``: every structure voxelised on the
scan's grid), against the implementation it replaced (every sample of every triangle listed
with its triangle and weights, then rounded; kept here as the baseline), on the built-in
reference's structures and on grids a user's scans have.

    python benchmarks/bench_labels.py                    # CHAOS-like and CT-like grids
    python benchmarks/bench_labels.py --mesh-step 3

Grids: 256x256x37 at 1.25x1.25x7.7 mm (a CHAOS MRI) and 200x160x220 at 2 mm (a CT), both over
the reference's trunk. Prints, per grid, both times and their ratio, and how many of the
structures' voxelisations differ between the two (they should not: the same samples, rounded
the same way). Asserts nothing.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def previous_sample_voxels(surface, affine, step_mm):
    """The voxels of every sample, as the previous implementation had them (before
    2026-12-21): ``surface_samples`` whole (positions, triangles, weights), then rounded."""
    from mri_anatomy.mesh_ops import surface_samples

    pts, _, _ = surface_samples(surface, step_mm)
    return np.rint((pts - affine[:3, 3]) @ np.linalg.inv(affine[:3, :3]).T).astype(np.int64)


def main(argv=None):
    from mri_anatomy import mesh_ops
    from mri_anatomy.reference import phantom_reference

    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--mesh-step", type=float, default=2.0)
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    reference = phantom_reference(step_mm=args.mesh_step)
    structures = list(reference.structures)
    print(f"{reference} in {time.perf_counter() - t0:.1f} s (not counted)")
    points = np.vstack([s.mesh.points_ras_mm for s in structures])
    centre = np.median(points, axis=0)
    grids = {"CHAOS-like 256x256x37 at 1.25x1.25x7.7 mm": ((1.25, 1.25, 7.7), (256, 256, 37)),
             "CT-like 200x160x220 at 2 mm": ((2.0, 2.0, 2.0), (200, 160, 220))}
    current = mesh_ops._sample_voxels
    for name, (spacing, shape) in grids.items():
        affine = np.diag([*spacing, 1.0])
        affine[:3, 3] = centre - np.asarray(spacing) * (np.asarray(shape) - 1) / 2
        seconds, masks = {}, {}
        for label, fn in (("previous", previous_sample_voxels), ("now", current)):
            mesh_ops._sample_voxels = fn
            try:
                t0 = time.perf_counter()
                masks[label] = [mesh_ops._voxelize(s.mesh, affine, shape, True, "winding")
                                for s in structures]
                seconds[label] = time.perf_counter() - t0
            finally:
                mesh_ops._sample_voxels = current
        differ = sum(not np.array_equal(a, b) for a, b in zip(masks["previous"], masks["now"]))
        print(f"{name}: {len(structures)} structures, previous {seconds['previous']:.1f} s, "
              f"now {seconds['now']:.1f} s, ratio {seconds['now'] / seconds['previous']:.2f}; "
              f"{differ} voxelisations differ")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
