"""The mesh type: :class:`Surface`, a triangle mesh in RAS millimetres with named point arrays.

``Surface`` is small and frozen; :meth:`Surface.to_pyvista` and :meth:`Surface.from_pyvista` convert
to and from PyVista's ``PolyData`` (for plotting and file formats), :meth:`Surface.to_trimesh` to
trimesh (for the stages that need its algorithms).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["Surface"]


def _ro(a: NDArray) -> NDArray:
    v = a.view()
    v.setflags(write=False)
    return v


@dataclass(frozen=True, eq=False, repr=False)
class Surface:
    """A triangle mesh in RAS mm.

    Parameters
    ----------
    points_ras_mm : array_like, shape (N, 3)
        Vertex positions, RAS millimetres, finite.
    faces : array_like of int, shape (M, 3)
        Vertex indices of each triangle.
    point_data : mapping of str to array_like, optional
        Per-vertex arrays of shape ``(N, ...)``, e.g. ``uv`` ``(N, 2)`` or ``thickness_mm`` ``(N,)``.
    """

    points_ras_mm: NDArray[np.float64]
    faces: NDArray[np.int64]
    point_data: Mapping[str, NDArray] = field(default_factory=dict)

    def __post_init__(self):
        pts = np.asarray(self.points_ras_mm, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points_ras_mm must have shape (N, 3), got {pts.shape}")
        if not np.isfinite(pts).all():
            raise ValueError(f"{np.count_nonzero(~np.isfinite(pts).all(1))} vertices are NaN/inf")
        faces = np.asarray(self.faces)
        if faces.size == 0:
            faces = faces.reshape(0, 3)
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise ValueError(f"faces must have shape (M, 3) (triangles), got {faces.shape}")
        if faces.dtype.kind not in "iu":
            raise ValueError(f"faces must be integer, got dtype {faces.dtype}")
        faces = faces.astype(np.int64, copy=False)
        if faces.size and (faces.min() < 0 or faces.max() >= len(pts)):
            raise ValueError(f"faces index vertices outside 0..{len(pts) - 1}")
        arrays = {}
        for name, values in dict(self.point_data).items():
            arr = np.asarray(values)
            if arr.shape[:1] != (len(pts),):
                raise ValueError(f"point array {name!r} has shape {arr.shape}; "
                                 f"its first axis must be the {len(pts)} vertices")
            arrays[str(name)] = _ro(arr)
        object.__setattr__(self, "points_ras_mm", _ro(pts))
        object.__setattr__(self, "faces", _ro(faces))
        object.__setattr__(self, "point_data", MappingProxyType(arrays))

    @property
    def n_points(self) -> int:
        return len(self.points_ras_mm)

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    @property
    def bounds_ras_mm(self) -> NDArray[np.float64]:
        """``[[xmin, ymin, zmin], [xmax, ymax, zmax]]`` in RAS mm."""
        if self.n_points == 0:
            raise ValueError("an empty surface has no bounds")
        return np.stack([self.points_ras_mm.min(0), self.points_ras_mm.max(0)])

    def with_points(self, points_ras_mm: ArrayLike) -> "Surface":
        """Same connectivity and point arrays, new vertex positions."""
        return Surface(points_ras_mm, self.faces, self.point_data)

    def with_point_data(self, **arrays: ArrayLike) -> "Surface":
        """A copy with point arrays added or replaced."""
        return Surface(self.points_ras_mm, self.faces, {**self.point_data, **arrays})

    def face_normals(self) -> NDArray[np.float64]:
        """Unit normal of each face (right-hand rule on the vertex order), shape (M, 3)."""
        p = self.points_ras_mm[self.faces]
        n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        return np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)

    def vertex_normals(self) -> NDArray[np.float64]:
        """Area-weighted unit vertex normals, shape (N, 3)."""
        p = self.points_ras_mm[self.faces]
        n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])  # length = 2 x area
        acc = np.zeros_like(self.points_ras_mm)
        for c in range(3):
            np.add.at(acc, self.faces[:, c], n)
        norm = np.linalg.norm(acc, axis=1, keepdims=True)
        return np.divide(acc, norm, out=np.zeros_like(acc), where=norm > 0)

    def face_areas(self) -> NDArray[np.float64]:
        """Area of each face (mm^2), shape (M,)."""
        p = self.points_ras_mm[self.faces]
        return 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)

    def area_mm2(self) -> float:
        return float(self.face_areas().sum())

    def volume_mm3(self) -> float:
        """Enclosed volume (signed; positive for a closed mesh with outward normals)."""
        p = self.points_ras_mm[self.faces]
        return float(np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6.0)

    # --- conversions ------------------------------------------------------------------------
    def to_pyvista(self):
        """A new ``pyvista.PolyData`` (points in RAS mm, point arrays copied)."""
        import pyvista as pv

        faces = np.column_stack([np.full(self.n_faces, 3), self.faces]).ravel()
        mesh = pv.PolyData(np.array(self.points_ras_mm), faces=faces)
        for name, arr in self.point_data.items():
            mesh.point_data[name] = np.array(arr)
        if "uv" in self.point_data:
            mesh.active_texture_coordinates = np.array(self.point_data["uv"], dtype=np.float32)
        return mesh

    @classmethod
    def from_pyvista(cls, mesh) -> "Surface":
        """From a ``pyvista.PolyData`` or any VTK data set; polygons are triangulated.

        Texture coordinates become the ``uv`` point array.
        """
        import pyvista as pv

        mesh = pv.wrap(mesh)
        if not isinstance(mesh, pv.PolyData):
            mesh = mesh.extract_surface(algorithm="dataset_surface")
        if mesh.n_cells and not mesh.is_all_triangles:
            mesh = mesh.triangulate()
        faces = mesh.regular_faces if mesh.faces.size else np.empty((0, 3), np.int64)
        arrays = {name: np.array(mesh.point_data[name]) for name in mesh.point_data.keys()}
        tcoords = mesh.active_texture_coordinates
        if tcoords is not None:
            arrays = {k: v for k, v in arrays.items()
                      if k not in ("Texture Coordinates", "TextureCoordinates", "TCoords")}
            arrays["uv"] = np.asarray(tcoords, dtype=np.float64)
        arrays.pop("Normals", None)
        return cls(np.asarray(mesh.points, dtype=np.float64), faces, arrays)

    def to_trimesh(self, *, process: bool = False):
        """A ``trimesh.Trimesh`` sharing no memory with this surface."""
        import trimesh

        return trimesh.Trimesh(np.array(self.points_ras_mm), np.array(self.faces),
                               process=process)

    @classmethod
    def from_trimesh(cls, mesh) -> "Surface":
        return cls(np.asarray(mesh.vertices, dtype=np.float64),
                   np.asarray(mesh.faces, dtype=np.int64))

    def __repr__(self) -> str:
        arrays = ", ".join(self.point_data) or "none"
        return f"Surface({self.n_points} points, {self.n_faces} triangles, arrays: {arrays})"
