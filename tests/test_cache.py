"""The disk cache of what the package computes from its own code alone (the built-in
reference's skin and meshes, a reference's drawing for the placement): read back exactly,
written whole or not at all, skipped when off or unwritable, keyed by what it was made from."""

from __future__ import annotations

import os

import numpy as np
import pytest

from mri_anatomy import _cache
from mri_anatomy.anatomy import ReferenceAnatomy, Structure


@pytest.fixture
def cache(tmp_path, monkeypatch):
    folder = tmp_path / "cache"
    monkeypatch.setenv(_cache.CACHE_ENV, str(folder))
    return folder


def test_arrays_read_back_exactly_and_a_broken_entry_reads_as_none(cache):
    arrays = {"points": np.random.default_rng(0).normal(size=(50, 3)),
              "faces": np.arange(30, dtype=np.int64).reshape(10, 3),
              "chart": np.arange(50, dtype=np.int32)}
    assert _cache.load_arrays("test", "one") is None
    assert _cache.store_arrays("test", "one", arrays)
    back = _cache.load_arrays("test", "one")
    assert set(back) == set(arrays)
    for k, v in arrays.items():
        assert back[k].dtype == v.dtype and np.array_equal(back[k], v)
    files = list((cache / "test").iterdir())
    assert len(files) == 1 and files[0].suffix == ".npz"       # no temporary file left
    assert _cache.load_arrays("test", "two") is None           # another key, another entry
    files[0].write_bytes(files[0].read_bytes()[:100])           # cut short
    assert _cache.load_arrays("test", "one") is None


def test_off_or_unwritable_the_cache_is_skipped(cache, monkeypatch, tmp_path):
    monkeypatch.setenv(_cache.CACHE_ENV, "off")
    assert _cache.cache_dir() is None
    assert not _cache.store_arrays("test", "one", {"a": np.zeros(3)})
    assert _cache.load_arrays("test", "one") is None
    blocked = tmp_path / "a file"
    blocked.write_text("not a folder")
    monkeypatch.setenv(_cache.CACHE_ENV, str(blocked))
    assert not _cache.store_arrays("test", "one", {"a": np.zeros(3)})
    assert blocked.read_text() == "not a folder"
    monkeypatch.delenv(_cache.CACHE_ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert _cache.cache_dir() == tmp_path / "xdg" / "mri_anatomy"


def test_the_phantoms_meshes_read_back_from_disk_are_the_built_ones(cache, monkeypatch):
    from mri_anatomy.phantom import PhantomBody
    from mri_anatomy.reference import _phantom

    names = ["vertebrae_L3", "kidney_left"]
    body = PhantomBody.shared(None)
    monkeypatch.setattr(_phantom, "_MESHES", type(_phantom._MESHES)())
    built = _phantom._structure_meshes(None, body, names, 5.0)
    assert len(list((cache / "phantom_reference").iterdir())) == len(names)

    def no_build(*args, **kwargs):
        raise AssertionError("built again")

    monkeypatch.setattr(_phantom, "_MESHES", type(_phantom._MESHES)())
    monkeypatch.setattr(_phantom, "all_meshes", no_build)
    again = _phantom._structure_meshes(None, body, names, 5.0)
    for n in names:
        assert np.array_equal(again[n].points_ras_mm, built[n].points_ras_mm)
        assert np.array_equal(again[n].faces, built[n].faces)
    with pytest.raises(AssertionError, match="built again"):        # another step: not there
        _phantom._structure_meshes(None, body, names[:1], 6.0)


def _box_reference(shift=0.0) -> ReferenceAnatomy:
    import trimesh

    from mri_anatomy.anatomy import Plane
    from mri_anatomy.surface import Surface

    outer = trimesh.creation.box(extents=(200.0, 120.0, 300.0))
    inner = trimesh.creation.icosphere(subdivisions=2, radius=30.0)
    skin = Surface(outer.vertices, outer.faces,
                   {"uv": np.zeros((len(outer.vertices), 2))})
    organ = Surface(inner.vertices + [shift, 0.0, 0.0], inner.faces)
    return ReferenceAnatomy("box", skin, (Structure("liver", "organ", organ),),
                            Plane([0.0, 0.0, 0.0], [1.0, 0.0, 0.0]))


def test_a_references_drawing_is_kept_by_its_geometry(cache, monkeypatch):
    from mri_anatomy import placement

    ref = _box_reference()
    assert ref.digest == _box_reference().digest
    assert ref.digest != _box_reference(shift=1.0).digest           # a structure moved
    drawn = placement._Drawing(ref, 10.0).classes
    assert (drawn == placement.CLASS_ID["liver"]).any()

    def no_drawing(*args, **kwargs):
        raise AssertionError("drawn again")

    monkeypatch.setattr(placement, "reference_classes", no_drawing)
    assert np.array_equal(placement._Drawing(_box_reference(), 10.0).classes, drawn)
    with pytest.raises(AssertionError, match="drawn again"):
        placement._Drawing(_box_reference(shift=1.0), 10.0)
    assert not any(p.name.startswith(".tmp") for p in cache.rglob("*")), os.listdir(cache)


def test_a_reference_meshs_outer_vertices_are_kept_by_its_geometry(cache, monkeypatch):
    """A mesh of two parts that share a wall (as BodyParts3D's liver is its segments): its
    outer vertices (not the wall's) computed once, then read back for the same geometry,
    computed again for a moved one and never stored for a subject's own mesh."""
    from mri_anatomy import constraints
    from mri_anatomy.surface import Surface

    def two_boxes(shift=0.0):
        import trimesh

        parts = [trimesh.creation.box((20.0, 20.0, 20.0)).subdivide().subdivide().subdivide()
                 for _ in range(2)]
        parts[1].apply_translation((20.0, 0.0, 0.0))
        both = trimesh.util.concatenate(parts)
        return Surface(np.asarray(both.vertices) + shift, np.asarray(both.faces))

    mesh = two_boxes()
    outer = constraints._outer(mesh, stored=True)
    x = mesh.points_ras_mm
    wall = np.isclose(x[:, 0], 10.0) & (np.abs(x[:, 1:]) < 6.0).all(1)    # 4 mm deep or more
    faces = (np.abs(x - [10.0, 0.0, 0.0]) >= [19.9, 9.9, 9.9]).any(1)      # the outside's
    assert wall.sum() > 10 and outer[faces].all() and not outer[wall].any()

    def no_voxels(*args, **kwargs):
        raise AssertionError("voxelised again")

    monkeypatch.setattr(constraints, "voxelize_at", no_voxels)
    assert np.array_equal(constraints._outer(two_boxes(), stored=True), outer)
    with pytest.raises(AssertionError, match="voxelised again"):
        constraints._outer(two_boxes(shift=1.0), stored=True)
    with pytest.raises(AssertionError, match="voxelised again"):
        constraints._outer(mesh)                                   # not stored: computed
