"""Peak memory of ``mri-anatomy fatmap`` on a whole-body phantom scan, measured from outside.

    python benchmarks/bench_memory.py                          # 256x256x200
    python benchmarks/bench_memory.py --shape 512,512,400      # the issue's whole-body scan

The scan is made and written by one child process; the fat map runs in another, as a user runs
it (the command line's ``main``, registering the built-in reference and baking the (u,v) map
unless ``--no-reference``). Printed: the fat-map process's peak resident memory as the kernel
counts it (``wait4``'s ``ru_maxrss``), the stage that was running at the peak (sampled every
20 ms: the innermost ``mri_anatomy`` function on the main thread) and each stage's own peak,
and bytes per voxel. The baseline is the scan itself: the ratio of the peak to the size of the
scan's float32 array. Asserts nothing (target: 512x512x400 within 8 GB on this machine).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path


def _rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20


def _stage(thread_id: int) -> str:
    frame = sys._current_frames().get(thread_id)
    names = []
    while frame is not None:
        module = frame.f_globals.get("__name__", "")
        if module.startswith("mri_anatomy"):
            names.append(f"{module.removeprefix('mri_anatomy.')}.{frame.f_code.co_name}")
        frame = frame.f_back
    return " < ".join(names[:3]) if names else "(startup)"


def _make(args) -> None:
    from mri_anatomy.io import save_volume
    from mri_anatomy.phantom import PhantomParams, ScanParams, make_subject

    shape = tuple(int(v) for v in args.shape.split(","))
    subject = make_subject(PhantomParams.preset(args.preset),
                           ScanParams(contrast="t1", shape=shape, region=args.region))
    save_volume(subject.image, args.scan)


def _run(args) -> None:
    from mri_anatomy.cli import main

    peaks: dict[str, float] = {}
    done = threading.Event()
    main_id = threading.main_thread().ident

    def sample():
        while not done.wait(0.02):
            stage, rss = _stage(main_id), _rss_mb()
            peaks[stage] = max(peaks.get(stage, 0.0), rss)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    argv = ["fatmap", args.scan, "--out", args.out]
    if args.reference:
        argv += ["--reference", "phantom"]
    status = main(argv)
    done.set()
    sampler.join()
    print(json.dumps({"status": status, "stages": peaks}))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--shape", default="256,256,200")
    parser.add_argument("--region", default="whole")
    parser.add_argument("--preset", default="obese")
    parser.add_argument("--no-reference", dest="reference", action="store_false")
    parser.add_argument("--child", choices=["make", "run"], help=argparse.SUPPRESS)
    parser.add_argument("--scan", help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child == "make":
        return _make(args)
    if args.child == "run":
        return _run(args)

    me = [sys.executable, str(Path(__file__).resolve())]
    with tempfile.TemporaryDirectory(prefix="bench_memory_") as tmp:
        scan, out = os.path.join(tmp, "scan.nii"), os.path.join(tmp, "out")
        common = ["--shape", args.shape, "--region", args.region, "--preset", args.preset,
                  "--scan", scan, "--out", out] + ([] if args.reference else ["--no-reference"])
        t0 = time.perf_counter()
        subprocess.run(me + ["--child", "make", *common], check=True)
        t_make = time.perf_counter() - t0
        t0 = time.perf_counter()
        proc = subprocess.Popen(me + ["--child", "run", *common], stdout=subprocess.PIPE,
                                text=True)
        stdout = proc.stdout.read()
        _, status, usage = os.wait4(proc.pid, 0)
        t_run = time.perf_counter() - t0
        if status != 0:
            sys.exit(f"the fat map failed (wait status {status}):\n{stdout}")
        report = json.loads(stdout.strip().splitlines()[-1])
        summary = json.loads((Path(out) / "result.json").read_text())
    shape = tuple(int(v) for v in args.shape.split(","))
    voxels = shape[0] * shape[1] * shape[2]
    peak = usage.ru_maxrss / 1024
    scan_mb = 4 * voxels / 2 ** 20
    stages = sorted(report["stages"].items(), key=lambda kv: -kv[1])
    print(f"{args.shape} {args.region} {args.preset}: {voxels / 1e6:.1f} M voxels, scan made in "
          f"{t_make:.0f} s; fat map {t_run:.0f} s "
          f"({', '.join(f'{k} {v:.0f} s' for k, v in summary.get('timings', {}).items())})")
    print(f"peak resident memory of the fat map: {peak:.0f} MB = {peak / 1024:.2f} GB "
          f"({peak * 2 ** 20 / voxels:.0f} B/voxel; {peak / scan_mb:.1f}x the float32 scan)")
    from mri_anatomy.pipeline import check_fatmap_memory

    estimate = check_fatmap_memory(shape, "scan", limit_bytes=2 ** 62) / 2 ** 20
    print(f"the commands' up-front estimate (pipeline.check_fatmap_memory): {estimate:.0f} MB "
          f"({estimate / peak:.2f}x the measured peak)")
    print("stage peaks (MB, sampled):")
    for name, mb in stages[:12]:
        print(f"  {mb:8.0f}  {name}")


if __name__ == "__main__":
    main()
