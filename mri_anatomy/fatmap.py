"""Fat maps: fat thickness as a texture in a reference skin's (u,v) space (paper, section 5).

A subject's thickness per skin voxel is baked into the texture of the reference its skin was
registered with: each value is splatted (bilinearly) at its point's reference (u,v), the texels
the splats reach get the weighted mean, and the others are filled smoothly (the harmonic
function that agrees with the measured texels: Laplace's equation on the texture grid). Maps of
different people baked against one reference compare texel by texel and average into a
population map (:func:`average_fatmaps`); any target registered to that reference can be eroded
by sampling the map at its (u,v) (:meth:`FatMap.sample`).

UV convention: ``u`` and ``v`` in [0, 1]; ``texture_mm[i, j]`` is the texel centred at
``u = (j + 0.5) / width``, ``v = (i + 0.5) / height`` (row 0 at v = 0: the array is stored
v-up, so images are drawn with ``origin="lower"``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from .interpolate import HarmonicParams, harmonic_fill

__all__ = ["FORMAT", "FatMap", "FatmapParams", "UV_CONVENTION", "average_fatmaps", "bake_fatmap"]

UV_CONVENTION = ("u,v in [0,1]; texture[i, j] is the texel centred at u=(j+0.5)/width, "
                 "v=(i+0.5)/height; row 0 at v=0 (v up)")
FORMAT = "mri_anatomy.fatmap/1"


@dataclass(frozen=True)
class FatmapParams:
    """The bake of a fat map (:func:`bake_fatmap`): ``texture_size`` texels square, texels
    with less splat weight than ``min_weight`` filled in rather than measured."""

    texture_size: int = 512
    min_weight: float = 0.05

    def __post_init__(self):
        if not 2 <= self.texture_size <= 8192:
            raise ValueError(f"texture_size must be 2 to 8192 texels, got {self.texture_size}")
        if not self.min_weight > 0:
            raise ValueError(f"min_weight must be positive, got {self.min_weight}")


@dataclass(frozen=True, eq=False, repr=False)
class FatMap:
    """Fat thickness (mm) over a reference skin's (u,v) square.

    ``texture_mm`` (H, W) holds a value everywhere (measured or filled); ``coverage`` (H, W)
    is the splat weight each texel received (0 where the value was filled in, not measured).
    ``skin_mm`` (H, W), where the skin's own thickness was read on the image
    (:mod:`mri_anatomy.subvoxel`), holds it the same way (None where the skin was taken as a
    constant): the transfer then erodes the registered skin by the fat and this skin.
    """

    texture_mm: NDArray[np.float32]
    coverage: NDArray[np.float32]
    reference: str = ""
    uv_convention: str = UV_CONVENTION
    provenance: Mapping = field(default_factory=dict)
    skin_mm: NDArray[np.float32] | None = None

    def __post_init__(self):
        tex = np.asarray(self.texture_mm, dtype=np.float32)
        cov = np.asarray(self.coverage, dtype=np.float32)
        if tex.ndim != 2 or tex.shape != cov.shape or min(tex.shape) < 2:
            raise ValueError(f"texture and coverage must be 2-D of one shape, got {tex.shape} "
                             f"and {cov.shape}")
        if not np.isfinite(tex).all():
            raise ValueError("the texture holds NaN or infinite values")
        skin = None
        if self.skin_mm is not None:
            skin = np.asarray(self.skin_mm, dtype=np.float32)
            if skin.shape != tex.shape or not np.isfinite(skin).all():
                raise ValueError(f"the skin texture must be finite and of the texture's shape "
                                 f"{tex.shape}, got {skin.shape}")
        for a in (tex, cov, skin):
            if a is not None:
                a.setflags(write=False)
        object.__setattr__(self, "texture_mm", tex)
        object.__setattr__(self, "coverage", cov)
        object.__setattr__(self, "skin_mm", skin)
        object.__setattr__(self, "provenance", dict(self.provenance))

    @property
    def shape(self) -> tuple[int, int]:
        return self.texture_mm.shape

    @property
    def measured(self) -> NDArray[np.bool_]:
        return self.coverage > 0

    def sample(self, uv: NDArray) -> NDArray[np.float64]:
        """Thickness (mm) at (u,v) points (N, 2), bilinear; outside [0,1] clamps."""
        return _sample(self.texture_mm, uv)

    def sample_skin(self, uv: NDArray) -> NDArray[np.float64] | None:
        """The skin's thickness (mm) at (u,v) points, as :meth:`sample`; None where the map
        has no skin texture."""
        return None if self.skin_mm is None else _sample(self.skin_mm, uv)

    def stats(self) -> dict:
        m = self.measured
        t = self.texture_mm[m]
        out = {"shape": list(self.shape), "measured_share": float(m.mean()),
               "measured_mean_mm": float(t.mean()) if t.size else None,
               "measured_median_mm": float(np.median(t)) if t.size else None,
               "measured_max_mm": float(t.max()) if t.size else None}
        if self.skin_mm is not None and t.size:
            out["skin_median_mm"] = float(np.median(self.skin_mm[m]))
        return out

    def __repr__(self) -> str:
        s = self.stats()
        med = s["measured_median_mm"]
        return (f"FatMap({self.shape[1]}x{self.shape[0]} texels on {self.reference!r}, "
                f"{100 * s['measured_share']:.0f}% measured"
                + (f", median {med:.1f} mm)" if med is not None else ")"))

    @classmethod
    def zeros(cls, reference: str = "", *, size: int = 16) -> "FatMap":
        """A map with no fat anywhere (every texel measured as 0 mm): the transfer of a
        reference into a skin with none, as the fat editor needs for its bones."""
        return cls(np.zeros((size, size), np.float32), np.ones((size, size), np.float32),
                   reference=reference, provenance={"constant_mm": 0.0})


def _sample(texture: NDArray, uv: NDArray) -> NDArray[np.float64]:
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    h, w = texture.shape
    rows = np.clip(uv[:, 1], 0, 1) * h - 0.5
    cols = np.clip(uv[:, 0], 0, 1) * w - 0.5
    return ndimage.map_coordinates(texture.astype(np.float64), [rows, cols], order=1,
                                   mode="nearest")


def _harmonic_fill(values: NDArray, known: NDArray, tol_mm: float = 0.01) -> NDArray:
    """The harmonic function on the grid equal to ``values`` where ``known`` (5-point
    Laplacian, Neumann at the image border), to ``tol_mm``: the toolkit's multigrid
    (:func:`mri_anatomy.interpolate.harmonic_fill`) on a one-voxel-thick volume, 5x faster
    than a sparse direct solve on a 512^2 texture."""
    out = values.astype(np.float64).copy()
    if not known.any():
        return np.zeros_like(out)
    if known.all():
        return out
    res = harmonic_fill(out[:, :, None], known[:, :, None], np.ones(known.shape + (1,), bool),
                        (1.0, 1.0, 1.0), params=HarmonicParams(tol=tol_mm))
    return np.asarray(res.values[:, :, 0], np.float64)


def bake_fatmap(uv: NDArray, thickness_mm: NDArray, *, size: int | tuple[int, int] = 512,
                reference: str = "", min_weight: float = 0.05,
                provenance: Mapping | None = None, skin_mm: NDArray | None = None) -> FatMap:
    """Bake thickness values at reference (u,v) points into a texture.

    Parameters
    ----------
    uv : (N, 2)
        Each value's reference (u,v) (from :func:`mri_anatomy.register.correspondence`).
    thickness_mm : (N,)
    size : int or (height, width)
    min_weight : float
        Texels with less splat weight are filled in rather than measured.
    skin_mm : (N,), optional
        The skin's thickness at the same points (NaN where it was not read), baked into the
        map's skin texture the same way.
    """
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    values = np.asarray(thickness_mm, dtype=float).ravel()
    if len(uv) != len(values):
        raise ValueError(f"{len(uv)} uv points but {len(values)} thickness values")
    ok = np.isfinite(uv).all(1) & np.isfinite(values)
    h, w = (size, size) if np.isscalar(size) else size
    acc, wsum = _splat(uv[ok], values[ok], h, w)
    known = wsum >= min_weight
    mean = np.divide(acc, wsum, out=np.zeros_like(acc), where=known)
    texture = _harmonic_fill(mean, known)
    skin = None
    if skin_mm is not None:
        skin_values = np.asarray(skin_mm, dtype=float).ravel()
        if len(skin_values) != len(values):
            raise ValueError(f"{len(values)} thickness values but {len(skin_values)} skin ones")
        read = ok & np.isfinite(skin_values)
        if read.any():
            s_acc, s_sum = _splat(uv[read], skin_values[read], h, w)
            s_known = s_sum >= min_weight
            skin = _harmonic_fill(np.divide(s_acc, s_sum, out=np.zeros_like(s_acc),
                                            where=s_known), s_known).astype(np.float32)
    record = dict(provenance or {})
    record.setdefault("points", int(ok.sum()))
    return FatMap(texture.astype(np.float32), np.where(known, wsum, 0).astype(np.float32),
                  reference=reference, provenance=record, skin_mm=skin)


def _splat(uv: NDArray, values: NDArray, h: int, w: int) -> tuple[NDArray, NDArray]:
    """Bilinear splats of ``values`` at ``uv`` on an (h, w) texture: the weighted sums and
    the weights."""
    x = np.clip(uv[:, 0], 0, 1) * w - 0.5
    y = np.clip(uv[:, 1], 0, 1) * h - 0.5
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = x - x0, y - y0
    acc = np.zeros(h * w)
    wsum = np.zeros(h * w)
    for dy, dx, wt in ((0, 0, (1 - fy) * (1 - fx)), (0, 1, (1 - fy) * fx),
                       (1, 0, fy * (1 - fx)), (1, 1, fy * fx)):
        r, c = np.clip(y0 + dy, 0, h - 1), np.clip(x0 + dx, 0, w - 1)
        flat = r * w + c
        acc += np.bincount(flat, wt * values, minlength=h * w)
        wsum += np.bincount(flat, wt, minlength=h * w)
    return acc.reshape(h, w), wsum.reshape(h, w)


def average_fatmaps(maps: Sequence[FatMap], *, weights: Sequence[float] | None = None
                    ) -> FatMap:
    """A population map: per texel, the mean of the maps that measured it (each weighted by
    its coverage and by ``weights``); texels none measured are filled harmonically."""
    maps = list(maps)
    if not maps:
        raise ValueError("average_fatmaps needs at least one map")
    shape, ref = maps[0].shape, maps[0].reference
    for i, m in enumerate(maps):
        if m.shape != shape:
            raise ValueError(f"map {i} has shape {m.shape}, map 0 {shape}: bake them at one size")
        if m.reference != ref:
            raise ValueError(f"map {i} is on reference {m.reference!r}, map 0 on {ref!r}: maps "
                             f"compare only on one reference")
    wts = np.ones(len(maps)) if weights is None else np.asarray(weights, float)
    acc = sum(wt * m.coverage * m.texture_mm.astype(np.float64) for wt, m in zip(wts, maps))
    cov = sum(wt * m.coverage.astype(np.float64) for wt, m in zip(wts, maps))
    known = cov > 0
    mean = np.divide(acc, cov, out=np.zeros(shape), where=known)
    texture = _harmonic_fill(mean, known)
    skin = None
    if all(m.skin_mm is not None for m in maps):
        s_acc = sum(wt * m.coverage * m.skin_mm.astype(np.float64) for wt, m in zip(wts, maps))
        skin = _harmonic_fill(np.divide(s_acc, cov, out=np.zeros(shape), where=known),
                              known).astype(np.float32)
    record = {"average_of": len(maps), "weights": wts.tolist(),
              "atlas": maps[0].provenance.get("atlas"),
              "inputs": [m.provenance.get("subject") for m in maps]}
    return FatMap(texture.astype(np.float32), cov.astype(np.float32), reference=ref,
                  provenance=record, skin_mm=skin)
