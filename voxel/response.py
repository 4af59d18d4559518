"""The result of one static solve, common to every backend."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True, eq=False)
class Response:
    """Static equilibrium of a :class:`~voxel.model.VoxelModel` at one load factor.

    Parameters
    ----------
    u : ndarray of float64, shape (nx+1, ny+1, nz+1, 3)
        Nodal displacement [m]; 0 at inactive nodes.
    element_energy : ndarray of float64, shape (nx, ny, nz)
        Strain energy per voxel [J]; 0 for voids.
    compliance : float
        ``C = sum f . u`` at the solved load [J].
    strain_energy : float
        ``U`` [J] (for HMPS without the artificial term; that one goes in ``info``).
    load_factor : float
        The load factor ``alpha`` the loads were scaled by.
    converged : bool
        Whether the backend met its convergence criterion.  ``False`` is never silent:
        the backend also logs why.
    info : dict
        Backend specifics: steps, resets, residual, Newton iterations, wall seconds...
    active : ndarray of bool, shape (nx+1, ny+1, nz+1), optional
        The nodes that carried unknowns in this solve (the design's active nodes).  A warm
        start uses it to tell particles present in both designs from new ones.

    Raises
    ------
    ValueError
        If a field is not finite: NaN never leaves a backend inside a Response.
    """

    u: np.ndarray
    element_energy: np.ndarray
    compliance: float
    strain_energy: float
    load_factor: float
    converged: bool
    info: dict[str, Any] = field(default_factory=dict)
    active: np.ndarray | None = None

    def __post_init__(self) -> None:
        u = np.asarray(self.u, dtype=np.float64)
        e = np.asarray(self.element_energy, dtype=np.float64)
        if u.ndim != 4 or u.shape[-1] != 3:
            raise ValueError(f"u must have shape (nx+1, ny+1, nz+1, 3), got {u.shape}")
        if e.shape != tuple(n - 1 for n in u.shape[:3]):
            raise ValueError(
                f"element_energy must have shape {tuple(n - 1 for n in u.shape[:3])}, got {e.shape}"
            )
        if not np.isfinite(u).all():
            raise ValueError("u contains NaN or inf")
        if not np.isfinite(e).all():
            raise ValueError("element_energy contains NaN or inf")
        for name in ("compliance", "strain_energy", "load_factor"):
            value = float(getattr(self, name))
            if not math.isfinite(value):
                raise ValueError(f"{name} is not finite: {value}")
            object.__setattr__(self, name, value)
        u = u.copy()
        e = e.copy()
        u.setflags(write=False)
        e.setflags(write=False)
        object.__setattr__(self, "u", u)
        object.__setattr__(self, "element_energy", e)
        object.__setattr__(self, "converged", bool(self.converged))
        if self.active is not None:
            active = np.array(self.active, dtype=bool)
            if active.shape != u.shape[:3]:
                raise ValueError(f"active must have shape {u.shape[:3]}, got {active.shape}")
            active.setflags(write=False)
            object.__setattr__(self, "active", active)

    @property
    def max_displacement(self) -> float:
        """Largest nodal displacement magnitude [m]."""
        return float(np.sqrt((self.u**2).sum(axis=-1)).max())
