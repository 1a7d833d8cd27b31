"""The Jacobian determinant of a displacement field over its domain (``domain_jacobian``, what
the transfer's foldover repair evaluates after every solve), against the implementation it
replaced (gathers of each voxel's neighbours and a LAPACK determinant per voxel, kept here as
the baseline), on the same body-shaped domains and fields.

    python benchmarks/bench_field.py                        # 64x171x31, 128x342x62, 309x839x142
    python benchmarks/bench_field.py --grids 177,91,446

Prints the domain voxels, both times, their ratio, and the largest difference between the two
results and whether they flag the same voxels as folded. Asserts nothing.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from bench_interpolate import body_domain


def previous_domain_jacobian(displacement, domain, affine):
    """The implementation before 2026-12-21 (verbatim but for its docstring)."""
    domain = np.asarray(domain, dtype=bool)
    if not domain.any():
        return np.zeros(0)
    lo = [int(np.flatnonzero(domain.any(axis=tuple(b for b in range(3) if b != a))).min())
          for a in range(3)]
    hi = [int(np.flatnonzero(domain.any(axis=tuple(b for b in range(3) if b != a))).max()) + 1
          for a in range(3)]
    box = tuple(slice(a, b) for a, b in zip(lo, hi))
    dom = np.pad(domain[box], 1)
    u = np.pad(np.asarray(displacement[box], dtype=np.float64), ((1, 1),) * 3 + ((0, 0),))
    flat_dom = dom.ravel()
    flat_u = u.reshape(-1, 3)
    p = np.flatnonzero(flat_dom)
    u0 = flat_u[p]
    grads = np.empty((len(p), 3, 3))             # [voxel, component, voxel axis]
    for a, stride in enumerate(np.array(dom.strides) // dom.itemsize):
        fwd, bwd = flat_dom[p + stride], flat_dom[p - stride]
        uf, ub = flat_u[p + stride], flat_u[p - stride]
        d = np.where((fwd & bwd)[:, None], 0.5 * (uf - ub),
                     np.where(fwd[:, None], uf - u0, np.where(bwd[:, None], u0 - ub, 0.0)))
        grads[:, :, a] = d
    jac = grads @ np.linalg.inv(np.asarray(affine, float)[:3, :3]) + np.eye(3)
    return np.linalg.det(jac)


def main(argv=None):
    from mri_anatomy.field import domain_jacobian

    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--grids", nargs="+", default=["64,171,31", "128,342,62",
                                                        "309,839,142"])
    args = parser.parse_args(argv)
    rng = np.random.default_rng(0)
    # an oblique, anisotropic grid: every derivative mixes the three voxel axes
    c, s = np.cos(0.4), np.sin(0.4)
    affine = np.eye(4)
    affine[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag([2.0, 2.0, 3.0])
    print(f"{'grid':>12} {'voxels':>9} | {'previous s':>10} {'now s':>7} {'ratio':>6} | "
          f"{'max diff':>9} {'folded':>7} {'same':>5}")
    for text in args.grids:
        shape = tuple(int(v) for v in text.split(","))
        _, domain, values = body_domain(shape)
        # the boundary's smooth displacement everywhere, plus noise strong enough to fold
        disp = values + rng.normal(scale=0.6, size=values.shape).astype(np.float32)
        t0 = time.perf_counter()
        before = previous_domain_jacobian(disp, domain, affine)
        t1 = time.perf_counter()
        now = domain_jacobian(disp, domain, affine)
        t2 = time.perf_counter()
        same = bool(np.array_equal(before <= 0, now <= 0))
        print(f"{text:>12} {int(domain.sum()):9d} | {t1 - t0:10.2f} {t2 - t1:7.2f} "
              f"{(t2 - t1) / (t1 - t0):6.2f} | {np.abs(before - now).max():9.1e} "
              f"{int((now <= 0).sum()):7d} {str(same):>5}")


if __name__ == "__main__":
    main()
