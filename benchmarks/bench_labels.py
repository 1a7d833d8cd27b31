"""The label map of a transfer (``transfer.anatomy_labels``: every structure voxelised on the
scan's grid), against two implementations it replaced, each kept here as a baseline:

``samples``
    the surface sampled every half of the grid's finest spacing in millimetres, through
    ``surface_samples``, then rounded (before 2026-12-21; now every half voxel along each of
    the grid's axes);
``winding``
    the winding number read at libigl's full accuracy at every point, its hierarchy built
    again at each call (before 2026-12-24; now read at a lower accuracy first and again at
    the full one near half a turn, ``mesh_ops.winds_around``, the hierarchy built once).

On the built-in reference's structures (or a reference's, ``--reference``) on grids a user's
scans have, or on a saved anatomy on a scan's grid.

    python benchmarks/bench_labels.py                    # CHAOS-like and CT-like grids
    python benchmarks/bench_labels.py --mesh-step 3 --baseline samples
    python benchmarks/bench_labels.py --reference sample_configs/reference_bodyparts3d.yaml
    python benchmarks/bench_labels.py --anatomy FOLDER --scan SCAN.nii.gz   # a transfer's

Grids: 256x256x37 at 1.25x1.25x7.7 mm (a CHAOS MRI) and 200x160x220 at 2 mm (a CT), both over
the reference's trunk. Prints, per grid, both times and their ratio, how many of the
structures' voxelisations differ between the two (``samples``: on an isotropic grid none
should, the same samples; ``winding``: none should), and the voxels that differ as a share of
the voxels inside. Asserts nothing.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def previous_sample_voxels(surface, affine, step=0.5):
    """The voxels of every sample, as the previous implementation had them (before
    2026-12-21): ``surface_samples`` every ``step`` of the grid's finest spacing (mm), then
    rounded."""
    from mri_anatomy.mesh_ops import surface_samples

    step_mm = step * float(np.linalg.norm(affine[:3, :3], axis=0).min())
    pts, _, _ = surface_samples(surface, step_mm)
    return np.rint((pts - affine[:3, 3]) @ np.linalg.inv(affine[:3, :3]).T).astype(np.int64)


def previous_winds_around(surface, points, *, tree=None):
    """Whether ``surface`` winds around each point half a turn, as the previous
    implementation read it (before 2026-12-24): libigl's fast winding number at its full
    accuracy everywhere, its hierarchy built at each call (``tree`` is not read: while this
    runs, ``mesh_ops.winding_tree`` builds none)."""
    import igl

    points = np.ascontiguousarray(np.asarray(points, float).reshape(-1, 3))
    if not len(points) or not len(surface.faces):
        return np.zeros(len(points), bool)
    w = igl.fast_winding_number(np.ascontiguousarray(surface.points_ras_mm, float),
                                np.ascontiguousarray(surface.faces, np.int64), points)
    return (w if surface.volume_mm3() >= 0 else -w) >= 0.5


def _grids(args):
    """name -> (structures, affine, shape)."""
    if args.anatomy:
        import mri_anatomy as ma

        anatomy = ma.load_reference(args.anatomy)
        scan = ma.load_volume(args.scan)
        return {f"{args.scan} {scan.shape}": (list(anatomy.structures), scan.affine,
                                              scan.shape)}
    from mri_anatomy.reference import phantom_reference

    t0 = time.perf_counter()
    if args.reference:
        import mri_anatomy as ma

        reference = ma.load_reference(args.reference)
    else:
        reference = phantom_reference(step_mm=args.mesh_step)
    structures = list(reference.structures)
    print(f"{reference} in {time.perf_counter() - t0:.1f} s (not counted)")
    points = np.vstack([s.mesh.points_ras_mm for s in structures])
    centre = np.median(points, axis=0)
    out = {}
    for name, (spacing, shape) in {
            "CHAOS-like 256x256x37 at 1.25x1.25x7.7 mm": ((1.25, 1.25, 7.7), (256, 256, 37)),
            "CT-like 200x160x220 at 2 mm": ((2.0, 2.0, 2.0), (200, 160, 220))}.items():
        affine = np.diag([*spacing, 1.0])
        affine[:3, 3] = centre - np.asarray(spacing) * (np.asarray(shape) - 1) / 2
        out[name] = (structures, affine, shape)
    return out


def main(argv=None):
    from mri_anatomy import mesh_ops

    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--mesh-step", type=float, default=2.0)
    parser.add_argument("--anatomy", help="a saved reference (save_reference's folder)")
    parser.add_argument("--scan", help="the scan whose grid it is voxelised on")
    parser.add_argument("--reference", help="a reference (a config, or a saved folder) "
                                            "instead of the built-in one, on the same grids")
    parser.add_argument("--baseline", choices=("winding", "samples"), default="winding")
    args = parser.parse_args(argv)
    if bool(args.anatomy) != bool(args.scan):
        parser.error("--anatomy and --scan go together")
    name_of = {"samples": "_sample_voxels", "winding": "winds_around"}[args.baseline]
    previous = {"samples": previous_sample_voxels, "winding": previous_winds_around}[
        args.baseline]
    current, tree = getattr(mesh_ops, name_of), mesh_ops.winding_tree
    for name, (structures, affine, shape) in _grids(args).items():
        seconds, masks = {}, {}
        for label, fn in (("previous", previous), ("now", current)):
            setattr(mesh_ops, name_of, fn)
            if label == "previous" and args.baseline == "winding":
                mesh_ops.winding_tree = lambda surface: None
            try:
                t0 = time.perf_counter()
                masks[label] = [mesh_ops._voxelize(s.mesh, affine, shape, True, "winding")
                                for s in structures]
                seconds[label] = time.perf_counter() - t0
            finally:
                setattr(mesh_ops, name_of, current)
                mesh_ops.winding_tree = tree
        pairs = list(zip(masks["previous"], masks["now"]))
        differ = sum(not np.array_equal(a, b) for a, b in pairs)
        changed = sum(int((a != b).sum()) for a, b in pairs)
        inside = sum(int(a.sum()) for a, _ in pairs)
        worst = max((float((a != b).sum()) / max(int(a.sum()), 1), s.name)
                    for (a, b), s in zip(pairs, structures))
        print(f"{name}: {len(structures)} structures, previous ({args.baseline}) "
              f"{seconds['previous']:.1f} s, "
              f"now {seconds['now']:.1f} s, ratio {seconds['now'] / seconds['previous']:.2f}; "
              f"{differ} voxelisations differ, by {changed} voxels of {inside} inside "
              f"({changed / max(inside, 1):.4%}; the most: {worst[1]}, {worst[0]:.2%})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
