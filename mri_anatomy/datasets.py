"""Sample scans to try the toolkit on: real CT and MRI with label maps.

Each dataset is a few files with roles (``scan``, ``labels``, ...), fetched on first use from
its public origin at a pinned commit, checked against the SHA-256 the registry holds
(``datasets_registry.txt``, beside this module), and kept in a user cache; the licence and the
citation come with it::

    from mri_anatomy import datasets
    datasets.names()                          # what there is
    files = datasets.fetch("chaos_case_01")   # {'scan': Path, 'labels': Path}
    scan = ma.load_volume(files["scan"])

Where the files come from, in this order:

- ``MRI_ANATOMY_DATA``: an offline copy laid out as ``scans/<folder>/<file>`` (the copy beside
  this repository, ``../shared/data``, is one; tests and CI use it). Nothing is downloaded: a
  file missing there, or not matching its SHA-256, is an error that names it.
- the cache, ``MRI_ANATOMY_DATA_CACHE`` or ``~/.cache/mri_anatomy/data`` (under
  ``$XDG_CACHE_HOME`` when set), laid out the same way;
- the origin (or a ``mirror``: a server with the same layout as the offline copy). A download
  goes to a temporary file beside its target and becomes the target only once its SHA-256
  matches (pooch's ``retrieve``): a failed, interrupted or changed download leaves nothing in the
  cache that looks complete.

The SHA-256 of each file is that of the copy in ``../shared/data``, which was taken from the
origin given (renamed as the layout names it); a download from an origin that has changed since
stops with an error that says so.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from .errors import InputError, one_line

__all__ = ["DataError", "DataFile", "Dataset", "GROUPS", "cache_dir", "fetch", "info",
           "names", "offline_root", "where"]


class DataError(InputError):
    """A sample dataset's file cannot be had: missing, changed, or its download failed."""


@dataclass(frozen=True)
class DataFile:
    """One file of a dataset: its role, its path under the data root, its SHA-256 and the URL
    of its origin at a pinned commit (``None`` where none is recorded)."""

    role: str
    path: str
    sha256: str
    origin: str | None


@dataclass(frozen=True)
class Dataset:
    """A sample dataset: its files, what it is, its licence and what to cite."""

    name: str
    description: str
    files: tuple[DataFile, ...]
    licence: str
    citation: str
    source: str

    def __repr__(self) -> str:
        return f"Dataset({self.name!r}: {len(self.files)} files, {self.licence})"


_TOTALSEG = dict(
    licence="Apache-2.0",
    citation="Wasserthal J. et al., TotalSegmentator: robust segmentation of 104 anatomic "
             "structures in CT images, Radiology: Artificial Intelligence 5(5), 2023, "
             "e230024. Labels are the model's predictions, not a manual truth.",
    source="github.com/wasserth/TotalSegmentator @ 0e65a448d557382b1e925276212b3bec7f5aff83, "
           "tests/reference_files")
_CHAOS = dict(
    licence="CC BY-NC-SA 4.0 (attribution, non-commercial, share-alike): research and "
            "testing use only",
    citation="Kavur A.E. et al., CHAOS challenge - combined (CT-MR) healthy abdominal organ "
             "segmentation, Medical Image Analysis 69, 2021, 101950; data: Kavur, Selver, "
             "Dicle, Baris, Gezer (2019), doi:10.5281/zenodo.3362844; preprocessed copy: "
             "Shen Q. et al., Q-Net (github.com/shenqq377/Q-Net)",
    source="github.com/shenqq377/Q-Net @ 70a828d8cec11425785230a98ec965231b5fdd4d, "
           "data/CHAOST2/chaos_MR_T2_normalized (image_N / label_N)")
_CHAOS_CASES = ("01", "02", "03", "05", "08", "10", "13", "15", "19", "20")

#: what each dataset holds: (name, description, {role: path or folder}, origin facts)
_DATASETS = (
    ("ct_torso", "CT, lower thorax to pelvis, 122x101x112 at 3 mm, with the TotalSegmentator "
     "fast model's 61 structures (vertebrae T11-S1, ribs, hips, femurs, sacrum, liver, "
     "kidneys, spleen, gluteal muscles, iliopsoas, autochthon...) and its vertebrae alone",
     {"scan": "scans/ct_torso/ct.nii.gz",
      "labels": "scans/ct_torso/seg_total_fast_multilabel.nii.gz",
      "vertebrae": "scans/ct_torso/seg_vertebrae_only.nii.gz"}, _TOTALSEG),
    ("ct_abdomen_small", "CT, upper abdomen, 122x101x30 at 3 mm (slices of ct_torso), with "
     "TotalSegmentator's structures (v2 and fast models, and the body) and its tissue types "
     "(subcutaneous fat, torso fat, skeletal muscle)",
     {"scan": "scans/ct_abdomen_small/ct.nii.gz",
      "labels": "scans/ct_abdomen_small/seg_total_v2_multilabel.nii.gz",
      "labels_fast": "scans/ct_abdomen_small/seg_total_fast_multilabel.nii.gz",
      "labels_body": "scans/ct_abdomen_small/seg_total_fast_bodyseg_multilabel.nii.gz",
      "subcutaneous_fat": "scans/ct_abdomen_small/tissue_subcutaneous_fat.nii.gz",
      "torso_fat": "scans/ct_abdomen_small/tissue_torso_fat.nii.gz",
      "skeletal_muscle": "scans/ct_abdomen_small/tissue_skeletal_muscle.nii.gz"}, _TOTALSEG),
    ("ct_dicom_series", "a contrast CT as 20 DICOM slices, 512x512 at 0.977x0.977x2 mm "
     "(Siemens), with TotalSegmentator's structures (31 ids; its array is stored y-flipped "
     "but lines up in world coordinates)",
     {"series": "scans/ct_dicom_series/dicom/",
      "labels": "scans/ct_dicom_series/seg_total_v2_multilabel.nii.gz"}, _TOTALSEG),
    *((f"chaos_case_{c}", f"CHAOS case {int(c)}: abdominal MRI, T2-SPIR (fat-suppressed), "
       "256x256 at 1.25x1.25x7.7 mm (resampled and normalised by Q-Net's preprocessing), LAS, "
       "with manual labels 1 liver, 2 right kidney, 3 left kidney, 4 spleen",
       {"scan": f"scans/mr_abdomen_chaos/case_{c}_t2spir.nii.gz",
        "labels": f"scans/mr_abdomen_chaos/case_{c}_labels.nii.gz"}, _CHAOS)
      for c in _CHAOS_CASES),
    ("mr_lumbar_partial_fov", "axial lumbar MRI, 256x208x20 at 0.94x0.94x4.4 mm, the body "
     "touching the image's sides, with MuscleMap's muscles (multifidus, erector spinae, psoas, "
     "quadratus lumborum, each side); no pinned public origin is recorded: offline copy only",
     {"scan": "scans/mr_lumbar_partial_fov/mr.nii.gz",
      "labels": "scans/mr_lumbar_partial_fov/seg_muscles_1to8.nii.gz",
      "label_names": "scans/mr_lumbar_partial_fov/label_definitions_from_model_json.json"},
     dict(licence="MIT", citation="MuscleMap (github.com/MuscleMap/MuscleMap); labels are a "
                                  "model's predictions",
          source="github.com/MuscleMap/MuscleMap (commit 6e1e1eb or earlier; not pinned)")),
)

#: names that stand for several datasets (the command line's ``data fetch`` takes them)
GROUPS = {"mr_abdomen_chaos": tuple(f"chaos_case_{c}" for c in _CHAOS_CASES)}


def _registry() -> dict[str, tuple[str, str | None]]:
    """path -> (SHA-256, origin URL or None), read from ``datasets_registry.txt``."""
    text = resources.files(__package__).joinpath("datasets_registry.txt").read_text()
    out = {}
    for line in text.splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        path, digest, origin = line.split()
        out[path] = (digest, None if origin == "-" else origin)
    return out


def _build() -> dict[str, Dataset]:
    registry = _registry()
    out = {}
    for name, description, roles, facts in _DATASETS:
        files = []
        for role, path in roles.items():
            paths = sorted(p for p in registry if p.startswith(path)) if path.endswith("/") \
                else [path]
            files += [DataFile(role, p, *registry[p]) for p in paths]
        out[name] = Dataset(name, description, tuple(files), **facts)
    return out


_ALL: dict[str, Dataset] = _build()


def names() -> list[str]:
    """The datasets' names."""
    return list(_ALL)


def info(name: str) -> Dataset:
    """A dataset's files, description, licence and citation."""
    try:
        return _ALL[name]
    except KeyError:
        raise DataError(name, f"no such sample dataset; there are {', '.join(_ALL)} "
                              f"(and the groups {', '.join(GROUPS)})") from None


def offline_root() -> Path | None:
    """The offline copy ``MRI_ANATOMY_DATA`` names, if any."""
    value = os.environ.get("MRI_ANATOMY_DATA")
    return Path(value).expanduser() if value else None


def cache_dir() -> Path:
    """Where fetched files are kept: ``MRI_ANATOMY_DATA_CACHE``, else ``data`` in the user
    cache (``$XDG_CACHE_HOME/mri_anatomy/data``, else ``~/.cache/mri_anatomy/data``)."""
    from ._cache import user_cache

    value = os.environ.get("MRI_ANATOMY_DATA_CACHE")
    return Path(value).expanduser() if value else user_cache() / "data"


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def where(name: str, *, cache: str | os.PathLike | None = None) -> dict[str, Path] | None:
    """The dataset's files by role (a role of several files gives their folder) if all of them
    are already at hand (the offline copy or the cache), checked; else ``None``. Downloads
    nothing."""
    dataset = info(name)
    root = offline_root()
    base = root if root is not None else Path(cache) if cache is not None else cache_dir()
    found = [base / f.path for f in dataset.files]
    if all(p.is_file() and _sha256(p) == f.sha256 for p, f in zip(found, dataset.files)):
        return _by_role(dataset, found)
    return None


def _by_role(dataset: Dataset, paths: list[Path]) -> dict[str, Path]:
    out: dict[str, list[Path]] = {}
    for f, p in zip(dataset.files, paths):
        out.setdefault(f.role, []).append(p)
    return {role: ps[0] if len(ps) == 1 else Path(os.path.commonpath(ps))
            for role, ps in out.items()}


def fetch(name: str, *, mirror: str | None = None, cache: str | os.PathLike | None = None,
          progress: bool = False) -> dict[str, Path]:
    """A sample dataset's files by role, fetched if need be (see the module's docstring for
    where from); a role of several files (a DICOM series) gives their folder.

    Parameters
    ----------
    name : str
        One of :func:`names`.
    mirror : str, optional
        A server laid out as the offline copy (``<mirror>/scans/<folder>/<file>``), used
        instead of the origins (and instead of ``MRI_ANATOMY_DATA``).
    cache : path, optional
        Where to keep the files (default :func:`cache_dir`).
    progress : bool
        A progress bar per download (tqdm, on stderr).

    Raises
    ------
    DataError
        A file missing from the offline copy, with no origin recorded, or whose download
        failed or does not match its SHA-256; it names the file and says what to do.
    """
    dataset = info(name)
    if mirror is not None and not mirror.startswith(("http://", "https://", "ftp://")):
        raise DataError(mirror, "a mirror is an http(s) or ftp URL; for a folder that holds a "
                                "copy, set MRI_ANATOMY_DATA to it")
    root = offline_root() if mirror is None else None
    if root is not None:
        paths = []
        for f in dataset.files:
            p = root / f.path
            if not p.is_file():
                raise DataError(p, f"not in the offline copy MRI_ANATOMY_DATA={root} (dataset "
                                   f"{name}); unset MRI_ANATOMY_DATA to download it")
            digest = _sha256(p)
            if digest != f.sha256:
                raise DataError(p, f"its SHA-256 is {digest}, not the registry's {f.sha256}: "
                                   f"the offline copy is changed or damaged")
            paths.append(p)
        return _by_role(dataset, paths)
    base = Path(cache) if cache is not None else cache_dir()
    return _by_role(dataset, [_download(dataset, f, base, mirror, progress)
                              for f in dataset.files])


def _download(dataset: Dataset, f: DataFile, base: Path, mirror: str | None,
              progress: bool) -> Path:
    import pooch
    import requests

    target = base / f.path
    url = f"{mirror.rstrip('/')}/{f.path}" if mirror else f.origin
    if url is None:
        if target.is_file() and _sha256(target) == f.sha256:
            return target
        raise DataError(dataset.name, f"no public origin is recorded for {f.path} "
                                      f"({dataset.source}); put a copy under MRI_ANATOMY_DATA "
                                      f"or pass a mirror")
    logger = pooch.get_logger()
    level = logger.level
    logger.setLevel("WARNING")      # pooch says "Downloading ..." at INFO on stderr
    try:
        downloader = pooch.HTTPDownloader(progressbar=progress, timeout=60)
        got = pooch.retrieve(url, known_hash=f"sha256:{f.sha256}", fname=target.name,
                             path=target.parent, downloader=downloader)
    except requests.HTTPError as exc:
        status = exc.response.status_code if exc.response is not None else "?"
        raise DataError(url, f"HTTP {status} for {f.path} of {dataset.name}; nothing was "
                             f"kept") from None
    except requests.RequestException as exc:
        raise DataError(url, f"the download of {f.path} failed ({one_line(exc, limit=160)}); "
                             f"nothing was kept, run it again") from None
    except ValueError as exc:
        if "hash" not in str(exc).lower():
            raise
        raise DataError(url, f"the download's SHA-256 does not match the registry's "
                             f"{f.sha256} for {f.path}: the origin has changed or the "
                             f"download was damaged; nothing was kept") from None
    finally:
        logger.setLevel(level)
    return Path(got)
