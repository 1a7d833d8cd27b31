"""A reference anatomy from a label volume and its id-to-name map (a TotalSegmentator output)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from ..anatomy import ReferenceAnatomy, Structure
from ..mesh_ops import mask_surface
from ..provenance import provenance
from ..segment import SegmentParams, segment
from ..tissue_classes import tissue_class_of
from ._names import (
    is_axial,
    limb_charts,
    mirror_name,
    sagittal_plane_from_pairs,
    side_of,
    with_atlas,
)

__all__ = ["reference_from_labels"]


def reference_from_labels(labels, *, image=None, body_mask=None, contrast: str = "ct",
                          name: str | None = None, licence: str = "",
                          min_voxels: int = 20, smooth_voxels: float = 0.7
                          ) -> ReferenceAnatomy:
    """A reference anatomy from a label volume and its id-to-name map.

    Each label becomes one mesh (marching cubes on the label's mask, slightly smoothed, in RAS
    mm); tissue classes, sides, mirror partners and axial flags come from the names. The skin
    is the body's outline: from ``body_mask`` when given, else segmented from ``image`` (of
    ``contrast``), else the union of all labels closed and filled (a rough outline). Where the
    body is cut by the field of view the skin stays open.
    """
    if body_mask is None and image is not None:
        tissue = segment(image, params=SegmentParams(contrast=contrast, bias_correction=False))
        body_mask = tissue.data > 0
    if body_mask is None:
        body_mask = ndimage.binary_closing(labels.data > 0, iterations=3)
        body_mask = np.stack([ndimage.binary_fill_holes(s) for s in np.moveaxis(body_mask, 2, 0)],
                             axis=2)
    body_mask = np.asarray(getattr(body_mask, "data", body_mask), dtype=bool)
    skin = mask_surface(body_mask, labels.affine, smooth_voxels=smooth_voxels)
    counts = np.bincount(labels.data.ravel().astype(np.int64))
    names = {int(i): n for i, n in labels.names.items() if i and i < len(counts)
             and counts[i] >= min_voxels}
    structures = []
    for i, n in sorted(names.items()):
        mask = labels.data == i
        sl = ndimage.find_objects(mask.astype(np.uint8))[0]
        pad = tuple(slice(max(s.start - 2, 0), min(s.stop + 2, dim))
                    for s, dim in zip(sl, mask.shape))
        sub = mask[pad]
        offset = np.eye(4)
        offset[:3, 3] = [s.start for s in pad]
        try:
            mesh = mask_surface(np.pad(sub, 1), labels.affine @ offset @ _shift(-1),
                                smooth_voxels=smooth_voxels, largest=False)
        except ValueError:
            continue
        cls = tissue_class_of(n)
        side = side_of(n)
        structures.append(Structure(n, cls, mesh, side=side,
                                    mirror=mirror_name(n, names.values()) if side != "midline"
                                    else None, axial=is_axial(n, cls, side), label=i))
    present = {s.name for s in structures}
    structures = [s if s.mirror is None or s.mirror in present else
                  Structure(s.name, s.tissue_class, s.mesh, side=s.side, mirror=None,
                            axial=s.axial, label=s.label) for s in structures]
    plane = sagittal_plane_from_pairs(structures)
    skin = with_atlas(skin, limb_charts(skin, structures, plane), plane)
    return ReferenceAnatomy(
        name or "labels", skin, tuple(structures), plane,
        provenance=provenance(parameters={"contrast": contrast, "min_voxels": min_voxels,
                                          "smooth_voxels": smooth_voxels,
                                          "labels": len(structures)},
                              step="reference_from_labels"),
        licence=licence)


def _shift(k: float) -> NDArray:
    m = np.eye(4)
    m[:3, 3] = k
    return m
