"""Placement from the scan's content, against the skin-only search, in one table.

    python benchmarks/bench_placement.py                     # 12 phantom bands + real scans
    python benchmarks/bench_placement.py --bands 40 --no-real
    python benchmarks/bench_placement.py --bands 0 --no-real --speed   # the 256x256x200 timing

Phantom bands: random regions (thorax, abdomen, pelvis, thighs), heights 6-30 cm, contrasts
(t1, dixon, ct, t2fs), presets (android, gynoid, athletic, obese) moved and tilted in the
scanner, placed on the built-in lean reference; the error along the body axis is the median,
over the landmarks the band holds (vertebral centres, joints; the nearest above and below it
when it holds none, as a thigh band), of the placed reference's landmark minus the subject's.
Real scans: the BodyParts3D reference on the CT torso (lumbar vertebrae, sacrum) and the ten
CHAOS MRI (liver, kidneys, spleen); the median over those structures of the placed reference
structure's centroid minus the label's. Printed per case: the error of the image placement
(refined by the affine image registration), of its search alone (before the refinement) and
of the skin-only search (``register.init: search``), the placement's confidence and seconds;
then the share within 10 mm and the median, and how many of those placed more than 10 mm off
(and of those within) the placement calls ambiguous. Asserts nothing.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

REGIONS = ("thorax", "abdomen", "pelvis", "thighs")
CONTRASTS = ("t1", "dixon", "ct", "t2fs")


def _axial_error(reference, labels, transform, pairs=None):
    """Median over structures of (placed - true) centroid along the superior axis (mm)."""
    from mri_anatomy.affines import apply_affine

    k_axis = int(np.argmax(np.abs(labels.affine[2, :3])))
    names = {s.name for s in reference.structures}
    by_name = {n: i for i, n in labels.names.items()}
    pairs = pairs or {n: [i] for i, n in labels.names.items() if n in names and i}
    errors = []
    for name, ids in pairs.items():
        s = reference.structure(name)
        if s.tissue_class not in ("bone", "organ"):
            continue
        ids = [by_name.get(x, -1) if isinstance(x, str) else x for x in ids]
        ijk = np.argwhere(np.isin(labels.data, ids))
        if len(ijk) < 30:
            continue
        if pairs is not None and len(ids) == 1 and (
                ijk[:, k_axis].min() == 0 or ijk[:, k_axis].max() == labels.shape[k_axis] - 1):
            continue
        true = apply_affine(labels.affine, ijk).mean(0)[2]
        errors.append(apply_affine(transform, s.mesh.points_ras_mm).mean(0)[2] - true)
    return float(np.median(errors)) if errors else float("nan")


def _landmark_error(marks_ref, marks, band, transform):
    """Median over the subject's landmarks (vertebral centres, joints) inside the band
    ``(z_lo, z_hi)`` (or, when it holds none, the nearest above and below it) of the placed
    reference's landmark minus the subject's along the superior axis (mm)."""
    from mri_anatomy.affines import apply_affine

    # the spine's and the legs' (the subjects have no arms: the elbows', wrists' and hands'
    # landmarks lie where arms would hang, inside abdomen and thigh bands)
    names = [n for n in marks if n in marks_ref and n != "sagittal"
             and not n.startswith(("elbow", "wrist", "hand"))]
    z = np.array([marks[n][2] for n in names])
    inside = (z >= band[0]) & (z <= band[1])
    if not inside.any():
        above, below = z > band[1], z < band[0]
        inside = np.zeros(len(z), bool)
        for side in (above, below):
            if side.any():
                inside[np.flatnonzero(side)[np.argmin(np.abs(z[side] - np.mean(band)))]] = True
    placed = apply_affine(transform, np.array([marks_ref[n] for n in names])[inside])[:, 2]
    return float(np.median(placed - z[inside]))


def _row(case, reference, labels, placement, search, seconds, pairs=None, error=None) -> dict:
    """One case's figures, printed as they come. ``error(transform)``: the axial error (else
    the structures' centroids in ``labels``)."""
    error = error or (lambda t: _axial_error(reference, labels, t, pairs))
    row = {"case": case,
           "image_mm": error(placement.transform),
           "search_mm": error(placement.search_transform),
           "skin_mm": error(search),
           "refined": placement.refined, "confidence": placement.confidence,
           "spread_mm": placement.spread_mm, "ambiguous": placement.ambiguous,
           "seconds": seconds}
    print(f"{case:36s} image {row['image_mm']:7.1f} mm (search {row['search_mm']:7.1f}, "
          f"{'refined' if row['refined'] == 'affine' else 'not refined'})  skin "
          f"{row['skin_mm']:7.1f} mm  confidence {row['confidence']:.2f}  spread "
          f"{row['spread_mm']:5.0f} mm{' ambiguous' if row['ambiguous'] else ''}  "
          f"{seconds:.1f} s",
          flush=True)
    return row


def _speed():
    """Placement on a 256x256x200 scan, T1 (the search alone) and CT (the search and the
    affine refinement), the drawing of the reference made beforehand, against the skin-only
    search on the same scan."""
    from mri_anatomy.mesh_ops import mask_surface
    from mri_anatomy.phantom import PhantomParams, ScanParams, make_subject
    from mri_anatomy.placement import _Drawing, place_reference
    from mri_anatomy.reference import phantom_reference
    from mri_anatomy.register import RegisterParams, initial_alignment
    from mri_anatomy.segment import SegmentParams, segment
    from mri_anatomy.tissue_classes import INNER_BODY

    reference = phantom_reference(step_mm=4.0)
    t0 = time.perf_counter()
    _Drawing.of(reference, 5.0)
    drawing = time.perf_counter() - t0
    for contrast in ("t1", "ct"):
        subject = make_subject(PhantomParams.preset("android"),
                               ScanParams(contrast=contrast, shape=(256, 256, 200),
                                          region="trunk"))
        labels = segment(subject.image, params=SegmentParams(contrast=contrast))
        t0 = time.perf_counter()
        placed = place_reference(reference, subject.image, contrast, body=labels.data > 0,
                                 inner=labels.data == INNER_BODY)
        image = time.perf_counter() - t0
        t0 = time.perf_counter()
        initial_alignment(reference.skin, mask_surface(labels.data > 0, labels.affine),
                          RegisterParams(init="search"), superior=np.array([0.0, 0.0, 1.0]))
        skin = time.perf_counter() - t0
        print(f"256x256x200 {contrast}: placement {image:.1f} s (refined: {placed.refined}; "
              f"drawing the reference once {drawing:.1f} s); skin-only search {skin:.1f} s; "
              f"ratio {image / max(skin, 1e-9):.2f}", flush=True)


def _place_both(reference, image, contrast):
    """The image placement and the skin-only search of ``image`` (for Dixon the pair), each
    as :func:`mri_anatomy.run` makes it: segmented in ``contrast``, placed on
    :func:`~mri_anatomy.placement.placement_scan`."""
    from mri_anatomy.mesh_ops import mask_surface
    from mri_anatomy.placement import place_reference, placement_scan
    from mri_anatomy.register import RegisterParams, initial_alignment
    from mri_anatomy.segment import SegmentParams, segment
    from mri_anatomy.tissue_classes import INNER_BODY, MUSCLE

    labels = segment(image, params=SegmentParams(contrast=contrast))
    scan, placed_as = placement_scan(image, contrast)
    t0 = time.perf_counter()
    placement = place_reference(reference, scan, placed_as, body=labels.data > 0,
                                inner=labels.data == INNER_BODY,
                                lean=np.isin(labels.data, (INNER_BODY, MUSCLE)))
    seconds = time.perf_counter() - t0
    skin = mask_surface(labels.data > 0, labels.affine)
    search, _ = initial_alignment(reference.skin, skin, RegisterParams(init="search"),
                                  superior=np.array([0.0, 0.0, 1.0]))
    return placement, search, seconds


def main(argv=None):
    import mri_anatomy as ma
    from mri_anatomy.phantom import PhantomBody, PhantomParams, ScanParams, make_subject
    from mri_anatomy.reference import phantom_reference

    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bands", type=int, default=12)
    parser.add_argument("--no-real", action="store_true")
    parser.add_argument("--speed", action="store_true",
                        help="also time the placement on a 256x256x200 scan")
    parser.add_argument("--json")
    args = parser.parse_args(argv)
    if args.speed:
        _speed()
    rows = []
    rng = np.random.default_rng(16)
    reference = phantom_reference(step_mm=4.0)
    ref_marks = PhantomBody(PhantomParams()).landmarks()
    # bodies unlike the lean reference (the child is outside the scales searched: 0.85-1.16)
    presets = ("android", "gynoid", "athletic", "obese")
    for n in range(args.bands):
        preset = presets[(n + n // len(REGIONS)) % len(presets)]   # every region, every body
        region = REGIONS[n % len(REGIONS)]
        contrast = CONTRASTS[(n // len(REGIONS)) % len(CONTRASTS)]
        height = float(rng.uniform(60, 300))
        spacing = (4.0, 4.0, float(rng.choice([4.0, 5.0, 7.0])))
        body = dataclasses.replace(PhantomParams.preset(preset, arms=False),
                                   rotation_deg=tuple(rng.uniform(-6, 6, 3)),
                                   shift_mm=tuple(rng.uniform(-20, 20, 3)))
        shape = (110, 80, max(8, int(height / spacing[2])))
        subject = make_subject(body, ScanParams(contrast=contrast, shape=shape,
                                                spacing_mm=spacing, region=region,
                                                noise=0.02, bias=0.2 if contrast != "ct"
                                                else 0.0, seed=n))
        image = subject.images if contrast == "dixon" else subject.image
        placement, search, seconds = _place_both(reference, image, contrast)
        z = subject.labels.ijk_to_ras(np.argwhere(subject.labels.data > 0))[:, 2]
        z = (float(z.min()), float(z.max()))
        marks = subject.body.landmarks()
        rows.append(_row(f"{preset} {region} {contrast} {height:.0f} mm", reference,
                         subject.labels, placement, search, seconds,
                         error=lambda t: _landmark_error(ref_marks, marks, z, t)))
    if not args.no_real:
        from bench_real import CHAOS_MAP, CT_PAIRS, DATA

        from mri_anatomy.segment import recognise_contrast

        if (DATA / "reference" / "bodyparts3d").exists():
            bp3d = ma.load_reference(REPO / "sample_configs" / "reference_bodyparts3d.yaml")
            cases = []
            ct = DATA / "scans" / "ct_torso"
            if ct.exists():
                names = json.loads((DATA / "scans" / "totalseg_class_maps.json").read_text())
                cases.append(("ct_torso", ct / "ct.nii.gz",
                              ct / "seg_total_fast_multilabel.nii.gz",
                              {int(i): v for i, v in names["total"].items()},
                              {k: CT_PAIRS[k] for k in ("bone_vert_lumbar", "bone_sacrum")}))
            for scan in sorted((DATA / "scans" / "mr_abdomen_chaos").glob("case_*_t2spir*")):
                case = scan.name.split("_t2spir")[0]
                cases.append((case, scan, scan.parent / f"{case}_labels.nii.gz", None,
                              CHAOS_MAP))
            for case, scan_path, labels_path, names, pairs in cases:
                scan = ma.load_volume(scan_path)
                labels = ma.load_labels(labels_path, names=names)
                contrast = recognise_contrast(scan)[0]
                placement, search, seconds = _place_both(bp3d, scan, contrast)
                rows.append(_row(f"{case} ({contrast})", bp3d, labels, placement, search,
                                 seconds, pairs))
    for key in ("image_mm", "search_mm", "skin_mm"):
        e = np.abs([r[key] for r in rows if np.isfinite(r[key])])
        if e.size:
            print(f"{key[:-3]:6s}: within 10 mm {np.mean(e <= 10):.0%} of {e.size}, median "
                  f"{np.median(e):.1f} mm, 95th percentile {np.percentile(e, 95):.1f} mm")
    # what the ambiguity flag says: of the placements 10 mm or more off, how many it names;
    # of those within, how many it names needlessly
    e = np.abs([r["image_mm"] for r in rows])
    flag = np.array([r["ambiguous"] for r in rows], bool)
    off = np.isfinite(e) & (e > 10)
    if len(rows):
        print(f"ambiguous: {int((flag & off).sum())} of the {int(off.sum())} placed more than "
              f"10 mm off, {int((flag & ~off).sum())} of the {int((~off).sum())} within")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
