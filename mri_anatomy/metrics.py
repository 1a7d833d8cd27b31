"""Overlap and surface-distance metrics between two masks on the same grid, in millimetres.

Definitions (``A`` the reconstruction, ``B`` the reference segmentation, both boolean masks on
one voxel grid with the given spacing):

- **Dice** ``2 |A ∩ B| / (|A| + |B|)``; 1 when both are empty (nothing to find, nothing found).
- **Surface voxels** of a mask: its voxels with at least one of their six face neighbours
  outside it (the grid's edge counts as outside).
- **Directed distances** ``d(A→B)``: for every surface voxel of ``A``, the Euclidean distance in
  mm from its centre to the nearest surface-voxel centre of ``B``, through the voxel spacing (an
  exact Euclidean distance transform with ``sampling=spacing``). Distances are between voxel
  centres, so two identical masks are 0 apart and a mask one voxel larger than another is one
  voxel's spacing away from it.
- **Mean symmetric surface distance (ASSD)**: the mean of ``d(A→B)`` and ``d(B→A)`` pooled,
  ``(Σ d(A→B) + Σ d(B→A)) / (n_A + n_B)``.
- **Hausdorff 95**: the larger of the two directed 95th percentiles (as MONAI computes it),
  which ignores the worst 5 % of either surface; **Hausdorff**: the larger of the two maxima.
- **Volume difference**: ``(|A| − |B|) · voxel volume``, in mL, and relative to ``|B|``.
- **Centroid distance**: the distance in mm between the centres of mass of ``A`` and ``B``
  (where a structure was placed, whatever its shape: ``nan`` when either is empty).

Distances use the voxel spacing per axis, which is exact for any grid whose axes are
orthogonal (rotated or not); an affine with shear is not such a grid and is refused.
When either mask is empty, the distances are undefined and returned as ``nan``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .volume import mask_box

__all__ = ["compare_masks", "dice", "surface_distances", "surface_voxels", "voxel_spacing"]


def voxel_spacing(affine: NDArray) -> tuple[float, float, float]:
    """The voxel size along each axis of a grid with orthogonal axes; ``ValueError`` when the
    affine shears (no per-axis spacing measures distance on it)."""
    m = np.asarray(affine, float)[:3, :3]
    spacing = np.linalg.norm(m, axis=0)
    gram = (m.T @ m) / np.outer(spacing, spacing)
    if np.abs(gram - np.eye(3)).max() > 1e-4:
        raise ValueError("the grid's axes are not orthogonal (a sheared affine); resample it "
                         "before measuring distances")
    return tuple(float(s) for s in spacing)


def dice(a: NDArray[np.bool_], b: NDArray[np.bool_]) -> float:
    """Dice coefficient of two masks (1.0 when both are empty)."""
    a, b = _pair(a, b)
    total = int(a.sum()) + int(b.sum())
    return 1.0 if total == 0 else 2.0 * int((a & b).sum()) / total


def surface_voxels(mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """Voxels of ``mask`` with a face neighbour outside it (or on the grid's edge)."""
    from scipy import ndimage

    mask = np.asarray(mask, dtype=bool)
    inner = ndimage.binary_erosion(mask, structure=ndimage.generate_binary_structure(3, 1),
                                   border_value=0)
    return mask & ~inner


def surface_distances(a: NDArray[np.bool_], b: NDArray[np.bool_], spacing
                      ) -> tuple[NDArray, NDArray]:
    """Directed surface distances in mm: (``d(A→B)`` per surface voxel of ``a``,
    ``d(B→A)`` per surface voxel of ``b``), each in ``np.flatnonzero`` order."""
    from scipy import ndimage

    a, b = _pair(a, b)
    sa, sb = surface_voxels(a), surface_voxels(b)
    if not sa.any() or not sb.any():
        return np.full(int(sa.sum()), np.nan), np.full(int(sb.sum()), np.nan)
    # crop to the two surfaces' common box: the transforms cost its size, not the grid's
    both = sa | sb
    box = tuple(slice(int(ix.min()), int(ix.max()) + 1) for ix in np.nonzero(both))
    sa, sb = sa[box], sb[box]
    spacing = tuple(float(s) for s in spacing)
    to_b = ndimage.distance_transform_edt(~sb, sampling=spacing)
    to_a = ndimage.distance_transform_edt(~sa, sampling=spacing)
    return to_b[sa], to_a[sb]


def compare_masks(a: NDArray[np.bool_], b: NDArray[np.bool_], spacing) -> dict:
    """Dice, ASSD, Hausdorff 95 and maximum (mm), centroid distance (mm), volume difference
    (mL and relative) and the voxel counts of a reconstruction ``a`` against a reference ``b``
    (definitions in the module's docstring)."""
    a, b = _pair(a, b)
    spacing = tuple(float(s) for s in spacing)
    voxel_ml = float(np.prod(spacing)) / 1000.0
    # on the two masks' box and a voxel around it (their surfaces and distances are the
    # whole grid's: its edge is a surface there as the box's edge is where it is the grid's)
    box = mask_box(a | b, 1)
    if box is not None:
        a, b = a[box], b[box]
    start = np.array([0, 0, 0] if box is None else [s.start for s in box])
    dab, dba = surface_distances(a, b, spacing)
    if dab.size and dba.size and np.isfinite(dab).all():
        assd = float((dab.sum() + dba.sum()) / (dab.size + dba.size))
        hd95 = float(max(np.percentile(dab, 95), np.percentile(dba, 95)))
        hd = float(max(dab.max(), dba.max()))
    else:
        assd = hd95 = hd = float("nan")
    na, nb = int(a.sum()), int(b.sum())
    centroid = float(np.linalg.norm(((np.argwhere(a) + start).mean(0)
                                     - (np.argwhere(b) + start).mean(0)) * spacing)) \
        if na and nb else float("nan")
    return {"dice": dice(a, b), "assd_mm": assd, "hd95_mm": hd95, "hausdorff_mm": hd,
            "centroid_distance_mm": centroid,
            "volume_ml": na * voxel_ml, "reference_volume_ml": nb * voxel_ml,
            "volume_difference_ml": (na - nb) * voxel_ml,
            "volume_difference_rel": (na - nb) / nb if nb else float("nan"),
            "voxels": na, "reference_voxels": nb}


def _pair(a, b) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    a = np.asarray(a, dtype=bool)
    b = np.asarray(b, dtype=bool)
    if a.shape != b.shape or a.ndim != 3:
        raise ValueError(f"two 3-D masks on one grid are compared; got shapes {a.shape} and "
                         f"{b.shape}")
    return a, b
