"""Pictures: slices with contours (Matplotlib) and, elsewhere, 3-D views (PyVista, off screen).

Nothing in the numerical stages imports this package.
"""

from .slices import (
    VIEWS,
    SlicePlane,
    make_plane,
    plot_orthogonal,
    plot_slice,
    plot_views,
    sample_plane,
)

__all__ = ["VIEWS", "SlicePlane", "make_plane", "plot_orthogonal", "plot_slice", "plot_views",
           "sample_plane"]
