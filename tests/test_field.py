"""Displacement fields: warping and Jacobians in world coordinates on any grid."""

from __future__ import annotations

import numpy as np

from mri_anatomy.affines import apply_affine
from mri_anatomy.field import DisplacementField
from mri_anatomy.volume import Volume

from .conftest import oblique_affine


def _oblique_affine():
    return oblique_affine((0.9, 1.1, 3.0), (np.degrees(np.arctan2(0.6, 0.8)), 0.0, np.degrees(0.4)),
                          (-40.0, 12.0, 7.0))


def test_an_affine_field_warps_exactly_and_has_its_determinant(rng):
    affine = _oblique_affine()
    shape = (30, 28, 16)
    world = apply_affine(affine, np.indices(shape).reshape(3, -1).T)
    m = np.array([[1.1, 0.05, 0.0], [0.0, 0.95, 0.1], [0.02, 0.0, 1.2]])
    t = np.array([3.0, -2.0, 5.0])
    disp = (world @ (m - np.eye(3)).T + t).reshape(shape + (3,))
    field = DisplacementField(Volume(disp, affine), np.ones(shape, bool))
    inside = apply_affine(affine, rng.uniform([2, 2, 2], np.array(shape) - 3, size=(200, 3)))
    np.testing.assert_allclose(field.warp(inside), inside @ m.T + t, atol=1e-9)
    np.testing.assert_allclose(field.jacobian_determinant(), np.linalg.det(m), atol=1e-9)
    assert field.foldovers()["nonpositive_share"] == 0.0


def test_a_folded_field_is_reported():
    shape = (20, 20, 20)
    affine = np.diag([2.0, 2.0, 2.0, 1.0])
    x = np.indices(shape)[0] * 2.0
    disp = np.zeros(shape + (3,))
    disp[..., 0] = -2.5 * np.where((x > 15) & (x < 25), x - 15, 0.0)  # du/dx = -2.5: folded
    field = DisplacementField(Volume(disp, affine), np.ones(shape, bool))
    report = field.foldovers()
    assert report["jacobian_min"] < 0 and 0 < report["nonpositive_share"] < 0.5


def test_a_field_followed_by_another_is_their_composition():
    """u(x) = (2, 0, 0) mm then d(y) = 0.1 y (a 10 % growth): u(x) + d(x + u(x)) at every voxel,
    its warp the two warps in turn, its Jacobian the product of theirs (1 x 1.1^3)."""
    affine = np.diag([2.0, 3.0, 4.0, 1.0])
    affine[:3, 3] = [-10.0, 5.0, 20.0]
    shape = (8, 7, 6)
    u = np.zeros(shape + (3,), np.float32)
    u[..., 0] = 2.0
    first = DisplacementField(Volume(u, affine), np.ones(shape, bool))
    composed = first.then(lambda p: 0.1 * p)
    x = Volume(np.zeros(shape), affine).voxel_centers_ras()
    assert np.allclose(composed.displacement.data, u + 0.1 * (x + u), atol=1e-5)
    points = np.array([[-5.0, 10.0, 25.0], [0.3, 14.2, 31.0]])
    assert np.allclose(composed.warp(points), 1.1 * first.warp(points), atol=1e-5)
    assert np.allclose(composed.jacobian_determinant(), 1.1 ** 3, atol=1e-4)
    assert np.array_equal(composed.domain, first.domain)
    assert np.array_equal(composed.affine, first.affine)


def _jacobian_voxel_by_voxel(disp, domain, affine):
    """The definition, one voxel at a time: central differences where both neighbours along
    an axis are in the domain, one-sided where one is, none where neither is; derivatives in
    world mm; ``np.linalg.det``."""
    to_ijk = np.linalg.inv(affine[:3, :3])
    out = []
    for v in np.argwhere(domain):
        grad = np.zeros((3, 3))
        for a in range(3):
            step = np.eye(3, dtype=int)[a]
            f, b = v + step, v - step
            has_f = bool(np.all(f < domain.shape) and domain[tuple(f)])
            has_b = bool(np.all(b >= 0) and domain[tuple(b)])
            if has_f and has_b:
                grad[:, a] = 0.5 * (disp[tuple(f)] - disp[tuple(b)])
            elif has_f:
                grad[:, a] = disp[tuple(f)] - disp[tuple(v)]
            elif has_b:
                grad[:, a] = disp[tuple(v)] - disp[tuple(b)]
        out.append(np.linalg.det(np.eye(3) + grad @ to_ijk))
    return np.array(out)


def test_the_domain_jacobian_is_its_definition_on_a_ragged_domain(rng):
    """:func:`domain_jacobian` on an oblique anisotropic grid, a domain with holes, one-voxel
    strands and voxels on the grid's faces, and a rough field with folds: equal to the
    voxel-by-voxel definition, in ``np.flatnonzero`` order."""
    from mri_anatomy.field import domain_jacobian

    shape = (13, 11, 9)
    affine = _oblique_affine()
    domain = rng.random(shape) > 0.35
    domain[0, :, 4] = domain[:, 0, 0] = True
    disp = rng.normal(scale=1.5, size=shape + (3,)).astype(np.float32)
    got = domain_jacobian(disp, domain, affine)
    want = _jacobian_voxel_by_voxel(disp.astype(np.float64), domain, affine)
    assert got.shape == (domain.sum(),)
    assert (want <= 0).any() and (want > 0).any()
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10)
    # a domain inside the grid: the same values whatever lies outside it
    inner = np.zeros(shape, bool)
    inner[3:9, 2:8, 2:6] = domain[3:9, 2:8, 2:6]
    noisy = disp.copy()
    noisy[~inner] = 1e3
    np.testing.assert_allclose(domain_jacobian(noisy, inner, affine),
                               _jacobian_voxel_by_voxel(disp.astype(np.float64), inner, affine),
                               rtol=1e-10, atol=1e-10)


def test_a_float32_field_is_read_as_its_float64_conversion_to_the_bit(rng):
    """:func:`trilinear` reads a float32 field as it is, without converting the whole field at
    every call; the values are those of the float64 field, on the grid, off it (the nearest
    edge value) and at its nodes, as :meth:`DisplacementField.at` gave them before."""
    from scipy import ndimage

    from mri_anatomy.field import trilinear

    shape = (17, 11, 9)
    disp = (rng.normal(size=shape + (3,)) * 20.0).astype(np.float32)
    ijk = np.vstack([rng.uniform(-3.0, np.array(shape) + 2.0, size=(500, 3)),
                     np.indices(shape).reshape(3, -1).T[::7].astype(float)])
    wide = disp.astype(np.float64)
    expected = np.stack([ndimage.map_coordinates(wide[..., c], ijk.T, order=1, mode="nearest")
                         for c in range(3)], axis=1)
    for data in (disp, wide, np.asfortranarray(disp)):
        got = trilinear(data, ijk)
        assert got.dtype == np.float64
        np.testing.assert_array_equal(got, expected)
    field = DisplacementField(Volume(disp, _oblique_affine()), np.ones(shape, bool))
    world = apply_affine(field.affine, ijk)
    back = (world - field.affine[:3, 3]) @ np.linalg.inv(field.affine[:3, :3]).T
    np.testing.assert_array_equal(field.at(world), trilinear(disp, back))
    # an integer field is interpolated in float64, as a float one
    ints = np.round(wide).astype(np.int32)
    np.testing.assert_array_equal(trilinear(ints, ijk), trilinear(ints.astype(np.float64), ijk))
