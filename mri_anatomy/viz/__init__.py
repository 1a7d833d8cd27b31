"""Pictures: slices with contours and fat maps (Matplotlib), 3-D views (PyVista, off screen), and
the pictures and report page of a result folder.

Nothing in the numerical stages imports this package; the library never chooses Matplotlib's
backend (the ``mri-anatomy`` command does, for itself).
"""

from .cohort import plot_cohort_metrics, plot_cohort_per_slice, plot_fat_cohort
from .fatmaps import plot_fatmap
from .overlays import (
                       mesh_section,
                       plot_montage,
                       plot_overlay,
                       plot_per_slice,
                       plot_transfer,
                       slice_viewer,
)
from .placement import plot_placement
from .render3d import render_surfaces
from .report import (
                       comparison_figures,
                       fat_edit_figures,
                       figure_png,
                       plot_comparison,
                       report_html,
                       result_figures,
)
from .slices import (
                       VIEWS,
                       SlicePlane,
                       display_window,
                       make_plane,
                       plot_orthogonal,
                       plot_slice,
                       plot_thickness,
                       plot_views,
                       sample_plane,
)

__all__ = ["VIEWS", "SlicePlane", "comparison_figures", "display_window", "fat_edit_figures",
           "figure_png", "make_plane", "mesh_section", "plot_cohort_metrics",
           "plot_cohort_per_slice", "plot_comparison", "plot_fat_cohort", "plot_fatmap",
           "plot_montage", "plot_orthogonal", "plot_overlay", "plot_per_slice",
           "plot_placement", "plot_slice", "plot_thickness", "plot_transfer", "plot_views",
           "render_surfaces", "report_html", "result_figures", "sample_plane", "slice_viewer"]
