"""Pictures: world-aligned slices with orientation letters, and off-screen 3-D rendering."""

import numpy as np
import pytest

from mri_anatomy import LabelVolume, Volume
from mri_anatomy.viz import make_plane, sample_plane


def _marked_volume(affine):
    data = np.zeros((30, 30, 30), np.float32)
    data[20:26, 10:14, 12:18] = 1.0  # a bright block
    return Volume(data, affine)


@pytest.mark.parametrize("affine", [
    np.diag([2.0, 2.0, 2.0, 1.0]),
    np.array([[-2.0, 0, 0, 60], [0, -2.0, 0, 60], [0, 0, 2.0, 0], [0, 0, 0, 1]]),
    np.array([[0, 0, 2.0, 0], [2.0, 0, 0, 0], [0, -2.0, 0, 60], [0, 0, 0, 1]]),
])
def test_views_show_world_positions_whatever_the_grid(affine):
    vol = _marked_volume(affine)
    block = vol.ijk_to_ras(np.argwhere(vol.data > 0)).mean(0)
    for view in ("axial", "coronal", "sagittal"):
        fixed = {"axial": 2, "coronal": 1, "sagittal": 0}[view]
        plane = make_plane(vol, view, position_mm=block[fixed])
        img = sample_plane(vol, plane, order=0, cval=0.0)
        rows, cols = np.nonzero(img > 0.5)
        assert rows.size
        centre_u = plane.u_mm[int(round(cols.mean()))]
        centre_v = plane.v_mm[int(round(rows.mean()))]
        assert centre_u == pytest.approx(block[plane.u_axis], abs=2.5)
        assert centre_v == pytest.approx(block[plane.v_axis], abs=2.5)


def test_radiological_puts_patient_right_on_the_left():
    vol = _marked_volume(np.eye(4))
    radio = make_plane(vol, "axial", convention="radiological")
    neuro = make_plane(vol, "axial", convention="neurological")
    assert radio.letters()["left"] == "R" and neuro.letters()["left"] == "L"
    assert radio.letters()["top"] == "A"
    assert make_plane(vol, "sagittal").letters() == {"left": "A", "right": "P", "top": "S",
                                                     "bottom": "I"}


def test_orthogonal_figure_draws_contours_and_legend(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    from mri_anatomy.viz import plot_orthogonal

    vol = _marked_volume(np.diag([1.0, 1.0, 3.0, 1.0]))
    labels = LabelVolume((vol.data > 0).astype(np.uint8), vol.affine, {1: "liver"})
    fig = plot_orthogonal(vol, labels=labels, center_ras=vol.ijk_to_ras([22, 12, 15]))
    assert fig.legends and fig.legends[0].get_texts()[0].get_text() == "organ"
    lines = [line for ax in fig.axes for line in ax.lines]
    assert len(lines) >= 3
    fig.savefig(tmp_path / "o.png")


def test_offscreen_3d_render_needs_no_display(tmp_path, monkeypatch):
    import pyvista as pv
    from PIL import Image

    from mri_anatomy import Surface
    from mri_anatomy.viz.render3d import render_surfaces

    monkeypatch.delenv("DISPLAY", raising=False)
    sphere = Surface.from_pyvista(pv.Sphere(radius=50))
    bone = Surface.from_pyvista(pv.Cylinder(radius=10, height=80).triangulate())
    img = render_surfaces({"skin": sphere, "femur_left": bone}, tmp_path / "r.png",
                          window_size=(200, 240))
    assert img.shape == (240, 200, 3)
    assert (img.sum(axis=2) > 30).mean() > 0.05, "something was drawn"
    assert np.asarray(Image.open(tmp_path / "r.png")).shape[:2] == (240, 200)


def test_the_fat_of_a_cohort_is_a_point_per_subject_by_side_and_height():
    """Each subject's median thickness is drawn at its side and third; a side where a subject
    has no fat has no point."""
    import matplotlib.pyplot as plt

    from mri_anatomy.viz import plot_fat_cohort

    def summary(base, left=True):
        sides = {"anterior": base, "right": base + 1, "posterior": base + 2, "left": base + 3}
        if not left:
            sides["left"] = None
        return {"overall": {"median_mm": base},
                "by_side": {k: {"median_mm": v} for k, v in sides.items()},
                "by_height": {k: {"median_mm": base + 10 + i}
                              for i, k in enumerate(("inferior", "middle", "superior"))}}

    fig = plot_fat_cohort({"a": summary(2.0), "b": summary(5.0, left=False)})
    overall, by_side, by_height = fig.axes[:3]
    points = {c.get_label(): c.get_offsets() for c in by_side.collections if c.get_label()
              in ("a", "b")}
    np.testing.assert_allclose(points["a"][:, 1], [2, 3, 4, 5])
    np.testing.assert_allclose(points["b"][:3, 1], [5, 6, 7])
    assert np.isnan(np.asarray(points["b"], float)[3, 1])
    assert [t.get_text() for t in by_side.get_xticklabels()] == ["anterior", "right",
                                                                  "posterior", "left"]
    heights = {c.get_label(): c.get_offsets() for c in by_height.collections
               if c.get_label() == "b"}
    np.testing.assert_allclose(heights["b"][:, 1], [15, 16, 17])
    plt.close(fig)
