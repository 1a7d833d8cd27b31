"""The phantom's anatomy: a lean envelope, a skeleton, muscles and organs, all implicit.

Body frame (mm): +x towards the subject's right, +y anterior, +z superior, z = 0 at the soles,
y = 0 at the centre of the first sacral vertebra (S1), x = 0 on the midsagittal plane. Every
structure is written for a reference man of 1750 mm (the "reference frame") and mapped to the
subject's size: the skeleton and organs scale with height and ``frame`` only (rule R3: fat does not
change bones); the lean (muscle) envelope also scales with ``girth`` and ``depth``; fat is added
outside it (:mod:`._body`).

Numbers are adult anthropometry rounded to what a phantom needs; names follow TotalSegmentator
where it has the structure.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import cached_property

import numpy as np

from . import _sdf as sdf
from ._frame import (
    _TRUNK_FN,
    ANKLE,
    HIP,
    KNEE,
    REF_HEIGHT,
    SHOULDER,
    Z_TRUNK_BOTTOM,
    Z_TRUNK_TOP,
    Array,
    Structure,
    spine_y,
)
from ._params import PhantomParams
from ._structures import build_structures


# ============================================================================================
# The anatomy of one subject
# ============================================================================================
class Anatomy:
    """The implicit anatomy of one subject, in the body frame (mm)."""

    def __init__(self, params: PhantomParams):
        self.params = params
        self.s = params.height_mm / REF_HEIGHT
        self.bone_scale = np.array([self.s * params.frame, self.s * params.frame, self.s])

    # ---- reference <-> body mapping (skeleton and organs) ----------------------------------
    def _side_factor(self, x):
        return 1.0 + 0.5 * self.params.asymmetry * np.tanh(np.asarray(x) / 20.0)

    def to_ref(self, q: Array) -> Array:
        r = q / self.bone_scale
        r[:, 0] /= self._side_factor(r[:, 0])
        return r

    def to_body(self, r: Array) -> Array:
        r = np.array(r, dtype=float, copy=True).reshape(-1, 3)
        r[:, 0] *= self._side_factor(r[:, 0])
        return r * self.bone_scale

    @property
    def length_scale(self) -> float:
        """Factor turning reference-frame distances into body-frame millimetres."""
        return float(self.s * (2 * self.params.frame + 1) / 3)

    def _structure(self, name, tissue_class, tissue, side, fn_ref, lo_ref, hi_ref, *,
                   partner=None, axial=False, cortex_mm=0.0, pad=4.0) -> Structure:
        scale = self.length_scale

        def fn(q, depth):
            return scale * fn_ref(self.to_ref(q), depth, q)

        lo_ref, hi_ref = np.asarray(lo_ref, float), np.asarray(hi_ref, float)
        lo_ref, hi_ref = np.minimum(lo_ref, hi_ref) - pad, np.maximum(lo_ref, hi_ref) + pad
        corners = np.array(np.meshgrid(*zip(lo_ref, hi_ref), indexing="ij")).reshape(3, -1).T
        body = self.to_body(corners)
        return Structure(name, tissue_class, tissue, side, body.min(0), body.max(0), fn,
                         partner=partner, axial=axial, cortex_mm=cortex_mm)

    # ---- the lean (muscle) envelope --------------------------------------------------------
    def trunk_profile(self, z_body):
        """Half-width, centre y, half-depth and exponent of the lean trunk at body heights."""
        p = self.params
        z = z_body / self.s
        a = _TRUNK_FN["a"](z) * self.s * p.girth
        back, front = _TRUNK_FN["back"](z), _TRUNK_FN["front"](z)
        yc = 0.5 * (back + front) * self.s * p.frame
        b = 0.5 * (front - back) * self.s * p.depth
        return a, yc, b, _TRUNK_FN["p"](z)

    def _trunk_value(self, q):
        x, y, z = q.T
        a, yc, b, pw = self.trunk_profile(z)
        a = a * (1.0 + 0.5 * self.params.asymmetry * np.tanh(x / 40.0))
        u, v = np.abs(x) / a, np.abs(y - yc) / b
        r = (u ** pw + v ** pw) ** (1.0 / pw)
        # first-order distance: (r - 1) / |grad r|
        rs = np.maximum(r, 1e-9)
        gx = rs ** (1 - pw) * u ** (pw - 1) / a
        gy = rs ** (1 - pw) * v ** (pw - 1) / b
        d_xy = (r - 1.0) / np.maximum(np.hypot(gx, gy), 1e-9)
        zb, zt = Z_TRUNK_BOTTOM * self.s, Z_TRUNK_TOP * self.s
        d_z = np.maximum(zb - z, z - zt)
        return sdf.smooth_intersect(d_xy, d_z, 45.0 * self.s)

    @cached_property
    def joints(self) -> dict[str, Array]:
        """Joint centres in the body frame (right side; the left mirrors x)."""
        p = self.params
        out = {}
        for side, sign in (("right", 1.0), ("left", -1.0)):
            m = np.array([sign, 1.0, 1.0])
            hip, knee, ankle = (self.to_body(j * m)[0] for j in (HIP, KNEE, ANKLE))
            shoulder = self.to_body(SHOULDER * m)[0]
            abd = np.deg2rad(p.arm_abduction_deg)
            direction = np.array([sign * np.sin(abd), 0.05, -np.cos(abd)])
            direction /= np.linalg.norm(direction)
            side_len = self._side_factor(sign * 50.0)
            elbow = shoulder + direction * 312.0 * self.s * side_len
            fore = np.array([sign * np.sin(abd + 0.04), 0.12, -np.cos(abd + 0.04)])
            fore /= np.linalg.norm(fore)
            wrist = elbow + fore * 255.0 * self.s * side_len
            hand = wrist + fore * 85.0 * self.s
            out.update({f"hip_{side}": hip, f"knee_{side}": knee, f"ankle_{side}": ankle,
                        f"shoulder_{side}": shoulder, f"elbow_{side}": elbow,
                        f"wrist_{side}": wrist, f"hand_{side}": hand,
                        f"arm_dir_{side}": direction, f"forearm_dir_{side}": fore})
        return out

    @cached_property
    def _part_defs(self) -> list[tuple[str, Callable[[Array], Array], Array, Array]]:
        """The lean envelope's parts: name, implicit function and a box beyond which it is
        at least ``_FAR`` (so it cannot affect a smooth union)."""
        p, s, j = self.params, self.s, self.joints
        g = p.girth
        defs = []

        def add(name, fn, *pts, radius):
            pts = np.array(pts, dtype=float).reshape(-1, 3)
            pad = radius + self._far
            defs.append((name, fn, pts.min(0) - pad, pts.max(0) + pad))

        a, yc, b, _ = self.trunk_profile(np.linspace(Z_TRUNK_BOTTOM, Z_TRUNK_TOP, 60) * s)
        span = max(a.max() * 1.1, b.max() + np.abs(yc).max())
        add("trunk", self._trunk_value, [0, 0, Z_TRUNK_BOTTOM * s], [0, 0, Z_TRUNK_TOP * s],
            radius=span)
        neck_y = s * p.frame * spine_y(1480.0) + 35 * s
        n0, n1 = [0, neck_y - 5 * s, 1420 * s], [0, neck_y + 5 * s, 1585 * s]
        add("neck", lambda q: sdf.capsule(q, n0, n1, 58 * s * g, 55 * s * g), n0, n1,
            radius=58 * s * g)
        head_c = np.array([0.0, s * p.frame * spine_y(1560.0) + 30 * s, 1635 * s])
        head_r = np.array([77, 98, 112]) * s
        add("head", lambda q: sdf.ellipsoid(q, head_c, head_r), head_c, radius=head_r.max())
        yoke = [([0, j[f"shoulder_{k}"][1] - 8 * s, 1440 * s],
                 j[f"shoulder_{k}"] + [0, -6 * s, 8 * s]) for k in ("right", "left")]
        add("shoulders", lambda q: np.minimum(*(sdf.capsule(q, a0, a1, 50 * s * g)
                                                for a0, a1 in yoke)),
            *[pt for pair in yoke for pt in pair], radius=50 * s * g)
        for side in ("right", "left"):
            f = self._side_factor(50.0 if side == "right" else -50.0) * g * s
            sh, el, wr = j[f"shoulder_{side}"], j[f"elbow_{side}"], j[f"wrist_{side}"]
            axis = j[f"forearm_dir_{side}"]
            h0, h1 = wr + axis * 20 * s, j[f"hand_{side}"] + axis * 35 * s
            if p.arms:
                add(f"arm_{side}", (lambda sh, el, wr, f: lambda q: sdf.smooth_union(
                    sdf.capsule(q, sh, el, 46 * f, 37 * f),
                    sdf.capsule(q, el, wr, 37 * f, 26 * f), 12 * s))(sh, el, wr, f),
                    sh, el, wr, radius=46 * f)
                add(f"hand_{side}", (lambda h0, h1, f: lambda q: sdf.capsule(
                    q, h0, h1, 28 * f, 26 * f))(h0, h1, f), h0, h1, radius=28 * f)
            hip, kn, an = j[f"hip_{side}"], j[f"knee_{side}"], j[f"ankle_{side}"]
            top = hip + np.array([7.0 if side == "right" else -7.0, -5.0, 0.0]) * s
            calf = (kn + an) / 2 + [0, -18 * s, 110 * s]
            foot_c = an + np.array([0, 55, -40]) * s
            add(f"thigh_{side}", (lambda top, kn, f: lambda q: sdf.capsule(
                q, top, kn, 82 * f, 53 * f))(top, kn, f), top, kn, radius=82 * f)
            add(f"shank_{side}", (lambda kn, an, calf, f: lambda q: sdf.smooth_union(
                sdf.capsule(q, kn, an, 53 * f, 33 * f),
                sdf.ellipsoid(q, calf, np.array([46, 45, 120]) * f), 20 * s))(kn, an, calf, f),
                kn, an, radius=55 * f + 120 * s)
            add(f"foot_{side}", (lambda c, f: lambda q: sdf.ellipsoid(
                q, c, np.array([42, 125, 38]) * f))(foot_c, f), foot_c, radius=125 * f)
        return defs

    @property
    def _far(self) -> float:
        return 60.0 * self.s

    def _part_subsets(self, q: Array):
        """Yield each part's name, the indices of the points in its box, and its values there."""
        x, y, z = (np.ascontiguousarray(c) for c in q.T)
        for name, fn, lo, hi in self._part_defs:
            inside = np.flatnonzero((z >= lo[2]) & (z <= hi[2]) & (x >= lo[0]) & (x <= hi[0])
                                    & (y >= lo[1]) & (y <= hi[1]))
            if inside.size:
                yield name, inside, fn(q[inside] if inside.size < len(q) else q)

    def lean_parts(self, q: Array) -> dict[str, Array]:
        """Distance-like value of each part of the lean envelope (negative inside).

        A part is evaluated only inside its box; elsewhere it reads ``_far``, which no smooth
        union or fat weight can tell from its true value there.
        """
        parts = {name: np.full(len(q), self._far) for name, *_ in self._part_defs}
        for name, idx, values in self._part_subsets(q):
            parts[name][idx] = values
        return parts

    def lean_part(self, name: str, q: Array) -> Array:
        """One part of the lean envelope (e.g. ``"thigh_left"``), evaluated everywhere."""
        for part, fn, _, _ in self._part_defs:
            if part == name:
                return fn(q)
        raise KeyError(f"no lean part {name!r}")

    def lean_value(self, q: Array) -> Array:
        """The lean envelope's implicit function (zero on the fascia, negative inside)."""
        s = self.s
        k = {"neck": 25 * s, "head": 20 * s, "shoulders": 30 * s}
        value = np.full(len(q), self._far)
        for name, idx, values in self._part_subsets(q):
            if name == "trunk":
                value[idx] = values
            else:
                blend = k.get(name.split("_")[0], 22 * s)
                value[idx] = sdf.smooth_union(value[idx], values, blend)
        return value

    @cached_property
    def bounds(self) -> tuple[Array, Array]:
        """Body-frame box holding the whole body with its fat and skin."""
        j = self.joints
        pts = [j[k] for k in j if not k.startswith(("arm_dir", "forearm_dir"))
               and (self.params.arms or not k.startswith(("elbow", "wrist", "hand")))]
        a, yc, b, _ = self.trunk_profile(np.linspace(Z_TRUNK_BOTTOM, Z_TRUNK_TOP, 40) * self.s)
        pts += [np.array([a.max(), (yc - b).min(), 0]), np.array([-a.max(), (yc + b).max(), 0])]
        pts = np.array(pts)
        pad = 90 * self.s * self.params.girth + self.max_outer_mm + 10
        lo = np.array([pts[:, 0].min() - pad, pts[:, 1].min() - pad - 40 * self.s, 0.0 - 5])
        hi = np.array([pts[:, 0].max() + pad, pts[:, 1].max() + pad + 60 * self.s,
                       1760 * self.s + self.max_outer_mm])
        return lo, hi

    # ---- fat thickness ----------------------------------------------------------------------
    @property
    def max_outer_mm(self) -> float:
        """Largest possible fat + skin thickness."""
        p = self.params
        return float(p.fat_mm * 1.2 + p.fat_pattern_mm * 1.3 + p.skin_mm) * \
            (1 + abs(p.asymmetry)) + 1.0

    def fat_thickness(self, q: Array) -> Array:
        """Subcutaneous fat thickness (mm) at points of the lean surface (fascia).

        A smooth function of position: a baseline ``fat_mm`` scaled per body part, plus the
        pattern's bumps, times a mild left-right asymmetry. Weighted by a soft minimum over the
        lean envelope's parts so that it is continuous where the parts meet.
        """
        p, s = self.params, self.s
        parts = self.lean_parts(q)
        names = list(parts)
        values = np.stack([parts[n] for n in names])
        w = np.exp(-(values - values.min(axis=0)) / (12.0 * s))
        w /= w.sum(axis=0)
        x, y, z = q.T
        zr = z / s
        a, yc, b, _ = self.trunk_profile(z)
        theta = np.arctan2(x, (y - yc) * a / np.maximum(b, 1e-6))  # 0 anterior, +pi/2 right

        def bump(z0, sz, t0, st, *, sym=True):
            ang = np.exp((np.cos(theta - t0) - 1.0) / st ** 2)
            if sym:
                ang = np.maximum(ang, np.exp((np.cos(theta + t0) - 1.0) / st ** 2))
            return np.exp(-0.5 * ((zr - z0) / sz) ** 2) * ang

        base = {"trunk": 1.0, "neck": 0.8, "head": 0.25, "shoulders": 0.9, "arm": 0.8,
                "hand": 0.3, "thigh": 1.0, "shank": 0.6, "foot": 0.3}
        extra = {k: np.zeros(len(q)) for k in base}
        if p.fat_pattern == "android":
            extra["trunk"] = (1.0 * bump(1050, 105, 0.0, 0.9) + 0.8 * bump(1010, 70, 1.75, 0.5)
                              + 0.45 * bump(1330, 95, np.pi, 0.7)
                              + 0.3 * bump(1330, 60, 0.5, 0.35))
            extra["neck"] = 0.3 * np.ones(len(q))
            extra["shoulders"] = 0.25 * np.ones(len(q))
            extra["thigh"] = 0.15 * np.ones(len(q))
        elif p.fat_pattern == "gynoid":
            extra["trunk"] = (1.0 * bump(895, 70, 2.6, 0.6) + 0.9 * bump(925, 60, 1.6, 0.45)
                              + 0.45 * bump(990, 60, 0.0, 0.8) + 0.6 * bump(1320, 55, 0.45, 0.3))
            for side, sign in (("right", 1.0), ("left", -1.0)):
                hip, kn = self.joints[f"hip_{side}"], self.joints[f"knee_{side}"]
                t = np.clip(((q - hip) @ (kn - hip)) / ((kn - hip) @ (kn - hip)), 0, 1)
                lateral = np.clip(sign * (x - hip[0]) / (80 * s), -1, 1)
                extra["thigh"] += (np.sign(sign * x) > 0) * (0.55 + 0.35 * lateral) * \
                    np.exp(-0.5 * ((t - 0.3) / 0.3) ** 2)
            extra["arm"] = 0.35 * np.ones(len(q))
        else:
            for k in ("trunk", "neck", "shoulders", "thigh"):
                extra[k] = 0.5 * np.ones(len(q))
            extra["arm"] = 0.3 * np.ones(len(q))
        thickness = np.zeros(len(q))
        for i, name in enumerate(names):
            kind = name.split("_")[0]
            thickness += w[i] * (p.fat_mm * base[kind] + p.fat_pattern_mm * extra[kind])
        return thickness * (1.0 + p.asymmetry * np.tanh(x / 40.0))

    # ---- structures -------------------------------------------------------------------------
    @cached_property
    def structures(self) -> list[Structure]:
        """Every labelled structure, in painting order (later ones win where they overlap)."""
        out = build_structures(self)
        names = [st.name for st in out]
        dup = {n for n in names if names.count(n) > 1}
        assert not dup, f"duplicate structure names {dup}"
        return out

