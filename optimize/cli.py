"""``hmps-topopt``: the command line.

Subcommands:

* ``run [CONFIG] [-o DIR] [--backend NAME] [--load-factor A] [--steps N] [--from START] [--force]``:
  a CA-IESO run into a run folder, one line per step and a progress bar;
* ``resume DIR``: continue a run from its checkpoint;
* ``certify RUN_DIR|DESIGN.npz [CONFIG] [--load-factor A] [-o DIR] [--arc-length]``: the certificate
of a
  design (:mod:`optimize.certify`);
* ``show [CONFIG] [--design D.npz]``: the model summary;
* ``export [CONFIG] -o FILE.vtu|FILE.stl [--design D.npz] [--solid-only] [--stl-unit m|mm]``;
* ``analyze [CONFIG] [--load-factor A] [--backend NAME] [--design D.npz] [-o OUT.vtu]``: one
  static solve; prints C, U, the largest displacement, steps, convergence and seconds.

Without CONFIG the built-in demo is used.  A user mistake (missing file, bad config, bad
design file) prints one line ``error: ...`` on stderr and exits 2; ``--traceback`` shows
the full trace instead.  Every file is read through :mod:`voxel.untrusted` (docs/files.md,
"Files from strangers"); ``--force`` empties only a run or sweep folder that holds nothing else.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import logging
import math
import signal
import sys
from collections.abc import Iterator
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from voxel import io
from voxel.config import Config, ConfigError, load, load_demo, optimizer_preset
from voxel.inp import STEPS, write_inp
from voxel.model import KIND_NAMES, VoxelModel

from . import runfolder
from .faults import (  # noqa: F401  (the exit
    EXIT_IO_ERROR,
    EXIT_NO_STABLE_DESIGN,
    EXIT_NOT_CERTIFIED,
    EXIT_SOLVER_FAILURE,
    EXIT_USER_ERROR,  # statuses, re-exported)
    RunFailure,
    RunIOError,
    StopOnSignal,
    exit_status,
    remedy,
    solver_failure_types,
)
from .registry import BACKENDS, backend_from_config
from .runfolder import RunFolderError

log = logging.getLogger(__name__)


def _n(k: int) -> str:
    """Integer with a space as the thousands separator: 22 080."""
    return f"{k:,}".replace(",", " ")


def _g(x: float) -> str:
    return f"{x + 0.0:.6g}"


def _load_config(path: str | None) -> Config:
    return load_demo() if path is None else load(path)


def _size(cfg: Config, backend: str, kind: str = "analysis"):  # noqa: ANN202
    """The memory and time estimate of ``cfg``'s model for ``kind`` (``numerics.sizing.KINDS``),
    before building it; None for a backend without one (a registered third-party backend)."""
    from numerics.sizing import BACKENDS, estimate

    return estimate(cfg.model_shape(), backend, kind=kind) if backend in BACKENDS else None


def _run_kind(cfg: Config) -> str:
    """The size estimate's kind of a CA-IESO run of ``cfg``: ``"judged"`` or ``"run"``."""
    from .driver import judged_run

    return "judged" if judged_run(cfg) else "run"


def _guard(cfg: Config, backend: str, ignore: bool, kind: str = "analysis") -> None:
    """Refuse a model that will not fit in the available memory (unless ``ignore``)."""
    est = _size(cfg, backend, kind)
    if est is not None and not est.fits:
        if ignore:
            log.warning("the model may not fit: %s (--ignore-size)", est.line())
            return
        raise ConfigError(
            f"{cfg.source}: the model is too large for this machine: {est.line()}; lower [model] "
            "scale, or pass --ignore-size to try anyway"
        )


def _with_design(model: VoxelModel, solid, design) -> VoxelModel:  # noqa: ANN001
    """``model`` with a design file's solid; a solid the model refuses is an error naming the
    file."""
    try:
        return model.with_solid(solid)
    except ValueError as exc:
        raise ConfigError(f"{design}: not a design of this model: {exc}") from None


def _model(cfg: Config, design: str | None) -> VoxelModel:
    model = cfg.build_model()
    if design is not None:
        d = io.load_design(design, model)
        model = _with_design(model, d.solid, design)
    return model


def _start_model(cfg: Config, design: str | None):  # noqa: ANN202
    """``show``'s and ``export``'s model: ``--design`` applied, else the run's start
    (``[optimizer] initial``, read and checked as a run reads it); and that start (None)."""
    model = _model(cfg, design)
    start = cfg.read_start(model) if design is None else None
    return (model if start is None else model.with_solid(start.solid)), start


def format_summary(model: VoxelModel, cfg: Config | None = None) -> str:
    """The text that ``hmps-topopt show`` prints."""
    s = model.summary()
    nx, ny, nz = s["shape"]
    cx, cy, cz = s["clamped_components"]
    rx, ry, rz = s["load_resultant"]
    m = s["material"]
    rows = [
        ("model", s["name"] + (f"   ({cfg.source})" if cfg is not None else "")),
        ("voxels", f"{nx} x {ny} x {nz} = {_n(s['voxels'])}, l0 = {_g(model.l0 * 1e3)} mm"),
        ("solid", f"{_n(s['solid'])} ({100.0 * s['solid'] / s['voxels']:.1f} %)"),
        ("design", f"{_n(s['design'])} voxels, {_n(s['design_solid'])} solid"),
    ]
    rows += [(name, _n(s["kinds"][name])) for name in (KIND_NAMES[1], KIND_NAMES[2])]
    rows += [
        ("active nodes", _n(s["active_nodes"])),
        ("clamped components", f"x {_n(cx)}, y {_n(cy)}, z {_n(cz)} ({_n(cx + cy + cz)} in all)"),
        ("loaded nodes", _n(s["loaded_nodes"])),
        ("load resultant", f"({_g(rx)}, {_g(ry)}, {_g(rz)}) N"),
        ("symmetry", ", ".join(s["symmetry"]) or "none"),
        (
            "material",
            f"E = {_g(m['E'] / 1e9)} GPa, nu = {_g(m['nu'])}, rho = {_g(m['rho'])} kg/m^3",
        ),
    ]
    if cfg is not None:
        rows.append(("solver", f"{cfg.solver.backend} at load factor {_g(cfg.solver.load_factor)}"))
        o = cfg.optimizer
        preset = optimizer_preset(o.preset, model.shape)
        rows.append(
            (
                "optimizer",
                f"V_r = {_g(o.volume_ratio)}, lambda = {_g(o.removal_rate)}, lambda_CA = "
                f"{_g(o.ca_rate)}, r_b = {_g(o.filter_radius)}, "
                f"history average {'on' if o.history_average else 'off'} (preset {o.preset!r}"
                + (
                    f": {preset!r} for a {'3D' if preset == '3d' else 'plane'} model)"
                    if o.preset == "auto"
                    else ")"
                ),
            )
        )
        if cfg.problem.describer is not None:
            rows += cfg.problem.describer(cfg.model.params, model)
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


def cmd_show(args: argparse.Namespace) -> int:
    from .driver import judged_run

    if args.config is not None and _is_sweep_file(args.config):
        return _show_sweep(args)
    cfg = _load_config(args.config)
    judged = judged_run(cfg)
    est = _size(cfg, cfg.solver.backend, "judged" if judged else "run")
    if est is not None and not est.fits and not args.ignore_size:
        print(
            f"size: {est.line()}: too large for this machine, so the model is not built "
            "(--ignore-size builds it)"
        )
        return 0
    model, start = _start_model(cfg, args.design)
    print(format_summary(model, cfg))
    if start is not None:
        print(f"start: {start.line(model)}")
        n_target = math.ceil(cfg.optimizer.volume_ratio * model.design_count - 1e-9)
        if model.design_solid_count <= n_target:
            print(
                f"start: no more design voxels than the target ({model.design_solid_count} <= "
                f"{n_target}): IESO removes nothing, only the CA steps change it"
            )
    if est is not None:
        print(f"size: {est.line()}" + (" (a judged run)" if judged else ""))
        from numerics.sizing import FAILING_STEP_FACTOR, RUN_STEP_FRACTION, duration_text

        steps = _estimate_steps(cfg)
        print(
            f"run: about {steps} steps (IESO to the target, then {cfg.optimizer.steps} CA-IESO "
            f"steps), roughly {duration_text(steps * RUN_STEP_FRACTION * est.seconds)}"
            + (
                f"; a design that fails near the load costs up to {FAILING_STEP_FACTOR:g}x a step "
                "to judge"
                if judged
                else ""
            )
        )
    return 0


def _is_sweep_file(path: str) -> bool:
    from voxel.config import MAX_CONFIG_BYTES
    from voxel.untrusted import FileRefused, read_toml

    from .sweep import is_sweep

    try:
        return is_sweep(read_toml(path, "configuration file", MAX_CONFIG_BYTES))
    except FileRefused:
        return False  # load() says what is wrong with it


def _show_sweep(args: argparse.Namespace) -> int:
    from .sweep import load_sweep

    sw = load_sweep(args.config)
    print(f"sweep {sw.source}: {len(sw.points)} points over {', '.join(sw.axes)}")
    for p in sw.points:
        print(f"  {p.name}: " + ", ".join(f"{k} = {v!r}" for k, v in p.values.items()))
    biggest = max(sw.points, key=lambda p: math.prod(p.config.model_shape()))
    kind = _run_kind(biggest.config)
    est = _size(biggest.config, biggest.config.solver.backend, kind)
    if est is not None:
        print(
            f"largest point {biggest.name}: {est.line()}"
            + (" (a judged run)" if kind == "judged" else "")
            + (
                ""
                if est.fits
                else (
                    ": too large for this machine (hmps-topopt sweep refuses it; --ignore-size "
                    "runs it anyway)"
                )
            )
        )
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    from .faults import Interrupted, RaiseOnSignal
    from .sweep import check_shared_folder, connect, disconnect, load_sweep, run_sweep

    sw = load_sweep(args.sweep)  # every point validated before anything runs
    if not args.ignore_size:
        _guard_points(sw)
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    again = (
        " ".join(["hmps-topopt", "sweep", *sys.argv[2:]])
        if sys.argv[1:2] == ["sweep"]
        else f"hmps-topopt sweep {args.sweep} -o {out}"
    )
    client = None
    with RaiseOnSignal():
        try:
            if args.workers is not None or args.scheduler is not None:
                client = connect(args.workers, args.threads, args.scheduler, quiet=args.verbose < 1)
                check_shared_folder(client, out)
            rows = run_sweep(sw, out, client, progress=lambda s: print(s, flush=True))
        except Interrupted as exc:
            print(
                f"stopped by {exc}; every point's folder holds its last checkpoint; continue "
                f"with: {again}",
                file=sys.stderr,
            )
            return 128 + exc.signum
        finally:
            if client is not None:
                disconnect(client)
    failed = [r for r in rows if r["status"] == "failed"]
    print(
        f"wrote {out / 'summary.csv'} and {out / 'summary.md'}: {len(rows) - len(failed)} done, "
        f"{len(failed)} failed"
    )
    return 0 if not failed else 1


def _guard_points(sw) -> None:  # noqa: ANN001
    """Refuse a sweep any of whose points will not fit in this machine's memory (every point's
    estimate, before the first runs), naming them."""
    big = [
        (p, e)
        for p in sw.points
        if (e := _size(p.config, p.config.solver.backend, _run_kind(p.config))) is not None
        and not e.fits
    ]
    if big:
        p, e = max(big, key=lambda pe: pe[1].memory)
        raise ConfigError(
            f"{sw.source}: {len(big)} of its {len(sw.points)} points will not fit in this "
            f"machine's memory, the largest {p.name}: {e.line()}; "
            "lower their [model] scale, or pass --ignore-size (workers with more memory elsewhere)"
        )


def cmd_export(args: argparse.Namespace) -> int:
    out = Path(args.output)
    suffix = out.suffix.lower()
    if suffix not in (".vtu", ".stl", ".inp"):
        raise ConfigError(f"{out}: the output must end in .vtu, .stl or .inp")
    cfg = _load_config(args.config)
    # building the model and its mesh holds a few node and voxel arrays: the lightest analysis's
    # estimate (HMPS) bounds it, so a model no command could analyse is not built to be written
    _guard(cfg, "hmps", args.ignore_size)
    model, _ = _start_model(cfg, args.design)
    if suffix == ".inp":
        alpha = args.load_factor if args.load_factor is not None else cfg.solver.load_factor
        # a bad load factor: InpError, one error line
        write_inp(out, model, alpha, args.step, args.config or "the built-in demo")
        print(
            f"wrote {out}: {model.n_active_nodes} nodes, {model.solid_count} C3D8, {args.step} "
            f"step at load factor {_g(alpha)} (units m, N, Pa)"
        )
        return 0
    if suffix == ".vtu":
        io.write_vtu(out, model, solid_only=args.solid_only)
    else:
        io.write_stl(out, model, unit=1e-3 if args.stl_unit == "mm" else 1.0)
    print(f"wrote {out}")
    return 0


def cmd_analyze(args: argparse.Namespace) -> int:
    if args.output is not None and Path(args.output).suffix.lower() != ".vtu":
        raise ConfigError(f"{args.output}: the output must end in .vtu")
    cfg = _load_config(args.config)
    name = args.backend or cfg.solver.backend
    _guard(cfg, name, args.ignore_size)
    model = _model(cfg, args.design)
    overrides = {"progress": True} if name == "hmps" else {}
    backend = backend_from_config(cfg, name, **overrides)
    alpha = args.load_factor if args.load_factor is not None else cfg.solver.load_factor
    if not alpha > 0:
        raise ConfigError(f"--load-factor must be > 0, got {alpha:g}")
    print(f"analysing {model.name} with {name} at load factor {_g(alpha)} ...", flush=True)
    r = backend.solve(model, load_factor=alpha)
    info = r.info
    if "krylov_iterations" in info:  # hmps, Newton-Krylov
        work = (
            f"{info['newton_iterations']} Newton iterations, {info['krylov_iterations']} CG, "
            f"{info['force_evaluations']} force passes"
            " (a force pass: one sweep over the particles, a force evaluation or a Hessian product)"
            + (" (then FIRE)" if info.get("fallback") else "")
        )
        how = _criterion(info) + (", UNSTABLE equilibrium" if info.get("unstable") else "")
    elif "steps" in info:  # hmps
        work = f"{info['steps']} steps ({info.get('resets', 0)} resets)"
        how = _criterion(info)
    elif "newton_iterations" in info:  # fem-tl
        work = f"{info['newton_iterations']} Newton iterations in {info['increments']} increment(s)"
        how = f"residual {info.get('residual', float('nan')):.2e}"
        if not r.converged and "reached_load_factor" in info:
            how += (
                f"; equilibrium only up to load factor {_g(info['reached_load_factor'])}: "
                f"{info.get('reason', '')}"
            )
    else:  # fem-linear
        work = f"{info.get('solver', '-')} solve of {info.get('dofs', '-')} DOFs" + (
            f", {info['cg_iterations']} CG iterations" if "cg_iterations" in info else ""
        )
        how = info.get("solver", "-")
    rows = [
        ("compliance C", f"{r.compliance:.6e} J"),
        (
            "strain energy U",
            f"{r.strain_energy:.6e} J"
            + (" (elastic; without HMPS's artificial energy U_art)" if "U_art" in info else ""),
        ),
        *(
            [
                (
                    "HMPS U_art",
                    f"{info['U_art']:.6e} J (the artificial energy; in the linear range C = 2 (U "
                    "+ U_art))",
                )
            ]
            if "U_art" in info
            else []
        ),
        ("max displacement", f"{r.max_displacement * 1e3:.6g} mm"),
        ("steps", work),
        ("converged", f"{r.converged} ({how})"),
        ("seconds", f"{info.get('wall_s', float('nan')):.2f}"),
    ]
    width = max(len(k) for k, _ in rows)
    print("\n".join(f"{k:<{width}}  {v}" for k, v in rows))
    if args.output is not None:
        io.write_vtu(args.output, model, r)
        print(f"wrote {args.output}")
    if not r.converged:
        print(
            f"error: {name} did not converge ({how}); {_unconverged_hint(name, info)}",
            file=sys.stderr,
        )
    return 0 if r.converged else 1


def _criterion(info: dict) -> str:
    """HMPS's stopping criterion and residual, once each ("residual 6.43e-05", "max_steps, residual
    ...")."""
    crit, res = info.get("criterion"), f"residual {info.get('residual', float('nan')):.2e}"
    return res if crit == "residual" else f"{crit}, {res}"


def _unconverged_hint(name: str, info: dict) -> str:
    """The remedy for an analysis that returned unconverged."""
    if name == "hmps":
        if info.get("criterion") in ("max_steps", "max_iterations"):
            return "raise [solver.hmps] max_steps, or loosen tol"
        return (
            "the state may be unstable at this load (try a smaller --load-factor, or certify the "
            "design)"
        )
    if name == "fem-tl":
        if "invert" in info.get("reason", ""):
            return (
                "the load crushes the voxels under it: spread it over a larger pad ([model] "
                "load_width) or lower --load-factor"
            )
        return (
            "raise [solver.fem] increments or max_cuts, or lower --load-factor (past a limit "
            "point load control has no equilibrium)"
        )
    return 'loosen [solver.fem] cg_rtol, or use linear_solver = "direct"'


def _step_line(rec) -> str:  # noqa: ANN001
    state = "ok" if rec.converged else "NOT CONVERGED"
    return (
        f"step {rec.step:4d}  {rec.phase:<7}  vol {100 * rec.volume_ratio:5.1f} %  C "
        f"{rec.compliance:.5e} J  {state:<13} "
        f"{rec.solver_work:>12}  {rec.analysis_s:6.1f} s  {rec.note}"
    )


def _run(opt, estimate: int) -> int:  # noqa: ANN001
    """Step ``opt`` to its end under the signal handlers; the exit status."""
    from tqdm import tqdm

    resume = f"hmps-topopt resume {opt.run}"
    with StopOnSignal(opt) as sig:
        try:
            with tqdm(
                total=estimate,
                initial=opt.step,
                unit="step",
                desc="CA-IESO",
                leave=False,
                disable=not sys.stderr.isatty(),
            ) as bar:
                opt.on_step = lambda rec: (tqdm.write(_step_line(rec)), bar.update(1))
                opt.run_to_end()
        except KeyboardInterrupt:
            # a second signal (or Ctrl-C without handlers): every file is written atomically, so
            # the folder holds the last finished step's checkpoint
            name = signal.Signals(sig.signum).name if sig.signum else "SIGINT"
            print(
                f"stopped at once by {name} during step {opt.step}; the checkpoint of the steps "
                f"before it is intact; continue with: {resume}",
                file=sys.stderr,
            )
            return 128 + (sig.signum or signal.SIGINT)
        except OSError as exc:
            what = exc.filename or "a file"
            raise RunIOError(
                f"{opt.run}: step {opt.step}: could not write {what}: {exc.strerror or exc}; the "
                "files of the steps before are intact; "
                f"free the space (or fix the permission) and continue with: {resume}"
            ) from exc
    if opt.stop_requested and not opt.finished:
        print(
            f"stopped by {opt.stop_requested} after step {opt.step - 1}; the run folder holds its "
            f"checkpoint; continue with: {resume}",
            file=sys.stderr,
        )
        return 128 + int(getattr(signal, opt.stop_requested))
    return _outcome(opt)


def _outcome(opt) -> int:  # noqa: ANN001
    """The closing lines of a run and its exit status."""
    if opt.best is None:
        if opt.judging and opt.targets:
            print(
                f"stopped: {opt.stop_reason}; NO design at the target carries the design load "
                f"{opt.load_factor:g}x "
                f"({len(opt.targets)} judged, all fail before it); see {opt.run / 'report.md'}"
            )
            return EXIT_NO_STABLE_DESIGN
        print(f"no converged design reached the target; see {opt.run / 'report.md'}")
        return 1
    print(
        f"stopped: {opt.stop_reason}; best design: step {opt.best['step']}, C = "
        f"{opt.best['compliance']:.6e} J"
    )
    cert = opt.certificate
    if cert is not None:
        print(f"certificate: {cert.verdict}")
    print(
        f"run folder: {opt.run}  (report.md, best.npz, best.stl, fields/series.pvd"
        + (", certificate.json)" if cert is not None else ")")
    )
    return 0 if cert is None or cert.carries else EXIT_NOT_CERTIFIED


def _estimate_steps(cfg: Config) -> int:
    o = cfg.optimizer
    ieso = (
        math.ceil(math.log(o.volume_ratio) / math.log(1.0 - o.removal_rate))
        if o.volume_ratio < 1
        else 0
    )
    return ieso + o.steps + 1


def _initial_value(value: str, problem: str) -> str:
    """``--from``'s value as an ``[optimizer] initial`` (a file relative to the working folder)."""
    from voxel.initial import StartError, parse_value

    try:
        return parse_value(value, problem, Path.cwd())
    except StartError as exc:
        raise ConfigError(f"--from: {str(exc).removeprefix('initial: ')}") from None


def cmd_run(args: argparse.Namespace) -> int:
    from .driver import CAIESO, start_solid

    cfg = _load_config(args.config)
    solver = cfg.solver
    if args.backend is not None:
        solver = dataclasses.replace(solver, backend=args.backend)
    if args.load_factor is not None:
        if not args.load_factor > 0:
            raise ConfigError(f"--load-factor must be > 0, got {args.load_factor:g}")
        solver = dataclasses.replace(solver, load_factor=args.load_factor)
    optimizer = (
        cfg.optimizer
        if args.steps is None
        else dataclasses.replace(cfg.optimizer, steps=args.steps)
    )
    if args.steps is not None and args.steps < 0:
        raise ConfigError(f"--steps must be >= 0, got {args.steps}")
    # --from overrides [optimizer] initial (a path relative to the working folder)
    if args.from_design is not None:
        optimizer = dataclasses.replace(
            optimizer, initial=_initial_value(args.from_design, cfg.model.problem)
        )
    cfg = dataclasses.replace(cfg, solver=solver, optimizer=optimizer)
    _guard(cfg, cfg.solver.backend, args.ignore_size, _run_kind(cfg))
    model = cfg.build_model()
    # read and checked before any analysis
    initial, line = start_solid(
        cfg, model, f"--from {args.from_design}" if args.from_design else ""
    )
    backend = backend_from_config(cfg)
    out = (
        Path(args.output)
        if args.output
        else Path("runs") / (Path(args.config).stem if args.config else "demo")
    )
    # before the lock file: a folder that is refused is left exactly as it was
    runfolder.check_output(out, args.force)
    with runfolder.locked(out):
        runfolder.prepare(out, args.force)
        opt = CAIESO(cfg, backend, out, initial_solid=initial, start_line=line)
        opt.start(sys.argv)
        if line:
            print(f"start: {line}", flush=True)
        print(
            f"CA-IESO on {model.name} with {backend.name} at load factor "
            f"{_g(cfg.solver.load_factor)}: "
            f"target {opt.n_target} of {opt.n_design} design voxels; run folder {out}",
            flush=True,
        )
        return _run(opt, _estimate_steps(cfg))


def cmd_resume(args: argparse.Namespace) -> int:
    from .driver import CAIESO

    run = Path(args.run_dir)
    if not (run / "config.resolved.toml").exists():
        raise RunFolderError(f"{run}: not a run folder (no config.resolved.toml)")
    cfg = load(run / "config.resolved.toml")
    _guard(cfg, cfg.solver.backend, args.ignore_size, _run_kind(cfg))
    with runfolder.locked(run):
        opt = CAIESO(cfg, backend_from_config(cfg), run)
        opt.restore()
        if opt.restored_from != runfolder.CHECKPOINT:
            print(
                f"{run}: {runfolder.CHECKPOINT} is damaged or missing; resuming from "
                f"{opt.restored_from} (step {opt.step})",
                file=sys.stderr,
            )
        if opt.finished:
            print(f"{run}: the run had finished ({opt.stop_reason}); writing its report again")
            opt.finish()
            return _outcome(opt)
        print(f"resuming {run} at step {opt.step}", flush=True)
        return _run(opt, _estimate_steps(cfg))


def cmd_certify(args: argparse.Namespace) -> int:
    from .certify import certify

    target = Path(args.target)
    if target.is_dir():
        cfg_path = Path(args.config) if args.config else target / "config.resolved.toml"
        design_path = target / "best.npz"
        if not design_path.exists():
            raise ConfigError(
                f"{target}: no best.npz (the run found no design to certify; see its report.md)"
            )
        out = Path(args.output) if args.output else target
    else:
        if target.suffix.lower() != ".npz":
            raise ConfigError(f"{target}: give a run folder or a design .npz")
        cfg_path = Path(args.config) if args.config else None
        design_path = target
        out = Path(args.output) if args.output else target.with_suffix("")
        if out == target.with_suffix("") and out.exists() and not out.is_dir():
            raise ConfigError(f"{out} exists and is not a folder; use -o")
    cfg = _load_config(str(cfg_path) if cfg_path is not None else None)
    # the certificate's largest piece: the FEM path on the design's box
    _guard(cfg, "fem-tl", args.ignore_size)
    model = cfg.build_model()
    d = io.load_design(design_path, model)
    model = _with_design(model, d.solid, design_path)
    saved = d.meta.get("load_factor")
    if args.load_factor is None and saved is not None:
        from voxel.spec import MAX_MAGNITUDE
        from voxel.untrusted import is_number

        # the load factors the tool meets are 1 to 3e4; below 1e-30 or beyond a configuration's
        # bound a saved value is damage (1e-300 divided by zero in the certificate's first step)
        if not (is_number(saved) and 1e-30 <= saved <= MAX_MAGNITUDE):
            raise ConfigError(
                f"{design_path}: its load_factor {saved!r:.40} is not a load factor (a number "
                f"between 1e-30 and {MAX_MAGNITUDE:g}); "
                "give one with --load-factor"
            )
    alpha = (
        args.load_factor
        if args.load_factor is not None
        else float(saved if isinstance(saved, (int, float)) else cfg.solver.load_factor)
    )
    if not alpha > 0:
        raise ConfigError(f"--load-factor must be > 0, got {alpha:g}")
    print(
        f"certifying {design_path} ({model.name}, {model.design_solid_count} design voxels) at "
        f"load factor {_g(alpha)} ...",
        flush=True,
    )
    hb = backend_from_config(cfg, "hmps")  # the configuration's HMPS settings (a run's own)
    name = (
        f"best design (step {d.meta['step']})"
        if target.is_dir() and "step" in d.meta
        else design_path.name
    )
    cert = certify(model, alpha, name=name, out=out, hmps=hb, arc_length=args.arc_length)
    print("\n".join(line for line in cert.lines() if not line.startswith("!")))
    print(f"wrote {out / 'certificate.json'} and {out / 'certificate.png'}")
    return 0 if cert.carries else EXIT_NOT_CERTIFIED


def _add_run_parser(sub: argparse._SubParsersAction) -> None:
    """Add the ``run`` sub-command: CA-IESO topology optimisation into a run folder.

    Parameters
    ----------
    sub
        The sub-command parsers of ``hmps-topopt`` (from ``add_subparsers``).
    """
    run = sub.add_parser(
        "run",
        help="run CA-IESO topology optimisation into a run folder",
        epilog="Each step prints one line: the step, its phase (ieso, target, ca-ieso), the design "
        "volume, the compliance C, "
        "whether the analysis converged, the solver's work (HMPS: force passes, each one sweep "
        "over the particles, "
        "a force evaluation or a Hessian product; FEM-TL: Newton iterations; a judged run: its "
        "static solves) "
        "and the seconds.",
    )
    run.add_argument("config", nargs="?", help="TOML configuration (default: the built-in demo)")
    run.add_argument("-o", "--output", help="run folder (default: runs/<config name>)")
    run.add_argument(
        "--backend",
        metavar="NAME",
        help=f"the backend: {', '.join(BACKENDS)} (default: [solver] backend)",
    )
    run.add_argument(
        "--load-factor", type=float, help="multiplier of the loads (default: [solver] load_factor)"
    )
    run.add_argument(
        "--steps", type=int, help="CA-IESO steps after the target (default: [optimizer] steps)"
    )
    run.add_argument(
        "--from",
        dest="from_design",
        metavar="START",
        help=(
            "start from a design file (.npz, .vtu), an .stl solid or a named shape (overrides "
            "[optimizer] initial), e.g. a small-deformation best.npz"
        ),
    )
    run.add_argument(
        "--force",
        action="store_true",
        help="empty a run folder (or sweep folder) first; any other folder is refused",
    )
    run.add_argument(
        "--ignore-size",
        action="store_true",
        help="run even if the memory estimate exceeds what is available",
    )
    run.set_defaults(func=cmd_run)


def _add_resume_parser(sub: argparse._SubParsersAction) -> None:
    """Add the ``resume`` sub-command: continue a run from its checkpoint.

    Parameters
    ----------
    sub
        The sub-command parsers of ``hmps-topopt`` (from ``add_subparsers``).
    """
    res = sub.add_parser("resume", help="continue a run from its checkpoint")
    res.add_argument("run_dir", help="the run folder")
    res.add_argument(
        "--ignore-size",
        action="store_true",
        help="resume even if the memory estimate exceeds what is available",
    )
    res.set_defaults(func=cmd_resume)


def _add_certify_parser(sub: argparse._SubParsersAction) -> None:
    """Add the ``certify`` sub-command: the certificate of a design at its design load.

    Parameters
    ----------
    sub
        The sub-command parsers of ``hmps-topopt`` (from ``add_subparsers``).
    """
    cer = sub.add_parser(
        "certify",
        help=(
            "certify a design at its design load: HMPS snap, FEM bifurcation and limit, margin "
            "(exit 4 if it fails)"
        ),
    )
    cer.add_argument("target", help="a run folder (its best.npz and config) or a design .npz")
    cer.add_argument(
        "config",
        nargs="?",
        help="TOML configuration of the design's model (default: the run's, or the built-in demo)",
    )
    cer.add_argument(
        "--load-factor",
        type=float,
        help="design load factor (default: the design's, else [solver] load_factor)",
    )
    cer.add_argument(
        "-o",
        "--output",
        help=(
            "folder for certificate.json and certificate.png (default: the run folder, or next to "
            "the design)"
        ),
    )
    cer.add_argument(
        "--arc-length",
        action="store_true",
        help=(
            "also follow the HMPS perfect path by arc length to its first limit point or "
            "bifurcation"
        ),
    )
    cer.add_argument(
        "--ignore-size",
        action="store_true",
        help="certify even if the memory estimate exceeds what is available",
    )
    cer.set_defaults(func=cmd_certify)


def _add_sweep_parser(sub: argparse._SubParsersAction) -> None:
    """Add the ``sweep`` sub-command: a grid of configurations, one run folder per point.

    Parameters
    ----------
    sub
        The sub-command parsers of ``hmps-topopt`` (from ``add_subparsers``).
    """
    swp = sub.add_parser(
        "sweep",
        help=(
            "run a grid of configurations, one run folder per point (serially, or on Dask workers)"
        ),
    )
    swp.add_argument(
        "sweep", help="the sweep file (TOML: base, [grid] or [[point]]; docs/sweeps.md)"
    )
    swp.add_argument(
        "-o",
        "--output",
        required=True,
        help="the sweep folder (points/NAME run folders, summary.csv, summary.md)",
    )
    swp.add_argument(
        "--workers", type=int, help="run the points on a local Dask cluster of N worker processes"
    )
    swp.add_argument(
        "--threads", type=int, help="numba threads per worker (default: cores / workers)"
    )
    swp.add_argument(
        "--scheduler", help="run the points on an existing Dask cluster (its scheduler's address)"
    )
    swp.add_argument(
        "--ignore-size",
        action="store_true",
        help="run points whose memory estimate exceeds what this machine has (workers elsewhere)",
    )
    swp.set_defaults(func=cmd_sweep)


def _add_show_parser(sub: argparse._SubParsersAction) -> None:
    """Add the ``show`` sub-command: the model summary of a configuration or a sweep file.

    Parameters
    ----------
    sub
        The sub-command parsers of ``hmps-topopt`` (from ``add_subparsers``).
    """
    show = sub.add_parser(
        "show", help="print the model summary of a configuration (or the points of a sweep file)"
    )
    show.add_argument(
        "config", nargs="?", help="TOML configuration or sweep file (default: the built-in demo)"
    )
    show.add_argument("--design", help="a saved design (.npz) to apply to the model")
    show.add_argument(
        "--ignore-size",
        action="store_true",
        help="build the model even if it will not fit in memory",
    )
    show.set_defaults(func=cmd_show)


def _add_export_parser(sub: argparse._SubParsersAction) -> None:
    """Add the ``export`` sub-command: the model as VTU, STL or an input deck.

    Parameters
    ----------
    sub
        The sub-command parsers of ``hmps-topopt`` (from ``add_subparsers``).
    """
    exp = sub.add_parser(
        "export",
        help=(
            "write the model as VTU (ParaView), its solid surface as STL, or a CalculiX / Abaqus "
            "input deck (.inp)"
        ),
    )
    exp.add_argument("config", nargs="?", help="TOML configuration (default: the built-in demo)")
    exp.add_argument(
        "-o",
        "--output",
        required=True,
        help="output file: .vtu, .stl or .inp (the format by the suffix)",
    )
    exp.add_argument(
        "--step",
        choices=STEPS,
        default="linear",
        help=(
            ".inp: the analysis step, linear (*STATIC), nlgeom (finite deformation, St "
            "Venant-Kirchhoff) or buckle (*BUCKLE); default linear"
        ),
    )
    exp.add_argument(
        "--load-factor",
        type=float,
        help=".inp: multiplier of the loads (default: [solver] load_factor)",
    )
    exp.add_argument("--design", help="a saved design (.npz) to apply to the model")
    exp.add_argument("--solid-only", action="store_true", help="VTU: write only the solid voxels")
    exp.add_argument(
        "--stl-unit", choices=("m", "mm"), default="m", help="STL length unit (default m)"
    )
    exp.add_argument(
        "--ignore-size",
        action="store_true",
        help="build the model even if the memory estimate exceeds what is available",
    )
    exp.set_defaults(func=cmd_export)


def _add_analyze_parser(sub: argparse._SubParsersAction) -> None:
    """Add the ``analyze`` sub-command: one solve of the model and its results.

    Parameters
    ----------
    sub
        The sub-command parsers of ``hmps-topopt`` (from ``add_subparsers``).
    """
    ana = sub.add_parser(
        "analyze", help="solve the model once and print compliance, displacement, steps"
    )
    ana.add_argument("config", nargs="?", help="TOML configuration (default: the built-in demo)")
    ana.add_argument(
        "--load-factor", type=float, help="multiplier of the loads (default: [solver] load_factor)"
    )
    ana.add_argument(
        "--backend",
        metavar="NAME",
        help=f"the backend: {', '.join(BACKENDS)} (default: [solver] backend)",
    )
    ana.add_argument("--design", help="a saved design (.npz) to apply to the model")
    ana.add_argument("-o", "--output", help="write the solved fields as VTU")
    ana.add_argument(
        "--ignore-size",
        action="store_true",
        help="analyse even if the memory estimate exceeds what is available",
    )
    ana.set_defaults(func=cmd_analyze)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``hmps-topopt``."""
    try:
        ver = version("hmps-topopt")
    except PackageNotFoundError:  # running from a checkout that is not installed
        ver = "unknown"
    p = argparse.ArgumentParser(
        prog="hmps-topopt",
        description=(
            "Topology optimisation under finite deformation: HMPS particles, CA-IESO, voxel FEM "
            "reference."
        ),
    )
    p.add_argument("--version", action="version", version=f"%(prog)s {ver}")
    p.add_argument(
        "-v", "--verbose", action="count", default=0, help="log more (-v info, -vv debug)"
    )
    p.add_argument("--traceback", action="store_true", help="show the full trace of an error")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_run_parser(sub)
    _add_resume_parser(sub)
    _add_certify_parser(sub)
    _add_sweep_parser(sub)
    _add_show_parser(sub)
    _add_export_parser(sub)
    _add_analyze_parser(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status.

    0 success; 1 a solve that did not converge (``analyze``) or a run with no converged design
    at the target; 2 a usage or input error; 3 a judged run none of whose designs at the target
    carries the design load; 4 a certificate that says the design fails before its design
    load; 5 a solver failure (an analysis without a result: a divergence, a singular system);
    6 a file of a run that could not be written (a full disk, a permission); 128 + N a run
    stopped by signal N (130 SIGINT, 143 SIGTERM) or an interrupted command.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    with console():
        try:
            return args.func(args)
        except KeyboardInterrupt:
            print("interrupted", file=sys.stderr)
            return 128 + signal.SIGINT
        except Exception as exc:  # noqa: BLE001  (the user-facing ones get one line; the rest are bugs: a traceback)
            known = exit_status(exc)
            if known is None or args.traceback:
                raise
            print(f"error: {known[1]}", file=sys.stderr)
            return known[0]


@contextlib.contextmanager
def console() -> Iterator[None]:
    """While active, log records reach the console through ``tqdm.write``, so that a warning never
    shares a progress bar's line (bars close, and clear their line, before a command's ``error:``
    line; off a terminal there are no bars at all)."""
    from tqdm.contrib.logging import logging_redirect_tqdm

    with logging_redirect_tqdm():
        yield


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
