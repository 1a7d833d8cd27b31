"""The phantom's structures, written in the reference frame (see :mod:`._anatomy`).

Each builder returns :class:`~._frame.Structure` objects whose implicit function takes body
coordinates; ``build_structures`` lists them in painting order (muscles, organs, cartilage, bones):
a later structure wins where two overlap, and meshes subtract the later ones the same way, so
labels and meshes agree.
"""

from __future__ import annotations

import numpy as np

from . import _sdf as sdf
from ._frame import (
    _TRUNK_FN,
    _VERTEBRAE,
    ANKLE,
    HIP,
    KNEE,
    SHOULDER,
    Z_S1_TOP,
    cage_ab,
    cage_center_y,
    diaphragm_z,
    spine_y,
)

SIDES = (("right", 1.0), ("left", -1.0))


def _other(side):
    return "left" if side == "right" else "right"


def _mirror(p, sign):
    p = np.array(p, dtype=float)
    p[..., 0] *= sign
    return p


def trunk_ref(z):
    """Lean trunk in the reference frame: half-width, centre y, half-depth."""
    back, front = _TRUNK_FN["back"](z), _TRUNK_FN["front"](z)
    return _TRUNK_FN["a"](z), 0.5 * (back + front), 0.5 * (front - back)


def trunk_angle(r):
    """Angle around the trunk's axis: 0 anterior, +pi/2 at the subject's right."""
    a, yc, b = trunk_ref(r[:, 2])
    return np.arctan2(r[:, 0], (r[:, 1] - yc) * a / b)


def _slab(v, lo, hi):
    """Negative where lo < v < hi."""
    return np.maximum(lo - v, v - hi)


def abdominal_cavity(r, depth):
    """Negative in the abdominal and pelvic cavity: below the diaphragm, above the pelvic
    floor, in front of the spine and deeper than the abdominal wall (reference frame)."""
    x, y, z = r.T
    a, yc, b = trunk_ref(z)
    back = spine_y(z) - 22.0 + 0.004 * x ** 2  # the retroperitoneum curves forward laterally
    return np.maximum.reduce([875.0 - z, z - diaphragm_z(x, y), back - y,
                              depth + 15.0, np.abs(x) - (a - 14.0)])


def _bowel_loops(visceral_fat):
    """Negative inside the bowel loops of the cavity: a smooth random field thresholded so that
    ``visceral_fat`` of the cavity is left to fat. Fixed seed: anatomy does not change with the
    scan's noise seed."""
    from scipy.special import ndtri

    rng = np.random.default_rng(2013)
    n = 12
    dirs = rng.normal(size=(n, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    waves = dirs * (2 * np.pi / 48.0)
    phases = rng.uniform(0, 2 * np.pi, n)
    sigma = np.sqrt(n / 2.0)
    threshold = sigma * ndtri(np.clip(visceral_fat, 1e-3, 1 - 1e-3))
    slope = 2 * np.pi / 48.0 * sigma / np.sqrt(3.0)

    def fn(r):
        f = np.cos(r @ waves.T + phases).sum(axis=1)
        return (threshold - f) / slope

    return fn


def _layer(depth, thickness):
    """Negative within ``thickness`` mm under the lean surface."""
    return np.maximum(depth, -depth - thickness)


# ============================================================================================
# spine
# ============================================================================================
def vertebra_table():
    """Vertebrae from L5 up to C1 with their z extent and sizes (reference frame)."""
    out, z = [], Z_S1_TOP
    for name, height, disc, hw, hd, canal in _VERTEBRAE:
        z0 = z + disc
        z1 = z0 + height
        zc = 0.5 * (z0 + z1)
        out.append(dict(name=name, z0=z0, z1=z1, zc=zc, hw=hw, hd=hd, canal=canal,
                        disc0=z, yc=float(spine_y(zc))))
        z = z1
    return out


def _canal_center(v):
    return v["yc"] - v["hd"] - v["canal"] - 1.5


def _vertebra(A, v):
    kind = v["name"][0]
    yc, zc, hw, hd, canal = v["yc"], v["zc"], v["hw"], v["hd"], v["canal"]
    ycan = _canal_center(v)
    r_t = {"L": 4.5, "T": 3.5, "C": 3.0}[kind]
    ring = canal + r_t
    phi = np.deg2rad(np.linspace(55, 305, 40))
    arch = np.column_stack([ring * np.sin(phi), ycan + ring * np.cos(phi), np.full(40, zc)])
    sp_len = {"L": 28.0, "T": 30.0, "C": 18.0 if v["name"] != "C7" else 28.0}[kind]
    sp_drop = {"L": 4.0, "T": 20.0, "C": 6.0}[kind]
    sp_r = {"L": 5.0, "T": 3.5, "C": 3.0}[kind]
    top = ycan - ring
    spinous = np.array([[0, top, zc], [0, top - sp_len, zc - sp_drop]])
    tp_len = {"L": 30.0 if v["name"] != "L5" else 24.0, "T": 16.0, "C": 12.0}[kind]
    tp_back = {"L": 2.0, "T": 12.0, "C": 0.0}[kind]
    base = np.array([ring * np.sin(np.deg2rad(115)), ycan + ring * np.cos(np.deg2rad(115))])
    parts = [sdf.SphereCloud.tube(arch, np.full(40, r_t)),
             sdf.SphereCloud.tube(spinous, [sp_r, sp_r * 0.8])]
    for sign in (1.0, -1.0):
        tp = np.array([[sign * base[0], base[1], zc],
                       [sign * (hw + tp_len), base[1] - tp_back, zc + 1.0]])
        parts.append(sdf.SphereCloud.tube(tp, [r_t + 0.5, r_t]))
    cloud = sdf.SphereCloud.join(*parts)
    half_h = 0.5 * (v["z1"] - v["z0"])

    def fn(r, depth, q):
        body = sdf.elliptic_cylinder(r, (0, yc, zc), (hw, hd), half_h, rounding=2.5)
        return sdf.smooth_union(body, cloud(r), 2.0)

    lo = np.array([-(hw + tp_len + 6), top - sp_len - 8, v["z0"] - sp_drop - 6])
    hi = np.array([hw + tp_len + 6, yc + hd + 4, v["z1"] + 4])
    return A._structure(f"vertebrae_{v['name']}", "bone", "bone", "midline", fn, lo, hi,
                        axial=True, cortex_mm=1.2)


def _discs(A, table):
    z0 = np.array([v["disc0"] for v in table])
    z1 = np.array([v["z0"] for v in table])
    hw = np.array([v["hw"] for v in table])
    hd = np.array([v["hd"] for v in table])
    yc = np.array([spine_y(0.5 * (a + b)) for a, b in zip(z0, z1)])
    zc = 0.5 * (z0 + z1)

    def fn(r, depth, q):
        i = np.clip(np.searchsorted(zc, r[:, 2]), 0, len(zc) - 1)
        best = np.full(len(r), 1e3)
        for j in (i - 1, i):
            j = np.clip(j, 0, len(zc) - 1)
            d_xy = np.hypot(r[:, 0] / hw[j], (r[:, 1] - yc[j]) / hd[j]) - 1.0
            d_xy *= np.minimum(hw[j], hd[j])
            d_z = np.abs(r[:, 2] - zc[j]) - 0.5 * (z1[j] - z0[j]) - 0.3
            best = np.minimum(best, np.maximum(d_xy, d_z))
        return best

    lo = np.array([-hw.max() - 2, yc.min() - hd.max() - 2, z0.min() - 2])
    hi = np.array([hw.max() + 2, yc.max() + hd.max() + 2, z1.max() + 2])
    return A._structure("intervertebral_discs", "cartilage", "disc", "midline", fn, lo, hi,
                        axial=True)


def _sacrum(A):
    ctrl = np.array([[0, 0, 977], [0, -20, 935], [0, -38, 893], [0, -46, 862], [0, -50, 846]])
    centre = sdf.smooth_polyline(ctrl, 40)
    u = np.linspace(0, 1, len(centre))
    half_w = np.interp(u, [0, 0.2, 0.5, 0.8, 1], [50, 46, 32, 14, 6])
    half_t = np.interp(u, [0, 0.25, 0.6, 1], [15, 11, 7, 4.5])

    def surface(s, t):
        i = np.clip((s * (len(centre) - 1)).astype(int), 0, len(centre) - 1)
        p = centre[i].copy()
        p[..., 0] += t * half_w[i]
        p[..., 1] -= 8.0 * t ** 2 * (1 - s)  # alae sweep back
        return p

    def thickness(s, t):
        i = np.clip((s * (len(centre) - 1)).astype(int), 0, len(centre) - 1)
        return half_t[i] * (1 - 0.35 * np.abs(t)) + 0.0 * t

    cloud = sdf.surface_cloud(surface, (0, 1), (-1, 1), thickness, step_mm=1.5)

    def fn(r, depth, q):
        return cloud(r)

    lo, hi = cloud.bounds
    return A._structure("sacrum", "bone", "bone", "midline", fn, lo, hi, axial=True,
                        cortex_mm=1.2)


def _spinal_canal(A, table):
    zc = np.array([v["zc"] for v in table])
    yc = np.array([_canal_center(v) for v in table])
    rc = np.array([v["canal"] for v in table])
    z = np.concatenate([[950.0, 975.0], zc, [zc[-1] + 12]])
    y = np.concatenate([[-32.0, -22.0], yc, [yc[-1]]])
    r = np.concatenate([[5.0, 7.0], rc, [rc[-1]]])
    canal = sdf.SphereCloud.tube(np.column_stack([np.zeros_like(z), y, z]), r, step_mm=1.0)
    top = zc[-1] + 40
    cord_z = np.linspace(1172.0, top, 80)
    cord_y = np.interp(cord_z, np.append(z, top), np.append(y, y[-1] + 12))
    cord_r = np.interp(cord_z, [1172, 1200, 1460, 1500, top], [3.0, 4.5, 4.5, 5.5, 7.0])
    cord = sdf.SphereCloud.tube(np.column_stack([np.zeros_like(cord_z), cord_y, cord_z]),
                                cord_r, step_mm=1.0)
    out = [A._structure("spinal_canal", "other", "csf", "midline", lambda r_, d, q: canal(r_),
                        *canal.bounds, axial=True),
           A._structure("spinal_cord", "other", "cord", "midline", lambda r_, d, q: cord(r_),
                        *cord.bounds, axial=True)]
    return out


# ============================================================================================
# thorax: ribs, sternum, costal cartilage, shoulder girdle
# ============================================================================================
_RIB_END = {1: 28, 2: 28, 3: 28, 4: 28, 5: 28, 6: 30, 7: 34, 8: 42, 9: 52, 10: 62, 11: 88,
            12: 108}
_RIB_DROP = {1: 22, 2: 42, 3: 60, 4: 75, 5: 85, 6: 92, 7: 98, 8: 100, 9: 95, 10: 85, 11: 55,
             12: 40}


def rib_curves(table):
    """Centre lines of the right ribs (reference frame), keyed by number."""
    by_name = {v["name"]: v for v in table}
    curves = {}
    for i in range(1, 13):
        v = by_name[f"T{i}"]
        z_head = v["z1"] - 3.0
        a_cage, b_cage = cage_ab(z_head)
        yrc = cage_center_y(z_head)
        alpha = np.deg2rad(np.linspace(158, _RIB_END[i], 60))
        frac = (alpha[0] - alpha) / (alpha[0] - alpha[-1])
        arc = np.column_stack([a_cage * np.sin(alpha), yrc + b_cage * np.cos(alpha),
                               z_head - 5 - _RIB_DROP[i] * frac ** 1.25])
        head = np.array([[v["hw"] + 3.0, v["yc"] - 3.0, z_head],
                         [v["hw"] + 15.0, v["yc"] - v["hd"] - 14.0, z_head - 2.0]])
        curves[i] = np.vstack([head, arc])
    return curves


def _ribs(A, table):
    out = []
    for i, curve in rib_curves(table).items():
        radius = 4.0 if i in (1, 11, 12) else 5.0
        for side, sign in SIDES:
            cloud = sdf.SphereCloud.tube(_mirror(curve, sign), np.full(len(curve), radius))
            out.append(A._structure(f"rib_{side}_{i}", "bone", "bone", side,
                                    (lambda c: lambda r, d, q: c(r))(cloud), *cloud.bounds,
                                    partner=f"rib_{_other(side)}_{i}", cortex_mm=1.0))
    return out


def _sternum_line(table):
    curves = rib_curves(table)
    ends = np.array([curves[i][-1] for i in range(1, 8)])
    z = ends[:, 2] + 6.0
    y = ends[:, 1] + 14.0
    top = [0.0, y[0] - 4.0, z[0] + 12.0]
    bottom = [0.0, y[-1] + 4.0, z[-1] - 32.0]
    return np.vstack([top, np.column_stack([np.zeros(7), y, z]), bottom])


def _sternum(A, table):
    line = sdf.smooth_polyline(_sternum_line(table), 40)
    u = np.linspace(0, 1, len(line))
    half_w = np.interp(u, [0, 0.15, 0.25, 0.8, 1.0], [26, 22, 14, 15, 6])

    def surface(s, t):
        i = np.clip((s * (len(line) - 1)).astype(int), 0, len(line) - 1)
        p = line[i].copy()
        p[..., 0] += t * half_w[i]
        return p

    cloud = sdf.surface_cloud(surface, (0, 1), (-1, 1),
                              lambda s, t: 6.0 - 2.0 * s, step_mm=1.5)
    return A._structure("sternum", "bone", "bone", "midline", lambda r, d, q: cloud(r),
                        *cloud.bounds, axial=True, cortex_mm=1.0)


def _costal_cartilages(A, table):
    curves = rib_curves(table)
    line = _sternum_line(table)
    tubes = []
    for sign in (1.0, -1.0):
        ends = {}
        for i in range(1, 11):
            start = curves[i][-1]
            if i <= 7:
                k = min(i, 7)
                target = np.array([10.0, line[k][1] - 4.0, line[k][2] + (0 if i < 6 else -6)])
                mid = 0.5 * (start + target) + np.array([0, 4.0, 4.0 + (i >= 5) * 8.0])
                path = np.vstack([start, mid, target])
            else:
                above = ends[i - 1]
                target = above[int(len(above) * 0.55)]
                path = np.vstack([start, 0.5 * (start + target) + [0, 3, 3], target])
            path = sdf.smooth_polyline(path, 16) if len(path) > 2 else path
            ends[i] = path
            tubes.append(sdf.SphereCloud.tube(_mirror(path, sign), np.full(len(path), 4.5)))
    cloud = sdf.SphereCloud.join(*tubes)
    return A._structure("costal_cartilages", "cartilage", "cartilage", "midline",
                        lambda r, d, q: cloud(r), *cloud.bounds)


def _rib_back_y(x, z):
    a_cage, b_cage = cage_ab(z)
    return cage_center_y(z) - b_cage * np.sqrt(np.clip(1 - (x / a_cage) ** 2, 0.05, 1))


def _shoulder_girdle(A, table):
    out = []
    top = _sternum_line(table)[0]
    for side, sign in SIDES:
        clav = sdf.smooth_polyline(_mirror([[20, top[1] + 2, top[2] + 6],
                                            [80, top[1] + 12, top[2] + 16],
                                            [150, SHOULDER[1] - 8, SHOULDER[2] + 26]], sign), 30)
        cloud = sdf.SphereCloud.tube(clav, np.linspace(7.0, 5.5, len(clav)))
        out.append(A._structure(f"clavicula_{side}", "bone", "bone", side,
                                (lambda c: lambda r, d, q: c(r))(cloud), *cloud.bounds,
                                partner=f"clavicula_{_other(side)}", cortex_mm=1.2))
        sa = np.array([62.0, _rib_back_y(62.0, 1428.0) - 12.0, 1428.0])
        ia = np.array([88.0, _rib_back_y(88.0, 1290.0) - 12.0, 1290.0])
        gl = np.array([148.0, SHOULDER[1] - 16.0, 1412.0])

        def plate(s, t, sa=sa, ia=ia, gl=gl, sign=sign):
            p = sa + s[..., None] * ((1 - t[..., None]) * (ia - sa) + t[..., None] * (gl - sa))
            return _mirror(p, sign)

        blade = sdf.surface_cloud(plate, (0, 1), (0, 1),
                                  lambda s, t: 2.5 + 6.0 * (s * t) ** 4, step_mm=1.5)
        spine = sdf.SphereCloud.tube(_mirror([[66, sa[1] - 6, 1405], [120, gl[1] - 14, 1425],
                                              [160, SHOULDER[1] - 16, 1444]], sign),
                                     [3.5, 5.0, 6.0])
        cloud = sdf.SphereCloud.join(blade, spine)
        out.append(A._structure(f"scapula_{side}", "bone", "bone", side,
                                (lambda c: lambda r, d, q: c(r))(cloud), *cloud.bounds,
                                partner=f"scapula_{_other(side)}", cortex_mm=1.0))
    return out


# ============================================================================================
# pelvis and limbs
# ============================================================================================
def _hip_bone(A, side, sign):
    crest = sdf.smooth_polyline([[38, -38, 990], [75, -42, 1024], [115, -16, 1040],
                                 [134, 20, 1030], [118, 62, 996]], 50)
    lower = sdf.smooth_polyline([[44, -26, 942], [66, -16, 936], [82, 22, 944],
                                 [94, 40, 947], [100, 55, 950]], 50)

    def wing(s, t):
        i = np.clip((s * 49).astype(int), 0, 49)
        p = (1 - t[..., None]) * crest[i] + t[..., None] * lower[i]
        p[..., 0] += 9.0 * np.sin(np.pi * t) * np.sin(np.pi * s)
        return p

    ilium = sdf.surface_cloud(wing, (0, 1), (0, 1), lambda s, t: 3.5 + 2.5 * (1 - t) ** 4
                              + 5.0 * t ** 3, step_mm=1.5)
    rami = sdf.SphereCloud.join(
        sdf.SphereCloud.tube([[80, 60, 920], [48, 84, 906], [7, 94, 892]], [9, 8, 9]),
        sdf.SphereCloud.tube([[7, 90, 874], [34, 70, 852], [58, 22, 846], [80, 16, 884]],
                             [8, 8, 13, 11]))
    open_dir = np.array([1.0, 0.45, -0.6])
    open_dir /= np.linalg.norm(open_dir)

    def fn_right(r, depth, q):
        acet = sdf.subtract(sdf.intersect(sdf.sphere(r, HIP, 37.0),
                                          sdf.plane(r, HIP + 6 * open_dir, open_dir)),
                            sdf.sphere(r, HIP, 26.5))
        return sdf.smooth_union(sdf.smooth_union(ilium(r), acet, 4.0), rami(r), 4.0)

    def fn(r, depth, q):
        return fn_right(_mirror(r, sign), depth, q)

    lo_r = np.minimum(ilium.bounds[0], rami.bounds[0])
    hi_r = np.maximum(ilium.bounds[1], rami.bounds[1])
    lo_r = np.minimum(lo_r, HIP - 40)
    hi_r = np.maximum(hi_r, HIP + 40)
    lo = _mirror(lo_r, sign)
    hi = _mirror(hi_r, sign)
    return A._structure(f"hip_{side}", "bone", "bone", side, fn, np.minimum(lo, hi),
                        np.maximum(lo, hi), partner=f"hip_{_other(side)}", cortex_mm=1.5)


def _leg_bones(A, side, sign):
    hip, knee, ankle = (_mirror(p, sign) for p in (HIP, KNEE, ANKLE))
    m = np.array([sign, 1.0, 1.0])
    shaft_top = hip + m * [40, -2, -45]
    shaft_bottom = knee + m * [0, -5, 30]

    def femur(r, depth, q):
        d = sdf.sphere(r, hip, 24.0)
        d = sdf.smooth_union(d, sdf.capsule(r, hip, hip + m * [40, -5, -18], 15.0), 5.0)
        d = sdf.smooth_union(d, sdf.ellipsoid(r, hip + m * [50, -8, -8], [14, 18, 24]), 6.0)
        d = sdf.smooth_union(d, sdf.capsule(r, shaft_top, shaft_bottom, 14.0, 13.0), 8.0)
        d = sdf.smooth_union(d, sdf.sphere(r, hip + m * [22, -14, -58], 9.0), 5.0)
        return sdf.smooth_union(d, sdf.ellipsoid(r, knee + m * [0, -8, 14], [40, 30, 24]), 10.0)

    def patella(r, depth, q):
        return sdf.ellipsoid(r, knee + [0, 42, 18], [22, 10, 24])

    def tibia(r, depth, q):
        d = sdf.ellipsoid(r, knee + [0, -3, -20], [38, 30, 14])
        d = sdf.smooth_union(d, sdf.capsule(r, knee + [0, 0, -30], ankle + [0, 0, 25], 14, 11),
                             10.0)
        return sdf.smooth_union(d, sdf.ellipsoid(r, ankle + m * [-6, 0, 10], [24, 20, 16]), 6.0)

    def fibula(r, depth, q):
        d = sdf.capsule(r, knee + m * [30, -15, -35], ankle + m * [26, -12, 2], 7.0, 6.0)
        return sdf.smooth_union(d, sdf.sphere(r, knee + m * [30, -15, -35], 10.0), 4.0)

    def foot(r, depth, q):
        d = sdf.ellipsoid(r, ankle + [0, 48, -46], [28, 92, 18])
        return sdf.smooth_union(d, sdf.ellipsoid(r, ankle + [0, -14, -52], [18, 34, 20]), 6.0)

    def box(*pts, pad=30.0):
        pts = np.array(pts)
        return pts.min(0) - pad, pts.max(0) + pad

    opp = _other(side)
    return [
        A._structure(f"femur_{side}", "bone", "bone", side, femur,
                     *box(hip + m * [60, 0, 0], knee, hip - m * [30, 0, 0], pad=45),
                     partner=f"femur_{opp}", cortex_mm=2.5),
        A._structure(f"patella_{side}", "bone", "bone", side, patella,
                     *box(knee + [0, 42, 18], pad=26), partner=f"patella_{opp}", cortex_mm=1.0),
        A._structure(f"tibia_{side}", "bone", "bone", side, tibia, *box(knee, ankle, pad=40),
                     partner=f"tibia_{opp}", cortex_mm=2.0),
        A._structure(f"fibula_{side}", "bone", "bone", side, fibula,
                     *box(knee + m * [30, -15, -35], ankle + m * [26, -12, 2], pad=14),
                     partner=f"fibula_{opp}", cortex_mm=1.5),
        A._structure(f"foot_bones_{side}", "bone", "bone", side, foot,
                     *box(ankle + [0, 48, -46], ankle + [0, -14, -52], pad=95),
                     partner=f"foot_bones_{opp}", cortex_mm=1.0),
    ]


def _arm_bones(A, side, sign):
    j = A.joints
    sh, el, wr, hand = (A.to_ref(j[f"{k}_{side}"][None])[0]
                        for k in ("shoulder", "elbow", "wrist", "hand"))
    up = (el - sh) / np.linalg.norm(el - sh)
    fore = (wr - el) / np.linalg.norm(wr - el)
    lateral = np.cross(fore, [0.0, 1.0, 0.0])
    lateral /= np.linalg.norm(lateral)

    def humerus(r, depth, q):
        d = sdf.sphere(r, sh, 23.0)
        d = sdf.smooth_union(d, sdf.capsule(r, sh + up * 28, el - up * 18, 12.0, 10.5), 8.0)
        return sdf.smooth_union(d, sdf.ellipsoid(r, el, [30, 16, 14]), 8.0)

    def radius(r, depth, q):
        return sdf.capsule(r, el + fore * 14 + lateral * 11, wr + lateral * 12, 6.5, 8.0)

    def ulna(r, depth, q):
        return sdf.capsule(r, el - up * 4 - lateral * 9, wr - lateral * 10, 8.0, 5.5)

    def hand_bones(r, depth, q):
        return sdf.capsule(r, wr + fore * 14, hand + fore * 35, 12.0, 11.0)

    def box(*pts, pad=30.0):
        pts = np.array(pts)
        return pts.min(0) - pad, pts.max(0) + pad

    opp = _other(side)
    return [
        A._structure(f"humerus_{side}", "bone", "bone", side, humerus, *box(sh, el, pad=35),
                     partner=f"humerus_{opp}", cortex_mm=2.0),
        A._structure(f"radius_{side}", "bone", "bone", side, radius, *box(el, wr, pad=22),
                     partner=f"radius_{opp}", cortex_mm=1.5),
        A._structure(f"ulna_{side}", "bone", "bone", side, ulna, *box(el, wr, pad=22),
                     partner=f"ulna_{opp}", cortex_mm=1.5),
        A._structure(f"hand_bones_{side}", "bone", "bone", side, hand_bones,
                     *box(wr, hand + fore * 35, pad=18), partner=f"hand_bones_{opp}",
                     cortex_mm=1.0),
    ]


def _skull(A):
    centre = np.array([0.0, float(spine_y(1560.0)) + 30.0, 1635.0])
    outer = np.array([70.0, 90.0, 102.0])

    def skull(r, depth, q):
        shell = sdf.subtract(sdf.ellipsoid(r, centre, outer),
                             sdf.ellipsoid(r, centre, outer - 6.5))
        return shell

    jaw = sdf.smooth_polyline([[48, centre[1] - 12, 1592], [46, centre[1] + 38, 1552],
                               [0, centre[1] + 86, 1540], [-46, centre[1] + 38, 1552],
                               [-48, centre[1] - 12, 1592]], 60)
    mandible = sdf.SphereCloud.tube(jaw, np.full(len(jaw), 7.0))

    def brain(r, depth, q):
        return sdf.ellipsoid(r, centre + [0, 0, 4], outer - 9.0)

    return [
        A._structure("skull", "bone", "bone", "midline", skull, centre - outer, centre + outer,
                     axial=True, cortex_mm=2.0),
        A._structure("mandible", "bone", "bone", "midline", lambda r, d, q: mandible(r),
                     *mandible.bounds, axial=True, cortex_mm=1.5),
        A._structure("brain", "organ", "brain", "midline", brain, centre - outer,
                     centre + outer),
    ]


# ============================================================================================
# muscles
# ============================================================================================
def _muscles(A, table):
    out = []
    p = A.params
    lumbar = [v for v in table if v["name"][0] in "LT"]
    y_of = {v["name"]: v["yc"] for v in table}
    z_of = {v["name"]: v["zc"] for v in table}

    # --- limbs: compartments of the lean envelope around the long bones ----------------------
    for side, sign in SIDES:
        hip, knee, ankle = (_mirror(x, sign) for x in (HIP, KNEE, ANKLE))
        m = np.array([sign, 1.0, 1.0])
        axis_top = hip + m * [40, -2, -45]
        axis_bottom = knee + m * [0, -5, 30]
        part = f"thigh_{side}"

        def thigh_region(r, depth, q, part=part):
            return np.maximum.reduce([depth, A.lean_part(part, q),
                                      _slab(r[:, 2], KNEE[2] + 28, HIP[2] - 48)])

        def compartment(lo_deg, hi_deg, sign=sign, a=axis_top, b=axis_bottom,
                        region=thigh_region):
            ab = b - a

            def fn(r, depth, q):
                t = np.clip(((r - a) @ ab) / (ab @ ab), 0, 1)
                rel = r - (a + t[:, None] * ab)
                psi = np.degrees(np.arctan2(sign * rel[:, 0], rel[:, 1]))  # 0 ant., 90 lat.
                lo, hi = lo_deg, hi_deg
                inside = np.where(hi > lo, np.maximum(lo - psi, psi - hi),
                                  np.minimum(np.maximum(lo - psi, psi - 180.0),
                                             np.maximum(-180.0 - psi, psi - hi)))
                radial = np.linalg.norm(rel, axis=1)
                return np.maximum(region(r, depth, q), inside * np.pi / 180 * radial + 1.0)

            return fn

        lo = np.minimum(hip, knee) - [95, 95, 0]
        hi = np.maximum(hip, knee) + [95, 95, 0]
        for name, a_deg, b_deg in (("quadriceps_femoris", -45.0, 118.0),
                                   ("thigh_adductors", -150.0, -45.0),
                                   ("hamstrings", 118.0, -150.0)):
            out.append(A._structure(f"{name}_{side}", "muscle", "muscle", side,
                                    compartment(a_deg, b_deg), lo, hi,
                                    partner=f"{name}_{_other(side)}"))
        shank = f"shank_{side}"

        def lower_leg(r, depth, q, shank=shank):
            return np.maximum.reduce([depth + 1.0, A.lean_part(shank, q),
                                      _slab(r[:, 2], ANKLE[2] + 30, KNEE[2] - 30)])

        out.append(A._structure(f"lower_leg_muscles_{side}", "muscle", "muscle", side,
                                lower_leg, np.minimum(knee, ankle) - 80,
                                np.maximum(knee, ankle) + 80,
                                partner=f"lower_leg_muscles_{_other(side)}"))
        if p.arms:
            j = A.joints
            sh, el, wr = (A.to_ref(j[f"{k}_{side}"][None])[0]
                          for k in ("shoulder", "elbow", "wrist"))
            arm = f"arm_{side}"

            def upper(r, depth, q, sh=sh, el=el, arm=arm):
                ax = (el - sh) / np.linalg.norm(el - sh)
                t = (r - sh) @ ax
                return np.maximum.reduce([depth + 1.0, A.lean_part(arm, q),
                                          _slab(t, 55.0, np.linalg.norm(el - sh) - 25.0)])

            def forearm(r, depth, q, el=el, wr=wr, arm=arm):
                ax = (wr - el) / np.linalg.norm(wr - el)
                t = (r - el) @ ax
                return np.maximum.reduce([depth + 1.0, A.lean_part(arm, q),
                                          _slab(t, 25.0, np.linalg.norm(wr - el) - 15.0)])

            for name, fn, pts in (("upper_arm_muscles", upper, (sh, el)),
                                  ("forearm_muscles", forearm, (el, wr))):
                pts = np.array(pts)
                out.append(A._structure(f"{name}_{side}", "muscle", "muscle", side, fn,
                                        pts.min(0) - 60, pts.max(0) + 60,
                                        partner=f"{name}_{_other(side)}"))

            def deltoid(r, depth, q, sh=sh):
                return np.maximum(_layer(depth, 16.0), sdf.sphere(r, sh + [0, 0, 6], 62.0))

            out.append(A._structure(f"deltoid_{side}", "muscle", "muscle", side, deltoid,
                                    sh - 70, sh + 70, partner=f"deltoid_{_other(side)}"))

    # --- neck ---------------------------------------------------------------------------------
    def neck(r, depth, q):
        return np.maximum.reduce([depth + 1.0, A.lean_part("neck", q),
                                  _slab(r[:, 2], 1462.0, 1560.0)])

    out.append(A._structure("neck_muscles", "muscle", "muscle", "midline", neck,
                            [-80, -80, 1440], [80, 110, 1580], axial=True))

    # --- thoracic wall: intercostal and serratus, between the pleura and the fascia ------------
    def thoracic_wall(r, depth, q):
        a_cage, b_cage = cage_ab(r[:, 2])
        ell = np.hypot(r[:, 0] / (a_cage - 9), (r[:, 1] - cage_center_y(r[:, 2])) / (b_cage - 9))
        return np.maximum.reduce([depth + 1.0, (1.0 - ell) * 60.0,
                                  _slab(r[:, 2], 1185.0, 1450.0)])

    out.append(A._structure("intercostal_muscles", "muscle", "muscle", "midline", thoracic_wall,
                            [-180, -140, 1150], [180, 160, 1480]))

    for side, sign in SIDES:
        opp = _other(side)

        # gluteus maximus: thick layer over the buttock
        def gmax(r, depth, q, sign=sign):
            return np.maximum.reduce([_layer(depth, 36.0), _slab(r[:, 2], 842.0, 1005.0),
                                      r[:, 1] - (HIP[1] - 28.0), 14.0 - sign * r[:, 0]])

        out.append(A._structure(f"gluteus_maximus_{side}", "muscle", "muscle", side, gmax,
                                _mirror([10, -160, 820], sign), _mirror([200, HIP[1], 1020], sign),
                                partner=f"gluteus_maximus_{opp}"))
        # gluteus medius: on the outer face of the ilium
        crest = sdf.smooth_polyline([[60, -40, 1012], [110, -22, 1030], [128, 15, 1018]], 20)
        lower = sdf.smooth_polyline([[82, -20, 950], [110, 0, 940], [125, 20, 945]], 20)

        def gmed_surface(s, t, crest=crest, lower=lower, sign=sign):
            i = np.clip((s * 19).astype(int), 0, 19)
            pts = (1 - t[..., None]) * crest[i] + t[..., None] * lower[i]
            pts[..., 0] += 14.0
            return _mirror(pts, sign)

        gmed = sdf.surface_cloud(gmed_surface, (0, 1), (0, 1), lambda s, t: 11.0 + 0 * s,
                                 step_mm=2.5)

        def gmed_fn(r, depth, q, c=gmed):
            return np.maximum(c(r), depth + 2.0)

        out.append(A._structure(f"gluteus_medius_{side}", "muscle", "muscle", side, gmed_fn,
                                *gmed.bounds, partner=f"gluteus_medius_{opp}"))

        # abdominal wall
        def obliques(r, depth, q, sign=sign):
            theta = np.degrees(trunk_angle(r)) * sign
            return np.maximum.reduce([_layer(depth, 13.0), _slab(r[:, 2], 1000.0, 1215.0),
                                      _slab(theta, 32.0, 128.0) * 1.5])

        def rectus(r, depth, q, sign=sign):
            x = r[:, 0] * sign
            a, yc, b = trunk_ref(r[:, 2])
            return np.maximum.reduce([_layer(depth, 11.0), _slab(r[:, 2], 900.0, 1262.0),
                                      _slab(x, 6.0, 62.0), yc + 0.3 * b - r[:, 1]])

        box = ([-200, -160, 880], [200, 180, 1280])
        out.append(A._structure(f"abdominal_obliques_{side}", "muscle", "muscle", side,
                                obliques, *box, partner=f"abdominal_obliques_{opp}"))
        out.append(A._structure(f"rectus_abdominis_{side}", "muscle", "muscle", side, rectus,
                                *box, partner=f"rectus_abdominis_{opp}"))

        # back: erector spinae + multifidus ("autochthon"), quadratus lumborum, psoas
        zs = np.linspace(950.0, 1480.0, 60)
        radius = np.interp(zs, [950, 1000, 1090, 1180, 1300, 1420, 1480],
                           [16, 24, 29, 25, 19, 15, 11])
        xs = np.interp(zs, [950, 1090, 1300, 1480], [28, 34, 27, 22]) * sign
        ys = spine_y(zs) - np.interp(zs, [950, 1090, 1300, 1480], [38, 56, 46, 40])
        ys = np.where(zs < 990, ys + (990 - zs) * 0.15, ys)
        column = sdf.SphereCloud.tube(np.column_stack([xs, ys, zs]), radius)

        def autochthon(r, depth, q, c=column):
            return np.maximum(c(r), depth + 2.0)

        out.append(A._structure(f"autochthon_{side}", "muscle", "muscle", side, autochthon,
                                *column.bounds, partner=f"autochthon_{opp}"))
        ql = sdf.SphereCloud.tube(_mirror([[58, y_of["T12"] - 14, 1190],
                                           [70, y_of["L3"] - 16, 1090],
                                           [80, y_of["L5"] - 22, 1040]], sign), [9, 15, 12])
        out.append(A._structure(f"quadratus_lumborum_{side}", "muscle", "muscle", side,
                                (lambda c: lambda r, d, q: c(r))(ql), *ql.bounds,
                                partner=f"quadratus_lumborum_{opp}"))
        hip = _mirror(HIP, sign)
        psoas_path = [[sign * 30, y_of["L1"] + 2, z_of["L1"]],
                      [sign * 40, y_of["L3"] + 8, z_of["L3"]],
                      [sign * 50, y_of["L5"] + 16, z_of["L5"]],
                      [sign * 62, 40.0, 950.0],
                      [sign * 74, hip[1] + 34, hip[2] + 5],
                      [sign * 92, hip[1] + 10, hip[2] - 50]]
        psoas = sdf.SphereCloud.tube(sdf.smooth_polyline(psoas_path, 40),
                                     np.interp(np.linspace(0, 1, 40),
                                               [0, 0.2, 0.45, 0.65, 0.85, 1],
                                               [7, 15, 21, 20, 16, 10]))
        iliacus = sdf.SphereCloud.tube(_mirror([[75, -10, 1010], [95, 20, 985],
                                                [80, 48, 945]], sign), [10, 14, 12])
        ilio = sdf.SphereCloud.join(psoas, iliacus)
        out.append(A._structure(f"iliopsoas_{side}", "muscle", "muscle", side,
                                (lambda c: lambda r, d, q: c(r))(ilio), *ilio.bounds,
                                partner=f"iliopsoas_{opp}"))

        # superficial chest and back layers
        def pectoralis(r, depth, q, sign=sign):
            x = r[:, 0] * sign
            a, yc, b = trunk_ref(r[:, 2])
            return np.maximum.reduce([_layer(depth, 15.0), _slab(r[:, 2], 1300.0, 1432.0),
                                      _slab(x, 16.0, 150.0), yc + 0.25 * b - r[:, 1]])

        def trapezius(r, depth, q, sign=sign):
            x = r[:, 0] * sign
            return np.maximum.reduce([_layer(depth, 8.0), _slab(r[:, 2], 1270.0, 1500.0),
                                      _slab(x, 2.0, 150.0 - (1500.0 - r[:, 2]) * 0.35),
                                      r[:, 1] - (spine_y(r[:, 2]) - 35.0)])

        def latissimus(r, depth, q, sign=sign):
            theta = np.degrees(trunk_angle(r)) * sign
            return np.maximum.reduce([_layer(depth, 8.0), _slab(r[:, 2], 1090.0, 1330.0),
                                      _slab(theta, 118.0, 165.0)])

        for name, fn, box in (("pectoralis_major", pectoralis, ([-180, 0, 1280],
                                                                 [180, 180, 1460])),
                              ("trapezius", trapezius, ([-180, -180, 1250], [180, 40, 1520])),
                              ("latissimus_dorsi", latissimus, ([-200, -180, 1070],
                                                                [200, 80, 1350]))):
            out.append(A._structure(f"{name}_{side}", "muscle", "muscle", side, fn, *box,
                                    partner=f"{name}_{opp}"))

    def diaphragm(r, depth, q):
        a_cage, b_cage = cage_ab(r[:, 2])
        ell = np.hypot(r[:, 0] / (a_cage - 6), (r[:, 1] - cage_center_y(r[:, 2])) / (b_cage - 6))
        return np.maximum.reduce([np.abs(r[:, 2] - diaphragm_z(r[:, 0], r[:, 1])) - 2.5,
                                  (ell - 1.0) * 60.0, depth + 4.0])

    out.append(A._structure("diaphragm", "muscle", "muscle", "midline", diaphragm,
                            [-140, -110, 1140], [140, 150, 1285], axial=True))
    del lumbar
    return out


# ============================================================================================
# organs and vessels
# ============================================================================================
def _organs(A, table):
    out = []
    y_of = {v["name"]: v["yc"] for v in table}
    z_of = {v["name"]: v["zc"] for v in table}

    def below_diaphragm(r, margin=3.0):
        return r[:, 2] - diaphragm_z(r[:, 0], r[:, 1]) + margin

    def add(name, tissue, fn, lo, hi, side="midline", partner=None, tissue_class="organ"):
        out.append(A._structure(name, tissue_class, tissue, side, fn, lo, hi, partner=partner))

    # abdomen: bowel loops fill the cavity but for its visceral fat
    loops = _bowel_loops(A.params.visceral_fat)
    def small_bowel(r, d, q):
        phi = abdominal_cavity(r, d)
        near = np.flatnonzero(phi < 8.0)
        phi[near] = np.maximum(phi[near], loops(r[near]))
        return phi

    add("small_bowel", "bowel", small_bowel, [-150, -40, 870], [150, 150, 1280])
    colon_path = sdf.smooth_polyline([[78, 30, 985], [88, 40, 1060], [86, 55, 1150],
                                      [50, 88, 1168], [-30, 92, 1172], [-88, 50, 1190],
                                      [-92, 30, 1110], [-86, 28, 1010], [-50, 36, 975],
                                      [-18, 10, 950], [0, -30, 905], [0, -30, 870]], 120)
    colon_r = np.interp(np.linspace(0, 1, 120), [0, 0.1, 0.5, 0.8, 0.9, 1],
                        [26, 23, 20, 18, 16, 15])
    colon = sdf.SphereCloud.tube(colon_path, colon_r)
    add("colon", "bowel", lambda r, d, q: colon(r), *colon.bounds)
    bladder_c = np.array([0.0, HIP[1] + 44.0, 905.0])
    add("urinary_bladder", "urine", lambda r, d, q: sdf.ellipsoid(r, bladder_c, [42, 33, 30]),
        bladder_c - 45, bladder_c + 45)
    for side, sign in SIDES:
        z_k = 1112.0 if side == "right" else 1132.0
        c = np.array([62.0 * sign, y_of["L1"] + 2.0, z_k])
        rot = sdf.rotation(0.0, -12.0 * sign, 22.0 * sign)
        add(f"kidney_{side}", "kidney",
            (lambda c, rot: lambda r, d, q: sdf.ellipsoid(r, c, [27, 23, 54], rot))(c, rot),
            c - 60, c + 60, side=side, partner=f"kidney_{_other(side)}")
    spleen_c = np.array([-92.0, y_of["T11"] + 22.0, 1205.0])
    add("spleen", "spleen",
        lambda r, d, q: np.maximum(sdf.ellipsoid(r, spleen_c, [26, 52, 55],
                                                 sdf.rotation(0, 0, -38)), below_diaphragm(r)),
        spleen_c - 60, spleen_c + 60)
    stomach_c = np.array([-52.0, 62.0, 1192.0])
    add("stomach", "stomach",
        lambda r, d, q: np.maximum(sdf.ellipsoid(r, stomach_c, [42, 34, 60],
                                                 sdf.rotation(0, 32, 0)), below_diaphragm(r)),
        stomach_c - 65, stomach_c + 65)
    liver_c = np.array([38.0, 36.0, 1188.0])
    left_lobe_c = np.array([-28.0, 80.0, 1210.0])

    def liver(r, d, q):
        right = sdf.ellipsoid(r, liver_c, [88, 84, 78])
        left = sdf.ellipsoid(r, left_lobe_c, [52, 30, 34])
        shape = sdf.smooth_union(right, left, 18.0)
        return np.maximum.reduce([shape, below_diaphragm(r, 4.0), d + 10.0])

    add("liver", "liver", liver, [-90, -60, 1100], [135, 125, 1280])

    # thorax
    heart_c = np.array([-22.0, 58.0, 1292.0])
    heart_rot = sdf.rotation(-15.0, 25.0, -30.0)

    def heart(r, d, q):
        return np.maximum(sdf.ellipsoid(r, heart_c, [58, 46, 62], heart_rot),
                          -below_diaphragm(r, -6.0))

    add("heart", "heart", heart, heart_c - 75, heart_c + 75)
    trachea_path = np.array([[0, 42, 1570], [0, 30, 1470], [0, 20, 1395], [0, 16, 1372]])
    bronchi = [np.array([[0, 16, 1372], [sign * 30, 12, 1350], [sign * 50, 8, 1335]])
               for sign in (1.0, -1.0)]
    airway = sdf.SphereCloud.join(sdf.SphereCloud.tube(trachea_path, [9, 9, 9, 8]),
                                  *(sdf.SphereCloud.tube(b, [7, 6, 4.5]) for b in bronchi))
    add("trachea", "air", lambda r, d, q: airway(r), *airway.bounds)
    esophagus = sdf.SphereCloud.tube(sdf.smooth_polyline(
        [[0, 28, 1560], [0, 18, 1450], [4, 8, 1350], [-10, 14, 1250], [-38, 40, 1215]], 40),
        np.full(40, 7.5))
    add("esophagus", "bowel", lambda r, d, q: esophagus(r), *esophagus.bounds)
    aorta = sdf.SphereCloud.tube(sdf.smooth_polyline(
        [[-8, 62, 1318], [2, 52, 1372], [-8, 28, 1398], [-22, 8, 1380],
         [-24, y_of["T8"] + 24, z_of["T8"]], [-20, y_of["T12"] + 26, z_of["T12"]],
         [-14, y_of["L3"] + 30, z_of["L3"]], [-10, y_of["L4"] + 30, z_of["L4"]]], 80),
        np.interp(np.linspace(0, 1, 80), [0, 0.3, 0.5, 1], [15, 13, 12, 10]))
    add("aorta", "blood", lambda r, d, q: aorta(r), *aorta.bounds, tissue_class="vessel")
    ivc = sdf.SphereCloud.tube(sdf.smooth_polyline(
        [[16, y_of["L4"] + 26, z_of["L4"]], [22, y_of["L1"] + 30, z_of["L1"]],
         [28, 46, 1240], [22, 52, 1268]], 40), np.full(40, 11.0))
    add("inferior_vena_cava", "blood", lambda r, d, q: ivc(r), *ivc.bounds,
        tissue_class="vessel")

    mediastinum_parts = (heart_c, heart_rot)

    for side, sign in SIDES:
        def lung(r, d, q, sign=sign):
            a_cage, b_cage = cage_ab(r[:, 2])
            ell = np.hypot(r[:, 0] / (a_cage - 11.0),
                           (r[:, 1] - cage_center_y(r[:, 2])) / (b_cage - 11.0))
            cavity = (ell - 1.0) * 50.0
            apex = r[:, 2] - 1462.0
            floor = diaphragm_z(r[:, 0], r[:, 1]) + 3.5 - r[:, 2]
            medial = 14.0 - sign * r[:, 0]
            c, rot = mediastinum_parts
            heart_clear = -(sdf.ellipsoid(r, c, [58, 46, 62], rot) - 6.0)
            spine_clear = -(sdf.capsule(r, [0, spine_y(1160.0) - 5, 1160],
                                        [0, spine_y(1460.0) - 5, 1460], 30.0))
            middle = -sdf.capsule(r, [0, 30, 1240], [0, 30, 1470], 26.0)
            return sdf.smooth_intersect(
                np.maximum.reduce([cavity, apex, floor, medial, heart_clear, spine_clear,
                                   middle]), d + 12.0, 3.0)

        out.append(A._structure(f"lung_{side}", "organ", "lung", side, lung,
                                _mirror([0, -120, 1140], sign), _mirror([150, 140, 1475], sign),
                                partner=f"lung_{_other(side)}"))
    return out


def build_structures(A) -> list:
    """All structures of the subject, in painting order, with label ids assigned."""
    table = vertebra_table()
    muscles = _muscles(A, table)
    organs = _organs(A, table)
    other = [_discs(A, table), _costal_cartilages(A, table), *_spinal_canal(A, table)]
    bones = [_vertebra(A, v) for v in table] + [_sacrum(A)] + _ribs(A, table) + \
        [_sternum(A, table)] + _shoulder_girdle(A, table)
    for side, sign in SIDES:
        bones.append(_hip_bone(A, side, sign))
        bones += _leg_bones(A, side, sign)
        if A.params.arms:
            bones += _arm_bones(A, side, sign)
    skull = _skull(A)
    bones += skull[:2]
    organs.append(skull[2])
    ordered = muscles + organs + other + bones
    from dataclasses import replace

    first = {"muscle": 10, "organ": 100, "vessel": 100, "cartilage": 150, "other": 150,
             "bone": 200}
    counters = {}
    out = []
    for st in ordered:
        group = first[st.tissue_class]
        key = "organ" if st.tissue_class == "vessel" else (
            "other" if st.tissue_class == "cartilage" else st.tissue_class)
        counters[key] = counters.get(key, group) + 1
        out.append(replace(st, label=counters[key] - 1))
    return out
