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
                                                "bone_model", "reference_fat",
                                                "reference_fat_max_mm", "margin_mm",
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
    from mri_anatomy.fatmap import FatMap
    from mri_anatomy.io import load_fatmap, save_fatmap

    fm = FatMap(np.ones((8, 8), np.float32), np.ones((8, 8), np.float32), reference="x",
                uv_convention="v-down, u-right, origin top-left")
    save_fatmap(fm, tmp_path / "other.npz")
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


# --- skin meshes given as targets (transfer, fat-edit) -----------------------------------------
def _sphere(radius=50.0, centre=(0.0, 0.0, 0.0), subdivisions=3):
    import trimesh

    from mri_anatomy.surface import Surface

    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return Surface(np.asarray(m.vertices) + centre, np.asarray(m.faces, np.int64))


def _join(*surfaces):
    from mri_anatomy.surface import Surface

    points, faces, n = [], [], 0
    for s in surfaces:
        points.append(s.points_ras_mm)
        faces.append(s.faces + n)
        n += s.n_points
    return Surface(np.vstack(points), np.vstack(faces))


def test_skin_surface_repairs_what_it_can_and_names_the_rest():
    from mri_anatomy.mesh_ops import skin_surface
    from mri_anatomy.surface import Surface

    sphere = _sphere()
    same, notes = skin_surface(sphere, "skin.ply")
    assert notes == [] and same.n_faces == sphere.n_faces
    # inward normals: the winding is reversed, the volume comes out positive
    inverted = Surface(sphere.points_ras_mm, sphere.faces[:, ::-1])
    fixed, notes = skin_surface(inverted, "skin.ply")
    assert fixed.volume_mm3() == pytest.approx(sphere.volume_mm3()) and "inward" in notes[0]
    # a triangle soup (every triangle with its own vertices) is welded
    soup = Surface(sphere.points_ras_mm[sphere.faces].reshape(-1, 3),
                   np.arange(3 * sphere.n_faces).reshape(-1, 3))
    welded, notes = skin_surface(soup, "skin.ply")
    assert welded.n_points == sphere.n_points and "merged" in notes[0]
    # a small stray piece is dropped; a second body is refused
    kept, notes = skin_surface(_join(sphere, _sphere(5.0, (200, 0, 0))), "skin.ply")
    assert kept.n_faces == sphere.n_faces and "dropped 1 small" in notes[0]
    # a skin cut open by a field of view is kept, open, and its orientation still read
    cut = Surface(sphere.points_ras_mm, sphere.faces[sphere.face_normals()[:, 2] < 0.9, ::-1])
    opened, notes = skin_surface(cut, "skin.ply")
    assert any("open along" in n for n in notes) and any("inward" in n for n in notes)
    assert (np.einsum("ij,ij->i", opened.face_normals(),
                      opened.points_ras_mm[opened.faces].mean(axis=1)) > 0).all()
    refusals = {
        "disconnected pieces": _join(sphere, _sphere(45.0, (200, 0, 0))),
        "not manifold": Surface(np.vstack([sphere.points_ras_mm, [[0, 0, 90.0]]]),
                                np.vstack([sphere.faces,
                                           [[*sphere.faces[0, :2], sphere.n_points]]])),
        "not wound consistently": Surface(sphere.points_ras_mm, np.vstack(
            [sphere.faces[:1, ::-1], sphere.faces[1:]])),
        "encloses nothing": Surface(sphere.points_ras_mm, sphere.faces[:3]),
    }
    for problem, mesh in refusals.items():
        with pytest.raises(InputError, match=f"skin.ply: .*{problem}"):
            skin_surface(mesh, "skin.ply")


@SETTINGS
@given(drop=st.lists(st.integers(0, 79), max_size=3), flip=st.lists(st.integers(0, 79),
                                                                     max_size=3),
       invert=st.booleans(), extra=st.sampled_from([None, 4.0, 30.0]),
       jitter=st.floats(0.0, 1e-3))
def test_any_damaged_skin_is_repaired_or_refused(drop, flip, invert, extra, jitter):
    """Whatever is done to a closed sphere, the answer is a consistently wound, outward,
    manifold surface or an InputError naming the file."""
    from mri_anatomy.mesh_ops import skin_surface
    from mri_anatomy.surface import Surface

    sphere = _sphere(subdivisions=1)  # 80 triangles
    faces = sphere.faces.copy()
    faces[flip] = faces[flip, ::-1]
    faces = np.delete(faces, drop, axis=0)
    if invert:
        faces = faces[:, ::-1]
    mesh = Surface(sphere.points_ras_mm + jitter, faces)
    if extra is not None:
        mesh = _join(mesh, _sphere(extra, (300, 0, 0), subdivisions=1))
    try:
        out, _ = skin_surface(mesh, "damaged.stl")
    except InputError as err:
        assert str(err).startswith("damaged.stl: ")
        return
    directed = np.concatenate([out.faces[:, [0, 1]], out.faces[:, [1, 2]], out.faces[:, [2, 0]]])
    assert len({tuple(e) for e in directed}) == len(directed)  # consistently wound
    _, counts = np.unique(np.sort(directed, axis=1), axis=0, return_counts=True)
    assert counts.max() <= 2
    centre = out.points_ras_mm.mean(axis=0)
    outward = np.einsum("ij,ij->i", out.face_normals(),
                        out.points_ras_mm[out.faces].mean(axis=1) - centre)
    assert (outward > 0).mean() > 0.9
