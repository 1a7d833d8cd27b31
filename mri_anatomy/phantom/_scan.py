"""Synthetic images from the phantom's tissue map: T1-weighted MRI, Dixon fat/water, CT, and
fat-suppressed T2 (``t2fs``).

Each tissue has a nominal T1-weighted signal (fat-bright, fat = 1), a fat fraction and a proton
density (Dixon), a Hounsfield value and a fat-suppressed T2 signal (fluid bright, fat dark). The image is the tissue map's nominal values times a
mild per-tissue texture, blurred by a point spread function of half a voxel (partial volume),
then, for MRI, multiplied by a smooth bias field with Rician noise, and for CT given Gaussian
noise and a scanner table under the back.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from ._body import TISSUE_CODE, TISSUES

# name: (T1 signal, fat fraction, proton density, HU, fat-suppressed T2 signal)
TISSUE_PROPERTIES = {
    "air": (0.0, 0.0, 0.0, -1000.0, 0.00),
    "skin": (0.45, 0.10, 0.75, 30.0, 0.45),
    "fat": (1.00, 0.92, 1.00, -100.0, 0.10),
    "visceral_fat": (0.95, 0.90, 1.00, -95.0, 0.10),
    "soft_tissue": (0.40, 0.15, 0.75, 25.0, 0.35),
    "muscle": (0.30, 0.03, 0.75, 50.0, 0.22),
    "cortical_bone": (0.04, 0.00, 0.05, 1100.0, 0.03),
    "marrow": (0.62, 0.50, 0.80, 230.0, 0.18),
    "disc": (0.30, 0.02, 0.75, 85.0, 0.55),
    "csf": (0.10, 0.00, 1.00, 8.0, 1.00),
    "cord": (0.34, 0.00, 0.80, 35.0, 0.45),
    "lung": (0.03, 0.00, 0.08, -850.0, 0.04),
    "heart": (0.22, 0.00, 0.90, 40.0, 0.30),
    "liver": (0.45, 0.04, 0.80, 60.0, 0.30),
    "spleen": (0.33, 0.01, 0.85, 48.0, 0.60),
    "kidney": (0.33, 0.01, 0.85, 35.0, 0.62),
    "urine": (0.07, 0.00, 1.00, 6.0, 1.00),
    "bowel": (0.38, 0.05, 0.80, 32.0, 0.50),
    "stomach": (0.30, 0.03, 0.85, 20.0, 0.60),
    "blood": (0.06, 0.00, 0.90, 42.0, 0.20),
    "brain": (0.50, 0.00, 0.80, 35.0, 0.50),
    "airway": (0.0, 0.0, 0.0, -1000.0, 0.00),
    "cartilage": (0.28, 0.00, 0.70, 140.0, 0.35),
    "table": (0.0, 0.0, 0.0, -300.0, 0.00),
}
assert set(TISSUE_PROPERTIES) == set(TISSUES)
_TABLE = np.array([TISSUE_PROPERTIES[name] for name in TISSUES])

#: CT noise is ``noise * CT_NOISE_HU`` HU (0.02 -> 10 HU)
CT_NOISE_HU = 500.0


def _smooth_noise(shape, rng, sigma_vox):
    field = ndimage.gaussian_filter(rng.standard_normal(shape).astype(np.float32), sigma_vox)
    return field / max(float(field.std()), 1e-6)


def _bias_field(points_ras_mm, rng, amplitude):
    """A smooth multiplicative field: exp of a few long-wavelength cosines, +-amplitude.

    Evaluated on every fourth voxel and interpolated (it varies over the whole field of view).
    """
    shape = points_ras_mm.shape[:3]
    extent = np.ptp(points_ras_mm.reshape(-1, 3), axis=0).max() + 1.0
    n = 5
    waves = rng.normal(size=(n, 3))
    waves /= np.linalg.norm(waves, axis=1, keepdims=True)
    waves *= 2 * np.pi / (extent * rng.uniform(1.2, 2.5, (n, 1)))
    phases = rng.uniform(0, 2 * np.pi, n)
    step = 4
    coarse = points_ras_mm[::step, ::step, ::step]
    field = np.cos(coarse @ waves.T + phases).sum(-1)
    field /= max(np.abs(field).max(), 1e-6)
    coords = np.stack(np.meshgrid(*[np.arange(s) / step for s in shape], indexing="ij"))
    full = ndimage.map_coordinates(field.astype(np.float32), coords.reshape(3, -1), order=1,
                                   mode="nearest").reshape(shape)
    return np.exp(amplitude * full).astype(np.float32)


def synthesize(tissue: np.ndarray, points_ras_mm: np.ndarray, spacing_mm, *, contrast: str,
               noise: float, bias: float, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Images (float32, on the tissue map's grid) for one contrast.

    Returns ``{"t1": ...}``, ``{"t2fs": ...}``, ``{"fat": ..., "water": ...}`` or
    ``{"ct": ...}``. MRI signals are scaled so that subcutaneous fat (for ``t2fs``, fluid)
    reads about 1000.
    """
    shape = tissue.shape
    texture = 1.0 + 0.04 * _smooth_noise(shape, rng, 1.5)
    bowel = tissue == TISSUE_CODE["bowel"]
    if bowel.any():
        texture[bowel] *= 1.0 + 0.12 * _smooth_noise(shape, rng, 1.0)[bowel]
    psf = 0.5
    if contrast == "ct":
        img = _TABLE[tissue, 3].astype(np.float32)
        img = ndimage.gaussian_filter(img + (texture - 1.0) * 20.0, psf)
        img += rng.normal(0.0, noise * CT_NOISE_HU, shape).astype(np.float32)
        return {"ct": np.clip(img, -1024.0, 3071.0).astype(np.float32)}
    field = _bias_field(points_ras_mm, rng, bias) if bias > 0 else 1.0
    sigma = noise * 1000.0

    def mr(values):
        clean = ndimage.gaussian_filter((values * texture).astype(np.float32), psf) * field
        clean *= 1000.0
        real = clean + rng.normal(0.0, sigma, shape).astype(np.float32)
        imag = rng.normal(0.0, sigma, shape).astype(np.float32)
        return np.hypot(real, imag).astype(np.float32)

    if contrast == "t1":
        return {"t1": mr(_TABLE[tissue, 0])}
    if contrast == "t2fs":
        return {"t2fs": mr(_TABLE[tissue, 4])}
    ff, pd = _TABLE[tissue, 1], _TABLE[tissue, 2]
    return {"fat": mr(ff * pd), "water": mr((1.0 - ff) * pd)}


def add_table(tissue: np.ndarray, label: np.ndarray, points_ras_mm: np.ndarray) -> np.ndarray:
    """The CT scanner table: a curved slab under the patient's back (tissue ``table``, label
    background). Returns a new tissue map."""
    body = label > 0
    if not body.any():
        return tissue
    pts = points_ras_mm.reshape(tissue.shape + (3,))
    y_body = pts[..., 1][body]
    x_mid = float(np.median(pts[..., 0][body]))
    top = float(y_body.min()) - 4.0
    x, y = pts[..., 0], pts[..., 1]
    sag = 0.0008 * (x - x_mid) ** 2  # the table curves up at its edges
    height = top - sag - y
    slab = (height >= 0) & (height <= 45.0) & (np.abs(x - x_mid) < 240.0) & ~body
    out = tissue.copy()
    out[slab] = TISSUE_CODE["table"]
    return out
