"""Reference anatomies from their three sources, the segment atlas, and the mesh helpers."""

from __future__ import annotations

import numpy as np
import pytest

from mri_anatomy.io import save_reference
from mri_anatomy.mesh_ops import boundary_vertices, closest_points, mask_surface, weld
from mri_anatomy.reference import (
    Plane,
    ReferenceAnatomy,
    load_reference,
    mirror_name,
    phantom_reference,
    reference_from_labels,
    side_of,
)
from mri_anatomy.surface import Surface
from mri_anatomy.uv_atlas import CHARTS
from mri_anatomy.volume import LabelVolume

from .conftest import REPO, data_path


# ---- mesh helpers ---------------------------------------------------------------------------
def test_closest_points_match_trimesh(rng):
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=3, radius=50.0)
    mesh.vertices += rng.normal(scale=1.0, size=mesh.vertices.shape)
    surface = Surface(mesh.vertices, mesh.faces)
    queries = rng.normal(size=(400, 3)) * 40.0
    ours = closest_points(surface, queries)
    theirs, dist, _ = trimesh.proximity.closest_point(mesh, queries)
    np.testing.assert_allclose(ours.distance, dist, atol=1e-6)
    np.testing.assert_allclose(ours.points, theirs, atol=1e-6)
    # barycentric weights rebuild the point
    np.testing.assert_allclose(ours.interpolate(surface, surface.points_ras_mm), ours.points,
                               atol=1e-6)
    assert np.all(ours.bary >= -1e-9) and np.allclose(ours.bary.sum(1), 1.0)


@pytest.mark.parametrize("spacing", [(1.0, 1.0, 1.0), (0.8, 0.8, 3.0)])
def test_mask_surface_is_in_world_mm_and_open_at_the_array_border(spacing):
    shape = tuple(int(round(120 / s)) for s in spacing)
    affine = np.diag(list(spacing) + [1.0])
    affine[:3, 0] *= -1  # a left-handed grid (RAS x flipped) must keep normals outward
    affine[:3, 3] = [10.0, -20.0, 5.0]
    ijk = np.indices(shape).reshape(3, -1).T
    world = ijk @ affine[:3, :3].T + affine[:3, 3]
    centre = world.mean(0)
    ball = (np.linalg.norm(world - centre, axis=1) <= 40.0).reshape(shape)
    surface = mask_surface(ball, affine)
    r = np.linalg.norm(surface.points_ras_mm - centre, axis=1)
    assert abs(np.median(r) - 40.0) < 0.5 * max(spacing)
    assert surface.volume_mm3() > 0  # outward normals
    assert not boundary_vertices(surface).any()  # closed inside the array
    cut = ball.copy()
    cut[:, :, : shape[2] // 2] = ball[:, :, shape[2] // 2][:, :, None]  # touches the bottom
    open_surface = mask_surface(cut, affine)
    assert boundary_vertices(open_surface).any()


def test_weld_keeps_texture_seams():
    # two triangles sharing an edge, as a soup; one copy of a shared vertex has another uv
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    uv = np.array([[0, 0], [1, 0], [0, 1], [1, 0], [1, 1], [0.5, 1]], float)
    soup = Surface(pts, [[0, 1, 2], [3, 4, 5]], {"uv": uv})
    assert weld(soup).n_points == 4
    assert weld(soup, by=("uv",)).n_points == 5


def test_names_give_sides_and_partners():
    names = ["femur_left", "femur_right", "bone_hip_bone_L", "bone_hip_bone_R", "rib_left_7",
             "rib_right_7", "spleen"]
    assert [side_of(n) for n in names] == ["left", "right", "left", "right", "left", "right",
                                           "midline"]
    assert mirror_name("rib_left_7", names) == "rib_right_7"
    assert mirror_name("bone_hip_bone_R", names) == "bone_hip_bone_L"
    assert mirror_name("spleen", names) is None


# ---- the phantom reference ------------------------------------------------------------------
@pytest.fixture(scope="module")
def phantom_ref():
    return phantom_reference(structures=["femur_left", "femur_right", "vertebrae_L3", "liver"])


def test_phantom_reference_skin_atlas(phantom_ref):
    ref = phantom_ref
    uv = np.asarray(ref.skin.point_data["uv"])
    chart = np.asarray(ref.skin.point_data["atlas_chart"])
    assert uv.min() >= 0 and uv.max() <= 1
    names = list(CHARTS)
    for i, name in enumerate(names):
        u0, u1 = CHARTS[name]
        sel = chart == i
        assert sel.sum() > 1000, name
        assert uv[sel, 0].min() >= u0 - 1e-9 and uv[sel, 0].max() <= u1 + 1e-9
    pts = ref.skin.points_ras_mm
    trunk = chart == 0
    # the trunk's v rises with height; its anterior midline is the chart's middle column
    assert np.corrcoef(pts[trunk, 2], uv[trunk, 1])[0, 1] > 0.95
    front = trunk & (np.abs(pts[:, 0]) < 10) & (pts[:, 1] > 60) & (np.abs(pts[:, 2]) < 100)
    assert front.sum() > 20
    np.testing.assert_allclose(uv[front, 0], np.mean(CHARTS["trunk"]), atol=0.01)
    # right arm on the right (RAS +x), left leg on the left
    assert pts[chart == names.index("arm_right"), 0].mean() > 150
    assert pts[chart == names.index("leg_left"), 0].mean() < -50


def test_phantom_reference_structures_plane_and_roundtrip(phantom_ref, tmp_path):
    ref = phantom_ref
    assert ref.names == ["femur_left", "femur_right", "vertebrae_L3", "liver"] or \
        sorted(ref.names) == sorted(["femur_left", "femur_right", "vertebrae_L3", "liver"])
    assert ref.structure("femur_left").mirror == "femur_right"
    assert ref.structure("vertebrae_L3").axial
    # the plane maps one femur onto the other
    left = ref.structure("femur_left").mesh.points_ras_mm.mean(0)
    right = ref.structure("femur_right").mesh.points_ras_mm.mean(0)
    np.testing.assert_allclose(ref.sagittal_plane.reflect(left[None])[0], right, atol=2.0)
    folder = save_reference(ref, tmp_path / "ref")
    back = load_reference(folder)
    assert back.names == ref.names
    np.testing.assert_allclose(back.skin.point_data["uv"], ref.skin.point_data["uv"], atol=1e-6)
    np.testing.assert_allclose(back.sagittal_plane.normal, ref.sagittal_plane.normal)
    assert back.structure("vertebrae_L3").axial and back.structure("femur_right").side == "right"


def test_plane_reflection_is_an_involution(rng):
    plane = Plane([3.0, 1.0, -2.0], [1.0, 0.1, 0.0])
    pts = rng.normal(size=(10, 3)) * 50
    np.testing.assert_allclose(plane.reflect(plane.reflect(pts)), pts, atol=1e-9)
    homog = np.c_[pts, np.ones(10)] @ plane.reflection_matrix().T
    np.testing.assert_allclose(homog[:, :3], plane.reflect(pts), atol=1e-9)


def test_reference_errors_name_the_file(tmp_path):
    from mri_anatomy.errors import InputError, MissingInputError

    with pytest.raises(MissingInputError):
        load_reference(tmp_path / "nowhere")
    with pytest.raises(InputError, match="no manifest"):
        load_reference(tmp_path)
    (tmp_path / "names.csv").write_text("file,tissue\nskin.ply,skin\n")
    with pytest.raises(InputError, match="units and frame"):
        load_reference(tmp_path)
    with pytest.raises(InputError, match="skin.ply"):
        load_reference(tmp_path, units="m", frame="LSA")
    skin = Surface([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]])
    with pytest.raises(ValueError, match="uv"):
        ReferenceAnatomy("x", skin, (), Plane([0, 0, 0], [1, 0, 0]))


# ---- real references ------------------------------------------------------------------------
@pytest.mark.data
def test_bodyparts3d_loads_in_ras_mm_with_all_structures():
    data_path("reference", "bodyparts3d", "names.csv")
    ref = load_reference(REPO / "sample_configs" / "reference_bodyparts3d.yaml")
    rows = (data_path("reference", "bodyparts3d", "names.csv").read_text().splitlines()[1:])
    assert len(ref.structures) == len(rows) - 2  # every row but the outer and inner skin
    assert "skin_inner" in ref.surfaces
    lo, hi = ref.skin.bounds_ras_mm
    assert 1700 < hi[2] - lo[2] < 1950          # a man's height, in mm
    skull = ref.structure("bone_skull").mesh.points_ras_mm.mean(0)
    sacrum = ref.structure("bone_sacrum").mesh.points_ras_mm.mean(0)
    sternum = ref.structure("bone_sternum").mesh.points_ras_mm.mean(0)
    assert skull[2] > sternum[2] > sacrum[2]     # superior is +z
    assert sternum[1] > ref.structure("bone_vert_thoracic").mesh.points_ras_mm.mean(0)[1]
    assert ref.structure("bone_femur_L").mesh.points_ras_mm.mean(0)[0] < 0  # left is -x
    assert ref.structure("bone_femur_L").mirror == "bone_femur_R"
    assert ref.structure("bone_vert_lumbar").axial and not ref.structure("bone_femur_R").axial
    assert abs(ref.sagittal_plane.normal[0]) > 0.99
    chart = np.asarray(ref.skin.point_data["atlas_chart"])
    assert set(np.unique(chart)) == set(range(len(CHARTS)))
    assert ref.skin.volume_mm3() > 0


@pytest.mark.data
def test_makehuman_keeps_its_own_uvs():
    import trimesh

    path = data_path("reference", "makehuman", "makehuman_hm08_body_uv.obj")
    ref = load_reference(REPO / "sample_configs" / "reference_makehuman.yaml")
    assert "atlas_chart" not in ref.skin.point_data
    tm = trimesh.load(path, process=False, force="mesh")
    uv = np.asarray(ref.skin.point_data["uv"])
    np.testing.assert_allclose([uv.min(0), uv.max(0)],
                               [tm.visual.uv.min(0), tm.visual.uv.max(0)], atol=1e-6)
    assert ref.skin.n_points < 2 * len(tm.vertices)  # welded, seams kept
    assert ref.provenance["not_meshes_skipped"] == ["default.mhskel"]


@pytest.mark.data
def test_reference_from_a_totalsegmentator_label_map():
    data_path("scans", "ct_torso", "seg_total_fast_multilabel.nii.gz")
    ref = load_reference(REPO / "sample_configs" / "reference_ct_torso_labels.yaml")
    for name in ("vertebrae_L3", "sacrum", "femur_left", "hip_right", "liver", "kidney_left",
                 "iliopsoas_right", "gluteus_maximus_left"):
        assert name in ref.names, name
    assert ref.structure("vertebrae_L3").axial and ref.structure("sacrum").axial
    assert ref.structure("kidney_left").mirror == "kidney_right"
    assert ref.structure("liver").tissue_class == "organ"
    assert ref.structure("iliopsoas_right").tissue_class == "muscle"
    assert boundary_vertices(ref.skin).any()  # the field of view cuts the body: open skin
    # meshes lie where the labels are
    labels = ref.structure("liver").mesh.points_ras_mm
    assert ref.skin.bounds_ras_mm[0][2] <= labels[:, 2].min()


def test_reference_from_labels_on_a_small_volume():
    shape = (40, 40, 30)
    data = np.zeros(shape, np.int16)
    data[5:35, 5:35, :] = 3                       # a body, cut at the top and bottom
    data[10:16, 15:25, 8:22] = 1                  # 'kidney_right' (x low = right in LPS... )
    data[24:30, 15:25, 8:22] = 2
    affine = np.diag([-2.0, 2.0, 3.0, 1.0])       # i runs to the left: RAS x decreasing
    labels = LabelVolume(data, affine, {1: "kidney_right", 2: "kidney_left", 3: "soft"})
    ref = reference_from_labels(labels, body_mask=data > 0, min_voxels=10)
    right = ref.structure("kidney_right").mesh.points_ras_mm.mean(0)
    left = ref.structure("kidney_left").mesh.points_ras_mm.mean(0)
    assert right[0] > left[0]  # the kidney labelled right lies at +x (RAS right)
    np.testing.assert_allclose(ref.sagittal_plane.reflect(left[None])[0], right, atol=1.0)
    assert boundary_vertices(ref.skin).any()
