"""The data types: validation when built, geometry derived from the affine only."""

import numpy as np
import pytest

from mri_anatomy import LabelVolume, Surface, Volume, reorient
from mri_anatomy.affines import apply_affine, check_affine, is_oblique

from .conftest import oblique_affine


def test_spacing_is_column_norms_of_affine():
    vol = Volume(np.zeros((4, 5, 6)), oblique_affine())
    assert vol.spacing == pytest.approx((0.9, 0.9, 4.4))
    assert is_oblique(vol.affine)
    assert not is_oblique(np.diag([-1.0, 2.0, 3.0, 1.0]))


@pytest.mark.parametrize("affine, message", [
    (np.eye(3), "4x4"),
    (np.diag([1.0, 1.0, 0.0, 1.0]), "singular"),
    (np.array([[1, 0, 0, 0], [2, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]), "singular"),
    (np.where(np.eye(4) == 1, np.nan, 0.0), "NaN"),
    (np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1.0]]), "last row"),
])
def test_bad_affines_are_rejected_with_their_problem(affine, message):
    with pytest.raises(ValueError, match=message):
        Volume(np.zeros((2, 2, 2)), affine)


@pytest.mark.parametrize("data, message", [
    (np.zeros((3, 3)), "2-D"),
    (np.zeros((0, 3, 3)), "empty"),
    (np.full((2, 2, 2), np.nan), "NaN"),
    (np.array([[[np.inf]]]), "NaN or infinite"),
    (np.zeros((2, 2, 2), complex), "magnitude"),
    (np.zeros((2, 2, 2, 2, 2)), "3-D"),
])
def test_bad_data_is_rejected_with_its_problem(data, message):
    with pytest.raises(ValueError, match=message):
        Volume(data, np.eye(4))


def test_volume_is_read_only_and_does_not_copy():
    arr = np.zeros((3, 3, 3), np.float32)
    vol = Volume(arr, np.eye(4))
    with pytest.raises(ValueError):
        vol.data[0, 0, 0] = 1
    assert np.shares_memory(vol.data, arr)
    assert arr.flags.writeable


def test_crop_keeps_world_positions():
    vol = Volume(np.arange(10 * 12 * 14, dtype=float).reshape(10, 12, 14), oblique_affine())
    sub = vol[2:9:3, ::-1, 5:6]
    assert sub.shape == (3, 12, 1)
    for ijk_sub in [(0, 0, 0), (2, 11, 0), (1, 4, 0)]:
        ijk = (2 + 3 * ijk_sub[0], 11 - ijk_sub[1], 5 + ijk_sub[2])
        np.testing.assert_allclose(sub.ijk_to_ras(ijk_sub), vol.ijk_to_ras(ijk), atol=1e-9)
        assert sub.data[ijk_sub] == vol.data[ijk]
    with pytest.raises(IndexError, match="drop the axis"):
        vol[3]


def test_a_mask_box_holds_every_true_voxel_grown_and_clipped_to_the_array():
    from mri_anatomy.volume import mask_box

    mask = np.zeros((10, 12, 14), bool)
    assert mask_box(mask, 3) is None
    mask[2, 5, 13] = mask[4, 9, 6] = True
    assert mask_box(mask) == (slice(2, 5), slice(5, 10), slice(6, 14))
    assert mask_box(mask, 3) == (slice(0, 8), slice(2, 12), slice(3, 14))
    box = mask_box(mask, 1)
    assert mask[box].sum() == mask.sum()


def test_a_box_s_smallest_face_inside_the_grid():
    """inner_face: the fewest voxels on a face of the box that lies inside the grid (faces on
    the grid's border do not count), None where the box is the whole grid."""
    from mri_anatomy.volume import inner_face

    shape = (10, 12, 14)
    assert inner_face((slice(0, 10), slice(0, 12), slice(0, 14)), shape) is None
    assert inner_face((slice(0, 10), slice(2, 12), slice(0, 14)), shape) == 10 * 14
    # faces inside: across axis 0 (10 x 9), 1 (2 x 9), 2 (2 x 10)
    assert inner_face((slice(3, 5), slice(2, 12), slice(0, 9)), shape) == 2 * 9
    assert inner_face((slice(0, 10), slice(0, 12), slice(1, 14)), shape) == 10 * 12


@pytest.mark.parametrize("target", ["RAS", "LPS", "SAL", "IRP"])
def test_reorient_moves_indices_never_world_positions(target):
    rng = np.random.default_rng(0)
    affine = np.array([[0, 0, -2.0, 50], [0.9, 0, 0, -30], [0, -1.1, 0, 12], [0, 0, 0, 1]])
    vol = Volume(rng.random((6, 7, 8)), affine)
    out = reorient(vol, target)
    assert "".join(out.axcodes) == target
    # every voxel value sits at the same RAS position as before
    world_in = vol.voxel_centers_ras().reshape(-1, 3)
    ijk_out = np.rint(out.ras_to_ijk(world_in)).astype(int)
    np.testing.assert_allclose(out.ijk_to_ras(ijk_out), world_in, atol=1e-9)
    np.testing.assert_array_equal(out.data[tuple(ijk_out.T)], vol.data.reshape(-1))


def test_label_volume_names_every_id():
    data = np.array([0, 1, 2, 2]).reshape(1, 2, 2)
    with pytest.raises(ValueError, match=r"\[2\]"):
        LabelVolume(data, np.eye(4), {1: "skin"})
    lab = LabelVolume(data, np.eye(4), {"1": "skin", 2: "fat"})
    assert lab.names[0] == "background" and lab.id_of("fat") == 2
    assert lab.mask("skin", 2).sum() == 3
    with pytest.raises(ValueError, match="unique"):
        LabelVolume(data, np.eye(4), {1: "skin", 2: "skin"})
    with pytest.raises(ValueError, match="integer"):
        LabelVolume(data.astype(float), np.eye(4), {1: "a", 2: "b"})
    sub = lab[:, :1]
    assert isinstance(sub, LabelVolume) and sub.names == lab.names


def test_surface_validation_and_normals():
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    faces = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    s = Surface(pts, faces, {"thickness_mm": np.arange(4.0)})
    assert s.volume_mm3() == pytest.approx(1 / 6)  # outward winding
    assert np.allclose(np.linalg.norm(s.vertex_normals(), axis=1), 1)
    with pytest.raises(ValueError, match="outside"):
        Surface(pts, faces + 1)
    with pytest.raises(ValueError, match="NaN"):
        Surface(np.where(pts == 1, np.nan, pts), faces)
    with pytest.raises(ValueError, match="vertices"):
        Surface(pts, faces, {"uv": np.zeros((3, 2))})
    back = Surface.from_pyvista(s.to_pyvista())
    np.testing.assert_array_equal(back.faces, s.faces)
    np.testing.assert_array_equal(back.point_data["thickness_mm"], np.arange(4.0))


def test_apply_affine_and_check_affine_agree_with_matrix_product():
    a = check_affine(oblique_affine())
    p = np.random.default_rng(1).random((5, 3))
    expected = (a @ np.column_stack([p, np.ones(5)]).T).T[:, :3]
    np.testing.assert_allclose(apply_affine(a, p), expected)
