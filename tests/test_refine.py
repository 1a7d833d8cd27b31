"""The image-driven refinement of a transferred anatomy (mri_anatomy.refine), on a phantom whose
anatomy is known: organs put off their place by a known shift are pulled back towards it by
the scan, the deformation stays invertible, and what cannot be trusted is refused."""

from __future__ import annotations

import numpy as np
import pytest

from mri_anatomy.phantom import PhantomParams, ScanParams, make_subject
from mri_anatomy.reference import phantom_reference
from mri_anatomy.refine import (RESCALE, RESCALE_CLASSES, SEARCH, RefineParams, refine_anatomy,
                                search_organ)

ORGANS = ["liver", "spleen", "kidney_left", "kidney_right"]
SHIFT = np.array([9.0, -6.0, 0.0])


@pytest.fixture(scope="module")
def case():
    """The lean phantom's abdomen (T1, 4 mm) and its own organs, all moved by ``SHIFT``."""
    subject = make_subject(PhantomParams(arms=False),
                           ScanParams(contrast="t1", shape=(100, 76, 40),
                                      spacing_mm=(4.0, 4.0, 5.0), region="abdomen", seed=3))
    truth = phantom_reference(structures=ORGANS, step_mm=4.0)
    structures = tuple(type(s)(s.name, s.tissue_class, s.mesh.with_points(
        s.mesh.points_ras_mm + SHIFT), side=s.side, mirror=s.mirror, axial=s.axial,
        label=s.label) for s in truth.structures)
    moved = type(truth)(truth.name, truth.skin, structures, truth.sagittal_plane)
    return subject, truth, moved


def _centroid_errors(anatomy, truth):
    """Each organ's centroid (mean vertex) minus its true one (mm)."""
    return {s.name: s.mesh.points_ras_mm.mean(0) - truth.structure(s.name).mesh.points_ras_mm
            .mean(0) for s in anatomy.structures}


def test_shifted_organs_are_pulled_back_by_the_scan(case):
    """Measured: the liver's and the kidneys' in-plane errors 10.8 mm -> 0.8-2.1 mm (the
    spleen's is not asserted: it slid along the stomach, as it did on three of the CHAOS
    scans before the overlap check refused such moves)."""
    subject, truth, moved = case
    refined, record = refine_anatomy(moved, subject.image, subject.labels.data > 0, "t1",
                                     RefineParams(method="organs"))
    assert record.applied and record.reason == "applied"
    before = _centroid_errors(moved, truth)
    after = _centroid_errors(refined, truth)
    for name in ("liver", "kidney_left", "kidney_right"):
        # the in-plane error (the shift's plane) at least halved
        assert np.linalg.norm(after[name][:2]) < 0.5 * np.linalg.norm(before[name][:2]), \
            (name, before[name], after[name])
        assert np.allclose(record.translations[name],
                           refined.structure(name).mesh.points_ras_mm.mean(0)
                           - moved.structure(name).mesh.points_ras_mm.mean(0))
    assert refined.provenance["refined"] == "organs"
    assert set(record.to_dict()["translations_mm"]) == set(ORGANS)
    # the skin and the sagittal plane are the transfer's
    assert refined.skin is moved.skin


def test_an_organ_too_large_is_scaled_back_and_translations_alone_stay_rigid(case):
    """The liver moved by ``SHIFT`` and grown by 7 % about its centroid: the similarity
    shrinks it and its vertices end closer to their true places than a translation alone
    leaves them; ``scale_range=(1, 1)`` translates only. Measured: scale 0.976 (not 1/1.07 =
    0.935: on this phantom the metric's optimum is a liver 4-10 % larger than the true one,
    and a liver shrunk by 7 % is scaled by 1.19, outside the range, and translated only), mean
    vertex error 4.2 mm against 5.8 mm translated, 11.6 mm before."""
    subject, truth, _ = case
    true = truth.structure("liver").mesh.points_ras_mm
    centre = true.mean(0)
    grown = (true - centre) * 1.07 + centre + SHIFT
    liver = truth.structure("liver")
    moved = type(truth)(truth.name, truth.skin, (type(liver)(
        liver.name, liver.tissue_class, liver.mesh.with_points(grown), side=liver.side,
        mirror=liver.mirror, axial=liver.axial, label=liver.label),), truth.sagittal_plane)
    errors, scales = {}, {}
    for name, scale_range in (("similarity", (0.9, 1.1)), ("translation", (1.0, 1.0))):
        refined, record = refine_anatomy(moved, subject.image, subject.labels.data > 0, "t1",
                                         RefineParams(method="organs", scale_range=scale_range))
        assert record.applied, record.refused
        points = refined.structure("liver").mesh.points_ras_mm
        errors[name] = float(np.linalg.norm(points - true, axis=1).mean())
        scales[name] = record.to_dict()["scales"]["liver"]
        assert np.allclose(points, grown @ record.transforms["liver"][:3, :3].T
                           + record.transforms["liver"][:3, 3])
    assert scales["similarity"] < 0.99 and scales["translation"] == 1.0, scales
    assert errors["similarity"] < 0.8 * errors["translation"], errors


def test_the_bspline_deformation_is_invertible_and_improves_its_metric(case):
    subject, truth, moved = case
    refined, record = refine_anatomy(moved, subject.image, subject.labels.data > 0, "t1",
                                     RefineParams(method="bspline", iterations=15))
    assert record.applied and record.reason == "applied"
    assert 0.2 < record.jacobian_min <= 1.0 <= record.jacobian_max < 3.0
    assert record.metric_after < record.metric_before        # ITK's MI: lower is better
    assert refined.provenance["refined"] == "bspline"
    assert set(record.to_dict()["intensities"]) >= {"liver", "kidney", "fat"}
    liver = refined.structure("liver").mesh.points_ras_mm
    assert np.allclose(liver, record.warp(moved.structure("liver").mesh.points_ras_mm))
    # composed after a field (here the identity on the scan's grid): one field, its warp and
    # its Jacobian the refinement's
    from mri_anatomy.field import DisplacementField
    from mri_anatomy.volume import Volume

    image = subject.image
    identity = DisplacementField(Volume(np.zeros(image.shape + (3,), np.float32),
                                        image.affine), subject.labels.data > 0)
    composed = identity.then(record.at)
    inside = image.ijk_to_ras(np.minimum(np.argwhere(subject.labels.data > 0)[::997] + 0.3,
                                         np.asarray(image.shape) - 1))
    assert np.allclose(composed.warp(inside), record.warp(inside), atol=1e-3)
    # measured 0.89 against ITK's 0.96: one-sided differences at the body's edge
    assert composed.foldovers()["jacobian_min"] == pytest.approx(record.jacobian_min, abs=0.1)


def test_the_displacement_fades_to_zero_beyond_the_scan(case):
    subject, truth, moved = case
    _, record = refine_anatomy(moved, subject.image, subject.labels.data > 0, "t1",
                               RefineParams(method="bspline", iterations=5))
    corner = subject.image.ijk_to_ras(np.zeros(3))
    top = subject.image.ijk_to_ras(np.asarray(subject.image.shape) - 1)
    centre = 0.5 * (corner + top)
    far = centre + np.array([0.0, 0.0, 1.0]) * (0.5 * abs(top[2] - corner[2]) + 400.0)
    edge = centre + np.array([0.0, 0.0, 1.0]) * 0.5 * abs(top[2] - corner[2])
    assert np.allclose(record.at(far[None]), 0.0)
    # continuous across the grid's edge
    inside, outside = record.at(np.stack([edge - [0, 0, 1.0], edge + [0, 0, 1.0]]))
    assert np.linalg.norm(inside - outside) < 0.5


def test_nothing_is_moved_unless_asked_or_when_the_deformation_is_not_trusted(case):
    subject, _, moved = case
    for method in ("none", "auto"):          # auto: not measured better on T1
        same, record = refine_anatomy(moved, subject.image, subject.labels.data > 0, "t1",
                                      RefineParams(method=method))
        assert same is moved and not record.applied and record.reason.startswith("none")
    same, record = refine_anatomy(moved, subject.image, subject.labels.data > 0, "t1",
                                  RefineParams(method="organs", search_mm=0.0,
                                               max_shift_mm=1.0))
    assert same is moved and not record.applied and not record.searched
    assert all(t is None for t in record.translations.values())
    assert set(record.refused) == set(ORGANS) and "too far" in record.refused["liver"]
    same, record = refine_anatomy(moved, subject.image, subject.labels.data > 0, "t1",
                                  RefineParams(method="bspline", iterations=5,
                                               min_jacobian=0.9999))
    assert same is moved and not record.applied
    assert "Jacobian" in record.reason and record.jacobian_min < 0.9999


def test_organs_far_off_are_found_by_the_search_where_the_registration_alone_refuses(case):
    """Each organ 38 mm off (beyond the registration's 30 mm): the search finds it again, the
    registration finishes the fit from there; without the search it stays where it was."""
    subject, truth, _ = case
    far = np.array([22.0, -18.0, 25.0])
    structures = tuple(type(s)(s.name, s.tissue_class, s.mesh.with_points(
        s.mesh.points_ras_mm + far), side=s.side, mirror=s.mirror, axial=s.axial,
        label=s.label) for s in truth.structures)
    moved = type(truth)(truth.name, truth.skin, structures, truth.sagittal_plane)
    body = subject.labels.data > 0
    refined, record = refine_anatomy(moved, subject.image, body, "t1",
                                     RefineParams(method="organs", search_mm=45.0))
    after = _centroid_errors(refined, truth)
    for name in ("liver", "kidney_left", "kidney_right"):
        assert np.linalg.norm(record.searched[name] + far) < 12.0, (name, record.searched)
        assert np.linalg.norm(after[name]) < 8.0, (name, after[name])
        assert record.to_dict()["searched_mm"][name] == pytest.approx(
            record.searched[name].tolist(), abs=0.01)
    alone, record = refine_anatomy(moved, subject.image, body, "t1",   # auto: none for t1
                                   RefineParams(method="organs"))
    assert not record.searched
    after = _centroid_errors(alone, truth)
    assert np.linalg.norm(after["liver"]) > 20.0
    # auto: the search for a fat-suppressed T2 (SEARCH), as far as it measured better
    _, record = refine_anatomy(moved, subject.image, body, "t2fs", RefineParams(method="organs"))
    assert SEARCH["t2fs"] > 38.0 and set(record.searched) >= {"liver", "kidney_left"}
    assert record.to_dict()["search_mm"] == SEARCH["t2fs"]
    with pytest.raises(ValueError, match="auto"):
        search_organ(truth.structure("liver").mesh, subject.image, body, RefineParams())


def test_organs_beyond_the_search_are_found_from_their_neighbours_moves(case):
    """The liver and the spleen 38 mm off (within the search), the kidneys 61 mm off along the
    same line (beyond it, as on three of the CHAOS scans): each kidney starts again from a
    neighbour's move and is found; without the neighbours it is not. Measured: kidneys
    54/69 mm -> 3/6 mm."""
    subject, truth, _ = case
    far = np.array([22.0, -18.0, 25.0])
    structures = tuple(type(s)(s.name, s.tissue_class, s.mesh.with_points(
        s.mesh.points_ras_mm + far * (1.6 if s.name.startswith("kidney") else 1.0)),
        side=s.side, mirror=s.mirror, axial=s.axial, label=s.label) for s in truth.structures)
    moved = type(truth)(truth.name, truth.skin, structures, truth.sagittal_plane)
    body = subject.labels.data > 0
    kidneys = ("kidney_left", "kidney_right")
    alone, record = refine_anatomy(moved, subject.image, body, "t1", RefineParams(
        method="organs", search_mm=45.0, neighbours=False))
    assert not record.taken_from
    errors = _centroid_errors(alone, truth)
    assert all(np.linalg.norm(errors[k]) > 20.0 for k in kidneys), errors
    refined, record = refine_anatomy(moved, subject.image, body, "t1", RefineParams(
        method="organs", search_mm=45.0))
    errors = _centroid_errors(refined, truth)
    for name in kidneys:
        assert name in record.taken_from and record.taken_from[name] != name
        assert np.linalg.norm(errors[name]) < 8.0, (name, errors[name])
    assert np.linalg.norm(errors["liver"]) < 5.0
    assert record.to_dict()["taken_from"] == record.taken_from


def test_only_organs_near_in_the_reference_share_their_moves(case):
    """A neighbour's move is tried as a start only where the two organs' centroids lie within
    the reach in the reference (on CHAOS case_19 the left kidney took the heart's move, 217
    mm from it, and landed 47 mm off): the left kidney, whose score prefers the liver's move,
    takes it when the liver is within the reach, and nothing when it lies just beyond."""
    from mri_anatomy.refine import _NEIGHBOURS_MM, _neighbours_starts

    _, truth, _ = case
    centre = {s.name: s.mesh.points_ras_mm.mean(0) for s in truth.structures}
    apart = float(np.linalg.norm(centre["liver"] - centre["kidney_left"]))
    assert 0 < apart < _NEIGHBOURS_MM
    target = np.array([30.0, 0.0, 0.0])
    moves = {n: np.eye(4) for n in ORGANS}
    moves["liver"][:3, 3] = target
    scores = {"kidney_left": lambda t: -float(np.linalg.norm(np.asarray(t) - target))}
    found = _neighbours_starts(truth, moves, set(ORGANS), scores, reach_mm=apart + 1.0)
    start, other = found["kidney_left"]
    assert other == "liver" and np.linalg.norm(start - target) < 1.0
    assert not _neighbours_starts(truth, moves, set(ORGANS), scores, reach_mm=apart - 1.0)


def test_organs_transferred_too_small_are_rescaled_by_the_scan(case):
    """Each organ shrunk to 80 % about its centroid and moved by ``SHIFT`` (the transfer
    leaves real organs smaller than they are: on the CT torso its kidneys at 69 and 61 % of
    their labels' volume, its spleen at 55 %). After the registrations, which may scale by
    0.9-1.1 only, the scales of ``rescale`` (with translations up to 10 mm) scored by the
    search's score bring them back towards their size; without it they stay small. Measured:
    the right kidney scaled by 1.2 (mean vertex error 6.0 -> 2.5 mm), the liver by 1.15
    (29.5 -> 13.6 mm), the left kidney, which its registration had scaled by 1.10, moved
    3 mm (12.2 -> 10.3); the spleen, refused by its registration, left as it was."""
    subject, truth, _ = case
    body = subject.labels.data > 0
    structures = []
    for s in truth.structures:
        p = s.mesh.points_ras_mm
        c = p.mean(0)
        structures.append(type(s)(s.name, s.tissue_class, s.mesh.with_points(
            (p - c) * 0.8 + c + SHIFT), side=s.side, mirror=s.mirror, axial=s.axial,
            label=s.label))
    moved = type(truth)(truth.name, truth.skin, tuple(structures), truth.sagittal_plane)
    errors = {}
    for rescale in (None, (0.85, 1.4)):
        refined, record = refine_anatomy(moved, subject.image, body, "t1", RefineParams(
            method="organs", rescale=rescale))
        errors[rescale] = {n: float(np.linalg.norm(refined.structure(n).mesh.points_ras_mm
                                                   - truth.structure(n).mesh.points_ras_mm,
                                                   axis=1).mean()) for n in ORGANS}
        for name, move in record.transforms.items():
            if move is not None:
                assert np.allclose(refined.structure(name).mesh.points_ras_mm,
                                   moved.structure(name).mesh.points_ras_mm @ move[:3, :3].T
                                   + move[:3, 3])
        if rescale is None:
            assert not record.rescaled
    assert {"kidney_right", "liver"} <= set(record.rescaled), record.rescaled
    assert all(1.0 <= v["scale"] <= 1.4 and v["score_gain"] > 0
               for v in record.rescaled.values()), record.rescaled
    assert record.to_dict()["rescaled"] == record.rescaled
    before, after = errors[None], errors[(0.85, 1.4)]
    for name in ("kidney_right", "liver"):
        assert after[name] < 0.6 * before[name], (name, before, after)
    assert all(after[n] < before[n] + 1.0 for n in ORGANS), (before, after)
    # auto: none for T1 (RESCALE: CT and fat-suppressed T2, where it measured better)
    _, record = refine_anatomy(moved, subject.image, body, "t1", RefineParams(method="organs"))
    assert not record.rescaled and "t1" not in RESCALE


def test_muscles_are_rescaled_on_ct_by_default():
    """The gluteal muscles of a phantom pelvis (CT, 4 mm) moved 8.4 mm: with CT's defaults
    (:data:`RESCALE_CLASSES`: organs and muscles) each is moved back by most of it; with the
    organs only (every other contrast's default) they stay. Measured: 8.4 mm -> 2.2-3.7 mm,
    at scale 1."""
    subject = make_subject(PhantomParams(arms=False), ScanParams(
        contrast="ct", shape=(96, 64, 56), spacing_mm=(4.0, 4.0, 4.0), region="pelvis", seed=3))
    body = subject.labels.data > 0
    names = ["gluteus_maximus_left", "gluteus_maximus_right", "gluteus_medius_left",
             "gluteus_medius_right"]
    truth = phantom_reference(structures=names, step_mm=4.0)
    off = np.array([6.0, -5.0, 3.0])
    moved = type(truth)(truth.name, truth.skin, tuple(type(s)(
        s.name, s.tissue_class, s.mesh.with_points(s.mesh.points_ras_mm + off), side=s.side,
        mirror=s.mirror, axial=s.axial, label=s.label) for s in truth.structures),
        truth.sagittal_plane)
    errors, records = {}, {}
    for run, params in (("organs", RefineParams(method="organs", rescale_classes="organ")),
                        ("default", RefineParams(method="organs"))):
        refined, records[run] = refine_anatomy(moved, subject.image, body, "ct", params)
        errors[run] = {n: float(np.linalg.norm(e)) for n, e in
                       _centroid_errors(refined, truth).items()}
    assert "muscle" in RESCALE_CLASSES["ct"] and not records["organs"].rescaled
    assert all(e == pytest.approx(np.linalg.norm(off), abs=0.01)
               for e in errors["organs"].values()), errors
    assert set(records["default"].rescaled) == set(names), records["default"].rescaled
    assert all(RESCALE["ct"][0] <= v["scale"] <= RESCALE["ct"][1]
               for v in records["default"].rescaled.values())
    assert all(e < 0.5 * np.linalg.norm(off) for e in errors["default"].values()), errors


@pytest.mark.parametrize("bad", [dict(method="demons"), dict(mesh_mm=0), dict(samples=1.5),
                                 dict(search_mm=-1.0), dict(search_mm="far"),
                                 dict(intensities="guess"), dict(min_jacobian=1.0),
                                 dict(scale_range=(1.1, 1.2)), dict(scale_range=(0, 1.1)),
                                 dict(rescale=(1.1, 1.4)), dict(rescale="big"),
                                 dict(rescale=(0.9,)), dict(rescale_classes="bone"),
                                 dict(rescale_classes=())])
def test_bad_parameters_are_refused(bad):
    with pytest.raises(ValueError):
        RefineParams(**bad)


@pytest.mark.parametrize("order, body_order", [("C", "C"), ("F", "F"), ("F", "C")])
def test_the_search_reads_the_scan_as_scipy_interpolates_it(order, body_order):
    """The search's score reads the scan through flat indices (:class:`refine._Lookup`, a few
    times faster than fancy indexing and ``map_coordinates``): the same values to the bit,
    on a Fortran-ordered array (as nibabel gives) as on a C one, at the grid's faces and
    beyond them, and the same nearest voxels in the body (a mask in another order than the
    scan's, too)."""
    from scipy import ndimage

    from mri_anatomy.refine import _Lookup

    rng = np.random.default_rng(7)
    data = np.asarray(rng.normal(size=(13, 17, 11)).astype(np.float32), order=order)
    body = np.asarray(rng.random(data.shape) < 0.6, order=body_order)
    ijk = rng.uniform(-1.0, 1.0, (3, 5000)) + rng.uniform(0, 1, (3, 5000)) * \
        (np.asarray(data.shape)[:, None] - 1)
    ijk[:, :6] = [[0, 12, 12.5, -0.5, 0.2, 12.0], [0, 16, 3, 3, 16.4, 16.0], [0, 10, 5, 5, 5, 10]]
    lookup = _Lookup(data, body)
    assert np.array_equal(lookup.linear(ijk), ndimage.map_coordinates(data, ijk, order=1))
    r = np.rint(ijk).astype(int)
    on = np.all((r >= 0) & (r < np.asarray(data.shape)[:, None]), axis=0)
    expected = np.zeros(ijk.shape[1], bool)
    expected[on] = body[tuple(r[:, on])]
    assert np.array_equal(lookup.in_body(ijk), expected)
    assert lookup.in_body(ijk).any() and not lookup.in_body(ijk).all()
