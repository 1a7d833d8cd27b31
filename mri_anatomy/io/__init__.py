"""Loading and saving volumes and surfaces, with the file's geometry kept exactly."""

from ._atomic import atomic_files, atomic_path, write_json, write_text
from ._surfaces import SURFACE_SUFFIXES, frame_to_ras, load_surface, save_surface
from ._volumes import (
    VOLUME_SUFFIXES,
    labels_sidecar,
    load_labels,
    load_volume,
    read_dicom_series,
    save_dicom_series,
    save_labels,
    save_volume,
)

__all__ = [
    "SURFACE_SUFFIXES",
    "VOLUME_SUFFIXES",
    "atomic_files",
    "atomic_path",
    "frame_to_ras",
    "labels_sidecar",
    "load_labels",
    "load_surface",
    "load_volume",
    "read_dicom_series",
    "save_dicom_series",
    "save_labels",
    "save_surface",
    "save_volume",
    "write_json",
    "write_text",
]
