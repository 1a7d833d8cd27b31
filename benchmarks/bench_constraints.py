"""Constraints from the subject's own labels, judged on the real scans of ../shared/data: the
BodyParts3D reference transferred with some structures held to their labels, against the same
transfer without them, in the same process.

    python benchmarks/bench_constraints.py                      # CT torso and the ten CHAOS scans
    python benchmarks/bench_constraints.py --scans ct_torso --json out.json
    python benchmarks/bench_constraints.py --speed 256,256,200   # the time they add, a phantom CT

CT torso, three runs: nothing held (``constrain: found: none``); the default, which holds every
bone to the CT's own bone (``found: auto``); and with the lumbar vertebrae and both hip bones
held to its TotalSegmentator labels as well. The other scored structures (liver, spleen,
kidneys, iliopsoas, gluteal muscles, autochthon) are compared with their labels, and each
constrained structure with its own. CHAOS: the liver as the only constraint; the kidneys and
the spleen scored. Printed per scan and per structure: Dice and centroid distance (mm) of each
run; then each constraint's fit (residual, coverage), the overlap of the other structures with
the constrained labels, and the seconds. Asserts nothing; ``--json`` writes every figure.

``--speed SHAPE``: what the constraints and the refinement add to a transfer, on a phantom CT
trunk of that shape (the built-in phantom reference, started from landmarks as
``bench_pipeline.py`` does): the transfer with nothing held and no refinement, the default
(the CT's own bone held, the organs refined), and the default with the lumbar vertebrae, the
hips and the liver held to the phantom's labels too; seconds in all, the stages that differ,
and each run's added seconds against the first, in the same process.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_real import CHAOS_MAP, CT_PAIRS, DATA, REPO, write_json  # noqa: E402

#: the constraints per scan kind, and the structures scored apart from them
CT_HELD = ["bone_vert_lumbar", "bone_hip_bone_L", "bone_hip_bone_R"]
CT_SCORED = ["organ_liver", "organ_spleen", "organ_kidney_L", "organ_kidney_R",
             "muscle_iliopsoas_L", "muscle_iliopsoas_R", "muscle_gluteus_maximus_L",
             "muscle_gluteus_maximus_R", "muscle_gluteus_medius_L", "muscle_gluteus_medius_R",
             "muscle_erector_spinae_L", "muscle_erector_spinae_R"]
CHAOS_HELD = ["organ_liver"]
CHAOS_SCORED = ["organ_kidney_L", "organ_kidney_R", "organ_spleen"]


def _scans(which):
    out = []
    ct = DATA / "scans" / "ct_torso"
    if "ct_torso" in which and ct.exists():
        names = json.loads((DATA / "scans" / "totalseg_class_maps.json").read_text())["total"]
        out.append(("ct_torso", ct / "ct.nii.gz", "ct", ct / "seg_total_fast_multilabel.nii.gz",
                    {int(i): n for i, n in names.items()}, CT_PAIRS, CT_HELD, CT_SCORED))
    chaos = DATA / "scans" / "mr_abdomen_chaos"
    if "chaos" in which and chaos.exists():
        for scan in sorted(chaos.glob("case_*_t2spir.nii.gz")):
            case = scan.name.removesuffix("_t2spir.nii.gz")
            out.append((case, scan, "t2fs", chaos / f"{case}_labels.nii.gz", None, CHAOS_MAP,
                        CHAOS_HELD, CHAOS_SCORED))
    return out


def _figures(comparison, names):
    return {n: {"dice": comparison.metrics[n]["dice"],
                "centroid_mm": comparison.metrics[n]["centroid_distance_mm"]}
            for n in names if n in comparison.metrics}


def main(argv=None):
    import mri_anatomy as ma

    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scans", nargs="+", default=["ct_torso", "chaos"],
                        choices=["ct_torso", "chaos"])
    parser.add_argument("--reference", default=str(REPO / "sample_configs" /
                                                   "reference_bodyparts3d.yaml"))
    parser.add_argument("--config", help="a PipelineParams config for every run")
    parser.add_argument("--json", help="write every figure here")
    parser.add_argument("--speed", metavar="SHAPE",
                        help="time the constraints and the refinement on a phantom CT of this "
                             "shape (e.g. 256,256,200) instead of scoring the real scans")
    args = parser.parse_args(argv)
    if args.speed:
        return _speed(tuple(int(v) for v in args.speed.split(",")), args.json)
    scans = _scans(args.scans)
    if not scans:
        print(f"no real scans under {DATA} (see ../shared/data/README.md)")
        return 0
    reference = ma.load_reference(args.reference)
    params = ma.PipelineParams.from_file(args.config) if args.config else ma.PipelineParams()
    report = {}
    for name, scan_path, contrast, labels_path, names, pairs, held, scored in scans:
        labels = ma.load_labels(labels_path, names=names)
        scan = ma.load_volume(scan_path)
        row = {}
        # the transfer with nothing held, with what the scan shows by itself (its default:
        # a CT's bone), and with the labels too
        modes = ("none", "plain", "constrained") if contrast == "ct" else ("plain",
                                                                            "constrained")
        for mode in modes:
            t0 = time.perf_counter()
            constraints = None if mode in ("none", "plain") else \
                (labels, {n: pairs[n] for n in held})
            run_params = params.updated({"constrain": {"found": "none"}}) if mode == "none" \
                else params
            result = ma.run(scan, reference=reference, params=run_params, contrast=contrast,
                            constraints=constraints, source=scan_path)
            comparison = ma.compare(result, labels, pairs)
            row[mode] = {"seconds": round(time.perf_counter() - t0, 1),
                         "scored": _figures(comparison, scored),
                         "held": _figures(comparison, held)}
            if "constraints" in result.diagnostics:
                row[mode]["constraints"] = result.diagnostics["constraints"]
                row[mode]["constraints_s"] = result.timings.get("constraints_s")
        report[name] = row
        con = row["constrained"]
        print(f"\n{name} ({contrast}); held: {', '.join(held)}; columns: "
              + ", ".join(modes))
        print(f"{'structure':28s} " + " ".join(f"{'Dice ' + m:>16s}" for m in modes)
              + " " + " ".join(f"{'centroid ' + m:>20s}" for m in modes))
        for group in ("held", "scored"):
            for n in row["plain"][group]:
                cells = [row[m][group].get(n, {"dice": np.nan, "centroid_mm": np.nan})
                         for m in modes]
                print(f"{n + (' *' if group == 'held' else ''):28s} "
                      + " ".join(f"{c['dice']:16.3f}" for c in cells) + " "
                      + " ".join(f"{c['centroid_mm']:20.1f}" for c in cells))
            for mode in modes:
                row[mode][f"{group}_mean_dice"] = float(np.mean(
                    [v["dice"] for v in row[mode][group].values()]))
            print(f"{'mean (' + group + ')':28s} "
                  + " ".join(f"{row[m][group + '_mean_dice']:16.3f}" for m in modes))
        for n, fit in con["constraints"]["structures"].items():
            print(f"  fit {n} ({fit['origin']}): residual {fit['residual_mm']:.2f} mm "
                  f"(similarity alone {fit['rigid_residual_mm']:.2f}), coverage "
                  f"{fit['coverage']:.0%}, scale {fit['scale']:.3f}")
        overlap = con["constraints"]["overlap"]
        print(f"  overlap with the held labels: max share {overlap['max_share']:.3f}; "
              + "; ".join(f"{c}: " + ", ".join(f"{s} {v:.2f}" for s, v in d.items())
                          for c, d in overlap["by_constraint"].items()))
        print("  seconds: " + ", ".join(f"{m} {row[m]['seconds']}" for m in modes)
              + f" (constraints {con['constraints_s']:.1f} s of the last)")
    chaos = [r for n, r in report.items() if n.startswith("case_")]
    if chaos:
        for mode in ("plain", "constrained"):
            print(f"CHAOS {mode}: kidneys and spleen mean Dice "
                  f"{np.mean([r[mode]['scored_mean_dice'] for r in chaos]):.3f}, held "
                  f"{np.mean([r[mode]['held_mean_dice'] for r in chaos]):.3f}")
    write_json(args.json, report)
    return 0


def _speed(shape, json_path) -> int:
    """Seconds of a phantom CT's transfer without constraints or refinement, with the
    default ones, and with labels held too."""
    from mri_anatomy.params import PipelineParams
    from mri_anatomy.phantom import PhantomBody, PhantomParams, ScanParams, make_subject
    from mri_anatomy.pipeline import run
    from mri_anatomy.reference import phantom_reference
    from mri_anatomy.register import RegisterParams

    reference = phantom_reference(structures=True, step_mm=3.0)
    subject = make_subject(PhantomParams.preset("gynoid"),
                           ScanParams(contrast="ct", shape=shape, region="trunk"))
    names = ("L1", "L5", "T10", "hip_right", "hip_left")
    ref_marks, marks = PhantomBody(PhantomParams()).landmarks(), subject.body.landmarks()
    register = RegisterParams(init="landmarks",
                              landmarks_reference=tuple(tuple(ref_marks[n]) for n in names),
                              landmarks_subject=tuple(tuple(marks[n]) for n in names))
    held = {f"L{i}": [f"vertebrae_L{i}"] for i in range(1, 6)}
    held.update(hip_left=["hip_left"], hip_right=["hip_right"], liver=["liver"])
    plain = PipelineParams(register=register).updated(
        {"constrain": {"found": "none"}, "refine": {"method": "none"}})
    runs = {"nothing held, no refinement": (plain, None),
            "default (CT bone, organs refined)": (PipelineParams(register=register), None),
            "default + vertebrae, hips, liver": (PipelineParams(register=register),
                                                 (subject.labels, held))}
    spacing = "x".join(f"{v:.2f}" for v in subject.image.spacing)
    print(f"phantom CT {'x'.join(map(str, shape))} ({spacing} mm), reference {reference}")
    report, base = {}, None
    for label, (params, constraints) in runs.items():
        t0 = time.perf_counter()
        result = run(subject.image, reference=reference, contrast="ct", params=params,
                     constraints=constraints)
        total = time.perf_counter() - t0
        base = total if base is None else base
        stages = {k: result.timings.get(k) for k in ("scan_bone_s", "constraints_s", "bones_s",
                                                     "final_field_s", "overlap_s", "refine_s")}
        report[label] = {"seconds": round(total, 1), "added_s": round(total - base, 1),
                         "stages": stages}
        print(f"{label:36s} {total:6.1f} s, added {total - base:+6.1f} s; "
              + ", ".join(f"{k} {v:.1f}" for k, v in stages.items() if v is not None))
    write_json(json_path, report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
