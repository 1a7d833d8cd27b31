"""Cohort throughput: subjects per minute with 1 and 2 workers of a local dask cluster.

    python benchmarks/bench_batch.py [--subjects 8] [--shape 96,72,48]

Writes a BIDS dataset of phantom T1 scans (abdomen, different presets and seeds) in a
temporary folder, runs ``run_batch`` on it with one worker, then again (``force``) with two,
and prints subjects per minute and the speed-up. The cluster's start is counted (a user waits
for it too). Asserts nothing.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def main(argv=None):
    from mri_anatomy.batch import run_batch
    from mri_anatomy.io import save_volume
    from mri_anatomy.phantom import PhantomParams, ScanParams, make_subject

    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--subjects", type=int, default=8)
    parser.add_argument("--shape", default="96,72,48")
    args = parser.parse_args(argv)
    shape = tuple(int(v) for v in args.shape.split(","))
    presets = ("android", "gynoid", "obese", "athletic")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "bids"
        for i in range(args.subjects):
            s = make_subject(PhantomParams.preset(presets[i % len(presets)], arms=False),
                             ScanParams(contrast="t1", shape=shape, region="abdomen", seed=i))
            save_volume(s.image, root / f"sub-{i:02d}" / "anat" / f"sub-{i:02d}_T1w.nii.gz")
        rates = {}
        for workers in (1, 2):
            t0 = time.perf_counter()
            rows = run_batch(root, Path(tmp) / "derivatives", workers=workers, force=True,
                             progress=None)
            seconds = time.perf_counter() - t0
            ok = sum(r["status"] == "ok" for r in rows)
            rates[workers] = 60.0 * ok / seconds
            print(f"{workers} worker(s): {ok}/{len(rows)} subjects of {'x'.join(map(str, shape))} "
                  f"voxels in {seconds:.1f} s: {rates[workers]:.1f} subjects per minute")
        print(f"speed-up with 2 workers: {rates[2] / rates[1]:.2f}x")


if __name__ == "__main__":
    main()
