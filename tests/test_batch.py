"""Cohorts on a local dask cluster of two workers: phantom subjects in a BIDS dataset with one
corrupt scan among them; a rerun skips what is complete; a batch killed mid-way resumes."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mri_anatomy.batch import read_cohort
from mri_anatomy.cli import main
from mri_anatomy.errors import InputError
from mri_anatomy.io import save_volume
from mri_anatomy.phantom import PhantomParams, ScanParams, make_subject


@pytest.fixture(scope="module")
def bids(tmp_path_factory):
    root = tmp_path_factory.mktemp("bids")
    (root / "dataset_description.json").write_text(json.dumps({"Name": "phantoms",
                                                               "BIDSVersion": "1.9.0"}))
    for i, preset in enumerate(("android", "gynoid", "obese"), start=1):
        subject = make_subject(PhantomParams.preset(preset, arms=False),
                               ScanParams(contrast="t1", shape=(64, 48, 30),
                                          spacing_mm=(6.0, 6.0, 8.0), region="abdomen",
                                          seed=i))
        save_volume(subject.image, root / f"sub-0{i}" / "anat" / f"sub-0{i}_T1w.nii.gz")
    bad = root / "sub-04" / "anat" / "sub-04_T1w.nii.gz"
    bad.parent.mkdir(parents=True)
    good = (root / "sub-01" / "anat" / "sub-01_T1w.nii.gz").read_bytes()
    bad.write_bytes(good[: len(good) // 3])               # a truncated download
    return root


def summary(folder: Path) -> dict:
    with open(folder / "summary.tsv") as f:
        return {r["subject"]: r for r in csv.DictReader(f, delimiter="\t")}


def test_a_bad_scan_fails_alone_and_a_rerun_skips_the_complete(bids, tmp_path):
    out = tmp_path / "derivatives"
    assert main(["batch", str(bids), "--out", str(out), "--workers", "2"]) == 1
    rows = summary(out)
    assert set(rows) == {"01", "02", "03", "04"}
    assert [rows[s]["status"] for s in ("01", "02", "03")] == ["ok"] * 3
    assert rows["04"]["status"] == "failed" and "sub-04_T1w.nii.gz" in rows["04"]["error"]
    assert float(rows["03"]["median_mm"]) > float(rows["01"]["median_mm"])   # obese > android
    for s in ("01", "02", "03"):
        assert (out / f"sub-{s}" / "anat" / "result.json").exists()
    assert not (out / "sub-04" / "anat").exists()
    description = json.loads((out / "dataset_description.json").read_text())
    assert description["DatasetType"] == "derivative"
    stamp = (out / "sub-01" / "anat" / "result.json").stat().st_mtime_ns
    assert main(["batch", str(bids), "--out", str(out), "--workers", "2"]) == 1
    rows = summary(out)
    assert [rows[s]["status"] for s in ("01", "02", "03")] == ["skipped"] * 3
    assert (out / "sub-01" / "anat" / "result.json").stat().st_mtime_ns == stamp


def test_a_killed_batch_resumes(bids, tmp_path):
    out = tmp_path / "derivatives"
    proc = subprocess.Popen([sys.executable, "-m", "mri_anatomy.cli", "batch", str(bids),
                             "--out", str(out), "--workers", "1"], start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 300
        while time.time() < deadline and not list(out.glob("sub-*/anat/result.json")):
            time.sleep(0.2)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    done = sorted(p.parts[-3] for p in out.glob("sub-*/anat/result.json"))
    assert 1 <= len(done) < 3, done                       # killed mid-way
    assert main(["batch", str(bids), "--out", str(out), "--workers", "2"]) == 1
    rows = summary(out)
    for s in ("01", "02", "03"):
        expected = "skipped" if f"sub-{s}" in done else "ok"
        assert rows[s]["status"] == expected, (s, rows[s])
    assert not list(out.glob("sub-*/.anat.*"))            # nothing half-written is left


def test_ctrl_c_ends_in_one_line_and_the_summary_holds_every_subject(bids, tmp_path):
    """SIGINT to the whole process group, as a terminal's Ctrl-C sends it, once a subject is
    done: exit 130, one line and no traceback (the workers ignore it), and every subject in
    the summary: those finished as ok (collected or found complete on disk), the rest as
    interrupted; a rerun finishes them."""
    out = tmp_path / "derivatives"
    proc = subprocess.Popen([sys.executable, "-m", "mri_anatomy.cli", "batch", str(bids),
                             "--out", str(out), "--workers", "1"], start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            # as from a terminal: a test run in the background (a shell's
                            # `&`) passes SIGINT on ignored
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.time() + 300
        while time.time() < deadline and not list(out.glob("sub-*/anat/result.json")):
            time.sleep(0.2)
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "mri-anatomy batch: interrupted; the subjects " \
        "finished are in" in err
    rows = summary(out)
    assert set(rows) == {"01", "02", "03", "04"}
    done = {p.parts[-3].removeprefix("sub-") for p in out.glob("sub-*/anat/result.json")}
    assert done and all(rows[s]["status"] == "ok" for s in done)
    assert all(rows[s]["status"] in ("interrupted", "failed") for s in set(rows) - done)
    assert main(["batch", str(bids), "--out", str(out), "--workers", "2"]) == 1
    rows = summary(out)
    assert all(rows[s]["status"] in ("ok", "skipped") for s in ("01", "02", "03"))


def test_manifests(tmp_path, bids):
    m = tmp_path / "cohort.csv"
    m.write_text(f"subject,scan,contrast\nA1,{bids}/sub-01/anat/sub-01_T1w.nii.gz,t1\n"
                 f"B2,{bids}/sub-02/anat/sub-02_T1w.nii.gz,\n")
    subjects = read_cohort(m)
    assert [s.subject for s in subjects] == ["A1", "B2"]
    assert subjects[1].contrast == "t1" and subjects[0].folder == "sub-A1/anat"
    for text, message in [("id,path\nA,x.nii\n", "header"),
                          ("subject,scan\nA_1,x.nii\n", "letters"),
                          ("subject,scan,contrast\nA,x.nii,pet\n", "contrast"),
                          ("subject,scan\nA,x.nii\nA,y.nii\n", "twice"),
                          ("subject,scan\n", "has its header but no subjects")]:
        m.write_text(text)
        with pytest.raises(InputError, match=message):
            read_cohort(m)
    with pytest.raises(InputError, match="no BIDS scans"):
        read_cohort(tmp_path)


@pytest.mark.data
def test_real_scans_in_a_manifest(tmp_path):
    from .conftest import data_path

    ct = data_path("scans", "ct_abdomen_small", "ct.nii.gz")
    mr = data_path("scans", "mr_lumbar_partial_fov", "mr.nii.gz")
    manifest = tmp_path / "real.csv"
    manifest.write_text(f"subject,scan,contrast\nctabdomen,{ct},ct\nmrlumbar,{mr},fat\n")
    out = tmp_path / "derivatives"
    assert main(["batch", str(manifest), "--out", str(out), "--workers", "2"]) == 0
    rows = summary(out)
    assert rows["ctabdomen"]["status"] == rows["mrlumbar"]["status"] == "ok"
    assert 2.0 < float(rows["mrlumbar"]["median_mm"]) < 60.0
    assert (out / "sub-ctabdomen" / "anat" / "thickness_mm.nii.gz").exists()


@pytest.mark.slow
def test_batch_transfers_and_validates_against_labels_on_another_grid(tmp_path):
    """--transfer with a manifest's labels: each subject's transfer is compared with labels
    stored on another grid (LPS, twice the slice spacing, cropped) as with the scan's own;
    labels of another place fail their subject, naming the file; a subject with constraint
    labels holds the structures the constraints map names."""
    import numpy as np

    from mri_anatomy.io import load_labels, load_result, save_labels, save_reference
    from mri_anatomy.reference import phantom_reference
    from mri_anatomy.validate import compare
    from mri_anatomy.volume import LabelVolume, reorient

    names = ["vertebrae_L3", "vertebrae_L4", "kidney_left", "kidney_right"]
    ref_dir = save_reference(phantom_reference(structures=names, step_mm=3.0),
                             tmp_path / "reference")
    rows = ["subject,scan,contrast,labels,constraints"]
    for i, preset in enumerate(("gynoid", "obese", "android"), start=1):
        subject = make_subject(PhantomParams.preset(preset, arms=False),
                               ScanParams(contrast="ct", shape=(110, 80, 40),
                                          spacing_mm=(4.0, 4.0, 4.0), region="abdomen", seed=i))
        save_volume(subject.image, tmp_path / f"s{i}.nii.gz")
        save_labels(subject.labels, tmp_path / f"s{i}_same.nii.gz")
        other = reorient(subject.labels, "LPS")
        affine = other.affine @ np.diag([1.0, 1.0, 2.0, 1.0])
        affine[:3, 3] = other.affine[:3, :3] @ [5, 5, 0] + other.affine[:3, 3]
        other = LabelVolume(other.data[5:-5, 5:-5, ::2], affine, other.names)
        if i == 3:  # someone else's labels: a metre away
            other = LabelVolume(other.data, other.affine + np.diag([0, 0, 0, 0])
                                + np.pad(np.array([[0], [0], [1000.0]]), ((0, 1), (3, 0))),
                                other.names)
        save_labels(other, tmp_path / f"s{i}_labels.nii.gz")
        rows.append(f"{i:02d},s{i}.nii.gz,ct,s{i}_labels.nii.gz,"
                    + ("s2_same.nii.gz" if i == 2 else ""))
    manifest = tmp_path / "cohort.csv"
    manifest.write_text("\n".join(rows) + "\n")
    name_map = tmp_path / "map.yaml"
    name_map.write_text("structures:\n" + "".join(f"  {n}: [{n}]\n" for n in names))
    config = tmp_path / "c.yaml"
    config.write_text("register:\n  init: identity\nfatmap:\n  texture_size: 128\n"
                      "transfer:\n  grid_mm: 5.0\n")
    held_map = tmp_path / "held.yaml"
    held_map.write_text("structures:\n  vertebrae_L3: [vertebrae_L3]\n")
    out = tmp_path / "derivatives"
    args = ["batch", str(manifest), "--out", str(out), "--workers", "2", "--transfer",
            "--reference", str(ref_dir), "--map", str(name_map), "--config", str(config),
            "--constraints-map", str(held_map)]
    assert main(args) == 1
    rows = summary(out)
    assert rows["03"]["status"] == "failed" and "s3_labels.nii.gz" in rows["03"]["error"] \
        and "field of view" in rows["03"]["error"]
    assert not (out / "sub-03" / "anat").exists()
    for s in ("01", "02"):
        row = rows[s]
        assert row["status"] == "ok", row["error"]
        assert int(row["foldover_voxels"]) == 0 and float(row["registration_mm"]) < 3.0
        assert 0 <= float(row["eroded_folded_area"]) < 0.05
        assert 0 <= float(row["eroded_crossed"]) < 0.05
        assert float(row["mean_dice"]) > 0.5 and float(row["mean_assd_mm"]) < 8.0
        folder = out / f"sub-{s}" / "anat"
        # the same transfer against the labels on the scan's own grid: the same figures
        mean = compare(load_result(folder), tmp_path / f"s{int(s)}_same.nii.gz", name_map).mean
        assert abs(mean["dice"] - float(row["mean_dice"])) < 0.05
        assert abs(mean["assd_mm"] - float(row["mean_assd_mm"])) < 1.0
        assert load_labels(tmp_path / f"s{int(s)}_labels.nii.gz").shape != (110, 80, 40)
    record = json.loads((out / "sub-01" / "anat" / "result.json").read_text())
    assert record["kind"] == "transfer"
    # a CT's bones are held to its own bone; sub-02's L3 to its label
    origins = {f["origin"] for f in record["diagnostics"]["constraints"]["structures"].values()}
    assert origins == {"scan bone"}
    held = json.loads((out / "sub-02" / "anat" / "result.json").read_text())
    fit = held["diagnostics"]["constraints"]["structures"]["vertebrae_L3"]
    assert fit["residual_mm"] < 2.0 and fit["origin"] == "labels", fit
    assert "vertebrae_L3" not in held["bone_affines"]
    assert [Path(i["path"]).name for i in held["provenance"]["inputs"]] == \
        ["s2.nii.gz", "s2_same.nii.gz", "held.yaml"]
    assert record["provenance"]["parameters"]["transfer"]["grid_mm"] == 5.0  # as configured
    assert (out / "sub-01" / "validation" / "report.html").exists()
    # a rerun skips the two complete subjects (fat map, transfer and validation recorded)
    stamp = (out / "sub-01" / "anat" / "result.json").stat().st_mtime_ns
    assert main(args) == 1
    rows = summary(out)
    assert rows["01"]["status"] == rows["02"]["status"] == "skipped"
    assert (out / "sub-01" / "anat" / "result.json").stat().st_mtime_ns == stamp
    assert main(["batch", str(manifest), "--out", str(out), "--map", str(name_map)]) == 2
    assert main(["batch", str(manifest), "--out", str(out), "--constraints-map",
                 str(held_map)]) == 2


def test_a_subject_is_complete_for_the_same_scan_and_the_same_request(tmp_path):
    """A result counts as done when made from this scan (checksum) and asked for with these
    parameters (the grid left to the scan, or configured), a transfer when one is asked."""
    import dataclasses

    from mri_anatomy.batch import BatchParams, _result_done, _subject_params, run_subject
    from mri_anatomy.batch import BatchSubject
    from mri_anatomy.params import PipelineParams
    from mri_anatomy.provenance import checksum

    subject = make_subject(PhantomParams.preset("android", arms=False),
                           ScanParams(contrast="t1", shape=(48, 36, 20),
                                      spacing_mm=(8.0, 8.0, 10.0), region="abdomen"))
    scan = tmp_path / "s.nii.gz"
    save_volume(subject.image, scan)
    params = BatchParams(PipelineParams())
    who = BatchSubject("01", str(scan))
    row = run_subject(who, str(tmp_path / "d"), params)
    assert row["status"] == "ok", row["error"]
    folder = tmp_path / "d" / "sub-01" / "anat"
    requested = _subject_params(who, params)
    sha = checksum(scan)
    assert _result_done(folder, sha, requested, transfer=False)
    assert not _result_done(folder, "0" * 64, requested, transfer=False)      # another scan
    assert not _result_done(folder, sha, requested, transfer=True)            # not a transfer
    other = requested.updated({"transfer": {"grid_mm": 6.0}})
    assert not _result_done(folder, sha, other, transfer=False)               # another request
    assert run_subject(who, str(tmp_path / "d"), params)["status"] == "skipped"
    assert run_subject(who, str(tmp_path / "d"), dataclasses.replace(
        params, pipeline=other))["status"] == "ok"
