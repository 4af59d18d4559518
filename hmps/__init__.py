"""HMPS particle solver (FORMULATION.md §2): lattice, numba kernels, FIRE / kinetic relaxation,
Newton-Krylov on the HMPS energy, arc-length path following to limit points."""

from .arclength import LimitPointResult, PathPoint
from .lattice import Lattice, LatticeError, build_lattice, stencil
from .solver import HMPSBackend, HMPSDivergence, HMPSParams

__all__ = ["HMPSBackend", "HMPSDivergence", "HMPSParams", "Lattice", "LatticeError", "LimitPointResult", "PathPoint", "build_lattice", "stencil"]
