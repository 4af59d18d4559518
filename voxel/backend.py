"""The protocol every analysis backend implements (HMPS, linear FEM, Total-Lagrangian FEM),
and the capabilities some of them declare.

:class:`Backend` is what the optimiser needs of any backend: a static solve.  The judgement,
the ranking and the checkpoints use more where a backend has it; each such capability is a
protocol below, tested with ``isinstance`` (a backend declares a capability by implementing
its methods):

=============================  ==============================================  ==============
capability                     what uses it                                    implemented by
=============================  ==============================================  ==============
:class:`TangentProducts`       the judgement's eigen- and rate solves, matrix  ``hmps``
                               free, with the backend's Newton multigrid
:class:`AssembledTangent`      the same solves on an assembled tangent         ``fem-tl``
:class:`SharedPreconditioner`  one ``K_0^-1`` per design for the backend's     ``hmps``
                               solves and the judgement's
:class:`HeldState`             state carried from one design to the next,      ``hmps``
                               kept in a run's checkpoint
:class:`DesignRanking`         removal energies of the design voxels (the      ``hmps``
                               ranking of IESO), where they differ from the
                               response's element energies
:class:`RampOptions`           the solver settings of a judgement's load ramp  ``hmps``
=============================  ==============================================  ==============
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import numpy as np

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

    def solve(
        self, model: VoxelModel, load_factor: float = 1.0, initial: Response | None = None
    ) -> Response:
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


@runtime_checkable
class TangentProducts(Protocol):
    """A backend whose tangent stiffness ``K_t(u)`` is a matrix-free product."""

    def tangent_operator(
        self, model: VoxelModel, u_nodes: np.ndarray, entries: np.ndarray
    ) -> Callable[[np.ndarray], np.ndarray]:
        """``v -> K_t(u) v`` on the DOFs ``entries`` (flat indices into the (n_nodes, 3) grid
        field) at the node-grid displacement ``u_nodes`` [m]; products in N/m x m = N."""
        ...

    def tangent_multigrid(self, model: VoxelModel) -> Any:
        """The backend's Newton multigrid for ``model`` (bindable to a tangent), or None where
        its solves do not take one."""
        ...


@runtime_checkable
class AssembledTangent(Protocol):
    """A backend whose nonlinear system assembles its tangent (``system(model).evaluate(u)``
    returns the residual, the sparse ``K_t`` and the element energies)."""

    def system(self, model: VoxelModel) -> Any:
        """The assembled nonlinear system of ``model``."""
        ...


@runtime_checkable
class SharedPreconditioner(Protocol):
    """A backend that keeps one ``K_0^-1`` per design for its own solves, which the
    judgement's linear solves may share."""

    def preconditioner(self, model: VoxelModel) -> Any:
        """The backend's ``K_0^-1`` of ``model`` (a
        :class:`numerics.precondition.Preconditioner`)."""
        ...


@runtime_checkable
class HeldState(Protocol):
    """A backend that carries state from one design to the next (a run's checkpoint keeps it)."""

    def held_state(self) -> dict[str, np.ndarray]:
        """The state to save, as named arrays."""
        ...

    def restore_held_state(self, model: VoxelModel, state: dict[str, np.ndarray]) -> None:
        """Take back a state saved by :meth:`held_state` for ``model``."""
        ...


@runtime_checkable
class DesignRanking(Protocol):
    """A backend that ranks the design voxels by its own removal energies."""

    def design_energies(self, model: VoxelModel, response: Response) -> np.ndarray:
        """The energy [J] each voxel's removal frees, on the voxel grid ``model.shape``."""
        ...


@runtime_checkable
class RampOptions(Protocol):
    """A backend whose judgement ramps solve with settings of their own."""

    def ramp_options(self) -> dict[str, Any]:
        """Keyword arguments of :meth:`Backend.solve` for the states of a judgement's ramp."""
        ...
