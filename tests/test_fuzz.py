"""Hostile input, property-based: whatever the bytes of a NIfTI header or a mesh file, whatever
the keys and values of a config, the loaders answer with a Volume or a clear InputError /
ValueError naming the problem, never another exception, a hang or a crash."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mri_anatomy.errors import InputError
from mri_anatomy.io import load_surface, load_volume, save_volume
from mri_anatomy.volume import Volume

SETTINGS = settings(max_examples=60, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture])


@pytest.fixture(scope="module")
def nifti_bytes(tmp_path_factory):
    path = tmp_path_factory.mktemp("nii") / "small.nii"
    affine = np.diag([2.0, 2.0, 3.0, 1.0])
    save_volume(Volume(np.arange(6 * 5 * 4, dtype=np.float32).reshape(6, 5, 4), affine), path)
    return path.read_bytes()


@SETTINGS
@given(edits=st.lists(st.tuples(st.integers(0, 351), st.integers(0, 255)), min_size=1,
                      max_size=12))
def test_a_mutated_nifti_header_loads_or_is_refused(nifti_bytes, tmp_path, edits):
    data = bytearray(nifti_bytes)
    for offset, value in edits:
        data[offset] = value
    path = tmp_path / "mutated.nii"
    path.write_bytes(bytes(data))
    try:
        vol = load_volume(path)
    except InputError as err:
        assert "mutated.nii" in str(err)
        return
    assert vol.data.ndim == 3 and np.isfinite(vol.affine).all()
    assert abs(np.linalg.det(vol.affine[:3, :3])) > 0


@SETTINGS
@given(blob=st.binary(min_size=0, max_size=600),
       suffix=st.sampled_from([".nii", ".nii.gz", ".nrrd", ".mha", ".vtp", ".ply", ".obj",
                               ".stl", ".vtk"]))
def test_random_bytes_are_refused_by_name(tmp_path, blob, suffix):
    path = tmp_path / f"random{suffix}"
    path.write_bytes(blob)
    loader = load_surface if suffix in (".vtp", ".ply", ".obj", ".stl", ".vtk") else load_volume
    try:
        loader(path)
    except InputError as err:
        assert "random" in str(err)


@SETTINGS
@given(points=st.lists(st.tuples(*[st.one_of(st.floats(-1e3, 1e3), st.just(float("nan")))] * 3),
                       min_size=0, max_size=8),
       faces=st.lists(st.tuples(st.integers(-2, 9), st.integers(-2, 9), st.integers(-2, 9)),
                      min_size=0, max_size=8))
def test_obj_meshes_with_nan_or_bad_faces_are_refused(tmp_path, points, faces):
    lines = [f"v {x} {y} {z}" for x, y, z in points]
    lines += [f"f {a} {b} {c}" for a, b, c in faces]
    path = tmp_path / "mesh.obj"
    path.write_text("\n".join(lines) + "\n")
    try:
        mesh = load_surface(path)
    except InputError as err:
        assert "mesh.obj" in str(err)
        return
    assert np.isfinite(mesh.points_ras_mm).all() and mesh.n_faces > 0


VALUES = st.one_of(st.none(), st.booleans(), st.integers(-5, 1000), st.floats(allow_nan=True),
                   st.text(max_size=5), st.lists(st.integers(), max_size=3))


@SETTINGS
@given(section=st.dictionaries(st.sampled_from(["grid_mm", "skin_mm", "repair_rounds",
                                                "bone_model", "reference_fat", "margin_mm",
                                                "colour", "register_bones"]), VALUES,
                               max_size=4))
def test_config_sections_are_checked(section):
    from mri_anatomy.config import section_to
    from mri_anatomy.transfer import TransferParams

    try:
        section_to(TransferParams, section, source="fuzz.yaml", section="transfer")
    except InputError as err:
        assert "fuzz.yaml" in str(err)


def test_a_fatmap_of_another_uv_convention_is_refused(tmp_path):
    from mri_anatomy.fatmap import FatMap, load_fatmap

    fm = FatMap(np.ones((8, 8), np.float32), np.ones((8, 8), np.float32), reference="x",
                uv_convention="v-down, u-right, origin top-left")
    fm.save(tmp_path / "other.npz")
    with pytest.raises(InputError, match="convention"):
        load_fatmap(tmp_path / "other.npz")


def test_a_volume_larger_than_memory_is_refused_up_front(nifti_bytes, tmp_path):
    import struct

    data = bytearray(nifti_bytes)
    data[40:48] = struct.pack("<4h", 3, 30000, 30000, 30000)   # dim[0..3]: 2.7e13 voxels
    path = tmp_path / "huge.nii"
    path.write_bytes(bytes(data))
    with pytest.raises(InputError, match="memory"):
        load_volume(path)
