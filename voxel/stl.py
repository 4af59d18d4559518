"""Closed triangle meshes (STL) as voxel design domains: reading, volume, voxelisation.

meshio (a dependency already, for VTU) reads ASCII and binary STL.  The inside test is the
classical scan-line parity: a line along z through each voxel-centre column crosses the
closed surface an even number of times, and a voxel centre is inside where an odd number of
crossings lies below it.  It is exact at the voxel centres (the same answer as a generalised
winding-number test for a closed, non-self-intersecting mesh) and costs one pass over the
triangles, each against the columns under its bounding box.  The columns are shifted by
1e-6 l0 and 2e-6 l0 (x, y) so that no line passes exactly through an edge or a vertex of a
mesh aligned with the grid (a cube's face diagonals lie on voxel-centre columns otherwise,
and each crossing would count twice).  trimesh was considered and not added: its
inside test needs rtree or embree (compiled extras) for the same answer, and this file is
the whole of what the project needs (docs/problems.md).

A mesh that is not closed is refused where a voxel-centre column crosses its surface an odd
number of times; a hole in a face parallel to z is not seen by this test (no column crosses
that face), and such a mesh voxelises as if the hole were closed.

Voxelisation error: a voxel is counted by its centre, so the error in volume is a surface
effect, about +-1/2 voxel layer over the surface with cancelling signs; for a sphere of
radius R = k l0 the measured relative error stays within 3 / (2 k) (the surface layer
4 pi R^2 l0 / 2 over the volume 4/3 pi R^3), and is usually far smaller.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

#: Column shifts (x, y) in voxel edges: off every edge and vertex of a grid-aligned mesh.
SHIFT = (1.0e-6, 2.0e-6)


def read_stl(path: str | Path) -> np.ndarray:
    """The triangles of an STL file, shape (n, 3, 3) [m? in the file's own unit].

    Raises
    ------
    ValueError
        A missing, unreadable or empty file, or one with no triangles.
    """
    from .untrusted import read_meshio

    # quiet: meshio warns of an overflow on every ASCII STL
    mesh = read_meshio(path, "stl", "STL file")
    cells = [c.data for c in mesh.cells if c.type == "triangle"]
    if not cells or not sum(len(c) for c in cells):
        raise ValueError(f"{path}: the STL file has no triangles")
    tri = np.asarray(mesh.points, dtype=np.float64)[np.concatenate(cells)]
    if not np.isfinite(tri).all():
        raise ValueError(f"{path}: the STL file has non-finite coordinates")
    return tri


def mesh_volume(tri: np.ndarray) -> float:
    """The enclosed volume of a closed triangle mesh (divergence theorem), >= 0."""
    return float(abs(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum()) / 6.0)


def voxelize(
    tri: np.ndarray, shape: tuple[int, int, int], l0: float, origin: np.ndarray
) -> tuple[np.ndarray, float]:
    """Voxels of the box ``shape`` at ``origin`` (edge ``l0``) whose centres lie inside the mesh.

    Returns
    -------
    inside : ndarray of bool, shape ``shape``
    volume : float
        The mesh's volume (:func:`mesh_volume`), in the file's unit cubed.
    """
    nx, ny, nz = shape
    xc = origin[0] + l0 * (np.arange(nx) + 0.5 + SHIFT[0])
    yc = origin[1] + l0 * (np.arange(ny) + 0.5 + SHIFT[1])
    zc = origin[2] + l0 * (np.arange(nz) + 0.5)
    crossings: list[list[float]] = [[] for _ in range(nx * ny)]
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    lo, hi = np.minimum(np.minimum(a, b), c), np.maximum(np.maximum(a, b), c)
    ix0 = np.searchsorted(xc, lo[:, 0])
    ix1 = np.searchsorted(xc, hi[:, 0], side="right")
    iy0 = np.searchsorted(yc, lo[:, 1])
    iy1 = np.searchsorted(yc, hi[:, 1], side="right")
    for t in np.flatnonzero((ix1 > ix0) & (iy1 > iy0)):
        X, Y = np.meshgrid(xc[ix0[t] : ix1[t]], yc[iy0[t] : iy1[t]], indexing="ij")
        (x1, y1, z1), (x2, y2, z2), (x3, y3, z3) = tri[t]
        det = (y2 - y3) * (x1 - x3) + (x3 - x2) * (y1 - y3)
        if det == 0.0:  # a triangle seen edge-on from z: no crossing
            continue
        l1 = ((y2 - y3) * (X - x3) + (x3 - x2) * (Y - y3)) / det
        l2 = ((y3 - y1) * (X - x3) + (x1 - x3) * (Y - y3)) / det
        l3 = 1.0 - l1 - l2
        hit = (l1 >= 0) & (l2 >= 0) & (l3 >= 0)
        if not hit.any():
            continue
        z = l1 * z1 + l2 * z2 + l3 * z3
        for i, j, zz in zip(*np.nonzero(hit), z[hit]):
            crossings[(ix0[t] + i) * ny + iy0[t] + j].append(float(zz))
    odd = sum(len(zs) % 2 for zs in crossings)
    if odd:
        raise ValueError(
            f"the mesh is not closed: {odd} of the {nx * ny} voxel-centre columns cross its "
            "surface an odd number of times (a hole, or a face missing)"
        )
    inside = np.zeros(shape, dtype=bool)
    for k, zs in enumerate(crossings):
        if zs:
            below = np.searchsorted(np.sort(zs), zc)  # crossings below each centre
            inside[k // ny, k % ny] = (below % 2) == 1
    return inside, mesh_volume(tri)


def write_stl(path: str | Path, tri: np.ndarray) -> None:
    """Write triangles (n, 3, 3) as a binary STL (used by the examples' generator)."""
    import meshio

    pts, inv = np.unique(tri.reshape(-1, 3), axis=0, return_inverse=True)
    meshio.write(
        path, meshio.Mesh(pts, [("triangle", inv.reshape(-1, 3))]), file_format="stl", binary=True
    )


__all__ = ["mesh_volume", "read_stl", "voxelize", "write_stl"]
