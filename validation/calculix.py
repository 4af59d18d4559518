"""The FEM reference against CalculiX, on the decks ``hmps-topopt export`` writes.

Where ``ccx`` (CalculiX, Debian package ``calculix-ccx``) is on the PATH, each case's model is
written as a deck (:mod:`voxel.inp`), run by ``ccx``, and its compliance ``C = f . u`` and
displacement field compared with ``fem-linear`` (the linear step) or ``fem-tl`` (the ``NLGEOM``
step; CalculiX's elastic material under NLGEOM is St Venant-Kirchhoff, as fem-tl's).  Both are
8-node hexahedra with full integration on the same voxels, so they should agree to the digits
CalculiX prints.  Where ``ccx`` is absent the study says so in one information row and checks
nothing.
"""

from __future__ import annotations

import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from voxel.config import load_text
from voxel.inp import write_inp
from voxel.model import STEEL, VoxelModel
from voxel.registry import build_model

from fem_reference import LinearFEMBackend, TotalLagrangianBackend

from .checks import StudyResult, at_most, info

#: ``.dat`` prints 7 significant digits (``0.1234567E-03``): each displacement is rounded to at
#: most 5e-7 of its magnitude, so C and the field's largest difference (over the largest
#: displacement) carry up to ~5e-7 from the printing alone.  The solvers' own errors are far
#: smaller (the linear pair agrees to 3e-8 in C, fem-tl's Newton residual 1e-8 relative), so the
#: tolerance is twice the printing's bound.
TOL = 1e-6
#: ccx's wall-clock limit per deck [s]: the full block's 10 000x deck takes minutes.
CCX_TIMEOUT_S = 3600.0


def _cantilever_lf(a: float) -> float:
    """Load factor of the 20 x 4 x 4 mm cantilever (1 N tip load) at P L^2 / EI = ``a``."""
    ei = STEEL.E * (4e-3) ** 4 / 12.0  # [N m^2]: E b h^3 / 12, b = h = 4 mm
    return a * ei / 0.02**2  # free length 20 mm


#: The load factor of the finite-deformation case of the beam's small design (a design with holes:
#: HMPS IESO to 20 %, top load, the paper study's), per scale: half its judged failure (quarter
#: 960x, full 4 337x), far enough below the bifurcation that both solvers follow the one branch.
HOLES_LOAD = {"smoke": 480.0, "full": 2170.0}


def cases(scale: str, base: Path) -> list[tuple[str, VoxelModel, float, str]]:
    """The study's cases: (name, model, load factor, step) with step ``linear`` or ``nlgeom``
    (the beam's small design is run, or reused, in ``base / "small"``)."""
    from .cases import small_design

    s = {"smoke": 0.25, "full": 1.0}[scale]
    # the block at half scale in the full study: ccx's SPOOLES factorisation of the full block
    # (835 977 DOFs) had not finished after 17 min and 14.3 GB for the linear step alone
    # (benchmarks/RESULTS.md, "The FEM reference against CalculiX"), and the NLGEOM step needs
    # one a Newton iteration
    b = 0.2 if scale == "smoke" else 0.5
    cant = build_model("cantilever")
    beam = load_text(f'[model]\nproblem = "clamped_beam"\nscale = {s}\n').build_model()
    block = load_text(
        f'[model]\nproblem = "corner_block"\nscale = {b}\nload_width = 4\n'
    ).build_model()
    holes = small_design("clamped_beam", s, 0, base / "small")
    return [
        ("cantilever, linear", cant, 1.0, "linear"),
        ("cantilever at PL^2/EI = 1", cant, _cantilever_lf(1.0), "nlgeom"),
        ("cantilever at PL^2/EI = 4", cant, _cantilever_lf(4.0), "nlgeom"),
        (f"solid clamped beam (scale {s:g}), 1x", beam, 1.0, "linear"),
        (f"solid clamped beam (scale {s:g}), 18 000x", beam, 18000.0, "nlgeom"),
        (f"the beam's small design, top load (scale {s:g}), 1x", holes, 1.0, "linear"),
        (
            f"the beam's small design, top load (scale {s:g}), {HOLES_LOAD[scale]:g}x",
            holes,
            HOLES_LOAD[scale],
            "nlgeom",
        ),
        (f"corner block, 4 x 4 pad (scale {b:g}), 1x", block, 1.0, "linear"),
        (f"corner block, 4 x 4 pad (scale {b:g}), 10 000x", block, 10000.0, "nlgeom"),
    ]


def read_dat_displacements(path: Path, model: VoxelModel) -> np.ndarray:
    """The last displacement block of a ``.dat`` written by a deck of :mod:`voxel.inp`, on the
    model's node grid [m], shape (nx+1, ny+1, nz+1, 3) (inactive nodes 0).

    Raises
    ------
    ValueError
        If the file holds no displacement block.
    """
    lines = Path(path).read_text().splitlines()
    starts = [i for i, ln in enumerate(lines) if ln.strip().startswith("displacements (vx,vy,vz)")]
    if not starts:
        raise ValueError(f"{path}: no displacements in CalculiX's output")
    i, rows = starts[-1] + 2, []
    while i < len(lines) and lines[i].strip():
        rows.append([float(t) for t in lines[i].split()])
        i += 1
    a = np.array(rows)
    active = np.flatnonzero(model.active_nodes.reshape(-1))
    u = np.zeros((model.n_nodes, 3))
    u[active[a[:, 0].astype(np.int64) - 1]] = a[:, 1:]
    return u.reshape(*model.node_shape, 3)


def run_ccx(
    model: VoxelModel, load_factor: float, step: str, folder: Path, name: str = "deck"
) -> tuple[np.ndarray, float]:
    """Write the deck into ``folder``, run ``ccx`` on it; the displacement field [m] (as
    :func:`read_dat_displacements`) and ccx's wall seconds.

    Raises
    ------
    RuntimeError
        ``ccx`` failed or printed no displacements.
    """
    seconds = _ccx(model, load_factor, step, folder, name)
    return read_dat_displacements(folder / f"{name}.dat", model), seconds


def _ccx(model: VoxelModel, load_factor: float, step: str, folder: Path, name: str) -> float:
    """Write ``folder / name.inp`` and run ``ccx`` on it; its wall seconds (RuntimeError if it
    fails)."""
    folder.mkdir(parents=True, exist_ok=True)
    write_inp(folder / f"{name}.inp", model, load_factor, step)
    t = time.perf_counter()
    p = subprocess.run(
        ["ccx", "-i", name], cwd=folder, capture_output=True, text=True, timeout=CCX_TIMEOUT_S
    )
    if p.returncode != 0 or "*ERROR" in p.stdout:
        tail = " ".join((p.stdout + p.stderr).split()[-30:])
        raise RuntimeError(f"ccx failed on {folder / name}.inp (exit {p.returncode}): {tail}")
    return time.perf_counter() - t


def _picture(model: VoxelModel, u_ccx: np.ndarray, u: np.ndarray, path: Path, title: str) -> str:
    """The deformed mid-plane (z = 0 nodes, true scale) coloured by |u|, by ccx and by the FEM."""
    from optimize.pictures import plt, save_png  # matplotlib (Agg) only when a figure is drawn

    x = model.node_coordinates()[:, :, 0]
    act = model.active_nodes[:, :, 0]
    fig, axes = plt.subplots(2, 1, figsize=(8, 5.2), sharex=True)
    for ax, (label, v) in zip(
        axes, (("CalculiX (ccx, C3D8, NLGEOM)", u_ccx), ("hmps-topopt fem-tl", u))
    ):
        w = v[:, :, 0]
        mag = np.linalg.norm(w, axis=-1)
        sc = ax.scatter(
            (x[..., 0] + w[..., 0])[act] * 1e3,
            (x[..., 1] + w[..., 1])[act] * 1e3,
            c=mag[act] * 1e3,
            s=2,
            cmap="viridis",
        )
        ax.set_aspect("equal")
        ax.set_title(label, fontsize=9)
        ax.set_ylabel("y [mm]")
        fig.colorbar(sc, ax=ax, label="|u| [mm]")
    axes[-1].set_xlabel("x [mm]")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return save_png(fig, path).name


def read_buckling_factors(path: Path) -> list[float]:
    """The buckling factors of a ``*BUCKLE`` step's ``.dat``, lowest first.

    Raises
    ------
    ValueError
        If the file holds none.
    """
    lines = Path(path).read_text().splitlines()
    try:
        i = next(k for k, ln in enumerate(lines) if "B U C K L I N G" in ln)
    except StopIteration:
        raise ValueError(f"{path}: no buckling factors in CalculiX's output") from None
    out = []
    for ln in lines[i + 1 :]:
        parts = ln.split()
        if len(parts) == 2 and parts[0].isdigit():
            out.append(float(parts[1]))
        elif out and not ln.strip():
            break
    if not out:
        raise ValueError(f"{path}: no buckling factors in CalculiX's output")
    return out


def _buckle(res: StudyResult, scale: str, base: Path) -> None:
    """Information: ccx's linear buckling factor of the beam's small design (top load, the
    paper study's) against the judgement's first failure on its loading path (HMPS)."""
    from .cases import failure_guess, failure_load, small_design

    s = 0.25 if scale == "smoke" else 1.0
    small = small_design("clamped_beam", s, 0, base / "small")
    folder = base / "buckle"
    _ccx(small, 1.0, "buckle", folder, "buckle")
    factor = read_buckling_factors(folder / "buckle.dat")[0]
    judged = failure_load(small, failure_guess("clamped_beam", s))
    res.data["buckle"] = {
        "ccx_factor": factor,
        "judged_failure": judged.failure_factor,
        "judged_kind": judged.kind,
    }
    res.checks.append(
        info(
            res.name,
            f"clamped beam's small design (scale {s:g}, top load): ccx *BUCKLE's first factor / "
            f"the judged first failure ({judged.kind})",
            factor,
            float(judged.failure_factor),
            "linear buckling is not the loading path: information only",
        )
    )


def calculix_study(scale: str = "smoke", out: Path | None = None) -> StudyResult:
    """Each case by CalculiX and by the project's FEM (module docstring)."""
    t0 = time.perf_counter()
    res = StudyResult("calculix")
    if shutil.which("ccx") is None:
        res.checks.append(
            info(
                res.name,
                "ccx (CalculiX) on the PATH",
                0.0,
                1.0,
                "not installed: nothing compared (Debian: apt install calculix-ccx)",
            )
        )
        res.seconds = time.perf_counter() - t0
        return res
    base = Path(out) / "calculix" if out is not None else Path(tempfile.mkdtemp(prefix="calculix-"))
    backends = {"linear": LinearFEMBackend(), "nlgeom": TotalLagrangianBackend()}
    rows = []
    for k, (name, model, alpha, step) in enumerate(
        cases("full" if scale.startswith("full") else "smoke", base)
    ):
        u_ccx, seconds = run_ccx(model, alpha, step, base, f"case{k}")
        r = backends[step].solve(model, load_factor=alpha)
        f = model.external_force(alpha)
        c_ccx = float((f * u_ccx).sum())
        field = float(np.abs(u_ccx - r.u).max() / np.abs(r.u).max())
        ours = "fem-linear" if step == "linear" else "fem-tl"
        rows.append(
            {
                "case": name,
                "step": step,
                "C_ccx": c_ccx,
                "C": r.compliance,
                "field": field,
                "ccx_s": seconds,
                "converged": r.converged,
            }
        )
        if out is not None and "small design" in name and step == "nlgeom":
            res.figures.append(
                _picture(
                    model,
                    u_ccx,
                    r.u,
                    Path(out) / "calculix_beam_design.png",
                    f"{name}: C {c_ccx:.6g} J by ccx, {r.compliance:.6g} J by {ours}",
                )
            )
        res.checks += [
            at_most(
                res.name,
                f"{name}: |C by ccx / C by {ours} - 1|",
                abs(c_ccx / r.compliance - 1.0),
                TOL,
                "twice the 5e-7 rounding of ccx's 7 printed digits",
            ),
            at_most(
                res.name,
                f"{name}: largest |u by ccx - u by {ours}| / largest |u|",
                field,
                TOL,
                "the same",
            ),
        ]
    res.data["cases"] = rows
    _buckle(res, "full" if scale.startswith("full") else "smoke", base)
    res.seconds = time.perf_counter() - t0
    return res
