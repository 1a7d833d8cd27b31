"""The results format: a result folder written whole and read back as it was written; a rerun,
a failure, a killed run; folders that must not be written over; the recorded parameters that
reproduce a run; the command and the Python call giving the same result."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

import mri_anatomy as ma
from mri_anatomy.cli import main
from mri_anatomy.errors import InputError
from mri_anatomy.io import check_folder, save_reference, save_result
from mri_anatomy.phantom import PhantomParams, ScanParams, make_subject

#: whole transfers of phantoms: slow (deselect with -m 'not slow')
pytestmark = pytest.mark.slow

NAMES = ["vertebrae_L3", "kidney_left", "kidney_right"]
CONFIG = ("register:\n  init: identity\n  radii_mm: [80, 40]\n  iterations_per_radius: 3\n"
          "fatmap:\n  texture_size: 64\ntransfer:\n  repair_rounds: 1\n")


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    """A small CT phantom written as NIfTI, a small reference folder, a config, and the
    transfer run on them from Python."""
    root = tmp_path_factory.mktemp("results")
    subject = make_subject(PhantomParams.preset("android", arms=False),
                           ScanParams(contrast="ct", shape=(72, 52, 20),
                                      spacing_mm=(6.0, 6.0, 7.0), region="abdomen"))
    scan = root / "ct.nii.gz"
    ma.save_volume(subject.image, scan)
    reference = save_reference(ma.phantom_reference(structures=NAMES, step_mm=5.0),
                               root / "reference")
    config = root / "config.yaml"
    config.write_text(CONFIG)
    result = ma.run(ma.load_volume(scan), reference=ma.load_reference(reference),
                    params=ma.PipelineParams.from_file(config), contrast="ct")
    return root, subject, scan, reference, config, result


def test_a_result_reads_back_as_it_was_written(case, tmp_path):
    *_, result = case
    folder = save_result(result, tmp_path / "out", figures=ma.viz.result_figures(result))
    back = ma.load_result(folder)
    assert back.kind == result.kind == "transfer" and back.folder == folder
    assert back.params == result.params and back.requested == result.requested
    assert back.params.transfer.grid_mm is not None and result.requested.transfer.grid_mm is None
    np.testing.assert_array_equal(back.tissue_labels.data, result.tissue_labels.data)
    np.testing.assert_allclose(back.tissue_labels.affine, result.tissue_labels.affine, atol=1e-5)
    np.testing.assert_allclose(back.thickness.data, result.thickness.data, atol=1e-5)
    np.testing.assert_array_equal(back.skin_voxels.ijk, result.skin_voxels.ijk)
    np.testing.assert_allclose(back.skin_voxels.thickness_mm, result.skin_voxels.thickness_mm,
                               atol=1e-3)
    np.testing.assert_allclose(back.skin_voxels.uv, result.skin_voxels.uv, atol=1e-5)
    np.testing.assert_array_equal(back.skin_voxels.own_tree, result.skin_voxels.own_tree)
    np.testing.assert_array_equal(back.fatmap.texture_mm, result.fatmap.texture_mm)
    np.testing.assert_array_equal(back.transferred_labels.data, result.transferred_labels.data)
    for name, s in result.structures.items():
        b = back.structures[name]
        assert (b.tissue_class, b.side, b.mirror, b.axial) == (s.tissue_class, s.side, s.mirror,
                                                               s.axial)
        np.testing.assert_allclose(b.mesh.points_ras_mm, s.mesh.points_ras_mm, atol=1e-3)
    np.testing.assert_allclose(back.registered_skin.point_data["uv"],
                               result.registered_skin.point_data["uv"], atol=1e-6)
    np.testing.assert_allclose(back.eroded_skin.points_ras_mm, result.eroded_skin.points_ras_mm,
                               atol=1e-3)
    assert set(back.bone_affines) == set(result.bone_affines)
    for k, m in result.bone_affines.items():
        np.testing.assert_allclose(back.bone_affines[k], m, atol=1e-9)
    assert back.summary == json.loads(json.dumps(result.summary))
    assert back.diagnostics["transfer"]["foldovers"] == \
        json.loads(json.dumps(result.diagnostics["transfer"]["foldovers"]))
    assert back.forest is None and back.registration is None and back.scan is None
    # the record says what it holds, and every file it lists is there
    record = json.loads((folder / "result.json").read_text())
    assert record["format"] == "mri_anatomy.result/1" and record["kind"] == "transfer"
    for name in record["files"]:
        assert (folder / name).exists(), name
    # the transferred anatomy is itself a reference folder
    assert ma.load_reference(folder / "anatomy.yaml").names == result.anatomy.names


def test_a_rerun_replaces_the_folder_whole(case, tmp_path):
    *_, result = case
    out = save_result(result, tmp_path / "out")
    assert sorted(p.stem for p in (out / "meshes").glob("*.vtp")) == sorted(NAMES)
    one = ma.ReferenceAnatomy(result.anatomy.name, result.anatomy.skin,
                              (result.anatomy.structure("vertebrae_L3"),),
                              result.anatomy.sagittal_plane, surfaces=result.anatomy.surfaces)
    import dataclasses

    save_result(dataclasses.replace(result, anatomy=one, transferred_labels=None,
                                    bone_affines={}), out)
    assert sorted(p.name for p in (out / "meshes").iterdir()) == ["vertebrae_L3.ply",
                                                                  "vertebrae_L3.vtp"]
    assert not (out / "transferred_labels.nii.gz").exists()
    assert ma.load_result(out).anatomy.names == ["vertebrae_L3"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out.")]


def test_a_failed_write_leaves_the_earlier_result_as_it_was(case, tmp_path, monkeypatch):
    import mri_anatomy.io._results as results

    *_, result = case
    out = save_result(result, tmp_path / "out")
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}

    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(results, "save_fatmap", full_disk)
    with pytest.raises(OSError, match="No space left"):
        save_result(result, out)
    after = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before                               # the record included
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out.")]


def test_what_a_killed_run_left_is_cleaned_or_put_back(case, tmp_path):
    *_, result = case
    out = save_result(result, tmp_path / "out")
    record = (out / "result.json").read_bytes()
    # a run killed while building: its folder beside the target
    (tmp_path / ".out.partial-killed").mkdir()
    (tmp_path / ".out.partial-killed" / "thickness_mm.nii.gz").write_bytes(b"half")
    # a run killed between the swap's two renames: the earlier result waits under .old-*
    os.replace(out, tmp_path / ".out.old-killed")
    assert check_folder(out) == out
    assert (out / "result.json").read_bytes() == record
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_folders_that_must_not_be_written_over_are_refused(tmp_path, capsys):
    # the phantom's own folder holds the scan and its ground truth
    ph = tmp_path / "ph"
    assert main(["phantom", "--out", str(ph), "--no-meshes", "--shape", "40,32,16",
                 "--spacing", "8,8,10", "--region", "abdomen", "--contrast", "ct"]) == 0
    truth = {p.name: p.read_bytes() for p in ph.iterdir()}
    capsys.readouterr()
    assert main(["fatmap", str(ph / "ct.nii.gz"), "--contrast", "ct", "--out", str(ph)]) == 2
    assert "holds an input of this run" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in ph.iterdir()} == truth
    # a folder of someone else's files
    other = tmp_path / "photos"
    other.mkdir()
    (other / "holiday.jpg").write_bytes(b"jpeg")
    assert main(["fatmap", str(ph / "ct.nii.gz"), "--contrast", "ct", "--out", str(other)]) == 2
    assert "holds no result of mri_anatomy" in capsys.readouterr().err
    assert [p.name for p in other.iterdir()] == ["holiday.jpg"]
    # a file, and a folder under a file
    for out, message in ((other / "holiday.jpg", "exists and is not a folder"),
                         (other / "holiday.jpg" / "out", "lies under")):
        with pytest.raises(InputError, match=message):
            check_folder(out)


def test_the_recorded_parameters_reproduce_the_run(case, tmp_path):
    root, _, scan, reference, config, _ = case
    first, again = tmp_path / "first", tmp_path / "again"
    args = ["fatmap", str(scan), "--contrast", "ct", "--reference", str(reference)]
    assert main(args + ["--config", str(config), "--out", str(first)]) == 0
    assert main(args + ["--config", str(first / "params.yaml"), "--out", str(again)]) == 0
    assert (again / "params.yaml").read_text() == (first / "params.yaml").read_text()
    a, b = ma.load_result(first), ma.load_result(again)
    assert a.params == b.params and a.summary == b.summary
    np.testing.assert_array_equal(a.fatmap.texture_mm, b.fatmap.texture_mm)
    np.testing.assert_array_equal(a.thickness.data, b.thickness.data)


def test_the_command_and_the_python_call_give_the_same_result(case, tmp_path):
    root, _, scan, reference, config, result = case
    out = tmp_path / "tr"
    assert main(["transfer", str(scan), "--reference", str(reference), "--contrast", "ct",
                 "--config", str(config), "--out", str(out)]) == 0
    command = ma.load_result(out)
    assert command.params == result.params
    assert command.summary == json.loads(json.dumps(result.summary))
    for name, s in result.structures.items():
        np.testing.assert_allclose(command.structures[name].mesh.points_ras_mm,
                                   s.mesh.points_ras_mm, atol=1e-3)
    np.testing.assert_array_equal(command.transferred_labels.data, result.transferred_labels.data)
    assert (out / "transfer_slices.png").stat().st_size > 10_000
