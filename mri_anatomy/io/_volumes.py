"""Reading and writing volumes: NIfTI (nibabel), NRRD, MetaImage and DICOM series (SimpleITK).

Whatever the format, a loaded :class:`~mri_anatomy.volume.Volume` carries the file's own grid: its
affine maps voxel indices to RAS mm exactly as the file says (for NIfTI, as nibabel chooses between
sform and qform), and nothing is reoriented or resampled. ITK's LPS frame is converted to RAS at
this edge and nowhere else.
"""

from __future__ import annotations

import contextlib
import gzip
import logging
import os
import zlib
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from ..affines import LPS_TO_RAS, check_affine, voxel_sizes
from ..errors import InputError, MissingInputError
from ..itk import sitk_module as _sitk
from ..itk import sitk_to_array, volume_to_sitk
from ..volume import LabelVolume, Volume
from ._atomic import atomic_files, atomic_path, read_json, suffix_of, write_json

__all__ = [
    "VOLUME_SUFFIXES",
    "load_labels",
    "load_volume",
    "read_dicom_series",
    "save_dicom_series",
    "save_labels",
    "save_volume",
]

_NIFTI = (".nii", ".nii.gz")
_ITK = (".nrrd", ".nhdr", ".mha", ".mhd")
VOLUME_SUFFIXES = _NIFTI + _ITK
_MULTIFILE = (".mhd", ".nhdr")  # header + separate data file


# --------------------------------------------------------------------------------------------
# loading
# --------------------------------------------------------------------------------------------
def load_volume(path: str | os.PathLike, *, volume: int | None = None,
                series_uid: str | None = None, nan_as_background: bool = False,
                resample_slices: bool = False) -> Volume:
    """Load a scan as a :class:`Volume` on the file's own grid.

    Parameters
    ----------
    path : str or path-like
        A NIfTI (``.nii``, ``.nii.gz``), NRRD (``.nrrd``, ``.nhdr``) or MetaImage (``.mha``,
        ``.mhd``) file, or a folder holding a DICOM series (or one file of that series).
    volume : int, optional
        For a 4-D file (a time series or several echoes), the index of the volume to take.
    series_uid : str, optional
        For a DICOM folder with several series, the SeriesInstanceUID to read.
    resample_slices : bool
        For a DICOM series whose slices are not evenly spaced (a slice missing), interpolate
        them linearly onto even slices; by default such a series is refused, naming the gap.
    nan_as_background : bool
        Read NaN and infinite voxels (which some tools write outside the body) as the image's
        lowest value; by default they are refused, with how many there are and where.

    Raises
    ------
    MissingInputError
        When ``path`` does not exist.
    InputError
        When the file is not a readable image, is truncated, is not 3-D, holds NaN/inf voxels or
        has an invalid affine. The message names the file and the problem.
    """
    path = Path(path)
    if not path.exists():
        raise MissingInputError(path)
    suffix = suffix_of(path)
    if suffix in _NIFTI:
        data, affine, vector = _read_nifti(path)
    elif suffix in _ITK:
        data, affine, vector = _read_itk(path)
    elif path.is_dir() or suffix in (".dcm", ".ima") or _looks_like_dicom(path):
        data, affine, vector = _read_dicom(path, series_uid, resample_slices=resample_slices)
    else:
        raise InputError(path, f"unknown volume format {suffix_of(path)!r}; expected one of "
                               f"{', '.join(VOLUME_SUFFIXES)} or a DICOM folder")
    data = data if vector else _pick_volume(path, data, volume)
    return _build(path, Volume, _finite(path, data, nan_as_background), affine)


def load_labels(path: str | os.PathLike, *, names: Mapping[int, str] | str | os.PathLike |
                None = None) -> LabelVolume:
    """Load an integer label map as a :class:`LabelVolume`.

    Parameters
    ----------
    path : str or path-like
        Any format :func:`load_volume` reads.
    names : mapping, or path of a JSON file ``{id: name}``, optional
        Names of the label ids. When not given, a sidecar JSON written by :func:`save_labels`
        (``<stem>.labels.json``) is used if present; unnamed ids are called ``label_<id>``.
    """
    path = Path(path)
    vol = load_volume(path)
    data = vol.data
    if data.dtype.kind == "f":
        rounded = np.rint(data)
        if not np.array_equal(rounded, data):
            raise InputError(path, "label map holds non-integer values; is it an intensity image?")
        data = rounded.astype(np.int32)
    elif data.dtype.kind == "b":
        data = data.astype(np.uint8)
    if vol.data.ndim != 3:
        raise InputError(path, f"label map must be 3-D, got shape {vol.data.shape}")
    table = _label_names(path, names)
    for i in np.unique(data):
        table.setdefault(int(i), "background" if i == 0 else f"label_{int(i)}")
    try:
        return LabelVolume(data, vol.affine, table)
    except ValueError as exc:
        raise InputError(path, str(exc)) from None


def _label_names(path: Path, names) -> dict[int, str]:
    if names is None:
        sidecar = labels_sidecar(path)
        if not sidecar.exists():
            return {}
        names = sidecar
    if isinstance(names, (str, os.PathLike)):
        src = Path(names)
        raw = read_json(src, what="JSON label table")
        names = raw.get("labels", raw) if isinstance(raw, dict) else raw
        if not isinstance(names, dict):
            raise InputError(src, "label table must be a JSON object {id: name}")
    try:
        return {int(k): str(v) for k, v in dict(names).items()}
    except (TypeError, ValueError):
        raise InputError(path, "label names must map integer ids to names") from None


def labels_sidecar(path: str | os.PathLike) -> Path:
    """Where :func:`save_labels` writes the id-to-name table for a label file."""
    path = Path(path)
    return path.with_name(path.name[: -len(suffix_of(path))] + ".labels.json")


def _build(path: Path, cls, data, affine, **extra):
    try:
        affine = check_affine(affine)
    except ValueError as exc:
        raise InputError(path, f"invalid voxel-to-world affine: {exc}") from None
    try:
        return cls(data, affine, **extra)
    except ValueError as exc:
        raise InputError(path, str(exc)) from None


def _pick_volume(path: Path, data: NDArray, volume: int | None) -> NDArray:
    """The 3-D volume of a scalar image, or an error saying how to choose one."""
    if data.ndim == 2:
        raise InputError(path, f"image is 2-D {data.shape}; a volume needs three spatial axes")
    if data.ndim < 2 or 0 in data.shape:
        raise InputError(path, f"image is empty (shape {data.shape})")
    if data.ndim == 3:
        if volume not in (None, 0):
            raise InputError(path, f"image is 3-D; there is no volume {volume}")
        return data
    if data.ndim == 4:
        n = data.shape[3]
        if n == 1:
            return data[..., 0]
        if volume is None:
            raise InputError(path, f"image is 4-D {data.shape} ({n} volumes); pick one with "
                                   f"volume=N (0..{n - 1}), or --volume N on the command line")
        if not 0 <= volume < n:
            raise InputError(path, f"volume={volume} is out of range 0..{n - 1}")
        return np.ascontiguousarray(data[..., volume])
    raise InputError(path, f"image is {data.ndim}-D {data.shape}; expected 3-D")


def _finite(path: Path, data: NDArray, as_background: bool) -> NDArray:
    """``data`` with no NaN or infinite voxel: refused (how many, where, and what to do), or
    with ``as_background`` set to the lowest finite value."""
    if data.dtype.kind not in "fc":
        return data
    bad = ~np.isfinite(data)
    if not bad.any():
        return data
    n = int(np.count_nonzero(bad))
    if not as_background:
        spatial = bad.reshape(bad.shape[:3] + (-1,)).any(axis=3) if bad.ndim > 3 else bad
        where = []
        for axis, name in enumerate("ijk"):
            idx = np.flatnonzero(spatial.any(axis=tuple(a for a in range(3) if a != axis)))
            where.append(f"{name} {idx[0]}" if idx[0] == idx[-1] else
                         f"{name} {idx[0]}-{idx[-1]}")
        raise InputError(path, f"{n} voxel{'s' if n > 1 else ''} ({100 * n / bad.size:.2g}%) "
                               f"{'are' if n > 1 else 'is'} NaN or infinite, "
                               f"within {', '.join(where)}; if they mark the outside of the "
                               f"body, pass --nan-as-background (Python: "
                               f"nan_as_background=True), else repair the file")
    if n == bad.size:
        raise InputError(path, "every voxel is NaN or infinite")
    out = np.array(data, copy=True)
    out[bad] = np.min(data[~bad])
    return out


def _check_memory(path: Path, shape, dtype) -> None:
    """Refuse up front a volume whose voxels would not fit in this machine's memory (a
    corrupt header's dimensions, or a scan too large), instead of being killed reading it."""
    try:
        need = float(np.prod([int(n) for n in shape], dtype=np.float64)) * \
            max(np.dtype(dtype).itemsize, 4)  # read as float32 at least
    except (TypeError, ValueError) as exc:
        raise InputError(path, f"the header's dimensions or data type are not valid "
                               f"({exc})") from None
    total = total_memory_bytes()
    if total and need > 0.8 * total:
        raise InputError(path, f"its {'x'.join(map(str, shape))} voxels need about "
                               f"{need / 2 ** 30:.1f} GiB, more than this machine's memory "
                               f"({total / 2 ** 30:.1f} GiB) allows")


def total_memory_bytes() -> int | None:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # pragma: no cover - not POSIX
        return None


def _read_nifti(path: Path) -> tuple[NDArray, NDArray, bool]:
    import nibabel as nib
    from nibabel.filebasedimages import ImageFileError
    from nibabel.spatialimages import HeaderDataError

    try:
        # nibabel logs the repairs it makes to a header (pixdim 0 made 1 mm); what matters of
        # them is refused below, by name
        with _quiet_nibabel():
            img = nib.load(path)
    except ImageFileError as exc:
        raise InputError(path, f"not a NIfTI image ({exc})") from None
    except (OSError, EOFError, zlib.error, gzip.BadGzipFile, ValueError, HeaderDataError,
            OverflowError, TypeError) as exc:
        raise InputError(path, f"cannot read the header; the file is corrupt or not NIfTI "
                               f"({type(exc).__name__}: {exc})") from None
    if not isinstance(img, (nib.Nifti1Image, nib.Nifti2Image)):
        raise InputError(path, f"not a NIfTI image (nibabel read it as {type(img).__name__})")
    _check_geometry(path, img)
    _check_memory(path, img.shape, img.get_data_dtype())
    _check_size(path, img)
    try:
        data = np.asanyarray(img.dataobj)
    except (OSError, EOFError, zlib.error, gzip.BadGzipFile, ValueError, HeaderDataError,
            OverflowError, TypeError, MemoryError) as exc:
        raise InputError(path, f"the voxel data cannot be read; the file is truncated or corrupt "
                               f"({type(exc).__name__}: {exc})") from None
    if isinstance(data, np.memmap):
        data = np.array(data)  # never keep a file mapped: the input stays untouched
    affine = np.asarray(img.affine, dtype=np.float64)
    if data.ndim == 5 and data.shape[3] == 1:  # NIfTI's vector layout (I, J, K, 1, C)
        return data[:, :, :, 0, :], affine, True
    return data, affine, False


@contextlib.contextmanager
def _quiet_nibabel():
    """nibabel's header log (its warnings) off for the block."""
    from nibabel.imageglobals import logger

    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def _check_geometry(path: Path, img) -> None:
    """Refuse a NIfTI header that says nothing of the voxels' size: pixdim 0 and neither a
    qform nor an sform (nibabel takes 1 mm then, with a log line; the header as stored is
    read again, unrepaired)."""
    from nibabel.openers import ImageOpener

    with ImageOpener(path) as f:
        header = type(img.header).from_fileobj(f, check=False)
    zooms = np.asarray(header["pixdim"][1:4], dtype=np.float64)
    if int(header["qform_code"]) == 0 and int(header["sform_code"]) == 0 and \
            not np.all(np.isfinite(zooms) & (zooms != 0)):
        raise InputError(path, f"its voxel sizes (pixdim {', '.join(f'{z:g}' for z in zooms)}) "
                               f"are not given and it has no qform or sform: the scan's "
                               f"geometry is absent; set its voxel sizes in the header (nibabel: "
                               f"header.set_zooms; FSL: fslchpixdim)")


def _check_size(path: Path, img) -> None:
    """Refuse, from the file's size and before reading it, a NIfTI whose voxel data are
    shorter than its header says (a truncated file, or a header claiming far more voxels):
    the uncompressed size of a ``.nii``, the gzip trailer's of a ``.nii.gz`` (exact below
    4 GiB, for the single-member files NIfTI tools write)."""
    header = img.header
    need = int(np.prod(img.shape, dtype=np.float64)) * np.dtype(img.get_data_dtype()).itemsize
    offset = int(header.get("vox_offset", 0)) if "vox_offset" in header else 0
    need += offset
    size = path.stat().st_size
    if suffix_of(path) == ".nii.gz":
        if need >= 2 ** 32 or size < 18:
            return
        with open(path, "rb") as f:
            f.seek(-4, os.SEEK_END)
            size = int.from_bytes(f.read(4), "little")
    if size < need:
        raise InputError(path, f"is truncated: its header says {'x'.join(map(str, img.shape))} "
                               f"voxels of {img.get_data_dtype()}, {need / 2 ** 20:.1f} MiB, but "
                               f"it holds {size / 2 ** 20:.1f} MiB")


def _read_itk(path: Path) -> tuple[NDArray, NDArray, bool]:
    sitk = _sitk()
    try:
        img = sitk.ReadImage(str(path))
    except RuntimeError as exc:
        raise InputError(path, f"cannot read this image; not a valid "
                               f"{suffix_of(path)} file or truncated ({_itk_reason(exc)})") from None
    return sitk_to_array(img)


def _itk_reason(exc: Exception) -> str:
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    return lines[-1] if lines else type(exc).__name__


def _looks_like_dicom(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            f.seek(128)
            return f.read(4) == b"DICM"
    except OSError:
        return False


def read_dicom_series(folder: str | os.PathLike, *, series_uid: str | None = None) -> Volume:
    """Read a DICOM series (a folder, or any one file of the series) as a RAS :class:`Volume`."""
    folder = Path(folder)
    if not folder.exists():
        raise MissingInputError(folder)
    data, affine, _ = _read_dicom(folder, series_uid)
    return _build(folder, Volume, _pick_volume(folder, data, None), affine)


def _read_dicom(path: Path, series_uid: str | None, *, resample_slices: bool = False
                ) -> tuple[NDArray, NDArray, bool]:
    sitk = _sitk()
    folder = path if path.is_dir() else path.parent
    reader = sitk.ImageSeriesReader()
    ids = list(reader.GetGDCMSeriesIDs(str(folder)))
    if not ids:
        raise InputError(folder, "no DICOM series found in this folder" +
                         _unreadable_note(folder, set()))
    if series_uid is None:
        if not path.is_dir():
            series_uid = _dicom_tag(sitk, path, "0020|000e")
        elif len(ids) > 1:
            raise InputError(folder, f"holds {len(ids)} DICOM series: "
                                     f"{_series_list(sitk, reader, folder, ids)}; pick one with "
                                     f"--series UID (Python: series_uid=UID)")
        else:
            series_uid = ids[0]
    if series_uid not in ids:
        raise InputError(folder, f"no series {series_uid!r}; it holds "
                                 f"{_series_list(sitk, reader, folder, ids)}")
    files = reader.GetGDCMSeriesFileNames(str(folder), series_uid)
    if len(files) < 2:
        raise InputError(folder, f"series {series_uid} has {len(files)} slice; a volume needs "
                                 f"at least two slices")
    reader.SetFileNames(files)
    reader.MetaDataDictionaryArrayUpdateOn()
    try:
        img = reader.Execute()
    except RuntimeError as exc:
        raise InputError(folder, f"cannot read the DICOM series ({_itk_reason(exc)})") from None
    data, affine, vector = sitk_to_array(img)
    if img.GetDimension() == 3 and not vector:
        data, affine = _even_slices(folder, reader, files, data, affine, resample_slices)
    return data, affine, vector


def _series_list(sitk, reader, folder: Path, ids) -> str:
    """The series of a folder as a user can tell them apart: UID, description, files."""
    items = []
    for uid in ids:
        names = reader.GetGDCMSeriesFileNames(str(folder), uid)
        try:
            description = _dicom_tag(sitk, Path(names[0]), "0008|103e") or ""
        except InputError:
            description = ""
        shown = uid if uid else "'' (no SeriesInstanceUID)"
        items.append(f"{shown} ({f'{description!r}, ' if description else ''}"
                     f"{len(names)} files)")
    return ", ".join(items)


def _unreadable_note(folder: Path, read: set) -> str:
    """A note naming the DICOM files of ``folder`` that no series took (damaged, truncated)."""
    sitk = _sitk()
    bad = []
    for item in sorted(folder.iterdir()):
        if not item.is_file() or str(item) in read or item.name.startswith("."):
            continue
        if _looks_like_dicom(item) or suffix_of(item) in (".dcm", ".ima"):
            try:
                _dicom_tag(sitk, item, "0020|000e")
                reader = sitk.ImageFileReader()
                reader.SetFileName(str(item))
                reader.Execute()
            except (InputError, RuntimeError):
                bad.append(item.name)
    if not bad:
        return ""
    shown = ", ".join(bad[:3]) + (f" and {len(bad) - 3} more" if len(bad) > 3 else "")
    return f"; {shown} cannot be read (truncated or damaged)"


def _even_slices(folder: Path, reader, files, data, affine, resample: bool):
    """The series' slices checked for even spacing along their normal (ITK spreads them
    evenly whatever their positions, so a missing slice would stretch the scan): refused,
    naming the gap, or with ``resample`` interpolated linearly onto even slices."""
    positions = []
    for i in range(len(files)):
        if not reader.HasMetaDataKey(i, "0020|0032"):
            return data, affine                     # no positions: nothing to check
        positions.append([float(v) for v in reader.GetMetaData(i, "0020|0032").split("\\")])
    lps_axis = (LPS_TO_RAS @ affine)[:3, 2]
    normal = lps_axis / np.linalg.norm(lps_axis)
    along = (np.asarray(positions) - positions[0]) @ normal
    steps = np.diff(along)
    step = float(np.median(steps))
    uneven = np.flatnonzero(np.abs(steps - step) > max(0.01, 0.05 * abs(step)))
    if step <= 0 or not uneven.size:
        return data, affine
    if not resample:
        i = int(uneven[0])
        gap = float(steps[i])
        missing = int(round(gap / step)) - 1
        guess = f" ({missing} slice{'s' if missing != 1 else ''} missing?)" if missing > 0 \
            else ""
        raise InputError(folder, f"its slices are not evenly spaced: {step:.3g} mm apart, but "
                                 f"{gap:.3g} mm between {Path(files[i]).name} and "
                                 f"{Path(files[i + 1]).name}{guess}"
                                 f"{_unreadable_note(folder, set(files))}; pass "
                                 f"--resample-slices to interpolate them onto even slices "
                                 f"(Python: resample_slices=True)")
    n = int(round(along[-1] / step)) + 1
    target = np.arange(n) * step
    k = np.clip(np.searchsorted(along, target, side="right") - 1, 0, len(along) - 2)
    t = ((target - along[k]) / (along[k + 1] - along[k])).astype(np.float32)
    values = np.asarray(data, np.float32)
    out = values[:, :, k] * (1 - t) + values[:, :, k + 1] * t
    even = affine.copy()
    even[:3, 2] = affine[:3, 2] / np.linalg.norm(affine[:3, 2]) * step
    return out, even


def _dicom_tag(sitk, path: Path, tag: str) -> str | None:
    r = sitk.ImageFileReader()
    r.SetFileName(str(path))
    try:
        r.ReadImageInformation()
    except RuntimeError as exc:
        raise InputError(path, f"not a readable DICOM file ({_itk_reason(exc)})") from None
    return r.GetMetaData(tag).strip() if r.HasMetaDataKey(tag) else None


# --------------------------------------------------------------------------------------------
# saving
# --------------------------------------------------------------------------------------------
def save_volume(vol: Volume, path: str | os.PathLike) -> Path:
    """Write a volume on its own grid; the format follows the suffix. Atomic.

    NIfTI keeps any affine (including shear). NRRD and MetaImage store an orthonormal direction
    and spacing, so an affine with shear is refused there. Vector volumes are written as NIfTI
    vectors ``(I, J, K, 1, C)`` or ITK vector images.
    """
    path = Path(path)
    suffix = suffix_of(path)
    if suffix in _NIFTI:
        with atomic_path(path) as tmp:
            _nifti_image(vol).to_filename(tmp)
    elif suffix in _ITK:
        img = volume_to_sitk(vol, path)
        sitk = _sitk()
        if suffix in _MULTIFILE:
            with atomic_files(path.parent, last=(path.name,)) as tmp:
                sitk.WriteImage(img, str(tmp / path.name), True)
        else:
            with atomic_path(path) as tmp:
                sitk.WriteImage(img, str(tmp), True)
    else:
        raise ValueError(f"{path}: cannot write format {suffix!r}; use one of "
                         f"{', '.join(VOLUME_SUFFIXES)} (or save_dicom_series)")
    return path


def save_labels(labels: LabelVolume, path: str | os.PathLike) -> Path:
    """Write a label map and its id-to-name table (``<stem>.labels.json`` beside it)."""
    path = Path(path)
    data = labels.data
    if data.dtype.kind == "b" or data.dtype.itemsize > 4 or data.dtype == np.uint32:
        data = data.astype(np.int32 if data.max(initial=0) > 32767 else np.int16)
    save_volume(Volume(data, labels.affine), path)
    write_json(labels_sidecar(path), {str(k): v for k, v in labels.names.items()})
    return path


def _nifti_image(vol: Volume):
    import nibabel as nib

    data = vol.data
    if data.dtype == np.bool_:
        data = data.astype(np.uint8)
    elif data.dtype == np.float16:
        data = data.astype(np.float32)
    if vol.n_components > 1:
        data = data[:, :, :, None, :]
    img = nib.Nifti1Image(np.asarray(data), vol.affine)
    img.header.set_xyzt_units("mm")
    img.set_sform(vol.affine, code="scanner")
    img.set_qform(vol.affine, code="scanner")
    if vol.n_components > 1:
        img.header.set_intent("vector")
    return img


def save_dicom_series(vol: Volume, folder: str | os.PathLike, *, modality: str = "MR",
                      series_description: str = "mri_anatomy") -> Path:
    """Write a scalar volume as a DICOM series, one file per k-slice, in a new folder. Atomic.

    Integer data that fit 16 bits are written as they are; other data are scaled to int16 with
    RescaleSlope/RescaleIntercept, which readers apply. The geometry (ImagePositionPatient,
    ImageOrientationPatient, PixelSpacing, slice spacing) reproduces the volume's affine; an affine
    whose k axis is not perpendicular to the slices cannot be stored in DICOM and is refused.
    """
    import time
    import uuid

    sitk = _sitk()
    folder = Path(folder)
    if vol.n_components != 1:
        raise ValueError(f"{folder}: DICOM stores scalar images only")
    lps = LPS_TO_RAS @ vol.affine
    spacing = voxel_sizes(lps)
    direction = lps[:3, :3] / spacing
    if not np.allclose(direction.T @ direction, np.eye(3), atol=1e-5):
        raise ValueError(f"{folder}: DICOM needs slices perpendicular to the k axis (no shear)")
    data = np.asarray(vol.data)
    pixel_tags = {}
    if data.dtype.kind in "biu" and data.min() >= -32768 and data.max() <= 32767:
        pixels = data.astype(np.int16)
    else:  # GDCM stores float pixels as int16 through an integer intercept and a slope
        lo, hi = float(data.min()), float(data.max())
        intercept = float(np.round((lo + hi) / 2))
        half_range = max(hi - intercept, intercept - lo)
        slope = half_range / 32000.0 if half_range > 0 else 1.0
        pixels = data.astype(np.float64)
        pixel_tags = {"0028|1053": f"{slope:.10g}", "0028|1052": f"{intercept:.0f}",
                      "0028|0100": "16", "0028|0101": "16", "0028|0102": "15",
                      "0028|0103": "1"}
    uid_root = "2.25."
    study = uid_root + str(uuid.uuid4().int)
    series = uid_root + str(uuid.uuid4().int)
    frame = uid_root + str(uuid.uuid4().int)
    now = time.strftime("%Y%m%d"), time.strftime("%H%M%S")
    orientation = "\\".join(f"{v:.10g}" for v in (*direction[:, 0], *direction[:, 1]))
    with atomic_files(folder) as tmp:
        writer = sitk.ImageFileWriter()
        writer.KeepOriginalImageUIDOn()
        for k in range(vol.shape[2]):
            img = sitk.GetImageFromArray(np.ascontiguousarray(pixels[:, :, k].T))
            img.SetSpacing(spacing[:2].tolist())
            origin = lps[:3, :3] @ np.array([0.0, 0.0, k]) + lps[:3, 3]
            tags = {
                "0008|0060": modality, "0008|0020": now[0], "0008|0030": now[1],
                "0008|103e": series_description, "0020|000d": study, "0020|000e": series,
                "0020|0052": frame, "0008|0018": f"{series}.{k + 1}",
                "0020|0013": str(k + 1), "0020|0037": orientation,
                "0020|0032": "\\".join(f"{v:.10g}" for v in origin),
                "0018|0050": f"{spacing[2]:.10g}", "0018|0088": f"{spacing[2]:.10g}",
                "0028|0030": f"{spacing[1]:.10g}\\{spacing[0]:.10g}",
                "0010|0010": "ANONYMOUS", "0010|0020": "0", **pixel_tags,
            }
            for tag, value in tags.items():
                img.SetMetaData(tag, value)
            writer.SetFileName(str(tmp / f"slice_{k:04d}.dcm"))
            writer.Execute(img)
    return folder
