"""The exact Jacobians of the voxels' trilinear maps at their corners: one implementation for
the inversion and stretch tests of both backends.

A voxel's trilinear map has Jacobian ``F = I + sum_a u_a (x) grad N_a`` at a corner, with the
gradients of the 8 shape functions there (:func:`corner_gradients`).  ``det F <= 0`` at a corner
is an inverted voxel: no admissible equilibrium however small its residual (St Venant-Kirchhoff
loses stability in compression at a stretch of 1/sqrt(3) and, inverted, stiffens again).  The
FEM's Total-Lagrangian solve tests its elements with :func:`min_jacobians`; the stability
judgement tests any backend's node-grid displacement with :func:`min_jacobian` and
:func:`min_stretch`, through the same kernels.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numba import njit, prange

from voxel.model import CORNERS, VoxelModel


def shape_gradients(pts: np.ndarray, l0: float) -> np.ndarray:
    """Gradients [1/m] of the 8 trilinear shape functions (VTK corner order) at the points
    ``pts`` of the unit cube (shape (m, 3)), for a cube of edge ``l0``: shape (m, 8, 3)."""
    dN = np.zeros((len(pts), 8, 3))
    for g, s in enumerate(pts):
        for a, c in enumerate(CORNERS):
            f = np.where(c == 1, s, 1.0 - s)  # 1D factors
            df = np.where(c == 1, 1.0, -1.0)
            for d in range(3):
                prod = df[d]
                for e in range(3):
                    if e != d:
                        prod *= f[e]
                dN[g, a, d] = prod / l0
    return dN


def corner_gradients(l0: float) -> np.ndarray:
    """Trilinear shape-function gradients of a cube of edge ``l0`` at its 8 corners.

    Returns
    -------
    dN : ndarray, shape (8, 8, 3)
        ``dN[c, a]`` = gradient [1/m] of the shape function of corner ``a`` at corner ``c``
        (both VTK order): ``I + sum_a u_a (x) dN[c, a]`` is the exact Jacobian of the voxel's
        trilinear map there.
    """
    return shape_gradients(CORNERS.astype(np.float64), l0)


def min_jacobians(ue: np.ndarray, dNc: np.ndarray) -> np.ndarray:
    """Smallest ``det F`` over each element's 8 corners.

    Parameters
    ----------
    ue : float64 (Ne, 8, 3)
        Corner displacements [m].
    dNc : float64 (8, 8, 3)
        :func:`corner_gradients`.

    Returns
    -------
    float64 (Ne,)
        1 undeformed; ``<= 0``: the element is inverted at a corner.
    """
    return _corner_min(ue, dNc, False)


def min_stretches(ue: np.ndarray, dNc: np.ndarray) -> np.ndarray:
    """Smallest principal stretch ``sqrt(lambda_min(F^T F))`` over each element's 8 corners,
    float64 (Ne,) (arguments as :func:`min_jacobians`'s; 1 undeformed or rigidly moved)."""
    return _corner_min(ue, dNc, True)


@njit(parallel=True, cache=True)
def _corner_min(ue, dNc, stretch):  # noqa: ANN001, ANN202
    """Per element, the smallest over its 8 corners of ``det F`` or (``stretch``) of the
    smallest principal stretch."""
    Ne = ue.shape[0]
    out = np.empty(Ne)
    for e in prange(Ne):
        worst = np.inf
        for g in range(8):
            F = _corner_F(ue, dNc, e, g)
            if stretch:
                v = math.sqrt(max(np.linalg.eigvalsh(F.T @ F)[0], 0.0))
            else:
                v = (
                    F[0, 0] * (F[1, 1] * F[2, 2] - F[1, 2] * F[2, 1])
                    - F[0, 1] * (F[1, 0] * F[2, 2] - F[1, 2] * F[2, 0])
                    + F[0, 2] * (F[1, 0] * F[2, 1] - F[1, 1] * F[2, 0])
                )
            worst = min(worst, v)
        out[e] = worst
    return out


@njit(cache=True)
def _corner_F(ue, dNc, e, g):  # noqa: ANN001, ANN202
    F = np.eye(3)
    for a in range(8):
        for i in range(3):
            for J in range(3):
                F[i, J] += ue[e, a, i] * dNc[g, a, J]
    return F


#: Voxels per block of :func:`min_jacobian` and :func:`min_stretch` (their corner displacements,
#: 192 bytes a voxel, are made a block at a time: 12 MiB, where the 2.1 million voxels of the
#: block at twice the paper's resolution took 390 MiB, and its building as much again).
BLOCK_VOXELS = 65_536


def element_displacements(
    model: VoxelModel, u: np.ndarray, voxels: np.ndarray, idx: np.ndarray | None = None
) -> np.ndarray:
    """The corner displacements (VTK order) of the voxels of the mask ``voxels`` from a
    node-grid field ``u`` (nx+1, ny+1, nz+1, 3): shape (n, 8, 3) [m], C order of the voxels
    (or of the voxel indices ``idx`` (n, 3), when given, in their order)."""
    if idx is None:
        idx = np.argwhere(voxels)
    return np.ascontiguousarray(
        np.stack(
            [u[idx[:, 0] + c[0], idx[:, 1] + c[1], idx[:, 2] + c[2]] for c in CORNERS], axis=1
        ),
        dtype=np.float64,
    )


def min_jacobian(model: VoxelModel, u: np.ndarray, voxels: np.ndarray | None = None) -> float:
    """Smallest ``det F`` at the corners of the solid voxels (of ``voxels``, default all) for a
    node-grid displacement ``u``.

    ``<= 0``: a voxel is inverted, and the state is no admissible equilibrium however small its
    residual (St Venant-Kirchhoff loses stability in compression at a stretch of 1/sqrt(3) and,
    inverted, stiffens again: a point load drives it there).

    Parameters
    ----------
    model : VoxelModel
    u : ndarray, shape (nx+1, ny+1, nz+1, 3)
        [m]
    voxels : ndarray of bool, shape (nx, ny, nz), optional
        Where to look (intersected with the solid voxels).

    Returns
    -------
    float
        1 for no deformation; +inf for a model with no solid voxel (looked at).
    """
    return _blocked_min(min_jacobians, model, u, voxels)


def _blocked_min(
    per_voxel: Callable[[np.ndarray, np.ndarray], np.ndarray],
    model: VoxelModel,
    u: np.ndarray,
    voxels: np.ndarray | None,
) -> float:
    """The least of ``per_voxel(corner displacements, corner gradients)`` over the solid voxels
    of ``voxels`` (+inf if none), :data:`BLOCK_VOXELS` voxels at a time."""
    mask = model.solid if voxels is None else model.solid & voxels
    idx = np.argwhere(mask)
    if not len(idx):
        return math.inf
    dNc = corner_gradients(model.l0)
    return min(
        float(
            per_voxel(element_displacements(model, u, mask, idx[lo : lo + BLOCK_VOXELS]), dNc).min()
        )
        for lo in range(0, len(idx), BLOCK_VOXELS)
    )


def min_stretch(model: VoxelModel, u: np.ndarray, voxels: np.ndarray | None = None) -> float:
    """Smallest principal stretch (``sqrt`` of the smallest eigenvalue of ``C = F^T F``) at the
    corners of the solid voxels of ``voxels`` (default: every solid voxel) for a node-grid
    displacement ``u``, with ``F`` the corner Jacobians of :func:`min_jacobian`.

    St Venant-Kirchhoff's uniaxial compressive stress peaks at a stretch of 1/sqrt(3) = 0.577
    and falls beyond it (the material softens, then inverts): a stretch well above it (the
    load-pad rule asks 0.8, docs/conventions.md) is material still on its stiffening side.
    An inverted corner has a positive stretch too; read it with :func:`min_jacobian`.
    Parameters as :func:`min_jacobian`'s; returns 1 for no deformation or a rigid motion, +inf
    if no solid voxel is looked at.
    """
    return _blocked_min(min_stretches, model, u, voxels)


__all__ = [
    "corner_gradients",
    "element_displacements",
    "min_jacobian",
    "min_jacobians",
    "min_stretch",
    "min_stretches",
    "shape_gradients",
]
