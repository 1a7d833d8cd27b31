"""Harmonic interpolation of a displacement field on body-shaped domains: the paper's grids
(64x171x31 and 309x839x142) and 128x342x62, all three components to an accuracy of 0.01 mm.

    python benchmarks/bench_interpolate.py                       # all three grids
    python benchmarks/bench_interpolate.py --grids 128,342,62 --baselines

The domain is a standing body (head, neck, trunk, arms, legs) filling the grid, with its
boundary voxels fixed to a smooth displacement (tens of mm). Prints unknowns, wall time, peak
memory (traced), iterations and the error against a solution converged to 1e-6 mm. With
``--baselines`` it also times, on the same problem, scipy's conjugate gradient (what the paper
used, through Eigen) and pyamg's smoothed aggregation (when installed), to the same accuracy,
and prints the ratios. Asserts nothing.
"""

from __future__ import annotations

import argparse
import time
import tracemalloc

import numpy as np


def body_domain(shape):
    """A standing body on a (width, height, depth) grid: fixed boundary voxels, the domain, and
    a smooth displacement on the boundary (mm)."""
    nx, ny, nz = shape
    x, y, z = np.meshgrid((np.arange(nx) + 0.5) / nx - 0.5, (np.arange(ny) + 0.5) / ny,
                          (np.arange(nz) + 0.5) / nz - 0.5, indexing="ij")

    def ellipsoid(cx, cy, cz, rx, ry, rz):
        return ((x - cx) / rx) ** 2 + ((y - cy) / ry) ** 2 + ((z - cz) / rz) ** 2 <= 1

    body = ellipsoid(0, 0.93, 0, 0.09, 0.06, 0.42)                      # head
    body |= ellipsoid(0, 0.85, 0, 0.05, 0.05, 0.3)                      # neck
    body |= ellipsoid(0, 0.63, 0, 0.2, 0.2, 0.45)                       # trunk
    for s in (-1, 1):
        body |= ellipsoid(0.09 * s, 0.24, 0, 0.075, 0.24, 0.3)          # legs
        body |= ellipsoid(0.3 * s, 0.6, 0, 0.06, 0.2, 0.25)             # arms
    body[[0, -1]] = body[:, [0, -1]] = False
    body[:, :, [0, -1]] = False
    from scipy import ndimage

    inner = ndimage.binary_erosion(body)
    fixed = body & ~inner
    disp = np.stack([12 * np.sin(3 * y) + 5 * x, 8 * np.cos(2 * x + y), 20 * y * z + 3], -1)
    return fixed, body, np.where(fixed[..., None], disp, 0.0).astype(np.float32)


def traced(fn, *args, **kwargs):
    tracemalloc.start()
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    dt = time.perf_counter() - t0
    top = tracemalloc.get_traced_memory()[1] / 2 ** 20
    tracemalloc.stop()
    return out, dt, top


def main(argv=None):
    from scipy.sparse.linalg import cg

    from mri_anatomy.interpolate import HarmonicParams, harmonic_fill, laplacian

    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--grids", nargs="+", default=["64,171,31", "128,342,62",
                                                        "309,839,142"])
    parser.add_argument("--baselines", action="store_true",
                        help="also run scipy CG and pyamg on the 128x342x62 grid")
    parser.add_argument("--tol", type=float, default=0.01)
    parser.add_argument("--no-reference", action="store_true",
                        help="skip the converged reference solution (the error column)")
    args = parser.parse_args(argv)
    spacing = (1.0, 1.0, 1.0)
    print(f"{'grid':>12} {'unknowns':>9} | {'method':>14} {'seconds':>8} {'MB':>7} "
          f"{'iters':>5} {'max error mm':>12}")
    for text in args.grids:
        shape = tuple(int(v) for v in text.split(","))
        fixed, domain, values = body_domain(shape)
        res, dt, mb = traced(harmonic_fill, values, fixed, domain, spacing,
                             params=HarmonicParams(tol=args.tol))
        inside = domain & ~fixed
        err = "-"
        exact = None
        if not args.no_reference:
            exact = harmonic_fill(values, fixed, domain, spacing,
                                  params=HarmonicParams(tol=1e-6), initial=res.values).values
            err = f"{np.abs(res.values - exact)[inside].max():12.4f}"
        grid = "x".join(map(str, shape))
        print(f"{grid:>12} {res.unknowns:>9} | {'multigrid CG':>14} {dt:8.2f} {mb:7.0f} "
              f"{res.iterations:>5} {err:>12}")
        if args.baselines and shape == (128, 342, 62) and exact is not None:
            a, idx, boundary = laplacian(inside, domain | fixed, spacing)
            flat = values.reshape(-1, 3).astype(np.float64)
            b = np.zeros((len(idx), 3))
            for rows, nb, w in boundary:
                np.add.at(b, rows, w * flat[nb])
            want = exact.reshape(-1, 3)[idx]

            def run_cg():
                out, iters = [], [0]
                for c in range(3):  # CG to the accuracy the multigrid reached
                    def count(_):
                        iters[0] += 1
                    x, _ = cg(a, b[:, c], rtol=1e-7, maxiter=20000, callback=count)
                    out.append(x)
                return np.column_stack(out), iters[0]

            (x, iters), t_cg, m_cg = traced(run_cg)
            print(f"{grid:>12} {len(idx):>9} | {'scipy CG':>14} {t_cg:8.2f} {m_cg:7.0f} "
                  f"{iters:>5} {np.abs(x - want).max():12.4f}   "
                  f"ratio {t_cg / dt:.1f}x")
            try:
                import pyamg
            except ImportError:
                print(f"{'':>12} {'':>9} | {'pyamg':>14} not installed")
                continue

            def run_amg():
                ml = pyamg.smoothed_aggregation_solver(a.tocsr())
                out = [ml.solve(b[:, c], tol=1e-8, accel="cg") for c in range(3)]
                return np.column_stack(out)

            x, t_amg, m_amg = traced(run_amg)
            print(f"{grid:>12} {len(idx):>9} | {'pyamg SA':>14} {t_amg:8.2f} {m_amg:7.0f} "
                  f"{'':>5} {np.abs(x - want).max():12.4f}   ratio {t_amg / dt:.1f}x")


if __name__ == "__main__":
    main()
