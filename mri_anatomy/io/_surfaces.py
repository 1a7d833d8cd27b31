"""Reading and writing surfaces: VTK (.vtk, .vtp), PLY, OBJ and STL, through PyVista.

Mesh files carry no units and no frame. Loaded surfaces are converted once, here, to RAS mm from
the ``units`` and ``frame`` the caller names (3D Slicer writes models in LPS; BodyParts3D is in
metres with +X left, +Y up, +Z anterior: ``frame="LSA"``, ``units="m"``).
"""

from __future__ import annotations

import contextlib
import logging
import os
import warnings
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from ..errors import InputError, MissingInputError
from ..surface import Surface
from ._atomic import atomic_path, suffix_of

__all__ = ["SURFACE_SUFFIXES", "UNITS_MM", "frame_to_ras", "load_surface", "save_surface"]

SURFACE_SUFFIXES = (".vtk", ".vtp", ".ply", ".obj", ".stl")
#: millimetres per unit
UNITS_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0, "um": 1e-3}
_AXES = {"R": (0, 1.0), "L": (0, -1.0), "A": (1, 1.0), "P": (1, -1.0), "S": (2, 1.0),
         "I": (2, -1.0)}


def frame_to_ras(frame: str) -> NDArray[np.float64]:
    """3x3 matrix taking coordinates in ``frame`` to RAS.

    ``frame`` names where the file's +x, +y and +z axes point, e.g. ``"RAS"``, ``"LPS"``, or
    ``"LSA"`` (+x left, +y superior, +z anterior).
    """
    codes = str(frame).upper()
    if len(codes) != 3 or any(c not in _AXES for c in codes) or \
            len({_AXES[c][0] for c in codes}) != 3:
        raise ValueError(f"frame must be three axis codes from R/L, A/P, S/I, one of each "
                         f"(e.g. 'RAS', 'LPS'), got {frame!r}")
    m = np.zeros((3, 3))
    for col, c in enumerate(codes):
        axis, sign = _AXES[c]
        m[axis, col] = sign
    return m


def _units(units: str) -> float:
    try:
        return UNITS_MM[units]
    except KeyError:
        raise ValueError(f"units must be one of {sorted(UNITS_MM)}, got {units!r}") from None


@contextlib.contextmanager
def _vtk_errors():
    """Silence VTK's console output and collect its error messages."""
    from vtkmodules.vtkCommonCore import vtkObject

    messages: list[str] = []

    class _Collect(logging.Handler):
        def emit(self, record):
            messages.append(record.getMessage().splitlines()[0])

    handler = _Collect(level=logging.WARNING)
    root = logging.getLogger()
    root.addHandler(handler)
    previous = vtkObject.GetGlobalWarningDisplay()
    vtkObject.GlobalWarningDisplayOff()
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            yield messages
        messages.extend(str(w.message).splitlines()[0] for w in caught)
    finally:
        vtkObject.SetGlobalWarningDisplay(previous)
        root.removeHandler(handler)


def load_surface(path: str | os.PathLike, *, units: str = "mm", frame: str = "RAS") -> Surface:
    """Load a triangle mesh as a :class:`Surface` in RAS mm.

    Parameters
    ----------
    path : str or path-like
        ``.vtk``, ``.vtp``, ``.ply``, ``.obj`` or ``.stl``.
    units : {"mm", "cm", "m", "um"}
        Length unit of the file's coordinates.
    frame : str
        Where the file's +x, +y, +z point (``"RAS"``, ``"LPS"``, ``"LSA"``, ...). A frame of the
        other handedness reverses the triangles so that normals keep pointing outward.

    Raises
    ------
    MissingInputError, InputError
        Missing file, unreadable or empty mesh, no triangles, NaN/inf vertices.
    """
    import pyvista as pv

    path = Path(path)
    scale, to_ras = _units(units), frame_to_ras(frame)
    if not path.exists():
        raise MissingInputError(path)
    if path.is_dir():
        raise InputError(path, "is a folder, not a mesh file")
    suffix = suffix_of(path)
    if suffix not in SURFACE_SUFFIXES:
        raise InputError(path, f"unknown mesh format {suffix!r}; expected one of "
                               f"{', '.join(SURFACE_SUFFIXES)}")
    with _vtk_errors() as messages:
        try:
            mesh = pv.read(path)
        except Exception as exc:  # VTK readers raise assorted types on garbage
            raise InputError(path, f"cannot read this mesh ({type(exc).__name__}: {exc})") from None
    if isinstance(mesh, pv.MultiBlock):
        mesh = mesh.combine().extract_surface(algorithm="dataset_surface")
    if mesh is None or mesh.n_points == 0:
        why = f" ({messages[0]})" if messages else ""
        raise InputError(path, f"holds no points: not a {suffix} mesh, or empty{why}")
    try:
        surface = Surface.from_pyvista(mesh)
    except ValueError as exc:
        raise InputError(path, str(exc)) from None
    if surface.n_faces == 0:
        raise InputError(path, f"holds {surface.n_points} points but no triangles")
    points = surface.points_ras_mm @ to_ras.T * scale
    faces = surface.faces if np.linalg.det(to_ras) > 0 else surface.faces[:, ::-1]
    return Surface(points, faces, surface.point_data)


def save_surface(surface: Surface, path: str | os.PathLike, *, units: str = "mm",
                 frame: str = "RAS") -> Path:
    """Write a surface; the format follows the suffix. Atomic.

    Every point array is kept by ``.vtp`` and ``.vtk``; ``.ply`` and ``.obj`` keep ``uv`` (as
    texture coordinates); ``.stl`` keeps geometry only.
    """
    path = Path(path)
    suffix = suffix_of(path)
    if suffix not in SURFACE_SUFFIXES:
        raise ValueError(f"{path}: cannot write mesh format {suffix!r}; use one of "
                         f"{', '.join(SURFACE_SUFFIXES)}")
    scale, from_ras = _units(units), frame_to_ras(frame).T
    faces = surface.faces if np.linalg.det(from_ras) > 0 else surface.faces[:, ::-1]
    out = Surface(surface.points_ras_mm @ from_ras.T / scale, faces, surface.point_data)
    mesh = out.to_pyvista()
    if suffix == ".stl":
        mesh.clear_data()
    with atomic_path(path) as tmp:
        mesh.save(tmp, binary=True)
    return path
