"""Skin registration on phantom pairs whose true correspondence is known: this package's ICP
with shape matching against trimesh's non-rigid ICP (``nricp_amberg``, Amberg et al. 2007) on
the same pairs, from the same landmark initialisation.

    python benchmarks/bench_register.py                  # android and gynoid abdomen, 2 mm

Prints, per pair and method: wall time, mean distance from the deformed reference skin to the
subject's (over their overlap), and the correspondence error against the phantom's truth
(median and 90th percentile, mm). trimesh's method runs on the reference skin cropped to the
subject's field of view (plus a margin) and decimated, since it solves one sparse system over
every vertex per iteration; ours runs on the whole reference skin. Asserts nothing.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def truth_error(subject_body, ref_body, points, ref_points):
    z_s, a_s = subject_body.trunk_coordinates(points)
    z_r, a_r = ref_body.trunk_coordinates(ref_points)
    trunk = (z_s > 1000) & (z_s < 1300)
    err = np.linalg.norm(ref_body.trunk_point(z_s[trunk], a_s[trunk])
                         - ref_body.trunk_point(z_r[trunk], a_r[trunk]), axis=1)
    return float(np.median(err)), float(np.percentile(err, 90))


def main(argv=None):
    import trimesh

    from mri_anatomy.mesh_ops import closest_points, mask_surface
    from mri_anatomy.phantom import PhantomBody, PhantomParams, ScanParams, make_subject
    from mri_anatomy.reference import phantom_reference
    from mri_anatomy.affines import apply_affine, fit_similarity
    from mri_anatomy.register import RegisterParams, correspondence, register_skin
    from mri_anatomy.surface import Surface

    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--presets", nargs="+", default=["android", "gynoid"])
    parser.add_argument("--voxel", type=float, default=2.0)
    parser.add_argument("--nricp-faces", type=int, default=20000,
                        help="decimate the cropped reference to about this many triangles")
    args = parser.parse_args(argv)
    names = ("L1", "L5", "T10", "hip_right", "hip_left")
    ref = phantom_reference(structures=False)
    ref_body = PhantomBody(PhantomParams())
    ref_marks = np.array([ref_body.landmarks()[n] for n in names])
    print(f"{'pair':>8} {'method':>14} {'seconds':>8} {'mean dist mm':>12} "
          f"{'corr median':>11} {'corr p90':>9}")
    for preset in args.presets:
        params = PhantomParams.preset(preset, arms=False)
        subject = make_subject(params, ScanParams(contrast="t1", shape=(200, 140, 160),
                                                  spacing_mm=(args.voxel,) * 3,
                                                  region="abdomen"))
        skin = mask_surface(subject.labels.data > 0, subject.affine)
        marks = np.array([subject.body.landmarks()[n] for n in names])
        tissue = subject.tissue_labels()
        points = tissue.ijk_to_ras(np.argwhere(tissue.data == 1))

        t0 = time.perf_counter()
        reg = register_skin(ref, skin, RegisterParams(
            init="landmarks", landmarks_reference=tuple(map(tuple, ref_marks)),
            landmarks_subject=tuple(map(tuple, marks))))
        t_ours = time.perf_counter() - t0
        corr = correspondence(reg, points)
        med, p90 = truth_error(subject.body, ref_body, points, corr.reference_points)
        print(f"{preset:>8} {'shape matching':>14} {t_ours:8.1f} "
              f"{reg.diagnostics['mean_distance_mm']:12.2f} {med:11.2f} {p90:9.2f}")

        # trimesh: the same initial similarity, the reference cropped to the field of view
        init = fit_similarity(ref_marks, marks)
        moved = apply_affine(init, ref.skin.points_ras_mm)
        lo, hi = skin.bounds_ras_mm
        inside = np.all((moved >= lo - 30) & (moved <= hi + 30), axis=1)
        faces = ref.skin.faces[inside[ref.skin.faces].all(1)]
        crop = trimesh.Trimesh(moved, faces, process=False)
        crop.remove_unreferenced_vertices()
        if len(crop.faces) > args.nricp_faces:
            import pyvista as pv

            mesh = pv.PolyData.from_regular_faces(np.asarray(crop.vertices),
                                                  np.asarray(crop.faces))
            mesh = mesh.decimate(1.0 - args.nricp_faces / len(crop.faces))
            crop = trimesh.Trimesh(np.asarray(mesh.points), mesh.regular_faces, process=False)
        rest = np.linalg.solve(init[:3, :3], (np.asarray(crop.vertices) - init[:3, 3]).T).T
        target = trimesh.Trimesh(skin.points_ras_mm, skin.faces, process=False)
        t0 = time.perf_counter()
        out = trimesh.registration.nricp_amberg(crop, target, distance_threshold=20.0,
                                                steps=[[0.02, 0, 0.5, 10], [0.007, 0, 0.5, 10],
                                                       [0.002, 0, 0.0, 10]])
        t_tm = time.perf_counter() - t0
        deformed = Surface(out, np.asarray(crop.faces))
        d = closest_points(skin, out).distance
        cp = closest_points(deformed, points)
        rest_pts = cp.interpolate(deformed, rest)
        med, p90 = truth_error(subject.body, ref_body, points, rest_pts)
        print(f"{preset:>8} {'nricp_amberg':>14} {t_tm:8.1f} {np.mean(d[d < 40]):12.2f} "
              f"{med:11.2f} {p90:9.2f}")


if __name__ == "__main__":
    main()
