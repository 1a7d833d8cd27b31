"""Scans that are not what they claim, and faults during a run: each gets one line that names
the file and the problem, the exit status says which (2 bad input, 1 a fault), no traceback is
printed, and an earlier result in the output folder is left as it was."""

from __future__ import annotations

import errno
import hashlib
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from mri_anatomy.cli import main
from mri_anatomy.io import save_volume
from mri_anatomy.phantom import PhantomParams, ScanParams, make_subject
from mri_anatomy.volume import Volume

SHAPE, SPACING = (96, 64, 40), (3.5, 3.5, 6.0)


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    """A small T1 and Dixon phantom abdomen, and an earlier fat map of the T1 in ``out``."""
    root = tmp_path_factory.mktemp("bad_inputs")
    lean = PhantomParams.preset("lean")
    for contrast in ("t1", "dixon"):
        subject = make_subject(lean, ScanParams(contrast=contrast, shape=SHAPE,
                                                spacing_mm=SPACING, region="abdomen"))
        for name, image in subject.images.items():
            save_volume(image, root / f"{name}.nii.gz")
    out = root / "out"
    assert main(["fatmap", str(root / "t1.nii.gz"), "--out", str(out)]) == 0
    return root, out


def _digest(folder):
    if not folder.exists():
        return {}
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.iterdir()) if p.is_file()}


def _run(capsys, args, out):
    """Exit status and stderr of a command writing to ``out``; the earlier result there
    checked intact."""
    before = _digest(out)
    capsys.readouterr()
    status = main([*args, "--out", str(out)])
    err = capsys.readouterr().err
    assert "Traceback" not in err
    if status != 0:
        assert _digest(out) == before
        lines = [line for line in err.splitlines() if "error" in line]
        assert len(lines) == 1, err
    return status, err


def _nifti(path, data, affine=np.diag([3.0, 3.0, 3.0, 1.0])):
    nib.Nifti1Image(np.asarray(data, np.float32), affine).to_filename(path)
    return path


@pytest.mark.parametrize("value, contrast", [(0.0, None), (1.0, None), (1.0, "fat"),
                                             (-1000.0, "ct")])
def test_a_constant_volume_is_refused(scans, capsys, tmp_path, value, contrast):
    root, out = scans
    scan = _nifti(tmp_path / "flat.nii.gz", np.full((40, 40, 30), value))
    status, err = _run(capsys, ["fatmap", str(scan)] + (["--contrast", contrast] if contrast
                                                        else []), out)
    assert status == 2
    assert f"flat.nii.gz: every voxel reads {value:g}: a constant image holds no body" in err


def test_noise_and_masks_are_refused(scans, capsys, tmp_path):
    root, out = scans
    noise = _nifti(tmp_path / "noise.nii.gz", np.random.default_rng(0).random((60, 60, 40)))
    status, err = _run(capsys, ["fatmap", str(noise)], out)
    assert status == 2 and "noise.nii.gz: looks like noise, not a scan" in err
    mask = np.zeros((60, 60, 40))
    mask[10:50, 15:45, :] = 1
    status, err = _run(capsys, ["fatmap", str(_nifti(tmp_path / "mask.nii.gz", mask))], out)
    assert status == 2 and "mask.nii.gz: holds only the values 0, 1: it is a label map" in err


def test_a_body_too_small_is_refused(scans, capsys, tmp_path):
    """The phantom's own scan with its voxels written as 0.1 mm: a body 3 cm wide."""
    root, out = scans
    img = nib.load(root / "t1.nii.gz")
    tiny = _nifti(tmp_path / "tiny.nii.gz", np.asarray(img.dataobj), np.diag([0.1] * 3 + [1]))
    status, err = _run(capsys, ["fatmap", str(tiny)], out)
    assert status == 2 and "tiny.nii.gz: the body found is only" in err
    assert "too small for a human body" in err


def test_absent_geometry_is_refused(scans, capsys, tmp_path):
    root, out = scans
    img = nib.Nifti1Image(np.asarray(nib.load(root / "t1.nii.gz").dataobj), None)
    img.header["pixdim"][1:4] = 0
    img.header.set_qform(None, code=0)
    img.header.set_sform(None, code=0)
    img.to_filename(tmp_path / "nogeom.nii.gz")
    status, err = _run(capsys, ["fatmap", str(tmp_path / "nogeom.nii.gz")], out)
    assert status == 2
    assert "nogeom.nii.gz: its voxel sizes (pixdim 0, 0, 0) are not given" in err
    assert "pixdim[1,2,3] should be non-zero" not in err      # nibabel's log stays quiet


@pytest.mark.parametrize("suffix", [".nii", ".nii.gz"])
def test_a_header_claiming_more_voxels_than_the_file_holds_is_refused_from_its_size(
        capsys, tmp_path, suffix, scans):
    """Refused from the file's size (the gzip trailer's for .nii.gz), before the 3.8 GiB the
    header claims are allocated."""
    import gzip
    import resource

    root, out = scans
    header = nib.Nifti1Image(np.zeros((2, 2, 2), np.float32), np.eye(4)).header
    header.set_data_shape((1000, 1000, 1000))
    raw = header.binaryblock + b"\0" * 4 + bytes(100_000)
    path = tmp_path / f"claims{suffix}"
    path.write_bytes(gzip.compress(raw) if suffix == ".nii.gz" else raw)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    status, err = _run(capsys, ["fatmap", str(path)], out)
    assert status == 2 and f"claims{suffix}: is truncated: its header says 1000x1000x1000" in err
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - peak < 500_000   # kB


def test_nan_voxels_are_refused_with_where_and_the_fix(scans, capsys, tmp_path):
    root, out = scans
    img = nib.load(root / "t1.nii.gz")
    data = np.asarray(img.dataobj, np.float32).copy()
    data[data < np.percentile(data, 5)] = np.nan        # outside the body, as some tools do
    scan = _nifti(tmp_path / "nan.nii.gz", data, img.affine)
    status, err = _run(capsys, ["fatmap", str(scan)], out)
    assert status == 2 and "nan.nii.gz: " in err and "are NaN or infinite, within i " in err
    assert "--nan-as-background" in err
    status, err = _run(capsys, ["fatmap", str(scan), "--nan-as-background"], tmp_path / "ok")
    assert status == 0


def test_dixon_images_swapped_are_refused(scans, capsys):
    root, out = scans
    fat, water = root / "fat.nii.gz", root / "water.nii.gz"
    status, err = _run(capsys, ["fatmap", str(water), "--water", str(fat)], out)
    assert status == 2 and "water.nii.gz: the fat image reads brighter than the water image" \
        in err and "fat and water look swapped" in err
    status, err = _run(capsys, ["fatmap", str(fat), "--water", str(water)], out.parent / "dx")
    assert status == 0


@pytest.mark.parametrize("bias", [True, False])
def test_a_single_slice_gives_a_two_dimensional_fat_map(scans, capsys, tmp_path, bias):
    """One axial slice of the phantom: its skin has the fat the same slice has in the 3-D
    scan's fat map (N4 corrects it in 2-D; the cut faces above and below get no skin)."""
    import json

    root, out = scans
    img = nib.load(root / "t1.nii.gz")
    k = SHAPE[2] // 2
    scan = _nifti(tmp_path / "slice.nii.gz", np.asarray(img.dataobj)[:, :, k:k + 1],
                  img.affine @ np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, k], [0, 0, 0, 1]]))
    status, err = _run(capsys, ["fatmap", str(scan)] + ([] if bias else
                                                        ["--no-bias-correction"]),
                       tmp_path / "slice")
    assert status == 0 and "the scan is 1 voxel(s) thick" in err
    record = json.loads((tmp_path / "slice" / "result.json").read_text())["summary"]
    whole = json.loads((out / "result.json").read_text())["summary"]
    assert record["skin_voxels_with_fat"] >= 0.95 * record["skin_voxels"] > 0
    assert abs(record["overall"]["median_mm"] - whole["overall"]["median_mm"]) < 0.25 * \
        whole["overall"]["median_mm"]


def test_a_fault_during_the_run_is_one_line_and_debug_shows_it(scans, capsys, monkeypatch):
    import mri_anatomy.pipeline as pipeline

    root, out = scans

    def broken(*args, **kwargs):
        raise RuntimeError("ITK ERROR: something\n   deep inside")

    monkeypatch.setattr(pipeline, "thickness_forest", broken)
    status, err = _run(capsys, ["fatmap", str(root / "t1.nii.gz")], out)
    assert status == 1
    assert "internal error: RuntimeError: ITK ERROR: something deep inside (rerun with " \
           "--debug" in err
    with pytest.raises(RuntimeError, match="deep inside"):
        main(["fatmap", str(root / "t1.nii.gz"), "--out", str(out), "--debug"])


def test_ctrl_c_is_one_line_and_leaves_the_earlier_result(scans, capsys, monkeypatch):
    import mri_anatomy.pipeline as pipeline

    root, out = scans

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(pipeline, "thickness_forest", interrupted)
    before = _digest(out)
    assert main(["fatmap", str(root / "t1.nii.gz"), "--out", str(out)]) == 130
    err = capsys.readouterr().err
    assert err.strip() == ("mri-anatomy fatmap: interrupted; no result was written (an earlier "
                           "one is left as it was)")
    assert _digest(out) == before


@pytest.mark.parametrize("where", ["file", "under a file"])
def test_an_output_that_is_a_file_is_refused_before_any_work(scans, capsys, tmp_path,
                                                             monkeypatch, where):
    import mri_anatomy.pipeline as pipeline

    root, _ = scans
    existing = tmp_path / "notes.txt"
    existing.write_text("mine")
    out = existing if where == "file" else existing / "out"
    monkeypatch.setattr(pipeline, "segment", None)        # no work may start
    assert main(["fatmap", str(root / "t1.nii.gz"), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert ("exists and is not a folder" if where == "file" else "which is a file") in err
    assert "notes.txt" in err and existing.read_text() == "mine"


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EROFS])
def test_a_full_disk_while_writing_leaves_the_earlier_result(scans, capsys, monkeypatch, code):
    import os

    import mri_anatomy.io._records as records

    root, out = scans

    def full(path, *args, **kwargs):
        raise OSError(code, os.strerror(code), str(path))

    monkeypatch.setattr(records, "write_json", full)
    status, err = _run(capsys, ["fatmap", str(root / "t1.nii.gz")], out)
    assert status == 1 and "error: cannot write " in err and "result.json" in err
    assert os.strerror(code) in err and "no result was written" in err
    assert not [p for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.")]


def test_texture_size_and_config_values_name_their_source(scans, capsys, tmp_path):
    root, out = scans
    for size in ("0", "-5"):
        status, err = _run(capsys, ["fatmap", str(root / "t1.nii.gz"), "--texture-size", size,
                                    "--reference", "phantom"], out)
        assert status == 2 and f"texture_size must be 2 to 8192 texels, got {size}" in err
    config = tmp_path / "big.yaml"
    config.write_text("fatmap:\n  texture_size: big\n")
    status, err = _run(capsys, ["fatmap", str(root / "t1.nii.gz"), "--config", str(config)], out)
    assert status == 2 and "big.yaml: section 'fatmap': texture_size must be a whole number" in err


def test_a_contrast_the_image_cannot_be_is_refused(scans, capsys):
    root, out = scans
    status, err = _run(capsys, ["fatmap", str(root / "t1.nii.gz"), "--contrast", "ct"], out)
    assert status == 2 and "t1.nii.gz: --contrast ct was given, but its lowest value is" in err
    t1 = np.asarray(nib.load(root / "t1.nii.gz").dataobj)
    hu = np.where(t1 > 0.1 * t1.max(), 40.0, -1000.0)
    ct = _nifti(root / "ct.nii.gz", hu + np.random.default_rng(1).normal(0, 10, t1.shape))
    status, err = _run(capsys, ["fatmap", str(ct), "--contrast", "t1"], out)
    assert status == 2 and "ct.nii.gz: --contrast t1 was given, but " in err
    assert "reads below -500, as air in a CT does" in err


def test_water_with_another_contrast_is_refused(scans, capsys):
    root, out = scans
    status, err = _run(capsys, ["fatmap", str(root / "t1.nii.gz"), "--contrast", "t1",
                                "--water", str(root / "water.nii.gz")], out)
    assert status == 2 and "water.nii.gz: --water is for --contrast dixon, not t1" in err



@pytest.fixture(scope="module")
def dicom(scans, tmp_path_factory):
    """The T1 phantom's middle 16 slices as DICOM series: whole, with three slices missing,
    with one slice file cut in half, and two series in one folder."""
    import shutil

    import SimpleITK as sitk

    from mri_anatomy.io import load_volume, save_dicom_series

    root, _ = scans
    vol = load_volume(root / "t1.nii.gz")
    part = Volume(np.asarray(vol.data)[:, :, 12:28], vol.affine)
    base = tmp_path_factory.mktemp("dicom")
    folders = {name: save_dicom_series(part, base / name) for name in
               ("whole", "gap", "cut", "two")}

    def files(folder):
        return sitk.ImageSeriesReader().GetGDCMSeriesFileNames(str(folder))

    for name in files(folders["gap"])[6:9]:
        Path(name).unlink()
    cut = Path(files(folders["cut"])[5])
    cut.write_bytes(cut.read_bytes()[: cut.stat().st_size // 2])
    second = save_dicom_series(part, base / "second", series_description="localiser")
    for item in second.iterdir():
        shutil.move(item, folders["two"] / f"b_{item.name}")
    return folders, cut.name


def test_dicom_slices_missing_or_cut_are_refused_naming_the_gap(scans, dicom, capsys, tmp_path):
    folders, cut = dicom
    _, out = scans
    status, err = _run(capsys, ["fatmap", str(folders["gap"]), "--contrast", "t1"], out)
    assert status == 2 and "gap: its slices are not evenly spaced: 6 mm apart, but 24 mm " \
        "between slice_0005.dcm and slice_0009.dcm (3 slices missing?)" in err
    assert "--resample-slices" in err and "WARNING" not in err
    status, err = _run(capsys, ["fatmap", str(folders["cut"]), "--contrast", "t1"], out)
    assert status == 2 and f"(1 slice missing?); {cut} cannot be read (truncated" in err


def test_dicom_slices_resampled_when_asked_keep_the_geometry(dicom):
    from mri_anatomy.io import load_volume

    folders, _ = dicom
    whole = load_volume(folders["whole"])
    for name in ("gap", "cut"):
        even = load_volume(folders[name], resample_slices=True)
        assert even.shape == whole.shape
        np.testing.assert_allclose(even.affine, whole.affine, atol=1e-3)
        # the slices read are the same; the missing ones lie between their neighbours
        data, ref = np.asarray(even.data), np.asarray(whole.data, np.float32)
        np.testing.assert_allclose(data[:, :, :5], ref[:, :, :5], atol=1e-3 * np.ptp(ref))
        np.testing.assert_allclose(data[:, :, 10:], ref[:, :, 10:], atol=1e-3 * np.ptp(ref))


def test_two_dicom_series_are_listed_and_one_picked_with_series(scans, dicom, capsys,
                                                                tmp_path):
    import SimpleITK as sitk

    folders, _ = dicom
    _, out = scans
    status, err = _run(capsys, ["fatmap", str(folders["two"]), "--contrast", "t1"], out)
    assert status == 2 and "two: holds 2 DICOM series: " in err
    assert "('localiser', 16 files)" in err and "('mri_anatomy', 16 files)" in err
    assert "pick one with --series UID" in err
    uid = sitk.ImageSeriesReader().GetGDCMSeriesIDs(str(folders["two"]))[0]
    status, _ = _run(capsys, ["fatmap", str(folders["two"]), "--contrast", "t1", "--series",
                              uid], tmp_path / "picked")
    assert status == 0


def _body(shape, spacing, rng, *, fat_mm=12.0):
    """A T1-like trunk section: an elliptic body (skin, a bright fat ring, darker muscle)
    centred in the grid, with a little noise."""
    centre = (np.asarray(shape) - 1) / 2
    i, j = np.meshgrid(*[(np.arange(n) - c) * s for n, c, s in
                         zip(shape[:2], centre[:2], spacing[:2])], indexing="ij")
    r = np.sqrt((i / 110.0) ** 2 + (j / 80.0) ** 2)
    slab = np.where(r < 1, 1.0, 0.02)
    slab = np.where((r < 1 - 2.0 / 90) & (r >= 1 - (2.0 + fat_mm) / 90), 3.0, slab)
    slab = np.where(r < 1 - (2.0 + fat_mm) / 90, 1.1, slab)
    data = np.repeat(slab[:, :, None], shape[2], axis=2)
    return data * (1 + 0.03 * rng.standard_normal(shape))


@pytest.mark.parametrize("contrast", ["t1", "t2fs", "fat"])
def test_huge_intensities_segment_without_overflow(contrast):
    """A body read at 1e30 (single precision, as a NIfTI stores it) is segmented as the same
    body at 1: no overflow in the thresholds (Otsu squares intensity differences), no warning
    of any library."""
    import warnings

    from mri_anatomy.segment import SegmentParams, segment

    spacing = (4.0, 4.0, 4.0)
    data = _body((40, 32, 4), spacing, np.random.default_rng(3))
    affine = np.diag([*spacing, 1.0])
    params = SegmentParams(contrast=contrast, bias_correction=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        huge = segment(Volume((data * 1e30).astype(np.float32), affine), params=params)
    plain = segment(Volume(data.astype(np.float32), affine), params=params)
    assert (huge.data > 0).any()
    assert np.mean(huge.data != plain.data) < 0.01


@settings(max_examples=30, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(kind=st.sampled_from(["body", "constant", "noise", "tiny", "slice", "huge", "int"]),
       value=st.floats(-1e6, 1e6, allow_nan=False),
       depth=st.integers(1, 10), signs=st.tuples(*[st.sampled_from([-1.0, 1.0])] * 3),
       spacing=st.tuples(st.floats(2.0, 8.0), st.floats(2.0, 8.0), st.floats(2.0, 8.0)),
       contrast=st.sampled_from([None, "t1", "t2fs", "ct", "fat"]),
       bias=st.booleans(), skin=st.one_of(st.none(), st.floats(-1.0, 6.0)),
       seed=st.integers(0, 2 ** 16))
# a body that fills the whole grid (no air around it): the body found is 2 voxels, or none
@example(kind="body", value=0.0, depth=2, signs=(-1.0, -1.0, -1.0), spacing=(4.25, 2.0, 4.0),
         contrast=None, bias=False, skin=None, seed=0)
@example(kind="body", value=0.0, depth=1, signs=(-1.0, -1.0, -1.0), spacing=(4.25, 2.0, 2.0),
         contrast=None, bias=False, skin=None, seed=1)
# a body all skin and fat (no tissue under the fat to tell the fat's level from): a median of
# no voxels warned from deep inside NumPy
@example(kind="huge", value=0.0, depth=4, signs=(1.0, -1.0, -1.0),
         spacing=(5.0228177011671775, 2.1003369298122623, 4.961429359660377), contrast="t1",
         bias=True, skin=None, seed=63674)
def test_any_small_volume_and_options_give_a_result_or_one_line(
        tmp_path, capsys, kind, value, depth, signs, spacing, contrast, bias, skin, seed):
    """Whatever the volume (a body, constant, noise, a speck, one slice, huge values, integer
    data; any voxel size, axes flipped) and the options, ``fatmap`` either writes a plausible
    result or exits 2 with one line naming the scan; it never faults or prints a traceback."""
    import json

    rng = np.random.default_rng(seed)
    shape = (40, 32, 1 if kind == "slice" else depth + 1)
    data = _body(shape, spacing, rng)
    if kind == "constant":
        data = np.full(shape, value)
    elif kind == "noise":
        data = rng.random(shape) * max(abs(value), 1.0)
    elif kind == "tiny":
        spacing = (0.2, 0.2, 0.2)
    elif kind == "huge":
        data = data * 1e30
    elif kind == "int":
        data = np.round(data * 300).astype(np.int16)
    affine = np.diag([*(np.multiply(signs, spacing)), 1.0])
    import tempfile

    case = Path(tempfile.mkdtemp(dir=tmp_path))     # one tmp_path serves every example
    scan = case / f"case-{seed}.nii.gz"
    nib.Nifti1Image(data if data.dtype.kind == "i" else data.astype(np.float32),
                    affine).to_filename(scan)
    out = case / "out"
    args = ["fatmap", str(scan), "--out", str(out)]
    args += ["--contrast", contrast] if contrast else []
    args += [] if bias else ["--no-bias-correction"]
    args += [f"--skin-mm={skin:g}"] if skin is not None else []
    capsys.readouterr()
    status = main(args)
    err = capsys.readouterr().err
    assert "Traceback" not in err and status in (0, 2), err
    if status == 2:
        lines = [line for line in err.splitlines() if "error:" in line]
        assert len(lines) == 1 and (scan.name in lines[0] or "skin_mm" in lines[0]), err
        assert not (out / "result.json").exists()
        return
    record = json.loads((out / "result.json").read_text())
    median = record["summary"]["overall"].get("median_mm")
    assert median is None or 0 < median < 200


@pytest.mark.parametrize("args, message", [
    (["demo", "--shape", "4,4,4"], "--shape 4,4,4: the demo's phantom needs at least 16 voxels"),
    (["transfer", "{scan}", "--mesh-step", "0"], "--mesh-step must be 0.25 to 50 mm, got 0"),
])
def test_option_values_out_of_range_are_refused_up_front(scans, capsys, tmp_path, args,
                                                         message):
    root, _ = scans
    args = [a.format(scan=root / "t1.nii.gz") for a in args]
    assert main([*args, "--out", str(tmp_path / "out")]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out" / "result.json").exists()


@pytest.mark.parametrize("key, value, message", [
    ("units", "furlongs", "units must be one of ['cm', 'm', 'mm', 'um'], got 'furlongs'"),
    ("frame", "XYZ", "frame must be three axis codes"),
])
def test_a_reference_config_value_names_the_file(scans, capsys, tmp_path, key, value, message):
    root, _ = scans
    config = tmp_path / "my_reference.yaml"
    config.write_text(f"reference:\n  path: meshes\n  {key}: {value}\n")
    assert main(["transfer", str(root / "t1.nii.gz"), "--reference", str(config), "--out",
                 str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert f"my_reference.yaml: section 'reference': {message}" in err


def test_an_output_on_a_read_only_file_system_is_refused_before_any_work(scans, capsys,
                                                                          tmp_path,
                                                                          monkeypatch):
    """A folder the system will not let us write (a read-only mount answers access(2) with
    EROFS even for root, which these tests may run as): refused, naming it, before any work."""
    import os

    import mri_anatomy.io._atomic as atomic
    import mri_anatomy.pipeline as pipeline

    root, _ = scans
    mount = tmp_path / "readonly"
    mount.mkdir()
    real = os.access
    monkeypatch.setattr(atomic.os, "access",
                        lambda path, mode: False if str(path).startswith(str(mount))
                        else real(path, mode))
    monkeypatch.setattr(pipeline, "segment", None)        # no work may start
    assert main(["fatmap", str(root / "t1.nii.gz"), "--out", str(mount / "out")]) == 2
    err = capsys.readouterr().err
    assert f"{mount / 'out'}: cannot be written: {mount} is not writable" in err
    assert list(mount.iterdir()) == []
