"""What a run makes, as data: :class:`PipelineResult` (a fat map, and a transfer when asked),
:class:`SkinVoxels` (the thickness under every skin voxel) and :class:`Comparison` (a
reconstruction against a label map).

:func:`mri_anatomy.pipeline.run` returns a :class:`PipelineResult`;
:func:`mri_anatomy.io.save_result` writes it as a folder and :func:`mri_anatomy.io.load_result`
reads that folder back into one (the stages' own objects, which hold what no file does: the
forest's paths, the registration's deformation, the fields, are then ``None``).
"""

from __future__ import annotations

import html
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from .anatomy import ReferenceAnatomy, Structure
from .fatmap import FatMap
from .params import PipelineParams
from .surface import Surface
from .volume import LabelVolume, Volume

if TYPE_CHECKING:  # the stages' own objects, carried along, never read by io
    from .fat_editor import EditorParams, FatWeights
    from .field import DisplacementField
    from .placement import Placement
    from .refine import Refinement
    from .register import SkinRegistration
    from .thickness import ThicknessForest
    from .transfer import TransferResult

__all__ = ["Comparison", "FatEditResult", "PipelineResult", "SkinVoxels"]


@dataclass(frozen=True, eq=False)
class SkinVoxels:
    """The fat thickness under every skin voxel of a scan.

    Attributes
    ----------
    ijk : (N, 3) int array
        Voxel indices on the scan's grid.
    points_ras_mm : (N, 3) array
        Their centres, RAS mm.
    thickness_mm : (N,) array
        The fat thickness under each (mm; 0 where there is no fat).
    own_tree : (N,) bool array
        Whether the thickness comes from the voxel's own tree of the forest (else from a
        neighbour's: a skin voxel whose fat all went to its neighbours).
    uv : (N, 2) array or None
        Each voxel's (u,v) on the reference skin, when one was registered.
    skin_mm : (N,) array or None
        The skin's own thickness under each voxel where the image was read for it (NaN where
        it was not); None where the skin was taken as a constant.
    """

    ijk: NDArray[np.int64]
    points_ras_mm: NDArray[np.float64]
    thickness_mm: NDArray[np.float64]
    own_tree: NDArray[np.bool_]
    uv: NDArray[np.float64] | None = None
    skin_mm: NDArray[np.float64] | None = None

    def __len__(self) -> int:
        return len(self.thickness_mm)


@dataclass(frozen=True, eq=False, repr=False)
class PipelineResult:
    """A run: the fat map of a scan (or of a skin mesh given with one), and, when a reference
    was transferred, its anatomy in the subject.

    Attributes
    ----------
    params : PipelineParams
        The parameters the run used, every scan-dependent default resolved.
    requested : PipelineParams or None
        The parameters as they were given (``None`` fields and all): the same request on the
        same scan makes the same result (a batch resumes by them).
    reference : str or None
        The reference's name (None: no reference, a fat map in the scan's space only).
    tissue_labels : LabelVolume or None
        Background, skin, subcutaneous fat, inner body, muscle, on the scan's grid.
    thickness : Volume or None
        The fat thickness (mm) under each skin voxel, and along its tree in the fat.
    skin_voxels : SkinVoxels or None
        The thickness per skin voxel (with its reference (u,v) when registered).
    summary : dict
        The thickness overall, by side and by height (:func:`~.thickness.thickness_summary`).
    subject_skin : Surface or None
        The subject's skin (RAS mm): the scan's body surface, or the mesh given.
    registered_skin : Surface or None
        The reference skin registered onto it (with the reference's ``uv``).
    fatmap : FatMap or None
        The thickness in the reference's (u,v) space (measured, or the one given).
    anatomy : ReferenceAnatomy or None
        The transferred anatomy: every structure of the reference in the subject.
    eroded_skin : Surface or None
        The registered skin moved inward by the fat and the skin's thickness.
    transferred_labels : LabelVolume or None
        The transferred structures voxelised on the scan's grid.
    bone_affines : dict of str to (4, 4) array
        Each registered bone's transform, reference RAS mm -> subject RAS mm.
    diagnostics : dict
        For people and JSON: the registration's and the transfer's checks.
    timings : dict
        Seconds per stage.
    scan : Volume or None
        The image the fat map was measured on (in memory only: not written, not read back).
    forest, placement, registration, transfer, refinement
        The stages' own results (:class:`~.thickness.ThicknessForest`,
        :class:`~.placement.Placement`, :class:`~.register.SkinRegistration`,
        :class:`~.transfer.TransferResult`, :class:`~.refine.Refinement`); ``None`` when
        read from a folder (the placement's and the refinement's figures are in
        ``diagnostics``).
    folder : Path or None
        The folder it was read from.
    provenance : dict
        How it was made (versions, input checksums, command), when read from a folder.
    """

    params: PipelineParams
    requested: PipelineParams | None = None
    reference: str | None = None
    tissue_labels: LabelVolume | None = None
    thickness: Volume | None = None
    skin_voxels: SkinVoxels | None = None
    summary: Mapping = field(default_factory=dict)
    subject_skin: Surface | None = None
    registered_skin: Surface | None = None
    fatmap: FatMap | None = None
    anatomy: ReferenceAnatomy | None = None
    eroded_skin: Surface | None = None
    transferred_labels: LabelVolume | None = None
    bone_affines: Mapping[str, NDArray] = field(default_factory=dict)
    diagnostics: Mapping = field(default_factory=dict)
    timings: Mapping = field(default_factory=dict)
    scan: Volume | None = None
    forest: ThicknessForest | None = None
    placement: Placement | None = None
    registration: SkinRegistration | None = None
    transfer: TransferResult | None = None
    refinement: Refinement | None = None
    folder: Path | None = None
    provenance: Mapping = field(default_factory=dict)

    @property
    def kind(self) -> str:
        """``transfer`` when a reference was transferred, else ``fatmap``."""
        return "transfer" if self.anatomy is not None or "transfer" in self.diagnostics \
            else "fatmap"

    @property
    def field(self) -> DisplacementField | None:
        """The map from the reference into the subject as one displacement field (on the
        transfer's grid): the transfer's final field, followed by the refinement's
        deformation where it has one (``refine: bspline``; ``organs`` moves organs as solids,
        not by a field); ``None`` without a transfer."""
        if self.transfer is None:
            return None
        r = self.refinement
        if r is not None and r.applied and r.displacement is not None:
            return self.transfer.field.then(r.at)
        return self.transfer.field

    @property
    def structures(self) -> dict[str, Structure]:
        """The transferred structures by name (empty for a fat map)."""
        return {} if self.anatomy is None else {s.name: s for s in self.anatomy.structures}

    def _lines(self) -> list[str]:
        out = [f"{self.kind} result" + (f" on {self.reference!r}" if self.reference else "")]
        if self.tissue_labels is not None:
            out.append(f"scan grid {'x'.join(map(str, self.tissue_labels.shape))}, "
                       f"{'x'.join(f'{s:.2g}' for s in self.tissue_labels.spacing)} mm, "
                       f"{''.join(self.tissue_labels.axcodes)}")
        overall = self.summary.get("overall", {})
        if overall.get("n"):
            out.append(f"fat under {overall['n']} skin voxels: median "
                       f"{overall['median_mm']:.1f} mm, 90th percentile {overall['p90_mm']:.1f} mm")
        reg = self.diagnostics.get("registration")
        if reg:
            out.append(f"registered ({reg.get('init')} start): mean distance "
                       f"{reg.get('mean_distance_mm', float('nan')):.2f} mm")
        if self.fatmap is not None:
            out.append(repr(self.fatmap))
        if self.anatomy is not None:
            fold = self.diagnostics.get("transfer", {}).get("foldovers", {})
            out.append(f"{len(self.anatomy.structures)} structures transferred, "
                       f"{len(self.bone_affines)} bones registered, "
                       f"{fold.get('nonpositive_voxels', '?')} voxels with Jacobian <= 0")
        if self.folder is not None:
            out.append(f"read from {self.folder}")
        return out

    def __repr__(self) -> str:
        lines = self._lines()
        return f"PipelineResult({lines[0]}" + "".join(f"; {x}" for x in lines[1:]) + ")"

    def _repr_html_(self) -> str:  # pragma: no cover - notebook display
        lines = [html.escape(x) for x in self._lines()]
        return f"<b>{lines[0]}</b><ul>" + "".join(f"<li>{x}</li>" for x in lines[1:]) + "</ul>"


@dataclass(frozen=True, eq=False, repr=False)
class Comparison:
    """A reconstruction against a label map (:func:`mri_anatomy.validate.compare`).

    Attributes
    ----------
    metrics : dict of str to dict
        Per structure: ``dice``, ``assd_mm``, ``hd95_mm``, ``centroid_distance_mm``,
        ``volume_ml``,
        ``reference_volume_ml``, ``volume_difference_ml``, ``volume_difference_rel``
        (definitions in :mod:`mri_anatomy.metrics`).
    per_slice : dict of str to dict of arrays
        Per structure: ``z_mm``, ``dice``, ``assd_mm``, ``voxels``, ``reference_voxels`` on
        each axial slice of the labels' grid where either has voxels.
    mean : dict
        The mean of ``dice``, ``assd_mm`` and ``hd95_mm`` over the structures (NaN ignored:
        a structure with no surface in the field of view has no distance).
    name_map : dict of str to list of int
        Which label ids each structure was compared with.
    labels : LabelVolume or None
        The label map (None when read from a folder).
    meshes : dict of str to (Surface, str)
        The reconstruction's meshes and tissue classes (empty when read from a folder).
    outside : tuple of str
        Structures of the name map that neither the labels nor the reconstruction hold on the
        labels' grid (beyond its field of view): not scored.
    """

    metrics: Mapping[str, Mapping]
    per_slice: Mapping[str, Mapping[str, NDArray]]
    mean: Mapping[str, float]
    name_map: Mapping[str, list[int]]
    labels: LabelVolume | None = None
    meshes: Mapping[str, tuple[Surface, str]] = field(default_factory=dict)
    outside: tuple[str, ...] = ()

    COLUMNS = ("dice", "assd_mm", "hd95_mm", "centroid_distance_mm", "volume_ml",
               "reference_volume_ml", "volume_difference_ml", "volume_difference_rel")

    def table(self) -> str:
        """The per-structure metrics as an aligned text table."""
        rows = [f"{'structure':28s} {'Dice':>6s} {'ASSD mm':>8s} {'HD95 mm':>8s} "
                f"{'centroid mm':>11s} {'volume diff.':>12s}"]
        for name, m in self.metrics.items():
            rows.append(f"{name:28s} {m['dice']:6.3f} {_num(m['assd_mm'], 8, 2)} "
                        f"{_num(m['hd95_mm'], 8, 2)} "
                        f"{_num(m.get('centroid_distance_mm'), 11, 1)} "
                        f"{_num(100 * m['volume_difference_rel'], 11, 1)}%")
        rows.append(f"{'mean':28s} {self.mean.get('dice', float('nan')):6.3f} "
                    f"{_num(self.mean.get('assd_mm'), 8, 2)} "
                    f"{_num(self.mean.get('hd95_mm'), 8, 2)} "
                    f"{_num(self.mean.get('centroid_distance_mm'), 11, 1)}")
        if self.outside:
            rows.append(f"not in the labels' field of view (not scored): "
                        f"{', '.join(self.outside)}")
        return "\n".join(rows)

    def __repr__(self) -> str:
        return (f"Comparison({len(self.metrics)} structures, mean Dice "
                f"{self.mean.get('dice', float('nan')):.3f}, mean surface distance "
                f"{self.mean.get('assd_mm', float('nan')):.2f} mm)")

    def _repr_html_(self) -> str:  # pragma: no cover - notebook display
        return f"<pre>{html.escape(self.table())}</pre>"


@dataclass(frozen=True, eq=False, repr=False)
class FatEditResult:
    """A fat map made with the fat editor (:func:`mri_anatomy.fat_editor.edit_fat`).

    Attributes
    ----------
    fatmap : FatMap
        The map, in the reference's (u,v) space (``mri-anatomy transfer --fatmap`` takes it).
    skin : Surface
        The registered reference skin with the thickness set (point data ``thickness_mm``).
    parameters : dict of str to float
        Each handle's parameter.
    unit : str
        ``fraction`` (of the skin-to-bone depth) or ``mm``.
    unused : list of str
        Parameters that named no handle of this target.
    notes : list of str
        What the user should know (unused parameters, repairs made to a skin mesh).
    weights_report : dict
        The weights' solve (grid, iterations, seconds).
    reference : str
    params : EditorParams
        The parameter file as read (written back as ``params.yaml``).
    weights : FatWeights or None
        The weights, to recombine in a notebook (None when read from a folder).
    """

    fatmap: FatMap
    skin: Surface
    parameters: Mapping[str, float]
    unit: str
    unused: list
    notes: list
    weights_report: Mapping
    reference: str
    params: EditorParams | None = None
    weights: FatWeights | None = None

    def __repr__(self) -> str:
        t = np.asarray(self.skin.point_data["thickness_mm"])
        return (f"FatEditResult({len(self.parameters)} handles, thickness median "
                f"{np.median(t):.1f} mm, max {t.max():.1f} mm; {self.fatmap})")


def _num(value, width: int, digits: int) -> str:
    if value is None or not np.isfinite(value):
        return f"{'n/a':>{width}s}"
    return f"{value:{width}.{digits}f}"
