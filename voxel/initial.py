"""Where a CA-IESO run starts: ``[optimizer] initial`` (the paper's method 2).

The value is one of

* ``"full"`` (the default): the model's own solid, the full design domain (method 1);
* a design file: ``.npz`` as :func:`voxel.io.save_design` writes it (a run's ``best.npz``, a
  design of ``designs/``), or ``.vtu`` as :func:`voxel.io.write_vtu` writes it (``export``,
  the run's ``fields/``; with or without ``--solid-only``);
* an ``.stl`` solid in metres, in the model's frame (node (0, 0, 0) at the origin; for a box
  problem with an STL domain, that domain's frame), voxelised into the model's grid by the reader
  the box problem uses for its domain (a voxel is solid when its centre is inside the mesh);
* a named pre-cut shape of a problem that has them (:mod:`voxel.shapes`: the corner block's
  ``shell``, ``legs``, ``frustum``).

A relative file path is read from the configuration file's folder (the resolved configuration of a
run holds it absolute).  :func:`read_start` reads the start and checks it against the model before
any analysis; a start that does not fit is one :class:`StartError` naming what is wrong: another
grid, nothing solid, a fixed-solid voxel missing, a load pad or support cut off, a start that breaks
the model's mirror symmetry.  Solid voxels where the model has no domain (fixed void) are dropped,
with a note.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import scipy.ndimage

from .model import (
    AXES,
    DESIGN,
    FIXED_SOLID,
    FIXED_VOID,
    VoxelModel,
    mirror_field,
    node_counts,
    voxels_touching,
)

log = logging.getLogger(__name__)

FULL = "full"
#: the file kinds a start may be read from
SUFFIXES = (".npz", ".vtu", ".stl")
#: a .vtu cell's centre must sit this close to a voxel centre of the model's grid, in voxels (the
#: tool writes float64 node coordinates; 1e-6 leaves room for a float32 copy of a 1 m box at 1 mm)
GRID_TOL = 1e-6


class StartError(ValueError):
    """An initial design that cannot be read, or that does not fit the model."""


@dataclass(frozen=True)
class Start:
    """An initial design read and checked against its model.

    Attributes
    ----------
    solid : ndarray of bool, shape (nx, ny, nz)
        The start, the model's fixed-solid voxels included.
    source : str
        The ``initial`` value it came from.
    kind : str
        ``"file"``, ``"stl"`` or ``"shape"``.
    notes : tuple of str
        What the reader changed or noticed (solid outside the domain dropped; a start below the
        target volume).
    """

    solid: np.ndarray
    source: str
    kind: str
    notes: tuple[str, ...] = ()

    def line(self, model: VoxelModel) -> str:
        """One line for ``show`` and the run's report."""
        design = int(np.count_nonzero(self.solid & (model.kind == DESIGN)))
        what = {"file": "design file", "stl": "STL solid", "shape": "pre-cut shape"}[self.kind]
        text = (
            f"{what} {self.source}: {design} of {model.design_count} design voxels solid "
            f"({100.0 * design / max(model.design_count, 1):.1f} %)"
        )
        return text + "".join(f"; {n}" for n in self.notes)


def is_file(value: str) -> bool:
    """Whether an ``initial`` value names a file (by its suffix)."""
    return Path(value).suffix.lower() in SUFFIXES


def shape_names(problem: str) -> tuple[str, ...]:
    """The named pre-cut shapes of a problem (none for the box and most problems)."""
    from .registry import PROBLEMS

    entry = PROBLEMS.get(problem)
    return tuple(entry.shapes) if entry is not None else ()


def parse_value(value: Any, problem: str, base: str | Path = ".") -> str:
    """Validate an ``initial`` value when the configuration is read; a file path comes back
    absolute (relative to ``base``, the configuration's folder).

    Raises
    ------
    StartError
        Neither ``"full"``, a ``.npz``/``.vtu``/``.stl`` path, nor one of the problem's shapes.
    """
    if not isinstance(value, str) or not value:
        raise StartError(f"initial: expected a string, got {value!r}")
    if value == FULL:
        return value
    if is_file(value):
        # absolute, normalised, links not followed: a link keeps its own name (and suffix), and
        # the reader judges what it points to
        return os.path.abspath(Path(base) / value) if not Path(value).is_absolute() else value
    names = shape_names(problem)
    if value in names:
        return value
    allowed = ['"full"', "a .npz / .vtu / .stl file"] + [f'"{n}"' for n in names]
    suffix = Path(value).suffix
    hint = f" (a file must end in {', '.join(SUFFIXES)}, not {suffix!r})" if suffix else ""
    raise StartError(
        f"initial: {value!r} is not a start of problem {problem!r}{hint}; allowed: "
        f"{', '.join(allowed)}"
    )


def read_start(
    value: str, model: VoxelModel, problem: str, origin: np.ndarray | None = None
) -> Start | None:
    """Read the start ``value`` for ``model`` and check it (:func:`check_start`); None for
    ``"full"``.

    Parameters
    ----------
    value : str
        An ``initial`` value (:func:`parse_value`).
    model : VoxelModel
        The model the run analyses.
    problem : str
        Its problem name (for the named shapes).
    origin : ndarray of float64, shape (3,), optional
        The model's node (0, 0, 0) in the STL's frame [m]; default zero.

    Raises
    ------
    StartError
        An unreadable file, another grid, or a start :func:`check_start` refuses.
    """
    if value == FULL:
        return None
    notes: list[str] = []
    if is_file(value):
        path = Path(value)
        if not path.exists():
            raise StartError(f"initial: {path}: no such file")
        suffix = path.suffix.lower()
        if suffix == ".npz":
            from . import io

            try:
                solid = io.load_design(path, model).solid
            except ValueError as exc:
                grid = "another grid: " if "does not match" in str(exc) else ""
                raise StartError(f"initial: {grid}{exc}") from None
            kind = "file"
        elif suffix == ".vtu":
            solid, kind = _read_vtu(path, model), "file"
        else:
            solid, kind = (
                _read_stl(
                    path,
                    model,
                    np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64),
                ),
                "stl",
            )
        where = str(path)
    else:
        from .registry import PROBLEMS

        shapes = PROBLEMS[problem].shapes if problem in PROBLEMS else {}
        if value not in shapes:
            raise StartError(
                f"initial: {value!r} is not a shape of problem {problem!r}; its shapes: "
                f"{', '.join(shapes) or 'none'}"
            )
        solid, kind, where = shapes[value](model), "shape", value
    outside = solid & (model.kind == FIXED_VOID)
    if outside.any():
        notes.append(f"{int(outside.sum())} solid voxels outside the model's domain dropped")
        solid = solid & ~outside
    check_start(model, solid, where)
    return Start(solid=solid, source=where, kind=kind, notes=tuple(notes))


def check_start(model: VoxelModel, solid: np.ndarray, what: str = "the start") -> None:
    """Refuse a start that does not fit ``model``: one :class:`StartError` naming the first problem.

    In this order: another grid; nothing solid (no design voxel solid); a fixed-solid voxel left
    void; a loaded node with no solid voxel (the load pad cut); a support with no solid voxel (a
    support cut off: per component, each face-connected group of voxels touching nodes supported in
    it is one support, and a component supported on every node is a constraint, not a support);
    a start whose mirror images differ about a plane the model claims; a load pad that no solid
    path joins to a support (:func:`voxel.topology.parts`).
    """
    from .topology import FACE, parts

    if solid.shape != model.shape:
        raise StartError(
            f"initial: {what}: another grid: {solid.shape[0]} x {solid.shape[1]} x "
            f"{solid.shape[2]} voxels, the model's is {' x '.join(map(str, model.shape))}"
        )
    if not np.any(solid & (model.kind == DESIGN)):
        raise StartError(
            f"initial: {what}: nothing solid: no design voxel of the model is solid in it"
        )
    missing = (model.kind == FIXED_SOLID) & ~solid
    if missing.any():
        i, j, k = np.argwhere(missing)[0]
        raise StartError(
            f"initial: {what}: {int(missing.sum())} fixed-solid voxels (supports, the load pad) "
            f"are void in it, the first at voxel ({i}, {j}, {k}); "
            "a start keeps every fixed-solid voxel"
        )
    loaded = np.any(model.loads != 0.0, axis=-1)
    node_solid = _node_has_solid(solid)
    cut = loaded & ~node_solid
    if cut.any():
        a, b, c = np.argwhere(cut)[0]
        raise StartError(
            f"initial: {what}: the load pad is cut off: {int(cut.sum())} loaded nodes have no "
            f"solid voxel, the first at node ({a}, {b}, {c})"
        )
    domain_nodes = _node_has_solid(model.kind != FIXED_VOID)
    for comp in range(3):
        fixed = model.fixed[..., comp] & domain_nodes
        if not fixed.any() or np.all(fixed[domain_nodes]):
            # a component fixed on every node (a plane model's z) is a constraint, not a support
            continue
        supported = voxels_touching(fixed) & (model.kind != FIXED_VOID)
        groups, n = scipy.ndimage.label(supported, structure=FACE)
        for g in range(1, n + 1):
            if not np.any(solid[groups == g]):
                lo, hi = np.argwhere(groups == g).min(axis=0), np.argwhere(groups == g).max(axis=0)
                box = ", ".join(f"{AXES[a]} {lo[a]}..{hi[a]}" for a in range(3))
                raise StartError(
                    f"initial: {what}: a support is cut off: no solid voxel touches the supported "
                    f"nodes of voxels {box}"
                )
    for name in model.symmetry:
        if not np.array_equal(solid, mirror_field(solid, AXES.index(name), vector=False)):
            raise StartError(
                f"initial: {what}: not symmetric about the {name} mid-plane, which the model "
                f"claims (symmetry {', '.join(model.symmetry)}): mirror the start, or use a model "
                "without that symmetry"
            )
    p = parts(model, solid)
    pads = voxels_touching(loaded) & solid
    held = p.held_voxels()
    if not np.any(pads & held):
        raise StartError(
            f"initial: {what}: the load pad is cut off from the supports: no solid path of "
            "face-connected voxels joins the loaded voxels to a support"
        )


def _node_has_solid(solid: np.ndarray) -> np.ndarray:
    """Nodes with at least one solid voxel, bool (nx+1, ny+1, nz+1)."""
    return node_counts(solid) > 0


def _read_vtu(path: Path, model: VoxelModel) -> np.ndarray:
    """The solid of a ``.vtu`` the tool wrote: every cell of a ``--solid-only`` file, else the
    cells whose ``solid`` is 1, placed by their centres on the model's grid."""
    from .untrusted import FileRefused, read_meshio

    # what a VTU of this model can hold, decompressed: the tool's own (export, fields/) hold
    # every cell's 8 int64 node indices and ~10 more cell and node arrays of at most 3 float64
    # (~220 kB for the 46 x 15 x 2 demo beam's solid); 4x that for any other writer's layout
    cells, nodes = int(np.prod(model.shape)), int(np.prod(np.array(model.shape) + 1))
    bound = 4 * (cells * (8 * 8 + 1 + 8 + 10 * 24) + nodes * 10 * 24)
    try:
        mesh = read_meshio(path, "vtu", "VTU file", max_expanded=bound)
    except FileRefused as exc:
        raise StartError(f"initial: {exc}") from None
    hexes = [(k, b.data) for k, b in enumerate(mesh.cells) if b.type == "hexahedron"]
    if not hexes:
        raise StartError(f"initial: {path}: no hexahedron cells (not a voxel model the tool wrote)")
    k, cells = hexes[0]
    centres = mesh.points[cells].mean(axis=1)
    edge = float(np.abs(mesh.points[cells[0, 1]] - mesh.points[cells[0, 0]]).max())
    if not np.isclose(edge, model.l0, rtol=1e-6):
        raise StartError(
            f"initial: {path}: another grid: voxel edge {edge:.6g} m, the model's is "
            f"{model.l0:.6g} m"
        )
    idx = centres / model.l0 - 0.5
    ijk = np.rint(idx).astype(np.int64)
    if (
        np.abs(idx - ijk).max() > GRID_TOL
        or ijk.min() < 0
        or np.any(ijk.max(axis=0) >= np.array(model.shape))
    ):
        span = " x ".join(str(int(v)) for v in np.rint(np.ptp(mesh.points, axis=0) / model.l0))
        raise StartError(
            f"initial: {path}: another grid: its cells ({span} voxels) do not lie on the model's "
            f"{' x '.join(map(str, model.shape))} voxels"
        )
    keep = np.ones(len(cells), dtype=bool)
    data = mesh.cell_data.get("solid")
    if data is not None:
        keep = np.asarray(data[k]).ravel() > 0
    # a full export holds every voxel and node of its box: one of another box is another grid
    # (a --solid-only export of a design that fills a smaller box exactly reads the same: refused
    # too)
    span = np.rint(np.ptp(mesh.points, axis=0) / model.l0).astype(np.int64)
    if (
        len(cells) == int(np.prod(span))
        and len(mesh.points) == int(np.prod(span + 1))
        and tuple(span) != model.shape
    ):
        raise StartError(
            f"initial: {path}: another grid: a {' x '.join(map(str, span))}-voxel box, the "
            f"model's is {' x '.join(map(str, model.shape))}"
        )
    solid = np.zeros(model.shape, dtype=bool)
    solid[tuple(ijk[keep].T)] = True
    return solid


def _read_stl(path: Path, model: VoxelModel, origin: np.ndarray) -> np.ndarray:
    """The model's voxels whose centres lie inside the STL solid (:func:`voxel.stl.voxelize`)."""
    from .stl import read_stl, voxelize

    try:
        tri = read_stl(path)
        inside, _ = voxelize(tri, model.shape, model.l0, origin)
    except (OSError, ValueError) as exc:  # the readers' messages name the file already
        raise StartError(
            f"initial: {exc}" if str(exc).startswith(str(path)) else f"initial: {path}: {exc}"
        ) from None
    if not inside.any():
        lo, hi = tri.reshape(-1, 3).min(axis=0), tri.reshape(-1, 3).max(axis=0)
        raise StartError(
            f"initial: {path}: nothing solid: no voxel centre of the model lies inside the mesh "
            f"(its bounds {np.round(lo * 1e3, 3).tolist()} .. {np.round(hi * 1e3, 3).tolist()} "
            "mm; the model spans 0 .. "
            f"{[round(n * model.l0 * 1e3, 3) for n in model.shape]} mm: the STL must be in "
            "metres, in the model's frame)"
        )
    return inside
