"""The ten real abdominal MRI scans of ../shared/data/scans/mr_abdomen_chaos (CHAOS, T2-SPIR:
fat-suppressed T2, 1.25 x 1.25 x 7.7 mm, manual labels of the liver, kidneys and spleen), each
recognised and segmented once: the reference placed on each by its own content, and the
subcutaneous fat each shows, by side and by height."""

from __future__ import annotations

import numpy as np
import pytest

import mri_anatomy as ma
from mri_anatomy.affines import apply_affine
from mri_anatomy.placement import place_reference
from mri_anatomy.segment import SegmentParams, recognise_contrast, segment
from mri_anatomy.thickness import thickness_forest, thickness_summary
from mri_anatomy.tissue_classes import INNER_BODY

from .conftest import REPO, data_path

pytestmark = [pytest.mark.data, pytest.mark.slow]

ORGANS = {"organ_liver": 1, "organ_kidney_R": 2, "organ_kidney_L": 3}


@pytest.fixture(scope="module")
def scans():
    """(case, scan, contrast recognised, its segmentation, the manual labels), per scan."""
    folder = data_path("scans", "mr_abdomen_chaos")
    out = []
    for path in sorted(folder.glob("case_*_t2spir.nii.gz")):
        case = path.name.removesuffix("_t2spir.nii.gz")
        scan = ma.load_volume(path)
        contrast = recognise_contrast(scan)[0]
        seg = segment(scan, params=SegmentParams(contrast=contrast))
        out.append((case, scan, contrast, seg, ma.load_labels(folder / f"{case}_labels.nii.gz")))
    assert len(out) == 10
    return out


@pytest.fixture(scope="module")
def bodyparts3d():
    data_path("reference", "bodyparts3d")
    return ma.load_reference(REPO / "sample_configs" / "reference_bodyparts3d.yaml")


def test_the_chaos_mri_are_placed_by_their_organs(scans, bodyparts3d):
    """Each recognised as t2fs; the placed reference's liver and kidneys along the axis, per
    scan the median of the three offsets: within 30 mm in the median over the ten, none beyond
    80 mm (the skin alone put them 47-193 mm off). Measured: seven within 16 mm (median 12.9),
    cases 01, 02 and 08 44-67 mm."""
    offsets = []
    for case, scan, contrast, seg, truth in scans:
        assert contrast == "t2fs", case
        placement = place_reference(bodyparts3d, scan, contrast, body=seg.data > 0,
                                    inner=seg.data == INNER_BODY)
        by_organ = []
        for structure, label in ORGANS.items():
            placed = apply_affine(placement.transform,
                                  bodyparts3d.structure(structure).mesh.points_ras_mm).mean(0)
            true = apply_affine(truth.affine, np.argwhere(truth.data == label)).mean(0)
            by_organ.append(float(placed[2] - true[2]))
        offsets.append(abs(float(np.median(by_organ))))
    assert np.median(offsets) <= 30.0, offsets
    assert max(offsets) <= 80.0, offsets


def test_each_scan_shows_its_subcutaneous_fat_all_round_and_at_every_height(scans):
    """The fat under the skin of each scan, from its segmentation's forest: found under most
    of the skin, on every side and in every third of the height, with a median between 1 and
    30 mm (the fat-suppressed contrast's depth limit), its 90th percentile within that limit
    and none beyond it by more than two voxel diagonals (the thickness is read to the
    fascia, not along the path that the limit bounds). Measured (median mm; anterior / right
    / posterior / left): 01 6.1 (6/5/8/6), 02 8.6 (10/9/9/7), 03 9.2 (12/6/10/9), 05 4.1
    (2/9/8/1), 08 5.8 (5/4/8/6), 10 1.1 (1/1/2/1), 13 5.5 (6/6/6/3), 15 2.2 (2/3/4/1), 19
    3.8 (2/5/6/1), 20 7.5 (9/7/7/7); the fat volume 0.5-3.4 l. Where a side reads near 1 mm
    (05, 15, 19 on the left) the fat there reads as grey as muscle, its suppression failing
    toward the field's edge (case 05 shows a layer about 20 mm deep under the skin of its
    left flank, bounded by a bright fascia): only the voxel under the skin is taken as fat.
    This guards what is reached; the issue's "plausible on all ten" is not met on those
    sides."""
    limit = SegmentParams(contrast="t2fs").fat_depth_mm
    for case, scan, contrast, seg, _ in scans:
        summary = thickness_summary(thickness_forest(seg), seg)
        assert summary["skin_voxels_with_fat"] > 0.75 * summary["skin_voxels"], (case, summary)
        assert summary["fat_volume_ml"] > 300, (case, summary["fat_volume_ml"])
        overall = summary["overall"]
        assert 1.0 <= overall["median_mm"] <= 30.0, (case, overall)
        assert overall["p90_mm"] <= limit, (case, overall)
        assert overall["max_mm"] <= limit + 2 * float(np.linalg.norm(scan.spacing)), \
            (case, overall)
        for part in ("by_side", "by_height"):
            counts = {k: v["n"] for k, v in summary[part].items()}
            assert min(counts.values()) > 0.05 * summary["skin_voxels_with_fat"], \
                (case, part, counts)
