"""Which preconditioner an HMPS solve takes, and the ones a backend holds from one design to
the next.

Newton-Krylov's solves (:mod:`hmps.newton`) take the voxel multigrid around HMPS's own Hessian
or ``K_0^-1`` (a sparse LU or AMG of the small-strain stiffness), chosen by the design's shape
and fill (:func:`auto_precondition`); the arc length's and the judgement's solves on ``K_0``
take :func:`judge_precondition`'s.  :class:`Preconditioners` holds the last design's, reuses
them on a close design (:data:`REUSE_FRACTION`) and carries them through a run's checkpoint.
"""

from __future__ import annotations

import numpy as np

from voxel.model import VoxelModel

from numerics.multigrid import COARSEST_DOFS, VoxelMultigrid
from numerics.precondition import THIN, AdaptedPreconditioner, Preconditioner
from numerics.stiffness import dofs_of

#: A Newton-Krylov solve of a design that differs from the one whose ``K_0^-1`` the backend
#: holds in at most this fraction of its solid voxels reuses that preconditioner
#: (:class:`numerics.precondition.AdaptedPreconditioner`) instead of factorising its own: the
#: optimiser's steps change 1-5 % of the voxels, and a fresh LU of the full beam costs 2.7 s,
#: ~70 of its CG iterations (benchmarks/RESULTS.md).
REUSE_FRACTION = 0.1
#: ``precondition = "auto"`` on a plate-like model: the multigrid while at least this fraction of
#: the voxel grid is solid (:func:`auto_precondition`; on the full beam the LU won at fill 0.30
#: and 0.45, the multigrid at 0.37 and everywhere above 0.5).
GMG_MIN_FILL = 0.35
#: ... and on a 3D model: the multigrid while at least this fraction is solid, ``K_0``'s AMG
#: below.  Measured in the stability judgement (2 threads, the static solves of one judgement,
#: multigrid / AMG; the AMG of ``K_0`` is built for the judgement's eigenvalue
#: and rate solves anyway): half block along the 2 500x Case 1 run, 1.41 / 2.96 s at fill 0.60,
#: 0.97 / 1.81 s at 0.31, 1.28 / 0.96 s at 0.15, 1.10 / 0.74 s at 0.08; full block at 0.057,
#: 23.3 / 5.0 s (the judgement 42.4 / 23.6 s): the multigrid's coarse grids lose thin members.
GMG_MIN_FILL_3D = 0.2


def auto_precondition(model: VoxelModel) -> str:
    """The Newton-Krylov preconditioner ``precondition = "auto"`` picks for ``model``.

    *[decision]*, by measurement (2 threads, Newton to 1e-4 at 1x along an IESO sequence of
    8 % removals, ``benchmarks/hmps_solvers.py --sequence``, benchmarks/RESULTS.md, "HMPS
    Newton-Krylov with a geometric multigrid"): the
    multigrid, except on plate-like models (at most :data:`numerics.precondition.THIN` voxels thick)
    less than :data:`GMG_MIN_FILL` solid and on models of at most
    :data:`numerics.multigrid.COARSEST_DOFS` free DOFs, where ``K_0``'s sparse LU is cheaper.
    Full beam, multigrid / LU: 0.55 / 3.05 s solid, 0.92 / 1.49 s at fill 0.69, 1.73 / 2.61 s
    at 0.53, 1.55 / 1.01 s at 0.45, 0.81 / 1.78 s at 0.37, 1.18 / 0.57 s at 0.30; half corner
    block, multigrid / AMG: 0.40 / 6.36 s solid, 0.76 / 2.54 s at 0.29.  A 3D model less than
    :data:`GMG_MIN_FILL_3D` solid takes ``K_0``'s AMG (the full block's 5.7 % design: its
    static solves 4.5x faster).
    """
    n_free = 3 * model.n_active_nodes - int(np.count_nonzero(model.effective_fixed))
    if n_free <= COARSEST_DOFS:
        return "lu"
    if min(model.shape) > THIN:
        return "gmg" if model.solid_count >= GMG_MIN_FILL_3D * model.n_voxels else "amg"
    return "gmg" if model.solid_count >= GMG_MIN_FILL * model.n_voxels else "lu"


#: A 3D design at least this fraction solid takes the voxel multigrid of ``K_0`` for the
#: judgement's rate, linear and eigenvalue solves (:func:`judge_precondition`); below it the
#: AMG.  Measured, one judgement at 10 000x of the half-block Case 1 run's designs refined to
#: the full block, 2 threads beside one 1-thread job, multigrid / AMG: 134 / 318 s solid,
#: 119 / 194 s at fill 0.60, 126 / 125 s at 0.37, 137 / 112 s at 0.22 (at half scale the
#: multigrid still wins at 0.22: 7.1 / 10.5 s; benchmarks/RESULTS.md, "Measurements cited by
#: the code").
JUDGE_GMG_MIN_FILL_3D = 0.5


def judge_precondition(model: VoxelModel) -> str:
    """The ``K_0^-1`` of the arc length's solves, and of the stability judgement's rate, linear
    and eigenvalue solves where they do not take the Newton multigrid bound to the tangent
    (:data:`optimize.tangent.TANGENT_MULTIGRID`: 3D designs under :data:`GMG_MIN_FILL_3D`
    solid, plates, or with that switch off): the voxel multigrid on 3D models at least
    :data:`JUDGE_GMG_MIN_FILL_3D`
    solid, else :class:`numerics.precondition.Preconditioner`'s ``auto`` (LU on plate-like models,
    AMG in 3D).  The multigrid keeps the coarse grids' stiffness where the design is dense and
    loses thin members where it is not (as in :func:`auto_precondition`, at another crossover:
    these solves are on ``K_0``, preconditioned CG and LOBPCG, not Newton's)."""
    if min(model.shape) > THIN and model.solid_count >= JUDGE_GMG_MIN_FILL_3D * model.n_voxels:
        return "gmg"
    return "auto"


def close_designs(a: VoxelModel, b: VoxelModel) -> bool:
    """Same grid, and at most :data:`REUSE_FRACTION` of ``b``'s solid voxels differ."""
    if a.shape != b.shape:
        return False
    return int(np.count_nonzero(a.solid != b.solid)) <= REUSE_FRACTION * max(b.solid_count, 1)


class Preconditioners:
    """The preconditioners an HMPS backend holds: the last design's ``K_0^-1`` and Newton
    multigrid, and what a resumed run restores of them (:meth:`held_state`)."""

    def __init__(self) -> None:
        self._precond: tuple[VoxelModel, Preconditioner] | None = None
        self._multigrid: tuple[VoxelModel, VoxelMultigrid] | None = None
        # restored by restore (a resumed run): the multigrid's lambda_max and the design it was
        # estimated on, and the design whose K_0^-1 was held (rebuilt when first needed)
        self._held_lmax: tuple[float, VoxelModel] | None = None
        self._held_pc: tuple[VoxelModel, str] | None = None

    def held_state(self) -> dict[str, np.ndarray]:
        """What carries from one design to the next, as arrays: a resumed run restores it
        (:meth:`restore`) and so solves every later design as an uninterrupted run does, to the
        bit.

        ``mg_lmax`` (1,) and ``mg_lmax_source`` (nx, ny, nz) bool: the Newton multigrid's
        ``lambda_max`` estimate and the design it was estimated on (a close design reuses it,
        :meth:`for_solve`); ``pc_solid`` (nx, ny, nz) bool and ``pc_kind`` (str): the design
        whose ``K_0^-1`` is held (a close design is preconditioned by it).  Empty before the
        first solve.
        """
        out: dict[str, np.ndarray] = {}
        lmax = self._lmax_held()
        if lmax is not None:
            out["mg_lmax"], out["mg_lmax_source"] = np.array([lmax[0]]), lmax[1].solid.copy()
        if self._precond is not None:
            out["pc_solid"], out["pc_kind"] = (
                self._precond[0].solid.copy(),
                np.array(self._precond[1].kind),
            )
        elif self._held_pc is not None:
            out["pc_solid"], out["pc_kind"] = (
                self._held_pc[0].solid.copy(),
                np.array(self._held_pc[1]),
            )
        return out

    def restore(self, model: VoxelModel, state: dict[str, np.ndarray]) -> None:
        """Take over :meth:`held_state` of a backend that solved designs of ``model`` (the run's
        model: its grid, supports and loads; the state names its designs by their solids)."""
        if "mg_lmax" in state and "mg_lmax_source" in state:
            self._held_lmax = (
                float(state["mg_lmax"][0]),
                model.with_solid(state["mg_lmax_source"].astype(bool)),
            )
        if "pc_solid" in state and "pc_kind" in state:
            self._held_pc = (
                model.with_solid(state["pc_solid"].astype(bool)),
                str(state["pc_kind"]),
            )

    def _lmax_held(self) -> tuple[float, VoxelModel] | None:
        """The multigrid's ``lambda_max`` estimate in hand and the design it was estimated on."""
        if self._multigrid is not None:
            mg = self._multigrid[1]
            v, src = mg.fine_lmax, mg.lmax_source
            return None if v is None or src is None else (v, src)
        return self._held_lmax

    def _held_preconditioner(self) -> tuple[VoxelModel, Preconditioner] | None:
        """The held ``K_0^-1`` (a restored one built now, on its own design)."""
        if self._precond is None and self._held_pc is not None:
            m0, kind = self._held_pc
            self._held_pc = None
            self._precond = (m0, Preconditioner(m0, kind))
        return self._precond

    def release_operators(self) -> None:
        """Unbind the held multigrid's fine level (a solve's or a tangent's product holds that
        state's arrays and its lattice): called when the backend moves to another design, so
        that the last design's arrays are gone before the next one's are made.  The hierarchy
        and its ``lambda_max`` estimate stay held; every use binds its operator first."""
        if self._multigrid is not None:
            self._multigrid[1].bind(None)

    def for_judgement(self, model: VoxelModel) -> Preconditioner:
        """``K_0^-1`` of ``model`` (:func:`judge_precondition`; held for the last model seen):
        what the stability judgement's eigenvalue and rate solves and the arc length
        precondition with."""
        held = self._held_preconditioner()
        if held is not None and held[0] is model:
            return held[1]
        pc = Preconditioner(model, judge_precondition(model))
        self._precond = (model, pc)
        return pc

    def for_solve(
        self, model: VoxelModel, kind: str
    ) -> Preconditioner | AdaptedPreconditioner | VoxelMultigrid:
        """The Newton-Krylov solve's preconditioner of ``kind`` (``"auto"`` resolved already).

        The multigrid is this design's own (its set-up is 0.05 s on the full beam, 0.3 s on the
        full block), held for the last model seen; a design within :data:`REUSE_FRACTION` of
        the held one takes over its ``lambda_max`` estimate (8 Hessian products saved).
        ``K_0^-1`` (LU / AMG): this design's own if it is held, else the held one adapted when
        the designs differ in at most :data:`REUSE_FRACTION` of the solid voxels, else a fresh
        one (which is then held).
        """
        if kind == "gmg":
            if self._multigrid is not None and self._multigrid[0] is model:
                return self._multigrid[1]
            # the held estimate serves a design close to the one it was *estimated* on, not to
            # the last one: along a run each step is close to the one before, but lambda_max
            # grows as holes appear (full beam K_0: 2.86 solid, 3.27 at fill 0.84, 3.63 at 0.69)
            lmax = self._lmax_held()
            reuse = lmax is not None and close_designs(lmax[1], model)
            # the last design's hierarchy goes before this one is made (its coarsest LU alone is
            # ~100 MiB on the block); its estimate stays held until this one is
            self._held_lmax, self._multigrid = lmax, None
            mg = VoxelMultigrid(
                model,
                dofs_of(model),
                lmax=lmax[0] if reuse else None,
                lmax_source=lmax[1] if reuse else None,
            )
            self._multigrid = (model, mg)
            self._held_lmax = None
            return mg
        held = self._held_preconditioner()
        if held is not None and held[1].kind == kind:
            if held[0] is model:
                return held[1]
            if close_designs(held[0], model):
                return AdaptedPreconditioner(held[1], model)
        pc = Preconditioner(model, kind)
        self._precond = (model, pc)
        return pc
