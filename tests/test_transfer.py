"""Anatomy transfer on phantom subjects whose anatomy is known (a shorter, narrower subject with
another fat pattern; one of the same height, wider, deeper and fatter), moved in the scanner,
against the lean built-in reference."""

from __future__ import annotations

import numpy as np
import pytest

from mri_anatomy.fatmap import bake_fatmap
from mri_anatomy.mesh_ops import closest_points, mask_surface
from mri_anatomy.phantom import PhantomBody, PhantomParams, ScanParams, make_subject
from mri_anatomy.phantom import structure_mesh
from mri_anatomy.reference import phantom_reference
from mri_anatomy.affines import apply_affine
from mri_anatomy.register import RegisterParams, correspondence, register_skin
from mri_anatomy.thickness import thickness_forest
from mri_anatomy.transfer import TransferParams, erode_skin, transfer

#: whole transfers of phantoms: slow (deselect with -m 'not slow')
pytestmark = pytest.mark.slow

VOXEL = 2.0
BONES = ["vertebrae_L1", "vertebrae_L3", "vertebrae_L5", "sacrum"]
ORGANS = ["liver", "kidney_left", "kidney_right", "spleen"]
LANDMARKS = ("L1", "L5", "T10", "hip_right", "hip_left")


def mean_surface_distance(a, b) -> float:
    return 0.5 * (closest_points(b, a.points_ras_mm).distance.mean()
                  + closest_points(a, b.points_ras_mm).distance.mean())


def phantom_case(names, *, shape, voxel, region, landmarks=LANDMARKS,
                 shift_mm=(10.0, -5.0, 15.0), preset="gynoid"):
    """A phantom subject (``preset``, moved by ``shift_mm``) scanned over ``region``, the
    lean reference's ``names`` transferred into it with and without the per-bone fit, from a
    landmark start: (reference, subject, registration, result, plain, true meshes)."""
    reference = phantom_reference(structures=list(names))
    params = PhantomParams.preset(preset, arms=False, shift_mm=shift_mm)
    subject = make_subject(params, ScanParams(contrast="t1", shape=shape,
                                              spacing_mm=(voxel,) * 3, region=region))
    skin = mask_surface(subject.labels.data > 0, subject.affine)
    ref_marks = PhantomBody(PhantomParams()).landmarks()
    marks = subject.body.landmarks()
    reg = register_skin(reference, skin, RegisterParams(
        init="landmarks", landmarks_reference=tuple(tuple(ref_marks[n]) for n in landmarks),
        landmarks_subject=tuple(tuple(marks[n]) for n in landmarks)))
    forest = thickness_forest(subject.tissue_labels())
    uv = correspondence(reg, forest.skin_points_ras()).uv
    fatmap = bake_fatmap(uv, forest.thickness_mm, reference=reference.name)
    result = transfer(reference, reg, fatmap)
    plain = transfer(reference, reg, fatmap, TransferParams(register_bones=False))
    truth = {name: structure_mesh(subject.body, name, step_mm=voxel) for name in names}
    return reference, subject, reg, result, plain, truth


#: subjects of another height, frame and fat pattern (gynoid), and of another girth, depth
#: and fat (android), each moved in the scanner
CASES = {"gynoid": (10.0, -5.0, 15.0), "android": (-12.0, 8.0, 10.0)}


@pytest.fixture(scope="module", params=sorted(CASES))
def case(request):
    return phantom_case(BONES + ORGANS, shape=(200, 140, 160), voxel=VOXEL, region="abdomen",
                        preset=request.param, shift_mm=CASES[request.param])


def test_every_structure_is_transferred_inside_the_body_without_foldovers(case):
    reference, subject, _, result, _, _ = case
    assert result.anatomy.names == reference.names
    assert result.diagnostics["foldovers"]["nonpositive_voxels"] == 0
    assert result.diagnostics["foldovers"]["jacobian_min"] > 0
    body = subject.labels.data > 0
    inv = np.linalg.inv(subject.affine)
    pts = np.vstack([s.mesh.points_ras_mm for s in result.anatomy.structures])
    ijk = np.rint(pts @ inv[:3, :3].T + inv[:3, 3]).astype(int)
    ok = np.all((ijk >= 0) & (ijk < body.shape), axis=1)
    assert ok.mean() > 0.9  # most of them lies in the field of view (the liver's top not)
    assert body[tuple(ijk[ok].T)].mean() >= 0.99  # where the skin is known, inside it


def test_transferred_structures_lie_on_the_true_ones(case):
    reference, _, reg, result, _, truth = case
    init = reg.initial_transform
    for name in BONES + ORGANS:
        moved = result.anatomy.structure(name).mesh
        limit = 1.5 * VOXEL if name in BONES else 3.0 * VOXEL
        d = mean_surface_distance(moved, truth[name])
        assert d <= limit, (name, d)
    # the organs come closer than the initial (landmark) alignment put them, where that is
    # not already the truth: the android subject has the reference's height and frame, and
    # its skeleton and organs are the reference's (the phantom's rule R3: girth, depth and fat
    # leave them as they are), which the landmarks find exactly
    before = np.mean([mean_surface_distance(reference.structure(n).mesh.with_points(
        apply_affine(init, reference.structure(n).mesh.points_ras_mm)), truth[n])
        for n in ORGANS])
    after = np.mean([mean_surface_distance(result.anatomy.structure(n).mesh, truth[n])
                     for n in ORGANS])
    if before > 0.5:
        assert after < before, (after, before)


def test_axial_bones_stay_symmetric_only_with_bone_registration(case):
    """The spine's left-right symmetry residual about the transferred sagittal plane: lower
    with the per-bone symmetric fit than with the field alone."""
    _, _, _, result, plain, _ = case
    # a bone mostly below the scanned band is left to the field (the taller android's sacrum:
    # 49.8 % of it inside); the lumbar vertebrae are always fitted
    fitted = [name for name in BONES if name in result.bone_affines]
    assert {"vertebrae_L1", "vertebrae_L3", "vertebrae_L5"} <= set(fitted)

    def residual(res):
        plane = res.anatomy.sagittal_plane
        out = []
        for name in fitted:
            mesh = res.anatomy.structure(name).mesh
            out.append(closest_points(mesh, plane.reflect(mesh.points_ras_mm)).distance.mean())
        return float(np.mean(out))

    assert residual(result) < residual(plain)


def test_erosion_moves_inward_by_the_depth():
    import trimesh

    from mri_anatomy.surface import Surface

    sphere = trimesh.creation.icosphere(subdivisions=4, radius=100.0)
    skin = Surface(sphere.vertices, sphere.faces)
    eroded, report = erode_skin(skin, np.full(skin.n_points, 12.0))
    r = np.linalg.norm(eroded.points_ras_mm, axis=1)
    np.testing.assert_allclose(r, 88.0, atol=0.05)
    assert report["folded_triangles"] == 0 and report["folded_area_share"] == 0
    assert report["crossed_share"] == 0
    # past the centre: no triangle turns over, but every vertex crosses the medial axis
    _, report = erode_skin(skin, np.full(skin.n_points, 150.0))
    assert report["folded_triangles"] == 0 and report["crossed_share"] == 1.0
    # a third of a tube's side (|angle| < 60 degrees) eroded by more than the radius passes
    # its axis and turns over
    angle = np.linspace(0, 2 * np.pi, 180, endpoint=False)
    ring = np.column_stack([100 * np.cos(angle), 100 * np.sin(angle)])
    pts = np.vstack([np.column_stack([ring, np.full(180, z)]) for z in (0.0, 50.0, 100.0)])
    a = np.arange(180)
    b = (a + 1) % 180
    faces = np.vstack([np.column_stack([a + 180 * k, b + 180 * k, b + 180 * (k + 1)])
                       for k in (0, 1)] + [np.column_stack([a + 180 * k, b + 180 * (k + 1),
                                                            a + 180 * (k + 1)]) for k in (0, 1)])
    tube = Surface(pts, faces)
    strip = np.where(pts[:, 0] > 50.0, 150.0, 0.0)
    _, report = erode_skin(tube, strip, normal_smoothing=0)
    assert report["folded_area_share"] == pytest.approx(1 / 3, abs=0.03)
    assert report["crossed_share"] == pytest.approx(1 / 3, abs=0.03)
    with pytest.raises(ValueError, match="negative"):
        erode_skin(skin, np.full(skin.n_points, -1.0))


def _plane(z: float, n: int = 24):
    from mri_anatomy.surface import Surface

    g = np.arange(n) + 3.0
    x, y = np.meshgrid(g, g, indexing="ij")
    pts = np.column_stack([x.ravel(), y.ravel(), np.full(x.size, z)])
    i = np.arange(n - 1)
    a = (i[:, None] * n + i[None, :]).ravel()
    faces = np.concatenate([np.column_stack([a, a + n, a + 1]),
                            np.column_stack([a + 1, a + n, a + n + 1])])
    return Surface(pts, faces)      # normals +z: the body lies below


def test_erosion_along_the_forest_goes_round_what_is_not_fat():
    """A flat skin over 10 mm of fat, with a block of muscle inside the fat under part of it:
    the fat under the block belongs to the trees of the skin beside it, reached round the
    block. With the depth each tree measures (its longest branch, the paper's thickness),
    erosion along the forest ends in the fat, at the deepest voxel of the vertex's tree; along
    the normals, the depths longer than the straight 10 mm overshoot the fat."""
    from scipy.spatial import cKDTree

    from mri_anatomy.thickness import fat_forest
    from mri_anatomy.transfer import erode_along_forest

    shape = (30, 30, 34)
    skin = np.zeros(shape, bool)
    fat = np.zeros(shape, bool)
    skin[:, :, 30] = True
    fat[:, :, 20:30] = True
    fat[11:19, :, 23:28] = False          # the block, 2 voxels below the skin
    forest = fat_forest(skin, fat, np.eye(4))
    plane = _plane(30.5)
    voxel = cKDTree(forest.skin_points_ras()).query(plane.points_ras_mm)[1]
    tree_depth = np.zeros(forest.n_skin)
    np.maximum.at(tree_depth, np.searchsorted(forest.skin_index, forest.root), forest.path_mm)
    depth = tree_depth[voxel] + 0.5          # the vertex lies half a voxel above its root
    bent = depth > 12.0                      # branches round the block, longer than 10 mm
    assert bent.sum() >= 20
    fat_centres = np.argwhere(fat).astype(float)
    eroded, report = erode_along_forest(plane, depth, forest, normal_smoothing=0)
    assert report["method"] == "forest" and report["followed_branch_share"] > 0.99
    in_fat = cKDTree(fat_centres).query(eroded.points_ras_mm - [0, 0, 0.5])[0]
    assert in_fat.max() <= 1.0, in_fat.max()
    straight, _ = erode_skin(plane, depth, normal_smoothing=0)
    overshoot = cKDTree(fat_centres).query(straight.points_ras_mm[bent] - [0, 0, 0.5])[0]
    assert overshoot.min() > 1.0
    # without fat under it a vertex moves along its normal
    bare = _plane(40.5)
    moved, report = erode_along_forest(bare, np.full(bare.n_points, 3.0), forest)
    np.testing.assert_allclose(moved.points_ras_mm[:, 2], 37.5)
    assert report["followed_branch_share"] == 0.0
    # nor does any vertex of a scan without fat
    lean = fat_forest(skin, np.zeros(shape, bool), np.eye(4))
    moved, report = erode_along_forest(plane, np.full(plane.n_points, 3.0), lean)
    np.testing.assert_allclose(moved.points_ras_mm[:, 2], 27.5)
    assert report["followed_branch_share"] == 0.0
    with pytest.raises(ValueError, match="forest"):
        transfer(None, None, type("F", (), {"sample": lambda self, uv: np.zeros(len(uv))})(),
                 TransferParams(erosion="forest"))
