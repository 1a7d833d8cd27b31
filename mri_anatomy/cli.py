"""The ``mri-anatomy`` command: parses arguments and calls the library, nothing more."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from . import __version__
from .errors import InputError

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
    import yaml

    return key.strip(), yaml.safe_load(value)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mri-anatomy",
        description="Anatomy Transfer from MRI: fat maps, reference-anatomy transfer, "
                    "validation on slices.")
    parser.add_argument("--version", action="version", version=f"mri-anatomy {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    demo = sub.add_parser("demo", help="run the built-in demo on the phantom (no data needed)")
    demo.add_argument("--out", required=True, help="output folder")
    demo.add_argument("--preset", default="android", help="phantom preset (default: android)")
    demo.add_argument("--contrast", default="t1", choices=["t1", "dixon", "ct"])
    demo.add_argument("--shape", type=_triple(int), default=(192, 128, 160),
                      help="grid size I,J,K (default: 192,128,160)")
    demo.add_argument("--seed", type=int, default=0)

    ph = sub.add_parser("phantom", help="generate a phantom subject: scan, labels, truth, meshes")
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
    ph.add_argument("--contrast", choices=["t1", "dixon", "ct"], help="default t1")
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
    fm = sub.add_parser("fatmap", help="segment skin and fat in a scan and measure the fat "
                                       "thickness under every skin voxel")
    fm.add_argument("scan", help="NIfTI, NRRD, MetaImage or DICOM folder (for Dixon: the fat "
                                 "image)")
    fm.add_argument("--out", required=True, help="output folder")
    fm.add_argument("--contrast", default="t1", choices=["t1", "dixon", "ct", "fat"],
                    help="t1 (fat-bright MRI, default), dixon (with --water), ct, or fat "
                         "(a fat-only image)")
    fm.add_argument("--water", help="the Dixon water image")
    fm.add_argument("--volume", type=int, help="for a 4-D scan, the volume to use")
    fm.add_argument("--skin-mm", type=float, default=2.0, help="skin thickness (default 2)")
    fm.add_argument("--no-bias-correction", dest="bias_correction", action="store_false",
                    help="skip N4 bias-field correction (MRI)")
    fm.add_argument("--reference", help="also register a reference skin and bake the fat map "
                                        "in its (u,v) space: 'phantom' (built in) or a folder "
                                        "of meshes with a manifest, or a reference config")
    fm.add_argument("--init", choices=["auto", "moments", "search", "identity"],
                    help="initial alignment of the reference (default auto; landmarks or a "
                         "transform go in --config's register: section)")
    fm.add_argument("--config", help="YAML with register: (RegisterParams) and fatmap: "
                                     "(texture_size) sections")
    fm.add_argument("--texture-size", type=int, help="fat map texels per side (default 512)")
    tr = sub.add_parser("transfer", help="transfer a reference anatomy (bones, muscles, organs) "
                                         "into a scan or a skin mesh")
    tr.add_argument("target", help="a scan (its fat map is computed) or a skin mesh "
                                   "(.vtp/.ply/.obj/.stl, RAS mm) with --fatmap")
    tr.add_argument("--reference", default="phantom",
                    help="'phantom' (built in, default) or a folder of meshes with a manifest, "
                         "or a reference config")
    tr.add_argument("--fatmap", help="the target's fat map (.npz) on this reference (a mesh "
                                     "target needs one; a scan's is measured)")
    tr.add_argument("--out", required=True, help="output folder")
    tr.add_argument("--contrast", default="t1", choices=["t1", "ct", "fat"],
                    help="the scan's contrast (default t1)")
    tr.add_argument("--init", choices=["auto", "moments", "search", "identity"],
                    help="initial alignment of the reference skin (default auto)")
    tr.add_argument("--config", help="YAML with register:, fatmap: and transfer: sections")
    tr.add_argument("--mesh-step", type=float, default=2.0,
                    help="grid step (mm) of the built-in reference's structure meshes")
    va = sub.add_parser("validate", help="compare a transfer's structures with a reference "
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
    fe = sub.add_parser("fat-edit", help="make a fat map from a few numbers per bone (bounded "
                                         "biharmonic weights from the bones)")
    fe.add_argument("target", help="a 'mri-anatomy transfer' output folder (its registered "
                                   "skin and bones), or a skin mesh (RAS mm)")
    fe.add_argument("--reference", default="phantom",
                    help="for a skin mesh: 'phantom' (default) or a reference folder/config")
    fe.add_argument("--params", required=True,
                    help="editor YAML (sample_configs/fat_editor_*.yaml)")
    fe.add_argument("--texture-size", type=int, help="fat map texels per side")
    fe.add_argument("--out", required=True, help="output folder")
    ba = sub.add_parser("batch", help="fat maps of a cohort (BIDS dataset or CSV manifest) on "
                                      "dask.distributed, in a BIDS-derivatives layout")
    ba.add_argument("input", help="a BIDS dataset folder or a CSV manifest (subject, scan, "
                                  "optional contrast, session, labels)")
    ba.add_argument("--out", required=True, help="derivatives folder")
    ba.add_argument("--scheduler", help="address of a running dask scheduler (default: a "
                                        "local cluster)")
    ba.add_argument("--workers", type=int, default=2, help="local cluster workers (default 2)")
    ba.add_argument("--config", help="YAML with segment: (SegmentParams), forest: "
                                     "(ForestParams), register:, fatmap: (texture_size) and "
                                     "transfer: sections")
    ba.add_argument("--transfer", action="store_true",
                    help="also register the reference and transfer its anatomy into every "
                         "subject (sub-XX/anat/transfer/)")
    ba.add_argument("--reference", default="phantom",
                    help="the reference for --transfer: 'phantom' (built in) or a reference "
                         "folder or config")
    ba.add_argument("--map", dest="name_map",
                    help="with --transfer: a name map (as for validate) to compare each "
                         "transfer with the subject's labels (the manifest's labels column)")
    ba.add_argument("--force", action="store_true", help="redo subjects already complete")
    return parser


def _register_params(config: dict, args):
    from .config import section_to
    from .register import RegisterParams

    register = dict(config.get("register", {}))
    if getattr(args, "init", None):
        register["init"] = args.init
    for key in ("landmarks_reference", "landmarks_subject", "radii_mm", "search_scales"):
        if key in register and isinstance(register[key], list):
            register[key] = tuple(tuple(v) if isinstance(v, list) else v for v in register[key])
    return section_to(RegisterParams, register, source=args.config or "--init",
                      section="register")


def _transfer(args, argv) -> int:
    from pathlib import Path

    from .config import load_config, section_to
    from .errors import InputError
    from .fatmap import load_fatmap
    from .io import SURFACE_SUFFIXES, load_surface, load_volume
    from .io._atomic import suffix_of
    from .pipeline import (FatmapParams, TransferPipelineParams, check_fatmap_memory, fatmap,
                           resolve_reference, write_transfer)
    from .register import register_skin
    from .segment import SegmentParams
    from .transfer import TransferParams, transfer

    config = load_config(args.config, sections=("register", "fatmap", "transfer")) \
        if args.config else {}
    register = _register_params(config, args)
    tparams = section_to(TransferParams, dict(config.get("transfer", {})),
                         source=args.config or "transfer", section="transfer")
    size = int(config.get("fatmap", {}).get("texture_size", 512))
    params = TransferPipelineParams(
        FatmapParams(segment=SegmentParams(contrast=args.contrast), register=register,
                     texture_size=size), tparams)
    inputs = [args.target] + ([args.fatmap] if args.fatmap else []) + \
        ([args.reference] if args.reference != "phantom" else [])
    # the inputs are read (and refused when bad) before the reference is built
    target = Path(args.target)
    is_mesh = suffix_of(target) in SURFACE_SUFFIXES
    if is_mesh and tparams.erosion == "forest":
        raise InputError(args.config, "transfer: erosion: forest follows a scan's forest of "
                                      "shortest paths; a skin mesh target has none (use "
                                      "normals)")
    if is_mesh:
        if not args.fatmap:
            raise InputError(target, "a skin mesh target needs --fatmap (its fat thickness "
                                     "in the reference's (u,v) space)")
        from .mesh_ops import skin_surface

        skin, repairs = skin_surface(load_surface(target), target)
        for note in repairs:
            print(f"{target}: {note}", file=sys.stderr)
        image, fat = None, None
    else:
        image = load_volume(target)
        check_fatmap_memory(image.shape, target)
        if "grid_mm" not in config.get("transfer", {}):
            # the fields need no finer grid than the scan's voxels
            import dataclasses

            from .transfer import grid_for_spacing

            params = dataclasses.replace(params, transfer=dataclasses.replace(
                params.transfer, grid_mm=grid_for_spacing(image.spacing)))
    fm = load_fatmap(args.fatmap) if args.fatmap else None
    t0 = time.perf_counter()
    reference = resolve_reference(args.reference, structures=True, step_mm=args.mesh_step)
    print(f"{reference} in {time.perf_counter() - t0:.1f} s")
    if not reference.structures:
        raise InputError(args.reference, "the reference holds no structures to transfer")
    if fm is not None and fm.reference != reference.name:
        raise InputError(args.fatmap, f"was baked on reference {fm.reference!r}, not "
                                      f"{reference.name!r}")
    if is_mesh:
        registration = register_skin(reference, skin, register)
    else:
        fat = fatmap(image, params=params.fatmap, reference=reference)
        registration = fat.registration
        fm = fm if fm is not None else fat.fatmap
    result = transfer(reference, registration, fm, params.transfer,
                      forest=None if fat is None else fat.forest)
    files = write_transfer(reference, result, args.out, image=image, fat=fat, params=params,
                           inputs=inputs, command=["mri-anatomy", *argv])
    fold = result.diagnostics["foldovers"]
    print(f"{result}; {fold['nonpositive_voxels']} voxels with Jacobian <= 0")
    print(f"wrote {files['record'].parent}")
    return 0


def _fatmap(args, argv) -> int:
    from .io import load_volume
    from .pipeline import FatmapParams, check_fatmap_memory, fatmap, write_fatmap
    from .segment import SegmentParams

    from .config import load_config
    from .pipeline import resolve_reference

    config = load_config(args.config, sections=("register", "fatmap")) if args.config else {}
    register = _register_params(config, args)
    size = config.get("fatmap", {}).get("texture_size", 512)
    if args.texture_size:
        size = args.texture_size
    params = FatmapParams(segment=SegmentParams(contrast=args.contrast, skin_mm=args.skin_mm,
                                                bias_correction=args.bias_correction),
                          register=register, texture_size=int(size))
    image = load_volume(args.scan, volume=args.volume)
    check_fatmap_memory(image.shape, args.scan)
    reference = resolve_reference(args.reference) if args.reference else None
    inputs = [args.scan]
    if args.contrast == "dixon":
        if not args.water:
            raise ValueError("--contrast dixon needs --water WATER_IMAGE (the scan is the fat "
                             "image)")
        water = load_volume(args.water, volume=args.volume)
        if not water.same_grid(image):
            raise ValueError(f"{args.water}: the water image is not on the fat image's grid")
        source = {"fat": image, "water": water}
        inputs.append(args.water)
    else:
        source = image
    if args.reference and args.reference != "phantom":
        inputs.append(args.reference)
    result = fatmap(source, params=params, reference=reference)
    files = write_fatmap(result, args.out, image=image, inputs=inputs,
                         command=["mri-anatomy", *argv], title=f"fat thickness, {args.scan}")
    overall = result.summary["overall"]
    if overall.get("n"):
        print(f"{overall['n']} skin voxels with fat: median {overall['median_mm']:.1f} mm, "
              f"90th percentile {overall['p90_mm']:.1f} mm "
              f"(segment {result.timings['segment_s']:.1f} s, forest "
              f"{result.timings['forest_s']:.1f} s)")
    else:
        print("no subcutaneous fat found")
    if result.registration is not None:
        d = result.registration.diagnostics
        print(f"registered {result.reference_name} ({d['init']} start): mean distance "
              f"{d['mean_distance_mm']:.2f} mm over {100 * d['overlap_share']:.0f}% of its "
              f"skin; fat map {result.fatmap}")
    print(f"wrote {files['fatmap.json'].parent}")
    return 0


def _phantom(args, argv) -> int:
    import numpy as np

    from .phantom import PhantomParams, ScanParams, load_phantom_config, make_subject
    from .phantom._config import phantom_from_section
    from .phantom._write import write_subject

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
    t0 = time.perf_counter()
    subject = make_subject(params, scan)
    print(f"{subject} in {time.perf_counter() - t0:.1f} s")
    out = write_subject(subject, args.out, meshes=args.meshes, mesh_step_mm=args.mesh_step,
                        command=["mri-anatomy", *argv])
    print(f"wrote {out}")
    return 0


def _validate(args, argv) -> int:
    from .validate import validate_result

    files = validate_result(args.result, args.labels, args.map, args.out,
                            image_path=args.image, convention=args.convention,
                            command=["mri-anatomy", *argv])
    print(f"wrote {files['report']}")
    return 0


def _fat_edit(args, argv) -> int:
    from .fat_editor import run_fat_edit

    files = run_fat_edit(args.target, args.params, args.out, reference=args.reference,
                         texture_size=args.texture_size, command=["mri-anatomy", *argv])
    print(f"wrote {files['fatmap']} and {files['png']}")
    return 0


def _batch(args, argv) -> int:
    from .batch import BatchParams, run_batch
    from .config import load_config, section_to
    from .pipeline import FatmapParams
    from .segment import SegmentParams
    from .thickness import ForestParams
    from .transfer import TransferParams

    if args.workers < 1:
        raise ValueError(f"--workers must be at least 1, got {args.workers}")
    if args.name_map and not args.transfer:
        raise ValueError("--map compares transfers with labels: it needs --transfer")
    config = load_config(args.config, sections=("segment", "forest", "register", "fatmap",
                                                "transfer")) if args.config else {}
    source = args.config or "batch"
    extra = set(config.get("fatmap", {})) - {"texture_size"}
    if extra:
        raise InputError(source, f"fatmap: unknown keys {sorted(extra)} (known: texture_size)")
    fatmap = FatmapParams(
        texture_size=int(config.get("fatmap", {}).get("texture_size", 512)),
        segment=section_to(SegmentParams, dict(config.get("segment", {})), source=source,
                           section="segment"),
        forest=section_to(ForestParams, dict(config.get("forest", {})), source=source,
                          section="forest"),
        register=_register_params(config, args))
    transfer = section_to(TransferParams, dict(config.get("transfer", {})), source=source,
                          section="transfer") if args.transfer else None
    if args.name_map:  # a bad map is refused now, not once per subject
        load_config(args.name_map, sections=("structures", "labels"))
    params = BatchParams(fatmap, transfer, reference=args.reference,
                         name_map=str(Path(args.name_map).resolve()) if args.name_map else None,
                         grid_from_scan="grid_mm" not in config.get("transfer", {}))
    rows = run_batch(args.input, args.out, params, scheduler=args.scheduler,
                     workers=args.workers, force=args.force)
    failed = [r for r in rows if r["status"] == "failed"]
    print(f"{len(rows)} subjects: {len(rows) - len(failed)} done, {len(failed)} failed; "
          f"summary in {Path(args.out) / 'summary.tsv'}")
    for r in failed:
        print(f"  sub-{r['subject']}: {r['error']}", file=sys.stderr)
    return 1 if failed else 0


def _demo(args, argv) -> int:
    from .demo import DemoParams, run_demo

    params = DemoParams(preset=args.preset, contrast=args.contrast, shape=args.shape,
                        seed=args.seed)
    t0 = time.perf_counter()
    files = run_demo(args.out, params, command=["mri-anatomy", *argv])
    print(f"demo done in {time.perf_counter() - t0:.1f} s; look at {files['figure']}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status (0 ok, 2 bad input or arguments)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = _parser()
    args = parser.parse_args(argv)
    commands = {"demo": _demo, "phantom": _phantom, "fatmap": _fatmap, "transfer": _transfer,
                "validate": _validate, "fat-edit": _fat_edit,
                "batch": _batch}
    try:
        return commands[args.command](args, argv)
    except InputError as exc:
        print(f"mri-anatomy {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:
        # parameter errors from the library name the parameter; no traceback for users
        print(f"mri-anatomy {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
