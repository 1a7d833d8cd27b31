"""The stages of a run: each one's time and peak memory recorded, shown as one updating line on
a terminal (none when not a terminal), printed as a table with ``--profile``."""

from __future__ import annotations

import io
import json
import time

import numpy as np

from mri_anatomy.progress import Stages, resident_mb


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def test_each_stage_records_its_own_peak_memory():
    stages = Stages(False)
    with stages.stage("small"):
        time.sleep(0.05)
    with stages.stage("large"):
        block = np.ones(300 * 2 ** 20 // 8)          # 300 MiB, freed before the stage ends
        time.sleep(0.1)
        del block
    with stages.stage("after"):
        time.sleep(0.05)
    small, large, after = stages.records
    assert [r["stage"] for r in stages.records] == ["small", "large", "after"]
    assert large["peak_mb"] - small["peak_mb"] > 250
    assert after["peak_mb"] < large["peak_mb"] - 250        # its own peak, not the run's
    assert small["seconds"] >= 0.05 and resident_mb() > 0
    table = stages.table().splitlines()
    assert table[0].split() == ["stage", "seconds", "peak", "MiB"] and len(table) == 5
    assert table[-1].startswith("total")


def test_the_bar_is_one_updating_line_on_a_terminal_and_absent_elsewhere():
    terminal, pipe = _Terminal(), io.StringIO()
    for stream in (terminal, pipe):
        stages = Stages("auto", total=3, file=stream)
        for name in ("segment", "forest", "place"):
            with stages.stage(name, f"doing {name}"):
                time.sleep(0.01)
        stages.close()
    shown = terminal.getvalue()
    assert "doing place" in shown and "2/3" in shown and shown.count("\r") >= 3
    assert shown.count("\n") <= 1
    assert pipe.getvalue() == ""


def test_stages_after_a_close_go_on_counting_on_one_line():
    # the demo's figures come after the chain, which closes the bar it was handed
    terminal = _Terminal()
    stages = Stages("auto", total=4, file=terminal)
    for name in ("phantom", "segment"):
        with stages.stage(name):
            time.sleep(0.01)
    stages.close()
    with stages.stage("figures", "drawing the figures"):
        time.sleep(0.01)
    stages.close()
    shown = terminal.getvalue()
    # two done while the third runs: the count goes on from the records, not from 0
    assert any("drawing the figures" in part and "2/4" in part for part in shown.split("\r"))
    assert "0/4" not in shown.split("drawing the figures")[1] and "\n" not in shown
    assert [r["stage"] for r in stages.records] == ["phantom", "segment", "figures"]


def test_profile_prints_the_stages_and_the_record_keeps_them(tmp_path, capsys):
    from mri_anatomy.cli import main
    from mri_anatomy.io import save_volume
    from mri_anatomy.phantom import PhantomParams, ScanParams, make_subject

    subject = make_subject(PhantomParams.preset("android"),
                           ScanParams(shape=(80, 56, 30), spacing_mm=(4.0, 4.0, 8.0),
                                      region="abdomen"))
    scan = save_volume(subject.image, tmp_path / "t1.nii.gz")
    assert main(["fatmap", str(scan), "--out", str(tmp_path / "out"), "--profile"]) == 0
    out = capsys.readouterr().out.splitlines()
    head = next(i for i, line in enumerate(out) if line.split()[:2] == ["stage", "seconds"])
    assert [line.split()[0] for line in out[head + 1:head + 4]] == ["segment", "forest",
                                                                     "total"]
    record = json.loads((tmp_path / "out" / "result.json").read_text())
    stages = record["diagnostics"]["stages"]
    assert [s["stage"] for s in stages] == ["segment", "forest"]
    assert all(s["seconds"] > 0 and s["peak_mb"] > 50 for s in stages)
