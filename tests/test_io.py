"""Loading and saving in world space: a point's RAS position is the same whichever library or
format wrote the file, for flipped, permuted, oblique and anisotropic grids."""

import gzip

import nibabel as nib
import numpy as np
import pytest
import SimpleITK as sitk

from mri_anatomy import InputError, LabelVolume, MissingInputError, Surface, Volume
from mri_anatomy.affines import LPS_TO_RAS
from mri_anatomy.io import (
    labels_sidecar,
    load_labels,
    load_surface,
    load_volume,
    read_dicom_series,
    save_dicom_series,
    save_labels,
    save_surface,
    save_volume,
)
from .conftest import data_path, oblique_affine

SHAPE = (20, 24, 16)
MARKER_IJK = (5, 17, 11)

AFFINES = {
    "ras_iso": np.diag([1.0, 1.0, 1.0, 1.0]),
    "lps_flipped": np.array([[-1.0, 0, 0, 90], [0, -1.0, 0, 110], [0, 0, 1.0, -40],
                             [0, 0, 0, 1]]),
    "permuted_anisotropic": np.array([[0, 0, -4.4, 30], [0.9, 0, 0, -100], [0, -0.9, 0, 60],
                                      [0, 0, 0, 1]]),
    "oblique_anisotropic": oblique_affine(),
}
FORMATS = [".nii", ".nii.gz", ".nrrd", ".mha", ".mhd"]


def marker_volume(affine, dtype=np.int16):
    data = np.zeros(SHAPE, dtype)
    data[MARKER_IJK] = 1000
    data[0, 0, 0] = 7  # a second, asymmetric mark: catches flips that keep the first in place
    return Volume(data, affine)


def marker_ras(vol):
    """World position of the brightest voxel."""
    ijk = np.unravel_index(np.argmax(vol.data), vol.shape)
    return vol.ijk_to_ras(ijk)


def write_with_nibabel(vol, path):
    nib.Nifti1Image(np.asarray(vol.data), vol.affine).to_filename(path)


def write_with_sitk(vol, path):
    """SimpleITK, told the grid in its own LPS terms."""
    lps = LPS_TO_RAS @ vol.affine
    spacing = np.linalg.norm(lps[:3, :3], axis=0)
    img = sitk.GetImageFromArray(np.ascontiguousarray(np.asarray(vol.data).transpose(2, 1, 0)))
    img.SetSpacing(spacing.tolist())
    img.SetDirection((lps[:3, :3] / spacing).ravel().tolist())
    img.SetOrigin(lps[:3, 3].tolist())
    sitk.WriteImage(img, str(path))


def sitk_ras_affine(path):
    img = sitk.ReadImage(str(path))
    lps = np.eye(4)
    lps[:3, :3] = np.reshape(img.GetDirection(), (3, 3)) * np.array(img.GetSpacing())
    lps[:3, 3] = img.GetOrigin()
    return LPS_TO_RAS @ lps


@pytest.mark.parametrize("name", list(AFFINES))
@pytest.mark.parametrize("suffix", FORMATS)
def test_round_trip_keeps_grid_and_values(tmp_path, name, suffix):
    vol = marker_volume(AFFINES[name])
    path = save_volume(vol, tmp_path / f"scan{suffix}")
    back = load_volume(path)
    assert back.shape == vol.shape
    np.testing.assert_allclose(back.affine, vol.affine, atol=1e-4)
    np.testing.assert_array_equal(back.data, vol.data)
    assert back.data.dtype == vol.data.dtype


@pytest.mark.parametrize("name", list(AFFINES))
@pytest.mark.parametrize("writer, suffix", [
    ("mri_anatomy", ".nii.gz"), ("nibabel", ".nii.gz"), ("SimpleITK", ".nii.gz"),
    ("mri_anatomy", ".nrrd"), ("SimpleITK", ".nrrd"), ("mri_anatomy", ".mha"),
    ("SimpleITK", ".mha"),
])
def test_marker_lands_at_same_ras_whoever_wrote_the_file(tmp_path, name, writer, suffix):
    vol = marker_volume(AFFINES[name])
    path = tmp_path / f"scan{suffix}"
    {"mri_anatomy": save_volume, "nibabel": write_with_nibabel,
     "SimpleITK": write_with_sitk}[writer](vol, path)
    back = load_volume(path)
    np.testing.assert_allclose(marker_ras(back), marker_ras(vol), atol=1e-3)
    # the marker sits where the affine says, not merely at the same index
    np.testing.assert_allclose(marker_ras(back), vol.ijk_to_ras(MARKER_IJK), atol=1e-3)


@pytest.mark.parametrize("name", list(AFFINES))
@pytest.mark.parametrize("writer", ["mri_anatomy", "nibabel", "SimpleITK"])
def test_nibabel_and_simpleitk_agree_on_nifti(tmp_path, name, writer):
    vol = marker_volume(AFFINES[name])
    path = tmp_path / "scan.nii.gz"
    {"mri_anatomy": save_volume, "nibabel": write_with_nibabel,
     "SimpleITK": write_with_sitk}[writer](vol, path)
    np.testing.assert_allclose(sitk_ras_affine(path), nib.load(path).affine, atol=1e-3)
    np.testing.assert_allclose(load_volume(path).affine, nib.load(path).affine, atol=1e-6)
    itk = sitk.GetArrayFromImage(sitk.ReadImage(str(path))).transpose(2, 1, 0)
    np.testing.assert_array_equal(itk, np.asarray(nib.load(path).dataobj))


def test_sheared_affine_round_trips_in_nifti_and_is_refused_by_nrrd(tmp_path):
    affine = np.array([[1.0, 0.3, 0, 0], [0, 1.0, 0, 0], [0, 0, 2.0, 0], [0, 0, 0, 1]])
    vol = marker_volume(affine)
    back = load_volume(save_volume(vol, tmp_path / "shear.nii.gz"))
    np.testing.assert_allclose(back.affine, affine, atol=1e-5)
    with pytest.raises(ValueError, match="shear"):
        save_volume(vol, tmp_path / "shear.nrrd")
    assert not (tmp_path / "shear.nrrd").exists()


@pytest.mark.parametrize("name", list(AFFINES))
def test_dicom_series_round_trip_in_world_space(tmp_path, name):
    rng = np.random.default_rng(3)
    vol = Volume(rng.normal(100, 30, SHAPE).astype(np.float32), AFFINES[name])
    folder = save_dicom_series(vol, tmp_path / "series")
    assert len(list(folder.glob("*.dcm"))) == SHAPE[2]
    back = read_dicom_series(folder)
    # DICOM readers order slices along the slice normal: compare through world positions
    world = vol.voxel_centers_ras().reshape(-1, 3)
    ijk = back.ras_to_ijk(world)
    np.testing.assert_allclose(ijk, np.rint(ijk), atol=1e-3)
    values = back.data[tuple(np.rint(ijk).astype(int).T)]
    step = (vol.data.max() - vol.data.min()) / 32000
    np.testing.assert_allclose(values, vol.data.reshape(-1), atol=step)
    np.testing.assert_allclose(load_volume(folder / "slice_0003.dcm").affine, back.affine)


def test_vector_volume_round_trip(tmp_path):
    data = np.random.default_rng(0).normal(size=SHAPE + (3,)).astype(np.float32)
    vol = Volume(data, AFFINES["oblique_anisotropic"])
    for suffix in (".nii.gz", ".nrrd"):
        back = load_volume(save_volume(vol, tmp_path / f"field{suffix}"))
        assert back.n_components == 3
        np.testing.assert_allclose(back.data, data)
        np.testing.assert_allclose(back.affine, vol.affine, atol=1e-4)


def test_labels_round_trip_with_names(tmp_path):
    data = np.zeros(SHAPE, np.uint8)
    data[2:5, 3:9, 4:6] = 3
    data[10:12, 3:9, 4:6] = 9
    lab = LabelVolume(data, AFFINES["lps_flipped"], {3: "liver", 9: "spleen"})
    path = save_labels(lab, tmp_path / "labels.nii.gz")
    assert labels_sidecar(path).name == "labels.labels.json"
    back = load_labels(path)
    assert dict(back.names) == {0: "background", 3: "liver", 9: "spleen"}
    np.testing.assert_array_equal(back.data, data)
    # without a table, ids get placeholder names
    labels_sidecar(path).unlink()
    assert load_labels(path).names[9] == "label_9"


def test_real_dicom_series_lines_up_with_its_label_map_in_world_space():
    folder = data_path("scans", "ct_dicom_series")
    ct = load_volume(folder / "dicom")
    labels = load_labels(folder / "seg_total_v2_multilabel.nii.gz")
    assert ct.shape == labels.shape == (512, 512, 20)
    assert ct.axcodes == ("L", "P", "S")
    assert labels.axcodes == ("L", "A", "S")  # stored y-flipped
    ijk_lab = np.argwhere(labels.data > 0)
    ijk_ct = ct.ras_to_ijk(labels.ijk_to_ras(ijk_lab))
    np.testing.assert_allclose(ijk_ct, np.rint(ijk_ct), atol=1e-3)  # the same voxel centres
    hu = ct.data[tuple(np.rint(ijk_ct).astype(int).T)]
    assert np.mean(hu < -500) < 0.02, "labelled organs should not fall on air"
    assert np.median(hu) > 0
    # the same test, with the mistake of overlaying by index, fails: it must be able to fail
    hu_by_index = ct.data[tuple(ijk_lab.T)]
    assert np.mean(hu_by_index < -500) > 0.1


def test_meshes_round_trip_in_every_format(tmp_path):
    import pyvista as pv

    sphere = Surface.from_pyvista(pv.Sphere(radius=30, center=(10, -20, 5)))
    sphere = sphere.with_point_data(thickness_mm=sphere.points_ras_mm[:, 2].copy(),
                                    uv=sphere.points_ras_mm[:, :2] / 100 + 0.5)
    for suffix in (".vtp", ".vtk", ".ply", ".obj", ".stl"):
        back = load_surface(save_surface(sphere, tmp_path / f"s{suffix}"))
        assert back.n_faces == sphere.n_faces, suffix
        assert back.volume_mm3() == pytest.approx(sphere.volume_mm3(), rel=1e-5), suffix
        np.testing.assert_allclose(np.sort(back.points_ras_mm, axis=0),
                                   np.sort(sphere.points_ras_mm, axis=0), atol=1e-4)
        if suffix in (".vtp", ".vtk"):
            np.testing.assert_allclose(back.point_data["thickness_mm"],
                                       sphere.point_data["thickness_mm"])
        if suffix in (".vtp", ".vtk", ".obj"):
            assert "uv" in back.point_data, suffix


def test_mesh_frames_and_units_are_converted_once_at_the_edge(tmp_path):
    import pyvista as pv

    sphere = Surface.from_pyvista(pv.Sphere(radius=30, center=(10, -20, 5)))
    # written in LPS metres (as a user's other tool might), read back as RAS mm
    path = save_surface(sphere, tmp_path / "lps_m.vtp", units="m", frame="LPS")
    raw = pv.read(path)
    np.testing.assert_allclose(raw.center, [-0.010, 0.020, 0.005], atol=1e-6)
    back = load_surface(path, units="m", frame="LPS")
    np.testing.assert_allclose(back.points_ras_mm, sphere.points_ras_mm, atol=1e-6)
    # a frame of the other handedness keeps normals outward
    path = save_surface(sphere, tmp_path / "lsa.ply", frame="LSA")
    back = load_surface(path, frame="LSA")
    assert back.volume_mm3() == pytest.approx(sphere.volume_mm3(), rel=1e-6)
    assert load_surface(path).volume_mm3() == pytest.approx(sphere.volume_mm3(), rel=1e-6)


# --- bad input: a clear error naming the file and the problem, one test per case -------------
def test_missing_file(tmp_path):
    with pytest.raises(MissingInputError, match="nope.nii.gz: no such file"):
        load_volume(tmp_path / "nope.nii.gz")


def test_file_that_is_not_an_image(tmp_path):
    path = tmp_path / "notes.nii.gz"
    path.write_text("this is not an image")
    with pytest.raises(InputError, match=r"notes\.nii\.gz: not a NIfTI image"):
        load_volume(path)
    path = tmp_path / "notes.nrrd"
    path.write_text("this is not an image")
    with pytest.raises(InputError, match=r"notes\.nrrd: cannot read"):
        load_volume(path)


def test_truncated_nifti_gz(tmp_path):
    full = tmp_path / "full.nii.gz"
    save_volume(marker_volume(np.eye(4)), full)
    raw = gzip.decompress(full.read_bytes())
    cut = tmp_path / "cut.nii.gz"
    cut.write_bytes(gzip.compress(raw)[: len(gzip.compress(raw)) // 2])
    with pytest.raises(InputError, match=r"cut\.nii\.gz: .*truncated"):
        load_volume(cut)


def test_two_dimensional_image(tmp_path):
    path = tmp_path / "slice.nii.gz"
    nib.Nifti1Image(np.zeros((10, 12), np.int16), np.eye(4)).to_filename(path)
    with pytest.raises(InputError, match=r"slice\.nii\.gz: image is 2-D"):
        load_volume(path)


def test_four_dimensional_image_says_how_to_pick_a_volume(tmp_path):
    path = tmp_path / "fmri.nii.gz"
    data = np.zeros((6, 6, 6, 3), np.int16)
    data[..., 2] = 5
    nib.Nifti1Image(data, np.eye(4)).to_filename(path)
    with pytest.raises(InputError, match=r"fmri\.nii\.gz: image is 4-D .*volume=N \(0\.\.2\)"):
        load_volume(path)
    assert load_volume(path, volume=2).data.max() == 5
    with pytest.raises(InputError, match="out of range"):
        load_volume(path, volume=3)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nan_or_infinite_voxels(tmp_path, bad):
    path = tmp_path / "bad.nii.gz"
    data = np.ones((5, 5, 5), np.float32)
    data[1, 2, 3] = bad
    nib.Nifti1Image(data, np.eye(4)).to_filename(path)
    with pytest.raises(InputError, match=r"bad\.nii\.gz: 1 voxel \(0\.8%\) is NaN or infinite, "
                                         r"within i 1, j 2, k 3; .* --nan-as-background"):
        load_volume(path)
    # read as background: the lowest finite value, the file untouched
    data[0, 0, 0] = -2.0
    nib.Nifti1Image(data, np.eye(4)).to_filename(path)
    vol = load_volume(path, nan_as_background=True)
    assert vol.data[1, 2, 3] == -2.0 and np.isfinite(vol.data).all()
    assert not np.isfinite(np.asarray(nib.load(path).dataobj)[1, 2, 3])


@pytest.mark.parametrize("kind", ["singular", "non-finite"])
def test_singular_or_non_finite_affine(tmp_path, kind):
    # nibabel refuses to write such a header, so the bytes are patched as a broken writer would
    raw = bytearray(nib.Nifti1Image(np.ones((5, 5, 5), np.int16), np.eye(4)).to_bytes())
    srow_z = [0.0, 0.0, 0.0, 0.0] if kind == "singular" else [0.0, 0.0, 1.0, float("nan")]
    raw[312:328] = np.asarray(srow_z, "<f4").tobytes()  # srow_z
    raw[252:254] = np.int16(0).tobytes()  # qform_code: unknown, so the sform is used
    path = tmp_path / f"{kind}.nii.gz"
    path.write_bytes(gzip.compress(bytes(raw)))
    with pytest.raises(InputError, match=rf"{kind}\.nii\.gz: invalid voxel-to-world affine"):
        load_volume(path)


def test_empty_array(tmp_path):
    path = tmp_path / "empty.nii.gz"
    nib.Nifti1Image(np.zeros((0, 4, 4), np.int16), np.eye(4)).to_filename(path)
    with pytest.raises(InputError, match=r"empty\.nii\.gz: .*empty"):
        load_volume(path)


def test_unknown_format_and_bad_meshes(tmp_path):
    path = tmp_path / "scan.png"
    path.write_bytes(b"\x89PNG")
    with pytest.raises(InputError, match="unknown volume format"):
        load_volume(path)
    bad = tmp_path / "bad.ply"
    bad.write_text("hello")
    with pytest.raises(InputError, match=r"bad\.ply: holds no points"):
        load_surface(bad)
    with pytest.raises(MissingInputError):
        load_surface(tmp_path / "none.vtp")


def test_failed_write_leaves_no_partial_file(tmp_path):
    vol = marker_volume(AFFINES["ras_iso"])
    path = tmp_path / "out.nii.gz"
    save_volume(vol, path)
    before = path.read_bytes()
    with pytest.raises(ValueError):
        save_volume(Volume(vol.data, np.array([[1.0, 0.5, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0],
                                               [0, 0, 0, 1]])), tmp_path / "out.mha")
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.nii.gz"]


def test_loading_never_modifies_the_input(tmp_path):
    path = save_volume(marker_volume(AFFINES["oblique_anisotropic"]), tmp_path / "in.nii")
    before = path.read_bytes()
    vol = load_volume(path)
    assert not vol.data.flags.writeable
    assert not isinstance(vol.data, np.memmap)
    assert path.read_bytes() == before
