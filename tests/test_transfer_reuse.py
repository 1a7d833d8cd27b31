"""What the transfer makes once and reuses: the reference's eroded skin (one per reference skin
and parameters, whatever the target) and the nearest-domain index by which a field takes
values outside its domain."""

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
                                  model=params.reference_fat)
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
