"""Skin and fat segmentation and fat thickness, measured against truth.

Phantom subjects (T1 with noise and a bias field, Dixon, CT) at 1 mm isotropic and 1 x 1 x 3 mm;
real scans from ../shared/data when present.
"""

import numpy as np
import pytest

import mri_anatomy as ma
from mri_anatomy.phantom import PhantomParams, ScanParams, make_subject
from mri_anatomy.segment import SegmentParams, segment
from mri_anatomy.thickness import thickness_forest
from .conftest import data_path

GRIDS = {"1mm": ((1.0, 1.0, 1.0), (440, 320, 20)), "1x1x3mm": ((1.0, 1.0, 3.0), (440, 320, 10))}


def dice(a, b):
    return 2.0 * np.logical_and(a, b).sum() / (a.sum() + b.sum())


def image_of(subject, contrast):
    return subject.images if contrast == "dixon" else subject.image


@pytest.fixture(scope="module")
def subjects():
    """Phantom scans, made once: the whole trunk cross-section is in the field of view."""
    cache = {}

    def get(preset, contrast, grid, region):
        key = (preset, contrast, grid, region)
        if key not in cache:
            spacing, shape = GRIDS[grid]
            cache[key] = make_subject(
                PhantomParams.preset(preset, arms=False),
                ScanParams(contrast=contrast, shape=shape, spacing_mm=spacing, region=region,
                           noise=0.02, bias=0.2 if contrast != "ct" else 0.0, seed=5))
        return cache[key]

    return get


CASES = [("android", "abdomen", c, g) for c in ("t1", "dixon", "ct", "t2fs") for g in GRIDS] + \
    [("gynoid", "pelvis", "t1", g) for g in GRIDS]


@pytest.mark.parametrize("preset, region, contrast, grid", CASES)
def test_segmentation_and_thickness_against_the_phantoms_truth(subjects, preset, region,
                                                               contrast, grid):
    subject = subjects(preset, contrast, grid, region)
    labels = segment(image_of(subject, contrast), params=SegmentParams(contrast=contrast))
    truth = subject.tissue_labels().data
    assert labels.same_grid(subject.labels)
    assert dice(labels.data > 0, truth > 0) >= 0.95
    assert dice(labels.data == 2, truth == 2) >= 0.95
    forest = thickness_forest(labels)
    true_t = subject.thickness.data.ravel()[forest.skin_index]
    with_fat = true_t > 0  # skin points with fat under them
    assert with_fat.mean() > 0.8
    error = np.abs(forest.thickness_mm[with_fat] - true_t[with_fat])
    h = max(subject.labels.spacing)
    assert np.median(error) <= 0.5 * h, np.median(error)
    assert np.percentile(error, 90) <= 1.5 * h, np.percentile(error, 90)


def test_cut_faces_get_no_skin():
    """A field of view narrower than the body: its sides and its top and bottom are cut."""
    subject = make_subject(PhantomParams.preset("android", arms=False),
                           ScanParams(contrast="t1", shape=(300, 300, 16),
                                      spacing_mm=(1.0, 1.0, 2.0), region="abdomen"))
    truth = subject.labels.data
    assert (truth[0] > 0).any() and (truth[-1] > 0).any()  # the body touches both sides
    labels = segment(subject.image)
    from scipy import ndimage

    skin = labels.data == 1
    near_true_skin = ndimage.binary_dilation(truth == 1, iterations=2)
    faces = np.zeros(skin.shape, bool)
    faces[:2] = faces[-2:] = faces[:, :, :1] = faces[:, :, -1:] = True
    on_faces = skin & faces
    assert on_faces.sum() > 0  # the real skin reaches the cut faces...
    assert (on_faces & ~near_true_skin).sum() <= 0.02 * on_faces.sum()  # ...nothing else
    assert dice(labels.data == 2, truth == 2) >= 0.95


def test_ct_table_is_not_body(subjects):
    subject = subjects("android", "ct", "1x1x3mm", "abdomen")
    ct = subject.image
    table = (ct.data > -600) & (subject.labels.data == 0)
    assert table.sum() > 1000, "the phantom's CT has a table"
    labels = segment(ct, params=SegmentParams(contrast="ct"))
    assert (labels.data[table] > 0).mean() < 0.01


def test_segmentation_reads_the_input_and_returns_named_labels(subjects):
    subject = subjects("android", "dixon", "1x1x3mm", "abdomen")
    before = {k: v.data.copy() for k, v in subject.images.items()}
    labels = segment(subject.images, params=SegmentParams(contrast="dixon"))
    for k, v in subject.images.items():
        np.testing.assert_array_equal(v.data, before[k])
    assert dict(labels.names) == {0: "background", 1: "skin", 2: "subcutaneous_fat",
                                  3: "inner_body", 4: "muscle"}
    with pytest.raises(ValueError, match="fat.*water"):
        segment(subject.images["fat"], params=SegmentParams(contrast="dixon"))
    with pytest.raises(ValueError, match="contrast"):
        SegmentParams(contrast="pet")
    with pytest.raises(ValueError, match="skin_mm"):
        SegmentParams(skin_mm=0)


def test_real_ct_subcutaneous_fat_agrees_with_totalsegmentator():
    folder = data_path("scans", "ct_abdomen_small")
    ct = ma.load_volume(folder / "ct.nii.gz")
    reference = ma.load_volume(folder / "tissue_subcutaneous_fat.nii.gz").data > 0
    labels = segment(ct, params=SegmentParams(contrast="ct"))
    assert dice(labels.data == 2, reference) >= 0.85
    forest = thickness_forest(labels)
    t = forest.thickness_mm[forest.thickness_mm > 0]
    assert 3.0 < np.median(t) < 40.0


def test_real_lumbar_mri_with_a_partial_field_of_view():
    """A fat-weighted lumbar MRI (muscle reads almost as dark as air, so contrast='fat') whose
    body touches the image's sides: subcutaneous fat found at the back, no skin on the cut
    sides, thickness in a physiological range."""
    mr = ma.load_volume(data_path("scans", "mr_lumbar_partial_fov", "mr.nii.gz"))
    labels = segment(mr, params=SegmentParams(contrast="fat"))
    skin = labels.data == 1
    fat = labels.data == 2
    # this scan is LPS: j grows towards the back
    assert mr.axcodes[1] == "P"
    j_skin = np.argwhere(skin)[:, 1]
    j_fat = np.argwhere(fat)[:, 1]
    # the skin is at the back: the cut faces (front, sides) get none, but where zero padding
    # wider than a few voxels separates the body from the image's side
    assert np.mean(j_skin > 0.75 * mr.shape[1]) > 0.85, "skin is at the back"
    assert skin[:, :10].sum() <= 0.005 * skin.sum(), "no skin on the anterior cut face"
    assert np.mean(j_fat > 0.5 * mr.shape[1]) > 0.8, "the back's subcutaneous fat"
    assert fat.sum() * np.prod(mr.spacing) / 1000 > 100  # ml
    forest = thickness_forest(labels)
    t = forest.thickness_mm[forest.thickness_mm > 0]
    assert np.percentile(t, 10) >= 2.0 and np.percentile(t, 99) <= 60.0
    assert 10.0 < np.median(t) < 50.0


def test_arms_resting_on_the_trunk_are_body_with_skin_where_air_touches():
    """Arms against the flanks: one body, the arm-trunk contact is not skin."""
    subject = make_subject(PhantomParams.preset("obese", arm_abduction_deg=0.0),
                           ScanParams(contrast="t1", shape=(300, 165, 10),
                                      spacing_mm=(2.0, 2.0, 6.0), region="abdomen"))
    truth = subject.tissue_labels().data
    labels = segment(subject.image)
    from scipy import ndimage

    assert dice(labels.data > 0, truth > 0) >= 0.95
    assert dice(labels.data == 2, truth == 2) >= 0.9
    # the skin drawn is skin: none inside the contact between the arm and the trunk (a few
    # voxels sit at the mouth of the creases where arm and trunk meet, which the grid does not
    # resolve)
    skin = labels.data == 1
    near_true_skin = ndimage.binary_dilation(truth == 1, iterations=2)
    assert (skin & ~near_true_skin).sum() <= 0.06 * skin.sum()


def test_the_deepest_fat_is_the_contrasts_own_unless_given():
    """Fat-suppressed T2 reads muscle nearly as dark as fat: its subcutaneous fat stops 30 mm
    from the skin (an obese belly's deeper fat is cut), every other contrast's at 90 mm, and
    a depth given is the depth used."""
    assert SegmentParams(contrast="t2fs").fat_depth_mm == 30.0
    assert SegmentParams(contrast="t1").fat_depth_mm == 90.0
    assert SegmentParams(contrast="t2fs", max_fat_depth_mm=60.0).fat_depth_mm == 60.0
    with pytest.raises(ValueError, match="max_fat_depth_mm"):
        SegmentParams(max_fat_depth_mm=0.0)
    subject = make_subject(PhantomParams.preset("obese", arms=False),
                           ScanParams(contrast="t2fs", shape=(100, 80, 24),
                                      spacing_mm=(4.0, 4.0, 4.0), region="abdomen", seed=2))
    deep = float(subject.thickness.data.max())
    assert deep > 40.0, deep                           # the phantom's belly is deeper than 30
    cut = thickness_forest(segment(subject.image, params=SegmentParams(contrast="t2fs")))
    kept = thickness_forest(segment(subject.image, params=SegmentParams(
        contrast="t2fs", max_fat_depth_mm=90.0)))
    assert cut.thickness_mm.max() <= 30.0 + 2 * 4.0, cut.thickness_mm.max()
    assert kept.thickness_mm.max() >= deep - 2 * 4.0, (kept.thickness_mm.max(), deep)


def test_what_lies_between_a_fat_suppressed_skin_and_its_fat_is_not_muscle():
    """On a fat-suppressed T2 the voxels under the skin hold part of the bright skin and of
    the dark fat, and read as bright as muscle. The layered trunk (skin 1.2-3.5 mm, 2 mm
    voxels, oblique and flipped): 4.8 % of its subcutaneous fat was labelled muscle there and
    the fat's Dice was 0.957; measured now 0.4 % and 0.974. Where no fat lies under it, the
    tissue under the skin stays muscle."""
    from mri_anatomy.phantom.layers import LayeredTrunk
    from mri_anatomy.segment import _between_skin_and_fat
    from mri_anatomy.tissue_classes import MUSCLE, SUBCUTANEOUS_FAT

    body = LayeredTrunk()
    scan = body.scan(spacing_mm=(2.0, 2.0, 2.0), rotation_deg=(4, -3, 10), flip=(1,),
                     length_mm=40, truth=body.truth(step_mm=1.0), seed=3)
    labels = segment(scan.image("t2fs"), params=SegmentParams(contrast="t2fs"))
    true = scan.labels.mask("subcutaneous_fat")
    assert ((labels.data == MUSCLE) & true).sum() < 0.01 * true.sum()
    assert dice(labels.data == SUBCUTANEOUS_FAT, true) >= 0.97
    # the rule alone: a skin over muscle, over fat only on one side
    skin = np.zeros((12, 12, 4), bool)
    skin[0] = True
    fat = np.zeros_like(skin)
    fat[3:6, :6] = True
    tissue = ~skin
    between = _between_skin_and_fat(skin, fat, tissue)
    assert between[1:3, :6].all()                 # over the fat: its own, both layers
    assert not between[:, 8:].any()               # over the muscle alone: muscle (past
                                                  # the fat's side by a voxel a layer)
    assert not between[3:].any()                  # nothing under the fat's top


def test_ct_fat_under_a_skin_thinner_than_the_voxel_is_fat():
    """CT at 3 mm: under a skin thinner than the voxel the smoothing spreads the air's
    thousand HU through it, and the fat beneath read below the fat's range (576 of the layered
    trunk's 22 455 fat voxels labelled inner body; Dice 0.968). Measured now: 88, 0.975."""
    from mri_anatomy.phantom.layers import LayeredTrunk
    from mri_anatomy.tissue_classes import INNER_BODY, SUBCUTANEOUS_FAT

    body = LayeredTrunk()
    scan = body.scan(spacing_mm=(3.0, 3.0, 3.0), rotation_deg=(4, -3, 10), flip=(1,),
                     length_mm=40, truth=body.truth(step_mm=1.0), seed=3)
    labels = segment(scan.image("ct"), params=SegmentParams(contrast="ct"))
    true = scan.labels.mask("subcutaneous_fat")
    assert ((labels.data == INNER_BODY) & true).sum() < 0.01 * true.sum()
    assert dice(labels.data == SUBCUTANEOUS_FAT, true) >= 0.97


@pytest.mark.parametrize("spacing, radius", [((1.0, 1.0, 1.0), 3.0), ((0.9, 0.9, 4.4), 3.0),
                                             ((3.0, 3.0, 3.0), 3.0), ((1.25, 1.25, 7.7), 5.0),
                                             ((0.4, 0.4, 0.4), 3.0)])
def test_the_opening_is_that_of_distance_maps(spacing, radius):
    """Erosion and dilation by the ball of voxel offsets give the voxels of thresholded
    distance maps exactly (anisotropic voxels, a radius a whole number of voxels, the image
    border not eroding); a ball too large for that (fine voxels) is opened by the distance
    maps, slab by slab, to the same voxels."""
    from scipy import ndimage

    from mri_anatomy.segment import _open

    rng = np.random.default_rng(3)
    blob = max(2.0, radius / min(spacing))               # blobs a ball wide, in voxels
    mask = ndimage.gaussian_filter(rng.random((48, 40, 24)), blob) > 0.5
    mask[:, :, :3] = True                                   # a body cut by the border
    eroded = ndimage.distance_transform_edt(mask, sampling=spacing) > radius
    expected = ndimage.distance_transform_edt(~eroded, sampling=spacing) <= radius
    np.testing.assert_array_equal(_open(mask, radius, spacing), expected)
    assert expected.sum() > 0.3 * mask.sum()


def test_holes_are_filled_as_binary_fill_holes_does():
    """One labelling gives the voxels of ndimage.binary_fill_holes: in 3-D, and slice by slice
    on a stack (each slice's own holes, none through its neighbours)."""
    from scipy import ndimage

    from mri_anatomy.segment import fill_holes

    rng = np.random.default_rng(5)
    for _ in range(4):
        mask = ndimage.gaussian_filter(rng.random((40, 36, 20)), 1.2) > 0.5
        np.testing.assert_array_equal(fill_holes(mask), ndimage.binary_fill_holes(mask))
        per_slice = np.stack([ndimage.binary_fill_holes(m) for m in mask])
        np.testing.assert_array_equal(fill_holes(mask, axes=(1, 2)), per_slice)
        assert (per_slice & ~mask).sum() > (ndimage.binary_fill_holes(mask) & ~mask).sum()


def test_holes_filled_on_the_box_are_those_of_the_whole_image():
    """The holes are filled on the mask's box (and a voxel of air around it): the same voxels
    as binary_fill_holes slice by slice and then in 3-D on the whole image, with the image's
    border taken as body where the frame says tissue is cut there, whether the box reaches
    the border or not, and where the frame is tissue all round (the air around the box is
    then a hole of each slice: the whole slices are filled)."""
    from scipy import ndimage

    from mri_anatomy.segment import _fill_holes

    def expected(mask, axis, frame):
        out = mask.copy()
        moved, framed = np.moveaxis(out, axis, 0), np.moveaxis(frame, axis, 0)
        for k in range(moved.shape[0]):
            sl, fr = moved[k].copy(), framed[k]
            padded = np.pad(sl, 1)
            padded[0, 1:-1], padded[-1, 1:-1] = fr[0], fr[-1]
            padded[1:-1, 0], padded[1:-1, -1] = fr[:, 0], fr[:, -1]
            moved[k] = ndimage.binary_fill_holes(padded)[1:-1, 1:-1] | sl
        return ndimage.binary_fill_holes(out)

    rng = np.random.default_rng(7)
    filled_more = 0
    for trial in range(6):
        mask = np.zeros((44, 40, 16), bool)
        blob = ndimage.gaussian_filter(rng.random((24, 22, 16)), 1.2) > 0.5
        start = 0 if trial % 2 else 10                  # at the border, or in the middle
        mask[start:start + 24, 9:31] = blob
        frame = rng.random(mask.shape) > 0.7
        if trial >= 4:
            frame[:] = True                             # the border all tissue
        for axis in (2, 0):
            got = _fill_holes(mask, axis, frame=frame)
            want = expected(mask, axis, frame)
            np.testing.assert_array_equal(got, want)
            filled_more += int((want & ~mask).sum() > (ndimage.binary_fill_holes(mask)
                                                       & ~mask).sum())
        np.testing.assert_array_equal(_fill_holes(mask, 2), expected(mask, 2,
                                                                     np.zeros_like(mask)))
    assert filled_more >= 4          # the frame and the slices fill what 3-D alone does not
    empty = np.zeros((12, 10, 4), bool)                 # no body: no box
    for frame in (np.zeros_like(empty), np.ones_like(empty)):
        np.testing.assert_array_equal(_fill_holes(empty, 2, frame=frame),
                                      expected(empty, 2, frame))


@pytest.mark.parametrize("spacing, skin_mm", [((1.0, 1.0, 1.0), 2.0), ((1.25, 1.25, 7.7), 2.0),
                                              ((0.9, 0.9, 4.4), 3.5), ((3.0, 3.0, 3.0), 1.2)])
def test_the_skin_shell_is_that_of_the_whole_distance_map(spacing, skin_mm):
    """The skin read from the distance map on the skin's band alone (a bounded nearest-voxel
    search) is the skin of the whole map: each body voxel whose depth (the Euclidean distance
    map through the spacing), less half the lattice step along the map's gradient (central
    differences), is within the skin, with the outermost voxels; on an oblique, anisotropic
    grid, the body cut by the image's border."""
    from scipy import ndimage

    from mri_anatomy.segment import skin_shell
    from mri_anatomy.volume import voxel_sizes

    from .conftest import oblique_affine

    rng = np.random.default_rng(11)
    body = ndimage.gaussian_filter(rng.random((56, 48, 20)), 3.0) > 0.5
    body[:, :, :2] = True                                   # cut by the border: no skin there
    body = ndimage.binary_fill_holes(body)
    affine = oblique_affine(spacing=spacing)
    got = skin_shell(body, affine, skin_mm)

    sizes = voxel_sizes(affine)
    padded = np.pad(body, 1, mode="edge")
    depth = ndimage.distance_transform_edt(padded, sampling=sizes)
    grad = np.stack(np.gradient(depth, *sizes), axis=-1)[1:-1, 1:-1, 1:-1][body]
    unit = grad / np.maximum(np.linalg.norm(grad, axis=1, keepdims=True), 1e-9)
    step = np.max(np.abs(unit @ (affine[:3, :3] / sizes)) * sizes, axis=1)
    expected = np.zeros(body.shape, bool)
    expected[body] = depth[1:-1, 1:-1, 1:-1][body] - 0.5 * step <= skin_mm
    expected |= body & ~ndimage.binary_erosion(padded)[1:-1, 1:-1, 1:-1]
    np.testing.assert_array_equal(got, expected)
    assert 0.05 * body.sum() < got.sum() < 0.8 * body.sum()
