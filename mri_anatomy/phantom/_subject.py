"""A scanned phantom subject: images, exact labels and true fat thickness on one grid."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np

from ..tissue_classes import TISSUE_LABELS
from ..volume import LabelVolume, Volume
from ._body import SKIN, SUBCUTANEOUS_FAT, PhantomBody
from ._params import REGIONS, PhantomParams, ScanParams
from ._scan import add_table, synthesize

__all__ = ["PhantomSubject", "TISSUE_CLASS_NAMES", "make_subject", "scan_affine"]

#: the coarse classes that segmentation produces
TISSUE_CLASS_NAMES = TISSUE_LABELS

_AXES = {"R": (0, 1.0), "L": (0, -1.0), "A": (1, 1.0), "P": (1, -1.0), "S": (2, 1.0),
         "I": (2, -1.0)}


def scan_affine(body: PhantomBody, scan: ScanParams) -> np.ndarray:
    """Voxel-to-RAS affine of the scan: the region's field of view, centred, on ``scan.axcodes``.

    With ``scan.spacing_mm`` given the grid is ``shape x spacing`` centred on the region;
    otherwise the spacing is chosen so the region (with an 8 % margin) fills the grid, with
    square voxels in the (i, j) plane.
    """
    anatomy = body.anatomy
    z0, z1 = (f * body.params.height_mm for f in REGIONS[scan.region])
    lo, hi = anatomy.bounds
    lo, hi = lo.copy(), hi.copy()
    lo[2], hi[2] = max(z0, lo[2]), min(z1, hi[2])
    step = 10.0 * anatomy.s
    axes = [np.arange(lo[i], hi[i] + step, step) for i in range(3)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    g = anatomy.lean_value(pts)
    near = pts[g < anatomy.max_outer_mm]
    g = g[g < anatomy.max_outer_mm]
    inside = near[g < anatomy.fat_thickness(near) + body.params.skin_mm + 1.0]
    if not len(inside):
        raise ValueError(f"region {scan.region!r} holds no body")
    inside[:, 2] = np.clip(inside[:, 2], z0, z1)
    # the region's box in the world (scanner axes), from the body's points and the z slab
    world = body.to_world(np.vstack([inside, inside * [1, 1, 0] + [0, 0, z0],
                                     inside * [1, 1, 0] + [0, 0, z1]]))
    w_lo, w_hi = world.min(0), world.max(0)
    center = 0.5 * (w_lo + w_hi)
    extent = (w_hi - w_lo) * 1.08 + 2 * step
    direction = np.zeros((3, 3))
    for n, code in enumerate(scan.axcodes):
        axis, sign = _AXES[code]
        direction[axis, n] = sign
    shape = np.asarray(scan.shape, dtype=float)
    if scan.spacing_mm is not None:
        spacing = np.asarray(scan.spacing_mm, dtype=float)
    else:
        per_axis = np.abs(direction.T) @ extent / shape
        in_plane = per_axis[:2].max()
        spacing = np.array([in_plane, in_plane, per_axis[2]])
    affine = np.eye(4)
    affine[:3, :3] = direction * spacing
    affine[:3, 3] = center - affine[:3, :3] @ ((shape - 1) / 2.0)
    return affine


@dataclass(frozen=True, eq=False, repr=False)
class PhantomSubject:
    """One synthetic scan of a phantom subject, with its ground truth.

    Attributes
    ----------
    params, scan : PhantomParams, ScanParams
    images : mapping of str to Volume
        ``{"t1": ...}``, ``{"fat": ..., "water": ...}`` (Dixon) or ``{"ct": ...}``.
    labels : LabelVolume
        Exact labels at the voxel centres: skin, subcutaneous fat, visceral fat, soft tissue
        and every structure of the anatomy.
    thickness : Volume
        True subcutaneous fat thickness (mm) under each skin and fat voxel; 0 elsewhere.
    body : PhantomBody
        The continuous subject (meshes, true values anywhere).
    """

    params: PhantomParams
    scan: ScanParams
    images: Mapping[str, Volume]
    labels: LabelVolume
    thickness: Volume
    body: PhantomBody = field(repr=False)

    def __post_init__(self):
        object.__setattr__(self, "images", MappingProxyType(dict(self.images)))

    @property
    def image(self) -> Volume:
        """The scan's image (for Dixon, the fat image)."""
        return next(iter(self.images.values()))

    @property
    def affine(self) -> np.ndarray:
        return self.labels.affine

    def tissue_labels(self) -> LabelVolume:
        """The labels collapsed to background, skin, subcutaneous fat, inner body, muscle."""
        lut = np.full(max(self.labels.names) + 1, 3, np.uint8)
        lut[0], lut[SKIN], lut[SUBCUTANEOUS_FAT] = 0, 1, 2
        for st in self.body.anatomy.structures:
            if st.tissue_class == "muscle":
                lut[st.label] = 4
        return LabelVolume(lut[self.labels.data], self.labels.affine, TISSUE_CLASS_NAMES)

    def skin_truth(self) -> tuple[np.ndarray, np.ndarray]:
        """Skin voxels ``(N, 3)`` (ijk) and the true fat thickness under each (mm)."""
        ijk = np.argwhere(self.labels.data == SKIN)
        return ijk, self.thickness.data[tuple(ijk.T)].astype(np.float64)

    def true_thickness(self, points_ras_mm) -> np.ndarray:
        """True fat thickness (mm) at the fascia point nearest to each world point."""
        return self.body.true_thickness(points_ras_mm)

    def __repr__(self) -> str:
        kinds = "+".join(self.images)
        return (f"PhantomSubject({kinds}, shape={self.labels.shape}, spacing="
                f"{'x'.join(f'{s:.3g}' for s in self.labels.spacing)} mm, "
                f"{len(self.labels.present())} labels present)")


def make_subject(params: PhantomParams | None = None, scan: ScanParams | None = None, *,
                 body: PhantomBody | None = None) -> PhantomSubject:
    """Generate a phantom subject and scan it.

    Parameters
    ----------
    params : PhantomParams, optional
        The subject (default: the lean reference).
    scan : ScanParams, optional
        The scan (default: T1-weighted, 128x128x160 over the trunk).
    body : PhantomBody, optional
        Reuse an existing body (and its cached fascia). By default the body of ``params`` is
        :meth:`PhantomBody.shared` (built once per process for the same parameters).

    Examples
    --------
    >>> from mri_anatomy.phantom import PhantomParams, ScanParams, make_subject
    >>> subject = make_subject(PhantomParams.preset("android"),
    ...                        ScanParams(contrast="t1", shape=(96, 80, 64), region="abdomen"))
    >>> subject.labels.shape
    (96, 80, 64)
    """
    if body is None:
        body = PhantomBody.shared(params)
    elif params is not None and params != body.params:
        raise ValueError("params and body.params differ; pass one of them")
    scan = scan or ScanParams()
    affine = scan_affine(body, scan)
    template = Volume(np.zeros(scan.shape, np.uint8), affine)
    points = template.voxel_centers_ras()
    painted = body.paint(points.reshape(-1, 3))
    label = painted["label"].reshape(scan.shape)
    tissue = painted["tissue"].reshape(scan.shape)
    if scan.contrast == "ct":
        tissue = add_table(tissue, label, points)
    rng = np.random.default_rng(scan.seed)
    arrays = synthesize(tissue, points, template.spacing, contrast=scan.contrast,
                        noise=scan.noise, bias=scan.bias, rng=rng)
    # stored as scanners store them: 16-bit integers (MR signal with fat near 1000; CT in HU)
    images = {name: Volume(np.clip(np.rint(arr), -32768, 32767).astype(np.int16), affine)
              for name, arr in arrays.items()}
    names = {i: n for i, n in body.label_names.items()}
    labels = LabelVolume(label, affine, names)
    thickness = Volume(painted["thickness_mm"].reshape(scan.shape), affine)
    return PhantomSubject(body.params, scan, images, labels, thickness, body)
