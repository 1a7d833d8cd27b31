"""Metrics on shapes with analytic answers."""

from __future__ import annotations

import numpy as np
import pytest

from mri_anatomy.metrics import compare_masks, dice, surface_distances, voxel_spacing


def ball(shape, centre_mm, radius_mm, spacing):
    grids = np.meshgrid(*[np.arange(n) * s for n, s in zip(shape, spacing)], indexing="ij")
    return sum((g - c) ** 2 for g, c in zip(grids, centre_mm)) <= radius_mm ** 2


def test_two_cubes_offset_along_a_coarse_axis():
    spacing = (1.0, 1.0, 2.0)
    a = np.zeros((40, 40, 40), bool)
    a[10:30, 10:30, 10:30] = True
    b = np.roll(a, 3, axis=2)                   # 3 voxels = 6 mm along z
    m = compare_masks(a, b, spacing)
    assert m["dice"] == pytest.approx(1 - 3 / 20)
    assert m["hausdorff_mm"] == pytest.approx(6.0)
    assert m["volume_difference_ml"] == 0.0
    assert m["volume_ml"] == pytest.approx(20 * 20 * 20 * 2 / 1000)
    same = compare_masks(a, a, spacing)
    assert same["dice"] == 1.0 and same["assd_mm"] == 0.0 and same["hd95_mm"] == 0.0


def test_two_offset_spheres_and_two_concentric_ones():
    spacing = (0.5, 0.5, 0.5)
    r, d = 10.0, 6.0
    a = ball((80, 60, 60), (15, 15, 15), r, spacing)
    b = ball((80, 60, 60), (15 + d, 15, 15), r, spacing)
    lens = np.pi * (4 * r + d) * (2 * r - d) ** 2 / 12   # volume of the intersection
    assert dice(a, b) == pytest.approx(lens / (4 / 3 * np.pi * r ** 3), rel=0.02)
    inner = ball((80, 60, 60), (15, 15, 15), 8.0, spacing)
    m = compare_masks(inner, a, spacing)
    assert m["assd_mm"] == pytest.approx(2.0, abs=0.3)   # the radii differ by 2 mm
    assert m["hd95_mm"] == pytest.approx(2.0, abs=0.5)
    assert m["volume_difference_rel"] == pytest.approx((8 / 10) ** 3 - 1, abs=0.02)
    dab, dba = surface_distances(inner, a, spacing)
    assert np.median(dab) == pytest.approx(2.0, abs=0.3)


def test_empty_masks_and_bad_grids():
    a = np.zeros((10, 10, 10), bool)
    b = a.copy()
    b[3:6, 3:6, 3:6] = True
    assert dice(a, a) == 1.0 and dice(a, b) == 0.0
    assert np.isnan(compare_masks(a, b, (1, 1, 1))["assd_mm"])
    with pytest.raises(ValueError, match="shapes"):
        dice(a, np.zeros((10, 10, 9), bool))
    rotated = np.eye(4)
    rotated[:3, :3] = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]]) * [2.0, 1.0, 3.0]
    assert voxel_spacing(rotated) == (2.0, 1.0, 3.0)  # column norms
    sheared = np.eye(4)
    sheared[0, 1] = 0.5
    with pytest.raises(ValueError, match="orthogonal"):
        voxel_spacing(sheared)
