"""Constraints from the subject's labels (mri_anatomy.constraints), on a phantom whose anatomy
is known: a liver label put 15 mm below the subject's own liver is followed by the transferred
liver, its neighbours make way for it, and nothing ends up inside it."""

from __future__ import annotations

import numpy as np
import pytest

from mri_anatomy.constraints import (
    ConstraintParams,
    constraint_targets,
    fit_constraint,
    overlap_report,
)
from mri_anatomy.errors import InputError
from mri_anatomy.fatmap import bake_fatmap
from mri_anatomy.mesh_ops import closest_points, mask_surface, voxelize
from mri_anatomy.phantom import PhantomBody, PhantomParams, ScanParams, make_subject, structure_mesh
from mri_anatomy.reference import phantom_reference
from mri_anatomy.register import RegisterParams, correspondence, register_skin
from mri_anatomy.thickness import thickness_forest
from mri_anatomy.transfer import transfer
from mri_anatomy.volume import LabelVolume

#: the organs only: the lowered liver label reaches over the subject's L1, where a bone,
#: rigid, would not make way
STRUCTURES = ["liver", "kidney_left", "kidney_right", "spleen", "stomach"]
LANDMARKS = ("L1", "L5", "T10", "hip_right", "hip_left")
DOWN = np.array([0.0, 0.0, -15.0])


def _centroid(mask, affine):
    return affine[:3, :3] @ np.argwhere(mask).mean(0) + affine[:3, 3]


@pytest.fixture(scope="module")
def case():
    """The lean reference transferred into a wider (android) phantom's abdomen (3 mm voxels,
    a landmark start), without constraints and with a liver label 15 mm below the true liver:
    (reference, subject, labels, targets, plain, held)."""
    reference = phantom_reference(structures=STRUCTURES, step_mm=3.0)
    subject = make_subject(PhantomParams.preset("android", arms=False),
                           ScanParams(contrast="t1", shape=(130, 96, 84),
                                      spacing_mm=(3.0, 3.0, 3.0), region="abdomen"))
    skin = mask_surface(subject.labels.data > 0, subject.affine)
    ref_marks, marks = PhantomBody(PhantomParams()).landmarks(), subject.body.landmarks()
    reg = register_skin(reference, skin, RegisterParams(
        init="landmarks", landmarks_reference=tuple(tuple(ref_marks[n]) for n in LANDMARKS),
        landmarks_subject=tuple(tuple(marks[n]) for n in LANDMARKS)))
    forest = thickness_forest(subject.tissue_labels())
    fatmap = bake_fatmap(correspondence(reg, forest.skin_points_ras()).uv,
                         forest.thickness_mm, reference=reference.name)
    liver = structure_mesh(subject.body, "liver", step_mm=3.0)
    lowered = liver.with_points(liver.points_ras_mm + DOWN)
    shape = subject.labels.shape
    data = voxelize(lowered, subject.affine, shape, centres=True).astype(np.int16) * 7
    labels = LabelVolume(data, subject.affine, {0: "background", 7: "liver"})
    targets = constraint_targets(labels, {"liver": ["liver"]}, reference)
    plain = transfer(reference, reg, fatmap)
    held = transfer(reference, reg, fatmap, constraints=targets)
    return reference, subject, labels, targets, plain, held


def test_the_constrained_liver_lies_on_its_label(case):
    reference, subject, labels, targets, plain, held = case
    fit = held.constraints["liver"]
    mesh = held.anatomy.structure("liver").mesh
    assert np.allclose(mesh.points_ras_mm, fit.points)
    inside = voxelize(mesh, labels.affine, labels.shape, centres=True)
    truth = labels.data == 7
    dice = 2 * (inside & truth).sum() / (inside.sum() + truth.sum())
    assert dice > 0.85, dice
    assert fit.residual_mm < 2.0 and fit.residual_mm < fit.rigid_residual_mm + 0.1
    assert 0.5 < fit.coverage <= 1.0
    # on the label, where the unconstrained transfer was the height of the shift off it
    # (measured: held 0.1 mm, plain 9 mm off it along the body; the field of view cuts it)
    c = _centroid(truth, labels.affine)
    held_off = _centroid(inside, labels.affine) - c
    plain_off = _centroid(voxelize(plain.anatomy.structure("liver").mesh, labels.affine,
                                   labels.shape, centres=True), labels.affine) - c
    assert np.linalg.norm(held_off) < 2.0, held_off
    assert plain_off[2] > 6.0, plain_off
    record = held.diagnostics["constraints"]
    assert record["structures"]["liver"]["label_ids"] == [7]


def test_the_neighbours_make_way_and_nothing_is_left_inside_the_label(case):
    reference, subject, labels, targets, plain, held = case
    before = overlap_report(plain.anatomy.structures, targets)
    after = held.diagnostics["constraints"]["overlap"]
    # the plain transfer's kidney and stomach lie where the lowered liver is
    assert before["max_share"] > 0.05, before
    assert after["max_share"] < 0.02, after
    # the right kidney, below the liver, moved down with it
    down = (held.anatomy.structure("kidney_right").mesh.points_ras_mm.mean(0)
            - plain.anatomy.structure("kidney_right").mesh.points_ras_mm.mean(0))
    assert down[2] < -2.0, down
    # the far side of the body followed less (measured: spleen 5.9 mm, right kidney 10.1 mm;
    # with no bone to hold the middle, the harmonic field spreads the move over the trunk)
    far = (held.anatomy.structure("spleen").mesh.points_ras_mm.mean(0)
           - plain.anatomy.structure("spleen").mesh.points_ras_mm.mean(0))
    assert np.linalg.norm(far) < 0.75 * np.linalg.norm(down), (far, down)
    assert held.diagnostics["foldovers"]["nonpositive_voxels"] <= \
        plain.diagnostics["foldovers"]["nonpositive_voxels"] + 5


def test_a_label_cut_by_the_field_of_view_is_fitted_where_it_is_seen():
    """A sphere's label cut by the grid's top: the fit matches the visible part and reports
    the coverage."""
    import trimesh

    from mri_anatomy.surface import Surface

    sphere = trimesh.creation.icosphere(subdivisions=3, radius=20.0)
    ref = Surface(np.asarray(sphere.vertices), np.asarray(sphere.faces))
    affine = np.diag([2.0, 2.0, 2.0, 1.0])
    affine[:3, 3] = [-40, -40, -40]
    centre = np.array([3.0, -2.0, 25.0])              # its top 5 mm beyond the grid's
    ijk = np.indices((41, 41, 36)).reshape(3, -1).T
    world = ijk * 2.0 + affine[:3, 3]
    data = (np.linalg.norm(world - centre, axis=1) <= 22.0).reshape(41, 41, 36)
    labels = LabelVolume(data.astype(np.int8), affine, {1: "ball"})
    target = constraint_targets(labels, {"ball": [1]})["ball"]
    fit = fit_constraint(ref, ref.points_ras_mm + [0, 0, 15.0], target, ConstraintParams())
    assert fit.residual_mm < 1.5, fit
    assert 0.6 < fit.coverage < 0.95, fit.coverage
    assert abs(fit.scale - 1.1) < 0.05, fit.scale
    seen = target.inside_grid(fit.points)
    err = np.abs(np.linalg.norm(fit.points[seen] - centre, axis=1) - 22.0)
    assert np.median(err) < 1.0


def test_bad_constraints_are_refused_naming_what_is_wrong(tmp_path):
    labels = LabelVolume(np.zeros((10, 10, 10), np.int8), np.eye(4))
    with pytest.raises(InputError, match="holds none of the labels"):
        constraint_targets(labels, {"liver": [1]}, source="seg.nii.gz")
    reference = phantom_reference(structures=["liver"], step_mm=4.0)
    with pytest.raises(InputError, match="none of its structures is in the reference"):
        constraint_targets(labels, {"no_such_structure": [1]}, reference)
    with pytest.raises(ValueError, match="stiffness"):
        ConstraintParams(stiffness=(10, -1))
    with pytest.raises(ValueError, match="at least 1"):
        ConstraintParams(rigid_iterations=0)


def test_the_fit_residual_measures_the_distance_to_the_label():
    """The reported residual against one computed apart: the mean of both one-way
    distances between the fitted mesh and the label's surface."""
    import trimesh

    from mri_anatomy.surface import Surface

    box = trimesh.creation.box(extents=(30.0, 20.0, 16.0)).subdivide().subdivide()
    ref = Surface(np.asarray(box.vertices), np.asarray(box.faces))
    affine = np.diag([1.5, 1.5, 1.5, 1.0])
    affine[:3, 3] = [-30, -30, -30]
    ijk = np.indices((40, 40, 40)).reshape(3, -1).T
    world = ijk * 1.5 + affine[:3, 3]
    data = np.all(np.abs(world - [2.0, 1.0, 0.0]) <= [15.0, 10.0, 8.0], axis=1)
    labels = LabelVolume(data.reshape(40, 40, 40).astype(np.int8), affine, {1: "box"})
    target = constraint_targets(labels, {"box": [1]})["box"]
    fit = fit_constraint(ref, ref.points_ras_mm, target, ConstraintParams(nonrigid=False))
    label_surface = target.surface
    fitted = ref.with_points(fit.points)
    apart = 0.5 * (closest_points(label_surface, fit.points).distance.mean()
                   + closest_points(fitted, label_surface.points_ras_mm).distance.mean())
    assert abs(fit.residual_mm - apart) < 0.5, (fit.residual_mm, apart)
    assert np.allclose(fit.points.mean(0), [2.0, 1.0, 0.0], atol=1.0)


def test_a_ct_shows_its_bones_and_each_bone_finds_its_own():
    """The CT's bone from its intensities (against the phantom's true bones), then each bone's
    part of it for bones put 9 mm above their place: the skeleton's one similarity brings them
    back, and each part is that bone's."""
    from mri_anatomy.constraints import bone_targets, ct_bone_mask

    subject = make_subject(PhantomParams(arms=False),
                           ScanParams(contrast="ct", shape=(100, 70, 60),
                                      spacing_mm=(4.0, 4.0, 4.0), region="abdomen"))
    names = {n: i for i, n in subject.labels.names.items()}
    bones = ["vertebrae_T12", "vertebrae_L1", "vertebrae_L2", "vertebrae_L3", "vertebrae_L4",
             "vertebrae_L5", "sacrum", "hip_left", "hip_right"]
    every_bone = [i for n, i in names.items() if n.startswith(("vertebrae", "rib", "hip",
                                                               "sacrum", "sternum"))]
    truth = np.isin(subject.labels.data, every_bone)
    found = ct_bone_mask(subject.image.data, subject.labels.data > 0)
    dice = 2 * (found & truth).sum() / (found.sum() + truth.sum())
    # measured 0.69 (its false voxels the discs, at 100 HU as real ones, and the noise of
    # soft tissue beside the bones; the real CT of ../shared/data: 0.86)
    assert dice > 0.65, dice
    up = np.array([0.0, 0.0, 9.0])
    true_meshes = {n: structure_mesh(subject.body, n, step_mm=2.0) for n in bones}
    starts = {n: m.with_points(m.points_ras_mm + up) for n, m in true_meshes.items()}
    targets, moved = bone_targets(found, subject.affine, starts)
    assert set(targets) == set(bones) and set(moved) == set(bones)
    for n in bones:
        back = moved[n].mean(0) - true_meshes[n].points_ras_mm.mean(0)
        assert np.linalg.norm(back) < 3.0, (n, back)
        own = subject.labels.data == names[n]
        part = targets[n].mask
        # most of what the scan shows of its bone, and mostly its bone (the discs go to the
        # nearest vertebra; T12, here for L1's sake, takes the ribs beside it, which have no
        # start of their own)
        assert (part & own).sum() > 0.8 * (own & found).sum(), n
        if n != "vertebrae_T12":
            assert (part & own).sum() > 0.5 * part.sum(), n
        assert targets[n].origin == "scan bone" and targets[n].label_ids == ()


def test_the_overlap_share_is_counted_alike_for_disjoint_and_overlapping_labels():
    """A cube structure half inside one label: its share 0.5 (of its whole volume); in a
    second label apart from the first 0.25 (counted through one index image), in one that
    overlaps the first 0.375 (counted mask by mask)."""
    from types import SimpleNamespace

    from mri_anatomy.constraints import ConstraintTarget

    affine = np.diag([2.0, 2.0, 2.0, 1.0])
    shape = (40, 40, 40)
    cube = np.zeros(shape, bool)
    cube[10:30, 10:30, 10:30] = True
    structure = SimpleNamespace(name="cube", mesh=mask_surface(cube, affine, smooth_voxels=0))

    def target(name, sl):
        mask = np.zeros(shape, bool)
        mask[sl] = True
        return ConstraintTarget(name, mask, affine, mask_surface(mask, affine), (1,))

    half = target("half", np.s_[0:20, :, :])
    for second, apart, share in ((np.s_[20:40, 0:20, :], True, 0.25),
                                 (np.s_[15:40, 20:40, :], False, 0.375)):
        quarter = target("quarter", second)
        assert apart == (not (half.mask & quarter.mask).any())
        report = overlap_report([structure], {"half": half, "quarter": quarter})
        shares = {c: d["cube"] for c, d in report["by_constraint"].items()}
        assert shares == pytest.approx({"half": 0.5, "quarter": share}, abs=0.02), shares
        assert report["max_share"] == pytest.approx(0.5, abs=0.02)


def test_vertices_inside_a_label_are_moved_out_alike_on_a_grid_and_on_a_larger_one():
    """keep_out works on the labels' bounding box: a sphere half inside a ball label (an
    oblique, anisotropic grid) has the same vertices moved by the same amounts whether the
    grid ends 9 voxels from the label or 30, and every moved vertex ends outside the label."""
    import trimesh

    from mri_anatomy.anatomy import Structure
    from mri_anatomy.constraints import ConstraintTarget, keep_out

    rotation, _ = np.linalg.qr(np.random.default_rng(3).normal(size=(3, 3)))
    spacing = np.array([1.2, 0.9, 2.1])

    def moved_on(pad):
        shape = (24 + 2 * pad, 24 + 2 * pad, 14 + 2 * pad)
        affine = np.eye(4)
        affine[:3, :3] = rotation * spacing
        affine[:3, 3] = -affine[:3, :3] @ ((np.array(shape) - 1) / 2)   # the centre at 0
        ijk = np.indices(shape).reshape(3, -1).T
        ball = (np.linalg.norm((ijk - (np.array(shape) - 1) / 2) * spacing, axis=1)
                < 10.0).reshape(shape)
        target = ConstraintTarget("ball", ball, affine, mask_surface(ball, affine), (1,))
        sphere = trimesh.creation.icosphere(3, radius=8.0)
        mesh = type(target.surface)(sphere.vertices + [9.0, 0.0, 0.0], sphere.faces)
        structure = Structure("sphere", "muscle", mesh)
        (out,), moved = keep_out([structure], {"ball": target})
        return mesh.points_ras_mm, out.mesh.points_ras_mm, moved, target

    before, near, moved_near, _ = moved_on(9)
    _, far, moved_far, target = moved_on(30)
    assert moved_near == moved_far and moved_far["sphere"] > 50, moved_far
    np.testing.assert_allclose(near, far, atol=1e-5)   # mm: the distance is float32
    shifted = np.linalg.norm(far - before, axis=1) > 0
    assert shifted.sum() == moved_far["sphere"]
    assert np.linalg.norm(far[shifted], axis=1).min() > 9.0, "moved, but not out of the ball"


@pytest.mark.parametrize("step, reach", [(1.5, 3.0), (1.0, 2.0), (0.7, 1.4), (2.0, 3.3)])
def test_the_outside_is_found_as_the_distance_transform_finds_it(step, reach):
    """Which vertices lie near a solid's outside is read at the vertices' voxels alone
    (constraints._near_outside), not from the distance transform of the whole box (seconds
    for a skeleton's): the same answer at every voxel, at the grid's faces too."""
    from scipy import ndimage

    from mri_anatomy.constraints import _near_outside

    rng = np.random.default_rng(11)
    solid = ndimage.gaussian_filter(rng.random((40, 34, 28)), 2) > 0.5
    solid[:, :, :3] = True                       # a solid that meets the grid's faces
    ijk = np.argwhere(np.ones(solid.shape, bool))
    expected = ndimage.distance_transform_edt(solid, sampling=step)[tuple(ijk.T)] <= reach
    assert 0.05 < expected.mean() < 0.95
    assert np.array_equal(_near_outside(solid, ijk, reach, step), expected)


@pytest.mark.parametrize("scale", [1.0, 0.85, 1.2])
def test_the_pairs_of_a_mesh_moved_by_a_similarity_are_found_where_it_has_not_moved(scale):
    """The rigid rounds of a fit search one tree of the unmoved vertices, each label point
    mapped back by the similarity (which keeps which vertex is nearest): the same pairs and
    distances as the moved vertices' own tree, the gate cutting them alike."""
    import trimesh
    from scipy.spatial import cKDTree
    from scipy.spatial.transform import Rotation

    from mri_anatomy.constraints import _Pairs

    affine = np.diag([1.5, 1.5, 1.5, 1.0])
    affine[:3, 3] = [-30, -30, -30]
    world = np.indices((40, 40, 40)).reshape(3, -1).T * 1.5 + affine[:3, 3]
    data = np.linalg.norm((world - [3.0, -2.0, 1.0]) / [18.0, 12.0, 10.0], axis=1) <= 1.0
    labels = LabelVolume(data.reshape(40, 40, 40).astype(np.int8), affine, {1: "blob"})
    pairs = _Pairs(constraint_targets(labels, {"blob": [1]})["blob"], 2.0)
    x = np.asarray(trimesh.creation.icosphere(4, radius=14.0).vertices)
    use = np.flatnonzero(x[:, 0] > -8.0)              # some of the vertices only
    m = np.eye(4)
    m[:3, :3] = scale * Rotation.from_euler("xyz", [12.0, -7.0, 25.0], degrees=True).as_matrix()
    m[:3, 3] = [2.0, -1.0, 3.0]
    y = x @ m[:3, :3].T + m[:3, 3]
    for gate in (4.0, 30.0):
        moved = pairs(y, gate, use)
        mapped = pairs.mapped(x, m, gate, use, cKDTree(x[use]))
        for a, b in zip(moved[:4], mapped[:4]):
            np.testing.assert_array_equal(a, b)
        for a, b in zip(moved[4:], mapped[4:]):
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9)
        assert 0 < len(moved[2]) < len(pairs.points) or gate == 30.0
