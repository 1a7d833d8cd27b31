"""A parametric human phantom whose every structure is known.

The body is built from implicit functions: a lean (muscle) envelope over a skeleton of separate
vertebrae, ribs, pelvis and long bones, with muscles and organs inside; subcutaneous fat of a known,
smoothly varying thickness and a skin of about 2 mm outside. From one :class:`PhantomParams` it
gives a synthetic scan (fat-bright T1 MRI, Dixon fat/water, or CT) on any grid, the exact label
map, the true fat thickness under every skin point and a mesh of every structure.

>>> from mri_anatomy.phantom import PhantomParams, ScanParams, make_subject
>>> subject = make_subject(PhantomParams.preset("android"), ScanParams(region="abdomen"))
"""

from ._body import FILLER_NAMES, TISSUES, PhantomBody, sagittal_plane
from ._config import load_phantom_config
from ._meshes import SKIN_SURFACES, all_meshes, skin_meshes, structure_mesh
from ._params import CONTRASTS, FAT_PATTERNS, REGIONS, PhantomParams, ScanParams
from ._subject import TISSUE_CLASS_NAMES, PhantomSubject, make_subject, scan_affine

__all__ = [
    "CONTRASTS",
    "FAT_PATTERNS",
    "FILLER_NAMES",
    "REGIONS",
    "SKIN_SURFACES",
    "TISSUES",
    "TISSUE_CLASS_NAMES",
    "PhantomBody",
    "PhantomParams",
    "PhantomSubject",
    "ScanParams",
    "all_meshes",
    "load_phantom_config",
    "make_subject",
    "sagittal_plane",
    "scan_affine",
    "skin_meshes",
    "structure_mesh",
]
