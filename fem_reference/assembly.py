"""Degrees of freedom, the supports check, replicated assembly and linear solvers of the voxel FEM.

Every voxel is the same cube, so the 24 x 24 element stiffness is computed once (by
scikit-fem, :func:`element_stiffness`) and *replicated*.  The global matrix is built on the
node grid as blocks: node ``i`` couples with node ``i + d`` for the 27 offsets
``d in {-1, 0, 1}^3``, and block ``(i, d)`` is the sum over the (up to 8) solid voxels that
hold both nodes of the matching 3 x 3 block of the element matrix.  That is 64 vectorised
slice additions, after which the CSR matrix is written directly in sorted order with only
the free degrees of freedom (supports by condensation): no 24 x 24 x n_elements COO list
(153 M entries for the 265k-voxel corner block).

DOF numbering: mesh point ``p`` (the active nodes in node-grid C order, as in
:mod:`fem_reference.mesh`) has DOFs ``3 p + c``.
"""

from __future__ import annotations

import functools
import itertools
import logging
import time

import numpy as np
import scipy.sparse
import scipy.sparse.linalg
from skfem import Basis, ElementHex1, ElementVector, MeshHex, asm
from skfem.models.elasticity import linear_elasticity

from voxel.model import CORNERS, VoxelModel
from voxel.topology import parts

from numerics.stiffness import Dofs, amg_hierarchy, dofs_of, rigid_body_modes  # noqa: F401  (re-exported: the FEM's numbering is the shared one)

log = logging.getLogger(__name__)

#: scikit-fem's quadrature order giving the full 2 x 2 x 2 Gauss rule on hexahedra (its
#: default for ElementHex1 uses 64 points per element).
INTORDER = 3
#: The 27 node offsets of the block stencil, ordered so that their flat node-grid offsets
#: increase (which keeps CSR columns sorted).
OFFSETS = np.array(list(itertools.product((-1, 0, 1), repeat=3)), dtype=np.int64)


class FEMError(ValueError):
    """A model the FEM reference cannot solve as posed (a mechanism, a floating part)."""


@functools.lru_cache(maxsize=16)
def element_stiffness(E: float, nu: float, l0: float) -> np.ndarray:
    """Small-strain stiffness of one cubic voxel [N/m], shape (24, 24).

    Rows and columns ``3 k + c``: corner ``k`` in :data:`voxel.CORNERS` (VTK) order,
    component ``c``.  Computed by scikit-fem (``ElementVector(ElementHex1)``, 2 x 2 x 2 Gauss)
    on a one-element mesh and mapped to that order by node coordinates.
    """
    cube = MeshHex.init_tensor(np.array([0.0, l0]), np.array([0.0, l0]), np.array([0.0, l0]))
    basis = Basis(cube, ElementVector(ElementHex1()), intorder=INTORDER)
    lam = E * nu / ((1 + nu) * (1 - 2 * nu))
    mu = E / (2 * (1 + nu))
    K = asm(linear_elasticity(lam, mu), basis).toarray()
    pts = np.rint(cube.p.T / l0).astype(np.int64)  # (8, 3) corner offsets of the mesh points
    dof = np.empty(24, dtype=np.int64)
    for k, c in enumerate(CORNERS):
        p = int(np.flatnonzero((pts == c).all(axis=1))[0])
        dof[3 * k : 3 * k + 3] = basis.nodal_dofs[:, p]
    Ke = K[np.ix_(dof, dof)]
    Ke = 0.5 * (Ke + Ke.T)  # symmetric to round-off already; make it exact
    Ke.setflags(write=False)
    return Ke


def check_supported(model: VoxelModel) -> None:
    """Raise :class:`FEMError` if some face-connected part of the solid is not held by supports.

    Hexahedra that share only an edge or a node are hinged, so each face-connected part of
    the solid must be held on its own (:func:`voxel.topology.parts`): a free part, or one held
    at a single node or along one line, is a mechanism and makes the stiffness singular.
    """
    found = parts(model)
    if found.n_parts == 0:
        raise FEMError("the model has no solid voxel")
    for part in range(1, found.n_parts + 1):
        free_modes = int(found.free_modes[part])
        if free_modes:
            vox = tuple(int(i) for i in np.argwhere(found.labels == part)[0])
            size = int(np.count_nonzero(found.labels == part))
            raise FEMError(
                f"the solid has a part the supports do not hold ({free_modes} rigid-body "
                "motion(s) free): "
                f"the face-connected part with voxel {vox} ({size} voxels); a mechanism or a "
                "floating part "
                "makes the stiffness singular (parts joined only along an edge or at a node are "
                "hinges)"
            )


def block_stiffness(model: VoxelModel, Ke: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Node-grid blocks of the assembled stiffness.

    Returns
    -------
    blocks : ndarray, shape (27, nx+1, ny+1, nz+1, 3, 3)
        ``blocks[d, i]`` couples node ``i`` with node ``i + OFFSETS[d]``.
    linked : ndarray of bool, shape (27, nx+1, ny+1, nz+1)
        Whether a solid voxel holds both nodes (the sparsity pattern).
    """
    nx, ny, nz = model.shape
    nshape = model.node_shape
    blocks = np.zeros((27,) + nshape + (3, 3))
    linked = np.zeros((27,) + nshape, dtype=bool)
    s = model.solid
    sf = s.astype(np.float64)[..., None, None]
    for k, ck in enumerate(CORNERS):
        sl = (slice(ck[0], ck[0] + nx), slice(ck[1], ck[1] + ny), slice(ck[2], ck[2] + nz))
        for l, cl in enumerate(CORNERS):
            d = int(np.flatnonzero((OFFSETS == cl - ck).all(axis=1))[0])
            blocks[(d,) + sl] += sf * Ke[3 * k : 3 * k + 3, 3 * l : 3 * l + 3]
            linked[(d,) + sl] |= s
    return blocks, linked


def assemble_free(model: VoxelModel, dofs: Dofs, Ke: np.ndarray) -> scipy.sparse.csr_matrix:
    """The stiffness restricted to the free DOFs, CSR with sorted indices [N/m]."""
    from .kernels import csr_from_blocks

    blocks, linked = block_stiffness(model, Ke)
    nshape = model.node_shape
    strides = np.array([nshape[1] * nshape[2], nshape[2], 1], dtype=np.int64)
    flat_off = OFFSETS @ strides
    order = np.argsort(flat_off, kind="stable")  # increasing column order
    indptr, indices, data = csr_from_blocks(
        blocks.reshape(27, -1, 3, 3),
        linked.reshape(27, -1),
        order,
        flat_off,
        dofs.grid_nodes,
        dofs.point_of,
        dofs.free_index,
        dofs.n_free,
    )
    K = scipy.sparse.csr_matrix((data, indices, indptr), shape=(dofs.n_free, dofs.n_free))
    K.has_sorted_indices = True
    return K


def pattern_free(model: VoxelModel, dofs: Dofs) -> scipy.sparse.csr_matrix:
    """The sparsity pattern of the condensed stiffness (data = 0), for assembling other matrices
    into."""
    K = assemble_free(model, dofs, np.ones((24, 24)))
    K.data[:] = 0.0
    return K


def solve_linear(
    K: scipy.sparse.csr_matrix,
    f: np.ndarray,
    method: str,
    modes: np.ndarray | None = None,
    direct_max_dofs: int = 300_000,
    cg_rtol: float = 1e-8,
    model: VoxelModel | None = None,
    dofs: Dofs | None = None,
    order: np.ndarray | None = None,
) -> tuple[np.ndarray, dict]:
    """Solve ``K x = f`` for an SPD ``K``: sparse direct, pyamg smoothed aggregation + CG, or
    geometric multigrid + CG.

    Parameters
    ----------
    method : {"auto", "direct", "amg", "gmg"}
        ``auto`` is direct up to ``direct_max_dofs`` unknowns, AMG above.  ``gmg`` needs
        ``model`` and ``dofs`` and falls back to AMG-CG (with a warning, and the rigid-body
        modes computed then if ``modes`` is not given) if its CG fails.
    modes : ndarray, optional
        Near-null space for AMG (the rigid-body modes; without them CG needed 1239
        iterations instead of 35 on the corner block, per the prototype).
    order : ndarray, optional
        The direct solve's fill-reducing order (:func:`nested_dissection`).

    Raises
    ------
    FEMError
        If the factorisation finds the matrix singular.
    """
    n = K.shape[0]
    use_direct = method == "direct" or (method == "auto" and n <= direct_max_dofs)
    t = time.perf_counter()
    info: dict = {}
    if method == "gmg":
        from .solvers import MultigridSolver  # noqa: PLC0415  (numerics.multigrid is heavy to import)

        if model is None or dofs is None:
            raise ValueError("solve_linear(method='gmg') needs the model and its dofs")
        x, info = MultigridSolver(model, dofs).solve(K, f, cg_rtol)
        if info["cg_status"] == "converged":
            info["solve_s"] = time.perf_counter() - t
        else:
            log.warning(
                "GMG-CG stopped (%s, relative residual %.2e after %d iterations); solving by "
                "AMG-CG",
                info["cg_status"],
                info["cg_residual"],
                info["cg_iterations"],
            )
            use_direct = False
            method = "amg"
            if modes is None:
                modes = rigid_body_modes(model, dofs)
    if use_direct:
        lu = lu_factor(K, order)
        x = lu.solve(f)
        info = {"solver": "direct", "solve_s": time.perf_counter() - t}
    elif method != "gmg":
        ml = amg_hierarchy(K, modes)
        res: list[float] = []
        x = ml.solve(f, tol=cg_rtol, accel="cg", maxiter=2000, residuals=res)
        rel = float(np.linalg.norm(f - K @ x) / np.linalg.norm(f))
        info = {
            "solver": "amg-cg",
            "cg_iterations": len(res) - 1,
            "cg_residual": rel,
            "solve_s": time.perf_counter() - t,
        }
        if not rel <= 10 * cg_rtol:
            log.warning(
                "AMG-CG stopped at relative residual %.2e (asked %.1e) after %d iterations",
                rel,
                cg_rtol,
                len(res) - 1,
            )
    if not np.isfinite(x).all():
        raise FEMError("the linear solve produced NaN or inf: the stiffness matrix is singular")
    return x, info


#: Nested dissection stops splitting a box of at most this many nodes (its DOFs are then
#: ordered as they come; SuperLU's supernodes handle such small dense blocks well).
ND_LEAF_NODES = 64


def nested_dissection(model: VoxelModel, dofs: Dofs) -> np.ndarray:
    """A geometric nested-dissection order of the free DOFs, for :func:`lu_factor`.

    The box of mesh points is cut in two by the node plane across its longest side, each half
    is ordered the same way, and the plane (the separator) comes last; a node's DOFs stay
    together.  On the voxel grid this is the classical ordering for 3D meshes: the corner
    block at scale 0.3 (24 150 DOFs) factors in 2.14 s with 20.7 M factor entries against
    4.70 s and 30.3 M for SuperLU's own ``MMD_AT_PLUS_A`` (2 cores, shared;
    benchmarks/RESULTS.md, "The FEM reference at 3D scale: first measurements").

    Returns
    -------
    ndarray of int64, shape (n_free,)
        ``order[k]`` = the free DOF placed at position ``k``.
    """
    ijk = np.array(
        np.unravel_index(dofs.grid_nodes, model.node_shape), dtype=np.int64
    ).T  # (points, 3)
    out: list[np.ndarray] = []
    # iterative: a box comes out as [left..., right..., separator]; the work stack holds boxes
    # to split and, as ("sep", idx), separators to emit once both halves are out
    work: list = [("box", np.arange(len(ijk)))]
    while work:
        kind, idx = work.pop()
        if kind == "sep" or len(idx) <= ND_LEAF_NODES:
            out.append(idx)
            continue
        c = ijk[idx]
        lo, hi = c.min(axis=0), c.max(axis=0)
        a = int(np.argmax(hi - lo))
        if hi[a] - lo[a] < 2:
            out.append(idx)
            continue
        mid = lo[a] + (hi[a] - lo[a]) // 2
        left, sep, right = idx[c[:, a] < mid], idx[c[:, a] == mid], idx[c[:, a] > mid]
        # popped: left, right, then the separator
        work += [
            ("sep", sep),
            ("box", right),
            ("box", left),
        ]
    points = np.concatenate(out)
    dof = (3 * points[:, None] + np.arange(3)).ravel()
    keep = dofs.free_index[dof] >= 0
    return dofs.free_index[dof[keep]].astype(np.int64)


class PermutedLU:
    """SuperLU factors of ``K[order][:, order]`` that solve with ``K`` (see :func:`lu_factor`)."""

    def __init__(self, lu, order: np.ndarray) -> None:  # noqa: ANN001
        self.lu = lu
        self.order = order
        # a symmetric permutation keeps the inertia and the sign of the determinant
        self.U, self.L, self.perm_r, self.perm_c = lu.U, lu.L, lu.perm_r, lu.perm_c

    def solve(self, b: np.ndarray) -> np.ndarray:
        """``K^-1 b`` for ``b`` of shape (n,) or (n, k)."""
        x = np.empty_like(b, dtype=np.float64)
        x[self.order] = self.lu.solve(np.ascontiguousarray(b[self.order]))
        return x


def lu_factor(K: scipy.sparse.csr_matrix, order: np.ndarray | None = None):  # noqa: ANN201
    """SuperLU factors of a symmetric ``K``: symmetric mode first, partial pivoting as the fallback.

    Symmetric mode (diagonal pivots, the minimum-degree ordering of ``K^T + K`` applied to rows
    and columns alike) factors ``P K P^T = L U`` with ``U = D L^T``: measured 2.9 s against
    3.6 s with partial pivoting for the 65 514-DOF clamped beam, and it gives the inertia
    (:func:`negative_pivots`).  An indefinite tangent whose diagonal pivot vanishes falls back
    to partial pivoting.  With ``order`` (:func:`nested_dissection`, for 3D models) the matrix
    is permuted by it symmetrically and factored in that order (SuperLU's ``NATURAL``); the
    factors come as a :class:`PermutedLU`, which solves with ``K`` and keeps the inertia.

    Raises
    ------
    FEMError
        If SuperLU finds the matrix exactly singular.
    """
    A = K.tocsr()[order][:, order].tocsc() if order is not None else K.tocsc()
    spec = "NATURAL" if order is not None else "MMD_AT_PLUS_A"
    try:
        lu = scipy.sparse.linalg.splu(
            A, permc_spec=spec, diag_pivot_thresh=0.0, options={"SymmetricMode": True}
        )
    except RuntimeError:
        try:
            lu = scipy.sparse.linalg.splu(A, permc_spec=spec)
        except RuntimeError as exc:
            raise FEMError(
                f"the stiffness matrix is singular ({exc}): a mechanism or an unsupported part"
            ) from None
    return PermutedLU(lu, order) if order is not None else lu


def negative_pivots(lu) -> int | None:  # noqa: ANN001
    """Number of negative eigenvalues of ``K`` (Sylvester) when SuperLU kept a symmetric
    permutation, else None."""
    if np.array_equal(lu.perm_r, lu.perm_c):
        return int(np.count_nonzero(lu.U.diagonal() < 0))
    return None


def det_sign(lu) -> int:  # noqa: ANN001
    """Sign of ``det K`` from SuperLU factors ``P_r K P_c = L U`` (L has a unit diagonal)."""
    neg = negative_pivots(lu)
    if neg is not None:
        return -1 if neg % 2 else 1
    sign = int(np.prod(np.sign(lu.U.diagonal())))
    for perm in (lu.perm_r, lu.perm_c):
        sign *= _perm_sign(perm)
    return sign


def _perm_sign(perm: np.ndarray) -> int:
    """Parity of a permutation: (-1)^(n - number of cycles)."""
    perm = np.asarray(perm)
    n = len(perm)
    seen = np.zeros(n, dtype=bool)
    cycles = 0
    for i in range(n):
        if not seen[i]:
            cycles += 1
            j = i
            while not seen[j]:
                seen[j] = True
                j = perm[j]
    return -1 if (n - cycles) % 2 else 1
