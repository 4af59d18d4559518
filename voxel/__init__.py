"""The shared voxel model, solve result, backend protocol, problems (the built-ins and the user's
box), configuration and I/O (VTU / PVD / STL / npz).  The numerics both backends share are in
:mod:`numerics`, one layer up."""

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
