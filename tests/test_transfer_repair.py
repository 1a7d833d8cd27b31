"""The foldover repair (``transfer._release_folds``) on a field that folds by construction:
the constraints it frees, the folds it leaves, and the field it ends on, against the rounds
written out and a solve from scratch."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from mri_anatomy.field import domain_jacobian
from mri_anatomy.interpolate import HarmonicParams, harmonic_fill
from mri_anatomy.transfer import Grid, TransferParams, _release_folds


def _folded_case(shape=(48, 44, 36), step=4.0):
    """A box held at rest on its faces, with two fixed sheets that cross each other (one moved
    up, one down, by more than their gap): the field between them folds. They move most in
    their middle (a Gaussian), so that freeing the voxels next to the folds leaves folds a
    round further out."""
    domain = np.zeros(shape, bool)
    domain[1:-1, 1:-1, 1:-1] = True
    fixed = domain & ~ndimage.binary_erosion(domain)
    values = np.zeros(shape + (3,))
    cx, cy, cz = (n // 2 for n in shape)
    x, y = np.meshgrid(np.arange(shape[0]) - cx, np.arange(shape[1]) - cy, indexing="ij")
    bump = 40.0 * np.exp(-(x ** 2 + y ** 2) / 32.0)
    sheet = (np.abs(x) < 9) & (np.abs(y) < 9)
    for dz, sign in ((-3, 1.0), (3, -1.0)):
        fixed[..., cz + dz] |= sheet
        values[..., cz + dz, 2] = np.where(sheet, sign * bump, 0.0)
    affine = np.diag([step, step, step, 1.0])
    params = TransferParams(grid_mm=step, harmonic=HarmonicParams(tol=0.01))
    filled = harmonic_fill(values, fixed, domain, (step,) * 3, params=params.harmonic).values
    return filled, values, fixed, domain, Grid(affine, shape), params


def _rounds_written_out(filled, values, fixed, domain, grid, params):
    """The repair's definition: free the fixed voxels within ``round`` voxels of a fold,
    solve the whole domain again, until no fold is left or the rounds are spent."""
    def folds(v):
        det = np.ones(domain.shape)
        det[domain] = domain_jacobian(v, domain, grid.affine)     # in the domain's C order
        return det <= 0

    bad = folds(filled)
    fixed = fixed.copy()
    released = used = 0
    for r in range(params.repair_rounds):
        if not bad.any():
            break
        used = r + 1
        region = ndimage.binary_dilation(bad, iterations=r + 1) & fixed
        fixed &= ~region
        released += int(region.sum())
        filled = harmonic_fill(values, fixed, domain, (params.grid_mm,) * 3,
                               params=params.harmonic, initial=filled).values
        bad = folds(filled)
    return filled, fixed, released, used, int(bad.sum())


@pytest.mark.parametrize("rounds", [1, 4])
def test_the_repair_frees_the_constraints_by_folds_and_ends_on_the_harmonic_field(rounds):
    filled, values, fixed, domain, grid, params = _folded_case()
    params = TransferParams(grid_mm=params.grid_mm, harmonic=params.harmonic,
                            repair_rounds=rounds)
    given = [a.copy() for a in (filled, values, fixed, domain)]
    out, report = _release_folds(filled, values, fixed, domain, grid, params)
    for before, now in zip(given, (filled, values, fixed, domain)):
        assert np.array_equal(before, now)                # the inputs are left as they were
    want, want_fixed, released, used, after = _rounds_written_out(filled, values, fixed,
                                                                  domain, grid, params)
    assert report["folded_voxels_before"] > 0
    det = domain_jacobian(out, domain, grid.affine)
    assert report["folded_voxels_after"] == int((det <= 0).sum())
    assert report["released_voxels"] == released > 0
    assert report["folded_voxels_after"] == after
    assert report["rounds"] == used == min(rounds, 2)
    # the field of the constraints kept, to the solver's tolerance: as the rounds written out
    # give it, and as a solve from scratch
    assert np.abs(out - want)[domain].max() < params.harmonic.tol
    tight = HarmonicParams(tol=1e-5, max_iterations=500)
    exact = harmonic_fill(values, want_fixed, domain, (params.grid_mm,) * 3, params=tight).values
    assert np.abs(out - exact)[domain].max() < params.harmonic.tol
    if rounds == 1:
        assert after > 0                                 # the folds a round further out
    else:
        assert after == 0


def test_a_field_without_folds_is_returned_as_it_is():
    filled, values, fixed, domain, grid, params = _folded_case()
    calm = harmonic_fill(0.01 * values, fixed, domain, (grid.step_mm,) * 3,
                         params=params.harmonic).values
    out, report = _release_folds(calm, 0.01 * values, fixed, domain, grid, params)
    assert out is calm
    assert report == {"folded_voxels_before": 0, "released_voxels": 0, "rounds": 0,
                      "folded_voxels_after": 0}


def test_rounds_solved_near_what_they_free_end_on_the_whole_domains_harmonic_field(
        monkeypatch):
    """On a domain much larger than the folds, the rounds solve again only near the voxels
    they free (``transfer._REPAIR_MARGIN``, here 6 voxels), then the whole domain once: the
    field returned is the harmonic fill of the constraints it kept (those fixed voxels where
    it still holds the given values), it has no fold left, and the rounds freed about what
    the rounds over the whole domain free."""
    import mri_anatomy.transfer as transfer

    filled, values, fixed, domain, grid, params = _folded_case(shape=(88, 84, 44))
    solved = []

    def counted(values, fixed, domain, *args, **kwargs):
        res = harmonic_fill(values, fixed, domain, *args, **kwargs)
        solved.append(res.unknowns)
        return res

    monkeypatch.setattr(transfer, "_REPAIR_MARGIN", 6)
    monkeypatch.setattr(transfer, "harmonic_fill", counted)
    out, report = _release_folds(filled, values, fixed, domain, grid, params)
    monkeypatch.undo()
    _, _, released, used, after = _rounds_written_out(filled, values, fixed, domain, grid,
                                                      params)
    whole = int((domain & ~fixed).sum())
    assert min(solved) < 0.1 * whole and max(solved) >= whole      # near, then the whole
    assert report["folded_voxels_before"] > 0 and after == 0
    assert report["folded_voxels_after"] == 0
    assert report["rounds"] == used
    assert abs(report["released_voxels"] - released) <= 0.1 * released
    kept = fixed & np.all(out == values, axis=-1)
    assert fixed.sum() - kept.sum() == report["released_voxels"]
    tight = HarmonicParams(tol=1e-5, max_iterations=500)
    exact = harmonic_fill(values, kept, domain, (params.grid_mm,) * 3, params=tight).values
    assert np.abs(out - exact)[domain].max() < params.harmonic.tol


def test_many_folds_are_repaired_over_the_whole_domain_each_round(monkeypatch):
    """Where what a round frees, and the margin about it, are no small part of the domain,
    every round solves the whole domain: the rounds written out, to the solver's tolerance."""
    import mri_anatomy.transfer as transfer

    filled, values, fixed, domain, grid, params = _folded_case()
    monkeypatch.setattr(transfer, "_REPAIR_LOCAL_SHARE", 0.0)
    out, report = _release_folds(filled, values, fixed, domain, grid, params)
    want, _, released, used, after = _rounds_written_out(filled, values, fixed, domain, grid,
                                                         params)
    assert (report["released_voxels"], report["rounds"], report["folded_voxels_after"]) == \
        (released, used, after)
    assert np.abs(out - want)[domain].max() < params.harmonic.tol
