"""Voxel FEM reference (docs/formulation.md §3): linear and Total-Lagrangian hexahedra,
arc-length."""

from .arclength import (
    ArcLengthResult,
    Imperfection,
    buckled_limit_load,
    imperfect_model,
    limit_load,
)
from .assembly import FEMError
from .linear import LinearFEMBackend
from .total_lagrangian import TotalLagrangianBackend

__all__ = [
    "ArcLengthResult",
    "FEMError",
    "Imperfection",
    "LinearFEMBackend",
    "TotalLagrangianBackend",
    "buckled_limit_load",
    "imperfect_model",
    "limit_load",
]
