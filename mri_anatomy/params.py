"""Every parameter of a run: one frozen dataclass per stage, gathered in :class:`PipelineParams`.

The sections of a config file are its fields (``segment:``, ``forest:``, ``place:``,
``register:``, ``fatmap:``, ``transfer:``, ``constrain:``, ``refine:``); every command that
runs the chain (``fatmap``, ``transfer``, ``batch``) reads the same sections with the same
strict loader (:mod:`mri_anatomy.config`).
A field left ``None`` is decided from the scan by :func:`mri_anatomy.pipeline.resolve_params`
(the interpolation grid, the registration's control spacing, the transfer's skin thickness,
how far a skin voxel looks for a tree); every output records the resolved parameters as
``params.yaml``, which given back with ``--config`` reproduces the run.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, field

from .config import from_mapping, load_params, to_plain
from .constraints import ConstraintParams
from .fatmap import FatmapParams
from .placement import PlaceParams
from .refine import RefineParams
from .register import RegisterParams
from .segment import SegmentParams
from .thickness import ForestParams
from .transfer import TransferParams

__all__ = ["PipelineParams"]


@dataclass(frozen=True)
class PipelineParams:
    """The parameters of :func:`mri_anatomy.pipeline.run`, one section per stage.

    Parameters
    ----------
    segment : SegmentParams
        Skin and fat segmentation (its ``contrast``: t1, dixon, ct, fat, t2fs).
    forest : ForestParams
        The forest of shortest paths and the thickness it gives.
    place : PlaceParams
        Where the reference lies on a partial scan, from the scan's content.
    register : RegisterParams
        The reference skin's registration onto the subject's.
    fatmap : FatmapParams
        The bake of the thickness into the reference's (u,v) texture.
    transfer : TransferParams
        Erosion, harmonic fields, bone fits.
    constrain : ConstraintParams
        The fit of constrained structures onto the subject's labels (when labels are given).
    refine : RefineParams
        The transferred anatomy refined by the scan's image (off by default).
    """

    segment: SegmentParams = field(default_factory=SegmentParams)
    forest: ForestParams = field(default_factory=ForestParams)
    place: PlaceParams = field(default_factory=PlaceParams)
    register: RegisterParams = field(default_factory=RegisterParams)
    fatmap: FatmapParams = field(default_factory=FatmapParams)
    transfer: TransferParams = field(default_factory=TransferParams)
    constrain: ConstraintParams = field(default_factory=ConstraintParams)
    refine: RefineParams = field(default_factory=RefineParams)

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> "PipelineParams":
        """Read a config file (its sections, each optional), strictly: unknown sections and
        keys, wrong types and repeated keys are refused, naming the file and the key."""
        return load_params(cls, path)

    def updated(self, changes: Mapping, *, source: str = "options") -> "PipelineParams":
        """These parameters with ``changes`` (a mapping of section to a mapping of keys, as
        in a config file) applied, checked like a config file."""
        return from_mapping(PipelineParams, _merged(to_plain(self), changes), source=source)


def _merged(base: dict, changes: Mapping) -> dict:
    out = dict(base)
    for key, value in changes.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), dict):
            out[key] = _merged(out[key], value)
        else:
            out[key] = value            # a wrong one is refused, naming it, by from_mapping
    return out
