"""HMPS particle solver (FORMULATION.md §2): lattice, numba kernels, FIRE / kinetic relaxation."""

from .lattice import Lattice, LatticeError, build_lattice, stencil
from .solver import HMPSBackend, HMPSDivergence, HMPSParams

__all__ = ["HMPSBackend", "HMPSDivergence", "HMPSParams", "Lattice", "LatticeError", "build_lattice", "stencil"]
