"""The shared voxel model: geometry, kinds, supports, loads and index conventions.

Every backend (HMPS particles, voxel FEM) reads a :class:`VoxelModel`; none owns
geometry.  The conventions below are written once here and tested in
``tests/test_model.py``:

* Axis order x, y, z.  Arrays are indexed ``[ix, iy, iz]`` in C order.  In the paper's
  3D example y is "up" and loads act in -y.
* A box of ``nx x ny x nz`` cubic voxels of edge ``l0`` [m].  Voxel ``(a, b, c)`` spans
  ``[a, a+1] x [b, b+1] x [c, c+1]`` in units of ``l0``; node ``(a, b, c)`` sits at
  ``l0 * (a, b, c)``.  The node grid is ``(nx+1, ny+1, nz+1)``.
* Flat indices are C-order ravels of these grids (``np.ravel_multi_index``).
* The 8 corners of a voxel are listed in the VTK_HEXAHEDRON order :data:`CORNERS`.
* SI units everywhere: m, N, Pa, kg/m^3, J.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: A design voxel: the optimiser may remove or add it.
DESIGN = 0
#: A fixed-solid (non-design) voxel: support blocks and load pads.
FIXED_SOLID = 1
#: A fixed-void voxel: an obstacle the optimiser never fills.
FIXED_VOID = 2

KIND_NAMES = {DESIGN: "design", FIXED_SOLID: "fixed solid", FIXED_VOID: "fixed void"}

#: Corner offsets of a voxel in VTK_HEXAHEDRON order, shape (8, 3): the bottom face
#: (z = 0) counter-clockwise seen from +z, then the top face in the same order.
CORNERS = np.array(
    [
        (0, 0, 0),
        (1, 0, 0),
        (1, 1, 0),
        (0, 1, 0),
        (0, 0, 1),
        (1, 0, 1),
        (1, 1, 1),
        (0, 1, 1),
    ],
    dtype=np.int64,
)
CORNERS.setflags(write=False)

AXES = ("x", "y", "z")


@dataclass(frozen=True)
class Material:
    """Isotropic linear-elastic constants (St Venant-Kirchhoff in finite deformation).

    Parameters
    ----------
    E : float
        Young's modulus [Pa], > 0.
    nu : float
        Poisson's ratio [-], in (-1, 0.5).
    rho : float
        Mass density [kg/m^3], > 0 (HMPS uses it for particle masses; FEM ignores it).
    """

    E: float
    nu: float
    rho: float

    def __post_init__(self) -> None:
        for name in ("E", "nu", "rho"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(
                value, (int, float, np.floating, np.integer)
            ):
                raise ValueError(f"material.{name} must be a real number, got {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"material.{name} must be finite, got {value!r}")
            object.__setattr__(self, name, float(value))
        if self.E <= 0.0:
            raise ValueError(f"material.E must be > 0 Pa, got {self.E!r}")
        if not -1.0 < self.nu < 0.5:
            raise ValueError(f"material.nu must lie in (-1, 0.5), got {self.nu!r}")
        if self.rho <= 0.0:
            raise ValueError(f"material.rho must be > 0 kg/m^3, got {self.rho!r}")

    @property
    def lam(self) -> float:
        """First Lamé constant ``E nu / ((1 + nu)(1 - 2 nu))`` [Pa]."""
        return self.E * self.nu / ((1.0 + self.nu) * (1.0 - 2.0 * self.nu))

    @property
    def mu(self) -> float:
        """Shear modulus ``E / (2 (1 + nu))`` [Pa]."""
        return self.E / (2.0 * (1.0 + self.nu))

    @property
    def wave_speed(self) -> float:
        """Longitudinal (P-wave) speed ``sqrt((lam + 2 mu) / rho)`` [m/s]."""
        return math.sqrt((self.lam + 2.0 * self.mu) / self.rho)


#: Structural steel as in the paper: 210 GPa, 0.3, 7850 kg/m^3.
STEEL = Material(E=210e9, nu=0.3, rho=7850.0)


def _frozen_copy(array: np.ndarray) -> np.ndarray:
    out = np.array(array, copy=True, order="C")
    out.setflags(write=False)
    return out


def _check_array(name: str, value: Any, shape: tuple[int, ...], dtype: np.dtype | type) -> None:
    if not isinstance(value, np.ndarray):
        raise ValueError(f"{name} must be a numpy array, got {type(value).__name__}")
    if value.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {value.shape}")
    if value.dtype != np.dtype(dtype):
        raise ValueError(f"{name} must have dtype {np.dtype(dtype)}, got {value.dtype}")


def mirror_field(values: np.ndarray, axis: int, vector: bool) -> np.ndarray:
    """Mirror a voxel or node field about the mid-plane normal to ``axis``.

    Parameters
    ----------
    values : ndarray, shape (n0, n1, n2) or (n0, n1, n2, 3)
        A scalar field, or a vector field (last axis x, y, z components).
    axis : int
        0, 1 or 2.
    vector : bool
        If true the component normal to the plane changes sign (forces, displacements);
        if false the field is only reflected (masks, kinds, per-component flags).

    Returns
    -------
    ndarray
        The mirrored field, same shape.
    """
    out = np.flip(values, axis=axis)
    if vector:
        out = out.copy()
        out[..., axis] *= -1.0
    return out


def node_counts(voxel_mask: np.ndarray) -> np.ndarray:
    """How many voxels of ``voxel_mask`` share each node, int8, shape (nx+1, ny+1, nz+1), 0..8
    (``> 0``: the nodes of those voxels; the adjoint of :func:`voxels_touching`)."""
    nx, ny, nz = voxel_mask.shape
    count = np.zeros((nx + 1, ny + 1, nz + 1), dtype=np.int8)
    s = voxel_mask.astype(np.int8)
    for dx, dy, dz in CORNERS:
        count[dx : dx + nx, dy : dy + ny, dz : dz + nz] += s
    return count


def voxels_touching(node_mask: np.ndarray) -> np.ndarray:
    """Voxels with at least one corner in ``node_mask``.

    Parameters
    ----------
    node_mask : ndarray of bool, shape (nx+1, ny+1, nz+1)

    Returns
    -------
    ndarray of bool, shape (nx, ny, nz)
    """
    nx, ny, nz = (n - 1 for n in node_mask.shape)
    out = np.zeros((nx, ny, nz), dtype=bool)
    for dx, dy, dz in CORNERS:
        out |= node_mask[dx : dx + nx, dy : dy + ny, dz : dz + nz]
    return out


@dataclass(frozen=True, eq=False)
class VoxelModel:
    """An immutable voxel model shared by every backend.

    Parameters
    ----------
    solid : ndarray of bool, shape (nx, ny, nz)
        Material present in each voxel.
    kind : ndarray of int8, shape (nx, ny, nz)
        :data:`DESIGN`, :data:`FIXED_SOLID` or :data:`FIXED_VOID` per voxel.
    l0 : float
        Voxel edge length [m], > 0.
    material : Material
        Elastic constants.
    fixed : ndarray of bool, shape (nx+1, ny+1, nz+1, 3)
        Supported (zero-displacement) components per node.  Supports on nodes with no
        solid voxel are allowed and ignored (see :attr:`effective_fixed`).
    loads : ndarray of float64, shape (nx+1, ny+1, nz+1, 3)
        Dead nodal forces at load factor 1 [N].  Only nodes of solid voxels may carry load.
    symmetry : tuple of str
        Mirror planes of the model ("x", "y", "z": the mid-plane normal to that axis).
        The design, kinds, supports and loads must all be symmetric about each of them.
    name : str
        A label for summaries and file metadata.

    Raises
    ------
    ValueError
        Naming the offending field, for wrong shapes or dtypes, ``l0 <= 0``, no effective
        support, no load, a load on a node with no solid voxel, a fixed-solid voxel marked
        void (or a fixed-void one marked solid), or a symmetry the model does not have.

    Notes
    -----
    The arrays are copied and made read-only on construction; :meth:`with_solid` returns a
    validated copy and never mutates.
    """

    solid: np.ndarray
    kind: np.ndarray
    l0: float
    material: Material
    fixed: np.ndarray
    loads: np.ndarray
    symmetry: tuple[str, ...] = ()
    name: str = ""
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen dataclass)
        if not isinstance(self.solid, np.ndarray) or self.solid.ndim != 3:
            shape = getattr(self.solid, "shape", None)
            raise ValueError(f"solid must be a 3D numpy array (nx, ny, nz), got shape {shape}")
        if min(self.solid.shape) < 1:
            raise ValueError(
                f"solid must have at least one voxel per axis, got shape {self.solid.shape}"
            )
        vshape = self.solid.shape
        nshape = tuple(n + 1 for n in vshape)
        _check_array("solid", self.solid, vshape, np.bool_)
        _check_array("kind", self.kind, vshape, np.int8)
        _check_array("fixed", self.fixed, nshape + (3,), np.bool_)
        _check_array("loads", self.loads, nshape + (3,), np.float64)
        if not isinstance(self.material, Material):
            raise ValueError(f"material must be a Material, got {type(self.material).__name__}")
        if isinstance(self.l0, bool) or not isinstance(self.l0, (int, float, np.floating)):
            raise ValueError(f"l0 must be a real number [m], got {self.l0!r}")
        if not math.isfinite(self.l0) or self.l0 <= 0.0:
            raise ValueError(f"l0 must be a finite length > 0 m, got {self.l0!r}")
        set_("l0", float(self.l0))
        bad_kind = ~np.isin(self.kind, (DESIGN, FIXED_SOLID, FIXED_VOID))
        if bad_kind.any():
            idx = tuple(int(i) for i in np.argwhere(bad_kind)[0])
            raise ValueError(
                f"kind has value {int(self.kind[idx])} at voxel {idx}; allowed 0, 1, 2"
            )
        if not np.isfinite(self.loads).all():
            idx = tuple(int(i) for i in np.argwhere(~np.isfinite(self.loads))[0])
            raise ValueError(f"loads must be finite, got {self.loads[idx]} at node/component {idx}")
        if not isinstance(self.symmetry, tuple) or not all(s in AXES for s in self.symmetry):
            raise ValueError(f"symmetry must be a tuple of 'x', 'y', 'z', got {self.symmetry!r}")
        if len(set(self.symmetry)) != len(self.symmetry):
            raise ValueError(f"symmetry lists an axis twice: {self.symmetry!r}")
        for name in ("solid", "kind", "fixed", "loads"):
            set_(name, _frozen_copy(getattr(self, name)))
        self._validate_physics()

    # -- validation -----------------------------------------------------------------
    def _validate_physics(self) -> None:
        fs_void = (self.kind == FIXED_SOLID) & ~self.solid
        if fs_void.any():
            idx = tuple(int(i) for i in np.argwhere(fs_void)[0])
            raise ValueError(
                f"solid is False at fixed-solid voxel {idx} ({int(fs_void.sum())} such voxels)"
            )
        fv_solid = (self.kind == FIXED_VOID) & self.solid
        if fv_solid.any():
            idx = tuple(int(i) for i in np.argwhere(fv_solid)[0])
            raise ValueError(
                f"solid is True at fixed-void voxel {idx} ({int(fv_solid.sum())} such voxels)"
            )
        if not self.solid.any():
            raise ValueError("solid has no solid voxel")
        active = self.active_nodes
        if not self.effective_fixed.any():
            raise ValueError("fixed supports no displacement component on a node of a solid voxel")
        loaded = np.any(self.loads != 0.0, axis=-1)
        if not loaded.any():
            raise ValueError("loads are all zero: the model has no load")
        stray = loaded & ~active
        if stray.any():
            idx = tuple(int(i) for i in np.argwhere(stray)[0])
            raise ValueError(f"loads act on node {idx}, which belongs to no solid voxel")
        for axis_name in self.symmetry:
            self._check_symmetry(axis_name)

    def _check_symmetry(self, axis_name: str) -> None:
        ax = AXES.index(axis_name)
        checks = (
            ("solid", self.solid, False),
            ("kind", self.kind, False),
            ("fixed", self.fixed, False),
        )
        for name, arr, vec in checks:
            if not np.array_equal(mirror_field(arr, ax, vec), arr):
                raise ValueError(
                    f"{name} is not symmetric about the {axis_name} mid-plane, but symmetry lists "
                    f"{axis_name!r}"
                )
        scale = float(np.abs(self.loads).max())
        # Loads built from exact weights mirror to round-off: 1e-12 of the largest nodal force.
        if not np.allclose(
            mirror_field(self.loads, ax, True), self.loads, rtol=0.0, atol=1e-12 * scale
        ):
            raise ValueError(
                f"loads are not symmetric about the {axis_name} mid-plane, but symmetry lists "
                f"{axis_name!r}"
            )

    # -- copies -----------------------------------------------------------------------
    def with_solid(self, solid: np.ndarray) -> VoxelModel:
        """Return a validated copy with another solid mask (shape (nx, ny, nz), bool)."""
        return dataclasses.replace(self, solid=solid)

    def replace(self, **changes: Any) -> VoxelModel:
        """Return a validated copy with the given fields changed."""
        return dataclasses.replace(self, **changes)

    # -- sizes ------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int, int]:
        """Voxel grid shape ``(nx, ny, nz)``."""
        return self.solid.shape  # type: ignore[return-value]

    @property
    def node_shape(self) -> tuple[int, int, int]:
        """Node grid shape ``(nx+1, ny+1, nz+1)``."""
        nx, ny, nz = self.shape
        return (nx + 1, ny + 1, nz + 1)

    @property
    def n_voxels(self) -> int:
        """Number of voxels in the box."""
        return int(self.solid.size)

    @property
    def n_nodes(self) -> int:
        """Number of grid nodes."""
        return int(np.prod(self.node_shape))

    @property
    def solid_count(self) -> int:
        """Number of solid voxels."""
        return int(np.count_nonzero(self.solid))

    @property
    def design_count(self) -> int:
        """Number of design voxels (kind DESIGN, solid or not): the design domain size."""
        return int(np.count_nonzero(self.kind == DESIGN))

    @property
    def design_solid_count(self) -> int:
        """Number of design voxels that are currently solid."""
        return int(np.count_nonzero((self.kind == DESIGN) & self.solid))

    # -- derived fields (cached; the model is immutable) ------------------------------
    def _cached(self, key: str, build):  # noqa: ANN001
        if key not in self._cache:
            value = build()
            if isinstance(value, np.ndarray):
                value.setflags(write=False)
            self._cache[key] = value
        return self._cache[key]

    @property
    def solid_per_node(self) -> np.ndarray:
        """Number of solid voxels sharing each node, int8, shape (nx+1, ny+1, nz+1), 0..8."""

        return self._cached("solid_per_node", lambda: node_counts(self.solid))

    @property
    def active_nodes(self) -> np.ndarray:
        """Nodes of at least one solid voxel, bool, shape (nx+1, ny+1, nz+1)."""
        return self._cached("active_nodes", lambda: self.solid_per_node > 0)

    @property
    def effective_fixed(self) -> np.ndarray:
        """Supported components on active nodes, bool, shape (nx+1, ny+1, nz+1, 3)."""
        return self._cached("effective_fixed", lambda: self.fixed & self.active_nodes[..., None])

    @property
    def n_active_nodes(self) -> int:
        """Number of active nodes (particles of HMPS, mesh nodes of the FEM)."""
        return int(np.count_nonzero(self.active_nodes))

    def node_coordinates(self) -> np.ndarray:
        """Reference coordinates of every grid node [m], shape (nx+1, ny+1, nz+1, 3)."""

        def build() -> np.ndarray:
            grids = np.meshgrid(
                *(np.arange(n, dtype=np.float64) for n in self.node_shape), indexing="ij"
            )
            return np.stack(grids, axis=-1) * self.l0

        return self._cached("node_coordinates", build)

    def voxel_centres(self) -> np.ndarray:
        """Reference coordinates of every voxel centre [m], shape (nx, ny, nz, 3)."""
        grids = np.meshgrid(
            *(np.arange(n, dtype=np.float64) + 0.5 for n in self.shape), indexing="ij"
        )
        return np.stack(grids, axis=-1) * self.l0

    # -- index maps -------------------------------------------------------------------
    def node_index(self, a: Any, b: Any, c: Any) -> np.ndarray:
        """Flat (C-order) node index of node ``(a, b, c)``; broadcasts over arrays."""
        return np.ravel_multi_index((a, b, c), self.node_shape)

    def voxel_index(self, a: Any, b: Any, c: Any) -> np.ndarray:
        """Flat (C-order) voxel index of voxel ``(a, b, c)``; broadcasts over arrays."""
        return np.ravel_multi_index((a, b, c), self.shape)

    def voxel_nodes(self) -> np.ndarray:
        """Flat node indices of the 8 corners of every voxel, int64, shape (nx*ny*nz, 8).

        Row ``v`` is voxel ``np.unravel_index(v, shape)``; column ``k`` is corner
        :data:`CORNERS` ``[k]`` (VTK_HEXAHEDRON order).
        """

        def build() -> np.ndarray:
            a, b, c = np.unravel_index(np.arange(self.n_voxels), self.shape)
            return np.stack(
                [self.node_index(a + dx, b + dy, c + dz) for dx, dy, dz in CORNERS], axis=1
            ).astype(np.int64)

        return self._cached("voxel_nodes", build)

    def node_voxels(self) -> np.ndarray:
        """Flat voxel indices around every node, int64, shape ((nx+1)(ny+1)(nz+1), 8).

        Column ``k`` is the voxel of which the node is corner ``CORNERS[k]`` (that is,
        voxel ``node - CORNERS[k]``), or -1 where that voxel lies outside the box.
        """

        def build() -> np.ndarray:
            a, b, c = np.unravel_index(np.arange(self.n_nodes), self.node_shape)
            cols = []
            for dx, dy, dz in CORNERS:
                va, vb, vc = a - dx, b - dy, c - dz
                inside = (va >= 0) & (vb >= 0) & (vc >= 0)
                inside &= (va < self.shape[0]) & (vb < self.shape[1]) & (vc < self.shape[2])
                idx = np.full(a.shape, -1, dtype=np.int64)
                idx[inside] = self.voxel_index(va[inside], vb[inside], vc[inside])
                cols.append(idx)
            return np.stack(cols, axis=1)

        return self._cached("node_voxels", build)

    # -- loads and supports -----------------------------------------------------------
    def external_force(self, load_factor: float = 1.0) -> np.ndarray:
        """Nodal forces at ``load_factor`` [N], shape (nx+1, ny+1, nz+1, 3)."""
        return self.loads * float(load_factor)

    @property
    def load_resultant(self) -> np.ndarray:
        """Sum of the nodal loads at load factor 1 [N], shape (3,)."""
        return self.loads.reshape(-1, 3).sum(axis=0)

    @property
    def loaded_nodes(self) -> np.ndarray:
        """Nodes carrying a non-zero load, bool, shape (nx+1, ny+1, nz+1)."""
        return np.any(self.loads != 0.0, axis=-1)

    def clamped_counts(self) -> tuple[int, int, int]:
        """Number of supported (x, y, z) components on active nodes."""
        eff = self.effective_fixed.reshape(-1, 3)
        return tuple(int(n) for n in eff.sum(axis=0))  # type: ignore[return-value]

    def summary(self) -> dict[str, Any]:
        """Numbers that describe the model, for the CLI and run metadata."""
        nx, ny, nz = self.shape
        kinds = {KIND_NAMES[k]: int(np.count_nonzero(self.kind == k)) for k in KIND_NAMES}
        return {
            "name": self.name,
            "shape": (nx, ny, nz),
            "voxels": self.n_voxels,
            "solid": self.solid_count,
            "design": self.design_count,
            "design_solid": self.design_solid_count,
            "kinds": kinds,
            "active_nodes": self.n_active_nodes,
            "clamped_components": self.clamped_counts(),
            "loaded_nodes": int(np.count_nonzero(self.loaded_nodes)),
            "load_resultant": tuple(float(v) + 0.0 for v in self.load_resultant),
            "symmetry": self.symmetry,
            "l0": self.l0,
            "material": dataclasses.asdict(self.material),
        }
