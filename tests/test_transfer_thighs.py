"""Transfer into a phantom scanned from the knees to the hips (3 mm voxels; another fat
pattern, moved in the scanner): the femurs and hips land on the true ones, and the per-bone
fit keeps each femur's shaft straighter than the harmonic field alone does."""

from __future__ import annotations

import numpy as np
import pytest

from .test_transfer import mean_surface_distance, phantom_case

#: whole transfers of phantoms: slow (deselect with -m 'not slow')
pytestmark = pytest.mark.slow

VOXEL = 3.0
BONES = ["femur_left", "femur_right", "hip_left", "hip_right"]
LANDMARKS = ("hip_right", "hip_left", "knee_right", "knee_left", "L5")


def shaft_bending(mesh, lo: float = 0.2, hi: float = 0.8, slabs: int = 12) -> float:
    """RMS distance (mm) of the centre line of a long bone's shaft from a straight line: the
    centroids of slabs across its principal axis, over the middle of its length (without
    the head, the neck and the condyles)."""
    p = mesh.points_ras_mm
    c = p - p.mean(0)
    axis = np.linalg.eigh(c.T @ c)[1][:, -1]
    t = c @ axis
    edges = np.linspace(*np.quantile(t, [lo, hi]), slabs + 1)
    centres = np.array([p[(t >= a) & (t < b)].mean(0) for a, b in zip(edges[:-1], edges[1:])])
    centres -= centres.mean(0)
    line = np.linalg.svd(centres)[2][0]
    off = centres - np.outer(centres @ line, line)
    return float(np.sqrt(np.mean(np.sum(off ** 2, axis=1))))


def test_shaft_bending_of_a_straight_cylinder_is_zero_and_of_a_bent_one_is_not():
    import trimesh

    from mri_anatomy.surface import Surface

    rod = trimesh.creation.cylinder(radius=10.0, height=400.0, sections=24)
    rod = trimesh.Trimesh(*trimesh.remesh.subdivide_to_size(rod.vertices, rod.faces, 10.0))
    straight = Surface(rod.vertices, rod.faces)
    assert shaft_bending(straight) < 0.2   # vertices spread unevenly over the slabs
    bent = rod.vertices.copy()
    bent[:, 0] += 3e-4 * bent[:, 2] ** 2   # a bow of 12 mm at the ends, 4 mm over the shaft
    assert shaft_bending(Surface(bent, rod.faces)) > 1.0


@pytest.fixture(scope="module")
def thighs():
    reference, _, _, result, plain, truth = phantom_case(
        BONES, shape=(150, 100, 180), voxel=VOXEL, region="thighs", landmarks=LANDMARKS,
        shift_mm=(6.0, -4.0, 10.0))
    return reference, result, plain, truth


def test_femurs_and_hips_land_on_the_true_ones(thighs):
    _, result, _, truth = thighs
    assert result.diagnostics["foldovers"]["nonpositive_voxels"] == 0
    for name in BONES:
        assert name in result.bone_affines
        d = mean_surface_distance(result.anatomy.structure(name).mesh, truth[name])
        assert d <= 1.5 * VOXEL, (name, d)


def test_bone_registration_keeps_the_femur_shafts_straighter_than_the_field(thighs):
    reference, result, plain, truth = thighs
    for name in ("femur_left", "femur_right"):
        fitted = shaft_bending(result.anatomy.structure(name).mesh)
        field = shaft_bending(plain.anatomy.structure(name).mesh)
        # the field bends the shaft; the affine keeps the reference's shape (its own slight
        # curve, scaled), so the fitted one is nearer the reference and the truth
        assert fitted < field, (name, fitted, field)
        assert abs(fitted - shaft_bending(reference.structure(name).mesh)) < \
            abs(field - shaft_bending(reference.structure(name).mesh))
