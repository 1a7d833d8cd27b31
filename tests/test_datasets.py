"""The sample datasets: the registry against the shared copy, the offline copy, and downloads
from a local HTTP server on 127.0.0.1 serving that copy (or a damaged one)."""

from __future__ import annotations

import functools
import hashlib
import http.server
import shutil
import subprocess
import sys
import threading

import pytest

from mri_anatomy import datasets
from mri_anatomy.datasets import DataError

from .conftest import data_path


def _sha256(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_the_registry_describes_every_dataset():
    seen = set()
    for name in datasets.names():
        d = datasets.info(name)
        assert d.files and d.licence and d.citation and d.source and d.description
        for f in d.files:
            assert len(f.sha256) == 64 and int(f.sha256, 16) >= 0
            assert f.path.startswith("scans/") and f.path not in seen
            assert f.origin is None or f.origin.startswith("https://raw.githubusercontent.com/")
            seen.add(f.path)
    assert all(n in datasets.names() for group in datasets.GROUPS.values() for n in group)
    assert len(datasets.info("ct_dicom_series").files) == 21
    import mri_anatomy as ma

    assert ma.datasets is datasets
    with pytest.raises(DataError, match="nonsense: no such sample dataset"):
        datasets.info("nonsense")


def test_every_checksum_is_that_of_the_shared_copy():
    root = data_path("scans").parent
    for name in datasets.names():
        for f in datasets.info(name).files:
            assert _sha256(root / f.path) == f.sha256, f.path


def test_the_offline_copy_is_read_in_place_and_checked(monkeypatch, tmp_path):
    root = data_path("scans").parent
    monkeypatch.setenv("MRI_ANATOMY_DATA", str(root))
    monkeypatch.setattr(datasets, "_download", _no_network)
    files = datasets.fetch("chaos_case_01")
    assert files == {"scan": root / "scans/mr_abdomen_chaos/case_01_t2spir.nii.gz",
                     "labels": root / "scans/mr_abdomen_chaos/case_01_labels.nii.gz"}
    assert datasets.fetch("ct_dicom_series")["series"] == root / "scans/ct_dicom_series/dicom"
    assert datasets.where("ct_torso")["labels"].name == "seg_total_fast_multilabel.nii.gz"
    # a copy with a file changed, and one with a file missing
    copy = tmp_path / "copy"
    shutil.copytree(root / "scans" / "ct_torso", copy / "scans" / "ct_torso")
    (copy / "scans/ct_torso/ct.nii.gz").write_bytes(b"not a scan")
    monkeypatch.setenv("MRI_ANATOMY_DATA", str(copy))
    with pytest.raises(DataError, match=r"ct\.nii\.gz: its SHA-256 is .* changed or damaged"):
        datasets.fetch("ct_torso")
    assert datasets.where("ct_torso") is None
    with pytest.raises(DataError, match=r"case_01_t2spir\.nii\.gz: not in the offline copy"):
        datasets.fetch("chaos_case_01")


def _no_network(*args, **kwargs):
    raise AssertionError("an offline copy must not download")


class _Handler(http.server.SimpleHTTPRequestHandler):
    """The shared copy's files; a path under ``/cut/`` sends half its bytes and hangs up."""

    def log_message(self, *args):
        pass

    def do_GET(self):
        if not self.path.startswith("/cut/"):
            return super().do_GET()
        path = self.translate_path(self.path.removeprefix("/cut"))
        body = open(path, "rb").read()
        self.send_response(200)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body[: len(body) // 2])
        self.wfile.flush()
        self.close_connection = True


@pytest.fixture
def server():
    """Serve a folder on 127.0.0.1 (a free port); yields a function folder -> base URL."""
    running = []

    def serve(folder):
        handler = functools.partial(_Handler, directory=str(folder))
        httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
        threading.Thread(target=httpd.serve_forever, daemon=True).start()
        running.append(httpd)
        return f"http://127.0.0.1:{httpd.server_address[1]}"

    yield serve
    for httpd in running:
        httpd.shutdown()
        httpd.server_close()


def _left_in(folder):
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file())


def test_a_download_lands_whole_and_checked_then_is_read_from_the_cache(server, tmp_path,
                                                                      monkeypatch):
    root = data_path("scans").parent
    monkeypatch.delenv("MRI_ANATOMY_DATA", raising=False)
    url = server(root)
    cache = tmp_path / "cache"
    files = datasets.fetch("ct_torso", mirror=url, cache=cache)
    assert files["scan"] == cache / "scans/ct_torso/ct.nii.gz"
    for f in datasets.info("ct_torso").files:
        assert _sha256(cache / f.path) == f.sha256
    assert _left_in(cache) == sorted(f.path for f in datasets.info("ct_torso").files)
    assert datasets.where("ct_torso", cache=cache) == files
    # the second time nothing is downloaded: the server is gone
    monkeypatch.setattr(datasets, "_download", _no_network)
    assert datasets.where("ct_torso", cache=cache) == files


def test_a_damaged_download_is_refused_and_nothing_is_kept(server, tmp_path, monkeypatch):
    root = data_path("scans").parent
    monkeypatch.delenv("MRI_ANATOMY_DATA", raising=False)
    served = tmp_path / "served"
    shutil.copytree(root / "scans" / "mr_abdomen_chaos", served / "scans" / "mr_abdomen_chaos",
                    ignore=lambda d, names: [n for n in names if not n.startswith("case_01")])
    labels = served / "scans/mr_abdomen_chaos/case_01_labels.nii.gz"
    data = bytearray(labels.read_bytes())
    data[len(data) // 2] ^= 0xFF
    labels.write_bytes(bytes(data))
    url = server(served)
    cache = tmp_path / "cache"
    with pytest.raises(DataError, match=r"SHA-256 does not match .*case_01_labels\.nii\.gz: the "
                                        r"origin has changed .* nothing was kept"):
        datasets.fetch("chaos_case_01", mirror=url, cache=cache)
    # the scan before it is whole and checked; of the labels, nothing (no temporary file)
    assert _left_in(cache) == ["scans/mr_abdomen_chaos/case_01_t2spir.nii.gz"]
    # a missing file: HTTP 404, named
    labels.unlink()
    with pytest.raises(DataError, match=r"HTTP 404 for .*case_01_labels\.nii\.gz of "
                                        r"chaos_case_01"):
        datasets.fetch("chaos_case_01", mirror=url, cache=cache)
    assert _left_in(cache) == ["scans/mr_abdomen_chaos/case_01_t2spir.nii.gz"]


def test_an_interrupted_download_leaves_nothing(server, tmp_path, monkeypatch):
    root = data_path("scans").parent
    monkeypatch.delenv("MRI_ANATOMY_DATA", raising=False)
    url = server(root) + "/cut"
    cache = tmp_path / "cache"
    with pytest.raises(DataError, match=r"127\.0\.0\.1.*ct\.nii\.gz: the download of "
                                        r"scans/ct_torso/ct\.nii\.gz failed .* run it again"):
        datasets.fetch("ct_torso", mirror=url, cache=cache)
    assert _left_in(cache) == []


def test_a_dataset_with_no_origin_says_where_to_put_it(tmp_path, monkeypatch):
    monkeypatch.delenv("MRI_ANATOMY_DATA", raising=False)
    with pytest.raises(DataError, match="mr_lumbar_partial_fov: no public origin is recorded"):
        datasets.fetch("mr_lumbar_partial_fov", cache=tmp_path)
    with pytest.raises(DataError, match="a mirror is an http.* set MRI_ANATOMY_DATA"):
        datasets.fetch("ct_torso", mirror="/some/folder", cache=tmp_path)
    assert _left_in(tmp_path) == []


def test_the_command_lists_and_fetches(server, tmp_path):
    root = data_path("scans").parent
    env = {"PATH": "", "HOME": str(tmp_path), "MRI_ANATOMY_DATA_CACHE": str(tmp_path / "c")}
    run = functools.partial(subprocess.run, capture_output=True, text=True, env=env)
    listed = run([sys.executable, "-m", "mri_anatomy.cli", "data", "list"])
    assert listed.returncode == 0, listed.stderr
    assert "chaos_case_01" in listed.stdout and "to fetch" in listed.stdout
    assert "mr_abdomen_chaos (10 datasets)" in listed.stdout
    got = run([sys.executable, "-m", "mri_anatomy.cli", "data", "fetch", "chaos_case_03",
               "--mirror", server(root), "--quiet"])
    assert got.returncode == 0, got.stderr
    assert f"scan: {tmp_path / 'c' / 'scans/mr_abdomen_chaos/case_03_t2spir.nii.gz'}" \
        in got.stdout
    assert "CC BY-NC-SA 4.0" in got.stdout and "Kavur" in got.stdout
    bad = run([sys.executable, "-m", "mri_anatomy.cli", "data", "fetch", "nonsense"])
    assert bad.returncode == 2 and "nonsense: no such sample dataset" in bad.stderr
