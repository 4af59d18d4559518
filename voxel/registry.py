"""The registry of problems: what ``[model] problem = NAME`` may name, and how each is read,
built, shown and written back.

The built-in problems are :mod:`voxel.problems`'s factories (one flat ``[model]`` table of
keyword parameters each); the user's own box is :mod:`voxel.box`'s hooks.  :mod:`voxel.config`,
``show`` and the run folder's identity reach a problem only through its :class:`Problem` here.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import box
from . import problems as pm
from .model import STEEL, Material, VoxelModel
from .shapes import BLOCK_SHAPES
from .spec import build as build_params
from .spec import known_keys, table_lines


@dataclass(frozen=True)
class Problem:
    """A registered problem: what ``[model] problem = NAME`` reads, builds, shows and writes.

    A built-in is a model factory and the dataclass of its keyword parameters (a flat
    ``[model]`` table, read and written by :mod:`voxel.spec`: the hooks stay None).  A problem
    whose ``[model]`` table is more than that (the user's box: arrays of tables, an STL domain)
    gives its own hooks; :mod:`voxel.config`, ``show`` and the run folder's identity call them
    and nothing else, so a problem type is added in one file that calls :func:`register` (the
    box's hooks are :mod:`voxel.box`'s).

    Attributes
    ----------
    name : str
    factory : callable or None
        ``factory(**params, material=...)`` of a built-in (its docstring's first line heads its
        section of docs/config.md); None where ``builder`` builds.
    params : type
        The parameters' dataclass.
    shape : callable
        ``shape(params) -> (nx, ny, nz)``, without building the model (the size guard needs it
        for models too large to build).
    shapes : dict
        Named pre-cut initial shapes (``[optimizer] initial = NAME``, :mod:`voxel.shapes`):
        model -> solid (nx, ny, nz).
    parser : callable, optional
        ``parser(table, base) -> params``: the ``[model]`` table without ``problem`` and the
        folder relative paths are read from; raises ``ValueError`` whose message names the key
        or entry.
    dumper : callable, optional
        ``dumper(params) -> list of str``: the ``[model]`` table as TOML lines that ``parser``
        reads back (``config.resolved.toml``, and what a resume compares).
    builder : callable, optional
        ``builder(params, material) -> VoxelModel``; raises ``ValueError`` naming the entry.
    describer : callable, optional
        ``describer(params, model) -> [(label, text)]``: extra rows of ``hmps-topopt show``.
    origin : callable, optional
        ``origin(params) -> ndarray (3,)``: where node (0, 0, 0) lies in the frame the problem is
        written in [m] (an STL start is read in it); None: the origin.
    reference : str
        Its section of docs/config.md when it is not one flat table of keys.
    """

    name: str
    factory: Callable[..., VoxelModel] | None
    params: type
    shape: Callable[[Any], tuple[int, int, int]]
    shapes: dict[str, Callable[[VoxelModel], np.ndarray]] = field(default_factory=dict)
    parser: Callable[[dict[str, Any], str], Any] | None = None
    dumper: Callable[[Any], list[str]] | None = None
    builder: Callable[[Any, Material], VoxelModel] | None = None
    describer: Callable[[Any, VoxelModel], list[tuple[str, str]]] | None = None
    origin: Callable[[Any], np.ndarray] | None = None
    reference: str = ""

    def parse(self, table: dict[str, Any], base: str = ".") -> Any:
        """The parameters of a ``[model]`` table (without ``problem``; ``base``: the folder relative
        paths are read from).

        Raises
        ------
        ValueError
            Naming the key ("[model] unknown key ...; known keys: ...") or the table and entry.
        """
        if self.parser is not None:
            return self.parser(table, base)
        try:
            return build_params(self.params, table)
        except KeyError as exc:
            raise ValueError(
                f"[model] unknown key {exc.args[0]!r}; known keys: "
                f"{', '.join(known_keys(self.params))}"
            ) from None
        except ValueError as exc:
            raise ValueError(f"[model] {exc}") from None

    def dump(self, params: Any) -> list[str]:
        """The ``[model]`` table of ``params`` as TOML lines (a blank line last), read back by
        :meth:`parse`."""
        if self.dumper is not None:
            return self.dumper(params) + [""]
        return table_lines("model", params, {"problem": self.name})

    def build(self, params: Any, material: Material = STEEL) -> VoxelModel:
        """The model of ``params`` (an instance of :attr:`params`).

        Raises
        ------
        ValueError
            Parameters valid one by one but not together (e.g. a scale too small), the message
            naming the table.
        """
        if not isinstance(params, self.params):
            raise TypeError(
                f"params for {self.name!r} must be {self.params.__name__}, got "
                f"{type(params).__name__}"
            )
        if self.builder is not None:
            return self.builder(params, material)
        assert self.factory is not None
        try:
            return self.factory(**dataclasses.asdict(params), material=material)
        except ValueError as exc:
            raise ValueError(f"[model] {exc}") from None

    def box_shape(self, params: Any) -> tuple[int, int, int]:
        """:attr:`shape` of ``params``; its errors name the table, as :meth:`build`'s do."""
        try:
            return self.shape(params)
        except ValueError as exc:
            if self.parser is not None:  # a hooked problem's message names its table already
                raise
            raise ValueError(f"[model] {exc}") from None


#: Every problem ``[model] problem = NAME`` may name: the built-ins and the user's box.
PROBLEMS: dict[str, Problem] = {
    "clamped_beam": Problem("clamped_beam", pm.clamped_beam, pm.ClampedBeamParams, pm.beam_shape),
    "corner_block": Problem(
        "corner_block", pm.corner_block, pm.CornerBlockParams, pm.block_shape, BLOCK_SHAPES
    ),
    "cantilever": Problem(
        "cantilever", pm.cantilever, pm.CantileverParams, lambda p: (2 + p.nx, p.ny, p.nz)
    ),
    "arch": Problem(
        "arch",
        pm.arch,
        pm.ArchParams,
        lambda p: (p.span + 2 * pm.SUPPORT_VOXELS, p.rise + p.thickness, 1),
    ),
    "box": Problem(
        "box",
        None,
        box.BoxParams,
        box.domain_shape,
        parser=box.parse,
        dumper=box.dumps,
        builder=box.build,
        describer=box.describe,
        origin=box.frame_origin,
        reference=box.REFERENCE,
    ),
}


def register(problem: Problem) -> None:
    """Add a problem to :data:`PROBLEMS` (a name may be registered once: re-registering the same
    object, as a module reload does, is allowed).

    Raises
    ------
    ValueError
        Another problem of that name is registered.
    """
    old = PROBLEMS.get(problem.name)
    if old is not None and old is not problem and (old.params is not problem.params):
        raise ValueError(f"a problem named {problem.name!r} is already registered")
    PROBLEMS[problem.name] = problem


def build_model(problem: str, params: Any = None, material: Material = STEEL) -> VoxelModel:
    """Build a registered problem.

    Parameters
    ----------
    problem : str
        A key of :data:`PROBLEMS`.
    params : dataclass instance, optional
        An instance of that problem's parameter class; defaults to its defaults (a problem
        whose parameters have required fields, the box, needs them given).
    material : Material
        Elastic constants.
    """
    if problem not in PROBLEMS:
        raise ValueError(f"unknown problem {problem!r}; known: {', '.join(PROBLEMS)}")
    entry = PROBLEMS[problem]
    return entry.build(entry.params() if params is None else params, material)
