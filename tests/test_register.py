"""Skin registration and fat maps against the phantom's true correspondence and thickness."""

from __future__ import annotations

import numpy as np
import pytest

from mri_anatomy.fatmap import average_fatmaps, bake_fatmap
from mri_anatomy.io import load_fatmap, save_fatmap
from mri_anatomy.mesh_ops import mask_surface
from mri_anatomy.phantom import PhantomBody, PhantomParams, ScanParams, make_subject
from mri_anatomy.reference import phantom_reference
from mri_anatomy.register import RegisterParams, correspondence, register_skin
from mri_anatomy.thickness import thickness_forest

VOXEL = 2.0
LANDMARKS = ("L1", "L5", "T10", "hip_right", "hip_left")


@pytest.fixture(scope="module")
def reference():
    return phantom_reference(structures=False)


def _landmarks(body: PhantomBody):
    marks = body.landmarks()
    return tuple(map(tuple, (marks[n] for n in LANDMARKS)))


SUBJECTS = {
    # more fat, fat on the belly: same height
    "android": (PhantomParams.preset("android", arms=False), "abdomen"),
    # shorter, narrower frame, fat on the hips; moved and turned in the scanner
    "gynoid": (PhantomParams.preset("gynoid", arms=False, shift_mm=(15.0, -10.0, 25.0),
                                    rotation_deg=(0.0, 0.0, 6.0)), "abdomen"),
}


@pytest.fixture(scope="module", params=sorted(SUBJECTS))
def registered(request, reference):
    params, region = SUBJECTS[request.param]
    subject = make_subject(params, ScanParams(contrast="t1", shape=(200, 140, 160),
                                              spacing_mm=(VOXEL,) * 3, region=region))
    skin = mask_surface(subject.labels.data > 0, subject.affine)
    init = RegisterParams(init="landmarks",
                          landmarks_reference=_landmarks(PhantomBody(PhantomParams())),
                          landmarks_subject=_landmarks(subject.body))
    return request.param, subject, register_skin(reference, skin, init)


def test_registered_skin_lies_on_the_subject(registered):
    name, _, reg = registered
    d = reg.diagnostics
    assert d["mean_distance_mm"] <= 0.5 * VOXEL, d
    assert d["subject_to_reference_mean_mm"] <= 0.5 * VOXEL, d
    assert d["overlap_share"] > 0.08  # the abdomen is a fair part of the whole body's skin


def test_correspondence_matches_the_true_anatomy(registered):
    """Each subject skin voxel's reference point against the truth: the reference point with
    the same anatomical trunk coordinates (height in the reference frame, angle on the lean
    trunk's cross-section)."""
    name, subject, reg = registered
    tissue = subject.tissue_labels()
    points = tissue.ijk_to_ras(np.argwhere(tissue.data == 1))
    corr = correspondence(reg, points)
    z_s, a_s = subject.body.trunk_coordinates(points)
    ref_body = PhantomBody(PhantomParams())
    z_r, a_r = ref_body.trunk_coordinates(corr.reference_points)
    trunk = (z_s > 1000) & (z_s < 1300)
    assert trunk.sum() > 10_000
    err = np.linalg.norm(ref_body.trunk_point(z_s[trunk], a_s[trunk])
                         - ref_body.trunk_point(z_r[trunk], a_r[trunk]), axis=1)
    assert np.median(err) <= 2 * VOXEL, (name, np.median(err), np.percentile(err, 90))
    # and the deformed reference skin passes through every subject skin voxel
    assert np.median(corr.distance_mm) <= 0.5 * VOXEL


def test_fat_map_round_trip(registered, tmp_path):
    name, subject, reg = registered
    forest = thickness_forest(subject.tissue_labels())
    points = forest.skin_points_ras()
    corr = correspondence(reg, points)
    fm = bake_fatmap(corr.uv, forest.thickness_mm, reference="phantom",
                     provenance={"atlas": "segment", "subject": name})
    truth = subject.true_thickness(points)
    with_fat = truth > 0
    back = fm.sample(corr.uv)
    err = np.abs(back - truth)[with_fat]
    assert np.median(err) <= VOXEL, (name, np.median(err))
    # saved and read back exactly; the picture is written
    path = save_fatmap(fm, tmp_path / "fatmap.npz")
    again = load_fatmap(path)
    np.testing.assert_array_equal(again.texture_mm, fm.texture_mm)
    assert again.provenance["subject"] == name and again.reference == "phantom"
    from mri_anatomy.viz import figure_png, plot_fatmap

    assert len(figure_png(plot_fatmap(fm))) > 10_000


def test_init_by_moments_on_a_whole_body(reference):
    """A whole-body subject: the reference skin itself, moved, scaled, with a fatter belly;
    the true correspondence is vertex to vertex."""
    skin = reference.skin
    pts = skin.points_ras_mm
    rng = np.random.default_rng(3)
    keep = np.unique(rng.integers(0, len(pts), 40_000))
    belly = np.exp(-((pts[:, 2] - 100) ** 2) / (2 * 80.0 ** 2)) * (pts[:, 1] > 0)
    moved = pts + skin.vertex_normals() * (12.0 * belly)[:, None]
    angle = np.deg2rad(4.0)
    rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0],
                    [0, 0, 1]])
    moved = 1.04 * moved @ rot.T + [30.0, -20.0, 50.0]
    subject = skin.with_points(moved)
    reg = register_skin(skin, subject, RegisterParams(init="auto"))
    assert reg.init_method == "moments" and reg.diagnostics["init"] == "moments"
    assert reg.diagnostics["mean_distance_mm"] <= 0.5 * VOXEL
    corr = correspondence(reg, moved[keep])
    err = np.linalg.norm(corr.reference_points - pts[keep], axis=1)
    assert np.median(err) <= 2 * VOXEL, np.median(err)


def test_average_of_fat_maps():
    rng = np.random.default_rng(0)
    uv = rng.random((200_000, 2))
    a = bake_fatmap(uv, 10.0 + 5 * uv[:, 0], size=64, reference="r")
    b = bake_fatmap(uv[uv[:, 1] < 0.5], 20.0 + 5 * uv[uv[:, 1] < 0.5, 0], size=64,
                    reference="r")
    mean = average_fatmaps([a, b])
    probe = np.array([[0.5, 0.25], [0.5, 0.75]])
    # both measured the lower half: their mean; only the first the upper half
    np.testing.assert_allclose(mean.sample(probe), [(12.5 + 22.5) / 2, 12.5], atol=0.3)
    with pytest.raises(ValueError, match="reference"):
        average_fatmaps([a, bake_fatmap(uv, uv[:, 0], size=64, reference="other")])
    with pytest.raises(ValueError, match="shape"):
        average_fatmaps([a, bake_fatmap(uv, uv[:, 0], size=32, reference="r")])


def test_fat_map_bad_file_is_named(tmp_path):
    from mri_anatomy.errors import InputError

    bad = tmp_path / "x.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(InputError, match="x.npz"):
        load_fatmap(bad)


def test_search_places_a_partial_skin_moved_across_and_along_the_body(reference):
    """A field of view from the hips to the lower chest: the reference skin's band, scaled and
    moved across the body's axis as well as along it. The search must find where the band
    lies, and its centre across the axis (the side it moves the subject is what it returns)."""
    from mri_anatomy.register import initial_alignment

    skin = reference.skin
    z = skin.points_ras_mm[:, 2]
    lo, hi = np.percentile(z, [45, 70])
    faces = skin.faces[(z[skin.faces] >= lo).all(1) & (z[skin.faces] <= hi).all(1)]
    used = np.unique(faces)
    remap = np.full(skin.n_points, -1)
    remap[used] = np.arange(len(used))
    truth = np.diag([1.06, 1.06, 1.06, 1.0])
    truth[:3, 3] = [25.0, -30.0, 60.0]
    band = skin.points_ras_mm[used]
    subject = type(skin)(band @ truth[:3, :3].T + truth[:3, 3], remap[faces])
    m, method = initial_alignment(skin, subject, RegisterParams(init="auto"))
    assert method == "search"
    err = np.linalg.norm(band @ m[:3, :3].T + m[:3, 3] - subject.points_ras_mm, axis=1)
    assert np.mean(err) < 8.0, np.mean(err)


@pytest.mark.slow
def test_controls_follow_a_coarse_scan(reference):
    """A scan of 11 mm voxels drives the reference skin by controls as far apart as its finest
    voxel (10.5 mm here), not 8 mm; a spacing the user sets is kept."""
    from mri_anatomy.affines import coarse_step_mm
    from mri_anatomy.params import PipelineParams
    from mri_anatomy.pipeline import run
    from mri_anatomy.segment import SegmentParams

    assert coarse_step_mm((1.0, 1.0, 3.0), finest_mm=8.0) == 8.0
    assert coarse_step_mm((11.4, 11.4, 10.5), finest_mm=8.0) == 10.5
    subject = make_subject(PhantomParams.preset("gynoid"),
                           ScanParams(contrast="t1", shape=(64, 31, 171), region="whole"))
    seen = {}
    for spacing in (None, 8.0):
        fm = run(subject.image, reference=reference, params=PipelineParams(
            segment=SegmentParams(contrast="t1"),
            register=RegisterParams(control_spacing_mm=spacing)), transfer=False)
        d = fm.registration.diagnostics
        seen[spacing] = d["controls"]
        assert d["control_spacing_mm"] == (min(subject.image.spacing) if spacing is None
                                           else spacing)
        assert d["mean_distance_mm"] < 0.2 * min(subject.image.spacing)
    assert seen[None] < 0.7 * seen[8.0]
