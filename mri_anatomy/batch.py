"""Cohorts: per-subject fat maps over a BIDS dataset or a CSV manifest, one task per subject on
dask.distributed (a local cluster by default, an existing scheduler when given its address), so
one command scales from a laptop to a cluster.

Output, in a BIDS-derivatives layout::

    DERIVATIVES/
      dataset_description.json        (DatasetType "derivative", GeneratedBy mri_anatomy)
      sub-XX/[ses-YY/]anat/           one subject's result folder (``mri-anatomy fatmap``'s
                                      files, or with ``transfer`` ``mri-anatomy transfer``'s:
                                      the fat map and the reference anatomy transferred)
      sub-XX/[ses-YY/]validation/     with a labels map and a name map: the transfer against
                                      the subject's labels (``mri-anatomy validate``'s files)
      summary.tsv, summary.json       every subject: status, error, fat thickness by body
                                      region, registration distance, the transfer's
                                      foldovers and structures outside the skin, Dice and
                                      surface distance against the labels, seconds, checksum

A subject's labels may lie on another grid than its scan (another voxel size, orientation or
crop): they are compared in world coordinates. Labels that do not overlap the scan (another
subject's?) fail that subject, naming both files.

Faults. A bad scan fails its own task: the error is recorded in the summary and the others
finish. A subject is complete when its result (and its validation, when asked for) records the
same input checksums and was asked for with the same parameters as this run; a rerun skips it
and redoes the rest (a folder is written whole and swapped in, so a killed task leaves no
half-written result, and what it left beside the folder is cleaned up). The summary is
rewritten (atomically) after every subject, so killing the batch loses nothing already
written. Each subject is one call of :func:`mri_anatomy.pipeline.run`, its result written by
:func:`mri_anatomy.io.save_result` and read back only by :func:`mri_anatomy.io.load_result`.
"""

from __future__ import annotations

import csv
import io
import logging
import os
import re
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from . import __version__
from .constraints import constraint_targets
from .errors import InputError, MissingInputError, one_line
from .io import (
    check_folder,
    is_result_folder,
    load_labels,
    load_report,
    load_result,
    load_volume,
    read_record,
    save_report,
    save_result,
    write_json,
    write_text,
)
from .params import PipelineParams
from .pipeline import check_fatmap_memory, run
from .provenance import checksum
from .reference import get_reference
from .validate import check_overlap, compare, load_name_map
from .viz import comparison_figures, result_figures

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
    pipeline : PipelineParams
        The chain's parameters (the segmentation's contrast is set per subject).
    transfer : bool
        Also register the reference and transfer its anatomy into every subject.
    reference : str
        The reference for the transfer: ``"phantom"`` or a reference folder / config.
    name_map : str or None
        With ``transfer``: a name map (``mri-anatomy validate --map``) to compare the transfer
        with each subject's labels, for the subjects that have them.
    constraints_map : str or None
        With ``transfer``: a name map of the structures to hold to each subject's own labels
        (the manifest's ``constraints`` column; :mod:`.constraints`), for the subjects that
        have them.
    """

    pipeline: PipelineParams = field(default_factory=PipelineParams)
    transfer: bool = False
    reference: str = "phantom"
    name_map: str | None = None
    constraints_map: str | None = None

    def __post_init__(self):
        if self.name_map is not None and not self.transfer:
            raise ValueError("name_map (validation against labels) needs transfer")
        if self.constraints_map is not None and not self.transfer:
            raise ValueError("constraints_map (structures held to labels) needs transfer")


@dataclass(frozen=True)
class BatchSubject:
    """One scan of a cohort."""

    subject: str
    scan: str
    contrast: str = "t1"
    session: str | None = None
    labels: str | None = None
    constraints: str | None = None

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
    ``contrast`` (auto, t1, t2fs, ct, fat; default t1), ``session``, ``labels`` (to validate
    against) and ``constraints`` (the label map of the structures to hold; paths relative to
    the manifest's folder)."""
    path = Path(path)
    if not path.exists():
        raise MissingInputError(path)
    if path.is_dir():
        return _read_bids(path)
    try:
        reader = csv.DictReader(io.StringIO(path.read_text(encoding="utf-8")))
        rows = list(reader)
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise InputError(path, f"not a readable CSV manifest: {err}") from err
    if not {"subject", "scan"} <= set(reader.fieldnames or ()):
        raise InputError(path, "a manifest needs a header with the columns 'subject' and "
                               "'scan' (and optionally 'contrast', 'session', 'labels', "
                               "'constraints')")
    if not rows:
        raise InputError(path, "the manifest has its header but no subjects: add a line per "
                               "subject (subject,scan,...)")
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
        if contrast not in ("auto", "t1", "ct", "fat", "t2fs"):
            raise InputError(path, f"line {n}: contrast must be auto, t1, t2fs, ct or fat, got "
                                   f"{contrast!r}")
        scan = (row.get("scan") or "").strip()
        if not scan:
            raise InputError(path, f"line {n}: no scan path")
        labels = (row.get("labels") or "").strip() or None
        held = (row.get("constraints") or "").strip() or None
        out.append(BatchSubject(sid, str((path.parent / scan).resolve()), contrast, session,
                                str((path.parent / labels).resolve()) if labels else None,
                                str((path.parent / held).resolve()) if held else None))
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
def _subject_params(subject: BatchSubject, params: BatchParams) -> PipelineParams:
    return params.pipeline.updated({"segment": {"contrast": subject.contrast}},
                                   source=subject.scan)


def _result_done(folder: Path, sha256: str, requested: PipelineParams, transfer: bool,
                 held: list[str] = ()) -> bool:
    """Whether ``folder`` holds this subject's result: made from this scan (checksum), asked
    for with these parameters, a transfer when one is asked for, held to the constraint
    files of checksums ``held``."""
    if not is_result_folder(folder):
        return False
    try:
        done = load_result(folder, volumes=False, meshes=False)
    except InputError:
        return False
    inputs = done.provenance.get("inputs") or [{}]
    return inputs[0].get("sha256") == sha256 and done.requested == requested and \
        (done.kind == "transfer") == transfer and \
        [i.get("sha256") for i in inputs[1:]] == list(held)


def _report_done(folder: Path, sha256s: list[str]) -> bool:
    """Whether ``folder`` holds a validation made from inputs of these checksums."""
    if not is_result_folder(folder):
        return False
    try:
        inputs = read_record(folder, kinds=("validation",))["provenance"]["inputs"]
    except (InputError, KeyError, TypeError):
        return False
    return [i.get("sha256") for i in inputs][:len(sha256s)] == sha256s


def run_subject(subject: BatchSubject, out_root: str, params: BatchParams, *,
                force: bool = False) -> dict:
    """The result (and, when asked, the validation) of one subject into its derivatives
    folder; never raises: returns a summary row (status ``ok``, ``skipped`` when already
    complete, or ``failed`` with the error)."""
    t0 = time.perf_counter()
    row = _row(subject)
    try:
        state = _state(subject, out_root, params)
        row["sha256"] = state["sha256"]
        done = not force and state["done"]
        if not done:
            _one_subject(subject, state["folder"], state["report"], state["requested"], params,
                         validate=state["validate"])
        row.update(status="skipped" if done else "ok", error="",
                   **_stats_row(state["folder"], state["report"] if state["validate"]
                                else None))
    except Exception as err:  # noqa: BLE001 - a bad subject fails alone, with its reason
        row.update(status="failed", error=_one_line(err))
    row["seconds"] = round(time.perf_counter() - t0, 2)
    return row


def _row(subject: BatchSubject) -> dict:
    """The columns of a subject's summary row that its manifest gives."""
    return {"subject": subject.subject, "session": subject.session or "", "scan": subject.scan,
            "contrast": subject.contrast, "labels": subject.labels or ""}


def _state(subject: BatchSubject, out_root: str, params: BatchParams) -> dict:
    """Where a subject's result goes, what it is asked for, and whether a complete result
    of the same input and parameters is there already."""
    folder = Path(out_root) / subject.folder
    report = folder.parent / "validation"
    requested = _subject_params(subject, params)
    sha256 = checksum(subject.scan)
    validate = params.name_map is not None and subject.labels is not None
    sums = [checksum(subject.labels), checksum(params.name_map)] if validate else []
    held = [checksum(p) for p in _constraint_files(subject, params)]
    done = _result_done(folder, sha256, requested, params.transfer, held) and \
        (not validate or _report_done(report, sums))
    return {"folder": folder, "report": report, "requested": requested, "sha256": sha256,
            "validate": validate, "done": done}


def _interrupted_row(subject: BatchSubject, out_root: str, params: BatchParams) -> dict:
    """The summary row of a subject whose task was not collected when the batch was
    interrupted: ``ok`` when its result is complete on disk, else ``interrupted``."""
    row = _row(subject)
    try:
        state = _state(subject, out_root, params)
        if state["done"]:
            return {**row, "status": "ok", "error": "", "sha256": state["sha256"],
                    **_stats_row(state["folder"], state["report"] if state["validate"]
                                 else None)}
    except Exception:  # noqa: BLE001 - whatever its state, it is reported as not done
        pass
    return {**row, "status": "interrupted", "error": "not finished: the batch was interrupted"}


def _one_line(err: Exception) -> str:
    """A subject's error for the summary: one line, the type named unless it is bad input."""
    return one_line(err) if isinstance(err, InputError) else \
        f"{type(err).__name__}: {one_line(err)}"


_REFERENCES: dict = {}


def _reference(spec: str):
    """The transfer's reference, built once per worker process."""
    if spec not in _REFERENCES:
        _REFERENCES[spec] = get_reference(spec, structures=True)
    return _REFERENCES[spec]


def _constraint_files(subject: BatchSubject, batch: BatchParams) -> list[str]:
    """The subject's constraint label map and the batch's map of them, when both apply."""
    if batch.constraints_map is None or subject.constraints is None:
        return []
    return [subject.constraints, batch.constraints_map]


def _one_subject(subject: BatchSubject, folder: Path, report: Path, params: PipelineParams,
                 batch: BatchParams, *, validate: bool) -> None:
    held_files = _constraint_files(subject, batch)
    check_folder(folder, inputs=[subject.scan, subject.labels, *held_files])
    image = load_volume(subject.scan)
    check_fatmap_memory(image.shape, subject.scan)
    labels = load_labels(subject.labels) if subject.labels else None
    if labels is not None:  # refused before the work, when they cannot be this scan's
        check_overlap(labels, image, subject.labels, subject.scan)
    command = ["mri-anatomy", "batch"]
    reference = _reference(batch.reference) if batch.transfer else None
    constraints = None
    if held_files:
        held = load_labels(subject.constraints)
        check_overlap(held, image, subject.constraints, subject.scan)
        constraints = constraint_targets(held, batch.constraints_map, reference,
                                         params=params.constrain, source=subject.constraints)
    result = run(image, reference=reference, params=params, transfer=batch.transfer,
                 constraints=constraints, source=subject.scan)
    save_result(result, folder, figures=result_figures(result, title=f"sub-{subject.subject}"),
                inputs=[subject.scan, *held_files], command=command)
    if validate:
        comparison = compare(result, labels, load_name_map(batch.name_map, labels))
        save_report(comparison, report, figures=comparison_figures(
            comparison, image, source=str(folder), labels_source=subject.labels,
            render3d=False), inputs=[subject.labels, batch.name_map], command=command)


def _stats_row(folder: Path, report: Path | None) -> dict:
    result = load_result(folder, volumes=False, meshes=False)
    s = result.summary
    out = {"fat_volume_ml": _round(s.get("fat_volume_ml"), 1)}
    o = s.get("overall", {})
    for key in ("median_mm", "p10_mm", "p90_mm"):
        out[key] = o.get(key)
    for group in ("by_side", "by_height"):
        for name, st in s.get(group, {}).items():
            out[f"{name}_median_mm"] = st.get("median_mm")
    reg = result.diagnostics.get("registration")
    if reg:
        out["registration_mm"] = _round(reg.get("mean_distance_mm"))
    d = result.diagnostics.get("transfer")
    if d:
        fold = d.get("foldovers", {})
        # the eroded skin's checks: the share of its area turned over, of its vertices run
        # past the skin's medial axis
        out["eroded_folded_area"] = _round(d.get("erosion", {}).get("folded_area_share"), 4)
        out["eroded_crossed"] = _round(d.get("erosion", {}).get("crossed_share"), 4)
        out["foldover_voxels"] = fold.get("nonpositive_voxels")
        out["jacobian_min"] = _round(fold.get("jacobian_min"))
        out["structures_outside_skin"] = len(d.get("structures_outside_skin", {}))
    if report is not None:
        mean = load_report(report).mean
        out["mean_dice"] = _round(mean.get("dice"))
        out["mean_assd_mm"] = _round(mean.get("assd_mm"))
    return out


def _round(value, digits: int = 3):
    return None if value is None else round(float(value), digits)


# =============================================================================================
# the cohort
# =============================================================================================
def _write_summary(out: Path, rows: list[dict]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=SUMMARY_COLUMNS, delimiter="\t", extrasaction="ignore",
                       lineterminator="\n")
    w.writeheader()
    for r in sorted(rows, key=lambda r: (r["subject"], r.get("session", ""))):
        w.writerow({k: ("n/a" if r.get(k) is None else r.get(k)) for k in SUMMARY_COLUMNS})
    write_text(out / "summary.tsv", buf.getvalue())
    counts = {s: sum(r["status"] == s for r in rows)
              for s in ("ok", "skipped", "failed", "interrupted")}
    write_json(out / "summary.json", {"subjects": rows, "counts": counts})


def _dataset_description(out: Path, source: Path) -> None:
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

    params = params if isinstance(params, BatchParams) else BatchParams(params or
                                                                        PipelineParams())
    subjects = read_cohort(input_path)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _dataset_description(out, Path(input_path))
    cluster = None
    if scheduler:
        client = Client(scheduler)
    else:
        # the workers are started with Ctrl-C ignored: it is meant for this process, which
        # writes the summary and stops them (else each prints its own traceback)
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            cluster = LocalCluster(n_workers=int(workers), threads_per_worker=1,
                                   processes=True, dashboard_address=None,
                                   silence_logs=logging.ERROR)
        finally:
            signal.signal(signal.SIGINT, previous)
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
                row = {**_row(s), "status": "failed",
                       "error": f"worker lost: {_one_line(err)}"}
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
    except KeyboardInterrupt:
        interrupted = True
    else:
        interrupted = False
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    if interrupted:
        # every subject in the summary, once the workers have stopped: those finished on disk
        # but not yet collected, and the others marked as interrupted
        seen = {(r["subject"], r["session"]) for r in rows}
        rows += [_interrupted_row(s, str(out), params) for s in subjects
                 if (s.subject, s.session or "") not in seen]
        _write_summary(out, rows)
        if progress is not None:
            print(file=progress)
        raise KeyboardInterrupt
    return rows
