"""The tangent of a design at a state: its lowest eigenpairs, its rates and its linear response.

:class:`TangentModes` is what the judgement of a loading path (:mod:`optimize.stability`) asks
of a backend's tangent stiffness ``K_t`` (docs/optimize.md, "Finite deformation: every design
judged on its loading path"): the linear response to the probe load (point 1: conjugate
gradients on the tangent at rest), the tangent rate of the load-point displacement (point 2,
the hidden-snap test: one CG solve on the tangent) and the lowest eigenvalue (point 4, the
bifurcation test: one-mode LOBPCG in the pencil :data:`EIG_PENCIL`, docs/optimize.md, "The
eigenvalue test's pencil"), each preconditioned as :data:`TANGENT_MULTIGRID` says.

The eigenvalues are reported in the scale of the pencil ``(K_t, K_0)``: ``K_t`` the backend's
tangent at the state (HMPS: the exact Hessian of its energy, the linearised force pass; fem-tl:
its assembled tangent), ``K_0`` the linear hex8 stiffness of the same voxels.  ``mu = 1`` is the
linear FEM stiffness, ``mu = 0`` a singular tangent.  For HMPS the lowest values of ``(K_t, K_0)``
at small loads are ~0.09 (E_art = 0.1 E): the particle modes that only the
oscillation-suppression term stiffens, which do not change with the load; a buckling mode falls
through them towards zero (measured on the quarter-size beam design: 0.089 from 200x to 800x,
then 0.045 at 900x, 0.0076 at 950x, -0.016 at 980x).  The solves' preconditioner is ``K_0^-1``
(:class:`numerics.precondition.Preconditioner`: one sparse LU or AMG hierarchy per design, shared
with HMPS's Newton-Krylov solves) or the backend's Newton multigrid bound to the state's tangent.
"""

from __future__ import annotations

import contextlib
import logging
import math
from typing import Any

import numpy as np
import scipy.sparse.linalg as sla

from voxel.backend import AssembledTangent, SharedPreconditioner, TangentProducts
from voxel.model import VoxelModel

from numerics.eigen import lowest_eigenpairs, start_block
from numerics.precondition import THIN, Preconditioner
from numerics.stiffness import StiffnessOperator, hex8_stiffness
from numerics.threads import one_blas_thread

from .criteria import load_point

log = logging.getLogger(__name__)

#: Relative residual of the conjugate-gradient solve for a tangent rate (:meth:`TangentModes.rate`):
#: the HUMP and SNAP tests need the rate to a few per cent.  The rate is a quadratic functional
#: of the solve (``q . K_t^-1 q``), whose error from CG started at zero is the square of the
#: energy-norm error: measured on a full-block design at fill 0.36 at 5 000x and 10 000x, 1e-3
#: gives it to 1.5e-7 (K_0's AMG) and 1.5e-6 (the tangent multigrid) of its 1e-5 value, in 16
#: against 26 iterations (benchmarks/RESULTS.md, "The judgement on the Newton multigrid").
RATE_TOL = 1e-3
#: Relative residual of the linear probe's CG (:meth:`TangentModes.linear_response`): its
#: load point is the reference stiffness of SOFT (5 %) and it extrapolates the first ramp
#: solve's start (which Newton then corrects).  Measured on the same design (K_0's AMG): 1e-5
#: gives the load point to 2e-11 of 1e-8's, 1e-3 to 1.4e-7 (26 and 16 iterations against 43).
LINEAR_TOL = 1e-3
#: The judgement's solves are preconditioned by the backend's Newton multigrid bound to each
#: state's tangent where the backend's static solves take one (:class:`TangentModes`,
#: ``precondition="auto"``), not by ``K_0^-1``: a V-cycle that smooths the operator itself
#: suits the eigensolve far better.  Measured on a full-block design at fill 0.36 at 10 000x
#: from the same random start: LOBPCG 54 iterations, 9.9 s, against K_0's AMG 135 iterations,
#: 58 s (eigenvalues 0.072488 and 0.072475); the rates tie (41 iterations, 6.7 s, against 16,
#: 7.1 s) and K_0's AMG hierarchy (14-18 s a design) is not built.  3D models only (more than
#: :data:`numerics.precondition.THIN` voxels in every direction): plates keep ``K_0``'s sparse LU.
TANGENT_MULTIGRID = True
#: Eigenpairs computed together.  One: measured on the full beam's small design at 4000x
#: (14 628 DOFs), a block of 1 met EIG_TOL in 59 LOBPCG iterations (0.86 s, lowest eigenvalue
#: 0.054001 against 0.053995 converged), blocks of 2 and 3 in 98 and 91 (1.8 s, 2.2 s).
MODES = 1
#: LOBPCG relative residual tolerance (the sign and the first three digits of the lowest
#: eigenvalue are what is used: 1e-3 gives it to ~1e-5 absolute, above) and the iteration cap.
EIG_TOL = 1e-3
EIG_MAXITER = 200
#: The pencil of the eigenvalue test: ``"reference"``, ``(K_t, K_ref)`` with ``K_ref`` the
#: backend's own tangent at zero displacement (HMPS: its linear stiffness with E_art; FEM-TL:
#: ``K_0``), or ``"K0"``, ``(K_t, K_0)`` (earlier releases).  Both have the same number of negative
#: eigenvalues (Sylvester's law of inertia: ``K_ref`` and ``K_0`` are positive definite), so a
#: verdict's sign is the same; what differs is where LOBPCG lands.  In ``(K_t, K_0)`` HMPS has a
#: dense cluster of E_art particle modes at ~0.08 (the "floor": E_art's share of their K_0
#: energy), local and so eigenvectors of every nearby design's tangent too: one-mode LOBPCG
#: started from one of them (the previous design's lowest, far from failure), or from a random
#: vector, can stop in that cluster while a structural mode lies below it, even a negative one
#: (benchmarks/eigen_start.py: 0.0805 reported against -0.0239; the full block's Case 1 design at
#: the target: 0.0746 reported, 0.0351 found).  In ``(K_t, K_ref)`` the particle modes sit at ~1
#: (K_t and K_ref share their E_art stiffness) and every start found the structural mode
#: (benchmarks/RESULTS.md, "The eigenvalue test in the reference pencil").  The values reported
#: stay in the K_0 scale: each mode's ``x^T K_t x / x^T K_0 x`` (the Ritz value times
#: ``x^T K_ref x / x^T K_0 x``, no extra product).
#: The price: one more tangent product per LOBPCG iteration (on the full block 1.5 s against
#: 1.9 s far from failure, the reference pencil from the parent's mode needing 7 iterations).
EIG_PENCIL = "reference"


#: The linear solves with the tangent (the linear response, the rates) and the eigensolves run
#: with one BLAS thread: their numpy dots and norms otherwise spin OpenBLAS threads against
#: numba's kernels on the same cores (docs/hmps.md: a 65 k-entry dot 1 ms against 30 us on the
#: 2-core VM).  Measured on the full block's 5.7 % design at 10 000x, quiet, 2 threads
#: (benchmarks/RESULTS.md, "The judgement of a thin 3D design made 1.9x faster"): the judgement
#: 37.3 s against 45.1 s (rates 5.9 / 8.1 s, eigensolve 5.6 / 8.0 s, linear response 3.3 /
#: 4.6 s).
ONE_BLAS_THREAD = True


def _blas_limit() -> Any:
    """One BLAS thread for the block (:data:`ONE_BLAS_THREAD`), or no limit."""
    return one_blas_thread() if ONE_BLAS_THREAD else contextlib.nullcontext()


#: The preconditioner of the eigenvalue solves (``K_0^-1``) is
#: :class:`numerics.precondition.Preconditioner` (a sparse LU for plate-like models, AMG for 3D
#: ones: its THIN and AMG_MIN_DOFS say where and why; with HMPS on 3D designs its Newton
#: multigrid bound to the state's tangent where its solves take one, :data:`TANGENT_MULTIGRID`,
#: else :func:`hmps.preconditioning.judge_precondition`).


class TangentModes:
    """Lowest eigenpairs of the tangent ``K_t`` of one design (in the pencil :data:`EIG_PENCIL`,
    the values in the ``K_0`` scale), for any backend with a tangent.

    Parameters
    ----------
    model : VoxelModel
        The design.
    backend : Backend
        ``hmps`` (``tangent_operator``) or ``fem-tl`` (``system(model).evaluate``).
    precondition : {"auto", "lu", "amg", "gmg", "tangent"}
        How the eigenvalue, rate and linear solves are preconditioned.  ``tangent``: one V-cycle
        of the backend's own Newton multigrid (``backend.tangent_multigrid(model)``) with its
        fine level bound to the tangent of the state solved at (:data:`TANGENT_MULTIGRID`);
        ``lu`` / ``amg`` / ``gmg``: ``K_0^-1`` (:class:`numerics.precondition.Preconditioner`).
        ``auto``: ``tangent`` on 3D models where the backend's static solves take the
        multigrid (HMPS on designs at least :data:`hmps.preconditioning.GMG_MIN_FILL_3D` solid),
        else
        the backend's ``K_0^-1`` (``backend.preconditioner(model)``, shared with its Newton
        solves) where it has one, else AMG for 3D models.
    """

    def __init__(self, model: VoxelModel, backend: Any, precondition: str = "auto") -> None:
        if precondition not in ("auto", "lu", "amg", "gmg", "tangent"):
            raise ValueError(
                "precondition must be 'auto', 'lu', 'amg', 'gmg' or 'tangent', "
                f"got {precondition!r}"
            )
        self.model = model
        self.backend = backend
        # the backend's Newton multigrid, bound to the tangent of each state solved at
        # (TANGENT_MULTIGRID): where the backend's solves take one
        mg = None
        if precondition in ("auto", "tangent") and isinstance(backend, TangentProducts):
            wanted = precondition == "tangent" or (TANGENT_MULTIGRID and min(model.shape) > THIN)
            mg = backend.tangent_multigrid(model) if wanted else None
        if precondition == "tangent" and mg is None:
            raise ValueError(
                "precondition 'tangent' needs a backend whose static solves take the "
                f"voxel multigrid on {model.name}"
            )
        self._mg = mg
        if mg is not None:
            self.pc = None
            self.precondition = "tangent"
            self.dofs = mg.dofs
            # a product, not assembled: nothing else needs its entries here
            self.K0 = StiffnessOperator(model, self.dofs)
        else:
            # K_0 and its inverse: the backend's own when it keeps one for its solves (HMPS's
            # Newton-Krylov: one factorisation per design serves both)
            if precondition == "auto" and isinstance(backend, SharedPreconditioner):
                self.pc = backend.preconditioner(model)
            else:
                self.pc = Preconditioner(model, precondition)
            self.precondition = self.pc.kind
            self.dofs = self.pc.dofs
            self.K0 = self.pc.K0
        self.Ke = hex8_stiffness(model.material.E, model.material.nu, model.l0)
        self.n = self.dofs.n_free
        # LOBPCG's tolerance is absolute: the pencil is divided by the mean diagonal of K_0 so
        # that EIG_TOL is relative (unscaled, the residuals of ~1e2 N/m never met it)
        self.scale = float(self.K0.diagonal().mean())
        # flat node-grid-field index of each free DOF (what a backend's tangent operator takes)
        self.entries = self.dofs.from_grid(
            np.arange(model.n_nodes * 3).reshape(model.node_shape + (3,))
        )
        if isinstance(self.K0, StiffnessOperator):
            self.K0s = self.K0.operator(self.scale)
        else:
            self.K0s = self.K0 / self.scale
        self._ref: Any = None  # K_ref / scale (EIG_PENCIL), made at the first eigensolve
        #: The last rate (or linear probe) solve's ``K_t^-1 q`` on the free DOFs [m/N], or None.
        self.rate_vector: np.ndarray | None = None
        #: Tangent products made so far (the linear, rate and eigenvalue solves' work).
        self.products = 0
        sc = self.scale
        solve = mg.solve if mg is not None else self.pc.solve
        # ~ K0s^-1 or K_t^-1 sc
        self._M = sla.LinearOperator(
            (self.n, self.n), matvec=lambda x: sc * solve(np.ravel(x)), dtype=np.float64
        )

    def _operator(self, u_grid: np.ndarray) -> sla.LinearOperator:
        """``K_t`` at the node-grid displacement ``u_grid``, on the free DOFs, divided by
        :attr:`scale`.

        With the tangent multigrid (:attr:`precondition` ``"tangent"``) its fine level is bound
        to this tangent: the preconditioner (:meth:`_precondition`) is of the last operator made."""
        self._check_live()
        m, dofs, sc = self.model, self.dofs, self.scale
        if isinstance(self.backend, TangentProducts):
            mv = self.backend.tangent_operator(m, u_grid, self.entries)
            if self._mg is not None:
                self._mg.bind(mv)
        elif isinstance(self.backend, AssembledTangent):
            sys_ = self.backend.system(m)
            _, K, _ = sys_.evaluate(dofs.from_grid(np.asarray(u_grid)))
            mv = K.dot
        else:
            name = getattr(self.backend, "name", self.backend)
            raise TypeError(f"backend {name!r} has no tangent stiffness")

        def product(x: np.ndarray) -> np.ndarray:
            self.products += 1
            return mv(np.ravel(x)) / sc

        return sla.LinearOperator((self.n, self.n), matvec=product, dtype=np.float64)

    @staticmethod
    def _closest(
        A: sla.LinearOperator, b: np.ndarray, starts: list[np.ndarray | None]
    ) -> np.ndarray | None:
        """The start of a CG solve of ``A x = b``: a single usable one as it is (None: from
        zero); of two or more, the one of least residual (one product each), or zero if none
        beats it.  A parent design's ``K^-1 q`` is the better start along a nonlinear ramp, the
        ramp point below's on a linear one (measured, the box cantilever at 1x: the parent's
        alone cost 5x the rate solves)."""
        ok = [x for x in starts if x is not None and x.shape == b.shape and np.all(np.isfinite(x))]
        if len(ok) <= 1:
            return ok[0] if ok else None
        res = [float(np.linalg.norm(b - A.matvec(x))) for x in ok]
        best = min(range(len(ok)), key=res.__getitem__)
        return ok[best] if res[best] < float(np.linalg.norm(b)) else None

    def _precondition(self) -> sla.LinearOperator:
        """The solves' preconditioner, scaled as the pencil: ``K_0^-1`` (a sparse LU, or one AMG
        or multigrid V-cycle), or one V-cycle of the multigrid bound to the last
        :meth:`_operator`."""
        return self._M

    def reference(self) -> Any:
        """``K_ref / scale`` on the free DOFs: the backend's tangent at zero displacement (HMPS: a
        LinearOperator, a tangent product at zero counted in :attr:`products`), :attr:`K0s`
        where the backend has no tangent operator (FEM-TL's tangent at zero is ``K_0``)."""
        self._check_live()
        if self._ref is None:
            if isinstance(self.backend, TangentProducts):
                rest = np.zeros(self.model.node_shape + (3,))
                mv0 = self.backend.tangent_operator(self.model, rest, self.entries)
                sc = self.scale

                def product(x: np.ndarray) -> np.ndarray:
                    self.products += 1
                    return mv0(np.ravel(x)) / sc

                self._ref = sla.LinearOperator((self.n, self.n), matvec=product, dtype=np.float64)
            else:
                self._ref = self.K0s
        return self._ref

    def lowest(
        self,
        u_grid: np.ndarray,
        start: np.ndarray | None = None,
        k: int = MODES,
        pencil: str | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """The ``k`` lowest eigenvalues of the tangent at a state, in the ``K_0`` scale, and
        their modes.

        Parameters
        ----------
        u_grid : ndarray, shape (nx+1, ny+1, nz+1, 3)
            The state [m].
        start : ndarray, shape (n_free,) or (n_free, j), optional
            Starting vectors (earlier modes).  Each is mixed with a seeded random vector of
            half its norm: a start that is exactly symmetric would keep the iteration out
            of the antisymmetric modes a symmetric structure buckles in.
        pencil : {"reference", "K0"}, optional
            LOBPCG's pencil, ``(K_t, K_ref)`` or ``(K_t, K_0)`` (default :data:`EIG_PENCIL`):
            the same signs; only ``"K0"`` finds the E_art floor (the driver's zero-load value).

        Returns
        -------
        values : ndarray, shape (k,)
            Each mode's ``x^T K_t x / x^T K_0 x``, ascending, dimensionless (1 = the linear FEM
            stiffness): with ``"K0"`` the pencil's eigenvalues; with ``"reference"`` its modes'
            ``K_0`` Rayleigh quotients (upper bounds of ``(K_t, K_0)``'s lowest, the same signs).
        vectors : ndarray, shape (n_free, k)
            The modes on the free DOFs of :attr:`dofs`, each of unit ``K_0`` norm
            (``K_0``-orthonormal with ``"K0"``).
        """
        pencil = EIG_PENCIL if pencil is None else pencil
        if pencil not in ("reference", "K0"):
            raise ValueError(f"pencil must be 'reference' or 'K0', got {pencil!r}")
        A = self._operator(u_grid)
        k = min(k, max(1, self.n // 4))
        X = start_block(self.n, k, np.random.default_rng(0), start)  # seeded: deterministic results
        with _blas_limit():
            if pencil == "K0":
                return lowest_eigenpairs(A, self.K0s, X, self._precondition(), EIG_TOL, EIG_MAXITER)
            B = self.reference()
            vals, vecs = lowest_eigenpairs(A, B, X, self._precondition(), EIG_TOL, EIG_MAXITER)
            # Ritz values are B-Rayleigh quotients and the vectors B-normalised, so x^T K_t x =
            # vals and the K_0 quotient is vals / x^T K_0 x (a K_0 product, no tangent one)
            k0 = np.array([float(x @ (self.K0s @ x)) for x in vecs.T])
            mu = np.asarray(vals) / k0
            order = np.argsort(mu)
            return mu[order], (vecs / np.sqrt(k0))[:, order]

    def linear_response(self, load_factor: float, start: np.ndarray | None = None) -> np.ndarray:
        """The backend's linear response to ``load_factor`` x the loads, a node-grid field [m].

        Conjugate gradients on the tangent at zero displacement, preconditioned by ``K_0^-1``
        (HMPS: ~20 iterations, each one force pass and one triangular solve; fem-tl: 1), from
        ``start`` (a free-DOF ``K^-1 q`` per unit load factor: a parent design's,
        :data:`optimize.stability.PARENT_START`) or from zero.
        """
        A = self._operator(np.zeros(self.model.node_shape + (3,)))
        b = self.dofs.from_grid(self.model.loads) * (load_factor / self.scale)
        with _blas_limit():
            x0 = self._closest(A, b, [None if start is None else start * load_factor])
            x, info = sla.cg(A, b, x0=x0, M=self._precondition(), rtol=LINEAR_TOL, maxiter=500)
        if info != 0:
            log.warning(
                "the linear probe's CG stopped after %d iterations without reaching %g",
                info,
                LINEAR_TOL,
            )
        # the rate's K^-1 q at zero
        self.rate_vector = x / load_factor if load_factor != 0 else None
        return self.dofs.to_grid(self.model, x)

    def rate(
        self,
        u_grid: np.ndarray,
        reference: VoxelModel | None = None,
        start: np.ndarray | None = None,
    ) -> float:
        """Tangent rate of the load-point displacement at a state, ``d(load point)/d(load
        factor)`` [m].

        ``q_ref . K_t^-1 q / sum |q_ref|`` with ``q`` the model's loads and ``q_ref`` those of
        ``reference`` (default: the model; the perfect model when this one is imperfect): one
        conjugate-gradient solve on the tangent, preconditioned as :attr:`precondition` says,
        from ``start`` (a free-DOF ``K_t^-1 q`` of a nearby state, :attr:`rate_vector`; see
        :data:`optimize.stability.RATE_WARM`) or from zero.  The solution is kept as
        :attr:`rate_vector`.  NaN if CG does not converge (a tangent nearly singular or
        indefinite): the callers treat that as a suspect step.
        """
        A = self._operator(u_grid)
        b = self.dofs.from_grid(self.model.loads) / self.scale
        with _blas_limit():
            x0 = self._closest(A, b, start if isinstance(start, (list, tuple)) else [start])
            x, info = sla.cg(
                A, b, x0=x0, M=self._precondition(), rtol=RATE_TOL, maxiter=EIG_MAXITER * 5
            )
        if info != 0 or not np.all(np.isfinite(x)):
            log.info("the tangent rate's CG did not converge (info %d)", info)
            self.rate_vector = None
            return math.nan
        self.rate_vector = x
        return load_point(reference or self.model, self.dofs.to_grid(self.model, x))

    def release(self) -> None:
        """Let go of the solves' machinery (the preconditioner or multigrid, ``K_0``, the
        reference tangent and its work arrays, the rate vector), keeping what
        :meth:`mode_field` and :meth:`mode_energy` need (the model, the numbering, ``K_e``).

        A judged run keeps each step's verdict, and a verdict its modes: without this, the
        designs' multigrids and tangent work states stayed alive with them (four designs' at
        once in a five-step run of the full block, 1.7 GB against 0.7 GB for one judgement).
        Eigen-, rate and linear solves raise after it.
        """
        self.backend = self.pc = self._mg = self._ref = self._M = None
        self.K0 = self.K0s = self.rate_vector = self.entries = None
        self._released = True

    def _check_live(self) -> None:
        if getattr(self, "_released", False):
            raise RuntimeError("TangentModes: released (its solves' machinery is gone)")

    def mode_field(self, vector: np.ndarray) -> np.ndarray:
        """A free-DOF mode as a node-grid field (nx+1, ny+1, nz+1, 3), unit largest component."""
        g = self.dofs.to_grid(self.model, vector)
        peak = float(np.abs(g).max())
        return g / peak if peak > 0 else g

    def mode_energy(self, vector: np.ndarray) -> np.ndarray:
        """Linear strain energy ``1/2 phi_e^T K_e phi_e`` of a mode per voxel, (nx, ny, nz),
        normalised to sum 1 over the design: where the mode bends the structure."""
        from fem_reference.linear import element_energies

        e = element_energies(self.model, self.dofs.to_grid(self.model, vector), self.Ke)
        total = float(e.sum())
        return e / total if total > 0 else e
