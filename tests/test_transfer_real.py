"""Cross-subject transfer on real data: the BodyParts3D male into the CT torso of
../shared/data/scans/ct_torso (skin and fat from its CT, a field of view from the thighs to the
lower chest and cut at both flanks), compared with the scan's TotalSegmentator label map.

Two starts: the chain's own, with its default options (a new user's run: the reference placed
by the scan's content, the CT's bone held, the organs and muscles refined by the scan), and one
from landmarks a user would place (here the centroids of four bones taken from the label map
itself; the skin, fat and bone fits alone)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from .conftest import REPO, data_path

pytestmark = [pytest.mark.data, pytest.mark.slow]

#: BodyParts3D structure -> TotalSegmentator names it is compared with.
PAIRS = {
    "bone_vert_lumbar": [f"vertebrae_L{i}" for i in range(1, 6)],
    "bone_sacrum": ["sacrum"],
    "bone_hip_bone_L": ["hip_left"], "bone_hip_bone_R": ["hip_right"],
    "bone_femur_L": ["femur_left"], "bone_femur_R": ["femur_right"],
    "organ_kidney_L": ["kidney_left"], "organ_kidney_R": ["kidney_right"],
    "organ_liver": ["liver"], "organ_spleen": ["spleen"],
    "muscle_iliopsoas_L": ["iliopsoas_left"], "muscle_iliopsoas_R": ["iliopsoas_right"],
    "muscle_gluteus_maximus_L": ["gluteus_maximus_left"],
    "muscle_gluteus_maximus_R": ["gluteus_maximus_right"],
    "muscle_gluteus_medius_L": ["gluteus_medius_left"],
    "muscle_gluteus_medius_R": ["gluteus_medius_right"],
}
#: The 21 structures the real-scan figures are given for (``benchmarks/bench_real.py``): PAIRS,
#: and the stomach, pancreas, gallbladder and deep back muscles.
SCORED = {**PAIRS, "organ_stomach": ["stomach"], "organ_pancreas": ["pancreas"],
          "organ_gallbladder": ["gallbladder"],
          "muscle_erector_spinae_L": ["autochthon_left"],
          "muscle_erector_spinae_R": ["autochthon_right"]}
#: Landmarks a user would place: (reference structures, target label names).
LANDMARKS = [(["bone_vert_lumbar"], PAIRS["bone_vert_lumbar"]), (["bone_sacrum"], ["sacrum"]),
             (["bone_hip_bone_L"], ["hip_left"]), (["bone_hip_bone_R"], ["hip_right"])]


@pytest.fixture(scope="module")
def scan():
    import mri_anatomy as ma
    from mri_anatomy.register import RegisterParams

    folder = data_path("scans", "ct_torso")
    data_path("reference", "bodyparts3d", "names.csv")
    ref = ma.load_reference(REPO / "sample_configs" / "reference_bodyparts3d.yaml")
    image = ma.load_volume(folder / "ct.nii.gz")
    names = json.loads(data_path("scans", "totalseg_class_maps.json").read_text())["total"]
    labels = ma.load_labels(folder / "seg_total_fast_multilabel.nii.gz")
    ids = {n: int(i) for i, n in names.items()}

    def truth(target_names):
        return np.isin(labels.data, [ids[n] for n in target_names])

    def centroid_ref(names_):
        return np.vstack([ref.structure(n).mesh.points_ras_mm for n in names_]).mean(0)

    marks_ref = tuple(tuple(centroid_ref(r)) for r, _ in LANDMARKS)
    marks_tgt = tuple(tuple(labels.ijk_to_ras(np.argwhere(truth(t))).mean(0))
                      for _, t in LANDMARKS)
    register = {"landmarks": RegisterParams(init="landmarks", landmarks_reference=marks_ref,
                                            landmarks_subject=marks_tgt)}

    def run(init):
        if init == "default":
            result = ma.run(image, reference=ref, contrast="ct", progress=False)
            return result, result.transfer
        # from landmarks: the skin, fat and bone fits alone (the CT's own bone is not held,
        # found: none; tests/test_constraints_real.py measures that), and the transfer's
        # anatomy is what is scored, so the scan's refinement of it is not run
        from mri_anatomy.constraints import ConstraintParams
        from mri_anatomy.placement import PlaceParams
        from mri_anatomy.refine import RefineParams

        result = ma.run(image, reference=ref, contrast="ct", progress=False,
                        params=ma.PipelineParams(register=register[init],
                                                 place=PlaceParams(method="skin"),
                                                 constrain=ConstraintParams(found="none"),
                                                 refine=RefineParams(method="none")))
        return result, result.transfer

    return ref, image, truth, run


def _rows(ref, image, truth, fm, anatomy, pairs=PAIRS):
    """Per structure of ``pairs``: (name, metrics of the initial alignment, of ``anatomy``:
    the transfer's, or the chain's after its refinement)."""
    from mri_anatomy.mesh_ops import voxelize
    from mri_anatomy.metrics import compare_masks, voxel_spacing
    from mri_anatomy.affines import apply_affine

    init = fm.registration.initial_transform
    spacing = voxel_spacing(image.affine)
    rows = []
    for name, target_names in pairs.items():
        gold = truth(target_names)
        mesh = ref.structure(name).mesh
        before = voxelize(mesh.with_points(apply_affine(init, mesh.points_ras_mm)),
                          image.affine, image.shape, centres=True)
        after = voxelize(anatomy.structure(name).mesh, image.affine, image.shape,
                         centres=True)
        rows.append((name, compare_masks(before, gold, spacing),
                     compare_masks(after, gold, spacing)))
    print(f"\ninit={fm.registration.init_method}")
    print(f"{'structure':26s} Dice init -> transfer   ASSD mm init -> transfer")
    for name, b, a in rows:
        print(f"{name:26s} {b['dice']:.3f} -> {a['dice']:.3f}        "
              f"{b['assd_mm']:6.1f} -> {a['assd_mm']:6.1f}")
    # ASSD over the structures both place somewhere (a structure outside the field of view
    # has none); Dice over all of them
    both = [r for r in rows if np.isfinite(r[1]["assd_mm"]) and np.isfinite(r[2]["assd_mm"])]
    dice_b, dice_a = (np.mean([r[i]["dice"] for r in rows]) for i in (1, 2))
    assd_b, assd_a = (np.mean([r[i]["assd_mm"] for r in both]) for i in (1, 2))
    print(f"{'mean':26s} {dice_b:.3f} -> {dice_a:.3f}        {assd_b:6.1f} -> {assd_a:6.1f}")
    return rows, (dice_b, dice_a), (assd_b, assd_a)


ORGANS = ("organ_kidney_L", "organ_kidney_R", "organ_liver", "organ_spleen")


def test_a_new_users_run_places_and_transfers_the_anatomy(scan):
    """The chain with its default options, as a new user runs it (no label map used): placed
    by the scan's content, the lumbar vertebrae within 15 mm of theirs along the body axis;
    the 21 structures' mean Dice above the real scans' target (0.45); and the result better
    than its initial alignment alone, on the mean Dice and the mean surface distance."""
    from mri_anatomy.affines import apply_affine

    ref, image, truth, run = scan
    fm, result = run("default")
    assert fm.registration.init_method == "image"
    rows, (dice_b, dice_a), (assd_b, assd_a) = _rows(ref, image, truth, fm, fm.anatomy, SCORED)
    lumbar = fm.anatomy.structure("bone_vert_lumbar").mesh.points_ras_mm[:, 2].mean()
    true_lumbar = apply_affine(image.affine, np.argwhere(truth(PAIRS["bone_vert_lumbar"])))
    along = float(lumbar - true_lumbar[:, 2].mean())
    print(f"lumbar vertebrae along the axis: {along:+.1f} mm")
    # measured: Dice 0.431 -> 0.562, ASSD 8.6 -> 6.8 mm, the lumbar vertebrae -6.7 mm; the
    # guard leaves 0.04 for the libraries' versions (ITK's registrations move a figure or two)
    assert abs(along) <= 15.0
    assert dice_a >= 0.52
    assert dice_a > dice_b + 0.08
    assert assd_a < assd_b - 1.0
    assert fm.anatomy.names == ref.names
    assert result.diagnostics["foldovers"]["nonpositive_share"] < 1e-3


def test_transfer_from_landmarks_on_pelvic_bones_organs_and_muscles(scan):
    ref, image, truth, run = scan
    fm, result = run("landmarks")
    rows, (dice_b, dice_a), _ = _rows(ref, image, truth, fm, result.anatomy)
    # The landmarks place the lumbar spine, sacrum and hips on centroids taken from the label
    # map itself: for those bones it is close to the best a 4-point fit can do, and the
    # transfer, which sees only the skin and the fat, does not beat it on the mean of all
    # sixteen (0.411 -> 0.400 here; the sacrum is moved 8 mm forward by the flattened back of
    # a subject lying on the table). It must beat it on the organs the landmarks did not place,
    # and keep the landmarked bones near where the landmarks put them.
    organs = [r for r in rows if r[0] in ORGANS]
    assert np.mean([a["dice"] for _, _, a in organs]) > \
        np.mean([b["dice"] for _, b, _ in organs]) + 0.03
    assert np.mean([a["assd_mm"] for _, _, a in organs]) < \
        np.mean([b["assd_mm"] for _, b, _ in organs])
    bones = [r for r in rows if r[0].startswith("bone_")]
    assert np.mean([a["dice"] for _, _, a in bones]) > \
        np.mean([b["dice"] for _, b, _ in bones]) - 0.06
    assert dice_a > dice_b - 0.03
    # every structure is there, and the field holds (almost) no folds
    assert result.anatomy.names == ref.names
    assert result.diagnostics["foldovers"]["nonpositive_share"] < 1e-3
