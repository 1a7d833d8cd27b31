"""The displacement field type: a 3-vector volume in RAS mm over a domain.

``DisplacementField.warp`` moves points by the trilinearly interpolated displacement (the
interpolation is in voxel space of the field's own grid, whatever its orientation), and
``jacobian_determinant`` is ``det(I + du/dx)`` with the derivatives taken in world millimetres
through the affine, so foldovers are found on oblique and anisotropic grids alike.
:meth:`DisplacementField.foldovers` takes them within the domain only (:func:`domain_jacobian`):
outside it the field holds copied values whose jumps at the domain's edge are no fold.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .volume import Volume

__all__ = ["DisplacementField", "domain_jacobian", "trilinear"]


def trilinear(data: NDArray, ijk: NDArray) -> NDArray[np.float64]:
    """Trilinear interpolation of the vectors of ``data`` (I, J, K, C) at voxel indices
    ``ijk`` (N, 3; beyond the grid, the nearest edge value): (N, C) in float64.

    A float32 or float64 field is read as it is: each value is widened to float64 as it is
    interpolated, which gives, to the bit, what converting the whole field first gives,
    without that conversion's copy of the field at every call."""
    from scipy import ndimage

    data = np.asarray(data)
    if data.dtype not in (np.float32, np.float64):
        data = data.astype(np.float64)
    coords = np.asarray(ijk, float).T
    return np.stack([ndimage.map_coordinates(data[..., c], coords, order=1, mode="nearest",
                                             output=np.float64)
                     for c in range(data.shape[3])], axis=1)


def domain_jacobian(displacement: NDArray, domain: NDArray[np.bool_], affine: NDArray
                    ) -> NDArray[np.float64]:
    """``det(I + du/dx)`` at each voxel of ``domain`` (in ``np.flatnonzero`` order), with
    differences taken between domain voxels only: central where both neighbours along an
    axis are in the domain, one-sided where one is, none where neither is.

    ``displacement`` is (I, J, K, 3) in mm; ``affine`` the grid's voxel-to-RAS matrix.
    Each derivative is gathered from the padded box of the domain, component by component,
    and the determinant is the 3x3 cofactor expansion (no per-voxel LAPACK call).
    """
    domain = np.asarray(domain, dtype=bool)
    if not domain.any():
        return np.zeros(0)
    box = []
    for a in range(3):
        hit = np.flatnonzero(domain.any(axis=tuple(b for b in range(3) if b != a)))
        box.append(slice(int(hit[0]), int(hit[-1]) + 1))
    dom = np.pad(domain[tuple(box)], 1)
    sub = np.asarray(displacement)[tuple(box)]
    flat_dom = dom.ravel()
    p = np.flatnonzero(flat_dom)
    comps = [np.pad(np.asarray(sub[..., c], dtype=np.float64), 1).ravel() for c in range(3)]
    to_ijk = np.linalg.inv(np.asarray(affine, float)[:3, :3])   # d(ijk)/d(x)
    jac = np.zeros((3, 3, len(p)))         # [component, world axis, voxel]
    for a, stride in enumerate(np.array(dom.strides) // dom.itemsize):
        fwd, bwd = flat_dom[p + stride], flat_dom[p - stride]
        # central (1/2 each side) where both neighbours are in, one-sided where one is
        w_fwd = np.where(bwd, 0.5, 1.0) * fwd
        w_bwd = np.where(fwd, 0.5, 1.0) * bwd
        for c in range(3):
            u0 = comps[c][p]
            d = w_fwd * (comps[c][p + stride] - u0) + w_bwd * (u0 - comps[c][p - stride])
            for w in range(3):
                if to_ijk[a, w] != 0.0:
                    jac[c, w] += d * to_ijk[a, w]
    for c in range(3):
        jac[c, c] += 1.0
    (j00, j01, j02), (j10, j11, j12), (j20, j21, j22) = jac
    return (j00 * (j11 * j22 - j12 * j21) - j01 * (j10 * j22 - j12 * j20)
            + j02 * (j10 * j21 - j11 * j20))


@dataclass(frozen=True, eq=False, repr=False)
class DisplacementField:
    """A displacement (mm, RAS components) on a grid, and the domain where it was solved.

    Parameters
    ----------
    displacement : Volume
        Shape (I, J, K, 3); component ``c`` is the displacement along RAS axis ``c``.
    domain : (I, J, K) bool array
    """

    displacement: Volume
    domain: NDArray[np.bool_]

    def __post_init__(self):
        d = self.displacement
        if d.data.ndim != 4 or d.data.shape[3] != 3:
            raise ValueError(f"a displacement field has shape (I, J, K, 3), got {d.data.shape}")
        dom = np.asarray(self.domain, dtype=bool)
        if dom.shape != d.data.shape[:3]:
            raise ValueError(f"domain {dom.shape} is not on the field's grid {d.data.shape[:3]}")
        dom = dom.view()
        dom.setflags(write=False)
        object.__setattr__(self, "domain", dom)

    @property
    def affine(self) -> NDArray:
        return self.displacement.affine

    @property
    def shape(self) -> tuple[int, int, int]:
        return self.displacement.data.shape[:3]

    def at(self, points_ras_mm: NDArray) -> NDArray:
        """The displacement at world points (N, 3), trilinear; beyond the grid, the nearest
        edge value."""
        pts = np.asarray(points_ras_mm, dtype=float).reshape(-1, 3)
        ijk = (pts - self.affine[:3, 3]) @ np.linalg.inv(self.affine[:3, :3]).T
        return trilinear(self.displacement.data, ijk)

    def warp(self, points_ras_mm: NDArray) -> NDArray:
        """Points moved by the field."""
        pts = np.asarray(points_ras_mm, dtype=float).reshape(-1, 3)
        return pts + self.at(pts)

    def then(self, displacement_at) -> DisplacementField:
        """This map followed by another, as one field on this grid and domain.

        ``displacement_at`` takes points (N, 3) to their displacements (N, 3) (a
        :class:`DisplacementField`'s :meth:`at`, or a refinement's): the result's
        displacement at ``x`` is ``u(x) + d(x + u(x))``, so its :meth:`warp` is the two warps
        in turn (up to the trilinear interpolation of the composed values between voxel
        centres) and its Jacobian determinant is theirs multiplied.
        """
        shape = self.shape
        ijk = np.indices(shape, dtype=np.float64).reshape(3, -1).T
        x = ijk @ self.affine[:3, :3].T + self.affine[:3, 3]
        u = np.asarray(self.displacement.data, dtype=np.float64).reshape(-1, 3)
        d = np.asarray(displacement_at(x + u), dtype=np.float64).reshape(-1, 3)
        data = (u + d).reshape(*shape, 3).astype(self.displacement.data.dtype, copy=False)
        return DisplacementField(Volume(data, self.affine), self.domain)

    def jacobian_determinant(self) -> NDArray[np.float64]:
        """``det(I + du/dx)`` at every voxel (central differences, one-sided at the edges),
        derivatives in world mm."""
        data = np.asarray(self.displacement.data, dtype=np.float64)
        to_ijk = np.linalg.inv(self.affine[:3, :3])      # d(ijk)/d(x)
        grads = np.stack([np.stack(np.gradient(data[..., c]), -1) for c in range(3)], -2)
        jac = grads @ to_ijk + np.eye(3)                  # (I, J, K, 3 comps, 3 world axes)
        return np.linalg.det(jac)

    def foldovers(self) -> dict:
        """Minimum Jacobian determinant over the domain and the share of domain voxels where
        it is not positive (a folded or collapsed field); differences within the domain
        (:func:`domain_jacobian`)."""
        det = domain_jacobian(self.displacement.data, self.domain, self.affine)
        if not det.size:
            return {"jacobian_min": None, "nonpositive_share": 0.0, "nonpositive_voxels": 0}
        bad = det <= 0
        return {"jacobian_min": float(det.min()), "nonpositive_share": float(bad.mean()),
                "nonpositive_voxels": int(bad.sum())}

    def __repr__(self) -> str:
        mag = np.linalg.norm(np.asarray(self.displacement.data)[self.domain], axis=-1)
        top = float(mag.max()) if mag.size else 0.0
        return (f"DisplacementField({'x'.join(map(str, self.shape))} on "
                f"{self.domain.sum()} domain voxels, largest {top:.1f} mm)")
