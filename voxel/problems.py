"""The paper's models, a cantilever and an arch, as :class:`~voxel.model.VoxelModel` factories
(the registry of problems, :mod:`voxel.registry`, names them).

Each factory states its decisions where the paper is silent (docs/formulation.md §6):

* the clamped beam's point load sits on node column ``x = nx/2`` of the chosen edge and is
  spread over the three through-thickness nodes with weights 1/4, 1/2, 1/4;
* the corner block's load is spread over the 3 x 3 top-face nodes around the centre with
  the tensor weights (1/4, 1/2, 1/4) x (1/4, 1/2, 1/4) (the beam's rule in both in-plane
  directions; ``load_spread="node"`` puts it on the single centre node instead);
* every voxel touching a loaded node (the load pad) is fixed solid, so the optimiser can
  never strand a load;
* support blocks are clamped on *all* their nodes (the paper's "fixed boundary elements",
  two voxels thick because a particle method needs several particles to resist rotation).

``scale`` shrinks the domain (the box's voxel counts are rounded, keeping the mid-span
node on the symmetry plane) but keeps the 2-voxel support blocks and, for the beam, the
2-voxel thickness.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .model import DESIGN, FIXED_SOLID, STEEL, Material, VoxelModel, voxels_touching
from .spec import param

#: Width of the clamped support blocks and columns in voxels, as in the paper (2 x 60 x 2
#: beam ends, 2 x 30 x 2 block columns).
SUPPORT_VOXELS = 2
#: Through-thickness voxels of the 2D-like clamped beam (paper: 184 x 60 x 2).
BEAM_THICKNESS = 2
#: Weights spreading a point load over three consecutive nodes (sum 1; the trapezoidal
#: rule of a load spread uniformly over the two voxels between them).
TENT_WEIGHTS = np.array([0.25, 0.5, 0.25])


@dataclass(frozen=True)
class ClampedBeamParams:
    """Parameters of :func:`clamped_beam` (config table ``[model]``, problem ``"clamped_beam"``)."""

    scale: float = param(1.0, float, "domain scale; 1 = the paper's 184 x 60 x 2 voxels", gt=0.0)
    load_edge: str = param("bottom", str, "edge of the mid-span load", choices=("bottom", "top"))
    P: float = param(15.0, float, "total downward (-y) point load at load factor 1", "N", gt=0.0)
    l0: float = param(1e-3, float, "voxel edge", "m", gt=0.0)
    load_width: int = param(
        0,
        int,
        "width of the mid-span load pad (even; 0 = the paper's point load on one node line)",
        "voxels",
        ge=0,
    )


@dataclass(frozen=True)
class CornerBlockParams:
    """Parameters of :func:`corner_block` (config table ``[model]``, problem ``"corner_block"``)."""

    scale: float = param(1.0, float, "domain scale; 1 = the paper's 94 x 30 x 94 voxels", gt=0.0)
    P: float = param(
        25.0, float, "total downward (-y) load at the top-face centre at load factor 1", "N", gt=0.0
    )
    l0: float = param(1e-3, float, "voxel edge", "m", gt=0.0)
    load_spread: str = param(
        "tent",
        str,
        "3 x 3 nodes with (1/4,1/2,1/4)^2 weights, or the single centre node",
        choices=("tent", "node"),
    )
    load_width: int = param(
        0,
        int,
        "side of a square load pad at the top-face centre (even; 0 = load_spread)",
        "voxels",
        ge=0,
    )


@dataclass(frozen=True)
class CantileverParams:
    """Parameters of :func:`cantilever` (config table ``[model]``, problem ``"cantilever"``)."""

    nx: int = param(20, int, "free length in voxels (along x, beyond the clamp block)", ge=1)
    ny: int = param(4, int, "depth in voxels (along y, the load direction)", ge=1)
    nz: int = param(4, int, "width in voxels (along z)", ge=1)
    l0: float = param(1e-3, float, "voxel edge", "m", gt=0.0)
    P: float = param(1.0, float, "total tip load in -y at load factor 1", "N", gt=0.0)
    clamp_voxels: int = param(
        2, int, "length of the clamped block in voxels (all its nodes clamped)", ge=1
    )


def _scaled(n_full: int, scale: float, name: str, minimum: int, even: bool) -> int:
    if not scale > 0.0:
        raise ValueError(f"scale must be > 0, got {scale!r}")
    n = 2 * round(n_full * scale / 2) if even else round(n_full * scale)
    if n < minimum:
        raise ValueError(f"scale={scale:g} gives {name}={n} voxels; at least {minimum} are needed")
    return int(n)


def pad_weights(width: int) -> np.ndarray:
    """The ``width + 1`` node-line weights (1/2, 1, ..., 1, 1/2) / width of a pressure spread
    evenly over ``width`` voxels (sum 1)."""
    along = np.ones(width + 1)
    along[[0, -1]] = 0.5
    return along / width


def _assemble(
    shape: tuple[int, int, int],
    fixed_solid: np.ndarray,
    fixed: np.ndarray,
    loads: np.ndarray,
    l0: float,
    material: Material,
    symmetry: tuple[str, ...],
    name: str,
) -> VoxelModel:
    kind = np.full(shape, DESIGN, dtype=np.int8)
    kind[fixed_solid | voxels_touching(np.any(loads != 0.0, axis=-1))] = FIXED_SOLID
    return VoxelModel(
        solid=np.ones(shape, dtype=bool),
        kind=kind,
        l0=l0,
        material=material,
        fixed=fixed,
        loads=loads,
        symmetry=symmetry,
        name=name,
    )


def clamped_beam(
    scale: float = 1.0,
    load_edge: str = "bottom",
    P: float = 15.0,
    l0: float = 1e-3,
    material: Material = STEEL,
    load_width: int = 0,
) -> VoxelModel:
    """The paper's beam clamped at both ends (Fig. 2), all voxels solid.

    Parameters
    ----------
    scale : float
        1 gives 184 x 60 x 2 voxels; ``nx = 2 round(92 scale)``, ``ny = round(60 scale)``,
        ``nz = 2`` always.
    load_edge : {"bottom", "top"}
        Which edge of mid-span carries the load.
    P : float
        Total load [N], acting in -y.
    l0 : float
        Voxel edge [m].
    material : Material
        Defaults to the paper's steel.
    load_width : int
        0 (the paper's): ``P`` on the one node line at mid-span.  An even ``w > 0``: ``P`` as a
        uniform pressure over the ``w`` voxels about mid-span (its ``w + 1`` node lines weighted
        1/2, 1, ..., 1, 1/2, over ``w``); the voxels it touches are fixed solid, as under
        every load (a pad one voxel deep, ``w + 2`` wide).  A point load on a hyperelastic
        voxel model has a ceiling of its own: at ~6 000-6 200x the St Venant-Kirchhoff voxels
        under the top-loaded full beam's load line collapse in compression (a principal
        stretch below SVK's limit 1/sqrt(3), then inversion; FEM's arc-length stops there),
        whatever the topology (docs/optimize.md); a pad is what an engineer would model.

    Returns
    -------
    VoxelModel
        The 2 x ny x 2 end blocks are fixed solid with every node clamped; z displacement is
        fixed on every node (plane model); symmetry ``("x",)``.
    """
    if load_edge not in ("bottom", "top"):
        raise ValueError(f"load_edge must be 'bottom' or 'top', got {load_edge!r}")
    nx = _scaled(184, scale, "nx", 2 * SUPPORT_VOXELS + 4, even=True)
    ny = _scaled(60, scale, "ny", 2, even=False)
    nz = BEAM_THICKNESS
    shape = (nx, ny, nz)
    fixed_solid = np.zeros(shape, dtype=bool)
    fixed_solid[:SUPPORT_VOXELS] = True
    fixed_solid[-SUPPORT_VOXELS:] = True
    fixed = np.zeros((nx + 1, ny + 1, nz + 1, 3), dtype=bool)
    fixed[: SUPPORT_VOXELS + 1] = True  # every node of the left block
    fixed[nx - SUPPORT_VOXELS :] = True  # every node of the right block
    fixed[..., 2] = True  # plane model: z fixed everywhere
    loads = np.zeros((nx + 1, ny + 1, nz + 1, 3))
    iy = 0 if load_edge == "bottom" else ny
    if load_width == 0:
        loads[nx // 2, iy, :, 1] = -P * TENT_WEIGHTS
    else:
        free_span = nx - 2 * SUPPORT_VOXELS
        if load_width % 2 or load_width > free_span:
            raise ValueError(
                f"load_width must be even and at most the free span ({free_span} voxels), got "
                f"{load_width}"
            )
        h = load_width // 2
        loads[nx // 2 - h : nx // 2 + h + 1, iy, :, 1] = -P * np.outer(
            pad_weights(load_width), TENT_WEIGHTS
        )
    return _assemble(
        shape,
        fixed_solid,
        fixed,
        loads,
        l0,
        material,
        ("x",),
        f"clamped_beam(scale={scale:g}, {load_edge}"
        + (f", pad {load_width})" if load_width else ")"),
    )


def corner_block(
    scale: float = 1.0,
    P: float = 25.0,
    l0: float = 1e-3,
    load_spread: str = "tent",
    material: Material = STEEL,
    load_width: int = 0,
) -> VoxelModel:
    """The paper's block on four corner columns (Fig. 8), all voxels solid, y up.

    Parameters
    ----------
    scale : float
        1 gives 94 x 30 x 94 voxels; ``nx = nz = 2 round(47 scale)``, ``ny = round(30 scale)``.
    P : float
        Total load [N], acting in -y at the centre of the top face.
    l0 : float
        Voxel edge [m].
    load_spread : {"tent", "node"}
        ``"tent"``: 3 x 3 top nodes around the centre, weights (1/4, 1/2, 1/4) in x times
        (1/4, 1/2, 1/4) in z; ``"node"``: the single centre node.
    material : Material
        Defaults to the paper's steel.
    load_width : int
        0: ``load_spread``.  An even ``w > 0``: ``P`` as a uniform pressure over the ``w x w``
        top-face voxels about the centre (node lines weighted 1/2, 1, ..., 1, 1/2 over ``w`` in
        x and in z; ``w = 2`` is ``"tent"``).  The tent's pressure at 10 000x, 250 kN on
        4 mm^2, is 0.30 E: the St Venant-Kirchhoff voxels beside it collapse and invert from
        ~8 060x whatever the design (docs/fem.md, "The load pad at 10 000x"), so the paper's
        3D finite-deformation load needs a pad an engineer would model.

    Returns
    -------
    VoxelModel
        The four 2 x ny x 2 corner columns are fixed solid with every node clamped;
        symmetry ``("x", "z")``.
    """
    if load_spread not in ("tent", "node"):
        raise ValueError(f"load_spread must be 'tent' or 'node', got {load_spread!r}")
    n = _scaled(94, scale, "nx", 2 * SUPPORT_VOXELS + 4, even=True)
    ny = _scaled(30, scale, "ny", 2, even=False)
    shape = (n, ny, n)
    s = SUPPORT_VOXELS
    fixed_solid = np.zeros(shape, dtype=bool)
    fixed = np.zeros((n + 1, ny + 1, n + 1, 3), dtype=bool)
    for xs, xn in ((slice(0, s), slice(0, s + 1)), (slice(n - s, n), slice(n - s, n + 1))):
        for zs, zn in ((slice(0, s), slice(0, s + 1)), (slice(n - s, n), slice(n - s, n + 1))):
            fixed_solid[xs, :, zs] = True
            fixed[xn, :, zn] = True
    loads = np.zeros((n + 1, ny + 1, n + 1, 3))
    c = n // 2
    if load_width:
        span = n - 2 * SUPPORT_VOXELS
        if load_width % 2 or load_width > span:
            raise ValueError(
                f"load_width must be even and at most the span between the columns ({span} "
                f"voxels), got {load_width}"
            )
        h = load_width // 2
        along = pad_weights(load_width)
        loads[c - h : c + h + 1, ny, c - h : c + h + 1, 1] = -P * np.outer(along, along)
    elif load_spread == "tent":
        loads[c - 1 : c + 2, ny, c - 1 : c + 2, 1] = -P * np.outer(TENT_WEIGHTS, TENT_WEIGHTS)
    else:
        loads[c, ny, c, 1] = -P
    name = f"corner_block(scale={scale:g}" + (f", pad {load_width})" if load_width else ")")
    return _assemble(shape, fixed_solid, fixed, loads, l0, material, ("x", "z"), name)


def cantilever(
    nx: int = 20,
    ny: int = 4,
    nz: int = 4,
    l0: float = 1e-3,
    P: float = 1.0,
    clamp_voxels: int = 2,
    material: Material = STEEL,
) -> VoxelModel:
    """A cantilever of free length ``nx`` voxels beyond a fully clamped block, tip load in -y.

    Parameters
    ----------
    nx, ny, nz : int
        Free length (x), depth (y, load direction) and width (z) in voxels.
    l0 : float
        Voxel edge [m].  The free span is ``L = nx l0`` from the clamp face
        ``x = clamp_voxels l0`` to the tip face.
    P : float
        Total tip load [N] in -y, spread evenly over the ``(ny+1)(nz+1)`` tip-face nodes.
    clamp_voxels : int
        Length of the clamped block; all its nodes are clamped.
    material : Material
        Defaults to steel.

    Returns
    -------
    VoxelModel
        Box ``(clamp_voxels + nx) x ny x nz``, symmetry ``("z",)``.
    """
    for name, v in (("nx", nx), ("ny", ny), ("nz", nz), ("clamp_voxels", clamp_voxels)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
    total = clamp_voxels + nx
    shape = (total, ny, nz)
    fixed_solid = np.zeros(shape, dtype=bool)
    fixed_solid[:clamp_voxels] = True
    fixed = np.zeros((total + 1, ny + 1, nz + 1, 3), dtype=bool)
    fixed[: clamp_voxels + 1] = True
    loads = np.zeros((total + 1, ny + 1, nz + 1, 3))
    loads[total, :, :, 1] = -P / ((ny + 1) * (nz + 1))
    return _assemble(
        shape, fixed_solid, fixed, loads, l0, material, ("z",), f"cantilever({nx}x{ny}x{nz})"
    )


@dataclass(frozen=True)
class ArchParams:
    """Parameters of :func:`arch` (config table ``[model]``, problem ``"arch"``)."""

    span: int = param(40, int, "clear span in voxels (between the 2-voxel clamped blocks)", ge=4)
    rise: int = param(6, int, "rise of the parabolic centreline in voxels", ge=1)
    thickness: int = param(2, int, "thickness of the arch in voxels", ge=1)
    l0: float = param(1e-3, float, "voxel edge", "m", gt=0.0)
    P: float = param(
        1.0, float, "total downward (-y) load at the crown at load factor 1", "N", gt=0.0
    )


def arch(
    span: int = 40,
    rise: int = 6,
    thickness: int = 2,
    l0: float = 1e-3,
    P: float = 1.0,
    material: Material = STEEL,
) -> VoxelModel:
    """A shallow parabolic arch clamped at both ends, a plane model (one voxel deep, z fixed).

    A snap-through benchmark: with rise 6 and thickness 2 voxels over a span of 40 the crown
    load passes a symmetric limit point (FEM-TL: 1853 N); a deeper arch (rise 8) bifurcates
    antisymmetrically first.

    Parameters
    ----------
    span, rise, thickness : int
        In voxels.  The voxel column ``a`` of the span holds ``thickness`` voxels from
        ``floor(rise (1 - (2 xc / span)^2))``, ``xc`` its centre from mid-span.
    l0 : float
        Voxel edge [m].
    P : float
        Load [N] on the crown's top node column (z = 0 and 1: P/2 each).
    material : Material

    Returns
    -------
    VoxelModel
        ``(span + 4) x (rise + thickness) x 1`` voxels; the 2-voxel end blocks are clamped on
        every node; the crown's two top voxels are the load pad; symmetry ``("x",)``.
    """
    for name, v in (("span", span), ("rise", rise), ("thickness", thickness)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
    if span % 2:
        raise ValueError(f"span must be even (a crown node on the mirror plane), got {span}")
    nx, ny = span + 2 * SUPPORT_VOXELS, rise + thickness
    shape = (nx, ny, 1)
    solid = np.zeros(shape, dtype=bool)
    for a in range(nx):
        xc = a + 0.5 - nx / 2
        h = rise * (1.0 - (xc / (span / 2)) ** 2) if abs(xc) < span / 2 else 0.0
        b0 = int(np.floor(h))
        solid[a, b0 : b0 + thickness, :] = True
    fixed_solid = np.zeros(shape, dtype=bool)
    fixed_solid[:SUPPORT_VOXELS] = solid[:SUPPORT_VOXELS]
    fixed_solid[-SUPPORT_VOXELS:] = solid[-SUPPORT_VOXELS:]
    fixed = np.zeros((nx + 1, ny + 1, 2, 3), dtype=bool)
    fixed[: SUPPORT_VOXELS + 1] = True
    fixed[nx - SUPPORT_VOXELS :] = True
    fixed[..., 2] = True  # plane model
    c = nx // 2
    ytop = int(np.flatnonzero(solid[c - 1, :, 0] | solid[c, :, 0]).max()) + 1
    loads = np.zeros((nx + 1, ny + 1, 2, 3))
    loads[c, ytop, :, 1] = -0.5 * P
    kind = np.full(shape, DESIGN, dtype=np.int8)
    kind[fixed_solid | (voxels_touching(np.any(loads != 0.0, axis=-1)) & solid)] = FIXED_SOLID
    return VoxelModel(
        solid=solid,
        kind=kind,
        l0=l0,
        material=material,
        fixed=fixed,
        loads=loads,
        symmetry=("x",),
        name=f"arch({span}, rise {rise}, t {thickness})",
    )


def beam_shape(p: ClampedBeamParams) -> tuple[int, int, int]:
    return (
        _scaled(184, p.scale, "nx", 2 * SUPPORT_VOXELS + 4, even=True),
        _scaled(60, p.scale, "ny", 2, even=False),
        BEAM_THICKNESS,
    )


def block_shape(p: CornerBlockParams) -> tuple[int, int, int]:
    n = _scaled(94, p.scale, "nx", 2 * SUPPORT_VOXELS + 4, even=True)
    return (n, _scaled(30, p.scale, "ny", 2, even=False), n)
