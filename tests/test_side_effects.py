"""No public stage modifies its inputs (after PyVista's ``test_filter_side_effects``): every
array reachable from the arguments (volumes, surfaces and their point data, anatomies, plain
arrays, masks) hashes the same after the call as before, for every stage on one small phantom.
"""

from __future__ import annotations

import dataclasses
import hashlib

import numpy as np
import pytest

from mri_anatomy.affines import fit_affine, fit_similarity
from mri_anatomy.fat_editor import WeightsParams, bone_handles, fat_weights
from mri_anatomy.fatmap import average_fatmaps, bake_fatmap
from mri_anatomy.field import DisplacementField
from mri_anatomy.interpolate import harmonic_fill
from mri_anatomy.mesh_ops import closest_points, mask_surface, voxelize
from mri_anatomy.metrics import compare_masks
from mri_anatomy.params import PipelineParams
from mri_anatomy.phantom import PhantomParams, ScanParams, make_subject
from mri_anatomy.pipeline import resolve_params, run
from mri_anatomy.reference import phantom_reference
from mri_anatomy.register import RegisterParams, correspondence, register_skin
from mri_anatomy.segment import SegmentParams, segment
from mri_anatomy.thickness import thickness_forest, thickness_summary
from mri_anatomy.transfer import (TransferParams, erode_skin, fit_bones, skin_field, transfer,
                                  warp_anatomy)
from mri_anatomy.validate import compare, per_slice_metrics
from mri_anatomy.volume import Volume, reorient


def fingerprint(obj, seen=None) -> str:
    """A hash of every array (and scalar) reachable from ``obj``."""
    seen = set() if seen is None else seen
    h = hashlib.sha256()

    def walk(o):
        if id(o) in seen:
            return
        if isinstance(o, np.ndarray):
            h.update(repr((o.shape, o.dtype.str)).encode())
            h.update(np.ascontiguousarray(o).tobytes())
            return
        if isinstance(o, (str, bytes, int, float, bool, type(None), np.generic)):
            h.update(repr(o).encode())
            return
        seen.add(id(o))
        if dataclasses.is_dataclass(o) and not isinstance(o, type):
            for f in dataclasses.fields(o):
                walk(getattr(o, f.name))
        elif isinstance(o, dict):
            for k in sorted(o, key=repr):
                walk(k)
                walk(o[k])
        elif isinstance(o, (list, tuple)):
            for v in o:
                walk(v)
        elif hasattr(o, "__dict__") and not callable(o):
            walk(vars(o))

    walk(obj)
    return h.hexdigest()


@pytest.fixture(scope="module")
def case():
    subject = make_subject(PhantomParams.preset("android", arms=False),
                           ScanParams(contrast="ct", shape=(60, 44, 16),
                                      spacing_mm=(7.0, 7.0, 8.0), region="abdomen"))
    reference = phantom_reference(structures=["vertebrae_L3", "kidney_left", "kidney_right"],
                                  step_mm=6.0)
    labels = segment(subject.image, params=SegmentParams(contrast="ct"))
    forest = thickness_forest(labels)
    skin = mask_surface(labels.data > 0, labels.affine)
    params = RegisterParams(init="identity", radii_mm=(80.0, 40.0), iterations_per_radius=2,
                            similarity_iterations=3, affine_iterations=2)
    reg = register_skin(reference, skin, params)
    corr = correspondence(reg, forest.skin_points_ras())
    fm = bake_fatmap(corr.uv, forest.thickness_mm, size=64, reference=reference.name)
    tparams = TransferParams(grid_mm=8.0, repair_rounds=1)
    moved = transfer(reference, reg, fm, tparams)
    return dict(subject=subject, image=subject.image, reference=reference, labels=labels,
                forest=forest, skin=skin, reg=reg, params=params, corr=corr, fatmap=fm,
                tparams=tparams, moved=moved)


def _names(c):
    return {n: [i] for i, n in c["subject"].labels.names.items()
            if n in ("vertebrae_L3", "kidney_left", "kidney_right")}


#: each public stage, called on the case: (name, the arguments, the call)
STAGES = {
    "segment": lambda c: ((c["image"],), lambda v: segment(v, params=SegmentParams(
        contrast="ct"))),
    "thickness_forest": lambda c: ((c["labels"],), thickness_forest),
    "thickness_summary": lambda c: ((c["forest"], c["labels"]), thickness_summary),
    "mask_surface": lambda c: (((c["labels"].data > 0).copy(), c["labels"].affine.copy()),
                               mask_surface),
    "register_skin": lambda c: ((c["reference"], c["skin"], c["params"]), register_skin),
    "correspondence": lambda c: ((c["reg"], c["forest"].skin_points_ras()), correspondence),
    "bake_fatmap": lambda c: ((c["corr"].uv.copy(), c["forest"].thickness_mm.copy()),
                              lambda uv, t: bake_fatmap(uv, t, size=32)),
    "average_fatmaps": lambda c: (([c["fatmap"], c["fatmap"]],), average_fatmaps),
    "erode_skin": lambda c: ((c["reg"].deformed, np.full(c["reg"].deformed.n_points, 5.0)),
                             erode_skin),
    "skin_field": lambda c: ((c["reference"], c["moved"].eroded_skin, c["tparams"]),
                             skin_field),
    "fit_bones": lambda c: ((c["reference"], c["moved"].skin_field.field, c["tparams"]),
                            fit_bones),
    "warp_anatomy": lambda c: ((c["reference"], c["moved"].field, c["moved"].bones),
                               warp_anatomy),
    "transfer": lambda c: ((c["reference"], c["reg"], c["fatmap"], c["tparams"]), transfer),
    "harmonic_fill": lambda c: ((np.ones((6, 6, 6)), np.pad(np.zeros((4, 4, 4), bool), 1,
                                                             constant_values=True),
                                 np.ones((6, 6, 6), bool), (1.0, 2.0, 3.0)), harmonic_fill),
    "warp": lambda c: ((c["moved"].field, c["skin"].points_ras_mm.copy()),
                       DisplacementField.warp),
    "closest_points": lambda c: ((c["skin"], np.array([[0.0, 0.0, 0.0], [10.0, 5.0, 2.0]])),
                                 closest_points),
    "voxelize": lambda c: ((c["skin"], c["labels"].affine.copy(), c["labels"].shape),
                           voxelize),
    "compare_masks": lambda c: (((c["labels"].data == 1).copy(), (c["labels"].data > 0).copy(),
                                 c["labels"].spacing), compare_masks),
    "per_slice_metrics": lambda c: (((c["labels"].data == 1).copy(),
                                     (c["labels"].data > 0).copy(), c["labels"].affine.copy()),
                                    per_slice_metrics),
    "compare": lambda c: ((c["moved"].anatomy, c["subject"].labels, _names(c)), compare),
    "reorient": lambda c: ((c["image"], "LPS"), reorient),
    "fit_similarity": lambda c: ((c["skin"].points_ras_mm.copy(),
                                  c["skin"].points_ras_mm[::-1].copy()), fit_similarity),
    "fit_affine": lambda c: ((c["skin"].points_ras_mm.copy(),
                              c["skin"].points_ras_mm[::-1].copy()), fit_affine),
    "fat_weights": lambda c: ((c["reg"].deformed, bone_handles(c["moved"].anatomy.of_class(
        "bone"))), lambda s, h: fat_weights(s, h, params=WeightsParams(grid_mm=20.0,
                                                                        texture_size=16))),
    "resolve_params": lambda c: ((PipelineParams(),), lambda p: resolve_params(
        p, spacing=(1.0, 1.0, 3.0))),
    "run": lambda c: ((c["image"], c["reference"]), lambda v, r: run(
        v, reference=r, contrast="ct", params=PipelineParams(
            register=c["params"], transfer=c["tparams"]).updated(
            {"fatmap": {"texture_size": 32}}))),
}


@pytest.mark.parametrize("stage", sorted(STAGES))
def test_stages_never_modify_their_inputs(case, stage):
    args, call = STAGES[stage](case)
    before = [fingerprint(a) for a in args]
    call(*args)
    after = [fingerprint(a) for a in args]
    assert before == after, f"{stage} modified its argument(s) " \
                            f"{[i for i, (b, a) in enumerate(zip(before, after)) if b != a]}"


def test_the_fingerprint_sees_a_change_deep_inside():
    """A side-effects test whose fingerprint missed a change would pass on any stage."""
    values = {"a": [np.zeros(3), (np.ones(2),)]}
    before = fingerprint(values)
    values["a"][1][0][1] = 2.0
    assert fingerprint(values) != before
    vol = Volume(np.zeros((2, 2, 2)), np.eye(4))
    assert fingerprint(vol) != fingerprint(Volume(np.ones((2, 2, 2)), np.eye(4)))
