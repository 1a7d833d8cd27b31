"""The data types of a reference anatomy: a plane, a structure, the anatomy (a skin with (u,v)
coordinates, the structures under it, its sagittal plane, where it came from).

Built by :mod:`mri_anatomy.reference` (the phantom, a mesh folder, a label volume); written and
read by :mod:`mri_anatomy.io`.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from .surface import Surface

__all__ = ["SIDES", "TISSUE_CLASSES", "Plane", "ReferenceAnatomy", "Structure"]

SIDES = ("left", "right", "midline")
#: the tissue classes a structure may have
TISSUE_CLASSES = ("skin", "fat", "muscle", "bone", "organ", "vessel", "cartilage", "lung",
                  "intestine", "other")


@dataclass(frozen=True)
class Plane:
    """A plane in RAS mm: a point on it and its unit normal."""

    point: NDArray[np.float64]
    normal: NDArray[np.float64]

    def __post_init__(self):
        point = np.asarray(self.point, dtype=float).reshape(3)
        normal = np.asarray(self.normal, dtype=float).reshape(3)
        norm = np.linalg.norm(normal)
        if not (np.isfinite(point).all() and np.isfinite(normal).all() and norm > 0):
            raise ValueError(f"a plane needs a finite point and a non-zero normal, got "
                             f"{point}, {normal}")
        object.__setattr__(self, "point", point)
        object.__setattr__(self, "normal", normal / norm)

    def signed_distance(self, points: NDArray) -> NDArray:
        return (np.asarray(points, float) - self.point) @ self.normal

    def reflect(self, points: NDArray) -> NDArray:
        """Mirror images of points across the plane."""
        points = np.asarray(points, float)
        return points - 2.0 * self.signed_distance(points)[..., None] * self.normal

    def reflection_matrix(self) -> NDArray:
        """The 4x4 affine of the reflection."""
        n = self.normal
        m = np.eye(4)
        m[:3, :3] -= 2.0 * np.outer(n, n)
        m[:3, 3] = 2.0 * (self.point @ n) * n
        return m

    def to_dict(self) -> dict:
        return {"point_ras_mm": self.point.tolist(), "normal": self.normal.tolist()}

    @classmethod
    def from_dict(cls, d: Mapping) -> "Plane":
        return cls(d["point_ras_mm"], d["normal"])


@dataclass(frozen=True, repr=False)
class Structure:
    """One structure of a reference anatomy.

    ``side`` is ``"left"``, ``"right"`` or ``"midline"``; ``mirror`` names the partner across
    the sagittal plane (``None`` for midline structures); ``axial`` marks the trunk's midline
    bones, which stay symmetric when transferred.
    """

    name: str
    tissue_class: str
    mesh: Surface
    side: str = "midline"
    mirror: str | None = None
    axial: bool = False
    label: int | None = None

    def __post_init__(self):
        if self.side not in SIDES:
            raise ValueError(f"{self.name}: side must be one of {SIDES}, got {self.side!r}")

    def __repr__(self) -> str:
        extra = f", mirror={self.mirror}" if self.mirror else ""
        extra += ", axial" if self.axial else ""
        return (f"Structure({self.name!r}, {self.tissue_class}, {self.side}{extra}, "
                f"{self.mesh.n_points} points)")


@dataclass(frozen=True, repr=False)
class ReferenceAnatomy:
    """A skin with UVs, the structures under it, its sagittal plane and where it came from.

    Parameters
    ----------
    name : str
    skin : Surface
        The outer skin, RAS mm, with a ``uv`` point array.
    structures : sequence of Structure
    sagittal_plane : Plane
    surfaces : mapping of str to Surface, optional
        Other skin-related surfaces (``skin_inner``, ``fascia``) when the source has them.
    provenance : dict
        Where it came from (source, files, parameters, checksums).
    licence : str
    """

    name: str
    skin: Surface
    structures: tuple[Structure, ...]
    sagittal_plane: Plane
    surfaces: Mapping[str, Surface] = field(default_factory=dict)
    provenance: Mapping = field(default_factory=dict)
    licence: str = ""

    def __post_init__(self):
        if "uv" not in self.skin.point_data:
            raise ValueError(f"reference {self.name!r}: the skin needs a 'uv' point array "
                             f"(use mri_anatomy.uv_atlas.segment_atlas)")
        uv = np.asarray(self.skin.point_data["uv"])
        if uv.ndim != 2 or uv.shape[1] != 2 or not np.isfinite(uv).all():
            raise ValueError(f"reference {self.name!r}: skin 'uv' must be finite, shape (N, 2)")
        structures = tuple(self.structures)
        names = [s.name for s in structures]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"reference {self.name!r}: duplicate structure names {dup}")
        missing = sorted({s.mirror for s in structures if s.mirror and s.mirror not in names})
        if missing:
            raise ValueError(f"reference {self.name!r}: mirror partners not found: {missing}")
        object.__setattr__(self, "structures", structures)
        object.__setattr__(self, "surfaces", dict(self.surfaces))
        object.__setattr__(self, "provenance", dict(self.provenance))

    @property
    def names(self) -> list[str]:
        return [s.name for s in self.structures]

    @cached_property
    def digest(self) -> str:
        """SHA-256 of what the anatomy is: its skin (points, faces, point arrays), its other
        surfaces, every structure (name, class, side, mirror, axial, label, mesh) and its
        sagittal plane; not its name, provenance or licence."""
        h = hashlib.sha256()

        def mesh(surface: Surface):
            h.update(np.ascontiguousarray(surface.points_ras_mm, np.float64).tobytes())
            h.update(np.ascontiguousarray(surface.faces, np.int64).tobytes())
            for key in sorted(surface.point_data):
                h.update(key.encode())
                h.update(np.ascontiguousarray(surface.point_data[key]).tobytes())

        mesh(self.skin)
        for key in sorted(self.surfaces):
            h.update(f"surface {key}".encode())
            mesh(self.surfaces[key])
        for s in self.structures:
            h.update(repr((s.name, s.tissue_class, s.side, s.mirror, bool(s.axial),
                           s.label)).encode())
            mesh(s.mesh)
        h.update(np.r_[self.sagittal_plane.point, self.sagittal_plane.normal].tobytes())
        return h.hexdigest()

    def structure(self, name: str) -> Structure:
        for s in self.structures:
            if s.name == name:
                return s
        raise KeyError(f"no structure {name!r} in reference {self.name!r}")

    def of_class(self, tissue_class: str) -> list[Structure]:
        return [s for s in self.structures if s.tissue_class == tissue_class]

    def __repr__(self) -> str:
        counts = {}
        for s in self.structures:
            counts[s.tissue_class] = counts.get(s.tissue_class, 0) + 1
        summary = ", ".join(f"{n} {c}" for c, n in sorted(counts.items())) or "no structures"
        return (f"ReferenceAnatomy({self.name!r}: skin {self.skin.n_points} points, "
                f"{summary})")

    def _repr_html_(self) -> str:  # pragma: no cover - notebook display
        rows = "".join(f"<tr><td>{s.name}</td><td>{s.tissue_class}</td><td>{s.side}</td>"
                       f"<td>{s.mirror or ''}</td><td>{'yes' if s.axial else ''}</td>"
                       f"<td>{s.mesh.n_points}</td></tr>" for s in self.structures)
        return (f"<b>{self.name}</b>: skin {self.skin.n_points} points; licence "
                f"{self.licence or 'unknown'}<table><tr><th>name</th><th>class</th>"
                f"<th>side</th><th>mirror</th><th>axial</th><th>points</th></tr>{rows}</table>")
