"""Placement of the reference on a partial scan from the scan's content: the reference drawn as
an image, the contrast recognised, and the height along the body found on phantom bands (of
bodies unlike the reference's own) and on the real scans of ../shared/data."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import mri_anatomy as ma
from mri_anatomy.affines import apply_affine
from mri_anatomy.phantom import PhantomParams, ScanParams, make_subject
from mri_anatomy.placement import (CLASS_ID, INTENSITY_MODELS, PlaceParams, place_reference,
                                   placement_scan, reference_classes, render_reference)
from mri_anatomy.reference import phantom_reference
from mri_anatomy.segment import SegmentParams, recognise_contrast, segment
from mri_anatomy.tissue_classes import INNER_BODY, MUSCLE

from .conftest import data_path


@pytest.fixture(scope="module")
def reference():
    return phantom_reference(step_mm=4.0)


def test_the_reference_drawn_has_its_classes_and_each_contrasts_intensities(reference):
    lo, hi = reference.skin.bounds_ras_mm
    affine = np.diag([6.0, 6.0, 6.0, 1.0])
    affine[:3, 3] = lo
    shape = tuple(int(n) for n in np.ceil((hi - lo) / 6.0) + 1)
    classes = reference_classes(reference, affine, shape)
    present = set(np.unique(classes))
    for name in ("air", "skin", "fat", "muscle", "bone", "lung", "liver", "kidney"):
        assert CLASS_ID[name] in present, name
    grid = ma.Volume(np.zeros(shape, np.float32), affine)
    for contrast, fat_brighter_than_muscle in (("t1", True), ("t2fs", False), ("ct", False)):
        image = render_reference(reference, grid, contrast, classes=classes)
        model = INTENSITY_MODELS[contrast]
        fat = np.median(image.data[classes == CLASS_ID["fat"]])
        muscle = np.median(image.data[classes == CLASS_ID["muscle"]])
        assert (fat > muscle) == fat_brighter_than_muscle, contrast
        assert abs(np.median(image.data[classes == CLASS_ID["bone"]]) - model["bone"]) < \
            0.5 * abs(model["bone"] - model["soft"]) + 1e-6


@pytest.mark.parametrize("contrast", ["t1", "t2fs", "ct", "dixon"])
def test_the_contrast_is_recognised_from_the_image(contrast):
    subject = make_subject(PhantomParams.preset("gynoid", arms=False),
                           ScanParams(contrast=contrast, shape=(96, 72, 16), region="abdomen",
                                      noise=0.02, bias=0.2 if contrast != "ct" else 0.0,
                                      seed=2))
    image = subject.images if contrast == "dixon" else subject.image
    assert recognise_contrast(image)[0] == contrast


def _axial_errors(reference, subject, transform):
    """Along the superior axis: the placed reference structure's centroid minus the subject's
    own, for the bones and organs the subject's field of view holds whole (mm)."""
    labels = subject.labels
    k_axis = int(np.argmax(np.abs(labels.affine[2, :3])))
    out = {}
    for i, name in labels.names.items():
        if i == 0 or name not in {s.name for s in reference.structures}:
            continue
        s = reference.structure(name)
        if s.tissue_class not in ("bone", "organ"):
            continue
        ijk = np.argwhere(labels.data == i)
        if len(ijk) < 30 or ijk[:, k_axis].min() == 0 or \
                ijk[:, k_axis].max() == labels.shape[k_axis] - 1:
            continue                    # cut by the field of view: its centroid is not its own
        true = apply_affine(labels.affine, ijk).mean(0)[2]
        placed = apply_affine(transform, s.mesh.points_ras_mm).mean(0)[2]
        out[name] = float(placed - true)
    return out


BANDS = [("android", "abdomen", "t1", 0.0), ("gynoid", "pelvis", "ct", 6.0),
         ("android", "thorax", "t2fs", -5.0), ("gynoid", "abdomen", "dixon", 0.0)]


@pytest.mark.slow
@pytest.mark.parametrize("preset, region, contrast, tilt", BANDS)
def test_a_phantom_band_is_placed_at_its_height(reference, preset, region, contrast, tilt):
    """Bodies unlike the lean reference (another preset), tilted in the scanner: the placed
    reference's bones and organs lie within 10 mm of the subject's along the body axis
    (median), none beyond 25 mm."""
    body = dataclasses.replace(PhantomParams.preset(preset, arms=False),
                               rotation_deg=(tilt, 0.0, 0.5 * tilt), shift_mm=(12.0, -8.0, 20.0))
    subject = make_subject(body, ScanParams(contrast=contrast, shape=(100, 76, 36),
                                            region=region, noise=0.02,
                                            bias=0.2 if contrast != "ct" else 0.0, seed=4))
    image = subject.images if contrast == "dixon" else subject.image
    labels = segment(image, params=SegmentParams(contrast=contrast))
    scan, placed_as = placement_scan(image, contrast)      # as mri_anatomy.run places it
    placement = place_reference(reference, scan, placed_as, body=labels.data > 0,
                                inner=labels.data == INNER_BODY)
    errors = _axial_errors(reference, subject, placement.transform)
    assert len(errors) >= 3, errors
    assert abs(np.median(list(errors.values()))) <= 10.0, errors
    assert max(abs(e) for e in errors.values()) <= 25.0, errors


@pytest.mark.slow
@pytest.mark.parametrize("preset, contrast", [("gynoid", "ct"), ("obese", "t1")])
def test_a_band_of_the_thighs_is_placed_on_the_legs(reference, preset, contrast):
    """A band of the thighs alone (two thick pieces in each cross-section, touching or not)
    is looked for where the reference's legs are, and scored over its whole body: its inner
    body says little of its height, and scored alone it matched the trunk (here 450-730 mm
    off). Its scales are the ratio of what lies inside the fat, the same across and along
    (a thigh's content tells neither: from the outline's depth and the content, the gynoid's
    axial scale read 1.085 and the obese one's 0.705, against 0.940 and 0.997 between their
    hips and knees; now 0.885 and 1.032). The hips and knees of the placed reference are each
    within 60 mm of the subject's (4-19 mm here for the gynoid, 27-47 mm for the obese, whose
    mid-thigh height is weakly determined: before, 26-32 and 28-93 mm), and a trunk band is
    not taken for legs."""
    from mri_anatomy.phantom import PhantomBody
    from mri_anatomy.placement import _legs

    body = dataclasses.replace(PhantomParams.preset(preset, arms=False),
                               rotation_deg=(3.0, -2.0, 4.0), shift_mm=(-10.0, 6.0, 15.0))
    subject = make_subject(body, ScanParams(contrast=contrast, shape=(110, 80, 30),
                                            spacing_mm=(4.0, 4.0, 5.0), region="thighs",
                                            noise=0.02, bias=0.0 if contrast == "ct" else 0.2,
                                            seed=11))
    labels = segment(subject.image, params=SegmentParams(contrast=contrast))
    assert _legs(labels.data > 0, labels.affine)
    placed = place_reference(reference, subject.image, contrast, body=labels.data > 0,
                             inner=labels.data == INNER_BODY,
                             lean=np.isin(labels.data, (INNER_BODY, MUSCLE)))
    ref_marks, marks = PhantomBody(PhantomParams()).landmarks(), subject.body.landmarks()
    names = ("hip_left", "hip_right", "knee_left", "knee_right")
    moved = apply_affine(placed.transform, np.array([ref_marks[n] for n in names]))
    errors = moved[:, 2] - np.array([marks[n][2] for n in names])
    assert np.all(np.abs(errors) <= 60.0), dict(zip(names, errors.round(1)))
    scales = np.linalg.norm(placed.transform[:3, :3], axis=0)
    thigh = (marks["hip_left"][2] - marks["knee_left"][2]) / \
        (ref_marks["hip_left"][2] - ref_marks["knee_left"][2])
    assert abs(scales[2] - thigh) <= 0.07 and abs(scales[2] - scales[0]) <= 0.01, scales
    trunk = make_subject(body, ScanParams(contrast=contrast, shape=(110, 80, 30),
                                          spacing_mm=(4.0, 4.0, 5.0), region="pelvis", seed=11))
    assert not _legs(trunk.labels.data > 0, trunk.labels.affine)


@pytest.mark.slow
def test_the_affine_refinement_is_recorded_and_refused_beyond_its_limit(reference):
    """``refine: auto`` leaves an MR placement to the search; asked for, the search's
    similarity and the refined affine are both kept; a refinement that moves
    the band more than ``refine_limit_mm`` is refused, saying by how much; a contrast with no
    intensity model is placed by the search alone, saying why."""
    subject = make_subject(dataclasses.replace(PhantomParams.preset("gynoid", arms=False),
                                               shift_mm=(10.0, -6.0, 15.0)),
                           ScanParams(contrast="t1", shape=(100, 76, 36), region="abdomen",
                                      noise=0.02, seed=5))
    labels = segment(subject.image, params=SegmentParams(contrast="t1"))
    kw = dict(body=labels.data > 0, inner=labels.data == INNER_BODY)
    assert place_reference(reference, subject.image, "t1", **kw).refined == "none"   # auto
    placed = place_reference(reference, subject.image, "t1", **kw,
                             params=PlaceParams(refine="affine"))
    assert placed.refined == "affine"
    assert not np.allclose(placed.transform, placed.search_transform)
    record = placed.to_dict()
    assert record["refined"] == "affine" and len(record["search_transform"]) == 4
    # the refinement's own error along the axis is no worse than 10 mm
    errors = _axial_errors(reference, subject, placed.transform)
    assert abs(np.median(list(errors.values()))) <= 10.0, errors
    held = place_reference(reference, subject.image, "t1", **kw,
                           params=PlaceParams(refine="affine", refine_limit_mm=1e-3))
    assert held.refined.startswith("none (the registration moved the band")
    np.testing.assert_allclose(held.transform, held.search_transform)
    np.testing.assert_allclose(held.transform, placed.search_transform)
    unknown = place_reference(reference, subject.image, "pd", **kw,
                              params=PlaceParams(refine="affine"))
    assert unknown.refined == "none (no intensity model for 'pd')"


def test_heights_that_score_as_well_within_the_noise_spread_the_placement():
    """A score that changes along the body no more than its own sampling noise (a band whose
    content is the same at every height) spreads the placement over those heights; one with a
    clear peak does not. The spread is in the subject's millimetres (times the axial scale)."""
    from mri_anatomy.placement import _axis_spread

    heights = np.arange(0.0, 200.0, 10.0)
    rng = np.random.default_rng(0)
    for peak, expected in ((0.001, (60.0, 200.0)), (0.2, (0.0, 0.0))):
        truth = 1.0 - peak * np.abs(heights - 100.0) / 10.0

        def score(h, sz, part=slice(None), truth=truth):
            noise = rng.normal(0.0, 0.01) if part != slice(None) else 0.0
            return float(np.interp(h, heights, truth) + noise), None

        table = truth[:, None] + np.zeros((1, 2))
        spread = _axis_spread(score, heights, truth, table, (1.0, 1.1), 1000)
        assert expected[0] <= spread <= expected[1], (peak, spread)


def test_bad_place_parameters_are_refused():
    with pytest.raises(ValueError, match="method"):
        PlaceParams(method="landmarks")
    with pytest.raises(ValueError, match="similarity"):
        PlaceParams(similarity="mse")
    with pytest.raises(ValueError, match="scales"):
        PlaceParams(scales=(1.0, -1.0))
    with pytest.raises(ValueError, match="refine"):
        PlaceParams(refine="bspline")
    with pytest.raises(ValueError, match="refine_limit_mm"):
        PlaceParams(refine_limit_mm=0.0)
    with pytest.raises(ValueError, match="ambiguous_spread_mm"):
        PlaceParams(ambiguous_spread_mm=-1.0)


# --------------------------------------------------------------------------------------------
# real scans
# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def bodyparts3d():
    from pathlib import Path

    data_path("reference", "bodyparts3d")
    return ma.load_reference(Path(__file__).parents[1] / "sample_configs" /
                             "reference_bodyparts3d.yaml")


def _placed_offsets(reference, scan_path, labels_path, pairs, names=None):
    scan = ma.load_volume(scan_path)
    truth = ma.load_labels(labels_path, names=names)
    contrast = recognise_contrast(scan)[0]
    seg = segment(scan, params=SegmentParams(contrast=contrast))
    placement = place_reference(reference, scan, contrast, body=seg.data > 0,
                                inner=seg.data == INNER_BODY)
    by_name = {n: i for i, n in truth.names.items()}
    out = {}
    for structure, label in pairs.items():
        ids = [by_name[x] if isinstance(x, str) else x for x in label]
        mask = np.isin(truth.data, ids)
        placed = apply_affine(placement.transform,
                              reference.structure(structure).mesh.points_ras_mm).mean(0)
        out[structure] = float(placed[2] - apply_affine(truth.affine,
                                                        np.argwhere(mask)).mean(0)[2])
    return contrast, placement, out


@pytest.mark.slow
def test_the_ct_torso_is_placed_by_its_vertebrae(bodyparts3d):
    """The CT torso (lower thorax to pelvis): the lumbar vertebrae and the sacrum of the placed
    reference within 20 mm of their TotalSegmentator labels along the axis (measured: -18 mm
    and -7 mm; the skin alone: 40 mm and more)."""
    import json

    folder = data_path("scans", "ct_torso")
    names = json.loads(data_path("scans", "totalseg_class_maps.json").read_text())["total"]
    contrast, placement, offsets = _placed_offsets(
        bodyparts3d, folder / "ct.nii.gz", folder / "seg_total_fast_multilabel.nii.gz",
        {"bone_vert_lumbar": [f"vertebrae_L{i}" for i in range(1, 6)],
         "bone_sacrum": ["sacrum"]}, names={int(i): n for i, n in names.items()})
    assert contrast == "ct"
    assert all(abs(v) <= 20.0 for v in offsets.values()), offsets


@pytest.mark.slow
@pytest.mark.parametrize("region, shift", [("abdomen", 30.0), ("pelvis", -25.0)])
def test_the_fat_map_of_a_band_lands_on_the_bands_texels(reference, region, shift):
    """A band of an android body moved 30 mm up (or 25 mm down) in the scanner: the texels
    its fat map measures are the reference skin's (u,v) over the band's true heights (within
    two texels of 128), and they cover that region. Measured: 99.6 % and 98.9 % inside, all
    covered; the skin-only search (register: init: search) gave 84 % and 85 %."""
    from scipy import ndimage

    body = dataclasses.replace(PhantomParams.preset("android"), shift_mm=(10.0, -5.0, shift))
    subject = make_subject(body, ScanParams(contrast="t1", shape=(110, 80, 30), region=region,
                                            seed=1))
    params = ma.PipelineParams().updated({"fatmap": {"texture_size": 128}})
    result = ma.run(subject.image, reference=reference, params=params, transfer=False)
    assert result.registration.init_method == "image"
    z = subject.image.voxel_centers_ras()[..., 2]
    lo, hi = z.min() - shift, z.max() - shift       # the band in the body's (the reference's) frame
    points = reference.skin.points_ras_mm
    uv = np.asarray(reference.skin.point_data["uv"], float)
    n = 128
    true = np.zeros((n, n), bool)
    ij = np.clip((uv[(points[:, 2] >= lo + 5) & (points[:, 2] <= hi - 5)] * n).astype(int),
                 0, n - 1)
    true[ij[:, 1], ij[:, 0]] = True
    measured = result.fatmap.measured
    inside = (measured & ndimage.binary_dilation(true, iterations=2)).sum() / measured.sum()
    covered = (true & ndimage.binary_dilation(measured, iterations=2)).sum() / true.sum()
    assert inside >= 0.95 and covered >= 0.95, (inside, covered)
