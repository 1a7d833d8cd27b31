"""Phantom configs: ``phantom:`` and ``scan:`` sections of a YAML file."""

from __future__ import annotations

import os

import numpy as np

from ..config import load_config, section_to
from ..errors import InputError
from ._params import PhantomParams, ScanParams

__all__ = ["load_phantom_config", "phantom_from_section"]


def phantom_from_section(values: dict, *, source="config") -> PhantomParams:
    """``PhantomParams`` from a section; ``preset: NAME`` or ``random: SEED`` give the base that
    the other keys override."""
    values = dict(values)
    preset, seed = values.pop("preset", None), values.pop("random", None)
    if preset is not None and seed is not None:
        raise InputError(source, "section 'phantom': give 'preset' or 'random', not both")
    try:
        if seed is not None:
            base = PhantomParams.random(np.random.default_rng(int(seed))).to_dict()
        else:
            base = PhantomParams.preset(preset or "lean").to_dict()
    except ValueError as exc:
        raise InputError(source, f"section 'phantom': {exc}") from None
    return section_to(PhantomParams, {**base, **values}, source=source, section="phantom")


def load_phantom_config(path: str | os.PathLike) -> tuple[PhantomParams, ScanParams]:
    """Read a phantom config (see ``sample_configs/phantom_*.yaml``)."""
    config = load_config(path, sections=("phantom", "scan"))
    params = phantom_from_section(config.get("phantom", {}), source=path)
    scan = section_to(ScanParams, config.get("scan", {}), source=path, section="scan")
    return params, scan
