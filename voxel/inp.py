"""A voxel model as a CalculiX / Abaqus input deck (``.inp``).

The deck holds the model the workbench analyses, element for element: the active nodes, the
solid voxels as 8-node linear hexahedra (``C3D8``, whose corner order is VTK's, :data:`CORNERS`),
one node set per supported component with its ``*BOUNDARY``, the loaded nodes with their
``*CLOAD`` at the load factor, the material (``*ELASTIC``, ``*DENSITY``) and one step:

``"linear"``
    ``*STATIC``, small deformation (the ``fem-linear`` backend);
``"nlgeom"``
    ``*STEP, NLGEOM`` with ``*STATIC`` increments: finite deformation, whose elastic material
    is St Venant-Kirchhoff in CalculiX as in ``fem-tl`` and HMPS;
``"buckle"``
    ``*BUCKLE``: linear buckling factors of the load (information only: the workbench judges
    the loading path, docs/formulation.md §5, and linear buckling is not that path).

Units are SI throughout (m, N, Pa, kg/m^3), named in the deck's heading.  CalculiX reads only
the first 20 characters of a number and says nothing of the rest, so every number is written in
at most 20 (:func:`number`: 13 significant digits, 5e-14 relative).  Outputs: ``*NODE PRINT``
of the displacements of every node and the reaction forces of the supported ones (``.dat``), and
``*NODE FILE`` / ``*EL FILE`` of displacements, stresses and strains (``.frd``, for CalculiX
GraphiX or converters to ParaView).

The model's symmetry planes are the optimiser's (mirror orbits of the design), not boundary
conditions: the deck is the whole model, as the backends analyse it.
"""

from __future__ import annotations

import logging
import textwrap
from pathlib import Path

import numpy as np

from .io import atomic_write_text
from .model import Material, VoxelModel

log = logging.getLogger(__name__)

#: Steps a deck may hold (module docstring).
STEPS = ("linear", "nlgeom", "buckle")
#: CalculiX reads at most this many characters of a number (and ignores the rest silently).
NUMBER_WIDTH = 20
#: Longest line CalculiX reads (Abaqus: 256).
LINE_WIDTH = 132
#: Entries per data line of a set: CalculiX and Abaqus take at most 16 per line.
PER_LINE = 16
#: ``*STATIC`` of the ``nlgeom`` step: initial increment, period, minimum and maximum increment
#: (fractions of the load): 0.05 starts where fem-tl's 20 increments would, 1e-5 lets CalculiX
#: cut 12 times before it gives up, and 0.25 lets it take four steps on a mild path.
NLGEOM_INCREMENTS = (0.05, 1.0, 1e-5, 0.25)
#: Most increments of the ``nlgeom`` step (CalculiX's default, 100, stops a path cut often).
NLGEOM_MAX_INCREMENTS = 1000
#: Buckling factors the ``buckle`` step asks for.
BUCKLE_MODES = 3


class InpError(ValueError):
    """A model or value the deck cannot hold."""


def number(x: float) -> str:
    """``x`` in at most :data:`NUMBER_WIDTH` characters, 13 significant digits (``%.12e``).

    Raises
    ------
    InpError
        If ``x`` is not finite.
    """
    x = float(x)
    if not np.isfinite(x):
        raise InpError(f"cannot write {x!r} in a deck")
    text = f"{x:.12e}"
    assert len(text) <= NUMBER_WIDTH, text  # -d.dddddddddddde-ddd is 20
    return text


def _lines(ids: np.ndarray) -> list[str]:
    return [
        ", ".join(str(int(i)) for i in ids[k : k + PER_LINE]) for k in range(0, len(ids), PER_LINE)
    ]


def _heading(
    model: VoxelModel, load_factor: float, step: str, source: str, n_solid: int
) -> list[str]:
    """The deck's ``*HEADING`` and its comment lines: the model, its size, units and step."""
    nx, ny, nz = model.shape
    about = (
        f"{model.name or 'voxel model'}{f' from {source}' if source else ''}: {nx} x {ny} x {nz} "
        f"voxels of {number(model.l0)} m, "
        f"{n_solid} C3D8, load factor {number(load_factor)}, {step} step; units m, N, "
        "Pa, kg/m^3 (written by hmps-topopt export). "
        "Symmetry planes of the model are the optimiser's mirror orbits, not boundary conditions: "
        "this is the whole model."
    )
    out = ["*HEADING", f"{model.name or 'voxel model'}: units m, N, Pa"[:LINE_WIDTH]]
    out += ["** " + ln for ln in textwrap.wrap(about, LINE_WIDTH - 3)]
    return out


def _sets(
    number_of: np.ndarray, fixed: np.ndarray, force: np.ndarray, active: np.ndarray
) -> tuple[list[str], list[str], np.ndarray]:
    """The node sets of the clamped components and of the loaded nodes; the ``*BOUNDARY`` lines
    and the loaded nodes (grid node ids)."""
    out: list[str] = []
    boundary = []
    for c, name in enumerate("XYZ"):
        nodes = number_of[np.flatnonzero(fixed[:, c])]
        if len(nodes):
            out.append(f"*NSET, NSET=FIX_{name}")
            out += _lines(nodes)
            boundary.append(f"FIX_{name}, {c + 1}, {c + 1}")
    loaded = np.flatnonzero((force != 0.0).any(axis=1) & active)
    if len(loaded):
        out.append("*NSET, NSET=LOADED")
        out += _lines(number_of[loaded])
    return out, boundary, loaded


def _material(m: Material) -> list[str]:
    """The material and the solid section of every element."""
    return [
        "*MATERIAL, NAME=VOXEL",
        "*ELASTIC",
        f"{number(m.E)}, {number(m.nu)}",
        "*DENSITY",
        number(m.rho),
        "*SOLID SECTION, ELSET=EALL, MATERIAL=VOXEL",
        "",
    ]


def _step(
    step: str, number_of: np.ndarray, force: np.ndarray, loaded: np.ndarray, boundary: list[str]
) -> list[str]:
    """The boundary conditions and the analysis step with its loads and outputs."""
    out: list[str] = []
    if boundary:
        out += ["*BOUNDARY", *boundary]
    if step == "nlgeom":
        out += [
            f"*STEP, NLGEOM, INC={NLGEOM_MAX_INCREMENTS}",
            "*STATIC",
            ", ".join(number(v) for v in NLGEOM_INCREMENTS),
        ]
    elif step == "buckle":
        out += ["*STEP", "*BUCKLE", f"{BUCKLE_MODES}"]
    else:
        out += ["*STEP", "*STATIC"]
    if len(loaded):
        out.append("*CLOAD")
        for n in loaded:
            out += [
                f"{number_of[n]}, {c + 1}, {number(force[n, c])}"
                for c in range(3)
                if force[n, c] != 0.0
            ]
    if step != "buckle":
        out += ["*NODE PRINT, NSET=NALL", "U"]
        if boundary:
            out += ["*NODE PRINT, NSET=NALL, TOTALS=ONLY", "RF"]
    out += ["*NODE FILE", "U", "*EL FILE", "S, E", "*END STEP", ""]
    return out


def deck(
    model: VoxelModel, load_factor: float = 1.0, step: str = "linear", source: str = ""
) -> str:
    """The ``.inp`` text of ``model`` at ``load_factor`` with one ``step`` (module docstring).

    Parameters
    ----------
    model : VoxelModel
        The voxel model (its solid voxels become the elements).
    load_factor : float
        Multiplier alpha of the model's loads (> 0).
    step : {"linear", "nlgeom", "buckle"}
        The analysis step.
    source : str
        What the heading names as the model's origin (a configuration file).

    Returns
    -------
    str
        The deck; node ``n`` of the deck is the ``n``-th active node in the order of the
        flattened (nx+1, ny+1, nz+1) grid, element ``e`` the ``e``-th solid voxel in the order of
        the flattened (nx, ny, nz) grid.

    Raises
    ------
    InpError
        An unknown step, or a load factor that is not a positive number.
    """
    if step not in STEPS:
        raise InpError(f"step must be one of {', '.join(STEPS)}, got {step!r}")
    if not (np.isfinite(load_factor) and load_factor > 0):
        raise InpError(f"the load factor must be a positive number, got {load_factor!r}")
    solid = model.solid.reshape(-1)  # a VoxelModel has at least one solid voxel
    active = model.active_nodes.reshape(-1)
    number_of = np.zeros(model.n_nodes, dtype=np.int64)
    number_of[active] = np.arange(1, int(active.sum()) + 1)
    coords = model.node_coordinates().reshape(-1, 3)[active]
    conn = number_of[model.voxel_nodes()[solid]]
    fixed = model.effective_fixed.reshape(-1, 3)
    force = model.external_force(load_factor).reshape(-1, 3)
    lost = (force != 0.0).any(axis=1) & ~active
    if lost.any():  # the backends leave them out too: a load on no solid voxel acts on nothing
        log.warning(
            "%d loaded nodes touch no solid voxel and are left out of the deck, as every backend "
            "leaves them out",
            int(lost.sum()),
        )
    out = _heading(model, load_factor, step, source, int(solid.sum()))
    out.append("*NODE, NSET=NALL")
    out += [f"{i + 1}, {number(x)}, {number(y)}, {number(z)}" for i, (x, y, z) in enumerate(coords)]
    out.append("*ELEMENT, TYPE=C3D8, ELSET=EALL")
    out += [f"{e + 1}, " + ", ".join(str(int(n)) for n in row) for e, row in enumerate(conn)]
    sets, boundary, loaded = _sets(number_of, fixed, force, active)
    out += sets
    out += _material(model.material)
    out += _step(step, number_of, force, loaded, boundary)
    return "\n".join(out)


def write_inp(
    path: str | Path,
    model: VoxelModel,
    load_factor: float = 1.0,
    step: str = "linear",
    source: str = "",
) -> Path:
    """Write :func:`deck` to ``path`` (atomically: a partial deck never has the name).

    Returns
    -------
    Path
        ``path``.
    """
    path = Path(path)
    atomic_write_text(path, deck(model, load_factor, step, source))
    return path
