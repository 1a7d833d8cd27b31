"""Harmonic interpolation against solutions known exactly."""

from __future__ import annotations

import numpy as np
import pytest

from mri_anatomy.interpolate import HarmonicParams, harmonic_fill, laplacian


def _box(shape):
    fixed = np.zeros(shape, bool)
    fixed[[0, -1]] = True
    fixed[:, [0, -1]] = True
    fixed[:, :, [0, -1]] = True
    return fixed


@pytest.mark.parametrize("spacing", [(1.0, 1.0, 1.0), (0.9, 0.9, 4.4), (2.0, 1.0, 1.5)])
def test_linear_fields_are_reproduced_on_anisotropic_grids(spacing):
    """Linear functions are discrete-harmonic: fixed on a box's faces, the fill is exact."""
    shape = (40, 36, 20)
    xyz = np.indices(shape).transpose(1, 2, 3, 0) * np.asarray(spacing)
    field = np.stack([0.3 * xyz[..., 0] + 0.1 * xyz[..., 2], 5 - 0.2 * xyz[..., 1],
                      0.05 * xyz[..., 2]], -1)
    fixed = _box(shape)
    given = np.where(fixed[..., None], field, 0.0)
    res = harmonic_fill(given, fixed, np.ones(shape, bool), spacing,
                        params=HarmonicParams(tol=1e-4))
    assert np.abs(res.values - field).max() < 1e-3
    assert res.levels >= 2 and res.error_estimate < 1e-4
    np.testing.assert_array_equal(res.values[fixed], field[fixed])  # fixed values kept


def test_matches_a_direct_solve_on_a_masked_domain(rng):
    """An irregular domain with a hole: the multigrid solution equals a sparse direct solve of
    the same equations, and no flux leaves through voxels outside the domain."""
    from scipy.sparse.linalg import spsolve

    shape = (30, 34, 26)
    ijk = np.indices(shape).transpose(1, 2, 3, 0)
    r = np.linalg.norm((ijk - np.array(shape) / 2) / np.array([13, 15, 11]), axis=-1)
    domain = (r < 1.0) & ~((r < 0.35) & (ijk[..., 2] > 13))
    fixed = domain & (r > 0.88)
    values = rng.normal(size=shape + (2,)) * 10
    spacing = (1.2, 1.0, 2.0)
    res = harmonic_fill(values, fixed, domain, spacing, params=HarmonicParams(tol=1e-6))
    unknown = domain & ~fixed
    a, idx, boundary = laplacian(unknown, domain, spacing)
    flat = values.reshape(-1, 2)
    b = np.zeros((len(idx), 2))
    for rows, nb, w in boundary:
        np.add.at(b, rows, w * flat[nb])
    direct = np.column_stack([spsolve(a.tocsc(), b[:, c]) for c in range(2)])
    np.testing.assert_allclose(res.values.reshape(-1, 2)[idx], direct, atol=1e-5)
    # maximum principle, and the outside is untouched
    assert res.values[unknown].max() <= values[fixed].max() + 1e-9
    np.testing.assert_array_equal(res.values[~domain], values[~domain])


@pytest.mark.parametrize("shape", [(9, 8, 7), (4, 1, 3), (1, 6, 5), (1, 1, 7)])
def test_the_laplacian_is_its_stencil_in_canonical_form(rng, shape):
    """Entry by entry, the matrix is the 7-point stencil over the unknowns (1/h^2 per axis,
    no coupling through voxels that are not present), with sorted, unique columns in every
    row, on grids one voxel thick along any axis too."""
    present = rng.random(shape) < 0.85
    unknown = present & (rng.random(shape) < 0.7)
    spacing = (0.7, 1.3, 5.0)
    a, idx, boundary = laplacian(unknown, present, spacing)
    assert a.has_canonical_format
    number = {int(v): i for i, v in enumerate(idx)}
    want = np.zeros(a.shape)
    rhs = {}
    for i, v in enumerate(idx):
        ijk = np.unravel_index(v, shape)
        for axis in range(3):
            for step in (-1, 1):
                nb = list(ijk)
                nb[axis] += step
                if not 0 <= nb[axis] < shape[axis] or not present[tuple(nb)]:
                    continue
                w = 1.0 / spacing[axis] ** 2
                want[i, i] += w
                flat = int(np.ravel_multi_index(nb, shape))
                if flat in number:
                    want[i, number[flat]] -= w
                else:
                    rhs[i, flat] = w
    np.testing.assert_array_equal(a.toarray(), want)
    got = {(int(r), int(f)): w for rows, nbs, w in boundary for r, f in zip(rows, nbs)}
    assert got == rhs


def test_bad_input():
    shape = (8, 8, 8)
    with pytest.raises(ValueError, match="fixed"):
        harmonic_fill(np.zeros(shape), np.zeros(shape, bool), np.ones(shape, bool), (1, 1, 1))
    with pytest.raises(ValueError, match="spacing"):
        harmonic_fill(np.zeros(shape), _box(shape), np.ones(shape, bool), (1, 0, 1))
    with pytest.raises(ValueError, match="grid"):
        harmonic_fill(np.zeros((8, 8, 9)), _box(shape), np.ones(shape, bool), (1, 1, 1))


def test_a_piece_of_the_domain_no_fixed_voxel_reaches_is_left_as_given():
    """Such a piece has no harmonic value (its system is singular): it keeps the values it
    was given and is counted, and the rest is solved as without it."""
    from mri_anatomy.interpolate import harmonic_fill

    shape = (12, 10, 8)
    fixed = np.zeros(shape, bool)
    fixed[0] = True
    values = np.zeros(shape)
    values[0] = 5.0
    domain = np.zeros(shape, bool)
    domain[:6] = True
    alone = np.zeros(shape, bool)
    alone[9:11, 4:6, 3:5] = True   # 8 voxels, two voxels away from the rest
    alone[11, 0, 0] = True         # and an isolated one
    values[alone] = -7.0
    with_piece = harmonic_fill(values, fixed, domain | alone, (1.0, 1.0, 1.0))
    without = harmonic_fill(values, fixed, domain, (1.0, 1.0, 1.0))
    assert with_piece.unreached == 9 and without.unreached == 0
    assert np.all(with_piece.values[alone] == -7.0)
    np.testing.assert_allclose(with_piece.values[domain], without.values[domain], atol=1e-6)
    np.testing.assert_allclose(with_piece.values[domain], 5.0, atol=0.01)


@pytest.mark.parametrize("start", [None, "solution"])
def test_a_system_solved_at_the_start_returns_at_once(start):
    """Boundary values all 0 (a fat map with no fat: CHAOS read as T1 did this), or a start
    that is already the solution: the residual is 0 from the first step; the fill returns the
    solution instead of dividing by it (a ZeroDivisionError before)."""
    shape = (10, 9, 8)
    fixed = _box(shape)
    values = np.zeros(shape)
    initial = np.zeros(shape) if start else None
    out = harmonic_fill(values, fixed, np.ones(shape, bool), (1.0, 1.0, 2.0), initial=initial)
    assert np.all(out.values == 0.0) and out.iterations <= 1
