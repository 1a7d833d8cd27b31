"""Cohorts: per-subject fat maps over a BIDS dataset or a CSV manifest, one task per subject on
dask.distributed (a local cluster by default, an existing scheduler when given its address), so
one command scales from a laptop to a cluster.

Output, in a BIDS-derivatives layout::

    DERIVATIVES/
      dataset_description.json        (DatasetType "derivative", GeneratedBy mri_anatomy)
      sub-XX/[ses-YY/]anat/           one subject's fat map (``mri-anatomy fatmap``'s files;
                                      ``fatmap.json`` written last, with provenance)
        transfer/                     with ``transfer``: the reference anatomy transferred
                                      into the subject (``mri-anatomy transfer``'s files)
        validation/                   with a labels map and a name map: the transfer against
                                      the subject's labels (``mri-anatomy validate``'s files)
      summary.tsv, summary.json       every subject: status, error, fat thickness by body
                                      region, registration distance, the transfer's
                                      foldovers and structures outside the skin, Dice and
                                      surface distance against the labels, seconds, checksum

A subject's labels may lie on another grid than its scan (another voxel size, orientation or
crop): they are compared in world coordinates. Labels that do not overlap the scan (another
subject's?) fail that subject, naming both files.

Faults. A bad scan fails its own task: the error is recorded in the summary and the others
finish. A subject is complete when its records (``fatmap.json``, and ``transfer.json`` and
``metrics.json`` when asked for) hold the same input checksums and the same parameters as this
run; a rerun skips it, and redoes one that is partial (files are
written through a temporary folder and the record comes last, so a killed task leaves no
record). The summary is rewritten (atomically) after every subject, so killing the batch loses
nothing already written.
"""

from __future__ import annotations

import csv
import io
import json
import os
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from .errors import InputError, MissingInputError

__all__ = ["BatchParams", "BatchSubject", "read_cohort", "run_batch", "run_subject"]

#: BIDS suffix -> the segmentation's contrast
BIDS_SUFFIXES = {"T1w": "t1", "CT": "ct", "ct": "ct"}
SUMMARY_COLUMNS = ("subject", "session", "status", "error", "seconds", "scan", "contrast",
                   "sha256", "median_mm", "p10_mm", "p90_mm", "anterior_median_mm",
                   "posterior_median_mm", "right_median_mm", "left_median_mm",
                   "inferior_median_mm", "middle_median_mm", "superior_median_mm",
                   "fat_volume_ml", "registration_mm", "eroded_folded_area",
                   "eroded_crossed", "foldover_voxels", "jacobian_min",
                   "structures_outside_skin", "mean_dice", "mean_assd_mm", "labels")


@dataclass(frozen=True)
class BatchParams:
    """What a batch does to each subject.

    Parameters
    ----------
    fatmap : FatmapParams
        The fat-map stage (its segmentation contrast is set per subject).
    transfer : TransferParams or None
        Also transfer the reference into every subject (None: fat maps only).
    reference : str
        The reference for the transfer: ``"phantom"`` or a reference folder / config.
    name_map : str or None
        With ``transfer``: a name map (``mri-anatomy validate --map``) to compare the transfer
        with each subject's labels, for the subjects that have them.
    grid_from_scan : bool
        Interpolate each subject's fields on a grid of its scan's voxel size
        (:func:`mri_anatomy.transfer.grid_for_spacing`), as the transfer command does, instead
        of ``transfer.grid_mm``.
    """

    fatmap: object = None
    transfer: object = None
    reference: str = "phantom"
    name_map: str | None = None
    grid_from_scan: bool = True

    def __post_init__(self):
        from .pipeline import FatmapParams

        if self.fatmap is None:
            object.__setattr__(self, "fatmap", FatmapParams())
        if self.name_map is not None and self.transfer is None:
            raise ValueError("name_map (validation against labels) needs transfer")


@dataclass(frozen=True)
class BatchSubject:
    """One scan of a cohort."""

    subject: str
    scan: str
    contrast: str = "t1"
    session: str | None = None
    labels: str | None = None

    @property
    def folder(self) -> str:
        """Its folder in the derivatives (``sub-XX[/ses-YY]/anat``)."""
        parts = [f"sub-{self.subject}"]
        if self.session:
            parts.append(f"ses-{self.session}")
        return "/".join(parts + ["anat"])


def read_cohort(path: str | os.PathLike) -> list[BatchSubject]:
    """Subjects of a BIDS dataset folder (``sub-*/[ses-*/]anat/*_T1w.nii[.gz]`` and
    ``*_CT.nii[.gz]``) or a CSV manifest with columns ``subject``, ``scan`` and optionally
    ``contrast`` (t1, ct, fat; default t1), ``session`` and ``labels`` (paths relative to the
    manifest's folder)."""
    path = Path(path)
    if not path.exists():
        raise MissingInputError(path)
    if path.is_dir():
        return _read_bids(path)
    try:
        rows = list(csv.DictReader(io.StringIO(path.read_text(encoding="utf-8"))))
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise InputError(path, f"not a readable CSV manifest: {err}") from err
    if not rows or not {"subject", "scan"} <= set(rows[0]):
        raise InputError(path, "a manifest needs a header with the columns 'subject' and "
                               "'scan' (and optionally 'contrast', 'session', 'labels')")
    out, seen = [], set()
    for n, row in enumerate(rows, start=2):
        sid = (row.get("subject") or "").strip().removeprefix("sub-")
        if not re.fullmatch(r"[A-Za-z0-9]+", sid):
            raise InputError(path, f"line {n}: subject {row.get('subject')!r} must be letters "
                                   f"and digits (a BIDS label)")
        session = (row.get("session") or "").strip().removeprefix("ses-") or None
        if (sid, session) in seen:
            raise InputError(path, f"line {n}: subject {sid!r} appears twice")
        seen.add((sid, session))
        contrast = (row.get("contrast") or "t1").strip().lower()
        if contrast not in ("t1", "ct", "fat"):
            raise InputError(path, f"line {n}: contrast must be t1, ct or fat, got {contrast!r}")
        scan = (row.get("scan") or "").strip()
        if not scan:
            raise InputError(path, f"line {n}: no scan path")
        labels = (row.get("labels") or "").strip() or None
        out.append(BatchSubject(sid, str((path.parent / scan).resolve()), contrast, session,
                                str((path.parent / labels).resolve()) if labels else None))
    return out


def _read_bids(root: Path) -> list[BatchSubject]:
    out = []
    for scan in sorted(root.glob("sub-*/**/anat/*.nii*")):
        m = re.fullmatch(r"sub-([A-Za-z0-9]+)(?:_ses-([A-Za-z0-9]+))?.*_([A-Za-z0-9]+)\.nii(\.gz)?",
                         scan.name)
        if not m or m.group(3) not in BIDS_SUFFIXES:
            continue
        out.append(BatchSubject(m.group(1), str(scan.resolve()), BIDS_SUFFIXES[m.group(3)],
                                m.group(2)))
    if not out:
        raise InputError(root, "no BIDS scans found (sub-*/[ses-*/]anat/*_T1w.nii.gz or "
                               "*_CT.nii.gz)")
    return out


# =============================================================================================
# one subject
# =============================================================================================
def _params_record(params) -> dict:
    from .provenance import _plain

    return json.loads(json.dumps(_plain(params), default=str))


def _recorded(record: Path, sha256s: list[str], params=None) -> bool:
    """Whether ``record`` (a JSON file with provenance) was made from inputs with these
    checksums, in this order (and with these parameters)."""
    if not record.exists():
        return False
    try:
        prov = json.loads(record.read_text())["provenance"]
    except (OSError, ValueError, KeyError, TypeError):
        return False
    sums = [i.get("sha256") for i in prov.get("inputs", [])]
    return sums[:len(sha256s)] == list(sha256s) and \
        (params is None or prov.get("parameters") == _params_record(params))


def is_complete(folder: Path, sha256: str, params) -> bool:
    """Whether ``folder`` holds a finished fat map of this input (checksum) made with these
    parameters."""
    return _recorded(folder / "fatmap.json", [sha256], params)


def _subject_params(subject: BatchSubject, params: BatchParams) -> BatchParams:
    import dataclasses

    fatmap = dataclasses.replace(params.fatmap, segment=dataclasses.replace(
        params.fatmap.segment, contrast=subject.contrast))
    return dataclasses.replace(params, fatmap=fatmap)


def _transfer_params(params: BatchParams, grid_mm: float | None = None):
    """The transfer command's parameters for a subject (its grid when it is known)."""
    import dataclasses

    from .pipeline import TransferPipelineParams

    transfer = params.transfer
    if grid_mm is not None:
        transfer = dataclasses.replace(transfer, grid_mm=float(grid_mm))
    return TransferPipelineParams(params.fatmap, transfer)


def _transfer_recorded(record: Path, sha256: str, params: BatchParams) -> bool:
    """Whether ``record`` is this subject's transfer with these parameters; with the grid
    taken from the scan, the recorded grid stands for it (the same scan, the same grid)."""
    grid = None
    if params.grid_from_scan and record.exists():
        try:
            grid = json.loads(record.read_text())["provenance"]["parameters"]["transfer"][
                "grid_mm"]
        except (OSError, ValueError, KeyError, TypeError):
            return False
    return _recorded(record, [sha256], _transfer_params(params, grid))


def run_subject(subject: BatchSubject, out_root: str, params, *, force: bool = False) -> dict:
    """Fat map (and, when asked, transfer and validation) of one subject into its derivatives
    folder; never raises: returns a summary row (status ``ok``, ``skipped`` when already
    complete, or ``failed`` with the error)."""
    from .provenance import checksum

    t0 = time.perf_counter()
    if not isinstance(params, BatchParams):
        params = BatchParams(fatmap=params)
    params = _subject_params(subject, params)
    folder = Path(out_root) / subject.folder
    row = {"subject": subject.subject, "session": subject.session or "", "scan": subject.scan,
           "contrast": subject.contrast, "labels": subject.labels or ""}
    try:
        row["sha256"] = checksum(subject.scan)
        validate = params.name_map is not None and subject.labels is not None
        done = not force and is_complete(folder, row["sha256"], params.fatmap)
        if params.transfer is not None:
            done = done and _transfer_recorded(folder / "transfer" / "transfer.json",
                                               row["sha256"], params)
        if validate:
            done = done and _recorded(folder / "validation" / "metrics.json",
                                      [checksum(subject.labels), checksum(params.name_map)])
        if done:
            row.update(status="skipped", error="", **_stats_row(folder))
            row["seconds"] = round(time.perf_counter() - t0, 2)
            return row
        _one_subject(subject, folder, params, validate=validate)
        row.update(status="ok", error="", **_stats_row(folder))
    except Exception as err:  # noqa: BLE001 — a bad subject fails alone, with its reason
        row.update(status="failed", error=f"{type(err).__name__}: {err}")
    row["seconds"] = round(time.perf_counter() - t0, 2)
    return row


_REFERENCES: dict = {}


def _reference(spec: str):
    """The transfer's reference, built once per worker process."""
    from .pipeline import resolve_reference

    if spec not in _REFERENCES:
        _REFERENCES[spec] = resolve_reference(spec, structures=True)
    return _REFERENCES[spec]


def _one_subject(subject: BatchSubject, folder: Path, params: BatchParams, *,
                 validate: bool) -> None:
    import shutil

    from .io import load_labels, load_volume
    from .pipeline import check_fatmap_memory, fatmap, write_fatmap, write_transfer

    for stale in folder.rglob(".partial-*"):   # what a killed run left half-written
        shutil.rmtree(stale, ignore_errors=True)
    image = load_volume(subject.scan)
    check_fatmap_memory(image.shape, subject.scan)
    if subject.labels:  # refused before the work, when they cannot be this scan's
        from .validate import check_overlap

        check_overlap(load_labels(subject.labels), image, subject.labels, subject.scan)
    command = ["mri-anatomy", "batch"]
    if params.transfer is None:
        result = fatmap(image, params=params.fatmap)
        write_fatmap(result, folder, image=image, inputs=[subject.scan], command=command,
                     title=f"sub-{subject.subject}")
        return
    from .transfer import grid_for_spacing, transfer

    reference = _reference(params.reference)
    result = fatmap(image, params=params.fatmap, reference=reference)
    write_fatmap(result, folder, image=image, inputs=[subject.scan], command=command,
                 title=f"sub-{subject.subject}")
    these = _transfer_params(params, grid_for_spacing(image.spacing) if params.grid_from_scan
                             else None)
    moved = transfer(reference, result.registration, result.fatmap, these.transfer,
                     forest=result.forest)
    write_transfer(reference, moved, folder / "transfer", image=image, fat=result,
                   params=these, inputs=[subject.scan], command=command)
    if validate:
        from .validate import validate_result

        validate_result(folder / "transfer", subject.labels, params.name_map,
                        folder / "validation", image_path=subject.scan, command=command)


def _stats_row(folder: Path) -> dict:
    s = json.loads((folder / "fatmap.json").read_text())["summary"]
    out = {"fat_volume_ml": round(s.get("fat_volume_ml", float("nan")), 1)}
    o = s.get("overall", {})
    for key in ("median_mm", "p10_mm", "p90_mm"):
        out[key] = o.get(key)
    for group in ("by_side", "by_height"):
        for name, st in s.get(group, {}).items():
            out[f"{name}_median_mm"] = st.get("median_mm")
    if "registration" in s:
        out["registration_mm"] = _round(s["registration"].get("mean_distance_mm"))
    record = folder / "transfer" / "transfer.json"
    if record.exists():
        d = json.loads(record.read_text())["diagnostics"]
        fold = d.get("foldovers", {})
        # the eroded skin's checks: the share of its area turned over, of its vertices run
        # past the skin's medial axis
        out["eroded_folded_area"] = _round(d.get("erosion", {}).get("folded_area_share"), 4)
        out["eroded_crossed"] = _round(d.get("erosion", {}).get("crossed_share"), 4)
        out["foldover_voxels"] = fold.get("nonpositive_voxels")
        out["jacobian_min"] = _round(fold.get("jacobian_min"))
        out["structures_outside_skin"] = len(d.get("structures_outside_skin", {}))
    record = folder / "validation" / "metrics.json"
    if record.exists():
        m = json.loads(record.read_text())
        out["mean_dice"] = _round(m.get("mean", {}).get("dice"))
        out["mean_assd_mm"] = _round(m.get("mean", {}).get("assd_mm"))
    return out


def _round(value, digits: int = 3):
    return None if value is None else round(float(value), digits)


# =============================================================================================
# the cohort
# =============================================================================================
def _write_summary(out: Path, rows: list[dict]) -> None:
    from .io import write_json, write_text

    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=SUMMARY_COLUMNS, delimiter="\t", extrasaction="ignore",
                       lineterminator="\n")
    w.writeheader()
    for r in sorted(rows, key=lambda r: (r["subject"], r.get("session", ""))):
        w.writerow({k: ("n/a" if r.get(k) is None else r.get(k)) for k in SUMMARY_COLUMNS})
    write_text(out / "summary.tsv", buf.getvalue())
    counts = {s: sum(r["status"] == s for r in rows) for s in ("ok", "skipped", "failed")}
    write_json(out / "summary.json", {"subjects": rows, "counts": counts})


def _dataset_description(out: Path, source: Path) -> None:
    from . import __version__
    from .io import write_json

    write_json(out / "dataset_description.json", {
        "Name": "mri_anatomy fat maps", "BIDSVersion": "1.9.0", "DatasetType": "derivative",
        "GeneratedBy": [{"Name": "mri_anatomy", "Version": __version__,
                         "Description": "subcutaneous fat thickness (forest of shortest paths)"}],
        "SourceDatasets": [{"URL": source.resolve().as_uri()}]})


def run_batch(input_path: str | os.PathLike, out_dir: str | os.PathLike, params=None, *,
              scheduler: str | None = None, workers: int = 2, force: bool = False,
              progress=sys.stderr) -> list[dict]:
    """Run every subject of ``input_path`` (:func:`read_cohort`) as one task on a dask
    cluster, writing the derivatives and the summary; returns the summary rows."""
    from distributed import Client, LocalCluster, as_completed

    params = params if isinstance(params, BatchParams) else BatchParams(fatmap=params)
    subjects = read_cohort(input_path)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _dataset_description(out, Path(input_path))
    cluster = None
    if scheduler:
        client = Client(scheduler)
    else:
        cluster = LocalCluster(n_workers=int(workers), threads_per_worker=1, processes=True,
                               dashboard_address=None)
        client = Client(cluster)
    rows: list[dict] = []
    t0 = time.perf_counter()
    try:
        futures = {client.submit(run_subject, s, str(out), params, force=force,
                                 key=f"fatmap-{s.subject}-{s.session or ''}-{time.time_ns()}",
                                 pure=False): s for s in subjects}
        for future in as_completed(futures):
            s = futures[future]
            try:
                row = future.result()
            except Exception as err:  # noqa: BLE001 — a worker died under this subject
                row = {"subject": s.subject, "session": s.session or "", "scan": s.scan,
                       "contrast": s.contrast, "status": "failed",
                       "error": f"worker lost: {type(err).__name__}: {err}"}
            rows.append(row)
            _write_summary(out, rows)
            if progress is not None:
                done = len(rows)
                bar = "#" * int(30 * done / len(subjects))
                print(f"\r[{bar:<30s}] {done}/{len(subjects)} sub-{row['subject']} "
                      f"{row['status']} ({time.perf_counter() - t0:.0f} s)", end="",
                      file=progress, flush=True)
        if progress is not None:
            print(file=progress)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return rows
