"""The real scans as the judge: the BodyParts3D reference transferred into the CT torso and the
ten CHAOS MRI scans of ../shared/data, compared with their label maps, structure by structure.

    python benchmarks/bench_real.py                          # every scan, default options
    python benchmarks/bench_real.py --scans ct_torso --json out.json
    python benchmarks/bench_real.py --chaos-contrast t1      # the contrast CHAOS is read as

Each scan runs through ``mri_anatomy.run`` (the chain the commands run) from the registration's
own start, with the default parameters (a new user's run), and ``mri_anatomy.compare`` (each
transferred mesh voxelised on the label grid). Printed per scan and per structure: Dice, mean
surface distance and centroid distance (mm), then the mean over the structures, the run's
seconds and its registration distance. A scan whose run fails is reported with its error (and
counted as Dice 0 for its structures in the cohort mean). Asserts nothing; ``--json`` writes
every figure. The baseline for a change is this script run on the code before it.

CT torso: 21 structures (vertebrae, sacrum, hips, femurs, liver, spleen, kidneys, stomach,
pancreas, gallbladder, autochthon, iliopsoas, gluteus maximus and medius), TotalSegmentator
labels (a model's prediction, not a manual truth). CHAOS: liver, kidneys, spleen, manual labels,
T2-SPIR (fat-suppressed): read with ``--chaos-contrast`` (default ``t1``, what a user without a
fat-suppressed contrast model would pick).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import traceback
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("MRI_ANATOMY_DATA", REPO.parent / "shared" / "data"))

#: BodyParts3D structure -> TotalSegmentator names, for the CT torso
CT_PAIRS = {
    "bone_vert_lumbar": [f"vertebrae_L{i}" for i in range(1, 6)],
    "bone_sacrum": ["sacrum"],
    "bone_hip_bone_L": ["hip_left"], "bone_hip_bone_R": ["hip_right"],
    "bone_femur_L": ["femur_left"], "bone_femur_R": ["femur_right"],
    "organ_liver": ["liver"], "organ_spleen": ["spleen"],
    "organ_kidney_L": ["kidney_left"], "organ_kidney_R": ["kidney_right"],
    "organ_stomach": ["stomach"], "organ_pancreas": ["pancreas"],
    "organ_gallbladder": ["gallbladder"],
    "muscle_erector_spinae_L": ["autochthon_left"], "muscle_erector_spinae_R":
        ["autochthon_right"],
    "muscle_iliopsoas_L": ["iliopsoas_left"], "muscle_iliopsoas_R": ["iliopsoas_right"],
    "muscle_gluteus_maximus_L": ["gluteus_maximus_left"],
    "muscle_gluteus_maximus_R": ["gluteus_maximus_right"],
    "muscle_gluteus_medius_L": ["gluteus_medius_left"],
    "muscle_gluteus_medius_R": ["gluteus_medius_right"],
}
CHAOS_MAP = {"organ_liver": [1], "organ_kidney_R": [2], "organ_kidney_L": [3],
             "organ_spleen": [4]}


def _scans(args):
    """(name, scan path, contrast, labels path, label names or None, name map)."""
    out = []
    ct = DATA / "scans" / "ct_torso"
    if "ct_torso" in args.scans and ct.exists():
        names = json.loads((DATA / "scans" / "totalseg_class_maps.json").read_text())["total"]
        out.append(("ct_torso", ct / "ct.nii.gz", "ct", ct / "seg_total_fast_multilabel.nii.gz",
                    {int(i): n for i, n in names.items()}, CT_PAIRS))
    chaos = DATA / "scans" / "mr_abdomen_chaos"
    if "chaos" in args.scans and chaos.exists():
        for scan in sorted(chaos.glob("case_*_t2spir.nii.gz")):
            case = scan.name.removesuffix("_t2spir.nii.gz")
            out.append((case, scan, args.chaos_contrast, chaos / f"{case}_labels.nii.gz", None,
                        CHAOS_MAP))
    return out


def main(argv=None):
    import mri_anatomy as ma

    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scans", nargs="+", default=["ct_torso", "chaos"],
                        choices=["ct_torso", "chaos"])
    parser.add_argument("--chaos-contrast", default="t2fs", choices=["t2fs", "t1", "fat", "ct"])
    parser.add_argument("--reference", default=str(REPO / "sample_configs" /
                                                   "reference_bodyparts3d.yaml"))
    parser.add_argument("--config", help="a PipelineParams config for every run")
    parser.add_argument("--json", help="write every figure here")
    args = parser.parse_args(argv)
    scans = _scans(args)
    if not scans:
        print(f"no real scans under {DATA} (see ../shared/data/README.md)")
        return 0
    t0 = time.perf_counter()
    reference = ma.load_reference(args.reference)
    print(f"{reference} in {time.perf_counter() - t0:.1f} s")
    params = ma.PipelineParams.from_file(args.config) if args.config else ma.PipelineParams()
    report, means = {}, []
    for name, scan, contrast, labels_path, names, pairs in scans:
        t0 = time.perf_counter()
        row = {"scan": str(scan), "contrast": contrast}
        try:
            labels = ma.load_labels(labels_path, names=names)
            result = ma.run(ma.load_volume(scan), reference=reference, params=params,
                            contrast=contrast, source=scan)
            comparison = ma.compare(result, labels, pairs)
            reg = result.diagnostics["registration"]
            row.update(seconds=round(time.perf_counter() - t0, 1), init=reg["init"],
                       registration_mm=reg["mean_distance_mm"],
                       structures={n: {k: m[k] for k in ("dice", "assd_mm",
                                                         "centroid_distance_mm")}
                                   for n, m in comparison.metrics.items()},
                       mean=comparison.mean)
            print(f"\n{name} ({contrast}): {row['seconds']} s, {reg['init']} start, registration "
                  f"{reg['mean_distance_mm']:.2f} mm")
            print(comparison.table())
            means.append(comparison.mean["dice"])
        except Exception as err:  # noqa: BLE001 - a failing scan is a figure too
            row.update(seconds=round(time.perf_counter() - t0, 1),
                       error=f"{type(err).__name__}: {err}",
                       where=traceback.format_exc(limit=-3).splitlines()[-4:])
            print(f"\n{name} ({contrast}): FAILED after {row['seconds']} s: {row['error']}")
            means.append(0.0)
        report[name] = row
    ok = [r for r in report.values() if "error" not in r]
    print(f"\n{len(ok)} of {len(report)} scans ran; mean Dice per scan: "
          + ", ".join(f"{n} {r['mean']['dice']:.3f}" if "error" not in r else f"{n} failed"
                      for n, r in report.items()))
    chaos = [report[n] for n in report if n.startswith("case_")]
    if chaos:
        ran = [r for r in chaos if "error" not in r]
        print(f"CHAOS: {len(ran)} of {len(chaos)} ran; mean Dice over the ran ones "
              f"{np.mean([r['mean']['dice'] for r in ran]) if ran else float('nan'):.3f}, "
              f"over all (failed = 0) "
              f"{np.mean([r['mean']['dice'] if 'error' not in r else 0.0 for r in chaos]):.3f}")
    write_json(args.json, report)
    return 0


def write_json(path, report) -> None:
    """Every figure of ``report`` into ``path`` (nothing when it is None)."""
    if path:
        Path(path).write_text(json.dumps(report, indent=2, default=float))
        print(f"wrote {path}")


if __name__ == "__main__":
    sys.exit(main())
