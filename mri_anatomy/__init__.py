"""mri_anatomy: the MRI path of *Anatomy Transfer* (Ali-Hamadi et al., ACM TOG 2013).

Load a scan, segment skin and subcutaneous fat, measure fat thickness with a forest of shortest
paths, register a reference anatomy onto the subject and transfer its bones, muscles and organs,
then check the result on the scan's slices.
"""

from importlib.metadata import PackageNotFoundError, version

from .errors import InputError, MissingInputError
from .io import load_labels, load_surface, load_volume, save_labels, save_surface, save_volume
from .surface import Surface
from .volume import LabelVolume, Volume, reorient

try:
    __version__ = version("mri_anatomy")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0+unknown"

__all__ = [
    "InputError",
    "LabelVolume",
    "MissingInputError",
    "Surface",
    "Volume",
    "__version__",
    "load_labels",
    "load_surface",
    "load_volume",
    "reorient",
    "save_labels",
    "save_surface",
    "save_volume",
]
