"""A transfer with an edited fat map erodes the target as the map says: more fat set around the
pelvis moves the transferred abdominal muscles inward by about that much."""

from __future__ import annotations

import numpy as np
import pytest

from mri_anatomy.fat_editor import WeightsParams, bone_handles, fat_weights
from mri_anatomy.mesh_ops import mask_surface
from mri_anatomy.phantom import PhantomBody, PhantomParams, ScanParams, make_subject
from mri_anatomy.reference import phantom_reference
from mri_anatomy.register import RegisterParams, register_skin
from mri_anatomy.transfer import transfer

#: whole transfers of phantoms: slow (deselect with -m 'not slow')
pytestmark = pytest.mark.slow

LANDMARKS = ("L1", "L5", "T10", "hip_right", "hip_left")
MUSCLES = ("rectus_abdominis_left", "rectus_abdominis_right")


def test_more_fat_around_the_pelvis_moves_the_abdominal_muscles_inward():
    body = PhantomBody(PhantomParams())
    bones = [s.name for s in body.anatomy.structures if s.tissue_class == "bone"]
    reference = phantom_reference(structures=bones + list(MUSCLES), step_mm=4.0)
    subject = make_subject(PhantomParams.preset("android", arms=False),
                           ScanParams(contrast="t1", shape=(140, 100, 110),
                                      spacing_mm=(3.0,) * 3, region="abdomen"))
    skin = mask_surface(subject.labels.data > 0, subject.affine)
    ref_marks, marks = body.landmarks(), subject.body.landmarks()
    reg = register_skin(reference, skin, RegisterParams(
        init="landmarks", landmarks_reference=tuple(tuple(ref_marks[n]) for n in LANDMARKS),
        landmarks_subject=tuple(tuple(marks[n]) for n in LANDMARKS)))
    fw = fat_weights(reference.skin, bone_handles(reference.of_class("bone")),
                     reference=reference.name, params=WeightsParams(texture_size=256))
    base = {"*": 5.0}
    more = {"*": 5.0, "pelvis": 25.0, "sacrum": 25.0, "spine_lumbar": 25.0}
    maps = {k: fw.fatmap(v, unit="mm") for k, v in (("base", base), ("more", more))}
    moved = {k: transfer(reference, reg, m) for k, m in maps.items()}
    uv = np.asarray(reference.skin.point_data["uv"])
    extra = maps["more"].sample(uv) - maps["base"].sample(uv)      # mm more, per skin vertex
    from scipy.spatial import cKDTree

    for name in MUSCLES:
        a = moved["base"].anatomy.structure(name).mesh.points_ras_mm
        b = moved["more"].anatomy.structure(name).mesh.points_ras_mm
        # the skin in front of the muscle, on the target (registered reference skin)
        _, near = cKDTree(reg.deformed.points_ras_mm).query(a)
        normal = reg.deformed.vertex_normals()[near]
        inward = -np.einsum("ij,ij->i", b - a, normal)     # how far the muscle went inward
        expected = extra[near]
        front = a[:, 1] > np.median(a[:, 1])                # its outer (anterior) half
        ratio = np.median(inward[front]) / np.median(expected[front])
        print(f"{name}: {np.median(inward[front]):.1f} mm inward for {np.median(expected[front]):.1f} mm more fat (ratio {ratio:.2f})")
        assert np.median(expected[front]) > 5.0, name       # the edit put more fat there
        assert 0.6 < ratio < 1.3, (name, ratio, np.median(inward[front]),
                                   np.median(expected[front]))
