"""TOML configuration: a model (problem + parameters), solver settings, optimiser settings.

:func:`load` returns a typed, validated :class:`Config`; every mistake raises
:class:`ConfigError` whose message names the file, the table and key, and what is allowed.
:func:`dumps` writes a :class:`Config` back as TOML (``config.resolved.toml`` of a run), so
``load_text(dumps(cfg))`` round-trips.

Layout (every table and key optional except ``[model] problem``)::

    [model]            problem = "clamped_beam" | "corner_block" | "cantilever", + its parameters
    [material]         E, nu, rho
    [solver]           backend, load_factor
    [solver.hmps]      particle-solver settings (absent = the preset's value)
    [solver.fem]       FEM settings (absent = the backend's default)
    [optimizer]        CA-IESO settings

``python -m voxel.config`` prints the reference of every key (``docs/config.md``).
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from . import initial
from .model import Material, VoxelModel
from .registry import PROBLEMS, Problem
from .spec import allowed, build, known_keys, param, spec_of, table_lines, toml_value

#: Largest configuration (and sweep) file read [bytes]: the tool's own are 1-4 kB; a sweep file
#: listing 1 000 points is ~100 kB.  1 MiB refuses a device or a stray binary before parsing it.
MAX_CONFIG_BYTES = 2**20


class ConfigError(ValueError):
    """A configuration mistake; the message names the file, the key and what is allowed."""


@dataclass(frozen=True)
class MaterialConfig:
    """Table ``[material]``: elastic constants (defaults: the paper's steel)."""

    E: float = param(210e9, float, "Young's modulus", "Pa", gt=0.0)
    nu: float = param(0.3, float, "Poisson's ratio", gt=-1.0, lt=0.5)
    rho: float = param(7850.0, float, "mass density (HMPS particle masses)", "kg/m^3", gt=0.0)

    def to_material(self) -> Material:
        """The :class:`~voxel.model.Material` these constants describe."""
        return Material(E=self.E, nu=self.nu, rho=self.rho)


@dataclass(frozen=True)
class HMPSConfig:
    """Table ``[solver.hmps]``: HMPS particle-solver settings (docs/formulation.md §2).

    An absent key takes the value of the chosen ``preset``: ``"default"`` (FIRE, no
    viscosity, residual test 1e-4) or ``"paper"`` (kinetic damping, nu_MPS = 0.02 m^2/s,
    the paper's convergence rule).
    """

    preset: str = param(
        "default", str, "base settings the other keys override", choices=("default", "paper")
    )
    r_e: float | None = param(
        None, float, "influence radius r_e in units of l0 (paper 2.1)", ge=1.5
    )
    weight: str | None = param(
        None, str, "weight w(r): MPS r_e/r - 1, or (r_e/r)^2 - 1", choices=("mps", "quadratic")
    )
    E_art_ratio: float | None = param(
        None, float, "oscillation-suppression stiffness E_art / E", ge=0.0
    )
    relaxation: str | None = param(
        None,
        str,
        "static relaxation: Newton-Krylov on the HMPS energy (the default preset), FIRE, or the "
        "paper's kinetic damping (the paper preset)",
        choices=("fire", "kinetic", "newton"),
    )
    precondition: str | None = param(
        None,
        str,
        "Newton-Krylov preconditioner: geometric multigrid on the voxel grid, K_0's sparse LU or "
        "AMG, or by size",
        choices=("auto", "gmg", "lu", "amg"),
    )
    nu_mps: float | None = param(None, float, "MPS viscosity nu_MPS", "m^2/s", ge=0.0)
    courant: float | None = param(
        None, float, "time step dt = courant l0 / c_p (paper 0.5)", gt=0.0, le=2.0
    )
    volume: str | None = param(
        None,
        str,
        "particle volume: nodal share of solid voxels, or uniform l0^3 (paper)",
        choices=("nodal", "uniform"),
    )
    convergence: str | None = param(
        None,
        str,
        "stopping rule: relative residual, or the paper's compliance rule",
        choices=("residual", "paper"),
    )
    tol: float | None = param(None, float, "relative residual tolerance", gt=0.0, lt=1.0)
    check_every: int | None = param(None, int, "steps between convergence checks (paper 100)", ge=1)
    max_steps: int | None = param(None, int, "step cap (paper 10 000)", ge=1)
    sensitivity: str | None = param(
        None,
        str,
        "what IESO ranks voxels by: each voxel's share of its particles' energy, or its exact "
        "removal energy on the HMPS energy",
        choices=("shares", "removal"),
    )


@dataclass(frozen=True)
class FEMConfig:
    """Table ``[solver.fem]``: voxel FEM reference settings (docs/formulation.md §3); absent =
    backend default."""

    linear_solver: str | None = param(
        None,
        str,
        "sparse direct, AMG- or geometric-multigrid-preconditioned CG, or by size and dimension "
        "(docs/fem.md)",
        choices=("auto", "direct", "amg", "gmg"),
    )
    direct_max_dofs: int | None = param(
        None, int, "largest plate-like system solved directly when linear_solver = 'auto'", ge=1
    )
    cg_rtol: float | None = param(
        None,
        float,
        "relative residual of the CG solves (fem-tl: the floor of its Newton forcing)",
        gt=0.0,
        lt=1.0,
    )
    newton_tol: float | None = param(
        None, float, "relative residual of Newton-Raphson (Total Lagrangian)", gt=0.0, lt=1.0
    )
    max_newton_iterations: int | None = param(
        None, int, "Newton iterations per increment before it is cut", ge=1
    )
    increments: int | None = param(None, int, "initial number of load increments", ge=1)
    max_cuts: int | None = param(None, int, "increment halvings before giving up", ge=0)


@dataclass(frozen=True)
class SolverConfig:
    """Table ``[solver]``: which backend analyses the designs, and at what load."""

    backend: str = param("hmps", str, "analysis backend", choices=("hmps", "fem-linear", "fem-tl"))
    load_factor: float = param(1.0, float, "multiplier alpha of the model's loads", gt=0.0)
    hmps: HMPSConfig = field(default_factory=HMPSConfig)
    fem: FEMConfig = field(default_factory=FEMConfig)


#: ``[optimizer] preset``: the keys on which the tool's defaults differ from the paper's, and their
#: values in each preset (an absent key takes its preset's value; docs/config.md, "Defaults that
#: differ from the paper").  ``"3d"`` is BESO's history average with the filter radius 2
#: (benchmarks/RESULTS.md, "Safe defaults for 3D"): on the 3D cases measured, HMPS-driven IESO
#: with the paper's r_b = 3 and no average ended up to 7.8 % above the fem-linear design by the
#: refined-FEM arbiter (the full block; the quarter block 3.9 %, the 24 x 8 x 8 cantilever 3.5 %),
#: and with these, like for like, within 0.7 % by HMPS and 1.5 % by the arbiter on each.
OPTIMIZER_PRESETS = {
    "3d": {"filter_radius": 2.0, "history_average": True},
    "paper": {"filter_radius": 3.0, "history_average": False},
}
#: A model at most this many voxels thick along an axis is a plane model, whose ``preset = "auto"``
#: is the paper's (the paper's beam is 2 voxels thick; optimize.pictures.THIN draws such a model
#: as one 2D image): in 2D the backends agree with the paper's settings (the full beam's designs
#: IoU 0.995), and the 3D settings made the MBB example's fem-linear design 4.8 % less stiff.
PLANE_VOXELS = 3


def optimizer_preset(name: str, shape: tuple[int, int, int]) -> str:
    """The preset that ``[optimizer] preset = name`` means for a model of voxel box ``shape``:
    ``"auto"`` is ``"3d"`` for a 3D model (every side more than :data:`PLANE_VOXELS` voxels) and
    ``"paper"`` for a plane one; the others are themselves."""
    if name != "auto":
        return name
    return "3d" if min(shape) > PLANE_VOXELS else "paper"


@dataclass(frozen=True)
class OptimizerConfig:
    """Table ``[optimizer]``: CA-IESO settings (docs/formulation.md §4).

    An absent ``filter_radius`` or ``history_average`` takes the value of ``preset``
    (:data:`OPTIMIZER_PRESETS`, resolved when the file is read): ``"auto"`` (the default:
    ``"3d"`` for a 3D model, ``"paper"`` for a plane one), ``"3d"`` (r_b = 2, history average
    on: the measured safe settings for 3D) or ``"paper"`` (r_b = 3, no average: the paper's).
    """

    preset: str = param(
        "auto",
        str,
        "base settings that an absent filter_radius and history_average take: '3d' (filter_radius "
        "2, history_average on: "
        "measured safe in 3D), 'paper' (filter_radius 3, history_average off: the paper's), or "
        "'auto' ('3d' for a 3D model, 'paper' "
        "for a plane one, at most 3 voxels thick); see 'Defaults that differ from the paper'",
        choices=("auto", *OPTIMIZER_PRESETS),
    )
    volume_ratio: float = param(
        0.2, float, "target volume V_r as a fraction of the design voxels", gt=0.0, le=1.0
    )
    removal_rate: float = param(0.05, float, "IESO removal ratio lambda per step", gt=0.0, lt=1.0)
    removal_mode: str = param(
        "relative",
        str,
        "lambda times the current solid count, or times the initial design count",
        choices=("relative", "absolute"),
    )
    ca_rate: float = param(
        0.01, float, "CA addition ratio lambda_CA (times the target count N_L)", ge=0.0, lt=1.0
    )
    filter_radius: float = param(
        None, float, "sensitivity filter radius r_b in units of l0", ge=1.0
    )
    history_average: bool = param(
        None, bool, "average each sensitivity with the previous step's (BESO)"
    )
    steps: int = param(
        0, int, "CA-IESO steps after the target is first reached (0: IESO only)", ge=0
    )
    stop_on_repeat: bool = param(True, bool, "stop when a design at the target repeats")
    stability: str = param(
        "auto",
        str,
        "judge every analysis on its loading path from zero (a snap or a bifurcation before the "
        "design load fails the design); "
        "auto: on with a finite-deformation backend (hmps, fem-tl) and steps > 0",
        choices=("auto", "on", "off"),
    )
    update_rule: str = param(
        "stability",
        str,
        "update of a judged run: 'stability' (energies at the last stable state plus eta x the "
        "buckling mode's strain energy, "
        "growth while unstable, added voxels kept through one removal) or 'paper' "
        "(docs/formulation.md §4 on the judged states)",
        choices=("stability", "paper"),
    )
    stability_margin: float = param(
        1.02,
        float,
        "a judged design is stable only if it is stable up to this multiple of the design load "
        "(1.02 covers the 0.6-0.9 % that a 1e-4 imperfection takes off the certified designs' "
        "failure loads)",
        ge=1.0,
        le=10.0,
    )
    judgement: str = param(
        "fast",
        str,
        "how a judged run judges each design: 'fast' (a design whose parent, the design judged "
        "before, was stable on a straight path "
        "is loaded at its design load from the parent's state and kept if its own path is "
        "straight to 1 % and stable at the margin, else judged "
        "in full: optimize.stability.SHORT_RAMP, docs/optimize.md) or 'full' (every design on the "
        "whole ramp from zero, nothing inherited)",
        choices=("fast", "full"),
    )
    stability_weight: float = param(
        1.0,
        float,
        "rise of the buckling-mode weight eta per unstable analysis (it decays on stable ones)",
        ge=0.0,
    )
    second_start: str = param(
        "corridor",
        str,
        "stability rule: when the run ends with no design at the target that carries the load, "
        "run the same budget again "
        "from a second start: 'corridor' (the target volume in straight bands from the load to "
        "the supports, optimize.rules.corridor_start) or 'none'",
        choices=("corridor", "none"),
    )
    certify: bool = param(
        True,
        bool,
        "certify the best design of a judged run at its end (HMPS snap, FEM bifurcation and "
        "limit: certificate.json)",
    )
    stop_unreached: bool = param(
        False,
        bool,
        "end a run that has not reached the target by the step at which plain IESO would reach it "
        "plus the CA-IESO budget `steps` "
        "(a judged run from the full domain whose growth keeps it above the target; "
        "optimize.stops.from_full_budget)",
    )
    time_budget_s: float = param(
        0.0,
        float,
        "end the run after the step that brings its steps' summed time [s] to this budget, "
        "resumed steps included; its best so far "
        "is reported and certified (0: no budget; a budget makes the run depend on the machine's "
        "speed)",
        ge=0.0,
    )
    initial: str = param(
        "full",
        str,
        "where the run starts (method 2): 'full' (the whole design domain), a design file (.npz "
        "as the tool saves it, .vtu as it "
        "exports it), an .stl solid in metres in the model's frame (voxelised: centres inside), "
        "or a named pre-cut shape of the problem "
        "(corner_block: 'shell', 'legs', 'frustum'; docs/conventions.md); a relative path is read "
        "from the config's folder; "
        "--from overrides it; read and checked before any analysis, only when a run starts",
    )


@dataclass(frozen=True)
class ModelConfig:
    """Table ``[model]``: a registered problem and its parameters."""

    problem: str
    params: Any


@dataclass(frozen=True)
class Config:
    """A whole configuration file, validated."""

    model: ModelConfig
    material: MaterialConfig = field(default_factory=MaterialConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)
    optimizer: OptimizerConfig = field(default_factory=OptimizerConfig)
    source: str = "<string>"

    def build_model(self) -> VoxelModel:
        """The :class:`~voxel.model.VoxelModel` this configuration describes.

        Raises
        ------
        ConfigError
            If the parameters are valid one by one but not together (e.g. a scale too small).
        """
        try:
            return self.problem.build(self.model.params, self.material.to_material())
        except (
            ValueError
        ) as exc:  # the message names the table (and entry: BoxError, an unreadable STL)
            raise ConfigError(f"{self.source}: {exc}") from None

    @property
    def problem(self) -> Problem:
        """The registered problem of ``[model] problem``."""
        return PROBLEMS[self.model.problem]

    def read_start(self, model: VoxelModel, label: str = "") -> initial.Start | None:
        """The run's start (``[optimizer] initial``) read and checked against ``model``; None for
        the full domain.  ``label``: what an error names as the start's origin (``--from D``),
        instead of this file's ``[optimizer] initial``.

        Raises
        ------
        ConfigError
            The start cannot be read or does not fit the model (:func:`voxel.initial.check_start`).
        """
        stl = self.optimizer.initial.lower().endswith(".stl")
        # may read an STL domain: only for an STL start
        origin = (
            self.problem.origin(self.model.params)
            if self.problem.origin is not None and stl
            else None
        )
        try:
            return initial.read_start(self.optimizer.initial, model, self.model.problem, origin)
        except initial.StartError as exc:
            raise ConfigError(
                f"{label}: {str(exc).removeprefix('initial: ')}"
                if label
                else f"{self.source}: [optimizer] {exc}"
            ) from None

    def model_shape(self) -> tuple[int, int, int]:
        """The voxel box of the model, without building it (for the size guard)."""
        try:
            return self.problem.box_shape(self.model.params)
        except ValueError as exc:
            raise ConfigError(f"{self.source}: {exc}") from None

    def model_lines(self) -> list[str]:
        """The ``[model]`` table as TOML lines (``config.resolved.toml``; a problem's canonical
        text, e.g. a box's STL path made absolute)."""
        return self.problem.dump(self.model.params)


def _table(source: str, name: str, value: Any) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise ConfigError(f"{source}: [{name}] must be a table, got {value!r}")
    return value


def _build_section(
    source: str, section: str, cls: type, table: dict[str, Any], nested: tuple[str, ...] = ()
) -> Any:
    values = {k: v for k, v in table.items() if k not in nested}
    try:
        return build(cls, values)
    except KeyError as exc:
        known = known_keys(cls) + [f"[{section}.{n}]" for n in nested]
        raise ConfigError(
            f"{source}: [{section}] unknown key {exc.args[0]!r}; known keys: {', '.join(known)}"
        ) from None
    except ValueError as exc:
        raise ConfigError(f"{source}: [{section}] {exc}") from None


def problem_names() -> tuple[str, ...]:
    """Every value of ``[model] problem``: the registered problems (the built-ins and the box)."""
    return tuple(PROBLEMS)


def _parse(data: dict[str, Any], source: str) -> Config:
    known_tables = ("model", "material", "solver", "optimizer")
    for key in data:
        if key not in known_tables:
            raise ConfigError(
                f"{source}: unknown table or key {key!r}; known tables: "
                f"{', '.join(f'[{t}]' for t in known_tables)}"
            )
    if "model" not in data:
        raise ConfigError(
            f"{source}: missing table [model] (with problem = one of "
            f"{', '.join(map(repr, problem_names()))})"
        )
    model_t = dict(_table(source, "model", data["model"]))
    problem = model_t.pop("problem", None)
    if problem is None:
        raise ConfigError(
            f"{source}: [model] missing key 'problem'; allowed: one of "
            f"{', '.join(map(repr, problem_names()))}"
        )
    if problem not in problem_names():
        raise ConfigError(
            f"{source}: [model] problem: must be one of {', '.join(map(repr, problem_names()))}, "
            f"got {problem!r}"
        )
    try:
        params = PROBLEMS[problem].parse(
            model_t, str(Path(source).parent) if source != "<string>" else "."
        )
    except ValueError as exc:  # the message names the key (or the table and entry)
        raise ConfigError(f"{source}: {exc}") from None
    material = _build_section(
        source, "material", MaterialConfig, _table(source, "material", data.get("material", {}))
    )
    solver_t = _table(source, "solver", data.get("solver", {}))
    hmps = _build_section(
        source, "solver.hmps", HMPSConfig, _table(source, "solver.hmps", solver_t.get("hmps", {}))
    )
    fem = _build_section(
        source, "solver.fem", FEMConfig, _table(source, "solver.fem", solver_t.get("fem", {}))
    )
    solver = _build_section(source, "solver", SolverConfig, solver_t, nested=("hmps", "fem"))
    solver = dataclasses.replace(solver, hmps=hmps, fem=fem)
    optimizer = _build_section(
        source, "optimizer", OptimizerConfig, _table(source, "optimizer", data.get("optimizer", {}))
    )
    absent = [k for k in OPTIMIZER_PRESETS["paper"] if getattr(optimizer, k) is None]
    if absent:  # the model's shape only when "auto" must choose (a box's STL domain is read for it)
        shape = (1, 1, 1)
        if optimizer.preset == "auto":
            try:
                shape = PROBLEMS[problem].box_shape(params)
            except (
                ValueError
            ):  # a model that cannot be built: build_model says why; the preset cannot matter
                pass
        preset = OPTIMIZER_PRESETS[optimizer_preset(optimizer.preset, shape)]
        optimizer = dataclasses.replace(optimizer, **{k: preset[k] for k in absent})
    try:
        start = initial.parse_value(
            optimizer.initial, problem, Path(source).parent if source[:1] != "<" else Path(".")
        )
    except initial.StartError as exc:
        raise ConfigError(f"{source}: [optimizer] {exc}") from None
    optimizer = dataclasses.replace(optimizer, initial=start)
    return Config(ModelConfig(problem, params), material, solver, optimizer, source)


def from_data(data: dict[str, Any], source: str = "<data>") -> Config:
    """A configuration from parsed TOML (``{"model": {...}, "solver": {...}}``): what
    :func:`load_text`
    builds after reading; ``source`` names it in errors and is the folder relative paths are read
    from.

    Raises
    ------
    ConfigError
        As :func:`load`.
    """
    return _parse(data, source)


def from_tables(
    model: Any,
    material: dict[str, Any] | None = None,
    solver: dict[str, Any] | None = None,
    optimizer: dict[str, Any] | None = None,
    source: str = "<python>",
) -> Config:
    """A configuration from Python: the tables a TOML file would hold, as dicts.

    Parameters
    ----------
    model : voxel.box.Box or dict
        A :class:`~voxel.box.Box`, or the ``[model]`` table (``{"problem": "corner_block",
        "scale": 0.5}``).
    material, solver, optimizer : dict, optional
        ``[material]``, ``[solver]`` (``"hmps"`` and ``"fem"`` as nested dicts) and
        ``[optimizer]``; absent keys take their defaults (docs/config.md).
    source : str
        What errors name as the configuration's origin.

    Raises
    ------
    ConfigError
        Naming the table and key at fault, as for a file (``<python>: [optimizer]
        volume_ratio: ...``).
    """
    table = model if isinstance(model, Mapping) else model.table()  # a dict, or a Box
    data: dict[str, Any] = {"model": dict(table)}
    for key, value in (("material", material), ("solver", solver), ("optimizer", optimizer)):
        if value is not None:
            data[key] = value
    return from_data(data, source)


def load_text(text: str, source: str = "<string>") -> Config:
    """Parse configuration text; ``source`` names it in error messages."""
    from .untrusted import FileRefused, loads_toml

    try:
        data = loads_toml(text, source, "configuration file")
    except FileRefused as exc:
        raise ConfigError(str(exc)) from None
    return _parse(data, source)


def load(path: str | Path) -> Config:
    """Load and validate a TOML configuration file.

    Raises
    ------
    ConfigError
        If the file is missing or unreadable, not TOML, or any table or key is unknown,
        of the wrong type or out of range.
    """
    from .untrusted import FileRefused, read_text

    path = Path(path)
    try:
        text = read_text(path, "configuration file", MAX_CONFIG_BYTES)
    except FileRefused as exc:
        raise ConfigError(str(exc)) from None
    return load_text(text, str(path))


def demo_config_text() -> str:
    """The built-in demo configuration (a scaled clamped beam), shipped as package data."""
    return resources.files("voxel").joinpath("demo.toml").read_text(encoding="utf-8")


def load_demo() -> Config:
    """Load the built-in demo configuration."""
    return load_text(demo_config_text(), "<built-in demo>")


# -- writing ----------------------------------------------------------------------------
def dumps(cfg: Config) -> str:
    """Write a configuration as TOML text (absent optional keys stay absent)."""
    out = [f"# resolved from {cfg.source}", ""]
    out += cfg.model_lines()
    out += table_lines("material", cfg.material)
    out += table_lines("solver", cfg.solver)
    out += table_lines("solver.hmps", cfg.solver.hmps)
    out += table_lines("solver.fem", cfg.solver.fem)
    out += table_lines("optimizer", cfg.optimizer)
    return "\n".join(out)


#: The section of docs/config.md on the optimiser's presets: which defaults differ from the paper,
#: and the measurements that chose them (benchmarks/RESULTS.md, "Safe defaults for 3D").
DEFAULTS_NOTE = """## Defaults that differ from the paper

`[optimizer] preset` (default `"auto"`) fills an absent `filter_radius` and `history_average`:
for a 3D model (every side more than 3 voxels) the `"3d"` preset, **r_b = 2 with BESO's history
average** (each filtered sensitivity averaged with the previous step's); for a plane model (the
paper's beam is 2 voxels thick) the paper's, **r_b = 3 without it**. `preset = "paper"` gives the
paper's settings to any model, `preset = "3d"` the 3D ones; a key written in the file beats its
preset. Every configuration that reproduces the paper (`examples/clamped_beam*.toml`,
`corner_block.toml`, `demo.toml`, `examples/tutorial/`, the validation studies) says
`preset = "paper"`. `hmps-topopt show` prints what a file resolves to.

Why: with the paper's settings, IESO driven by HMPS's sensitivities can end in a 3D design that
HMPS itself, and the refined-FEM arbiter (docs/fem.md), rate less stiff than the design IESO
driven by fem-linear finds from the same start. Measured (benchmarks/RESULTS.md, "Safe defaults
for 3D"), small-deformation IESO with each backend, like for like (the HMPS-driven design over
the fem-linear-driven design of the same settings, by HMPS's own compliance / by the arbiter;
the goal: within 1.5 % / 3 %):

| 3D case | paper's settings | average, r_b 3 | average, r_b 2 (`"3d"`) |
|---|---|---|---|
| 24 x 8 x 8 cantilever, 30 %, z symmetry (a) | 1.031 / 1.035 | 1.045 / 1.028 | **1.006 / 1.014** |
| the STL column (b) | 1.011 / 1.007 (r_b 2) | | **0.995 / 0.986** |
| the corner block at scale 0.25 | 0.999 / **1.039** | 0.999 / 1.023 | **0.955 / 0.957** |
| the corner block at half scale | 0.993 / 0.993 | 0.979 / 0.984 | **0.994 / 0.989** |
| the corner block at full scale | **1.092 / 1.078** | 1.012 / 1.005 | **0.997 / 0.996** |

(a) `benchmarks/box_cantilever.toml`; (b) `examples/box/stl_column.toml`, whose file sets r_b 2.
The block's runs: V_r 0.05, 20 CA-IESO steps.

With r_b 2 the designs are also stiffer, by the arbiter 4-5 % below the paper's-settings
fem-linear design on the cantilever, 15-19 % on the quarter block and 2-3 % on the half block,
and at full scale as stiff as with r_b 3 and the average (the HMPS-driven design 0.1 % stiffer,
the fem-linear-driven one 0.8 % less stiff); there the two backends' designs share fewer voxels
(IoU 0.391, top view 0.730, against 0.779 with r_b 3): the same stiffness by another layout of
thinner members. The box cantilever example
(`examples/box/cantilever.toml`, 22 x 4 x 4 voxels beyond a clamp block, 60 %) is no measure of
either: every setting's path cuts it near the root, where the clamp block's strain-free voxels
pull the filtered sensitivities down, and single steps raise its compliance 2-6 fold (HMPS-driven
over fem-linear-driven: 9.8 / 13.5 with the paper's settings, 0.37 / 0.32 with the 3D ones).

In 2D the paper's settings are kept: there the backends agree (the paper's beam at full scale:
IoU 0.995), and on the plane box examples the average moved designs the wrong way (the L-bracket's
HMPS design 1.249 / 1.256 of the fem-linear design's with it, 1.029 / 1.085 without; the MBB
beam's fem-linear design 4.8 % less stiff by fem-linear's own measure).
"""


def reference_markdown() -> str:
    """The reference of every table and key, as Markdown (the source of ``docs/config.md``)."""
    out = [
        "# Configuration reference",
        "",
        "Generated by `python -m voxel.config` from the declarations in `voxel/config.py` and",
        "`voxel/registry.py`; `tests/test_config.py` fails when this file is out of date.",
        "Every table is optional except `[model]`, which needs `problem`. Unknown tables or",
        "keys, wrong types and out-of-range values are errors that name the file and key.",
        "Every number must also be at most 1e30 in magnitude, and every count at most 1e15: a",
        "value beyond them could only overflow in the first analysis.",
        "",
    ]

    def table(title: str, cls: type, note: str = "") -> None:
        out.extend([f"## `{title}`", ""])
        if note:
            out.extend([note, ""])
        out.extend(["| key | default | allowed | unit | meaning |", "|---|---|---|---|---|"])
        for f in dataclasses.fields(cls):
            if "spec" not in f.metadata:
                continue
            s = spec_of(f)
            default = (
                ("(preset)" if cls is OptimizerConfig else "(preset / backend)")
                if f.default is None
                else f"`{toml_value(f.default)}`"
            )
            out.append(f"| `{f.name}` | {default} | {allowed(s)} | {s.unit or '-'} | {s.doc} |")
        out.append("")

    for name, prob in PROBLEMS.items():
        if prob.reference:
            out.extend([f'## `[model] problem = "{name}"`', "", prob.reference, ""])
        else:
            table(
                f'[model] problem = "{name}"',
                prob.params,
                ((prob.factory.__doc__ if prob.factory else "") or "").strip().splitlines()[0],
            )
    table("[material]", MaterialConfig)
    table("[solver]", SolverConfig)
    table("[solver.hmps]", HMPSConfig, "Absent keys take the value of `preset`.")
    table("[solver.fem]", FEMConfig, "Absent keys take the backend's default.")
    table(
        "[optimizer]",
        OptimizerConfig,
        "Absent `filter_radius` and `history_average` take the value of `preset` (below).",
    )
    out.extend(DEFAULTS_NOTE.splitlines())
    return "\n".join(out)


if __name__ == "__main__":  # pragma: no cover - documentation generator
    sys.stdout.write(reference_markdown())
