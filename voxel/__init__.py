"""The shared voxel model, solve result, backend protocol, problems, config and I/O."""

from .backend import Backend
from .model import CORNERS, DESIGN, FIXED_SOLID, FIXED_VOID, STEEL, Material, VoxelModel
from .response import Response

__all__ = [
    "Backend",
    "CORNERS",
    "DESIGN",
    "FIXED_SOLID",
    "FIXED_VOID",
    "Material",
    "Response",
    "STEEL",
    "VoxelModel",
]
