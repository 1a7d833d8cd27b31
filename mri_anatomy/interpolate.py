"""Harmonic interpolation on a voxel grid (paper, sections 5 and 7).

Values known on some voxels (the ``fixed`` ones: the boundary of a domain, and later the bones)
are extended to the other voxels of the domain by solving Laplace's equation, each component
on its own, with the grid's real spacing (the 7-point Laplacian with ``1/h^2`` per axis). Voxels
outside the domain are not part of the problem (no flux through them).

The solver is conjugate gradients preconditioned by one multigrid V-cycle. The hierarchy is
geometric: each coarse unknown aggregates a 2x2x2 block of fine ones (fewer along an axis whose
spacing is already coarse: semi-coarsening keeps anisotropic grids well conditioned), and the
coarse operators are the Galerkin products ``P^T A P`` of the sparse fine operator, so masks of
any shape and the fixed voxels need no special rules on the coarse grids. Smoothing is damped
Jacobi (symmetric, as conjugate gradients needs). All components are solved at once.

Stopping: when the estimated error (the last step's largest change times ``rho / (1 - rho)``,
``rho`` the observed residual reduction per step) falls below half of ``tol`` (in the values'
unit, mm for displacements); the true error is checked in ``benchmarks/bench_interpolate.py``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

__all__ = ["HarmonicParams", "HarmonicResult", "harmonic_fill", "laplacian"]


@dataclass(frozen=True)
class HarmonicParams:
    """Parameters of :func:`harmonic_fill`.

    Parameters
    ----------
    tol : float
        Target accuracy of the solution, in the values' unit (mm for displacements).
    max_iterations : int
    smoothing : int
        Jacobi sweeps before and after each coarse correction.
    omega : float
        Jacobi damping.
    coarsest : int
        Unknowns at which the hierarchy stops and the problem is solved directly.
    """

    tol: float = 0.01
    max_iterations: int = 200
    smoothing: int = 1
    omega: float = 0.8
    coarsest: int = 4000

    def __post_init__(self):
        if not self.tol > 0:
            raise ValueError(f"tol must be positive, got {self.tol}")
        if self.max_iterations < 1 or self.smoothing < 1:
            raise ValueError("max_iterations and smoothing must be at least 1")
        if not 0 < self.omega <= 1:
            raise ValueError(f"omega must be in (0, 1], got {self.omega}")


@dataclass(frozen=True, repr=False)
class HarmonicResult:
    """The filled values (the grid's shape, plus the components axis when given) and how the
    solve went: iterations, the estimated error, the final relative residual, timings, and
    the domain voxels no fixed voxel reaches (``unreached``: left as given)."""

    values: NDArray
    iterations: int
    error_estimate: float
    relative_residual: float
    unknowns: int
    levels: int
    seconds: dict = field(default_factory=dict)
    unreached: int = 0

    def __repr__(self) -> str:
        return (f"HarmonicResult({self.unknowns} unknowns, {self.iterations} iterations, "
                f"error ~{self.error_estimate:.2g}, {sum(self.seconds.values()):.2f} s)")


def laplacian(unknown: NDArray[np.bool_], present: NDArray[np.bool_], spacing
              ) -> tuple[sp.csr_matrix, NDArray[np.int64], list]:
    """The negative 7-point Laplacian over the ``unknown`` voxels (symmetric positive
    definite when a fixed voxel is reachable), its voxel indices, and for each of the six
    neighbour directions the (unknown row, fixed neighbour voxel, weight) couplings that move
    to the right-hand side. ``present`` = unknown or fixed: other neighbours carry no flux."""
    shape = unknown.shape
    idx = np.flatnonzero(unknown)
    n = len(idx)
    itype = np.int32 if unknown.size < 2 ** 31 else np.int64
    number = np.full(unknown.size, -1, itype)
    number[idx] = np.arange(n, dtype=itype)
    present = present.ravel()
    diag = np.zeros(n)
    # the matrix as seven columns per row, -1 where a neighbour is not an unknown. Unknowns are
    # numbered in flat order, so the slots (axis 0 back, axis 1 back, axis 2 back, the
    # diagonal, axis 2 on, axis 1 on, axis 0 on) are the row's columns in ascending order:
    # CSR's sorted rows come out by construction
    cols = np.full((n, 7), -1, itype)
    vals = np.zeros((n, 7), np.float64)
    boundary = []
    flat_strides = (shape[1] * shape[2], shape[2], 1)
    ijk = np.unravel_index(idx, shape)
    for axis in range(3):
        w = 1.0 / float(spacing[axis]) ** 2
        coord = ijk[axis]
        for step in (-1, 1):
            slot = axis if step < 0 else 6 - axis
            inside = np.flatnonzero((coord + step >= 0) & (coord + step < shape[axis]))
            nb = idx[inside] + step * flat_strides[axis]
            ok = present[nb]
            inside, nb = inside[ok], nb[ok]
            diag[inside] += w
            j = number[nb]
            free = j >= 0
            cols[inside[free], slot] = j[free]
            vals[inside[free], slot] = -w
            boundary.append((inside[~free], nb[~free], w))
    del ijk
    cols[:, 3] = np.arange(n, dtype=itype)
    vals[:, 3] = diag
    keep = cols >= 0
    indptr = np.concatenate([[0], np.cumsum(keep.sum(axis=1))]).astype(itype)
    a = sp.csr_matrix((vals[keep], cols[keep], indptr), shape=(n, n))
    a.has_sorted_indices = True
    return a, idx, boundary


def _aggregation(idx: NDArray, shape: tuple, spacing: NDArray) -> tuple[sp.csr_matrix, tuple,
                                                                        NDArray, NDArray]:
    """Piecewise-constant prolongation from 2x2x2 blocks (1 along axes whose spacing is more
    than twice the finest): returns P (fine x coarse), the coarse grid shape, its spacing and
    the coarse unknowns' voxel indices on it."""
    factor = np.where(spacing <= 2.0 * spacing.min() * (1 + 1e-9), 2, 1)
    factor = np.where(np.asarray(shape) >= 2, factor, 1)
    ijk = np.column_stack(np.unravel_index(idx, shape))
    coarse_shape = tuple(int(-(-s // f)) for s, f in zip(shape, factor))
    cijk = ijk // factor
    cflat = np.ravel_multi_index(cijk.T, coarse_shape)
    cidx, agg = np.unique(cflat, return_inverse=True)
    p = sp.csr_matrix((np.ones(len(idx)), (np.arange(len(idx)), agg.ravel())),
                      shape=(len(idx), len(cidx)))
    return p, coarse_shape, spacing * factor, cidx


class _Hierarchy:
    """Operators, prolongations and Jacobi diagonals of every level."""

    def __init__(self, a: sp.csr_matrix, idx: NDArray, shape: tuple, spacing: NDArray,
                 params: HarmonicParams):
        from scipy.sparse.linalg import splu

        self.params = params
        a = a.astype(np.float32)
        self.a, self.p, self.dinv = [a], [], [(1.0 / a.diagonal()).astype(np.float32)]
        self.pt = []
        while self.a[-1].shape[0] > params.coarsest:
            p, shape, spacing, idx = _aggregation(idx, shape, spacing)
            if p.shape[1] >= 0.9 * p.shape[0]:
                break  # nothing left to coarsen
            p = p.astype(np.float32)
            coarse = (p.T @ self.a[-1] @ p).tocsr()
            self.p.append(p)
            self.pt.append(p.T.tocsr())
            self.a.append(coarse)
            self.dinv.append((1.0 / coarse.diagonal()).astype(np.float32))
        self.lu = splu(self.a[-1].astype(np.float64).tocsc())

    @property
    def levels(self) -> int:
        return len(self.a)

    def vcycle(self, r: NDArray, level: int = 0) -> NDArray:
        """One V-cycle on A z = r (r of shape (n, C))."""
        if level == len(self.a) - 1:
            return self.lu.solve(r.astype(np.float64)).astype(np.float32)
        a = self.a[level]
        scale = (np.float32(self.params.omega) * self.dinv[level])[:, None]
        z = scale * r
        for _ in range(self.params.smoothing - 1):
            z += scale * (r - a @ z)
        coarse_r = self.pt[level] @ (r - a @ z)
        z += self.p[level] @ self.vcycle(coarse_r, level + 1)
        for _ in range(self.params.smoothing):
            z += scale * (r - a @ z)
        return z


def _dot(u: NDArray, v: NDArray) -> NDArray:
    """Column-wise dot products, summed in float64."""
    return np.einsum("ij,ij->j", u, v, dtype=np.float64)


def harmonic_fill(values: NDArray, fixed: NDArray[np.bool_], domain: NDArray[np.bool_],
                  spacing, *, params: HarmonicParams | None = None,
                  initial: NDArray | None = None) -> HarmonicResult:
    """Fill ``values`` inside ``domain`` with the harmonic function that equals them on the
    ``fixed`` voxels.

    Parameters
    ----------
    values : (I, J, K) or (I, J, K, C) array
        Read on the fixed voxels only.
    fixed : (I, J, K) bool
        Dirichlet voxels (they keep their values).
    domain : (I, J, K) bool
        Where the solution is wanted; the fixed voxels may lie in it or on its edge.
    spacing : three floats, the voxel size (mm) along each axis
    initial : optional starting guess, shaped like ``values``

    Returns
    -------
    HarmonicResult
        ``values`` filled in the domain, equal to the input on fixed voxels, and untouched
        elsewhere (a copy).
    """
    params = params or HarmonicParams()
    t0 = time.perf_counter()
    values = np.asarray(values)
    fixed = np.asarray(fixed, dtype=bool)
    domain = np.asarray(domain, dtype=bool)
    shape = fixed.shape
    if domain.shape != shape or values.shape[:3] != shape:
        raise ValueError(f"values {values.shape[:3]}, fixed {shape} and domain {domain.shape} "
                         f"must share the grid")
    spacing = np.asarray(spacing, dtype=float).reshape(3)
    if not (np.isfinite(spacing).all() and (spacing > 0).all()):
        raise ValueError(f"spacing must be three positive numbers, got {spacing}")
    comps = int(np.prod(values.shape[3:], dtype=int)) if values.ndim > 3 else 1
    unknown = domain & ~fixed
    if not fixed.any():
        raise ValueError("no fixed voxels: a harmonic fill needs boundary values")
    # a piece of the domain that touches no fixed voxel has no harmonic value (its system is
    # singular): it keeps the values given, and is counted
    from scipy import ndimage

    pieces, _ = ndimage.label(unknown | fixed)  # face neighbours, as the Laplacian couples
    reached = np.zeros(int(pieces.max()) + 1, dtype=bool)
    reached[np.unique(pieces[fixed])] = True
    reached[0] = False
    cut_off = unknown & ~reached[pieces]
    del pieces
    unreached = int(cut_off.sum())
    if unreached:
        unknown &= ~cut_off
    del cut_off
    a, idx, boundary = laplacian(unknown, unknown | fixed, spacing)
    n = len(idx)
    flat = values.reshape(-1, comps)
    b = np.zeros((n, comps))
    for rows, nb, w in boundary:
        given = flat[nb].astype(np.float64)
        for c in range(comps):
            b[:, c] += np.bincount(rows, w * given[:, c], minlength=n)
    b = b.astype(np.float32)
    t_setup = time.perf_counter()
    hier = _Hierarchy(a, idx, shape, spacing, params)
    del a
    a = hier.a[0]
    t_hier = time.perf_counter()
    # float32 vectors (the values are mm; single precision is 1e-5 mm at a metre), float64 sums
    x = np.zeros((n, comps), np.float32) if initial is None else \
        np.asarray(initial).reshape(-1, comps)[idx].astype(np.float32)
    r = b - a @ x
    norm_b = max(float(np.sqrt(_dot(b, b).sum())), 1e-300)
    z = hier.vcycle(r)
    p = z.copy()
    rz = _dot(r, z)
    history = [float(np.sqrt(_dot(r, r).sum()))]
    estimate, it = np.inf, 0
    if history[0] <= 1e-7 * norm_b or history[0] == 0.0:
        estimate = 0.0            # the start is the solution (e.g. every boundary value 0)
    for it in range(1, params.max_iterations + 1 if estimate else 1):
        ap = a @ p
        alpha = (rz / np.maximum(_dot(p, ap), 1e-300)).astype(np.float32)
        step = p * alpha
        x += step
        r -= ap * alpha
        del ap
        history.append(float(np.sqrt(_dot(r, r).sum())))
        if history[-1] == 0.0:
            estimate = 0.0
            break
        rho = min((history[-1] / max(history[-4], 1e-300)) ** (1 / 3) if len(history) > 3
                  else history[-1] / max(history[-2], 1e-300), 0.99)
        estimate = float(np.abs(step).max()) * rho / (1.0 - rho)
        del step
        if estimate < 0.5 * params.tol or history[-1] <= 1e-7 * norm_b:
            break
        z = hier.vcycle(r)
        rz_new = _dot(r, z)
        p *= (rz_new / np.maximum(rz, 1e-300)).astype(np.float32)
        p += z
        rz = rz_new
    dtype = np.float32 if values.dtype == np.float32 else np.float64
    out = np.array(values, dtype=dtype, copy=True)
    out.reshape(-1, comps)[idx] = x
    t_end = time.perf_counter()
    return HarmonicResult(out, it, estimate, float(history[-1] / norm_b), n, hier.levels,
                          {"setup": t_setup - t0, "hierarchy": t_hier - t_setup,
                           "solve": t_end - t_hier}, unreached)
