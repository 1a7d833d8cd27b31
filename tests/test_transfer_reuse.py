"""What the transfer makes once and reuses: the reference's eroded skin (one per reference skin
and parameters, whatever the target) and the nearest-domain index by which a field takes
values outside its domain; and the reference's own fat, by which that skin is eroded."""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy import ndimage

from mri_anatomy.reference import phantom_reference
from mri_anatomy.transfer import (
    TransferParams,
    _extend,
    erode_skin,
    nearest_in,
    reference_eroded_skin,
    reference_fat_thickness,
)


def test_the_reference_eroded_skin_is_made_once_per_parameters():
    reference = phantom_reference(structures=[])
    params = TransferParams().with_defaults()
    first = reference_eroded_skin(reference, params)
    assert reference_eroded_skin(reference, params) is first
    fat = reference_fat_thickness(reference, skin_mm=params.reference_skin_mm,
                                  model=params.reference_fat,
                                  max_mm=params.reference_fat_max_mm)
    fresh, _ = erode_skin(reference.skin, fat + params.reference_skin_mm,
                          normal_smoothing=params.normal_smoothing)
    assert np.array_equal(first.points_ras_mm, fresh.points_ras_mm)
    assert np.array_equal(first.faces, fresh.faces)
    other = reference_eroded_skin(reference, dataclasses.replace(
        params, reference_skin_mm=params.reference_skin_mm + 1.0))
    assert other is not first
    assert not np.allclose(other.points_ras_mm, first.points_ras_mm)


def test_values_outside_the_domain_are_those_of_its_nearest_voxel(rng):
    shape = (17, 12, 9)
    domain = ndimage.binary_opening(rng.random(shape) > 0.4)
    values = rng.normal(size=shape + (3,)).astype(np.float32)
    _, ijk = ndimage.distance_transform_edt(~domain, return_indices=True)
    want = values[tuple(ijk)]
    got = _extend(values, nearest_in(domain))
    assert np.array_equal(got, want)
    assert np.array_equal(got[domain], values[domain])
    # scalar values too, and nothing to do where the domain is everything or nothing
    assert np.array_equal(_extend(values[..., 0], nearest_in(domain)), want[..., 0])
    assert nearest_in(np.ones(shape, bool)) is None and nearest_in(np.zeros(shape, bool)) is None
    assert _extend(values, None) is values


def test_a_mesh_atlas_fat_is_its_gap_from_skin_to_muscle_up_to_the_cap():
    import trimesh

    from mri_anatomy.anatomy import Plane, ReferenceAnatomy, Structure
    from mri_anatomy.surface import Surface

    # a ball of skin, radius 100 mm, round a ball of muscle of 90 mm moved 6 mm to the right:
    # from the skin to the muscle, 4 mm on the right, 16 mm on the left, 10 mm in between
    outer = trimesh.creation.icosphere(subdivisions=4, radius=100.0)
    inner = trimesh.creation.icosphere(subdivisions=4, radius=90.0)
    skin = Surface(outer.vertices, outer.faces, {"uv": np.zeros((len(outer.vertices), 2))})
    muscle = Surface(inner.vertices + [6.0, 0.0, 0.0], inner.faces)
    atlas = ReferenceAnatomy("ball", skin, (Structure("muscle_x", "muscle", muscle),),
                             Plane([0.0, 0.0, 0.0], [1.0, 0.0, 0.0]))
    x = skin.points_ras_mm[:, 0] / 100.0
    gap = np.hypot(100.0 - 6.0 * x, 6.0 * np.sqrt(1 - x ** 2)) - 90.0   # the true gap, mm
    fat = reference_fat_thickness(atlas, skin_mm=2.0, smoothing=0, max_mm=80.0)
    np.testing.assert_allclose(fat, gap - 2.0, atol=0.3)
    capped = reference_fat_thickness(atlas, skin_mm=2.0, smoothing=0, max_mm=10.0)
    np.testing.assert_allclose(capped, np.minimum(gap - 2.0, 10.0), atol=0.3)
    assert (capped > 9.99).sum() > 0.2 * len(x) and capped.min() < 3.0
    assert not reference_fat_thickness(atlas, model="lean").any()
    # the phantom's own fat is taken as it is, whatever the model
    with_fat = Surface(outer.vertices, outer.faces, {"uv": np.zeros((len(x), 2)),
                                                     "thickness_mm": np.full(len(x), 25.0)})
    carried = ReferenceAnatomy("ball", with_fat, atlas.structures, atlas.sagittal_plane)
    assert np.all(reference_fat_thickness(carried, max_mm=10.0) == 25.0)
