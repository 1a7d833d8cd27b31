"""The fat editor: bounded biharmonic weights checked against a bound-constrained optimiser on
small domains, and on the phantom's bones and skin."""

from __future__ import annotations

import numpy as np
import pytest

from mri_anatomy.fat_editor import (
    Handle,
    WeightsParams,
    bone_handles,
    bounded_biharmonic_weights,
    edit_fatmap,
    fat_weights,
    load_editor_params,
)
from mri_anatomy.surface import Surface


def test_weights_along_a_bar_fall_smoothly_and_symmetrically():
    """Two handles at the ends of a bar: each weight falls monotonically from 1 to 0, the two
    mirror each other and cross at 0.5 in the middle; and (the natural boundary condition of
    the energy ``Lᵀ M⁻¹ L``) they leave the handles with zero slope, as a smoothstep does."""
    domain = np.ones((1, 1, 41), bool)
    a, b = np.zeros_like(domain), np.zeros_like(domain)
    a[0, 0, 0] = b[0, 0, -1] = True
    for bounded in (False, True):
        w, _ = bounded_biharmonic_weights(domain, [a, b], 2.0, bounded=bounded, tol=1e-7)
        np.testing.assert_allclose(w.sum(axis=1), 1.0)
        np.testing.assert_allclose(w[:, 0], w[::-1, 1], atol=1e-5)
        assert w[20, 0] == pytest.approx(0.5, abs=1e-5)
        assert (np.diff(w[:, 0]) < 0).all()
        assert abs(w[1, 0] - w[0, 0]) < 0.2 * abs(w[21, 0] - w[20, 0])


def test_the_bounded_weights_are_the_bound_constrained_minimum():
    from scipy.optimize import minimize

    from mri_anatomy.fat_editor import _grid_laplacian

    domain = np.ones((6, 7, 12), bool)
    handles = [np.zeros_like(domain) for _ in range(3)]
    handles[0][0, 0, 0] = True
    handles[1][5, 6, 1] = True
    handles[2][3, 3, 11] = True
    raw, report = bounded_biharmonic_weights(domain, handles, 1.0, tol=1e-6, iterations=3000,
                                             normalise=False)
    free, _ = bounded_biharmonic_weights(domain, handles, 1.0, bounded=False, normalise=False)
    assert free.min() < -1e-3                  # without bounds the weights dip below 0
    assert raw.min() >= 0.0 and raw.max() <= 1.0
    lap = _grid_laplacian(domain, 1.0)
    q = (lap.T @ lap).toarray()
    fixed = np.zeros(domain.size, bool)
    for h in handles:
        fixed |= h.ravel()
    f = ~fixed
    for j, h in enumerate(handles):
        c = h.ravel()[fixed].astype(float)
        qff, qfc = q[np.ix_(f, f)], q[np.ix_(f, fixed)]
        lin = qfc @ c
        best = minimize(lambda w: (0.5 * w @ qff @ w + lin @ w, qff @ w + lin),
                        np.clip(free[f, j], 0, 1), jac=True, method="L-BFGS-B",
                        bounds=[(0.0, 1.0)] * int(f.sum()),
                        options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 20000})
        np.testing.assert_allclose(raw[f, j], best.x, atol=3e-3)


@pytest.fixture(scope="module")
def editor():
    from mri_anatomy.phantom import PhantomBody, PhantomParams
    from mri_anatomy.reference import phantom_reference

    body = PhantomBody(PhantomParams())
    bones = [s.name for s in body.anatomy.structures if s.tissue_class == "bone"]
    ref = phantom_reference(structures=bones, step_mm=6.0)
    handles = bone_handles(ref.of_class("bone"))
    belly = body.landmarks()["L3"] + np.array([0.0, 90.0, 0.0])     # in front of L3
    handles.append(Handle.point("belly", belly))
    weights = fat_weights(ref.skin, handles, reference=ref.name,
                          params=WeightsParams(texture_size=256))
    return ref, body, handles, weights


def test_weights_are_bounded_sum_to_one_and_peak_at_their_bone(editor):
    ref, _, handles, fw = editor
    w = fw.vertex_weights
    assert w.min() >= 0.0 and w.max() <= 1.0 + 1e-6
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-5)
    from scipy.spatial import cKDTree

    skin = ref.skin.points_ras_mm
    hits = []
    for j, h in enumerate(handles):
        _, near = cKDTree(skin).query(h.points_ras_mm.mean(0) if len(h.points_ras_mm) == 1
                                      else h.points_ras_mm, k=1)
        near = np.unique(near)
        hits.append(np.mean(w[near].argmax(axis=1) == j))
    assert np.median(hits) >= 0.9, dict(zip(fw.names, np.round(hits, 2)))
    assert hits[fw.names.index("belly")] == 1.0   # the fictional bone owns its region


def test_pelvis_and_sacrum_thick_skull_none(editor):
    ref, body, _, fw = editor
    values = {"*": 0.1, "pelvis": 0.4, "sacrum": 0.4, "belly": 0.4, "skull": 0.0}
    t = fw.thickness(values)
    marks = body.landmarks()
    skin = ref.skin.points_ras_mm
    front_of_l5 = (np.abs(skin[:, 2] - marks["L5"][2]) < 30) & (np.abs(skin[:, 0]) < 40) & \
        (skin[:, 1] > marks["L5"][1] + 50)
    scalp = skin[:, 2] > skin[:, 2].max() - 60
    assert np.median(t[front_of_l5]) > 15.0
    assert np.median(t[scalp]) < 0.5
    fm = fw.fatmap(values)
    assert fm.shape == (256, 256)
    uv = np.asarray(ref.skin.point_data["uv"])
    assert np.median(fm.sample(uv[front_of_l5])) > 12.0
    assert np.median(fm.sample(uv[scalp])) < 1.0
    # a scan map scaled per region: the pelvis region doubled, the head unchanged
    doubled = edit_fatmap(fm, fw, {"pelvis": 2.0, "sacrum": 2.0, "belly": 2.0})
    ratio = doubled.sample(uv[front_of_l5]) / np.maximum(fm.sample(uv[front_of_l5]), 1e-6)
    assert np.median(ratio) > 1.5
    np.testing.assert_allclose(doubled.sample(uv[scalp]), fm.sample(uv[scalp]), atol=0.05)
    with pytest.raises(KeyError, match="no handle"):
        fw.fatmap({"tail": 1.0})


def test_editor_config_errors(tmp_path):
    from mri_anatomy.errors import InputError

    good = tmp_path / "good.yaml"
    good.write_text("parameters:\n  pelvis: 0.4\n  skull: 0\neditor:\n  unit: fraction\n"
                    "handles:\n  belly: [0, 90, 100]\n  tail: [[0, -50, 0], [0, -90, -40]]\n"
                    "weights:\n  grid_mm: 12\n")
    cfg = load_editor_params(good)
    assert cfg.parameters["pelvis"] == 0.4 and cfg.weights.grid_mm == 12
    assert [h.name for h in cfg.handle_list()] == ["belly", "tail"]
    assert len(cfg.handle_list()[1].points_ras_mm) > 2
    assert load_editor_params(good, texture_size=64).weights.texture_size == 64
    for text, message in [("parameters:\n  pelvis: -1\n", ">= 0"),
                          ("parameters:\n  pelvis: yes\n", "number"),
                          ("parameters:\n  pelvis: 1\nhandles:\n  x: [1, 2]\n", "point"),
                          ("parameters:\n  pelvis: 1\neditor:\n  colour: red\n", "unknown"),
                          ("parameters:\n  pelvis: 1\nweights:\n  grid: 12\n", "grid_mm"),
                          ("parameters:\n  pelvis: 1\n  pelvis: 2\n", "twice"),
                          ("parameters:\n  pelvis: 1\nweights:\n  grid_mm: -2\n", "grid_mm"),
                          ("nothing: {}\n", "unknown section")]:
        bad = tmp_path / "bad.yaml"
        bad.write_text(text)
        with pytest.raises((InputError, ValueError), match=message):
            load_editor_params(bad)


@pytest.mark.slow
def test_fat_edit_command(editor, tmp_path):
    import json

    from mri_anatomy.cli import main
    from mri_anatomy.io import load_fatmap

    from .conftest import save_transfer

    ref = editor[0]
    folder = save_transfer(tmp_path / "transfer", [
        s for s in ref.of_class("bone") if s.name.startswith(("vertebrae_L", "hip", "sacrum",
                                                               "femur"))], skin=ref.skin,
        reference=ref.name)
    params = tmp_path / "p.yaml"
    params.write_text("parameters:\n  '*': 0.1\n  pelvis: 0.4\n  skull: 0\nweights:\n"
                      "  grid_mm: 14\n  texture_size: 128\n")
    out = tmp_path / "out"
    assert main(["fat-edit", str(folder), "--params", str(params), "--out", str(out)]) == 0
    record = json.loads((out / "result.json").read_text())
    assert record["kind"] == "fat-edit"
    assert record["unused_parameters"] == ["skull"]          # no skull among these bones
    assert record["parameters"]["pelvis"] == 0.4
    assert load_fatmap(out / "fatmap.npz").shape == (128, 128)
    assert (out / "fatmap.png").stat().st_size > 10_000
    params.write_text("parameters:\n  skull: 0\n")
    assert main(["fat-edit", str(folder), "--params", str(params), "--out",
                 str(tmp_path / "o2")]) == 2
    assert main(["fat-edit", str(tmp_path), "--params", str(params), "--out",
                 str(tmp_path / "o3")]) == 2


@pytest.mark.slow
def test_fat_edit_of_a_skin_mesh_registers_and_transfers_the_bones(editor, tmp_path):
    """A character known by its skin alone: the built-in reference's bones are registered and
    transferred into it with no fat, and the editor works on those."""
    import json

    from mri_anatomy.cli import main
    from mri_anatomy.io import load_fatmap, load_surface, save_surface

    ref = editor[0]
    moved = ref.skin.with_points(ref.skin.points_ras_mm * [1.05, 1.0, 1.0] + [4.0, -6.0, 10.0])
    save_surface(Surface(moved.points_ras_mm, moved.faces), tmp_path / "character.vtp")
    params = tmp_path / "p.yaml"
    params.write_text("parameters:\n  '*': 0.1\n  pelvis: 0.4\nweights:\n  grid_mm: 16\n"
                      "  texture_size: 64\n")
    out = tmp_path / "fe"
    assert main(["fat-edit", str(tmp_path / "character.vtp"), "--params", str(params),
                 "--out", str(out)]) == 0
    record = json.loads((out / "result.json").read_text())
    assert record["reference"] == ref.name and "pelvis" in record["handles"]
    assert load_fatmap(out / "fatmap.npz").reference == ref.name
    skin = load_surface(out / "skin_thickness.vtp")
    # the registered skin lies on the character's
    assert np.abs(skin.points_ras_mm - moved.points_ras_mm).max() < 15.0
    assert float(np.median(skin.point_data["thickness_mm"])) > 0
