"""A layered trunk whose fat thickness cannot agree with the estimator by construction.

The main phantom defines its fat layer the way the default thickness estimator measures it (an
offset along the lean envelope's normal) and gives every subject the same 2 mm skin. This one is
written apart from it and from :mod:`mri_anatomy.thickness`:

- the body is a generalised elliptic cylinder; the skin's inner surface, the fascia (the floor of
  the subcutaneous fat) and the inside of the muscle wall are each their own star-shaped surface
  about the body's axis (a polar radius per angle and height), not offsets of one another;
- the skin is 1.2-3.5 mm thick, varying over the body;
- the true fat thickness under a skin point is the exact distance from its point on the skin's
  inner surface to the fascia surface (nearest point, on a dense sampling of that surface): it is
  defined by no normal;
- a fibrous sheet across the fat (``septum_mm``; none by default), as real subcutaneous fat has
  one, counted as the layer's in the labels and the truth;
- the image is rendered with partial volume (each voxel the mean of ``supersample**3`` points),
  a Gaussian point spread, a smooth bias field and Rician noise (Gaussian for CT), on any grid:
  anisotropic, oblique, flipped.

>>> from mri_anatomy.phantom.layers import LayeredTrunk
>>> trunk = LayeredTrunk()
>>> scan = trunk.scan(spacing_mm=(3.0, 3.0, 3.0), rotation_deg=(4, -3, 10), flip=(1,))
>>> image = scan.image("t1")                              # doctest: +SKIP
>>> scan.truth.at(points)          # doctest: +SKIP  (true fat thickness under points)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from ..tissue_classes import TISSUE_LABELS
from ..volume import LabelVolume, Volume
from ._scan import CT_NOISE_HU, _bias_field

__all__ = ["LAYERS", "LayeredScan", "LayeredTrunk"]

#: the tissues, inside out, with (T1 signal, fat fraction, proton density, HU, T2-FS signal)
LAYERS = {
    "air": (0.0, 0.0, 0.0, -1000.0, 0.0),
    "skin": (0.45, 0.10, 0.75, 30.0, 0.45),
    "fat": (1.00, 0.92, 1.00, -100.0, 0.10),
    "muscle": (0.30, 0.03, 0.75, 50.0, 0.22),
    "visceral_fat": (0.95, 0.90, 1.00, -95.0, 0.10),
    "organ": (0.42, 0.05, 0.80, 45.0, 0.40),
    # the membranous layer of the subcutaneous fat (Scarpa's fascia): connective tissue, part
    # of the layer (labelled and measured as its fat), drawn only where asked for
    "septum": (0.30, 0.05, 0.75, 40.0, 0.22),
}
_CODE = {name: i for i, name in enumerate(LAYERS)}
_PROPS = np.array(list(LAYERS.values()))
_COLUMN = {"t1": 0, "ct": 3, "t2fs": 4}


def _ellipse_radius(a, b, phi):
    """Polar radius of the ellipse with semi-axes ``a`` (x) and ``b`` (y) at angle ``phi``
    from the x axis."""
    return a * b / np.sqrt((b * np.cos(phi)) ** 2 + (a * np.sin(phi)) ** 2)


@dataclass(frozen=True)
class LayeredTrunk:
    """The body: surfaces as polar radii about the superior axis through the origin.

    Parameters
    ----------
    semi_axes_mm : (left-right, anterior-posterior) semi-axes of the outer surface at mid height
    length_mm : the trunk's height (centred on z = 0)
    skin_mm : (thinnest, thickest) skin
    fat_mm : (thinnest, thickest) subcutaneous fat, measured radially (the truth is not)
    wall_mm : the muscle wall under the fascia
    septum_mm : the thickness of a fibrous sheet across the fat (0: none), at ``septum_at`` of
        the fat's depth from the skin; it belongs to the layer (the truth is unchanged and the
        labels call it fat), as the membranous layer of real subcutaneous fat does
    """

    semi_axes_mm: tuple[float, float] = (150.0, 105.0)
    length_mm: float = 180.0
    skin_mm: tuple[float, float] = (1.2, 3.5)
    fat_mm: tuple[float, float] = (6.0, 32.0)
    wall_mm: float = 14.0
    septum_mm: float = 0.0
    septum_at: float = 0.45

    # ---- the surfaces ------------------------------------------------------------------------
    def _outer(self, phi, z):
        a0, b0 = self.semi_axes_mm
        t = z / self.length_mm
        a = a0 * (1.0 + 0.05 * np.sin(2.0 * np.pi * t))
        b = b0 * (1.0 + 0.04 * np.cos(2.0 * np.pi * t + 0.5))
        return _ellipse_radius(a, b, phi) * (1.0 + 0.025 * np.cos(3.0 * phi + 1.3 * t))

    def _skin(self, phi, z):
        lo, hi = self.skin_mm
        t = z / self.length_mm
        w = 0.5 + 0.5 * np.sin(phi + 0.7) * np.cos(np.pi * t + 0.4)
        return lo + (hi - lo) * w

    def _fat(self, phi, z):
        lo, hi = self.fat_mm
        t = z / self.length_mm
        # thick over the belly (phi = pi/2: anterior), thin at the sides, varying with height
        w = (0.55 + 0.3 * np.sin(phi) + 0.15 * np.cos(2.0 * phi + 2.0 * t)
             - 0.12 * np.cos(phi - 0.8) * np.sin(2.0 * np.pi * t))
        return lo + (hi - lo) * np.clip(w, 0.0, 1.0)

    def radii(self, phi, z) -> dict[str, NDArray]:
        """The polar radius of each surface: outer, skin (its inner face), fascia, wall."""
        outer = self._outer(phi, z)
        skin = outer - self._skin(phi, z)
        fascia = skin - self._fat(phi, z)
        return {"outer": outer, "skin": skin, "fascia": fascia,
                "wall": fascia - self.wall_mm * (1.0 + 0.2 * np.cos(2.0 * phi))}

    def tissue(self, xyz: NDArray) -> NDArray[np.uint8]:
        """The tissue code (:data:`LAYERS` order) at body points ``xyz`` (N, 3), mm."""
        return self._tissue(xyz)[0]

    def _tissue(self, xyz: NDArray, reach: float | None = None
                ) -> tuple[NDArray[np.uint8], NDArray[np.bool_] | None]:
        """:meth:`tissue`, and with ``reach`` (mm) whether every point within ``reach`` of each
        point is of its tissue: it lies more than ``2 reach`` from each surface and from the
        septum's faces along its radius (the surfaces' radii change by less than 0.85 mm a
        mm across the trunk, round the angle and along the height: measured, at most 0.76 on
        the wall, 0.70 on the fascia, 0.54 on the skin's faces, 0.58 on the septum), more than
        ``reach`` from the trunk's cut ends, and, inside the wall, the visceral pattern stays
        on its side of its threshold (its gradient there and the bound of its second
        derivatives, 0.006 a square mm, say by how much it may change)."""
        x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        rho = np.hypot(x, y)
        phi = np.arctan2(y, x)
        r = self.radii(phi, z)
        out = np.full(len(xyz), _CODE["organ"], np.uint8)
        # fat among the organs inside the wall: a smooth pattern (the forest must stop at the wall)
        pattern = np.sin(x / 23.0) * np.cos(y / 17.0) + 0.5 * np.sin(z / 29.0)
        out[pattern > 0.35] = _CODE["visceral_fat"]
        out[rho >= r["wall"]] = _CODE["muscle"]
        out[rho >= r["fascia"]] = _CODE["fat"]
        if self.septum_mm > 0:
            middle = r["skin"] - self.septum_at * (r["skin"] - r["fascia"])
            out[np.abs(rho - middle) <= 0.5 * self.septum_mm] = _CODE["septum"]
        out[rho >= r["skin"]] = _CODE["skin"]
        out[(rho >= r["outer"]) | (np.abs(z) > 0.5 * self.length_mm)] = _CODE["air"]
        if reach is None:
            return out, None
        radial = np.min([np.abs(rho - r[name]) for name in ("wall", "fascia", "skin", "outer")],
                        axis=0)
        if self.septum_mm > 0:
            radial = np.minimum(radial, np.abs(np.abs(rho - middle) - 0.5 * self.septum_mm))
        uniform = (radial > 2.0 * reach) & (np.abs(np.abs(z) - 0.5 * self.length_mm) > reach)
        inside = uniform & (rho < r["wall"])
        gx = np.cos(x[inside] / 23.0) * np.cos(y[inside] / 17.0) / 23.0
        gy = -np.sin(x[inside] / 23.0) * np.sin(y[inside] / 17.0) / 17.0
        gz = 0.5 * np.cos(z[inside] / 29.0) / 29.0
        change = np.sqrt(gx ** 2 + gy ** 2 + gz ** 2) * reach + 0.5 * 0.006 * reach ** 2
        uniform[inside] = np.abs(pattern[inside] - 0.35) > change + 1e-9
        return out, uniform

    # ---- the truth -------------------------------------------------------------------------
    def _surface_points(self, which: str, z_range, step_mm: float) -> NDArray:
        a = max(self.semi_axes_mm) * 1.1
        n_phi = int(np.ceil(2.0 * np.pi * a / step_mm))
        phi = np.linspace(-np.pi, np.pi, n_phi, endpoint=False)
        z = np.arange(z_range[0], z_range[1] + step_mm, step_mm)
        pp, zz = np.meshgrid(phi, z, indexing="ij")
        rr = self.radii(pp, zz)[which]
        return np.column_stack([(rr * np.cos(pp)).ravel(), (rr * np.sin(pp)).ravel(), zz.ravel()])

    def truth(self, *, step_mm: float = 0.5) -> "LayerTruth":
        """The exact fat and skin thickness over the skin, as a table in (angle, height)."""
        return LayerTruth(self, step_mm)

    # ---- the scan --------------------------------------------------------------------------
    def scan(self, *, spacing_mm=(2.0, 2.0, 2.0), rotation_deg=(0.0, 0.0, 0.0), flip=(),
             length_mm: float | None = None, supersample: int = 3, psf_voxels: float = 0.5,
             noise: float = 0.02, bias: float = 0.2, seed: int = 0,
             truth: "LayerTruth | None" = None) -> "LayeredScan":
        """The trunk on a grid, ready to be imaged in any contrast (:meth:`LayeredScan.image`).

        The grid's axes are the world's (RAS) rotated by ``rotation_deg`` (about x, y, z,
        degrees), with the voxel axes listed in ``flip`` (0, 1, 2) reversed; it covers the body
        with a 12 mm margin across and ``length_mm`` of its height, the middle (default 80 mm;
        the trunk's height less 20 mm at most).
        """
        spacing = np.asarray(spacing_mm, float)
        if spacing.shape != (3,) or not np.all(spacing > 0):
            raise ValueError(f"spacing_mm must be three positive sizes, got {spacing_mm!r}")
        rot = _rotation(np.radians(rotation_deg))
        length = min(80.0 if length_mm is None else float(length_mm), self.length_mm - 20.0)
        half = np.array([max(self.semi_axes_mm) * 1.15 + 12.0] * 2 + [0.5 * length])
        # the grid's extent along its own axes: the body's box, rotated (its height cut to the
        # slab asked for)
        corners = np.array(np.meshgrid(*[[-1, 1]] * 3, indexing="ij")).reshape(3, -1).T * half
        ext = np.abs(corners @ rot).max(0)
        ext[2] = min(ext[2], 0.5 * length)
        shape = tuple(int(n) for n in np.ceil(2 * ext / spacing))
        m = rot * spacing
        origin = -m @ ((np.asarray(shape) - 1) / 2.0)
        for axis in flip:
            origin = origin + m[:, axis] * (shape[axis] - 1)
            m[:, axis] = -m[:, axis]
        affine = np.eye(4)
        affine[:3, :3], affine[:3, 3] = m, origin
        fractions, centre = self._render(shape, affine, supersample)
        return LayeredScan(self, affine, fractions,
                           LabelVolume(_tissue_labels(centre), affine, names=_LABEL_NAMES),
                           truth if truth is not None else self.truth(),
                           psf_voxels, noise, bias, seed)

    def _render(self, shape, affine, n: int, *, every_point: bool = False):
        """Per voxel the share of each tissue among ``n**3`` points spread over it, and the
        tissue at its centre.

        A voxel that :meth:`_tissue` finds of one tissue within the reach of its farthest
        point is that tissue throughout: its points are not evaluated (``every_point``: they
        are, as a check; the result is the same to the bit)."""
        sub = (np.arange(n) + 0.5) / n - 0.5
        offsets = np.array(np.meshgrid(sub, sub, sub, indexing="ij")).reshape(3, -1).T
        reach = float(np.linalg.norm(offsets @ affine[:3, :3].T, axis=1).max())
        fractions = np.zeros(shape + (len(LAYERS),), np.float32)
        centre = np.zeros(shape, np.uint8)
        i, j = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij")
        for k in range(shape[2]):
            ijk = np.column_stack([i.ravel(), j.ravel(), np.full(i.size, k)]).astype(float)
            code, whole = self._tissue(ijk @ affine[:3, :3].T + affine[:3, 3], reach)
            centre[..., k] = code.reshape(shape[:2])
            counts = np.zeros((i.size, len(LAYERS)), np.float32)
            if every_point:
                whole[:] = False
            mixed = np.flatnonzero(~whole)
            counts[whole, code[whole]] = len(offsets)
            for off in offsets:
                pts = (ijk[mixed] + off) @ affine[:3, :3].T + affine[:3, 3]
                counts[mixed, self.tissue(pts)] += 1.0
            fractions[:, :, k] = (counts / len(offsets)).reshape(shape[:2] + (len(LAYERS),))
        return fractions, centre


_LABEL_NAMES = dict(TISSUE_LABELS)


def _tissue_labels(centre: NDArray) -> NDArray[np.uint8]:
    ids = {name: i for i, name in TISSUE_LABELS.items()}
    # air, skin, fat, muscle; visceral fat and the organs are the inner body; the septum is
    # the subcutaneous fat's
    lut = np.array([ids["background"], ids["skin"], ids["subcutaneous_fat"], ids["muscle"],
                    ids["inner_body"], ids["inner_body"], ids["subcutaneous_fat"]], np.uint8)
    return lut[centre]


def _rotation(angles) -> NDArray:
    ax, ay, az = angles
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    rz = np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1]])
    return rz @ ry @ rx


def _synthesize(fractions, affine, contrast, psf, noise, bias, rng) -> dict[str, NDArray]:
    shape = fractions.shape[:3]
    if contrast == "ct":
        img = ndimage.gaussian_filter(fractions @ _PROPS[:, 3].astype(np.float32), psf)
        img += rng.normal(0.0, noise * CT_NOISE_HU, shape).astype(np.float32)
        return {"ct": np.clip(img, -1024.0, 3071.0).astype(np.float32)}
    points = (np.indices(shape).reshape(3, -1).T @ affine[:3, :3].T
              + affine[:3, 3]).reshape(shape + (3,))
    gain = _bias_field(points, rng, bias) if bias > 0 else 1.0
    sigma = noise * 1000.0

    def mr(values):
        clean = ndimage.gaussian_filter((fractions @ values.astype(np.float32)), psf)
        clean = clean * gain * 1000.0
        real = clean + rng.normal(0.0, sigma, shape).astype(np.float32)
        imag = rng.normal(0.0, sigma, shape).astype(np.float32)
        return np.hypot(real, imag).astype(np.float32)

    if contrast in ("t1", "t2fs"):
        return {contrast: mr(_PROPS[:, _COLUMN[contrast]])}
    ff, pd = _PROPS[:, 1], _PROPS[:, 2]
    return {"fat": mr(ff * pd), "water": mr((1.0 - ff) * pd)}


class LayerTruth:
    """The exact skin and fat thickness of a :class:`LayeredTrunk`, tabulated in (angle,
    height) over the skin's inner surface and looked up at any point by its angle and height.

    Fat: the distance from the skin's inner surface to the nearest point of the fascia surface
    (sampled every ``step_mm``; the nearest sample is within ``step_mm**2 / (8 d)`` of the
    exact distance ``d``). Skin: the distance from the skin's inner surface to the outer
    surface, the same way.
    """

    def __init__(self, body: LayeredTrunk, step_mm: float):
        from scipy.spatial import cKDTree

        half = 0.5 * body.length_mm
        self.body = body
        self.phi = np.linspace(-np.pi, np.pi, 721)
        self.z = np.arange(-half + 2.0, half - 2.0 + 1e-9, 1.0)
        pp, zz = np.meshgrid(self.phi, self.z, indexing="ij")
        r = body.radii(pp, zz)
        inner = np.column_stack([(r["skin"] * np.cos(pp)).ravel(),
                                 (r["skin"] * np.sin(pp)).ravel(), zz.ravel()])
        self.fat_mm = np.empty(pp.shape)
        self.skin_mm = np.empty(pp.shape)
        for name, out in (("fascia", self.fat_mm), ("outer", self.skin_mm)):
            cloud = body._surface_points(name, (-half, half), step_mm)
            d, _ = cKDTree(cloud).query(inner, workers=-1)
            out[...] = d.reshape(pp.shape)

    def at(self, points: NDArray, which: str = "fat") -> NDArray[np.float64]:
        """The true thickness (mm) under points (N, 3) near the skin, by their angle and
        height (linear in both)."""
        from scipy.interpolate import RegularGridInterpolator

        table = {"fat": self.fat_mm, "skin": self.skin_mm}[which]
        phi = np.arctan2(points[:, 1], points[:, 0])
        z = np.clip(points[:, 2], self.z[0], self.z[-1])
        return RegularGridInterpolator((self.phi, self.z), table)(np.column_stack([phi, z]))


@dataclass(frozen=True, eq=False)
class LayeredScan:
    """A :class:`LayeredTrunk` on a grid: each voxel's share of every tissue (``fractions``,
    :data:`LAYERS` order), the voxel-centre ``labels`` (:data:`TISSUE_LABELS` ids), the body's
    ``truth``, and the scanner's point spread (voxels), noise and bias field, from which
    :meth:`image` makes the image in any contrast."""

    body: LayeredTrunk
    affine: NDArray = field(repr=False)
    fractions: NDArray = field(repr=False)
    labels: LabelVolume = field(repr=False)
    truth: LayerTruth = field(repr=False)
    psf_voxels: float = 0.5
    noise: float = 0.02
    bias: float = 0.2
    seed: int = 0

    def image(self, contrast: str):
        """The image in ``contrast`` (``t1``, ``ct``, ``t2fs``: a Volume; ``dixon``: the
        mapping ``{"fat": ..., "water": ...}`` that :func:`mri_anatomy.segment` takes)."""
        if contrast not in ("t1", "dixon", "ct", "t2fs"):
            raise ValueError(f"contrast must be t1, dixon, ct or t2fs, got {contrast!r}")
        rng = np.random.default_rng(self.seed)
        images = _synthesize(self.fractions, self.affine, contrast, self.psf_voxels,
                             self.noise, self.bias, rng)
        out = {k: Volume(v, self.affine) for k, v in images.items()}
        return out if contrast == "dixon" else out[contrast]
