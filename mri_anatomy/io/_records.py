"""The record of a folder written by this toolkit: ``result.json``.

Every folder the toolkit writes whole (:func:`~mri_anatomy.io.whole_folder`) holds one record,
``result.json``: ``{"format": "mri_anatomy.result/1", "kind": ..., ...the kind's content...,
"provenance": {...}}``, where ``kind`` is ``fatmap``, ``transfer``, ``validation``,
``fat-edit``, ``demo``, ``phantom`` or ``reference``, and the provenance says how it was made
(parameters, versions, input checksums, command; :func:`mri_anatomy.provenance.provenance`).
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path

from ..errors import InputError, MissingInputError
from ._atomic import RECORD, RESULT_FORMAT, write_json

__all__ = ["read_record", "write_record"]


def write_record(folder: str | os.PathLike, kind: str, content: Mapping, *,
                 provenance: Mapping) -> Path:
    """Write ``folder/result.json``: the format, ``kind``, ``content`` and ``provenance``."""
    return write_json(Path(folder) / RECORD, {"format": RESULT_FORMAT, "kind": kind,
                                              **content, "provenance": dict(provenance)})


def read_record(folder: str | os.PathLike, *, kinds: tuple[str, ...] | None = None) -> dict:
    """The record of a folder written by this toolkit, refused (naming the folder) when
    missing, unreadable, of another format, or of a kind not in ``kinds``."""
    folder = Path(folder)
    path = folder / RECORD
    if not folder.is_dir():
        raise MissingInputError(folder, "no such folder" if not folder.exists() else
                                "is a file, not a result folder")
    if not path.is_file():
        raise MissingInputError(path, "not a result folder of mri_anatomy (no result.json)")
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(path, f"cannot read it: {exc}") from None
    if not isinstance(record, dict) or record.get("format") != RESULT_FORMAT:
        raise InputError(path, f"not a record of this toolkit (format "
                               f"{record.get('format') if isinstance(record, dict) else None!r},"
                               f" expected {RESULT_FORMAT!r})")
    if kinds is not None and record.get("kind") not in kinds:
        raise InputError(folder, f"holds a {record.get('kind')} result, not "
                                 f"{' or '.join(kinds)}")
    return record
