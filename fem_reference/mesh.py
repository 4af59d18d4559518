"""A scikit-fem hexahedral mesh of a voxel model's solid voxels, mapped to the node grid by
coordinates.

Hard kill: one 8-node hexahedron per *solid* voxel, no void elements, no orphan nodes.  The
local node order scikit-fem expects is read off a one-cube ``MeshHex.init_tensor`` mesh by
coordinates (never assumed), and the finished mesh is checked by coordinates too: every
element's nodes must sit at its voxel's corners.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from skfem import MeshHex

from voxel.model import CORNERS, VoxelModel


@functools.lru_cache(maxsize=1)
def skfem_corner_order() -> np.ndarray:
    """Corner offsets (0/1 per axis) of scikit-fem's local hexahedron nodes, int64 (8, 3)."""
    cube = MeshHex.init_tensor(np.array([0.0, 1.0]), np.array([0.0, 1.0]), np.array([0.0, 1.0]))
    order = np.rint(cube.p[:, cube.t[:, 0]].T).astype(np.int64)
    order.setflags(write=False)
    return order


def vtk_to_skfem() -> np.ndarray:
    """Permutation ``perm`` with ``skfem local k = CORNERS[perm[k]]`` (VTK order of
    :data:`voxel.CORNERS`)."""
    sk = skfem_corner_order()
    return np.array([int(np.flatnonzero((CORNERS == c).all(axis=1))[0]) for c in sk])


@dataclass(frozen=True, eq=False)
class VoxelMesh:
    """The solid voxels of a model as a scikit-fem mesh.

    Attributes
    ----------
    mesh : skfem.MeshHex
        Points (3, Np) [m], elements (8, Ne) in scikit-fem's local order.
    node : ndarray of int64, shape (Np,)
        Flat node-grid index of each mesh point (found by coordinates).
    voxel : ndarray of int64, shape (Ne,)
        Flat voxel index of each element (found by its centroid).
    corner_nodes : ndarray of int64, shape (Ne, 8)
        Mesh point of each element's corners in VTK order (:data:`voxel.CORNERS`).
    """

    mesh: MeshHex
    node: np.ndarray
    voxel: np.ndarray
    corner_nodes: np.ndarray

    @property
    def n_points(self) -> int:
        """Number of mesh nodes."""
        return int(self.mesh.p.shape[1])

    @property
    def n_elements(self) -> int:
        """Number of hexahedra."""
        return int(self.mesh.t.shape[1])


def voxel_mesh(model: VoxelModel) -> VoxelMesh:
    """Mesh the solid voxels of ``model`` (vectorised; no Python loop over voxels).

    Raises
    ------
    AssertionError
        If the coordinate check of the mesh fails (a bug, never a user error).
    """
    active = model.active_nodes.ravel()
    grid_nodes = np.flatnonzero(active)
    point_of = np.full(model.n_nodes, -1, dtype=np.int64)
    point_of[grid_nodes] = np.arange(grid_nodes.size)
    voxels = np.flatnonzero(model.solid.ravel())
    corners_vtk = point_of[model.voxel_nodes()[voxels]]  # (Ne, 8) mesh points, VTK order
    t = corners_vtk[:, vtk_to_skfem()].T  # (8, Ne) scikit-fem order
    X = model.node_coordinates().reshape(-1, 3)[grid_nodes].T  # (3, Np)
    mesh = MeshHex(np.ascontiguousarray(X), np.ascontiguousarray(t))
    # map back by coordinates: points -> grid nodes, element centroids -> voxels
    idx = np.rint(mesh.p / model.l0).astype(np.int64)
    node = np.ravel_multi_index(tuple(idx), model.node_shape)
    centroid = mesh.p[:, mesh.t].mean(axis=1)  # (3, Ne)
    vidx = np.floor(centroid / model.l0).astype(np.int64)
    voxel = np.ravel_multi_index(tuple(vidx), model.shape)
    assert np.array_equal(node, grid_nodes), "mesh points do not sit on the active grid nodes"
    assert np.array_equal(voxel, voxels), "elements do not sit on the solid voxels"
    local = np.rint(mesh.p[:, mesh.t] / model.l0).astype(np.int64) - vidx[:, None, :]  # (3, 8, Ne)
    assert np.array_equal(
        local.transpose(2, 1, 0), np.broadcast_to(skfem_corner_order(), (len(voxels), 8, 3))
    ), "element node order"
    return VoxelMesh(mesh=mesh, node=node, voxel=voxel, corner_nodes=corners_vtk)
