"""3-D views with PyVista, always off screen (no display is needed or used).

On a machine without a display, VTK needs an off-screen OpenGL: Mesa's EGL with
``VTK_DEFAULT_OPENGL_WINDOW=vtkEGLRenderWindow`` (Debian packages ``libegl1 libegl-mesa0
libgl1-mesa-dri``), or OSMesa (``libosmesa6``, ``vtkOSOpenGLRenderWindow``). This module sets the
EGL window as the default when nothing else is chosen, before VTK is imported.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from ..io import atomic_path
from ..surface import Surface
from ..tissue_classes import CLASS_COLORS, tissue_class_of

__all__ = ["render_surfaces"]


def _pyvista():
    if not os.environ.get("DISPLAY"):
        os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    import pyvista as pv

    return pv


def render_surfaces(surfaces: Mapping[str, Surface], path: str | os.PathLike | None = None, *,
                    classes: Mapping[str, str] | None = None, opacity: Mapping[str, float] |
                    None = None, view: str = "anterior", window_size=(900, 1100),
                    scalars: str | None = None, title: str | None = None) -> np.ndarray:
    """Render surfaces off screen, coloured by tissue class; returns the RGB image and, with
    ``path``, writes it as PNG (atomically).

    Parameters
    ----------
    surfaces : mapping of name to Surface
    classes : mapping of name to tissue class, optional (default: from the names)
    opacity : mapping of name to opacity, optional (skin defaults to 0.25)
    view : {"anterior", "posterior", "right", "left", "superior"}
        The camera looks at the subject from this side, head up.
    scalars : str, optional
        Colour by this point array instead (e.g. ``"thickness_mm"``), with a scalar bar.
    """
    pv = _pyvista()
    plotter = pv.Plotter(off_screen=True, window_size=list(window_size))
    plotter.set_background("black")
    for name, surf in surfaces.items():
        cls = (classes or {}).get(name) or tissue_class_of(name)
        alpha = (opacity or {}).get(name, 0.25 if cls == "skin" else 1.0)
        mesh = surf.to_pyvista()
        if scalars and scalars in surf.point_data:
            plotter.add_mesh(mesh, scalars=scalars, cmap="magma", opacity=alpha,
                             scalar_bar_args={"title": scalars.replace("_", " "),
                                              "color": "white"})
        else:
            plotter.add_mesh(mesh, color=CLASS_COLORS.get(cls, CLASS_COLORS["other"]),
                             opacity=alpha, smooth_shading=True)
    directions = {"anterior": (0, 1, 0), "posterior": (0, -1, 0), "right": (1, 0, 0),
                  "left": (-1, 0, 0), "superior": (0, 0, 1)}
    if view not in directions:
        raise ValueError(f"view must be one of {sorted(directions)}, got {view!r}")
    plotter.camera_position = [np.array(directions[view]) * 1.0, (0, 0, 0),
                               (0, 1, 0) if view == "superior" else (0, 0, 1)]
    plotter.reset_camera()
    if title:
        plotter.add_text(title, font_size=10, color="white")
    image = plotter.screenshot(return_img=True)
    plotter.close()
    if path is not None:
        from PIL import Image

        with atomic_path(Path(path)) as tmp:
            Image.fromarray(image).save(tmp, format="PNG")
    return image
