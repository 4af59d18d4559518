"""Named pre-cut initial shapes (the paper's method 2, Fig. 13 models 1-3).

The paper starts finite-deformation CA-IESO from three pre-cut models of the corner block whose
pictures are not in its text.  These are **our** three, each from one geometric rule an engineer
would sketch for a load at the top-face centre carried to four corner columns (docs/conventions.md,
"Pre-cut initial shapes", with pictures):

* ``shell``: a dome under the load pad, ``y_s(r) = ny (1 - (r / R)^2)`` with ``r`` the horizontal
  distance from the block's axis and ``R`` that of the columns' inner corners, so it springs from
  the column feet and its crown is the pad; normal thickness ``max(2, ceil(ny / 6))`` voxels.
* ``legs``: four straight round struts from under the pad to the inner foot of each column,
  diameter ``ceil(ny / 3)`` voxels (a tetrapod: the load goes down the legs in compression).
* ``frustum``: a solid square pyramid frustum, its top the pad widened by one voxel each side,
  its half-width growing linearly to ``n / 2`` at the floor (voxel centres inside: on the full
  block the bottom layer's outer ring stays void, as the slope ``(n/2 - a) / ny > 1`` puts the
  lowest centres just inside it; it still meets the columns).

Every shape is a union with the model's fixed-solid voxels (the columns and the pad), so it keeps
every support and the load pad, and it is symmetric about both mirror planes (and the diagonal):
each rule is a function of ``|x - c|`` and ``|z - c|`` about the block's axis ``c = n / 2``.  The
rules are written in the model's own voxel counts, so a shape is the same sketch at every scale.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from .model import FIXED_SOLID, VoxelModel

#: the support columns' side in voxels (voxel.problems.SUPPORT_VOXELS; not imported: problems
#: imports us)
COLUMN = 2


def _frame(model: VoxelModel) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, int]:
    """Voxel-centre offsets from the block's vertical axis, in voxels: ``|dx|``, ``y``, ``|dz|``
    (each (nx, ny, nz)), the block's side ``n`` and height ``ny``."""
    nx, ny, nz = model.shape
    i, j, k = np.indices(model.shape, dtype=np.float64) + 0.5
    return np.abs(i - 0.5 * nx), j, np.abs(k - 0.5 * nz), nx, ny


def _pad_half(model: VoxelModel) -> float:
    """Half the load pad's side in voxels (the loaded voxels' extent in x)."""
    loaded = np.any(model.loads != 0.0, axis=-1)
    idx = np.flatnonzero(loaded.any(axis=(1, 2)))
    return 0.5 * (idx.max() - idx.min())  # node lines: a w-voxel pad spans w + 1 of them


def _with_fixed(model: VoxelModel, mask: np.ndarray) -> np.ndarray:
    return mask | (model.kind == FIXED_SOLID)


def block_shell(model: VoxelModel) -> np.ndarray:
    """The dome under the pad (module docstring), bool (nx, ny, nz)."""
    dx, y, dz, n, ny = _frame(model)
    R = (0.5 * n - COLUMN) * math.sqrt(2.0)  # the columns' inner corners
    r = np.hypot(dx, dz)
    ys = ny * (1.0 - (r / R) ** 2)
    # |grad y_s|: a vertical half-thickness t/2 sqrt(1 + slope^2) is t/2 normal to the dome
    slope = 2.0 * ny * r / R**2
    t = max(
        2,
        math.ceil(ny / 6.0),
        # 2: one voxel leaves the crown and the springings hinged on edges on a small block
        # (scale 0.2)
    )
    return _with_fixed(
        model, (np.abs(y - ys) <= 0.5 * t * np.sqrt(1.0 + slope**2)) & (ys > -0.5 * t)
    )


def block_legs(model: VoxelModel) -> np.ndarray:
    """Four struts from under the pad to the columns' inner feet (module docstring), bool (nx, ny,
    nz)."""
    dx, y, dz, n, ny = _frame(model)
    d = math.ceil(ny / 3.0)
    # (|dx|, y, |dz|): on the axis, the strut's radius under the top face
    top = np.array([0.0, ny - 0.5 * d, 0.0])
    # beside the inner corner of a column's foot
    foot = np.array([0.5 * n - COLUMN, 0.5 * d, 0.5 * n - COLUMN])
    p = np.stack([dx, y, dz], axis=-1)
    ab = foot - top
    s = np.clip((p - top) @ ab / float(ab @ ab), 0.0, 1.0)
    # |dx|, |dz| fold the four legs onto one
    dist = np.linalg.norm(p - (top + s[..., None] * ab), axis=-1)
    return _with_fixed(model, dist <= 0.5 * d)


def block_frustum(model: VoxelModel) -> np.ndarray:
    """The solid pyramid frustum from the pad to the whole base (module docstring), bool (nx, ny,
    nz)."""
    dx, y, dz, n, ny = _frame(model)
    a = _pad_half(model) + 1.0
    half = a + (0.5 * n - a) * (1.0 - y / ny)
    return _with_fixed(model, (dx <= half) & (dz <= half))


#: The corner block's named shapes (``[optimizer] initial = "shell"`` ...), in the paper's order of
#: models 1-3.
BLOCK_SHAPES: dict[str, Callable[[VoxelModel], np.ndarray]] = {
    "shell": block_shell,
    "legs": block_legs,
    "frustum": block_frustum,
}
