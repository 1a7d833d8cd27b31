"""The phantom's reference frame: the reference man's skeleton landmarks, trunk profile, rib
cage and diaphragm (reference frame, mm; see :mod:`._anatomy`), and the structure type, shared by
the anatomy (:mod:`._anatomy`) and the structure builders (:mod:`._structures`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import PchipInterpolator

Array = np.ndarray
REF_HEIGHT = 1750.0

# --- tissue classes and intensity tissues --------------------------------------------------


@dataclass(frozen=True)
class Structure:
    """One labelled structure of the phantom.

    ``sdf(q_body, depth_mm)`` is negative inside; ``depth_mm`` is the signed distance of each
    point to the lean envelope (negative inside the body), for structures defined as layers.
    """

    name: str
    tissue_class: str
    tissue: str
    side: str
    lo: Array
    hi: Array
    sdf: Callable[[Array, Array], Array]
    partner: str | None = None
    axial: bool = False
    cortex_mm: float = 0.0
    label: int = 0


# ============================================================================================
# Reference skeleton landmarks (reference frame, mm)
# ============================================================================================
# vertebral bodies: name, body height, disc below, half-width, half-depth, canal radius
_VERTEBRAE = (
    [(f"L{i}", h, d, 25.0, 17.0, 10.0) for i, h, d in
     [(5, 27, 11), (4, 27, 11), (3, 27, 10), (2, 26, 10), (1, 25, 9)]]
    + [(f"T{i}", h, d, 15.0 + 0.55 * i, 12.0 + 0.4 * i, 8.0) for i, h, d in
       [(12, 23, 8), (11, 22, 6), (10, 21, 6), (9, 20, 5), (8, 19, 5), (7, 18, 5),
        (6, 18, 5), (5, 17, 4), (4, 17, 4), (3, 16, 4), (2, 15, 4), (1, 15, 4)]]
    + [(f"C{i}", 13.0 if i > 2 else (30.0 if i == 2 else 11.0), 5.0, 12.0 + 0.4 * i, 8.5, 9.0)
       for i in (7, 6, 5, 4, 3, 2, 1)]
)
Z_S1_TOP = 989.0

# sagittal curve of the spine: y of the vertebral body centres against z (lordosis, kyphosis)
_SPINE_Y = PchipInterpolator([880, 930, 989, 1080, 1180, 1320, 1440, 1520, 1600],
                             [-48, -30, 0, 18, 5, -22, -8, 2, -4])

# lean trunk keyframes: z, half-width, y_back, y_front, superellipse exponent
_TRUNK = np.array([
    [820, 135, -70, 70, 2.2],
    [860, 156, -95, 105, 2.4],
    [920, 170, -105, 118, 2.5],
    [990, 160, -98, 125, 2.4],
    [1050, 146, -82, 125, 2.3],
    [1100, 138, -75, 125, 2.2],
    [1170, 143, -80, 126, 2.2],
    [1250, 153, -98, 130, 2.2],
    [1320, 160, -110, 132, 2.3],
    [1400, 163, -100, 118, 2.4],
    [1450, 150, -88, 95, 2.5],
    [1490, 120, -80, 70, 2.5],
])
_TRUNK_FN = {name: PchipInterpolator(_TRUNK[:, 0], _TRUNK[:, i], extrapolate=True)
             for i, name in enumerate(["z", "a", "back", "front", "p"]) if i}
Z_TRUNK_BOTTOM, Z_TRUNK_TOP = 838.0, 1468.0

HIP = np.array([88.0, 40.0, 910.0])          # right hip joint centre
KNEE = np.array([78.0, 45.0, 499.0])
ANKLE = np.array([74.0, 38.0, 78.0])
SHOULDER = np.array([176.0, 2.0, 1418.0])     # right glenohumeral joint centre

# rib cage: z of the rib head (T level) -> cage half-width A, half-depth B
_CAGE_Z = np.array([1160, 1190, 1225, 1260, 1290, 1320, 1345, 1370, 1395, 1415, 1435, 1455])
_CAGE_A = np.array([105, 118, 125, 130, 130, 129, 126, 121, 113, 102, 88, 62])
_CAGE_B = np.array([80, 86, 90, 92, 92, 91, 88, 84, 78, 70, 60, 46])


def spine_y(z):
    return _SPINE_Y(np.clip(z, 860, 1620))


def cage_ab(z):
    zc = np.clip(z, _CAGE_Z[0], _CAGE_Z[-1])
    return np.interp(zc, _CAGE_Z, _CAGE_A), np.interp(zc, _CAGE_Z, _CAGE_B)


def cage_center_y(z):
    """y of the rib cage's centre: its posterior-most point lies 50 mm behind the spine."""
    return spine_y(z) - 50.0 + cage_ab(z)[1]


def diaphragm_z(x, y):
    """Height of the diaphragm (reference frame): two domes, the right one higher."""
    yc = 40.0
    right = 1268.0 - 70.0 * ((x - 62.0) ** 2 / 95.0 ** 2 + (y - yc) ** 2 / 105.0 ** 2)
    left = 1252.0 - 70.0 * ((x + 62.0) ** 2 / 95.0 ** 2 + (y - yc) ** 2 / 105.0 ** 2)
    return np.maximum(np.maximum(right, left), 1150.0)
