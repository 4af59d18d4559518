"""Connectivity of a voxel design: face-connected parts and whether the supports hold them.

A part is a face-connected set of solid voxels (voxels sharing only an edge or a node are
hinged to each other, not joined).  A part is *held* if no rigid-body motion of it is
compatible with its supports: the six rigid-body modes evaluated at its supported
components have rank 6.  This one criterion serves every model: the plane beam fixes z on
every node, yet a floating island of it is not held (it can still translate in x, y and
turn about z).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.ndimage

from .model import CORNERS, VoxelModel

#: 6-connectivity (faces) of voxels.
FACE = scipy.ndimage.generate_binary_structure(3, 1)


@dataclass(frozen=True)
class Parts:
    """Face-connected parts of a design.

    Attributes
    ----------
    labels : ndarray of int32, shape (nx, ny, nz)
        Part of each voxel (0 for voids), 1..n.
    free_modes : ndarray of int64, shape (n + 1,)
        Rigid-body motions the supports leave free, per part (index 0 unused).
    """

    labels: np.ndarray
    free_modes: np.ndarray

    @property
    def n_parts(self) -> int:
        """Number of parts."""
        return int(len(self.free_modes) - 1)

    @property
    def held(self) -> np.ndarray:
        """Whether each part (index 1..n) is held by its supports, bool (n + 1,)."""
        out = self.free_modes == 0
        out[0] = False
        return out

    def held_voxels(self) -> np.ndarray:
        """Solid voxels of held parts, bool (nx, ny, nz)."""
        return self.held[self.labels] & (self.labels > 0)


def rigid_body_modes(points: np.ndarray) -> np.ndarray:
    """The six rigid-body motions evaluated at ``points``.

    Parameters
    ----------
    points : ndarray, shape (N, 3)
        Positions relative to a centre, in any length unit (the rotation columns scale with it).

    Returns
    -------
    ndarray, shape (N, 3, 6)
        ``[:, c, m]``: component ``c`` of mode ``m``; modes 0-2 translate along x, y, z, modes
        3-5 rotate about x, y, z (``w x r``: (0, -z, y), (z, 0, -x), (-y, x, 0)).
    """
    p = np.asarray(points, dtype=np.float64)
    B = np.zeros((len(p), 3, 6))
    for c in range(3):
        B[:, c, c] = 1.0
    B[:, 1, 3], B[:, 2, 3] = -p[:, 2], p[:, 1]
    B[:, 0, 4], B[:, 2, 4] = p[:, 2], -p[:, 0]
    B[:, 0, 5], B[:, 1, 5] = -p[:, 1], p[:, 0]
    return B


def parts(model: VoxelModel, solid: np.ndarray | None = None) -> Parts:
    """The face-connected parts of ``solid`` (default: the model's) and their rigid-body freedom.

    Parameters
    ----------
    model : VoxelModel
        Supplies the grid, supports and voxel size.
    solid : ndarray of bool, shape (nx, ny, nz), optional
        A candidate design (need not be a valid model: used while the optimiser updates).
    """
    solid = model.solid if solid is None else solid
    labels, n = scipy.ndimage.label(solid, structure=FACE)
    G = np.zeros((n + 1, 6, 6))
    nx, ny, nz = model.shape
    X = model.node_coordinates()
    centre = 0.5 * np.array(model.shape, dtype=np.float64) * model.l0
    for dx, dy, dz in CORNERS:  # corner (dx, dy, dz) of every voxel: a node counts once per voxel
        sl = (slice(dx, dx + nx), slice(dy, dy + ny), slice(dz, dz + nz))
        node_fixed = model.fixed[sl]
        pos = (X[sl] - centre) / model.l0  # rotation arms in units of l0
        for comp in range(3):
            mask = node_fixed[..., comp] & (labels > 0)
            if not mask.any():
                continue
            rows = rigid_body_modes(pos[mask])[:, comp, :]  # the modes' component at each support
            np.add.at(G, labels[mask], rows[:, :, None] * rows[:, None, :])
    free = np.zeros(n + 1, dtype=np.int64)
    for part in range(1, n + 1):
        ev = np.linalg.eigvalsh(G[part])
        # R^T R of unit-scaled modes: a held part has eigenvalues >= ~1; 1e-9 of the largest is
        # round-off
        free[part] = int(np.sum(ev <= 1e-9 * max(ev[-1], 1.0)))
    return Parts(labels=labels.astype(np.int32), free_modes=free)
