"""Validation: mesh sections on slices, label contours on the same world planes, name maps,
per-slice metrics and the ``validate`` command, on spheres with known answers."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from scipy import ndimage

from mri_anatomy.io import save_labels, save_volume
from mri_anatomy.mesh_ops import voxelize
from mri_anatomy.surface import Surface
from mri_anatomy.validate import load_name_map, per_slice_metrics
from mri_anatomy.viz import mesh_section, plot_montage
from mri_anatomy.viz.slices import make_plane, sample_plane
from mri_anatomy.volume import LabelVolume, Volume

from .conftest import oblique_affine as tilted
from .conftest import save_transfer


def sphere(centre, radius) -> Surface:
    s = trimesh.creation.icosphere(subdivisions=4, radius=radius)
    return Surface(s.vertices + np.asarray(centre, float), s.faces)


def oblique_affine(spacing=(1.2, 1.5, 2.5), origin=(-60.0, -50.0, -40.0)):
    return tilted(spacing, (np.degrees(0.2), 0.0, np.degrees(0.35)), origin)


def ball_labels(affine, shape, balls):
    """A label map holding balls ``{id: (name, centre, radius)}`` drawn by voxel centres."""
    ijk = np.indices(shape).reshape(3, -1).T
    ras = ijk @ affine[:3, :3].T + affine[:3, 3]
    data = np.zeros(int(np.prod(shape)), np.int16)
    for i, (_, c, r) in balls.items():
        data[np.linalg.norm(ras - c, axis=1) <= r] = i
    return LabelVolume(data.reshape(shape), affine, {0: "background",
                                                     **{i: b[0] for i, b in balls.items()}})


def test_a_sphere_is_cut_in_a_circle_of_the_right_radius():
    mesh = sphere((5.0, -3.0, 12.0), 20.0)
    vol = Volume(np.zeros((40, 40, 30), np.float32), oblique_affine())
    for view, axis in (("axial", 2), ("coronal", 1), ("sagittal", 0)):
        offset = 8.0
        position = (5.0, -3.0, 12.0)[axis] + offset
        plane = make_plane(vol, view, position_mm=position)
        seg = mesh_section(mesh, plane)
        centre2d = np.array([(5.0, -3.0, 12.0)[plane.u_axis], (5.0, -3.0, 12.0)[plane.v_axis]])
        r = np.linalg.norm(seg.reshape(-1, 2) - centre2d, axis=1)
        np.testing.assert_allclose(r, np.sqrt(20.0 ** 2 - offset ** 2), rtol=0.01)
    assert len(mesh_section(mesh, make_plane(vol, "axial", position_mm=40.0))) == 0


def test_mesh_contours_lie_on_the_label_boundary_of_an_oblique_anisotropic_grid():
    affine = oblique_affine()
    shape = (90, 80, 40)
    centre = np.array([0.0, 5.0, 8.0])
    labels = ball_labels(affine, shape, {1: ("liver", centre, 22.0)})
    mesh = sphere(centre, 22.0)
    plane = make_plane(labels, "axial", position_mm=centre[2] + 5.0, pixel_mm=0.5)
    seg = mesh_section(mesh, plane).reshape(-1, 2)
    middle = np.array([centre[plane.u_axis], centre[plane.v_axis]])
    lab = sample_plane(labels, plane, order=0)

    def label_at(points2d):
        cols = np.interp(points2d[:, 0], plane.u_mm[::np.sign(plane.u_mm[-1] - plane.u_mm[0])
                                                    .astype(int)], np.arange(len(plane.u_mm))
                         [::np.sign(plane.u_mm[-1] - plane.u_mm[0]).astype(int)])
        rows = np.interp(points2d[:, 1], plane.v_mm[::-1], np.arange(len(plane.v_mm))[::-1])
        return lab[np.rint(rows).astype(int), np.rint(cols).astype(int)]

    radial = (seg - middle) / np.linalg.norm(seg - middle, axis=1, keepdims=True)
    step = 2.0 * max(np.linalg.norm(affine[:3, :3], axis=0))  # two of the largest voxels
    assert (label_at(seg - step * radial) == 1).mean() > 0.99   # just inside: the label
    assert (label_at(seg + step * radial) == 0).mean() > 0.99   # just outside: none


def test_voxelising_by_centres_keeps_the_volume():
    affine = oblique_affine(spacing=(2.0, 2.0, 3.0))
    mesh = sphere((0.0, 5.0, 8.0), 15.0)
    vol = np.prod([2.0, 2.0, 3.0])
    centres = voxelize(mesh, affine, (90, 80, 40), centres=True).sum() * vol
    touched = voxelize(mesh, affine, (90, 80, 40)).sum() * vol
    assert centres == pytest.approx(mesh.volume_mm3(), rel=0.04)
    assert touched > 1.3 * mesh.volume_mm3()      # the conservative one is larger


def test_a_structure_voxelized_on_its_box_is_its_voxels_on_the_grid():
    """voxelize_box gives the smallest box of the grid that holds a structure's voxels and
    the mask on it: the whole grid's voxels, for a closed surface and for a soup (winding
    numbers), with and without centres, partly off the grid; nothing for one off it."""
    from mri_anatomy.mesh_ops import voxelize_box
    from mri_anatomy.volume import mask_box

    rng = np.random.default_rng(4)
    affine = oblique_affine(spacing=(2.0, 2.0, 3.0))
    shape = (60, 50, 30)
    ball = sphere((0.0, 5.0, 8.0), 15.0)
    edge = sphere((0.0, 5.0, -40.0), 15.0)                     # cut by the grid's border
    soup = _holed_soup(rng, [((0.0, 5.0, 8.0), 14.0)], 0.08)
    for mesh in (ball, edge, soup):
        for centres in (True, False):
            whole = voxelize(mesh, affine, shape, centres=centres)
            box, part = voxelize_box(mesh, affine, shape, centres=centres)
            assert whole.any() and box == mask_box(whole)
            np.testing.assert_array_equal(part, whole[box])
    far = sphere((900.0, 0.0, 0.0), 10.0)
    assert voxelize_box(far, affine, shape) == (None, None)
    assert not voxelize(far, affine, shape).any()


@pytest.mark.parametrize("spacing", [(2.0, 2.0, 2.0), (2.0, 2.0, 3.0), (0.7, 0.7, 5.0)])
def test_a_surface_marks_the_voxels_of_its_samples(spacing, rng):
    """The voxels voxelize marks are those of surface_samples' points on the surface mapped
    into the grid's index space (every half voxel along each axis), rounded: triangles of
    every size (a sphere's, a few stretched ones, and a soup of loose ones), on an oblique
    anisotropic grid, partly off it. On an isotropic grid, the same voxels as the surface
    sampled every half voxel in millimetres."""
    from mri_anatomy.affines import apply_affine
    from mri_anatomy.mesh_ops import _sample_voxels, surface_samples

    affine = oblique_affine(spacing=spacing)
    ball = sphere((10.0, 5.0, 8.0), 25.0)
    loose = rng.normal(scale=30.0, size=(60, 3))
    mesh = Surface(np.vstack([ball.points_ras_mm, loose, [[500.0, 0, 0]]]),
                   np.vstack([ball.faces, len(ball.points_ras_mm)
                              + np.arange(60).reshape(20, 3)]))
    got = _sample_voxels(mesh, affine)
    in_index_space = mesh.with_points(apply_affine(np.linalg.inv(affine), mesh.points_ras_mm))
    pts, _, _ = surface_samples(in_index_space, 0.5)
    want = np.unique(np.rint(pts).astype(np.int64), axis=0)
    np.testing.assert_array_equal(got, want)          # each voxel once, in lexical order
    assert len(got) < len(pts) / 2
    if len(set(spacing)) == 1:
        pts, _, _ = surface_samples(mesh, 0.5 * spacing[0])
        ijk = np.rint(apply_affine(np.linalg.inv(affine), pts)).astype(np.int64)
        np.testing.assert_array_equal(got, np.unique(ijk, axis=0))


def _balls_mask(affine, shape, balls):
    ijk = np.indices(shape).reshape(3, -1).T
    ras = ijk @ affine[:3, :3].T + affine[:3, 3]
    return np.any([np.linalg.norm(ras - c, axis=1) <= r for c, r in balls], 0).reshape(shape)


def _dice(a, b):
    return 2 * (a & b).sum() / (a.sum() + b.sum())


def _holed_soup(rng, balls, drop):
    """Spheres (``balls``: (centre, radius) each) as one triangle soup, every triangle on its
    own and ``drop`` of them gone at random (holes)."""
    pieces = []
    for centre, radius in balls:
        s = sphere(centre, radius)
        keep = rng.random(len(s.faces)) > drop
        pieces.append(s.points_ras_mm[s.faces[keep]].reshape(-1, 3))
    points = np.vstack(pieces)
    return Surface(points, np.arange(len(points)).reshape(-1, 3))


def test_a_triangle_soup_with_holes_and_overlapping_parts_is_voxelised_as_its_union():
    """BodyParts3D's liver is 940 open pieces: filling the voxels its triangles touch leaked
    through the holes and split the inside along the walls between pieces (half its volume
    lost on a CHAOS grid). The winding number gives the union of the pieces."""
    rng = np.random.default_rng(3)
    affine = oblique_affine(spacing=(1.25, 1.25, 4.0))
    shape = (90, 80, 30)
    balls = [((0.0, 5.0, 8.0), 18.0), ((14.0, 5.0, 12.0), 14.0)]   # overlapping
    soup = _holed_soup(rng, balls, 0.08)                           # 8 % of the faces gone
    truth = _balls_mask(affine, shape, balls)
    assert _dice(voxelize(soup, affine, shape, centres=True, by="fill"), truth) < 0.96
    inside = voxelize(soup, affine, shape, centres=True)            # by winding number
    assert _dice(inside, truth) > 0.97
    touched = voxelize(soup, affine, shape)
    assert touched.sum() > inside.sum() and (touched | truth).sum() < 1.6 * truth.sum()


@pytest.mark.parametrize("spacing", [(1.0, 1.0, 1.0), (1.25, 1.25, 7.7)])
def test_closed_parts_that_overlap_are_voxelised_as_their_union(spacing):
    """Loops of BodyParts3D's small intestine are closed parts that pass through each other:
    each voxel whose centre lies just outside one part's wall, but inside the other part, was
    dropped by the fill (4 % of the union at 1 mm, 18 % on CHAOS's 7.7 mm slices)."""
    affine = oblique_affine(spacing=spacing)
    shape = (90, 80, int(100 / spacing[2]))
    balls = [((0.0, 5.0, 8.0), 18.0), ((14.0, 5.0, 12.0), 14.0)]
    a, b = sphere(*balls[0]), sphere(*balls[1])
    mesh = Surface(np.vstack([a.points_ras_mm, b.points_ras_mm]),
                   np.vstack([a.faces, b.faces + a.n_points]))
    inside = voxelize(mesh, affine, shape, centres=True)
    truth = _balls_mask(affine, shape, balls)
    fill = voxelize(mesh, affine, shape, centres=True, by="fill")
    assert (truth & ~fill).sum() > 0.03 * truth.sum()              # what the fill lost
    assert (truth & ~inside).sum() < 0.01 * truth.sum()
    assert _dice(inside, truth) > 0.98


def test_the_rough_winding_number_and_the_exact_one_answer_alike():
    """Which points a soup winds around half a turn is read at a lower accuracy first and at
    the full one near half a turn (mesh_ops.winds_around): the full accuracy's answer at
    every point of a grid over a soup with holes, through its holes and about its surface,
    where the lower accuracy alone reads the winding number up to 0.1 off."""
    from mri_anatomy.mesh_ops import _ROUGH, winding_numbers, winding_tree, winds_around

    rng = np.random.default_rng(8)
    soup = _holed_soup(rng, [((0.0, 5.0, 8.0), 18.0), ((14.0, 5.0, 12.0), 14.0)], 0.15)
    points = soup.points_ras_mm
    axes = [np.arange(-25.0, 35.0, 0.7), np.arange(-20.0, 30.0, 0.7), np.arange(-15.0, 35.0, 0.7)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    near = points[rng.integers(0, len(points), 20000)] + rng.normal(size=(20000, 3)) * 0.5
    queries = np.vstack([grid, near])
    exact = winding_numbers(soup, queries)
    np.testing.assert_array_equal(winds_around(soup, queries), exact >= 0.5)
    # as a check: the rough reading alone differs from the full one
    off = np.abs(winding_tree(soup).winding_number(queries, _ROUGH) - exact)
    assert 0.01 < off.max() < 0.3
    assert 0.05 * len(queries) < ((exact > 0.05) & (exact < 0.95)).sum()   # through the holes


@pytest.mark.parametrize("spacing", [(3.0, 3.0, 3.0), (4.0, 4.0, 6.0)])
def test_a_soup_on_a_coarse_grid_and_again_from_the_cache(spacing):
    """On grids of 3-6 mm the winding number is taken on a lattice of every other voxel and
    exactly where its cells disagree or the surface passes (every voxel was evaluated before:
    the whole body's skin on the 4 mm transfer grid took 19 s, 5 s now); the union still holds.
    Asked again, the same surface on the same grid gives the same voxels, as a new array."""
    rng = np.random.default_rng(4)
    affine = oblique_affine(spacing=spacing)
    shape = tuple(int(120 / h) for h in spacing)
    balls = [((0.0, 5.0, 8.0), 30.0), ((24.0, 5.0, 12.0), 20.0)]
    soup = _holed_soup(rng, balls, 0.05)
    truth = _balls_mask(affine, shape, balls)
    inside = voxelize(soup, affine, shape, centres=True)
    assert _dice(inside, truth) > 0.95
    again = voxelize(soup, affine, shape, centres=True)
    assert again is not inside and np.array_equal(again, inside)
    again[:] = False                                     # the caller's to change
    np.testing.assert_array_equal(voxelize(soup, affine, shape, centres=True), inside)
    assert voxelize(soup, affine, shape).sum() > inside.sum()   # other options, another entry


def test_a_surface_of_the_same_geometry_is_voxelized_once_while_one_lives(monkeypatch):
    """Another surface of the same vertices and triangles (a structure rebuilt by a move that
    left its vertices where they were) gets the first one's voxels, not a second voxelisation;
    a surface moved by a hair does not; the voxels go with the last surface of their
    geometry."""
    import gc

    from mri_anatomy import mesh_ops

    made = []
    voxelize_now = mesh_ops._voxelize
    monkeypatch.setattr(mesh_ops, "_voxelize", lambda *a: made.append(1) or voxelize_now(*a))
    ball = sphere((1.0, 2.0, 3.0), 12.0)
    affine, shape = tilted(spacing=(2.0, 2.0, 3.0), origin=(-30.0, -30.0, -30.0)), (32, 32, 22)
    first = voxelize(ball, affine, shape, centres=True)
    same = Surface(ball.points_ras_mm.copy(), ball.faces.copy())
    again = voxelize(same, affine, shape, centres=True)
    assert len(made) == 1 and again is not first and np.array_equal(again, first)
    moved = voxelize(ball.with_points(ball.points_ras_mm + 1e-9), affine, shape, centres=True)
    assert len(made) == 2 and np.array_equal(moved, first)
    held = len(mesh_ops._GEOMETRIES)
    del ball
    gc.collect()
    voxelize(same, affine, shape, centres=True)             # still alive in ``same``
    assert len(made) == 2 and len(mesh_ops._GEOMETRIES) == held
    del same
    gc.collect()
    assert len(mesh_ops._GEOMETRIES) == held - 1



@pytest.mark.parametrize("spacing", [(1.5, 1.5, 1.5), (1.25, 1.25, 4.0)])
def test_a_soup_read_at_some_voxels_is_its_voxelisation_there(spacing):
    """``voxelize_at`` answers at the voxels asked for alone (a band around a skeleton's
    surface, not its whole box): what ``voxelize`` gives there, to the bit, off the surface's
    box and off the grid too; a closed piece the same way."""
    from mri_anatomy.mesh_ops import voxelize_at

    rng = np.random.default_rng(5)
    affine = oblique_affine(spacing=spacing)
    shape = tuple(int(100 / h) for h in spacing)
    soup = _holed_soup(rng, [((0.0, 5.0, 8.0), 20.0), ((18.0, 5.0, 12.0), 14.0)], 0.05)
    closed = sphere((0.0, 5.0, 8.0), 20.0)
    for mesh in (soup, closed):
        whole = voxelize(mesh, affine, shape)
        near = np.argwhere(ndimage.binary_dilation(whole, iterations=2)
                           & ~ndimage.binary_erosion(whole, iterations=2))
        asked = np.vstack([near, rng.integers(0, shape, (3000, 3)),
                           [[-1, 0, 0], [0, shape[1], 0], [5, 5, 10 ** 6]]])
        on = np.all((asked >= 0) & (asked < shape), axis=1)
        expected = np.zeros(len(asked), bool)
        expected[on] = whole[tuple(asked[on].T)]
        assert 0.2 < expected.mean() < 0.8
        assert np.array_equal(voxelize_at(mesh, affine, shape, asked), expected)

def test_per_slice_metrics_find_the_drifting_slices():
    affine = np.diag([1.0, 1.0, 2.0, 1.0])
    a = np.zeros((30, 30, 20), bool)
    a[5:25, 5:25, 2:18] = True
    b = a.copy()
    b[:, :, 10:18] = np.roll(a[:, :, 10:18], 4, axis=0)     # the upper half moved 4 mm
    rows = per_slice_metrics(a, b, affine)
    assert len(rows["z_mm"]) == 16
    low, high = rows["z_mm"] < 20.0, rows["z_mm"] >= 20.0
    np.testing.assert_allclose(rows["dice"][low], 1.0)
    np.testing.assert_allclose(rows["dice"][high], 2 * 16 * 20 / (2 * 400))
    np.testing.assert_allclose(rows["assd_mm"][low], 0.0)
    assert (rows["assd_mm"][high] > 1.0).all()


@pytest.fixture
def result_folder(tmp_path):
    """A transfer's output folder with two spheres, one 4 mm off, and the labels they are
    compared with, on an oblique anisotropic grid."""
    affine = oblique_affine()
    shape = (90, 80, 40)
    balls = {5: ("liver", np.array([-30.0, 5.0, 18.0]), 18.0),
             2: ("kidney_left", np.array([0.0, 25.0, 18.0]), 10.0)}
    labels = ball_labels(affine, shape, balls)
    save_labels(labels, tmp_path / "labels.nii.gz")
    save_volume(Volume((labels.data > 0).astype(np.float32) * 100 + 20, affine),
                tmp_path / "scan.nii.gz")
    save_transfer(tmp_path / "transfer", {
        "organ_liver": sphere(balls[5][1], 18.0),
        "organ_kidney_L": sphere(balls[2][1] + [4.0, 0, 0], 10.0),
        "organ_heart": sphere((0.0, 0.0, 400.0), 30.0)},        # beyond the labels' grid
        inputs=[tmp_path / "scan.nii.gz"])
    (tmp_path / "map.yaml").write_text("structures:\n  organ_liver: [liver]\n"
                                       "  organ_kidney_L: [2]\n  organ_spleen: [1]\n"
                                       "  organ_heart: [9]\n")
    return tmp_path


def test_validate_writes_a_report_with_honest_metrics(result_folder):
    from mri_anatomy.cli import main

    out = result_folder / "report"
    assert main(["validate", str(result_folder / "transfer"), "--labels",
                 str(result_folder / "labels.nii.gz"), "--map", str(result_folder / "map.yaml"),
                 "--out", str(out)]) == 0
    record = json.loads((out / "result.json").read_text())
    assert record["kind"] == "validation"
    liver, kidney = record["structures"]["organ_liver"], record["structures"]["organ_kidney_L"]
    assert liver["dice"] > 0.95 and liver["assd_mm"] < 1.0
    # a 10 mm ball 4 mm off: Dice of two offset spheres, distances about the offset
    r, d = 10.0, 4.0
    lens = np.pi * (4 * r + d) * (2 * r - d) ** 2 / 12
    assert kidney["dice"] == pytest.approx(lens / (4 / 3 * np.pi * r ** 3), abs=0.05)
    assert 1.5 < kidney["assd_mm"] < 4.0 and kidney["hd95_mm"] == pytest.approx(d, abs=1.5)
    assert "organ_spleen" not in record["structures"]           # no mesh: not compared
    # neither labelled nor reconstructed in the labels' field of view: not scored as a Dice 1
    assert record["outside_field_of_view"] == ["organ_heart"]
    assert "organ_heart" not in record["structures"]
    assert record["mean"]["dice"] == pytest.approx(np.mean([liver["dice"], kidney["dice"]]))
    assert record["provenance"]["inputs"][0]["sha256"]
    csv = (out / "metrics.csv").read_text().splitlines()
    assert csv[0].startswith("structure,dice") and len(csv) == 3
    per_slice = (out / "per_slice.csv").read_text().splitlines()
    assert len(per_slice) > 10
    report = (out / "report.html").read_text()
    assert report.count("data:image/png;base64,") >= 3 and "organ_kidney_L" in report
    for name in ("axial.png", "coronal.png", "per_slice.png"):
        assert (out / name).stat().st_size > 10_000


def test_validate_rejects_bad_input(result_folder, capsys):
    from mri_anatomy.cli import main

    bad = result_folder / "bad.yaml"
    bad.write_text("structures:\n  organ_liver: [no_such_label]\n")
    with pytest.raises(Exception, match="no label named"):
        load_name_map(bad, LabelVolume(np.zeros((2, 2, 2), np.int16), np.eye(4),
                                       {0: "background"}))
    out = result_folder / "r"
    args = ["validate", str(result_folder / "transfer"), "--labels",
            str(result_folder / "labels.nii.gz"), "--out", str(out)]
    assert main(args + ["--map", str(bad)]) == 2
    assert "no_such_label" in capsys.readouterr().err
    (result_folder / "not_a_result").mkdir()
    assert main(["validate", str(result_folder / "not_a_result"), "--labels",
                 str(result_folder / "labels.nii.gz"), "--map", str(result_folder / "map.yaml"),
                 "--out", str(out)]) == 2
    assert "result.json" in capsys.readouterr().err
    assert not (out / "result.json").exists()


def test_montage_draws_the_legend_and_both_kinds_of_contour(result_folder):
    import matplotlib.pyplot as plt

    from mri_anatomy.io import load_labels

    labels = load_labels(result_folder / "labels.nii.gz")
    fig = plot_montage(Volume(labels.data.astype(np.float32), labels.affine), "axial", n=4,
                       meshes={"organ_liver": sphere((-30.0, 5.0, 18.0), 18.0)}, labels=labels,
                       convention="neurological")
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert "organ" in legend and "reconstruction (solid)" in legend
    assert "neurological" in fig._suptitle.get_text()
    plt.close(fig)


def test_labels_on_another_grid_overlap_the_scan_and_labels_elsewhere_are_refused():
    import numpy as np

    from mri_anatomy.errors import InputError
    from mri_anatomy.validate import check_overlap
    from mri_anatomy.volume import LabelVolume, Volume, reorient

    affine = np.diag([1.5, 1.5, 3.0, 1.0])
    affine[:3, 3] = (-30.0, -30.0, -30.0)
    data = np.zeros((40, 40, 20), np.uint8)
    data[10:30, 10:30, 5:15] = 1
    scan = Volume(np.zeros((40, 40, 20), np.float32), affine)
    labels = LabelVolume(data, affine, {0: "background", 1: "cube"})
    other = reorient(labels, "LPI")                       # another orientation
    coarse = LabelVolume(other.data[::2, ::2], other.affine @ np.diag([2.0, 2.0, 1.0, 1.0]),
                         other.names)                     # and twice the voxel size in-plane
    assert check_overlap(coarse, scan, "labels.nii.gz", "scan.nii.gz") == 1.0
    far = LabelVolume(coarse.data, coarse.affine + np.pad([[0], [0], [500.0]], ((0, 1), (3, 0))),
                      coarse.names)
    with pytest.raises(InputError, match="labels.nii.gz: only 0% .* of scan.nii.gz"):
        check_overlap(far, scan, "labels.nii.gz", "scan.nii.gz")
    with pytest.raises(InputError, match="no labelled voxel"):
        check_overlap(LabelVolume(np.zeros_like(data), affine), scan, "labels.nii.gz", "s")


def test_a_cohort_is_tabled_and_drawn_subject_by_subject():
    """Two subjects of spheres: one reconstructed exactly, one with its kidney 4 mm off and no
    spleen scored; the cohort's rows are each comparison's figures, its table their median
    and range (``n/a`` where a subject has no figure), and its pictures a point or a curve
    per subject."""
    import matplotlib.pyplot as plt

    from mri_anatomy.validate import cohort_rows, cohort_table, compare
    from mri_anatomy.viz import plot_cohort_metrics, plot_cohort_per_slice

    affine = oblique_affine()
    shape = (90, 80, 40)
    balls = {5: ("liver", np.array([-30.0, 5.0, 18.0]), 18.0),
             2: ("kidney_left", np.array([0.0, 25.0, 18.0]), 10.0),
             1: ("spleen", np.array([30.0, 25.0, 18.0]), 8.0)}
    labels = ball_labels(affine, shape, balls)
    names = {"organ_liver": [5], "organ_kidney_L": [2], "organ_spleen": [1]}
    exact = {n: sphere(balls[ids[0]][1], balls[ids[0]][2]) for n, ids in names.items()}
    moved = {"organ_liver": exact["organ_liver"],
             "organ_kidney_L": sphere(balls[2][1] + [4.0, 0, 0], 10.0)}
    cohort = {"s01": compare(exact, labels, names), "s02": compare(moved, labels, names)}
    rows = cohort_rows(cohort)
    assert [(r["subject"], r["structure"]) for r in rows] == [
        ("s01", "organ_liver"), ("s01", "organ_kidney_L"), ("s01", "organ_spleen"),
        ("s02", "organ_liver"), ("s02", "organ_kidney_L")]
    for r in rows:
        assert r["dice"] == cohort[r["subject"]].metrics[r["structure"]]["dice"]
    kidney = [r["dice"] for r in rows if r["structure"] == "organ_kidney_L"]
    assert kidney[0] > 0.95 > 0.8 > kidney[1]

    table = cohort_table(cohort).splitlines()
    dice = table[:table.index("")]
    assert dice[0] == "Dice" and dice[1].split() == ["subject", "organ_liver",
                                                      "organ_kidney_L", "organ_spleen", "mean"]
    s02 = dice[3].split()
    assert s02[0] == "s02" and s02[3] == "n/a"
    assert float(s02[4]) == pytest.approx((rows[3]["dice"] + rows[4]["dice"]) / 2, abs=1e-3)
    median = dice[4].split()
    assert median[0] == "median"
    assert float(median[2]) == pytest.approx(np.median(kidney), abs=1e-3)
    assert [line.split()[0] for line in dice[5:7]] == ["least", "most"]
    assert float(dice[5].split()[2]) == pytest.approx(min(kidney), abs=1e-3)

    fig = plot_cohort_metrics(cohort)
    points = np.vstack([c.get_offsets() for c in fig.axes[0].collections])
    assert sorted(points[:, 1][np.isfinite(points[:, 1])]) == pytest.approx(
        sorted(r["dice"] for r in rows))
    plt.close(fig)
    fig = plot_cohort_per_slice(cohort)
    kidney_panel = next(ax for ax in fig.axes if ax.get_title() == "organ_kidney_L")
    curves = {line.get_label(): line for line in kidney_panel.get_lines()}
    assert set(curves) == {"s01", "s02", "median"}
    place = curves["s01"].get_ydata()
    assert place.min() == pytest.approx(0.0) and place.max() == pytest.approx(1.0)
    assert curves["s02"].get_xdata().mean() < curves["s01"].get_xdata().mean()
    plt.close(fig)


def test_many_structures_are_drawn_as_rows():
    """Past eight structures the cohort's metrics are rows, a structure each, named."""
    import matplotlib.pyplot as plt

    from mri_anatomy.result import Comparison
    from mri_anatomy.viz import plot_cohort_metrics

    names = [f"organ_part{i}" for i in range(12)]
    metrics = {n: {"dice": i / 12, "assd_mm": float(i), "volume_difference_rel": -0.1}
               for i, n in enumerate(names)}
    fig = plot_cohort_metrics({"a": Comparison(metrics, {}, {}, {})})
    dice = fig.axes[0]
    assert [t.get_text() for t in dice.get_yticklabels()] == [n[6:] for n in names]
    points = np.vstack([c.get_offsets() for c in dice.collections])
    np.testing.assert_allclose(points[:, 0], [i / 12 for i in range(12)])
    np.testing.assert_allclose(points[:, 1], np.arange(12))
    plt.close(fig)
