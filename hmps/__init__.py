"""HMPS particle solver (docs/formulation.md §2): the lattice of particles on the voxel corners and
its numba kernels; static equilibrium by Newton-Krylov on the HMPS energy, preconditioned by the
voxel multigrid or ``K_0^-1`` (the default, :mod:`hmps.newton`), or by the paper's kinetic
damping / FIRE relaxation; arc-length path following to limit points and bifurcations
(:mod:`hmps.arclength`).  Shares the voxel numerics with the FEM reference (:mod:`numerics`),
never imports it."""

from .arclength import LimitPointResult, PathPoint
from .lattice import Lattice, LatticeError, build_lattice, stencil
from .params import HMPSDivergence, HMPSParams
from .solver import HMPSBackend

__all__ = [
    "HMPSBackend",
    "HMPSDivergence",
    "HMPSParams",
    "Lattice",
    "LatticeError",
    "LimitPointResult",
    "PathPoint",
    "build_lattice",
    "stencil",
]
