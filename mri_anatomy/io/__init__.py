"""Loading and saving volumes, surfaces, fat maps, reference anatomies and results, with the
file's geometry kept exactly; files and folders written atomically.

This package knows the data types (:mod:`~mri_anatomy.volume`, :mod:`~mri_anatomy.surface`,
:mod:`~mri_anatomy.anatomy`, :mod:`~mri_anatomy.fatmap`, :mod:`~mri_anatomy.result`) and no
stage.
"""

from ._atomic import (
    RECORD,
    RESULT_FORMAT,
    atomic_files,
    atomic_path,
    check_folder,
    is_result_folder,
    read_json,
    suffix_of,
    whole_folder,
    write_json,
    write_text,
)
from ._fatmaps import load_fatmap, save_fatmap
from ._records import read_record, write_record
from ._references import read_manifest, read_saved_reference, save_reference, write_reference
from ._results import load_report, load_result, save_fat_edit, save_report, save_result
from ._surfaces import SURFACE_SUFFIXES, UNITS_MM, frame_to_ras, load_surface, save_surface
from ._volumes import (
    VOLUME_SUFFIXES,
    labels_sidecar,
    load_labels,
    load_volume,
    read_dicom_series,
    save_dicom_series,
    save_labels,
    save_volume,
    total_memory_bytes,
)

__all__ = [
    "RECORD",
    "RESULT_FORMAT",
    "SURFACE_SUFFIXES",
    "UNITS_MM",
    "VOLUME_SUFFIXES",
    "atomic_files",
    "atomic_path",
    "check_folder",
    "frame_to_ras",
    "is_result_folder",
    "labels_sidecar",
    "load_fatmap",
    "load_labels",
    "load_report",
    "load_result",
    "load_surface",
    "load_volume",
    "read_dicom_series",
    "read_json",
    "read_manifest",
    "read_record",
    "read_saved_reference",
    "save_dicom_series",
    "save_fat_edit",
    "save_fatmap",
    "save_labels",
    "save_reference",
    "save_report",
    "save_result",
    "save_surface",
    "save_volume",
    "suffix_of",
    "total_memory_bytes",
    "whole_folder",
    "write_json",
    "write_record",
    "write_reference",
    "write_text",
]
