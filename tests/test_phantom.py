"""The phantom world: every structure known, fat of known thickness, scans of three contrasts."""

import numpy as np
import pytest

from mri_anatomy import LabelVolume, Volume
from mri_anatomy.phantom import (
    PhantomBody,
    PhantomParams,
    ScanParams,
    make_subject,
    scan_affine,
    skin_meshes,
    structure_mesh,
)

# a small abdominal scan: quick, and the body touches the grid's sides like a real partial FOV
SMALL = ScanParams(shape=(72, 56, 24), spacing_mm=(5.0, 5.0, 8.0), region="abdomen")


@pytest.fixture(scope="module")
def lean():
    return PhantomBody(PhantomParams())


@pytest.fixture(scope="module")
def android():
    return PhantomBody(PhantomParams.preset("android"))


@pytest.fixture(scope="module")
def trunk_subject(lean):
    return make_subject(scan=ScanParams(shape=(64, 40, 80), region="trunk"), body=lean)


def grid_points(body, spacing, shape, center_body, axcodes="RAS"):
    """World points of a grid centred on a body-frame point (same grid for any fat)."""
    affine = np.eye(4)
    affine[:3, :3] = np.diag(spacing)
    center = body.to_world(np.asarray(center_body, float)[None])[0]
    affine[:3, 3] = center - affine[:3, :3] @ ((np.asarray(shape) - 1) / 2)
    vol = Volume(np.zeros(shape, np.uint8), affine)
    return vol, vol.voxel_centers_ras().reshape(-1, 3)


REQUIRED = [
    "skin", "subcutaneous_fat",
    # muscles
    "rectus_abdominis_left", "abdominal_obliques_right", "autochthon_left", "autochthon_right",
    "iliopsoas_left", "iliopsoas_right", "gluteus_maximus_left", "quadriceps_femoris_right",
    # bones
    "vertebrae_L1", "vertebrae_L3", "vertebrae_L5", "vertebrae_T10", "sacrum", "rib_left_7",
    "rib_right_9", "hip_left", "hip_right", "femur_left", "femur_right",
    # organs
    "lung_left", "lung_right", "heart", "liver", "kidney_left", "kidney_right", "spleen",
    "urinary_bladder",
]


def test_trunk_scan_holds_every_required_structure(trunk_subject):
    present = set(trunk_subject.labels.present().values())
    missing = [name for name in REQUIRED if name not in present]
    assert not missing, f"absent from a trunk scan: {missing}"


def test_vertebrae_are_separate_bones(lean):
    from scipy import ndimage

    names = [f"vertebrae_L{i}" for i in range(1, 6)]
    vol, pts = grid_points(lean, (1.5, 1.5, 1.5), (80, 60, 150), (0, 0, 1060))
    painted = lean.paint(pts)["label"].reshape(vol.shape)
    ids = {n: i for i, n in lean.label_names.items()}
    centres = []
    for name in names:
        mask = painted == ids[name]
        assert mask.sum() > 1000, name
        _, n_parts = ndimage.label(mask)
        assert n_parts == 1, f"{name} falls apart into {n_parts} pieces"
        # a disc separates each vertebra from the next: they never touch
        centres.append(np.argwhere(mask).mean(0))
    for a, b in zip(names, names[1:]):
        touching = ndimage.binary_dilation(painted == ids[a]) & (painted == ids[b])
        assert not touching.any(), f"{a} touches {b}"
    assert np.all(np.diff(np.array(centres)[:, 2]) < 0), "L1 above L2 above ... L5"


def test_labels_and_images_are_deterministic_for_a_seed(lean):
    a = make_subject(scan=SMALL, body=lean)
    b = make_subject(scan=SMALL, body=lean)
    c = make_subject(scan=ScanParams(**{**SMALL.to_dict(), "seed": 7}), body=lean)
    np.testing.assert_array_equal(a.image.data, b.image.data)
    np.testing.assert_array_equal(a.labels.data, c.labels.data)
    assert not np.array_equal(a.image.data, c.image.data)


def test_true_thickness_is_the_distance_from_skin_to_fascia(android):
    """Independent check with VTK's exact point-to-triangle distance to the fascia mesh."""
    import pyvista as pv

    vol, pts = grid_points(android, (2.0, 2.0, 2.0), (100, 80, 30), (0, 130, 1060))
    painted = android.paint(pts)
    skin = np.flatnonzero(painted["label"] == 1)
    fat = np.flatnonzero(painted["label"] == 2)
    assert skin.size > 500 and fat.size > 5000
    verts, _, faces = android.fascia
    mesh = pv.PolyData(android.to_world(verts),
                       faces=np.column_stack([np.full(len(faces), 3), faces]).ravel())
    rng = np.random.default_rng(0)
    for idx, lo_off, hi_off in ((skin, 0.0, android.params.skin_mm), (fat, -np.inf, 0.0)):
        sample = rng.choice(idx, 400, replace=False)
        probe = pv.PolyData(pts[sample]).compute_implicit_distance(mesh)
        dist = np.abs(np.asarray(probe["implicit_distance"]))
        truth = painted["thickness_mm"][sample]
        # a skin point lies between t and t + skin from the fascia, a fat point within t
        excess = dist - truth
        assert np.all(excess > lo_off - 0.15) and np.all(excess <= hi_off + 0.15), \
            (excess.min(), excess.max())


def test_fat_follows_the_pattern_and_android_belly_is_thick(android):
    a = android.anatomy
    z = 1050 * a.s
    yc = a.trunk_profile(np.array([z]))[1][0]
    belly = np.array([[0.0, yc + 300.0, z]])
    back = np.array([[0.0, yc - 300.0, z]])
    # thickness at the fascia points nearest to points far in front of / behind the trunk
    t_front = android.true_thickness(android.to_world(belly))[0]
    t_back = android.true_thickness(android.to_world(back))[0]
    assert t_front > 20.0 and t_front > 2.0 * t_back
    gynoid = PhantomBody(PhantomParams.preset("gynoid"))
    hip = np.array([[gynoid.anatomy.joints["hip_right"][0] + 300.0, 0.0,
                     gynoid.anatomy.joints["hip_right"][2]]])
    t_hip = gynoid.true_thickness(gynoid.to_world(hip))[0]
    android_hip = np.array([[android.anatomy.joints["hip_right"][0] + 300.0, 0.0,
                             android.anatomy.joints["hip_right"][2]]])
    assert t_hip > android.true_thickness(android.to_world(android_hip))[0]


def test_same_skeleton_under_more_fat(lean):
    """Rule R3: fat changes neither bones nor organs; the fat layer gets thicker."""
    fat = PhantomBody(PhantomParams(fat_mm=14.0, fat_pattern_mm=20.0))
    vol, pts = grid_points(lean, (3.0, 3.0, 3.0), (130, 90, 60), (0, 20, 1100))
    a = lean.paint(pts)["label"]
    b = fat.paint(pts)["label"]
    bone = {i for i, n in lean.label_names.items() if n.startswith(("vertebrae", "rib", "hip"))}
    bone_a, bone_b = np.isin(a, list(bone)), np.isin(b, list(bone))
    assert bone_a.sum() > 2000
    np.testing.assert_array_equal(a[bone_a], b[bone_a])
    np.testing.assert_array_equal(bone_a, bone_b)
    assert (b == 2).sum() > 2.5 * (a == 2).sum()


def test_mild_asymmetry_makes_the_right_side_fatter():
    body = PhantomBody(PhantomParams(fat_mm=10.0, asymmetry=0.08))
    z = 1050 * body.anatomy.s
    right = body.true_thickness(body.to_world(np.array([[400.0, 0.0, z]])))[0]
    left = body.true_thickness(body.to_world(np.array([[-400.0, 0.0, z]])))[0]
    assert right > 1.1 * left


def test_pose_moves_the_body_and_its_sagittal_plane():
    from mri_anatomy.phantom._write import sagittal_plane

    body = PhantomBody(PhantomParams(rotation_deg=(0.0, 0.0, 12.0), shift_mm=(15.0, -5.0, 30.0)))
    plane = sagittal_plane(body)
    np.testing.assert_allclose(plane["point_ras_mm"], [15.0, -5.0, 30.0], atol=1e-9)
    angle = np.degrees(np.arccos(np.dot(plane["normal"], [1.0, 0.0, 0.0])))
    assert angle == pytest.approx(12.0, abs=1e-6)
    marks = body.landmarks()
    mid = 0.5 * (marks["hip_right"] + marks["hip_left"])
    assert abs(np.dot(mid - plane["point_ras_mm"], plane["normal"])) < 1e-6


@pytest.mark.parametrize("contrast", ["t1", "dixon", "ct"])
def test_contrasts_show_tissues_as_they_should(lean, contrast):
    subject = make_subject(PhantomParams(fat_mm=12.0), ScanParams(
        contrast=contrast, shape=(72, 56, 24), spacing_mm=(5.0, 5.0, 8.0), region="abdomen",
        bias=0.0))
    lab = subject.labels

    def median(image, name):
        return float(np.median(image.data[lab.mask(name)]))

    fat_ids = ["subcutaneous_fat"]
    muscle = [n for n in lab.present().values() if n.startswith(("autochthon", "iliopsoas"))]
    bone = [n for n in lab.present().values() if n.startswith("vertebrae")]
    if contrast == "t1":
        img = subject.images["t1"]
        assert median(img, fat_ids[0]) > 2.5 * np.median(img.data[lab.mask(*muscle)])
    elif contrast == "dixon":
        fat, water = subject.images["fat"], subject.images["water"]
        assert median(fat, fat_ids[0]) > 4 * median(water, fat_ids[0])
        m = lab.mask(*muscle)
        assert np.median(water.data[m]) > 4 * np.median(fat.data[m])
    else:
        ct = subject.images["ct"]
        assert -140 < median(ct, fat_ids[0]) < -60
        assert 20 < np.median(ct.data[lab.mask(*muscle)]) < 80
        assert np.median(ct.data[lab.mask(*bone)]) > 200
        # the scanner table lies under the back, outside the body
        body = lab.data > 0
        posterior = ct.ijk_to_ras(np.argwhere(body))[:, 1].min()
        ijk_bg = np.argwhere(~body)
        y_bg = ct.ijk_to_ras(ijk_bg)[:, 1]
        under = ijk_bg[y_bg < posterior - 5]
        assert np.mean(ct.data[tuple(under.T)] > -900) > 0.05


def test_bias_field_varies_fat_signal_smoothly(lean):
    flat = make_subject(scan=ScanParams(**{**SMALL.to_dict(), "bias": 0.0, "noise": 0.0}),
                        body=lean)
    biased = make_subject(scan=ScanParams(**{**SMALL.to_dict(), "bias": 0.3, "noise": 0.0}),
                          body=lean)
    fat = flat.labels.mask("subcutaneous_fat")
    ratio = biased.image.data[fat].astype(float) / np.maximum(flat.image.data[fat], 1)
    assert ratio.std() > 0.05
    assert np.percentile(ratio, 99) < np.exp(0.3) * 1.05


@pytest.mark.slow
def test_any_grid_gives_the_same_anatomy(lean):
    """Structure volumes measured on isotropic, anisotropic, flipped and oblique grids agree."""
    from .conftest import oblique_affine

    volumes = {}
    center = lean.landmarks()["L1"] + [0.0, 30.0, 0.0]
    organs = ("kidney_left", "kidney_right", "liver", "spleen")
    ids = {n: i for i, n in lean.label_names.items()}
    for name, spacing, rot in [("iso", (2.0, 2.0, 2.0), None), ("aniso", (1.5, 1.5, 4.5), None),
                               ("flipped", (-2.0, 2.0, -2.5), None),
                               ("oblique", (2.0, 2.0, 3.0), (15.0, 10.0, 25.0))]:
        shape = tuple(int(e / abs(s)) for e, s in zip((300, 220, 240), spacing))
        affine = np.diag(list(spacing) + [1.0]) if rot is None else \
            oblique_affine(spacing, rot, (0, 0, 0))
        affine[:3, 3] = center - affine[:3, :3] @ ((np.asarray(shape) - 1) / 2)
        vol = Volume(np.zeros(shape, np.uint8), affine)
        painted = lean.paint(vol.voxel_centers_ras().reshape(-1, 3))["label"]
        voxel = abs(np.linalg.det(affine[:3, :3]))
        volumes[name] = {n: (painted == ids[n]).sum() * voxel for n in organs}
    assert volumes["iso"]["liver"] > 8e5  # 0.8 l or more: the whole liver is in the box
    for name in volumes:
        for organ, v in volumes[name].items():
            assert v == pytest.approx(volumes["iso"][organ], rel=0.03), (name, organ)


def test_structure_mesh_matches_its_labels(lean):
    mesh = structure_mesh(lean, "kidney_right", step_mm=1.0)
    vol, pts = grid_points(lean, (1.0, 1.0, 1.0), (90, 90, 140), (62, 5, 1112))
    painted = lean.paint(pts)["label"]
    label_volume = (painted == next(i for i, n in lean.label_names.items()
                                    if n == "kidney_right")).sum()
    assert mesh.volume_mm3() == pytest.approx(float(label_volume), rel=0.03)
    # the mesh is closed and outward
    assert mesh.to_trimesh().is_watertight


def test_skin_meshes_carry_the_true_thickness(lean):
    meshes = skin_meshes(lean)
    skin, fascia = meshes["skin"], meshes["fascia"]
    assert 1.5e6 < skin.area_mm2() < 2.1e6, "a 1.75 m adult has about 1.8 m2 of skin"
    t = skin.point_data["thickness_mm"]
    assert np.all(t >= 0) and 2.0 < np.median(t) < 4.0
    from scipy.spatial import cKDTree

    d, _ = cKDTree(fascia.points_ras_mm).query(skin.points_ras_mm)
    # skin vertices sit fat + skin above the fascia (nearest-vertex distances, 4 mm mesh)
    inner = np.percentile(d - t - lean.params.skin_mm, [10, 90])
    assert -0.6 < inner[0] and inner[1] < 1.5


def test_scan_grid_fits_the_region_and_keeps_the_axcodes(lean):
    for codes in ("RAS", "LPS", "LAS"):
        affine = scan_affine(lean, ScanParams(shape=(64, 48, 40), region="abdomen",
                                              axcodes=codes))
        vol = Volume(np.zeros((64, 48, 40)), affine)
        assert "".join(vol.axcodes) == codes
        assert vol.spacing[0] == pytest.approx(vol.spacing[1])


def test_tissue_labels_collapse_to_segmentation_classes(trunk_subject):
    tl = trunk_subject.tissue_labels()
    assert isinstance(tl, LabelVolume)
    assert set(tl.names.values()) == {"background", "skin", "subcutaneous_fat", "inner_body",
                                      "muscle"}
    np.testing.assert_array_equal(tl.data == 1, trunk_subject.labels.data == 1)
    assert (tl.data == 4).sum() > 0.1 * (tl.data >= 3).sum()


@pytest.mark.parametrize("bad, message", [
    (dict(height_mm=100.0), "height_mm"), (dict(fat_pattern="pear"), "fat_pattern"),
    (dict(asymmetry=0.5), "asymmetry"), (dict(rotation_deg=(0, 0, 90)), "rotation_deg"),
    (dict(shift_mm=(0, np.nan, 0)), "shift_mm"),
])
def test_bad_phantom_parameters_name_the_parameter(bad, message):
    with pytest.raises(ValueError, match=message):
        PhantomParams(**bad)


def test_bad_scan_parameters_and_unknown_keys():
    with pytest.raises(ValueError, match="contrast"):
        ScanParams(contrast="pet")
    with pytest.raises(ValueError, match="axcodes"):
        ScanParams(axcodes="RRS")
    with pytest.raises(ValueError, match="section .phantom.: unknown key .fatness."):
        PhantomParams.preset("lean", fatness=3)
    with pytest.raises(ValueError, match="spacing_mm"):
        ScanParams(spacing_mm=(1, 0, 1))


def test_paint_does_not_modify_its_input(lean):
    pts = np.random.default_rng(0).uniform(-100, 100, (1000, 3))
    pts.setflags(write=False)
    before = pts.copy()
    lean.paint(pts)
    np.testing.assert_array_equal(pts, before)
