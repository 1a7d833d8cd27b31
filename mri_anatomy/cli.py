"""The ``mri-anatomy`` command: each subcommand parses its arguments, loads its inputs, makes one
call to the library and saves what it returns (the shape of nibabel's ``cmdline`` and dipy's
``workflows``). Every output folder is refused before any work when it cannot be written
(:func:`mri_anatomy.io.check_folder`)."""

from __future__ import annotations

import argparse
import errno
import functools
import os
import sys
import time
from pathlib import Path

import yaml

from . import __version__
from .batch import BatchParams, run_batch
from .constraints import constraint_targets
from .demo import DemoParams, run_demo
from .errors import InputError, one_line
from .fat_editor import load_editor_params
from .io import (
    SURFACE_SUFFIXES,
    check_folder,
    load_fatmap,
    load_labels,
    load_result,
    load_surface,
    load_volume,
    read_record,
    save_fat_edit,
    save_report,
    save_result,
    suffix_of,
)
from .params import PipelineParams
from .phantom import PhantomParams, ScanParams, load_phantom_config, make_subject
from .phantom._config import phantom_from_section
from .phantom._write import write_subject
from .pipeline import check_fatmap_memory, fat_edit, run
from .progress import Stages
from .reference import get_reference
from .validate import check_name_map, check_overlap, compare, load_name_map
from .viz import comparison_figures, fat_edit_figures, result_figures

__all__ = ["main"]


def _triple(kind):
    def parse(text):
        parts = text.replace(",", " ").replace("x", " ").split()
        if len(parts) == 1:
            parts = parts * 3
        if len(parts) != 3:
            raise argparse.ArgumentTypeError(f"expected three numbers like 1,1,3, got {text!r}")
        try:
            return tuple(kind(p) for p in parts)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected numbers, got {text!r}") from None
    return parse


def _key_value(text):
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    key, value = text.split("=", 1)
    return key.strip(), yaml.safe_load(value)


def _chain_options(p, *, contrasts):
    """The options every command that runs the chain shares."""
    p.add_argument("--contrast", choices=contrasts,
                   help="the scan's contrast: t1 (fat-bright MRI), t2fs (fat-suppressed T2), "
                        "dixon (with --water), ct, or fat (a fat-only image); default: "
                        "recognised from the image (dixon with --water)")
    p.add_argument("--water", help="the Dixon water image (the scan is the fat image)")
    p.add_argument("--volume", type=int, help="for a 4-D scan, the volume to use")
    p.add_argument("--series", metavar="UID",
                   help="for a DICOM folder with several series, the SeriesInstanceUID to read")
    p.add_argument("--resample-slices", action="store_true",
                   help="for a DICOM series whose slices are not evenly spaced (one missing), "
                        "interpolate them onto even slices; by default it is refused")
    p.add_argument("--nan-as-background", action="store_true",
                   help="read NaN voxels (written outside the body by some tools) as the "
                        "image's lowest value; by default a scan with NaN is refused")
    p.add_argument("--config", help="YAML with any of the sections segment:, forest:, "
                                    "register:, fatmap:, transfer: (an output's params.yaml "
                                    "reproduces its run); options below override it")
    p.add_argument("--init", choices=["auto", "moments", "search", "identity"],
                   help="initial alignment of the reference skin (default auto; landmarks or "
                        "a transform go in --config's register: section)")
    p.add_argument("--quiet", action="store_true",
                   help="no progress bar (it shows on a terminal's stderr only)")
    p.add_argument("--profile", action="store_true",
                   help="print each stage's time and peak memory as a table at the end")


def _found_option(p):
    p.add_argument("--found", choices=["auto", "none", "bone"],
                   help="constraints the scan gives by itself: 'bone' holds every bone to a "
                        "CT's own bone; 'none' switches them off; 'auto' (default): where "
                        "measured better (CT: bone)")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mri-anatomy",
        description="Anatomy Transfer from MRI: fat maps, reference-anatomy transfer, "
                    "validation on slices.")
    parser.add_argument("--version", action="version", version=f"mri-anatomy {__version__}")
    parser.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                        help="show the traceback of an error (for a bug report)")
    # every command takes --debug after its name too
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                        help="show the traceback of an error (for a bug report)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    command = functools.partial(sub.add_parser, parents=[common])

    demo = command("demo", help="run the built-in demo on the phantom (no data needed)")
    demo.add_argument("--out", required=True, help="output folder")
    demo.add_argument("--preset", default="android", help="phantom preset (default: android)")
    demo.add_argument("--contrast", default="t1", choices=["t1", "dixon", "ct", "t2fs"])
    demo.add_argument("--shape", type=_triple(int), default=(192, 128, 160),
                      help="grid size I,J,K (default: 192,128,160)")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--quiet", action="store_true",
                      help="no progress bar (it shows on a terminal's stderr only)")
    demo.add_argument("--profile", action="store_true",
                      help="print each stage's time and peak memory as a table at the end")

    ph = command("phantom", help="generate a phantom subject: scan, labels, truth, meshes")
    ph.add_argument("--out", required=True, help="output folder")
    ph.add_argument("--config", help="YAML with 'phantom:' and 'scan:' sections "
                                     "(see sample_configs/phantom_*.yaml); flags override it")
    ph.add_argument("--preset", help="subject preset: lean (the reference, default), android, "
                                     "gynoid, athletic, obese, child")
    ph.add_argument("--set", dest="overrides", type=_key_value, action="append", default=[],
                    metavar="KEY=VALUE",
                    help="override a phantom parameter, e.g. --set fat_mm=12 --set "
                         "asymmetry=0.05 (repeatable)")
    ph.add_argument("--random", type=int, metavar="SEED",
                    help="draw a random adult subject with this seed instead of a preset")
    ph.add_argument("--seed", type=int, help="noise and bias-field seed (default 0)")
    ph.add_argument("--contrast", choices=["t1", "dixon", "ct", "t2fs"], help="default t1")
    ph.add_argument("--shape", type=_triple(int), help="grid size I,J,K (default 128,128,160)")
    ph.add_argument("--spacing", type=_triple(float),
                    help="voxel size in mm, e.g. 1,1,3 (default: fit the region to the shape)")
    ph.add_argument("--region", help="field of view: whole, trunk (default), thorax, abdomen, "
                                     "pelvis, lumbar, thighs, head")
    ph.add_argument("--axcodes", help="voxel axis directions (default RAS)")
    ph.add_argument("--noise", type=float, help="noise level (default 0.02)")
    ph.add_argument("--bias", type=float, help="MRI bias field amplitude (default 0.2)")
    ph.add_argument("--no-meshes", dest="meshes", action="store_false",
                    help="skip the meshes and the reference manifest (faster)")
    ph.add_argument("--mesh-step", type=float, default=2.0,
                    help="grid step of the structure meshes in mm (default: 2)")

    fm = command("fatmap", help="segment skin and fat in a scan and measure the fat "
                                "thickness under every skin voxel")
    fm.add_argument("scan", help="NIfTI, NRRD, MetaImage or DICOM folder (for Dixon: the fat "
                                 "image)")
    fm.add_argument("--out", required=True, help="output folder")
    _chain_options(fm, contrasts=["auto", "t1", "dixon", "ct", "fat", "t2fs"])
    fm.add_argument("--skin-mm", type=float, help="skin thickness (default 2)")
    fm.add_argument("--no-bias-correction", dest="bias_correction", action="store_const",
                    const=False, help="skip N4 bias-field correction (MRI)")
    fm.add_argument("--reference", help="also register a reference skin and bake the fat map "
                                        "in its (u,v) space: 'phantom' (built in) or a folder "
                                        "of meshes with a manifest, or a reference config")
    fm.add_argument("--texture-size", type=int, help="fat map texels per side (default 512)")

    tr = command("transfer", help="transfer a reference anatomy (bones, muscles, organs) "
                                  "into a scan or a skin mesh")
    tr.add_argument("target", help="a scan (its fat map is computed) or a skin mesh "
                                   "(.vtp/.ply/.obj/.stl, RAS mm) with --fatmap")
    tr.add_argument("--reference", default="phantom",
                    help="'phantom' (built in, default) or a folder of meshes with a manifest, "
                         "or a reference config")
    tr.add_argument("--fatmap", help="the target's fat map (.npz) on this reference (a mesh "
                                     "target needs one; a scan's is measured)")
    tr.add_argument("--out", required=True, help="output folder")
    _chain_options(tr, contrasts=["auto", "t1", "dixon", "ct", "fat", "t2fs"])
    tr.add_argument("--mesh-step", type=float, default=2.0,
                    help="grid step (mm) of the built-in reference's structure meshes")
    tr.add_argument("--constraints", metavar="LABELS",
                    help="the subject's own labels for some structures (a label map on any "
                         "grid over the scan): each structure --constraints-map names is "
                         "fitted onto its label and held by the transfer")
    tr.add_argument("--constraints-map", metavar="MAP",
                    help="with --constraints: structure -> label ids or names, as for "
                         "validate --map (sample_configs/constraints_map_*.yaml)")
    _found_option(tr)

    va = command("validate", help="compare a transfer's structures with a reference "
                                  "segmentation: report.html, metrics CSV and JSON")
    va.add_argument("result", help="a 'mri-anatomy transfer' output folder")
    va.add_argument("--labels", required=True, help="the reference segmentation (label map)")
    va.add_argument("--map", required=True,
                    help="name map YAML: structure -> label ids or names "
                         "(sample_configs/validate_map_*.yaml)")
    va.add_argument("--image", help="scan to draw the contours on (default: the transfer's "
                                    "recorded input when it exists)")
    va.add_argument("--convention", choices=["radiological", "neurological"],
                    default="radiological", help="slice display convention")
    va.add_argument("--out", required=True, help="output folder")

    fe = command("fat-edit", help="make a fat map from a few numbers per bone (bounded "
                                  "biharmonic weights from the bones)")
    fe.add_argument("target", help="a 'mri-anatomy transfer' output folder (its registered "
                                   "skin and bones), or a skin mesh (RAS mm)")
    fe.add_argument("--reference", default="phantom",
                    help="for a skin mesh: 'phantom' (default) or a reference folder/config")
    fe.add_argument("--params", required=True,
                    help="editor YAML (sample_configs/fat_editor_*.yaml)")
    fe.add_argument("--texture-size", type=int, help="fat map texels per side")
    fe.add_argument("--out", required=True, help="output folder")

    ba = command("batch", help="fat maps of a cohort (BIDS dataset or CSV manifest) on "
                               "dask.distributed, in a BIDS-derivatives layout")
    ba.add_argument("input", help="a BIDS dataset folder or a CSV manifest (subject, scan, "
                                  "optional contrast, session, labels, constraints)")
    ba.add_argument("--out", required=True, help="derivatives folder")
    ba.add_argument("--scheduler", help="address of a running dask scheduler (default: a "
                                        "local cluster)")
    ba.add_argument("--workers", type=int, default=2, help="local cluster workers (default 2)")
    ba.add_argument("--config", help="YAML with any of the sections segment:, forest:, "
                                     "register:, fatmap:, transfer:")
    ba.add_argument("--init", choices=["auto", "moments", "search", "identity"],
                    help="initial alignment of the reference skin (default auto)")
    ba.add_argument("--transfer", action="store_true",
                    help="also register the reference and transfer its anatomy into every "
                         "subject")
    ba.add_argument("--reference", default="phantom",
                    help="the reference for --transfer: 'phantom' (built in) or a reference "
                         "folder or config")
    ba.add_argument("--map", dest="name_map",
                    help="with --transfer: a name map (as for validate) to compare each "
                         "transfer with the subject's labels (the manifest's labels column)")
    _found_option(ba)
    ba.add_argument("--constraints-map", metavar="MAP",
                    help="with --transfer: structures to hold to each subject's own labels "
                         "(the manifest's constraints column), as for transfer")
    ba.add_argument("--force", action="store_true", help="redo subjects already complete")
    ba.add_argument("--quiet", action="store_true",
                    help="no progress bar (it shows on a terminal's stderr only)")

    da = command("data", help="sample scans to try it on: list them, fetch them into the "
                              "user cache (with their licence and citation)")
    dsub = da.add_subparsers(dest="data_command", required=True, metavar="ACTION")
    dsub.add_parser("list", parents=[common], help="the sample datasets, their licence and "
                                                   "whether they are at hand")
    df = dsub.add_parser("fetch", parents=[common], help="fetch datasets (or a group, e.g. "
                                                         "mr_abdomen_chaos) and print paths")
    df.add_argument("names", nargs="+", metavar="NAME")
    df.add_argument("--mirror", help="a server laid out as the offline copy, instead of the "
                                     "origins")
    df.add_argument("--cache", help="where to keep the files (default: "
                                    "MRI_ANATOMY_DATA_CACHE or ~/.cache/mri_anatomy/data)")
    df.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def _params(args) -> PipelineParams:
    """The run's parameters: ``--config`` (every section optional), then the options."""
    params = PipelineParams.from_file(args.config) if args.config else PipelineParams()
    changes: dict[str, dict] = {}
    contrast = getattr(args, "contrast", None)
    if contrast is None and getattr(args, "water", None) and \
            params.segment.contrast == "auto":
        contrast = "dixon"                # a water image says so
    for section, key, value in (("segment", "contrast", contrast),
                                ("segment", "skin_mm", getattr(args, "skin_mm", None)),
                                ("segment", "bias_correction",
                                 getattr(args, "bias_correction", None)),
                                ("register", "init", getattr(args, "init", None)),
                                ("fatmap", "texture_size", getattr(args, "texture_size", None)),
                                ("constrain", "found", getattr(args, "found", None))):
        if value is not None:
            changes.setdefault(section, {})[key] = value
    return params.updated(changes, source="the command's options") if changes else params


def _reading(args) -> dict:
    """How the options say a scan is read (:func:`~mri_anatomy.io.load_volume`)."""
    return {"volume": args.volume, "series_uid": args.series,
            "resample_slices": args.resample_slices,
            "nan_as_background": args.nan_as_background}


def _scan(source, args, params: PipelineParams):
    """The scan ``source`` (for Dixon, its fat and water images), refused when bad or too
    large: (the image, what :func:`~mri_anatomy.pipeline.run` takes)."""
    image = load_volume(source, **_reading(args))
    check_fatmap_memory(image.shape, source)
    if params.segment.contrast != "dixon":
        if args.water:
            raise InputError(args.water, f"--water is for --contrast dixon, not "
                                         f"{params.segment.contrast}")
        return image, image
    if not args.water:
        raise InputError(source, "--contrast dixon needs --water WATER_IMAGE (the scan is the "
                                 "fat image)")
    water = load_volume(args.water, **_reading(args))
    if not water.same_grid(image):
        raise InputError(args.water, f"the water image is not on the grid of the fat image "
                                     f"{source}")
    return image, {"fat": image, "water": water}


def _inputs(*paths):
    return [p for p in paths if p is not None and str(p) != "phantom"]


def _fatmap(args, argv) -> int:
    params = _params(args)
    inputs = _inputs(args.scan, args.water, args.config, args.reference)
    check_folder(args.out, inputs=inputs)
    _, target = _scan(args.scan, args, params)
    # the structures place a partial scan by its content (place: method: skin: the skin only)
    stages = Stages(False if args.quiet else "auto")
    reference = None
    if args.reference:
        with stages.stage("reference", "building the reference"):
            reference = get_reference(args.reference,
                                      structures=params.place.method != "skin", step_mm=4.0)
    result = run(target, reference=reference, params=params, transfer=False,
                 source=args.scan, progress=stages)
    save_result(result, args.out, figures=result_figures(result, title=str(args.scan)),
                inputs=inputs, command=["mri-anatomy", *argv])
    overall = result.summary["overall"]
    if overall.get("n"):
        print(f"{overall['n']} skin voxels with fat: median {overall['median_mm']:.1f} mm, "
              f"90th percentile {overall['p90_mm']:.1f} mm "
              f"(segment {result.timings['segment_s']:.1f} s, forest "
              f"{result.timings['forest_s']:.1f} s)")
    else:
        print("no subcutaneous fat found")
    _say_placement(result, args.scan)
    if result.registration is not None:
        d = result.diagnostics["registration"]
        print(f"registered {result.reference} ({d['init']} start): mean distance "
              f"{d['mean_distance_mm']:.2f} mm over {100 * d['overlap_share']:.0f}% of its "
              f"skin; fat map {result.fatmap}")
    _say_profile(args, stages)
    print(f"wrote {args.out}")
    return 0


def _say_profile(args, stages: Stages) -> None:
    """With ``--profile``: each stage's time and peak memory, as a table."""
    if args.profile:
        print(stages.table())


def _say_placement(result, source) -> None:
    """The placement on stdout, what it warns of on stderr."""
    placed = result.diagnostics.get("placement")
    if placed:
        print(f"placed {result.reference} from the image: its height {placed['height_mm']:.0f} "
              f"mm at the scan's centre (confidence {placed['confidence']:.2f}, runner-up "
              f"{placed['runner_up_height_mm']:.0f} mm; {placed['seconds']:.1f} s)")
    for note in result.diagnostics.get("notes", []):
        print(f"{source}: warning: {note}", file=sys.stderr)


def _transfer(args, argv) -> int:
    if not 0.25 <= args.mesh_step <= 50:
        raise ValueError(f"--mesh-step must be 0.25 to 50 mm, got {args.mesh_step:g}")
    params = _params(args)
    inputs = _inputs(args.target, args.water, args.fatmap, args.config, args.reference,
                     args.constraints, args.constraints_map)
    check_folder(args.out, inputs=inputs)
    is_mesh = suffix_of(args.target) in SURFACE_SUFFIXES
    # the inputs are read (and refused when bad) before the reference is built
    if is_mesh:
        if not args.fatmap:
            raise InputError(args.target, "a skin mesh target needs --fatmap (its fat "
                                          "thickness in the reference's (u,v) space)")
        if params.transfer.erosion == "forest":
            raise InputError(args.config, "transfer: erosion: forest follows a scan's forest "
                                          "of shortest paths; a skin mesh target has none (use "
                                          "normals)")
        target = load_surface(args.target)
    else:
        _, target = _scan(args.target, args, params)
    fatmap = load_fatmap(args.fatmap) if args.fatmap else None
    constraint_labels = _constraint_labels(args, None if is_mesh else target)
    stages = Stages(False if args.quiet else "auto")
    t0 = time.perf_counter()
    with stages.stage("reference", "building the reference"):
        reference = get_reference(args.reference, structures=True, step_mm=args.mesh_step)
    stages.close()
    print(f"{reference} in {time.perf_counter() - t0:.1f} s")
    if not reference.structures:
        raise InputError(args.reference, "the reference holds no structures to transfer")
    if fatmap is not None and fatmap.reference != reference.name:
        raise InputError(args.fatmap, f"was baked on reference {fatmap.reference!r}, not "
                                      f"{reference.name!r}")
    constraints = None
    if constraint_labels is not None:
        constraints = constraint_targets(constraint_labels, args.constraints_map, reference,
                                         params=params.constrain, source=args.constraints)
    result = run(target, reference=reference, params=params, fatmap=fatmap,
                 transfer=True, constraints=constraints, source=args.target, progress=stages)
    for note in result.diagnostics.get("target_repairs", []):
        print(f"{args.target}: {note}", file=sys.stderr)
    _say_placement(result, args.target)
    save_result(result, args.out, figures=result_figures(result, title=str(args.target)),
                inputs=inputs, command=["mri-anatomy", *argv])
    fold = result.diagnostics["transfer"]["foldovers"]
    print(f"{result.transfer}; {fold['nonpositive_voxels']} voxels with Jacobian <= 0")
    _say_constraints(result.diagnostics.get("constraints"))
    _say_refinement(result.diagnostics.get("refinement"))
    _say_profile(args, stages)
    print(f"wrote {args.out}")
    return 0


def _constraint_labels(args, target):
    """The label map of ``--constraints``, read and checked against the scan (and its map
    checked) before any work; None without it."""
    if bool(args.constraints) != bool(args.constraints_map):
        raise ValueError("--constraints LABELS and --constraints-map MAP go together")
    if not args.constraints:
        return None
    check_name_map(args.constraints_map)
    labels = load_labels(args.constraints)
    if target is not None:
        scan = target if not isinstance(target, dict) else target["fat"]
        check_overlap(labels, scan, args.constraints, args.target)
    return labels


def _say_constraints(record) -> None:
    """One line per constrained structure: its fit and what overlaps it."""
    if not record:
        return
    for name, fit in record["structures"].items():
        print(f"constraint {name}: fitted to labels {fit['label_ids']} within "
              f"{fit['residual_mm']:.1f} mm, {100 * fit['coverage']:.0f}% of it in the scan")
    for name, why in record.get("refused", {}).items():
        print(f"constraint {name}: {why}")
    overlap = record.get("overlap", {})
    if overlap:
        print(f"constraints: at most {100 * overlap['max_share']:.1f}% of another structure "
              f"inside a constrained label")


def _say_refinement(record) -> None:
    """One line on the image-driven refinement, when it was tried."""
    if not record:
        return
    if not record["applied"]:
        print(f"refinement: {record['reason']}")
        return
    moved = {k: v for k, v in record.get("translations_mm", {}).items() if v is not None}
    if moved:
        scales = record.get("scales", {})

        def scaled(name):
            scale = scales.get(name)
            return f" scaled {scale:.2f}" if scale is not None and abs(scale - 1) > 5e-3 else ""

        print("refinement: " + ", ".join(f"{k} moved {sum(x * x for x in v) ** 0.5:.1f} mm"
                                         + scaled(k) for k, v in moved.items()))
    else:
        print(f"refinement: B-spline, Jacobian {record['jacobian_min']:.2f}-"
              f"{record['jacobian_max']:.2f}")


def _phantom(args, argv) -> int:
    import numpy as np

    params, scan = (load_phantom_config(args.config) if args.config
                    else (PhantomParams(), ScanParams()))
    overrides = dict(args.overrides)
    if args.random is not None:
        params = PhantomParams.random(np.random.default_rng(args.random), **overrides)
    elif args.preset is not None:
        params = PhantomParams.preset(args.preset, **overrides)
    elif overrides:
        params = phantom_from_section({**params.to_dict(), **overrides}, source="--set")
    flags = {"contrast": args.contrast, "shape": args.shape, "spacing_mm": args.spacing,
             "region": args.region, "axcodes": args.axcodes, "noise": args.noise,
             "bias": args.bias, "seed": args.seed}
    scan = ScanParams.from_dict({**scan.to_dict(),
                                 **{k: v for k, v in flags.items() if v is not None}})
    check_folder(args.out, inputs=_inputs(args.config))
    t0 = time.perf_counter()
    subject = make_subject(params, scan)
    print(f"{subject} in {time.perf_counter() - t0:.1f} s")
    out = write_subject(subject, args.out, meshes=args.meshes, mesh_step_mm=args.mesh_step,
                        command=["mri-anatomy", *argv])
    print(f"wrote {out}")
    return 0


def _validate(args, argv) -> int:
    inputs = _inputs(args.labels, args.map, args.image)
    read_record(args.result, kinds=("fatmap", "transfer"))   # refused before any work
    check_folder(args.out, inputs=inputs + [args.result])
    result = load_result(args.result)
    labels = load_labels(args.labels)
    comparison = compare(result, labels, load_name_map(args.map, labels))
    # the contours are drawn on the given image, else on the scan the transfer recorded
    image = None
    candidates = [args.image] if args.image else [
        i.get("path") for i in result.provenance.get("inputs", [])]
    for path in candidates:
        if path and Path(path).exists() and suffix_of(path) not in SURFACE_SUFFIXES:
            try:
                image = load_volume(path)
                check_overlap(labels, image, args.labels, path)
                break
            except InputError:
                image = None
                if args.image:
                    raise
    figures = comparison_figures(comparison, image, convention=args.convention,
                                 source=args.result, labels_source=args.labels)
    save_report(comparison, args.out, figures=figures,
                inputs=inputs + [Path(args.result) / "result.json"],
                command=["mri-anatomy", *argv], parameters={"convention": args.convention})
    print(comparison.table())
    print(f"wrote {Path(args.out) / 'report.html'}")
    return 0


def _fat_edit(args, argv) -> int:
    check_folder(args.out, inputs=_inputs(args.target, args.params))
    editor = load_editor_params(args.params, texture_size=args.texture_size)
    target = Path(args.target)
    edit = fat_edit(load_result(target) if target.is_dir() else load_surface(target), editor,
                    reference=args.reference, source=target, params_source=args.params)
    for note in edit.notes:
        print(f"{args.target}: {note}", file=sys.stderr)
    save_fat_edit(edit, args.out, figures=fat_edit_figures(edit),
                  inputs=_inputs(args.target, args.params), command=["mri-anatomy", *argv])
    print(f"wrote {Path(args.out) / 'fatmap.npz'} and {Path(args.out) / 'fatmap.png'}")
    return 0


def _batch(args, argv) -> int:
    if args.workers < 1:
        raise ValueError(f"--workers must be at least 1, got {args.workers}")
    if args.name_map and not args.transfer:
        raise ValueError("--map compares transfers with labels: it needs --transfer")
    params = _params(args)
    if args.constraints_map and not args.transfer:
        raise ValueError("--constraints-map holds structures in transfers: it needs --transfer")
    for given in (args.name_map, args.constraints_map):  # refused now, not once per subject
        if given:
            check_name_map(given)
    batch = BatchParams(params, transfer=args.transfer, reference=args.reference,
                        name_map=str(Path(args.name_map).resolve()) if args.name_map else None,
                        constraints_map=str(Path(args.constraints_map).resolve())
                        if args.constraints_map else None)
    shown = not args.quiet and sys.stderr.isatty()
    rows = run_batch(args.input, args.out, batch, scheduler=args.scheduler,
                     workers=args.workers, force=args.force,
                     progress=sys.stderr if shown else None)
    failed = [r for r in rows if r["status"] == "failed"]
    print(f"{len(rows)} subjects: {len(rows) - len(failed)} done, {len(failed)} failed; "
          f"summary in {Path(args.out) / 'summary.tsv'}")
    for r in failed:
        print(f"  sub-{r['subject']}: {r['error']}", file=sys.stderr)
    return 1 if failed else 0


def _demo(args, argv) -> int:
    params = DemoParams(preset=args.preset, contrast=args.contrast, shape=args.shape,
                        seed=args.seed)
    stages = Stages(False if args.quiet else "auto")
    t0 = time.perf_counter()
    files = run_demo(args.out, params, command=["mri-anatomy", *argv], progress=stages)
    _say_profile(args, stages)
    print(f"demo done in {time.perf_counter() - t0:.1f} s; look at {files['figure']}")
    return 0


def _data(args, argv) -> int:
    from . import datasets

    if args.data_command == "list":
        root = datasets.offline_root()
        print(f"offline copy: {root} (MRI_ANATOMY_DATA)" if root else
              f"cache: {datasets.cache_dir()} (MRI_ANATOMY_DATA_CACHE to move it)")
        for name in datasets.names():
            d = datasets.info(name)
            here = "at hand" if datasets.where(name) else \
                "to fetch" if all(f.origin for f in d.files) else "offline copy only"
            print(f"{name:24s} {len(d.files):3d} files  {here:17s} {d.licence.split(' (')[0]}")
        print("groups: " + ", ".join(f"{g} ({len(v)} datasets)"
                                     for g, v in datasets.GROUPS.items()))
        return 0
    wanted = []
    for name in args.names:
        wanted += datasets.GROUPS.get(name, (name,))
    for name in wanted:
        datasets.info(name)                     # every name checked before any download
    progress = not args.quiet and sys.stderr.isatty()
    for name in wanted:
        files = datasets.fetch(name, mirror=args.mirror, cache=args.cache, progress=progress)
        d = datasets.info(name)
        print(f"{name} ({d.licence}; cite: {d.citation})")
        for role, path in files.items():
            print(f"  {role}: {path}")
    return 0


COMMANDS = {"demo": _demo, "phantom": _phantom, "fatmap": _fatmap, "transfer": _transfer,
            "validate": _validate, "fat-edit": _fat_edit, "batch": _batch, "data": _data}


def _fault(command: str, exc: BaseException) -> str:
    """What a user is told of a fault that is not the input's: one line."""
    if isinstance(exc, MemoryError):
        return (f"mri-anatomy {command}: error: ran out of memory; crop the scan or resample it "
                f"to coarser voxels (no result was written)")
    if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EROFS,
                                                  errno.EACCES):
        where = f" {exc.filename}" if exc.filename else ""
        return (f"mri-anatomy {command}: error: cannot write{where}: {exc.strerror}; no result "
                f"was written (an earlier one is left as it was)")
    return (f"mri-anatomy {command}: internal error: {type(exc).__name__}: {one_line(exc)} "
            f"(rerun with --debug for the traceback, and report it)")


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status (0 ok, 1 a fault during the run or some batch
    subjects failed, 2 bad input or arguments, 130 interrupted). Errors are one line on
    stderr; ``--debug`` shows the traceback."""
    if "MPLBACKEND" not in os.environ:   # the command draws into files, never on a screen
        import matplotlib

        matplotlib.use("Agg")
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parser().parse_args(argv)
    import SimpleITK

    # ITK's warnings are many lines long; what they warn of (a DICOM series with uneven
    # slices) is checked and said in one line
    SimpleITK.ProcessObject_SetGlobalWarningDisplay(getattr(args, "debug", False))
    debug = getattr(args, "debug", False)
    try:
        return COMMANDS[args.command](args, argv)
    except (InputError, ValueError) as exc:
        # input and parameter errors name the file or the parameter; no traceback for users
        if debug:
            raise
        print(f"mri-anatomy {args.command}: error: {one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        if debug:
            raise
        if args.command == "batch":
            print(f"mri-anatomy batch: interrupted; the subjects finished are in "
                  f"{Path(args.out) / 'summary.tsv'}, and the same command again goes on "
                  f"with the rest", file=sys.stderr)
        else:
            print(f"mri-anatomy {args.command}: interrupted; no result was written (an "
                  f"earlier one is left as it was)", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # what reads the output stopped reading (``| head``): nothing more to say, and
        # Python's own flush at exit must not say it either
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except Exception as exc:   # a fault of the run, not of the input: one line, exit 1
        if debug:
            raise
        print(_fault(args.command, exc), file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
