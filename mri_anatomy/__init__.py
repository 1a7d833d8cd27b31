"""mri_anatomy: the MRI path of *Anatomy Transfer* (Ali-Hamadi et al., ACM TOG 2013).

Load a scan, segment skin and subcutaneous fat, measure fat thickness with a forest of shortest
paths, register a reference anatomy onto the subject and transfer its bones, muscles and organs,
then check the result on the scan's slices::

    import mri_anatomy as ma
    scan = ma.load_volume("scan.nii.gz")
    result = ma.run(scan, reference="phantom", contrast="t1")    # fat map + transfer
    comparison = ma.compare(result, ma.load_labels("labels.nii.gz"), "name_map.yaml")
    ma.viz.plot_comparison(comparison, scan)                     # slice by slice

``ma.save_result`` / ``ma.load_result`` write and read a result folder; the drawing functions
are in ``ma.viz`` (imported on first use).
"""

from importlib import import_module
from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("mri_anatomy")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0+unknown"

from .anatomy import Plane, ReferenceAnatomy, Structure  # noqa: E402
from .errors import InputError, MissingInputError  # noqa: E402
from .fatmap import FatMap  # noqa: E402
from .io import (  # noqa: E402
    load_fatmap,
    load_labels,
    load_report,
    load_result,
    load_surface,
    load_volume,
    save_fatmap,
    save_labels,
    save_result,
    save_surface,
    save_volume,
)
from .params import PipelineParams  # noqa: E402
from .pipeline import run  # noqa: E402
from .reference import get_reference, load_reference, phantom_reference  # noqa: E402
from .result import Comparison, PipelineResult  # noqa: E402
from .surface import Surface  # noqa: E402
from .validate import compare, load_name_map  # noqa: E402
from .volume import LabelVolume, Volume, reorient  # noqa: E402

__all__ = [
    "Comparison",
    "FatMap",
    "InputError",
    "LabelVolume",
    "MissingInputError",
    "PipelineParams",
    "PipelineResult",
    "Plane",
    "ReferenceAnatomy",
    "Structure",
    "Surface",
    "Volume",
    "__version__",
    "compare",
    "get_reference",
    "load_fatmap",
    "load_labels",
    "load_name_map",
    "load_reference",
    "load_report",
    "load_result",
    "load_surface",
    "load_volume",
    "phantom_reference",
    "reorient",
    "run",
    "save_fatmap",
    "save_labels",
    "save_result",
    "save_surface",
    "save_volume",
    "viz",
]


def __getattr__(name):
    """``ma.viz`` (and the other subpackages) on first use: ``import mri_anatomy`` does not
    import Matplotlib."""
    if name in ("viz", "phantom", "cli", "batch", "demo", "datasets"):
        return import_module(f".{name}", __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
