"""The protocol every analysis backend implements (HMPS, linear FEM, Total-Lagrangian FEM)."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from .model import VoxelModel
from .response import Response


@runtime_checkable
class Backend(Protocol):
    """A static solver of a :class:`VoxelModel`.

    Attributes
    ----------
    name : str
        The registry name (``"hmps"``, ``"fem-linear"``, ``"fem-tl"``).
    """

    name: str

    def solve(self, model: VoxelModel, load_factor: float = 1.0, initial: Response | None = None) -> Response:
        """Solve for static equilibrium under ``load_factor`` times the model's loads.

        Parameters
        ----------
        model : VoxelModel
            The model; only its solid voxels carry material.
        load_factor : float
            Multiplier of ``model.loads``.
        initial : Response, optional
            A previous equilibrium to start from (warm start); nodes absent from it start
            at zero displacement.

        Returns
        -------
        Response
            Displacements on the full node grid, element energies, compliance.
        """
        ...
