"""Fat thickness read on the image, within the voxel (mri_anatomy.subvoxel), on the layered trunk
(mri_anatomy.phantom.layers): a body whose skin varies from 1.2 to 3.5 mm and whose true fat
thickness is the distance between two surfaces that are not offsets of each other, rendered with
partial volume, point spread, bias field and noise on an oblique, flipped grid."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import erf

from mri_anatomy.metrics import dice
from mri_anatomy.phantom.layers import LAYERS, LayeredTrunk, _tissue_labels
from mri_anatomy.segment import SegmentParams, segment
from mri_anatomy.subvoxel import _two_steps, profile_thickness, read_on_image, subvoxel_forest
from mri_anatomy.thickness import ForestParams, thickness_forest
from mri_anatomy.tissue_classes import INNER_BODY


@pytest.fixture(scope="module")
def trunk():
    body = LayeredTrunk()
    return body, body.truth(step_mm=1.0)


def _errors(scan, contrast, params=ForestParams()):
    image = scan.image(contrast)
    labels = segment(image, params=SegmentParams(contrast=contrast))
    forest = thickness_forest(labels, params=params)
    read, _, record = subvoxel_forest(forest, labels, image, contrast)
    true = scan.truth.at(forest.skin_points_ras())
    return forest.thickness_mm - true, read.thickness_mm - true, record, true


def test_the_truth_is_not_the_radial_offset(trunk):
    """The fat's truth is the nearest-point distance between the skin's inner surface and the
    fascia: never more than their radial distance, and less where the two are not parallel;
    the skin spans the range the issue asks for."""
    body, truth = trunk
    phi, z = np.meshgrid(truth.phi, truth.z, indexing="ij")
    r = body.radii(phi, z)
    radial = r["skin"] - r["fascia"]
    assert np.all(truth.fat_mm <= radial + 0.05)
    assert np.percentile(radial - truth.fat_mm, 90) > 0.3
    assert truth.fat_mm.min() > 5.0 and truth.fat_mm.max() > 25.0
    assert truth.skin_mm.min() < 1.3 and truth.skin_mm.max() > 3.3


def test_the_grid_is_oblique_and_flipped_and_the_labels_agree(trunk):
    body, truth = trunk
    scan = body.scan(spacing_mm=(3.0, 3.0, 3.0), rotation_deg=(4, -3, 10), flip=(1,),
                     length_mm=40, truth=truth)
    m = scan.affine[:3, :3]
    assert np.linalg.det(m) < 0                               # a flipped axis
    assert np.abs(m / np.linalg.norm(m, axis=0)).max() < 0.999  # no axis along the world's
    shares = scan.fractions.sum(-1)
    np.testing.assert_allclose(shares, 1.0, atol=1e-5)
    # partial volume: voxels at the interfaces are mixtures
    fat = scan.fractions[..., 2]
    assert np.mean((fat > 0.05) & (fat < 0.95)) > 0.005
    assert scan.labels.mask("subcutaneous_fat").sum() > 1000


@pytest.mark.parametrize("contrast, median, p90", [("dixon", 0.5, 1.0), ("t1", 0.5, 1.0),
                                                   ("ct", 0.5, 1.0)])
def test_3mm_voxels_read_on_the_image(trunk, contrast, median, p90):
    """At 3 mm voxels the labels' lengths are 1-2.3 mm short (the interfaces fall inside
    voxels); read on the image the error is within the issue's 0.5 and 1.0 mm (CT, read so
    when asked, with its skin from the slope's moments: measured 0.35 / 0.83 mm; with a
    constant 2 mm skin, where the true one is 1.2-3.5 mm, 0.75 / 1.87)."""
    body, truth = trunk
    scan = body.scan(spacing_mm=(3.0, 3.0, 3.0), rotation_deg=(4, -3, 10), flip=(1,),
                     length_mm=40, truth=truth, seed=3)
    before, after, record, true = _errors(scan, contrast, ForestParams(interfaces="image"))
    assert record["interfaces"] == "image" and record["read_share"] > 0.6
    assert np.median(np.abs(after)) <= median
    assert np.percentile(np.abs(after), 90) <= p90
    assert np.median(np.abs(after)) < 0.75 * np.median(np.abs(before))
    # no skin voxel over more than 2 mm of fat reads 0
    assert not np.any((true > 2.0) & (after + true == 0))


@pytest.mark.parametrize("spacing, median, p90", [((4.0, 4.0, 4.0), 0.6, 1.2),
                                                   ((0.8, 0.8, 6.0), 0.5, 1.0)])
def test_coarse_and_thick_slice_voxels_read_on_the_image(trunk, spacing, median, p90):
    """At 4 mm and at 0.8 x 0.8 x 6 mm slices (another obliquity and flip), T1 and Dixon by
    default: the issue's 0.5 / 1.0 mm for thick slices (no target at 4 mm), and no skin voxel
    over more than 2 mm of fat read 0 mm. Measured, T1 and Dixon: 4 mm 0.47 / 0.99 and 0.19 /
    0.51 (labels 3.08 / 4.53 and 1.30 / 2.90); 0.8 x 0.8 x 6 mm 0.16 / 0.58 and 0.19 / 0.76
    (labels 1.16 / 23.2 and 0.92 / 22.5). There the labels miss the fat under 17 % of the
    skin; profiles read only as deep as the trees nearby left 0.9 % of the skin at 0 mm
    where no tree lay near, until they were read as deep as the deepest tree."""
    body, truth = trunk
    scan = body.scan(spacing_mm=spacing, rotation_deg=(-6, 5, 40), flip=(2,), length_mm=24,
                     truth=truth, seed=7)
    for contrast in ("t1", "dixon"):
        before, after, record, true = _errors(scan, contrast, ForestParams())
        assert record["interfaces"] == "image" and record["skin"] == "image", contrast
        assert np.median(np.abs(after)) <= median, contrast
        assert np.percentile(np.abs(after), 90) <= p90, contrast
        assert np.median(np.abs(after)) < np.median(np.abs(before)), contrast
        assert not np.any((true > 2.0) & (after + true == 0)), contrast


@pytest.mark.parametrize("spacing, length, median, p90",
                         [((3.0, 3.0, 3.0), 40, 0.5, 1.0), ((2.0, 2.0, 2.0), 40, 0.3, 0.6),
                          ((1.0, 1.0, 5.0), 30, 0.5, 1.0)])
def test_fat_suppressed_t2_read_on_the_image_with_its_skin_solved(trunk, spacing, length,
                                                                  median, p90):
    """T2-FS read on the image (not its default: on the CHAOS scans, 1.25 x 1.25 x 7.7 mm, the
    reading ran deeper than the labels' 30 mm cap, a median of 9-14 mm against their 6, and
    the transfer's mean Dice over the ten fell 0.648 -> 0.626). Fat darker than the edge's
    own level (halfway from the air to the bright skin) is told from the air by its place
    inside the edge, not by its level (taken by level, the fat read 14.7 mm short). The skin
    is a ridge between two dark tissues whose level no row reads: solved from four moments of
    the slope (:func:`mri_anatomy.subvoxel._lengths_from_ridge`), the issue's targets hold at 3 and
    2 mm (measured 0.26 / 0.66 and 0.20 / 0.48 mm on the bench's grid; read with the skin's
    level from three moments, 0.86 / 1.98 and 0.73 / 1.51, the skin 1.5-1.7 mm too thick),
    and the skin itself within half a millimetre; at 1 x 1 x 5 mm the thick slices' (the point
    spread pooled by the voxel's length along the normal; 0.24 / 0.56 on the bench's grid,
    0.20 / 0.51 before the fascia was sought within a voxel of the labels'; on this test's
    shorter grid 0.26 / 0.74 and 0.25 / 0.72, the labels' 90th percentile 1.22). The 2 mm
    target is near: over five seeds of
    this grid's noise and bias field the 90th percentile read 0.48-0.61 mm (0.57 here)."""
    body, truth = trunk
    scan = body.scan(spacing_mm=spacing, rotation_deg=(4, -3, 10), flip=(1,),
                     length_mm=length, truth=truth, seed=0)
    image = scan.image("t2fs")
    labels = segment(image, params=SegmentParams(contrast="t2fs"))
    forest = thickness_forest(labels, params=ForestParams(interfaces="image"))
    read, _, record = subvoxel_forest(forest, labels, image, "t2fs")
    assert record["interfaces"] == "image" and record["skin"] == "image"
    points = forest.skin_points_ras()
    true = truth.at(points)
    after, before = read.thickness_mm - true, forest.thickness_mm - true
    assert np.median(np.abs(after)) <= median
    assert np.percentile(np.abs(after), 90) <= p90
    assert np.percentile(np.abs(after), 90) < 0.65 * np.percentile(np.abs(before), 90)
    assert not np.any((true > 2.0) & (read.thickness_mm == 0))
    skin_error = read.skin_mm - truth.at(points, "skin")
    assert np.nanmedian(np.abs(skin_error)) <= 0.5


def test_a_septum_across_the_fat_does_not_end_the_layer():
    """Real subcutaneous fat has a membranous layer across it (a fibrous sheet, here 1 mm at
    45 % of the fat's depth) whose signal crosses halfway from the fat's to the muscle's:
    read anywhere along the row, CT's fascia was the septum wherever the profile crossed there
    (measured, the error's median and 90th percentile: 5.8 / 13.1 mm); looked for within a
    voxel of where the labels end the layer, the fat is read whole (0.23 / 0.71 mm)."""
    body = LayeredTrunk(septum_mm=1.0, semi_axes_mm=(110.0, 80.0))
    truth = body.truth(step_mm=1.0)
    scan = body.scan(spacing_mm=(1.0, 1.0, 1.0), rotation_deg=(4, -3, 10), flip=(1,),
                     length_mm=16, supersample=2, truth=truth, seed=3)
    septum = scan.fractions[..., list(LAYERS).index("septum")] > 0.5
    assert septum.sum() > 1000
    assert np.all(scan.labels.data[septum] == scan.labels.id_of("subcutaneous_fat"))
    image = scan.image("ct")
    labels = segment(image, params=SegmentParams(contrast="ct"))
    forest = thickness_forest(labels, params=ForestParams(interfaces="image"))
    true = truth.at(forest.skin_points_ras())
    error = {}
    for bound in (True, False):
        thickness, _ = profile_thickness(forest, labels, image, "ct", measure_skin=True,
                                         bound=bound)
        error[bound] = np.abs(thickness - true)
    assert np.median(error[True]) <= 0.3 and np.percentile(error[True], 90) <= 1.0
    assert np.median(error[False]) > 1.0


def test_two_steps_are_solved_from_four_moments():
    """Prony's two nodes from the slope's moments: two blurred steps (any heights, any symmetric
    spread) are placed exactly, and a ridge's blurred top is no bound on its level."""
    x = np.linspace(-15.0, 20.0, 3501)
    mid = 0.5 * (x[1:] + x[:-1])
    for e, u, a, b, sd in ((0.3, 2.1, 0.45, -0.35, 1.3), (-1.0, 0.6, 1.0, 0.2, 0.5)):
        prof = a * 0.5 * (1 + erf((x - e) / (sd * np.sqrt(2)))) + \
            b * 0.5 * (1 + erf((x - u) / (sd * np.sqrt(2))))
        slope = np.diff(prof)
        m = [float(np.sum(mid ** k * slope)) for k in range(4)]
        lo, hi = _two_steps(*m, sd ** 2)
        assert lo == pytest.approx(e, abs=1e-3) and hi == pytest.approx(u, abs=1e-3)
        assert b > 0 or prof.max() < a           # a ridge's top reads below its level


def test_the_point_spread_is_pooled_by_the_voxels_length_along_the_normal():
    """Rows whose voxel box is longer along their normal blur more: pooled by the box, each
    row gets its own group's variance; on a cubic grid (one box) one pool."""
    from mri_anatomy.subvoxel import _pooled_variance

    rng = np.random.default_rng(0)
    box = np.repeat([1.0 / 12, 25.0 / 12], 2000)             # 1 mm and 5 mm along the normal
    true = 0.3 + box
    x = np.linspace(-12.0, 12.0, 481)
    mid = 0.5 * (x[1:] + x[:-1])
    moments = []
    for v in true:
        slope = np.diff(0.5 * (1 + erf(x / np.sqrt(2 * v))))
        slope = slope * rng.uniform(0.8, 1.2) + rng.normal(0, 2e-5, len(slope))
        moments.append([np.sum(mid ** k * slope) for k in range(3)])
    f0, f1, f2 = np.array(moments).T
    by_box = _pooled_variance(f0, f1, f2, box, box)
    np.testing.assert_allclose(by_box, true, rtol=0.02)
    one = _pooled_variance(f0, f1, f2, np.full_like(box, 1.0), None)
    assert np.isscalar(one) and np.mean(true) * 0.97 < one < np.mean(true) * 1.03


@pytest.mark.parametrize("contrast, p90", [("dixon", 0.6), ("t1", 0.5)])
def test_2mm_voxels_meet_the_fine_voxel_target(trunk, contrast, p90):
    """At 2 mm the image's reading meets the issue's 0.3 and 0.6 mm. On T1 the skin is read
    with its own level, where the image resolves it (taken as lean, it read 0.45 mm thin and
    the fat 0.46/0.90 mm off), from what the layer lacks of the fat's signal from the edge to
    two voxels into the fat: measured 0.18/0.46 mm here; read to the fascia, where the fat's
    local level (a percent off under the bias field) counts over the whole layer, 0.22/0.58."""
    body, truth = trunk
    scan = body.scan(spacing_mm=(2.0, 2.0, 2.0), rotation_deg=(-5, 4, 25), flip=(0, 2),
                     length_mm=30, truth=truth, seed=5)
    _, after, record, _ = _errors(scan, contrast, ForestParams(interfaces="auto"))
    assert record["skin"] == "image"
    assert np.median(np.abs(after)) <= 0.3
    assert np.percentile(np.abs(after), 90) <= p90


def test_a_skin_thinner_than_the_blur_is_read_with_its_own_level(trunk):
    """At 3 mm almost no row resolves the skin (1.2-3.5 mm, blurred over two voxels), and
    the tissue under the fat (muscle: 0.30 of the fat, the dermis 0.45) stood in for its
    level: the skin read 0.5 mm thin and the fat 0.45 mm thick. Its level is now read from
    the moments of the profile's slope. Measured on this grid: skin -0.03 mm, fat 0.22 /
    0.53 mm (before: -0.53 mm, fat 0.45 / 0.88)."""
    body, truth = trunk
    scan = body.scan(spacing_mm=(3.0, 3.0, 3.0), rotation_deg=(4, -3, 10), flip=(1,),
                     length_mm=40, truth=truth, seed=3)
    image = scan.image("t1")
    labels = segment(image, params=SegmentParams(contrast="t1"))
    read, _, record = subvoxel_forest(thickness_forest(labels), labels, image, "t1")
    assert record["skin"] == "image"
    points = read.skin_points_ras()
    after = read.thickness_mm - truth.at(points)
    assert np.median(np.abs(after)) <= 0.3
    assert np.percentile(np.abs(after), 90) <= 0.7
    ok = np.isfinite(read.skin_mm)
    assert ok.mean() > 0.6
    assert abs(np.median(read.skin_mm[ok] - truth.at(points[ok], "skin"))) <= 0.2


@pytest.mark.parametrize("contrast", ["t1", "dixon", "t2fs"])
def test_3mm_voxels_under_the_skin_read_on_the_image_are_fat(trunk, contrast):
    """At 3 mm the segmentation's skin (a shell of constant depth from an edge placed to the
    voxel) takes voxels whose centre lies in the fat under a thin skin: the subcutaneous
    fat's Dice misses the issue's 0.97 on T1. The labels the chain writes hold those as fat
    where the edge and the skin read on the image put their centre under the skin. Only skin
    voxels change, only to fat, and most of those are fat by the truth. Measured here: T1
    0.949 -> 0.980 (2081 voxels moved, 81 % of them fat), Dixon 0.974 -> 0.986 (488, all);
    T2-FS read on the image when asked (its default reads the labels), whose edge is placed
    by the slope's moments (the halfway crossing of the blurred ridge lies outside it: from
    there, 1715 voxels moved and the Dice fell 0.965 -> 0.962 on the bench's grid), 0.965 ->
    0.972 there."""
    body, truth = trunk
    scan = body.scan(spacing_mm=(3.0, 3.0, 3.0), rotation_deg=(4, -3, 10), flip=(1,),
                     length_mm=40, truth=truth, seed=3)
    image = scan.image(contrast)
    labels = segment(image, params=SegmentParams(contrast=contrast))
    kept = labels.data.copy()
    params = ForestParams(interfaces="image" if contrast == "t2fs" else "auto")
    _, written, record = subvoxel_forest(thickness_forest(labels, params=params), labels, image,
                                         contrast)
    true = scan.labels.mask("subcutaneous_fat")
    before = dice(labels.mask("subcutaneous_fat"), true)
    after = dice(written.mask("subcutaneous_fat"), true)
    assert after >= 0.97, (before, after)
    assert after > before + 0.005
    changed = written.data != labels.data
    assert record["skin_voxels_to_fat"] == changed.sum() > 0
    assert np.all(labels.data[changed] == labels.id_of("skin"))
    assert np.all(written.data[changed] == labels.id_of("subcutaneous_fat"))
    assert np.mean(true[changed]) > 0.7
    assert np.array_equal(labels.data, kept)                       # the input is kept


@pytest.mark.parametrize("contrast, median", [("t1", 0.8), ("dixon", 0.4)])
def test_a_layer_thinner_than_two_voxels_is_read_where_the_labels_miss_it(contrast, median):
    """A lean trunk (2-5 mm of fat) at 3 mm voxels: the segmentation misses much of the fat
    (T1: 33 % of the skin voxels over more than 2 mm of it have none; Dixon 6 %), the image
    shows it. Read under every skin voxel, at most 1 % of those read 0, and the median error
    is within the limit (measured: T1 0.55 mm against 1.98 with the labels, Dixon 0.23 against
    0.85)."""
    body = LayeredTrunk(fat_mm=(2.0, 5.0))
    truth = body.truth(step_mm=1.0)
    scan = body.scan(spacing_mm=(3.0, 3.0, 3.0), rotation_deg=(4, -3, 10), flip=(1,),
                     length_mm=40, truth=truth, seed=3)
    before, after, record, true = _errors(scan, contrast)
    assert record["interfaces"] == "image"
    over = true > 2.0
    assert np.mean(over & (before + true == 0)) > 0.05           # what the labels miss
    assert np.mean(over & (after + true == 0)) <= 0.01
    assert np.median(np.abs(after)) <= median
    assert np.median(np.abs(after)) < 0.5 * np.median(np.abs(before))


@pytest.mark.parametrize("spacing, length, supersample, median, p90",
                         [((1.0, 1.0, 1.0), 16, 2, 0.3, 0.6), ((1.0, 1.0, 5.0), 24, 3, 0.5, 1.0)])
def test_ct_reads_its_skin_from_the_slope_of_the_layer(trunk, spacing, length, supersample,
                                                        median, p90):
    """CT's skin is bright against the fat and the air a thousand HU darker: read from what
    the layer lacks of the fat's signal, an edge a tenth of a millimetre off moves the skin six
    times as far (at 3 mm 2.02 mm of median error), and a constant 2 mm skin misses the true
    1.2-3.5 mm (1 mm voxels: 0.59 / 1.47 mm). Read from the moments of the profile's slope,
    the skin's inner face needs no halfway crossing: the issue's fine-voxel target at 1 mm and
    its thick-slice one at 1 x 1 x 5 mm (measured 0.13 / 0.44 and 0.30 / 0.69 mm), and the
    skin itself within half a millimetre (0.12 and 0.43 mm median). The 1 mm grid is 16 mm
    long and rendered at 2 samples a voxel (24 mm at 3 took a minute to render)."""
    body, truth = trunk
    scan = body.scan(spacing_mm=spacing, rotation_deg=(4, -3, 10), flip=(1,),
                     length_mm=length, supersample=supersample, truth=truth, seed=1)
    image = scan.image("ct")
    labels = segment(image, params=SegmentParams(contrast="ct"))
    # the skin thicker than the segmentation's 2 mm shell is skin, not the tissue under the
    # fat (measured 0.7 % at 1 mm, 0.5 % at 1 x 1 x 5; it was 15 % and 8.8 %)
    true_skin = scan.labels.mask("skin")
    assert ((labels.data >= INNER_BODY) & true_skin).sum() < 0.02 * true_skin.sum()
    errors = {}
    for skin in ("constant", "image"):
        forest = thickness_forest(labels, params=ForestParams(interfaces="image",
                                                              skin_from=skin))
        read, _, record = subvoxel_forest(forest, labels, image, "ct")
        points = forest.skin_points_ras()
        errors[skin] = np.abs(read.thickness_mm - truth.at(points))
    assert record["skin"] == "image" and 1.5 < record["skin_mm"]["median"] < 3.2
    assert np.median(errors["image"]) <= median
    assert np.percentile(errors["image"], 90) <= p90
    assert np.median(errors["image"]) < 0.7 * np.median(errors["constant"])
    skin_error = np.abs(read.skin_mm - truth.at(points, "skin"))
    assert np.nanmedian(skin_error) <= 0.5


def test_labels_only_keeps_the_forest():
    assert read_on_image(ForestParams(interfaces="labels"), "t1") == (False, False)
    auto = ForestParams()                                              # the default: auto
    assert auto.interfaces == "auto"
    assert read_on_image(auto, "t2fs") == (False, False)
    assert read_on_image(auto, "dixon") == (True, True)
    assert read_on_image(auto, "t1") == (True, True)
    assert read_on_image(ForestParams(interfaces="auto", skin_from="constant"), "dixon") == \
        (True, False)
    assert read_on_image(auto, "ct") == (False, False)
    assert read_on_image(ForestParams(interfaces="image"), "ct") == (True, True)
    assert read_on_image(ForestParams(interfaces="image", skin_from="constant"), "ct") == \
        (True, False)
    with pytest.raises(ValueError, match="interfaces"):
        ForestParams(interfaces="sub-voxel")


def test_the_chain_reads_t1_on_the_image_and_records_it(trunk, tmp_path):
    """``mri_anatomy.run`` (the fat map alone) reads a T1 scan's interfaces on the image by
    default and says so in its diagnostics; its skin voxels' thickness is the image's
    reading, and each carries the skin's own thickness, written to the table and baked
    nowhere without a reference; its labels hold the fat so read. ``forest: interfaces:
    labels`` keeps the forest's lengths."""
    import mri_anatomy as ma

    body, truth = trunk
    scan = body.scan(spacing_mm=(3.0, 3.0, 3.0), rotation_deg=(0, 5, -20), length_mm=30,
                     truth=truth, seed=7)
    result = ma.run(scan.image("t1"), contrast="t1", progress=False)
    record = result.diagnostics["thickness"]
    assert record["interfaces"] == "image" and record["skin"] == "image"
    voxels = result.skin_voxels
    err = voxels.thickness_mm - truth.at(voxels.points_ras_mm)
    assert np.median(np.abs(err)) <= 0.5
    # the skin: read where the fat was, within the range the body has
    read = np.isfinite(voxels.skin_mm)
    assert read.mean() > 0.6
    true_skin = truth.at(voxels.points_ras_mm[read], "skin")
    assert np.median(np.abs(voxels.skin_mm[read] - true_skin)) < 0.8
    assert 1.2 <= record["skin_mm"]["median"] <= 3.5
    # the labels it writes hold as fat the skin voxels whose centre the reading puts under
    # the skin, and its fat volume is theirs
    written = result.tissue_labels
    assert record["skin_voxels_to_fat"] > 0
    true = scan.labels.mask("subcutaneous_fat")
    assert dice(written.mask("subcutaneous_fat"), true) >= 0.97
    voxel_ml = abs(np.linalg.det(written.affine[:3, :3])) / 1000.0
    assert result.summary["fat_volume_ml"] == pytest.approx(
        written.mask("subcutaneous_fat").sum() * voxel_ml)
    ma.save_result(result, tmp_path / "out")
    back = ma.load_result(tmp_path / "out")
    np.testing.assert_allclose(back.skin_voxels.skin_mm, voxels.skin_mm, atol=1e-3)
    plain = ma.run(scan.image("t1"), contrast="t1", progress=False,
                   params=ma.PipelineParams().updated({"forest": {"interfaces": "labels"}}))
    assert plain.diagnostics["thickness"] == {"interfaces": "labels"}
    assert plain.skin_voxels.skin_mm is None
    err_plain = plain.skin_voxels.thickness_mm - truth.at(plain.skin_voxels.points_ras_mm)
    assert np.median(np.abs(err)) < 0.5 * np.median(np.abs(err_plain))


def test_a_fat_map_carries_the_skin_it_was_read_with():
    """Baked with the skin's readings, a fat map holds a skin texture the same way as the
    fat's (NaN readings left out), keeps it through saving and averaging, and the transfer
    erodes by fat and skin (its ``skin_mm`` only where the map has none)."""
    from mri_anatomy.fatmap import average_fatmaps, bake_fatmap
    from mri_anatomy.io import load_fatmap, save_fatmap

    rng = np.random.default_rng(0)
    uv = rng.random((4000, 2))
    fat = 5.0 + 3.0 * uv[:, 0]
    skin = np.where(rng.random(4000) < 0.7, 1.0 + 2.0 * uv[:, 1], np.nan)
    fatmap = bake_fatmap(uv, fat, size=24, skin_mm=skin)
    probe = np.array([[0.25, 0.2], [0.7, 0.8]])
    np.testing.assert_allclose(fatmap.sample_skin(probe), 1.0 + 2.0 * probe[:, 1], atol=0.15)
    np.testing.assert_allclose(fatmap.sample(probe), 5.0 + 3.0 * probe[:, 0], atol=0.15)
    assert bake_fatmap(uv, fat, size=24).sample_skin(probe) is None
    assert 1.9 < fatmap.stats()["skin_median_mm"] < 2.1
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as folder:
        back = load_fatmap(save_fatmap(fatmap, Path(folder) / "map.npz"))
    np.testing.assert_array_equal(back.skin_mm, fatmap.skin_mm)
    mean = average_fatmaps([fatmap, back])
    np.testing.assert_allclose(mean.skin_mm, fatmap.skin_mm, atol=1e-5)
    with pytest.raises(ValueError, match="skin"):
        bake_fatmap(uv, fat, size=24, skin_mm=skin[:10])
    from mri_anatomy.transfer import erosion_depth

    np.testing.assert_allclose(erosion_depth(fatmap, probe, 2.0),
                               fatmap.sample(probe) + fatmap.sample_skin(probe))
    plain = bake_fatmap(uv, fat, size=24)
    np.testing.assert_allclose(erosion_depth(plain, probe, 2.0), plain.sample(probe) + 2.0)
    # its picture (skinmap.png beside fatmap.png in a result folder)
    import matplotlib

    matplotlib.use("Agg")
    from mri_anatomy.viz.fatmaps import plot_fatmap

    fig = plot_fatmap(fatmap, layer="skin")
    assert "skin thickness" in fig.axes[-1].get_ylabel()
    with pytest.raises(ValueError, match="no skin texture"):
        plot_fatmap(plain, layer="skin")


@pytest.mark.parametrize("spacing, rotation, flip, supersample, septum",
                         [((3.0, 3.0, 3.0), (4, -3, 10), (1,), 3, 0.0),
                          ((1.0, 1.0, 5.0), (-6, 5, 40), (2,), 3, 1.0),
                          ((1.5, 1.5, 1.5), (-5, 4, 25), (0, 2), 2, 2.0)])
def test_the_partial_volume_render_skips_only_voxels_of_one_tissue(spacing, rotation, flip,
                                                                   supersample, septum):
    """The layered trunk's render evaluates a voxel's points only where its centre is near a
    change of tissue (a surface, the septum's faces, the cut ends, the visceral pattern's
    threshold): its fractions and centre labels equal, to the bit, those of every point
    evaluated, on oblique, flipped grids of cubic, thick-slice and fine voxels (7-8 times
    faster at 1 x 1 x 5 and 0.8 x 0.8 x 6 mm)."""
    body = LayeredTrunk(septum_mm=septum)
    scan = body.scan(spacing_mm=spacing, rotation_deg=rotation, flip=flip, length_mm=6,
                     supersample=supersample, truth=object())
    fractions, centre = body._render(scan.fractions.shape[:3], scan.affine, supersample,
                                     every_point=True)
    assert np.array_equal(scan.fractions, fractions)
    assert np.array_equal(scan.labels.data, _tissue_labels(centre))
    mixed = fractions.max(axis=3) < 1.0
    assert 0.005 < mixed.mean() < 0.5        # partial volume where it should be, not everywhere
