"""The command line: thin, calls the library, writes complete outputs or none."""

import json

import nibabel as nib
import numpy as np
import pytest

from mri_anatomy.cli import main
from mri_anatomy.io import load_labels, load_volume


def test_phantom_command_writes_scan_labels_truth_and_provenance(tmp_path, capsys):
    out = tmp_path / "subj"
    rc = main(["phantom", "--out", str(out), "--no-meshes", "--shape", "40,32,24",
               "--region", "abdomen", "--contrast", "dixon", "--set", "fat_mm=9",
               "--axcodes", "LPS", "--seed", "3"])
    assert rc == 0
    record = json.loads((out / "result.json").read_text())
    assert record["kind"] == "phantom" and record["phantom"]["fat_mm"] == 9
    assert record["scan"]["contrast"] == "dixon"
    assert record["provenance"]["versions"]["nibabel"] == nib.__version__
    assert record["provenance"]["command"][:2] == ["mri-anatomy", "phantom"]
    fat = load_volume(out / "fat.nii.gz")
    labels = load_labels(out / "labels.nii.gz")
    thickness = load_volume(out / "thickness_mm.nii.gz")
    assert fat.axcodes == ("L", "P", "S") and fat.shape == (40, 32, 24)
    np.testing.assert_allclose(labels.affine, fat.affine, atol=1e-5)
    assert labels.names[1] == "skin"
    skin = labels.data == 1
    assert skin.any() and np.all(thickness.data[skin] > 0)
    assert record["truth"]["fat_thickness_at_skin_mm"]["median"] == pytest.approx(
        float(np.median(thickness.data[skin])), rel=1e-5)


@pytest.mark.slow
def test_phantom_command_with_meshes_writes_a_reference_manifest(tmp_path):
    import yaml

    out = tmp_path / "ref"
    assert main(["phantom", "--out", str(out), "--shape", "24,16,24", "--mesh-step", "4"]) == 0
    manifest = yaml.safe_load((out / "reference.yaml").read_text())
    names = {s["name"]: s for s in manifest["structures"]}
    assert manifest["units"] == "mm" and manifest["frame"] == "RAS"
    for s in manifest["structures"]:
        assert (out / s["file"]).exists(), s["file"]
        if s["mirror"]:
            assert names[s["mirror"]]["mirror"] == s["name"]
            assert {s["side"], names[s["mirror"]]["side"]} == {"left", "right"}
    assert names["sacrum"]["axial"] and names["vertebrae_L3"]["axial"]
    assert not names["femur_left"]["axial"]
    assert (out / "meshes" / "skin.vtp").exists()


def test_bad_arguments_exit_2_with_a_message_naming_the_parameter(tmp_path, capsys):
    assert main(["phantom", "--out", str(tmp_path / "x"), "--set", "fat_mm=-3"]) == 2
    assert "fat_mm" in capsys.readouterr().err
    assert main(["phantom", "--out", str(tmp_path / "x"), "--region", "knee"]) == 2
    assert "region" in capsys.readouterr().err
    assert not (tmp_path / "x" / "result.json").exists()
    with pytest.raises(SystemExit):
        main(["phantom", "--out", str(tmp_path / "x"), "--shape", "1,2"])


@pytest.mark.slow
def test_demo_writes_a_figure_and_its_record(tmp_path, capsys):
    from PIL import Image

    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--shape", "72,48,60", "--profile"]) == 0
    # --profile: every stage of the demo, its own (the phantom, the figures...) and the chain's
    lines = capsys.readouterr().out.splitlines()
    head = next(i for i, line in enumerate(lines) if line.split()[:2] == ["stage", "seconds"])
    rows = [line.split()[0] for line in lines[head + 1:]]
    assert rows[:3] == ["phantom", "reference", "segment"], rows
    assert rows[rows.index("total") - 2:rows.index("total")] == ["figures", "write"], rows
    assert {"register", "transfer", "labels"} <= set(rows), rows
    img = np.asarray(Image.open(out / "demo_slices.png").convert("RGB"))
    assert img.shape[0] > 400 and img.shape[1] > 800
    # not blank: the scan shows grey levels and the contours bright colours
    assert img.std() > 20
    record = json.loads((out / "result.json").read_text())
    assert record["kind"] == "demo" and record["provenance"]["step"] == "demo"
    assert {"phantom_s", "reference_s", "segment_s", "figures_s"} <= set(record["timings"])
    assert load_labels(out / "labels.nii.gz").shape == (72, 48, 60)
    # the transferred anatomy lands on the subject's true structures
    dice = record["transfer_vs_truth"]["dice_vs_truth"]
    assert {"liver", "kidney_left", "vertebrae_L3", "sacrum"} <= set(dice)
    assert np.median(list(dice.values())) > 0.4, dice
    # the subcutaneous fat its labels hold, on 10 x 10 x 13 mm voxels (with the skin's
    # voxels whose centre the image puts under the skin: 0.78; the segmentation's alone 0.44)
    assert record["fat_thickness_vs_truth"]["subcutaneous_fat_dice"] > 0.7
    for name in ("result/transfer_slices.png", "result/fatmap_slices.png", "comparison.png"):
        assert (out / name).stat().st_size > 10_000, name


def test_sample_configs_load_and_round_trip(tmp_path):
    """Every sample config loads into the parameter dataclasses and survives a round trip."""
    from pathlib import Path

    from mri_anatomy.config import dump_config
    from mri_anatomy.phantom import load_phantom_config

    configs = sorted((Path(__file__).parents[1] / "sample_configs").glob("phantom_*.yaml"))
    assert len(configs) >= 3
    for path in configs:
        params, scan = load_phantom_config(path)
        again = tmp_path / path.name
        again.write_text(dump_config({"phantom": params, "scan": scan}))
        assert load_phantom_config(again) == (params, scan), path.name


@pytest.mark.parametrize("text, message", [
    ("phantom: {fat_mm: thick}", "fat_mm must be a number"),
    ("phantom: {fatness: 3}", "unknown key"),
    ("phantom: {fat_mm: 3, fat_mm: 4}", "given twice"),
    ("scan: {shape: [0, 2, 2]}", "shape"),
    ("phantom: {preset: lean}\nsegment: {}", "unknown section"),
    ("- a\n- b", "mapping of sections"),
    ("phantom: [1, 2", "not valid YAML"),
])
def test_bad_configs_name_the_file_and_the_key(tmp_path, text, message, capsys):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    assert main(["phantom", "--out", str(tmp_path / "o"), "--config", str(path)]) == 2
    err = capsys.readouterr().err
    assert "bad.yaml" in err and message in err


def test_a_phantom_folder_records_the_parameters_that_remake_it(tmp_path):
    first, again = tmp_path / "a", tmp_path / "b"
    assert main(["phantom", "--out", str(first), "--no-meshes", "--shape", "24,20,12",
                 "--preset", "gynoid", "--set", "fat_mm=5", "--contrast", "ct",
                 "--seed", "4"]) == 0
    assert main(["phantom", "--out", str(again), "--no-meshes", "--config",
                 str(first / "params.yaml")]) == 0
    assert (again / "params.yaml").read_text() == (first / "params.yaml").read_text()
    assert (again / "ct.nii.gz").read_bytes() == (first / "ct.nii.gz").read_bytes()


def test_config_with_flag_overrides(tmp_path):
    from pathlib import Path

    config = Path(__file__).parents[1] / "sample_configs" / "phantom_gynoid_dixon.yaml"
    out = tmp_path / "g"
    assert main(["phantom", "--out", str(out), "--config", str(config), "--no-meshes",
                 "--shape", "24,20,12", "--set", "fat_mm=4"]) == 0
    record = json.loads((out / "result.json").read_text())
    assert record["phantom"]["fat_pattern"] == "gynoid" and record["phantom"]["fat_mm"] == 4
    assert record["scan"]["shape"] == [24, 20, 12] and record["scan"]["contrast"] == "dixon"


def _ct_scan(tmp_path, preset: str, slices: int):
    """A small CT phantom of the abdomen (4 mm voxels) saved as NIfTI: (subject, path)."""
    from mri_anatomy.io import save_volume
    from mri_anatomy.phantom import PhantomParams, ScanParams, make_subject

    subject = make_subject(PhantomParams.preset(preset, arms=False),
                           ScanParams(contrast="ct", shape=(110, 80, slices),
                                      spacing_mm=(4.0, 4.0, 4.0 if slices > 12 else 6.0),
                                      region="abdomen"))
    scan = tmp_path / "ct.nii.gz"
    save_volume(subject.image, scan)
    return subject, scan


def test_fatmap_command_writes_labels_thickness_table_figure_and_record(tmp_path, capsys):
    import csv

    subject, scan = _ct_scan(tmp_path, "android", 12)
    out = tmp_path / "fm"
    assert main(["fatmap", str(scan), "--out", str(out), "--contrast", "ct"]) == 0
    assert "skin voxels with fat" in capsys.readouterr().out
    record = json.loads((out / "result.json").read_text())
    assert record["kind"] == "fatmap"
    assert record["provenance"]["inputs"][0]["sha256"]
    assert set(record["summary"]["by_side"]) == {"anterior", "posterior", "left", "right"}
    android_belly = record["summary"]["by_side"]["anterior"]["median_mm"]
    assert android_belly > record["summary"]["by_side"]["posterior"]["median_mm"]
    thickness = load_volume(out / "thickness_mm.nii.gz")
    np.testing.assert_allclose(thickness.affine, subject.image.affine, atol=1e-5)
    labels = load_labels(out / "tissue_labels.nii.gz")
    assert labels.names[2] == "subcutaneous_fat"
    with open(out / "skin_thickness.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == int((labels.data == 1).sum())
    row = rows[len(rows) // 2]
    ijk = (int(row["i"]), int(row["j"]), int(row["k"]))
    np.testing.assert_allclose([float(row[c]) for c in ("x_mm", "y_mm", "z_mm")],
                               thickness.ijk_to_ras(ijk), atol=0.01)
    assert float(row["thickness_mm"]) == pytest.approx(float(thickness.data[ijk]), abs=1e-3)
    assert (out / "fatmap_slices.png").stat().st_size > 10000


def test_fatmap_command_rejects_bad_input(tmp_path, capsys):
    bad = tmp_path / "scan.nii.gz"
    bad.write_text("not an image")
    assert main(["fatmap", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "scan.nii.gz" in capsys.readouterr().err
    assert main(["fatmap", str(tmp_path / "missing.nii"), "--out", str(tmp_path / "o")]) == 2
    assert not (tmp_path / "o" / "result.json").exists()


def test_fatmap_with_a_reference_writes_the_texture(tmp_path, capsys):
    """``--reference phantom``: the built-in reference skin registered onto the scan's, the
    fat map in its (u,v) space. The phantom's scanner frame is the reference's (L4 at the
    origin), so a config gives the identity as the hand-made starting transform."""
    import csv

    from mri_anatomy.io import load_fatmap

    subject, scan = _ct_scan(tmp_path, "android", 40)
    config = tmp_path / "register.yaml"
    config.write_text("register:\n  init: transform\n  transform: [1,0,0,0, 0,1,0,0, 0,0,1,0, "
                      "0,0,0,1]\nfatmap:\n  texture_size: 128\n")
    out = tmp_path / "fm"
    assert main(["fatmap", str(scan), "--out", str(out), "--contrast", "ct",
                 "--reference", "phantom", "--config", str(config)]) == 0
    assert "registered phantom" in capsys.readouterr().out
    record = json.loads((out / "result.json").read_text())
    reg = record["diagnostics"]["registration"]
    assert reg["init"] == "transform" and reg["mean_distance_mm"] < 2.0
    fm = load_fatmap(out / "fatmap.npz")
    assert fm.shape == (128, 128) and fm.reference == "phantom (lean)"
    assert fm.provenance["atlas"] == "segment"
    with open(out / "skin_thickness.csv") as f:
        rows = list(csv.DictReader(f))
    uv = np.array([[float(r["u"]), float(r["v"])] for r in rows])
    thickness = np.array([float(r["thickness_mm"]) for r in rows])
    assert uv.min() >= 0 and uv.max() <= 1
    # the texture agrees with the table it was baked from
    assert np.median(np.abs(fm.sample(uv) - thickness)) < 1.5
    for name in ("fatmap.png", "subject_skin.vtp", "registered_skin.vtp"):
        assert (out / name).stat().st_size > 10_000, name


@pytest.mark.slow
def test_transfer_command_on_a_scan_then_on_its_skin_mesh(tmp_path, capsys):
    """``transfer`` into a CT phantom (its fat map measured), with a small saved reference;
    then into the subject's skin mesh with the fat map the first run wrote."""
    from mri_anatomy.io import save_reference
    from mri_anatomy.reference import phantom_reference

    names = ["vertebrae_L3", "vertebrae_L4", "kidney_left", "kidney_right"]
    reference = phantom_reference(structures=names, step_mm=3.0)
    ref_dir = save_reference(reference, tmp_path / "reference")
    subject, scan = _ct_scan(tmp_path, "gynoid", 40)
    config = tmp_path / "c.yaml"
    config.write_text("register:\n  init: identity\nfatmap:\n  texture_size: 128\n"
                      "transfer:\n  grid_mm: 5.0\nrefine:\n  method: organs\n")
    # the subject's own L3 as a constraint: a label map of it and a map naming it
    from mri_anatomy.io import save_volume
    from mri_anatomy.mesh_ops import voxelize
    from mri_anatomy.phantom import structure_mesh
    from mri_anatomy.volume import LabelVolume

    l3 = voxelize(structure_mesh(subject.body, "vertebrae_L3", step_mm=2.0),
                  subject.image.affine, subject.image.shape, centres=True)
    seg = save_volume(LabelVolume(l3.astype(np.int16) * 29, subject.image.affine,
                                  {29: "vertebrae_L3"}), tmp_path / "seg.nii.gz")
    seg_map = tmp_path / "held.yaml"
    seg_map.write_text("structures:\n  vertebrae_L3: [29]\n")
    out = tmp_path / "tr"
    # a label map without its name map is refused before any work
    assert main(["transfer", str(scan), "--reference", str(ref_dir), "--constraints", str(seg),
                 "--out", str(out)]) == 2
    assert "--constraints-map" in capsys.readouterr().err and not out.exists()
    assert main(["transfer", str(scan), "--reference", str(ref_dir), "--contrast", "ct",
                 "--config", str(config), "--constraints", str(seg), "--constraints-map",
                 str(seg_map), "--out", str(out)]) == 0
    said = capsys.readouterr().out
    assert "voxels with Jacobian <= 0" in said and "refinement: kidney_" in said
    assert "constraint vertebrae_L3: fitted to labels [29]" in said
    record = json.loads((out / "result.json").read_text())
    assert record["kind"] == "transfer" and sorted(record["structures"]) == sorted(names)
    assert record["diagnostics"]["transfer"]["foldovers"]["nonpositive_voxels"] == 0
    # the constrained L3 fitted onto its label instead of an affine; L4, on a CT, onto the
    # scan's own bone (found: auto)
    held = record["diagnostics"]["constraints"]["structures"]
    assert held["vertebrae_L3"]["origin"] == "labels"
    assert held["vertebrae_L3"]["residual_mm"] < 2.0 and held["vertebrae_L3"]["coverage"] > 0.9
    assert held["vertebrae_L4"]["origin"] == "scan bone"
    assert not {"vertebrae_L3", "vertebrae_L4"} & set(record["bone_affines"])
    assert {str(seg), str(seg_map)} <= {i["path"] for i in record["provenance"]["inputs"]}
    refinement = record["diagnostics"]["refinement"]        # the organs, refined by the scan
    assert refinement["applied"], refinement
    assert set(refinement["translations_mm"]) == {"kidney_left", "kidney_right"}
    labels = load_labels(out / "transferred_labels.nii.gz")
    np.testing.assert_allclose(labels.affine, subject.image.affine, atol=1e-5)
    assert set(labels.names.values()) == {"background", *names}
    ctbl = (out / "transferred_labels.ctbl").read_text().splitlines()
    assert len(ctbl) == 1 + len(names) and "kidney_left" in "".join(ctbl)
    for name in names:
        assert (out / "meshes" / f"{name}.vtp").exists() and (out / "meshes" / f"{name}.ply").exists()
    # the same subject as a skin mesh with the measured fat map
    out2 = tmp_path / "tr_mesh"
    assert main(["transfer", str(out / "subject_skin.vtp"), "--reference", str(ref_dir),
                 "--fatmap", str(out / "fatmap.npz"), "--config", str(config),
                 "--out", str(out2)]) == 0
    record2 = json.loads((out2 / "result.json").read_text())
    assert sorted(record2["structures"]) == sorted(names) and not (out2 / "transferred_labels.nii.gz").exists()
    assert "refinement" not in record2["diagnostics"]         # a skin mesh has no image
    # a mesh target without a fat map is refused, naming the file
    capsys.readouterr()
    assert main(["transfer", str(out / "subject_skin.vtp"), "--reference", str(ref_dir),
                 "--out", str(tmp_path / "x")]) == 2
    assert "subject_skin.vtp" in capsys.readouterr().err
