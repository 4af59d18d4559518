"""Certificates: how far a design is from failing under its design load, by both backends.

A certificate of a design at load factor ``alpha`` holds

* the HMPS path judgement at ``alpha`` (:func:`optimize.stability.judge_path`, the optimiser's
  own check: a perfect model, the tangent's lowest eigenvalue), and the same judgement at
  ``max_ratio x alpha``, which finds where the perfect model fails above ``alpha``;
* the HMPS snap-through factor of the model made imperfect by a small load in the FEM
  buckling mode (:func:`fem_reference.imperfect_model`), ramped in 10 % steps from
  ``alpha / 4`` and bisected to 1 % (:func:`optimize.stability.hmps_snap_factor`);
* the FEM-TL perfect path's first bifurcation load and the limit load of the branch a real
  structure takes (:func:`fem_reference.buckled_limit_load`), by arc-length;
* the FEM-linear compliance at ``alpha`` (what a small-deformation design would be rated by);
* ``margin = lowest failure factor / alpha`` over HMPS snap, FEM bifurcation and FEM limit,
  and a verdict: the design *carries* its load when HMPS and FEM both put every failure at or
  above ``alpha``.

Each search stops at ``max_ratio x alpha`` (2 by default): a failure beyond it is reported
as "none up to" that load, and the margin as at least ``max_ratio``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from voxel import io
from voxel.model import VoxelModel

from .stability import PathVerdict, SnapResult, hmps_snap_factor, judge_path

log = logging.getLogger(__name__)

#: The searches go up to this multiple of the design load (a margin of 2 is ample for a
#: design question; the full ramp to 20x took the validation's beam study 10 minutes).
MAX_RATIO = 2.0
#: The HMPS ramp starts at this fraction of the design load (a design loaded beyond a limit
#: would otherwise start on a post-snap branch).
START_FRACTION = 0.25


@dataclass
class Certificate:
    """The numbers of one certificate (also ``certificate.json``)."""

    design: str
    load_factor: float
    max_ratio: float
    hmps_judgement: str
    hmps_stable: bool
    # the perfect model's (tangent eigenvalues), up to max_ratio x alpha
    hmps_failure_factor: float | None
    hmps_snap_factor: float | None
    hmps_snap_bracket: list[float] | None
    imperfection: float
    fem_bifurcation_factor: float | None
    fem_limit_factor: float | None
    fem_linear_compliance_J: float
    hmps_compliance_J: float | None
    margin_hmps: float
    margin_fem: float
    margin: float
    carries: bool
    verdict: str
    seconds: dict[str, float] = field(default_factory=dict)
    curves: dict[str, list[list[float]]] = field(default_factory=dict)
    hmps_arc_length: str | None = (
        None  # kind of the perfect model's first critical point by arc length (if asked)
    )
    hmps_arc_length_factor: float | None = None

    @classmethod
    def load(cls, path: Path) -> Certificate:
        """Read a ``certificate.json`` written by :func:`certify`.

        Raises
        ------
        voxel.untrusted.FileRefused
            Not a regular file, not JSON, or not a certificate's fields and types (a
            ``ValueError``, naming the file and the field).
        """
        from voxel import untrusted

        data = untrusted.json_object(path, "certificate")
        known = {f.name: f for f in fields(cls)}
        unknown = [k for k in data if k not in known]
        untrusted.require(
            not unknown, path, f"not a certificate: unknown field {unknown[0]!r}" if unknown else ""
        )
        for name, f in known.items():
            required = f.default is MISSING and f.default_factory is MISSING
            untrusted.require(name in data or not required, path, f"not a certificate: no {name!r}")
            if name in data:
                untrusted.require(
                    _FIELD_TYPES[name](data[name]),
                    path,
                    f"not a certificate: {name!r} is {data[name]!r:.60}, not {f.type}",
                )
        return cls(**data)

    def _m(self, margin: float) -> str:
        """A margin as printed: at the search's cap it is a lower bound (nothing failed below
        it)."""
        return f">= {margin:.3f} (search capped)" if margin >= self.max_ratio else f"{margin:.3f}"

    def lines(self) -> list[str]:
        """The certificate as markdown lines (the run report's section)."""
        a = self.load_factor

        def f(x: float | None) -> str:
            return (
                f"none up to {self.max_ratio * a:.6g}x"
                if x is None
                else f"{x:.6g}x ({x / a:.3f} of the design load)"
            )

        return [
            f"**{self.verdict}**",
            "",
            "| quantity | value |",
            "|---|---|",
            f"| design load factor | {a:g} |",
            "| HMPS path judgement at the design load (perfect model, tangent eigenvalues) | "
            f"{self.hmps_judgement} |",
            f"| HMPS perfect model's failure (the same judgement up to {self.max_ratio:g}x the "
            f"load) | {f(self.hmps_failure_factor)} |",
            f"| HMPS snap-through (imperfect model, {self.imperfection:.0e} of the load in the "
            f"FEM mode, 1 %) | {f(self.hmps_snap_factor)} |",
            *(
                [
                    "| HMPS arc length on the perfect path (first "
                    f"{self.hmps_arc_length or 'critical point'}) | "
                    f"{f(self.hmps_arc_length_factor)} |"
                ]
                if self.hmps_arc_length is not None
                else []
            ),
            f"| FEM-TL bifurcation on the perfect path | {f(self.fem_bifurcation_factor)} |",
            f"| FEM-TL limit load of the branch taken | {f(self.fem_limit_factor)} |",
            f"| FEM-linear compliance at the design load | {self.fem_linear_compliance_J:.6g} J |",
            "| HMPS compliance at the design load | "
            + ("-" if self.hmps_compliance_J is None else f"{self.hmps_compliance_J:.6g} J")
            + " |",
            f"| margin (lowest failure / design load; HMPS, FEM) | {self._m(self.margin)} "
            f"({self._m(self.margin_hmps)}, {self._m(self.margin_fem)}) |",
            "| seconds (HMPS judgement, HMPS ramp, FEM) | "
            f"{self.seconds.get('judgement', 0):.1f}, {self.seconds.get('hmps_ramp', 0):.1f}, "
            f"{self.seconds.get('fem', 0):.1f} |",
            "",
            "![load-displacement](certificate.png)",
            "",
        ]


def _hmps_judgements(
    hb: Any,  # noqa: ANN401
    model: VoxelModel,
    a: float,
    top: float,
) -> tuple[PathVerdict, PathVerdict]:
    """The HMPS perfect path's judgement at the design load ``a`` and at the search's ``top``.

    Returns
    -------
    verdict, beyond : PathVerdict
        At ``a``; at ``top`` (started from the mode at ``a``) where ``a`` is stable, else
        ``verdict`` again.
    """
    verdict = judge_path(hb, model, a)
    # where the HMPS perfect model fails above the design load: the same judgement at the top
    beyond = judge_path(hb, model, top, start_mode=verdict.mode_grid) if verdict.stable else verdict
    return verdict, beyond


def _fem_paths(model: VoxelModel, a: float, top: float) -> tuple[Any, Any, Any]:
    """The FEM part: the imperfect model, its buckled limit path and the linear solve at ``a``.

    Returns
    -------
    imp : fem_reference.Imperfection
        The model made imperfect in its buckling mode, with the perfect path traced.
    fem : fem_reference.ArcLengthResult
        The path of the branch a real structure takes, to its limit.
    lin : Response
        The FEM-linear solve at the design load ``a``.
    """
    from fem_reference import LinearFEMBackend, buckled_limit_load, imperfect_model

    # the FEM perfect path to its first bifurcation (or past its limit), stopped past the top
    # load (a crossing is confirmed by the next point, so the trace goes a little beyond)
    stop = {"max_steps": 120, "steps_after_limit": 4, "stop_load_factor": 1.5 * top}
    imp = imperfect_model(model, **stop)
    fem = buckled_limit_load(model, perfect=imp.perfect, **stop)
    lin = LinearFEMBackend().solve(model, a)
    return imp, fem, lin


def _hmps_ramp(
    hb: Any,  # noqa: ANN401
    imperfect: VoxelModel,
    model: VoxelModel,
    a: float,
    top: float,
) -> SnapResult:
    """The HMPS snap-through factor of the ``imperfect`` model, ramped from a fraction of ``a``.

    The ramp uses ``hb``'s settings with the residual tolerance at most 1e-5.
    """
    from hmps import HMPSBackend

    ramp_backend = HMPSBackend(
        dataclasses.replace(
            hb.params,
            tol=min(hb.params.tol, 1e-5),
            max_steps=max(hb.params.max_steps, 200_000),
            progress=False,
        )
    )
    return hmps_snap_factor(
        imperfect, start=START_FRACTION * a, max_factor=top, reference=model, backend=ramp_backend
    )


def _failure_factors(
    verdict: PathVerdict,
    beyond: PathVerdict,
    snap: SnapResult,
    imp: Any,  # noqa: ANN401
    fem: Any,  # noqa: ANN401
    arc: Any,  # noqa: ANN401
    a: float,
    top: float,
) -> tuple[float | None, float | None, float | None, float, float]:
    """The failures found up to ``top`` and the margins they give.

    Returns
    -------
    bif, lim : float or None
        The FEM bifurcation and limit load factors (None above ``top`` or none).
    arc_factor : float or None
        The HMPS arc length's critical load factor (None if not asked or none).
    m_h, m_f : float
        The HMPS and the FEM margins: the lowest failure factor over ``a``.
    """
    bif = imp.perfect.bifurcation_load_factor if imp.perfect.bifurcation_before_limit else None
    if bif is not None and bif > top:
        bif = None
    lim = (
        fem.limit_load_factor
        if fem.limit_load_factor is not None and fem.limit_load_factor <= top
        else None
    )
    arc_factor = None if arc is None or arc.kind == "none" else arc.load_factor
    hmps_fail = [
        x
        for x in (snap.factor, verdict.failure_factor, beyond.failure_factor, arc_factor)
        if x is not None and x <= top
    ]
    m_h = min(hmps_fail + [top]) / a
    # an FEM trace that ended (step cap, no convergence) before the top certifies only what it
    # reached
    reach = max([p.load_factor for p in imp.perfect.path] + [p.load_factor for p in fem.path])
    m_f = min(x for x in (bif, lim, min(top, reach)) if x is not None) / a
    if reach < top and bif is None and lim is None:
        log.warning(
            "the FEM path ended at %.6g x, below the search's top %.6g x: its margin is what it "
            "reached",
            reach,
            top,
        )
    return bif, lim, arc_factor, m_h, m_f


def _verdict_text(
    name: str, a: float, margin: float, max_ratio: float, m_h: float, m_f: float
) -> str:
    """The certificate's verdict in words: carries its design load ``a``, or fails before it."""
    if margin >= 1.0:
        return f"{name} carries its design load {a:g}x: lowest failure at {margin:.3f} of it" + (
            " (none found up to the search's top)" if margin >= max_ratio else ""
        )
    return (
        f"{name} FAILS before its design load {a:g}x: at {margin:.3f} of it (HMPS {m_h:.3f}, "
        f"FEM {m_f:.3f})"
    )


def _certificate(
    name: str,
    a: float,
    max_ratio: float,
    judgements: tuple[PathVerdict, PathVerdict],
    snap: SnapResult,
    fem_parts: tuple[Any, Any, Any],
    arc: Any,  # noqa: ANN401
    secs: dict[str, float],
) -> Certificate:
    """The verdict: the margins of both backends' failures, and the certificate that holds them.

    Parameters
    ----------
    name, a, max_ratio
        As for :func:`certify` (``a`` the design load factor).
    judgements
        ``verdict, beyond`` of :func:`_hmps_judgements`.
    snap
        The HMPS ramp's snap-through (:func:`_hmps_ramp`).
    fem_parts
        ``imp, fem, lin`` of :func:`_fem_paths`.
    arc
        The HMPS arc length's critical point, or None where not asked.
    secs
        Seconds by part of the work.
    """
    verdict, beyond = judgements
    imp, fem, lin = fem_parts
    top = max_ratio * a
    bif, lim, arc_factor, m_h, m_f = _failure_factors(verdict, beyond, snap, imp, fem, arc, a, top)
    margin = min(m_h, m_f)
    carries = margin >= 1.0
    text = _verdict_text(name, a, margin, max_ratio, m_h, m_f)
    return Certificate(
        design=name,
        load_factor=a,
        max_ratio=max_ratio,
        hmps_judgement=verdict.summary(),
        hmps_stable=verdict.stable,
        hmps_failure_factor=beyond.failure_factor,
        hmps_snap_factor=snap.factor,
        hmps_snap_bracket=list(snap.bracket) if snap.bracket else None,
        imperfection=imp.amplitude,
        fem_bifurcation_factor=bif,
        fem_limit_factor=lim,
        fem_linear_compliance_J=lin.compliance,
        hmps_compliance_J=verdict.response.compliance if verdict.stable else None,
        margin_hmps=m_h,
        margin_fem=m_f,
        margin=margin,
        carries=carries,
        verdict=text,
        seconds=secs,
        curves={
            "hmps": [list(p) for p in snap.curve],
            "fem": [[p.load_factor, p.load_point_displacement] for p in fem.path],
        },
        hmps_arc_length=None if arc is None else arc.kind,
        hmps_arc_length_factor=arc_factor,
    )


def certify(
    model: VoxelModel,
    load_factor: float,
    name: str = "design",
    out: Path | None = None,
    max_ratio: float = MAX_RATIO,
    hmps: Any = None,
    arc_length: bool = False,
) -> Certificate:
    """Certify ``model`` (a design) at ``load_factor``; write ``certificate.json`` and ``.png`` into
    ``out``.

    Parameters
    ----------
    model : VoxelModel
        The design (its solid mask applied).
    load_factor : float
        The design load factor ``alpha`` (> 0).
    name : str
        What the certificate calls the design (a file name).
    out : path, optional
        Folder for ``certificate.json`` and ``certificate.png``.
    max_ratio : float
        Searches stop at ``max_ratio x alpha``.
    hmps : HMPSBackend, optional
        The HMPS backend (the run's; default settings otherwise); the snap ramp uses its
        settings with the residual tolerance 1e-5 (see :func:`optimize.stability.hmps_snap_factor`).
    arc_length : bool
        Also follow the HMPS perfect path by arc length to its first limit point or
        bifurcation (:meth:`hmps.HMPSBackend.limit_point`), which then counts among the HMPS
        failures.  Measured on the padded full beam's 1.6x design: 85 s, limit at 7 337x against
        the ramp's 7 339x; off by default (the ramp and the judgement already bound it).

    Returns
    -------
    Certificate
    """
    from hmps import HMPSBackend

    if not (
        isinstance(load_factor, (int, float)) and math.isfinite(load_factor) and load_factor > 0
    ):
        raise ValueError(f"the load factor must be a finite number > 0, got {load_factor!r}")
    a = float(load_factor)
    top = max_ratio * a
    if out is not None:  # fail on an unusable folder now, not after the work
        Path(out).mkdir(parents=True, exist_ok=True)
    secs: dict[str, float] = {}
    t = time.perf_counter()
    hb = hmps or HMPSBackend()
    verdict, beyond = _hmps_judgements(hb, model, a, top)
    secs["judgement"] = time.perf_counter() - t
    t = time.perf_counter()
    imp, fem, lin = _fem_paths(model, a, top)
    secs["fem"] = time.perf_counter() - t
    t = time.perf_counter()
    snap = _hmps_ramp(hb, imp.model, model, a, top)
    secs["hmps_ramp"] = time.perf_counter() - t
    arc = None
    if arc_length:
        t = time.perf_counter()
        arc = hb.limit_point(model, START_FRACTION * a, top)
        secs["hmps_arc_length"] = time.perf_counter() - t
    cert = _certificate(name, a, max_ratio, (verdict, beyond), snap, (imp, fem, lin), arc, secs)
    log.info("%s", cert.verdict)
    if out is not None:
        out = Path(out)
        io.atomic_write_json(out / "certificate.json", asdict(cert))
        _plot(cert, out / "certificate.png")
    return cert


def _num(v: Any) -> bool:  # noqa: ANN401
    from voxel.untrusted import is_number

    return is_number(v)


def _opt(test: Any) -> Any:  # noqa: ANN401
    return lambda v: v is None or test(v)


def _curve(v: Any) -> bool:  # noqa: ANN401
    return isinstance(v, list) and all(isinstance(p, list) and all(_num(x) for x in p) for p in v)


#: The type test of each :class:`Certificate` field as ``certificate.json`` holds it (strict JSON).
_FIELD_TYPES: dict[str, Any] = {
    "design": lambda v: isinstance(v, str),
    "load_factor": _num,
    "max_ratio": _num,
    "hmps_judgement": lambda v: isinstance(v, str),
    "hmps_stable": lambda v: isinstance(v, bool),
    "hmps_failure_factor": _opt(_num),
    "hmps_snap_factor": _opt(_num),
    "hmps_snap_bracket": _opt(lambda v: isinstance(v, list) and all(_num(x) for x in v)),
    "imperfection": _num,
    "fem_bifurcation_factor": _opt(_num),
    "fem_limit_factor": _opt(_num),
    "fem_linear_compliance_J": _num,
    "hmps_compliance_J": _opt(_num),
    "margin_hmps": _num,
    "margin_fem": _num,
    "margin": _num,
    "carries": lambda v: isinstance(v, bool),
    "verdict": lambda v: isinstance(v, str),
    "seconds": lambda v: (
        isinstance(v, dict) and all(isinstance(k, str) and _num(x) for k, x in v.items())
    ),
    "curves": lambda v: (
        isinstance(v, dict) and all(isinstance(k, str) and _curve(x) for k, x in v.items())
    ),
    "hmps_arc_length": _opt(lambda v: isinstance(v, str)),
    "hmps_arc_length_factor": _opt(_num),
}


def _plot(cert: Certificate, path: Path) -> Path:
    from .pictures import plt, save_png

    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    fem = np.array(cert.curves["fem"]) if cert.curves["fem"] else np.zeros((0, 2))
    hm = np.array(cert.curves["hmps"]) if cert.curves["hmps"] else np.zeros((0, 2))
    if len(fem):
        ax.plot(1e3 * fem[:, 1], fem[:, 0], "-", label="FEM-TL, arc-length (branch taken)")
    if len(hm):
        ax.plot(1e3 * hm[:, 1], hm[:, 0], "o", ms=4, label="HMPS, load ramp (imperfect model)")
    ax.axhline(cert.load_factor, color="k", lw=1, label=f"design load {cert.load_factor:.4g}")
    for val, style, what in (
        (cert.hmps_snap_factor, "--", "HMPS snap"),
        (cert.fem_bifurcation_factor, ":", "FEM bifurcation"),
        (cert.fem_limit_factor, "-.", "FEM limit"),
    ):
        if val is not None:
            ax.axhline(val, ls=style, lw=1, color="tab:red", label=f"{what} {val:.4g}")
    ax.set_xlabel("load-point displacement [mm]")
    ax.set_ylabel("load factor")
    ax.set_title(f"{cert.design}: margin {cert.margin:.3f}", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return save_png(fig, path)
