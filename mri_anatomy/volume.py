"""The image types: :class:`Volume` and :class:`LabelVolume`.

A volume is a 3-D array (optionally with a trailing axis of vector components) and the 4x4 affine
that maps voxel indices ``(i, j, k)`` to RAS millimetres. The affine is the only geometry: spacing is
derived from it, crops update it, and nothing in the package reorients or resamples a volume unless
asked to (:func:`reorient`).
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .affines import apply_affine, axcodes, check_affine, voxel_sizes

__all__ = ["LabelVolume", "Volume", "reorient"]


def _readonly_view(data: NDArray) -> NDArray:
    view = data.view()
    view.setflags(write=False)
    return view


def _check_data(data: ArrayLike) -> NDArray:
    arr = np.asanyarray(data)
    if isinstance(arr, np.ma.MaskedArray):
        raise ValueError("data is a masked array; fill it (arr.filled(value)) first")
    if arr.dtype.kind not in "biuf":
        hint = "; take the magnitude (np.abs) first" if arr.dtype.kind == "c" else ""
        raise ValueError(f"data must be boolean, integer or real, got dtype {arr.dtype}{hint}")
    if arr.ndim == 2:
        raise ValueError(f"data is 2-D {arr.shape}; a volume needs three spatial axes")
    if arr.ndim not in (3, 4):
        raise ValueError(
            f"data must be 3-D, or 4-D with vector components last; got {arr.ndim}-D {arr.shape}"
        )
    if 0 in arr.shape:
        raise ValueError(f"data is empty (shape {arr.shape})")
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        bad = np.count_nonzero(~np.isfinite(arr))
        raise ValueError(f"data holds {bad} NaN or infinite voxel values")
    return arr


@dataclass(frozen=True, eq=False, repr=False)
class Volume:
    """A 3-D image on a grid placed in RAS millimetres by a 4x4 affine.

    Parameters
    ----------
    data : array_like, shape (I, J, K) or (I, J, K, C)
        Voxel values; a fourth axis holds vector components (a displacement field has C = 3).
        Stored as a read-only view; the caller's array is not copied.
    affine : array_like, shape (4, 4)
        Voxel index ``(i, j, k)`` to RAS mm (``vox2ras``). Checked: finite, last row
        ``[0, 0, 0, 1]``, not singular.

    Raises
    ------
    ValueError
        If the data are not 3-D (or 4-D vector), empty, complex, or hold NaN/inf, or the affine is
        not valid.
    """

    data: NDArray
    affine: NDArray[np.float64]

    def __post_init__(self):
        object.__setattr__(self, "data", _readonly_view(_check_data(self.data)))
        object.__setattr__(self, "affine", _readonly_view(check_affine(self.affine)))

    # --- geometry -----------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int, int]:
        """Spatial shape ``(I, J, K)``."""
        return tuple(int(n) for n in self.data.shape[:3])

    @property
    def n_components(self) -> int:
        """1 for a scalar volume, C for a vector volume."""
        return 1 if self.data.ndim == 3 else int(self.data.shape[3])

    @property
    def vox2ras(self) -> NDArray[np.float64]:
        """The affine, by its other name."""
        return self.affine

    @property
    def ras2vox(self) -> NDArray[np.float64]:
        """Inverse of the affine: RAS mm to (fractional) voxel index."""
        return np.linalg.inv(self.affine)

    @property
    def spacing(self) -> tuple[float, float, float]:
        """Voxel edge lengths in mm along i, j, k (column norms of the affine)."""
        return tuple(float(s) for s in voxel_sizes(self.affine))

    @property
    def axcodes(self) -> tuple[str, str, str]:
        """Nearest anatomical direction of each voxel axis, e.g. ``('R', 'A', 'S')``."""
        return axcodes(self.affine)

    def ijk_to_ras(self, ijk: ArrayLike) -> NDArray[np.float64]:
        """RAS mm of (fractional) voxel indices, shape ``(..., 3)``."""
        return apply_affine(self.affine, ijk)

    def ras_to_ijk(self, points_ras_mm: ArrayLike) -> NDArray[np.float64]:
        """Fractional voxel indices of RAS mm points, shape ``(..., 3)``."""
        return apply_affine(self.ras2vox, points_ras_mm)

    def voxel_centers_ras(self) -> NDArray[np.float64]:
        """RAS mm of every voxel centre, shape ``(I, J, K, 3)`` (memory: 24 bytes a voxel)."""
        ijk = np.indices(self.shape, dtype=np.float64)
        return np.moveaxis(np.tensordot(self.affine[:3, :3], ijk, axes=1), 0, -1) + self.affine[:3, 3]

    def corners_ras(self) -> NDArray[np.float64]:
        """RAS mm of the 8 outer corners of the grid (half a voxel beyond the corner centres)."""
        corners = itertools.product(*[(-0.5, n - 0.5) for n in self.shape])
        return self.ijk_to_ras(np.array(list(corners), dtype=float))

    def same_grid(self, other: "Volume", *, atol_mm: float = 1e-3) -> bool:
        """True when ``other`` has the same spatial shape and an affine within ``atol_mm``."""
        if self.shape != other.shape:
            return False
        extent = np.abs(np.asarray(self.shape, dtype=float))
        diff = np.abs(self.affine - other.affine)[:3]
        # a column difference is multiplied by up to the grid's extent along that axis
        return bool(np.all(diff[:, :3] * extent <= atol_mm) and np.all(diff[:, 3] <= atol_mm))

    # --- new volumes ----------------------------------------------------------------------------
    def with_data(self, data: ArrayLike) -> "Volume":
        """A volume on this grid holding ``data`` (whose spatial shape must match)."""
        arr = np.asanyarray(data)
        if tuple(arr.shape[:3]) != self.shape:
            raise ValueError(f"data shape {arr.shape} does not match the grid {self.shape}")
        return Volume(arr, self.affine)

    def __getitem__(self, index) -> "Volume":
        """Crop or subsample with slices; the affine is updated so world positions are kept.

        ``vol[10:50, :, ::2]`` keeps voxel ``(10, 0, 0)`` at the same RAS position as before.
        Integer indices are refused (they would drop an axis); use ``vol[:, :, k:k+1]``.
        """
        slices = _normalise_slices(index, self.shape)
        starts = np.array([s.start for s in slices], dtype=float)
        steps = np.array([s.step for s in slices], dtype=float)
        new_affine = self.affine @ np.vstack([np.column_stack([np.diag(steps), starts]),
                                              [0, 0, 0, 1]])
        data = self.data[tuple(slices)]
        return type(self)._rebuild(self, data, new_affine)

    def _rebuild(self, data, affine):
        return Volume(data, affine)

    def __repr__(self) -> str:
        sp = "x".join(f"{s:.3g}" for s in self.spacing)
        comp = "" if self.n_components == 1 else f", {self.n_components} components"
        return (f"{type(self).__name__}(shape={self.shape}{comp}, dtype={self.data.dtype}, "
                f"spacing={sp} mm, axcodes={''.join(self.axcodes)})")


def mask_box(mask: NDArray[np.bool_], pad: int = 0) -> tuple[slice, ...] | None:
    """The smallest box that holds every true voxel of ``mask``, grown by ``pad`` voxels on
    each side and clipped to the array: one slice per axis, or ``None`` where none is true.
    (Work confined to a structure's box instead of the whole grid.)"""
    mask = np.asarray(mask, bool)
    box = []
    for axis in range(mask.ndim):
        hit = np.flatnonzero(mask.any(axis=tuple(a for a in range(mask.ndim) if a != axis)))
        if not len(hit):
            return None
        box.append(slice(max(int(hit[0]) - pad, 0), min(int(hit[-1]) + 1 + pad,
                                                        mask.shape[axis])))
    return tuple(box)


def inner_face(box: tuple[slice, ...], shape) -> int | None:
    """The fewest voxels on a face of ``box`` (from :func:`mask_box`) that lies inside the grid
    of ``shape``, not on its border; None where every face lies on the border. A region of the
    grid that the box cuts holds, within the box, at least the layer of such a face (where
    that layer is all of one kind, as a margin of air is): work that counts a region's voxels
    on the box counts at least that many."""
    extent = [b.stop - b.start for b in box]
    faces = [int(np.prod(np.delete(extent, axis)))
             for axis, (b, n) in enumerate(zip(box, shape)) if b.start > 0 or b.stop < n]
    return min(faces) if faces else None


def _normalise_slices(index, shape) -> list[slice]:
    if not isinstance(index, tuple):
        index = (index,)
    if any(i is Ellipsis for i in index):
        pos = next(n for n, i in enumerate(index) if i is Ellipsis)
        index = index[:pos] + (slice(None),) * (3 - len(index) + 1) + index[pos + 1:]
    if len(index) > 3:
        raise IndexError(f"a volume takes at most 3 indices, got {len(index)}")
    index = tuple(index) + (slice(None),) * (3 - len(index))
    out = []
    for axis, (s, n) in enumerate(zip(index, shape)):
        if not isinstance(s, slice):
            raise IndexError(
                f"axis {axis}: only slices are allowed (an integer would drop the axis); "
                f"use {s}:{s}+1 to keep one slice"
            )
        start, stop, step = s.indices(n)
        if len(range(start, stop, step)) == 0:
            raise IndexError(f"axis {axis}: slice {s} selects no voxels of {n}")
        out.append(slice(start, stop if stop >= 0 else None, step))
    return out


@dataclass(frozen=True, eq=False, repr=False)
class LabelVolume(Volume):
    """An integer label image plus the name of each label id.

    Parameters
    ----------
    data : array_like of int, shape (I, J, K)
    affine : array_like, shape (4, 4)
    names : mapping of int to str
        Name of every id that occurs in ``data`` (id 0 is ``"background"`` when not given).
        Names must be unique.

    Notes
    -----
    Label volumes are only ever resampled with nearest-neighbour interpolation.
    """

    names: Mapping[int, str] = field(default_factory=dict)

    def __post_init__(self):
        super().__post_init__()
        if self.data.ndim != 3:
            raise ValueError(f"label data must be 3-D, got shape {self.data.shape}")
        if self.data.dtype.kind not in "biu":
            raise ValueError(f"label data must be integer, got dtype {self.data.dtype}")
        names = {}
        for key, value in dict(self.names).items():
            if isinstance(key, (int, np.integer)) and not isinstance(key, bool):
                key_int = int(key)
            elif isinstance(key, str) and key.strip().lstrip("-").isdigit():
                key_int = int(key)  # JSON keys are strings
            else:
                raise ValueError(f"label id {key!r} is not an integer")
            if not isinstance(value, str) or not value:
                raise ValueError(f"label {key_int}: name must be a non-empty string, got {value!r}")
            names[key_int] = value
        names.setdefault(0, "background")
        dup = {n for n in names.values() if list(names.values()).count(n) > 1}
        if dup:
            raise ValueError(f"label names must be unique; repeated: {sorted(dup)}")
        present = np.unique(self.data)
        missing = [int(i) for i in present if int(i) not in names]
        if missing:
            raise ValueError(f"label ids {missing[:20]} occur in the data but have no name")
        object.__setattr__(self, "names", MappingProxyType(dict(sorted(names.items()))))

    def _rebuild(self, data, affine):
        return LabelVolume(data, affine, self.names)

    def with_data(self, data: ArrayLike) -> "LabelVolume":
        arr = np.asanyarray(data)
        if tuple(arr.shape[:3]) != self.shape:
            raise ValueError(f"data shape {arr.shape} does not match the grid {self.shape}")
        return LabelVolume(arr, self.affine, self.names)

    @property
    def ids(self) -> dict[str, int]:
        """Name to id."""
        return {name: i for i, name in self.names.items()}

    def id_of(self, name: str) -> int:
        """The id of a label name; ``KeyError`` naming the known labels when absent."""
        try:
            return self.ids[name]
        except KeyError:
            raise KeyError(f"no label named {name!r}; known: {sorted(self.ids)}") from None

    def mask(self, *labels: int | str) -> NDArray[np.bool_]:
        """Boolean mask of the voxels holding any of ``labels`` (ids or names)."""
        ids = [self.id_of(lab) if isinstance(lab, str) else int(lab) for lab in labels]
        return np.isin(self.data, ids)

    def present(self) -> dict[int, str]:
        """The labels that occur in the data (id 0 excluded)."""
        return {int(i): self.names[int(i)] for i in np.unique(self.data) if i != 0}


def reorient(volume: Volume, target: str = "RAS") -> Volume:
    """Permute and flip the voxel axes so they point along ``target`` (e.g. ``"RAS"``, ``"LPS"``).

    World positions are unchanged: every voxel keeps its RAS position and value, only its index
    changes. Oblique grids are brought to the nearest orthogonal axis order (they stay oblique).
    This is the only function in the package that reorients; loaders never do.
    """
    import nibabel.orientations as nio

    target = tuple(target.upper())
    if len(target) != 3 or sorted(nio.axcodes2ornt(target)[:, 0]) != [0, 1, 2]:
        raise ValueError(f"target must be three distinct axis codes like 'RAS', got {target}")
    current = nio.io_orientation(volume.affine)
    wanted = nio.axcodes2ornt(target)
    transform = nio.ornt_transform(current, wanted)
    data = nio.apply_orientation(volume.data, transform) if volume.data.ndim == 3 else np.stack(
        [nio.apply_orientation(volume.data[..., c], transform)
         for c in range(volume.n_components)], axis=-1)
    affine = volume.affine @ nio.inv_ornt_aff(transform, volume.shape)
    return volume._rebuild(np.ascontiguousarray(data), affine)
