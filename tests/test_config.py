"""TOML configuration: examples, malformed files, round trip, the generated reference."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from voxel import config
from voxel.config import ConfigError, dumps, load, load_demo, load_text

ROOT = Path(__file__).resolve().parents[1]
BEAM = '[model]\nproblem = "clamped_beam"\n'
CANT = '[model]\nproblem = "cantilever"\n'


@pytest.mark.parametrize(
    "name, voxels, resultant",
    [("clamped_beam", 22080, -15.0), ("corner_block", 265080, -25.0), ("cantilever", 352, -1.0)],
)
def test_examples_load(name: str, voxels: int, resultant: float) -> None:
    cfg = load(ROOT / "examples" / f"{name}.toml")
    m = cfg.build_model()
    assert m.n_voxels == voxels
    assert m.load_resultant[1] == pytest.approx(resultant, rel=1e-12)


def test_demo_is_a_small_clamped_beam() -> None:
    cfg = load_demo()
    m = cfg.build_model()
    assert cfg.model.problem == "clamped_beam" and m.shape == (46, 15, 2)
    assert cfg.solver.backend == "hmps"


# (text, fragments the one-line message must contain: the key and what is allowed)
MALFORMED = [
    ('[modle]\nproblem = "clamped_beam"\n', ["unknown table or key 'modle'", "[model]"]),
    ("[material]\nE = 1e9\n", ["missing table [model]"]),
    ("[model]\nscale = 1.0\n", ["[model] missing key 'problem'", "'clamped_beam'"]),
    (
        '[model]\nproblem = "bridge"\n',
        [
            "[model] problem",
            "one of 'clamped_beam', 'corner_block', 'cantilever', 'arch'",
            "'bridge'",
        ],
    ),
    (BEAM + "nx = 20\n", ["[model] unknown key 'nx'", "scale, load_edge, P, l0"]),
    (BEAM + "[material]\nE = -1\n", ["[material] E", "a number in (0, inf)", "got -1"]),
    (BEAM + "[material]\nnu = 0.5\n", ["[material] nu", "(-1, 0.5)"]),
    (BEAM + '[material]\nrho = "heavy"\n', ["[material] rho", "a number in (0, inf)", "'heavy'"]),
    (BEAM + "scale = 0\n", ["[model] scale", "(0, inf)"]),
    (BEAM + 'load_edge = "left"\n', ["[model] load_edge", "one of 'bottom', 'top'"]),
    (CANT + "nx = 2.5\n", ["[model] nx", "an integer in [1, inf)", "2.5"]),
    (CANT + "nx = 0\n", ["[model] nx", "an integer in [1, inf)"]),
    (
        BEAM + '[solver]\nbackend = "ansys"\n',
        ["[solver] backend", "one of 'hmps', 'fem-linear', 'fem-tl'"],
    ),
    (BEAM + "[solver]\nload_factor = -3\n", ["[solver] load_factor", "(0, inf)"]),
    (BEAM + "[solver.hmps]\nr_e = 1.2\n", ["[solver.hmps] r_e", "[1.5, inf)"]),
    (
        BEAM + '[solver.hmps]\nrelaxation = "verlet"\n',
        ["[solver.hmps] relaxation", "one of 'fire', 'kinetic'"],
    ),
    (BEAM + "[solver.hmps]\ncourant = 3.0\n", ["[solver.hmps] courant", "(0, 2]"]),
    (BEAM + "[solver.fem]\nnewton_tol = 0\n", ["[solver.fem] newton_tol", "(0, 1)"]),
    (BEAM + "[solver]\nthreads = 2\n", ["[solver] unknown key 'threads'", "[solver.hmps]"]),
    (BEAM + "[optimizer]\nvolume_ratio = 1.5\n", ["[optimizer] volume_ratio", "(0, 1]"]),
    (BEAM + "[optimizer]\nsteps = true\n", ["[optimizer] steps", "an integer in [0, inf)"]),
    (BEAM + "[optimizer]\nhistory_average = 1\n", ["[optimizer] history_average", "true or false"]),
    (BEAM + "[optimizer]\nfilter_radius = 0.5\n", ["[optimizer] filter_radius", "[1, inf)"]),
    (BEAM + "[optimizer]\nlambda = 0.05\n", ["[optimizer] unknown key 'lambda'", "removal_rate"]),
    (BEAM + "solver = 3\n", ["[model] unknown key 'solver'"]),
    ('solver = 3\n[model]\nproblem = "cantilever"\n', ["[solver] must be a table"]),
    ("[model\nproblem = 1\n", ["not valid TOML"]),
]


@pytest.mark.parametrize("text, fragments", MALFORMED)
def test_malformed_config_names_file_key_and_range(
    tmp_path: Path, text: str, fragments: list[str]
) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: ")
    assert "\n" not in msg.strip() or "not valid TOML" in msg
    for frag in fragments:
        assert frag in msg, f"{frag!r} not in {msg!r}"


def test_valid_values_but_impossible_model_is_a_config_error(tmp_path: Path) -> None:
    path = tmp_path / "tiny.toml"
    path.write_text(BEAM + "scale = 0.01\n")
    cfg = load(path)  # every value is in range ...
    with pytest.raises(
        ConfigError, match=r"tiny\.toml: \[model\] scale=0.01 gives nx=2 voxels; at least 8"
    ):
        cfg.build_model()  # ... but together they give no beam


def test_missing_file_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="missing.toml: no such configuration file"):
        load(tmp_path / "missing.toml")


def test_int_is_accepted_where_a_float_is_wanted() -> None:
    cfg = load_text(BEAM + "P = 20\n[material]\nE = 200000000000\n")
    assert cfg.model.params.P == 20.0 and isinstance(cfg.model.params.P, float)
    assert cfg.material.E == 2e11


def test_dumps_round_trips() -> None:
    text = (
        CANT + "nx = 12\nny = 3\n[material]\nnu = 0.25\n"
        "[solver]\nbackend = 'fem-tl'\nload_factor = 2.5\n"
        "[solver.hmps]\npreset = 'paper'\ntol = 1e-6\n[solver.fem]\nincrements = 4\n"
        "[optimizer]\nvolume_ratio = 0.3\nhistory_average = true\nsteps = 7\n"
    )
    cfg = load_text(text, "a.toml")
    again = load_text(dumps(cfg), "b.toml")
    assert dataclasses.replace(again, source="a.toml") == cfg
    assert cfg.solver.hmps.tol == 1e-6 and cfg.solver.hmps.r_e is None  # absent stays absent


def test_docs_config_reference_is_up_to_date() -> None:
    doc = (ROOT / "docs" / "config.md").read_text(encoding="utf-8")
    assert doc == config.reference_markdown(), (
        "regenerate with: python -m voxel.config > docs/config.md"
    )


def test_the_hmps_settings_table_lists_exactly_the_configuration_keys() -> None:
    """docs/hmps.md's "Settings and decisions" table names each [solver.hmps] key once, and no
    other (it listed an internal FIRE constant the configuration refuses)."""
    import dataclasses
    import re

    text = (ROOT / "docs" / "hmps.md").read_text(encoding="utf-8")
    table = text.split("## Settings and decisions", 1)[1].split("\n\n", 2)[1]
    documented = [m.group(1) for m in re.finditer(r"^\| `([a-zA-Z_]+)` \|", table, re.M)]
    keys = [f.name for f in dataclasses.fields(config.HMPSConfig)]
    assert sorted(documented) == sorted(keys)


def test_the_demo_file_is_the_built_in_demo() -> None:
    """``examples/demo.toml`` (a file to copy) holds the settings of the built-in demo that
    ``hmps-topopt run`` runs without a configuration."""
    settings = lambda text: [
        line for line in text.splitlines() if line and not line.startswith("#")
    ]  # noqa: E731
    assert settings(dumps(load(ROOT / "examples" / "demo.toml"))) == settings(dumps(load_demo()))


BLOCK = '[model]\nproblem = "corner_block"\nscale = 0.25\n'


@pytest.mark.parametrize(
    "text, rb, avg",
    [
        (BLOCK, 2.0, True),  # a 3D model: the "3d" preset (voxel.config.OPTIMIZER_PRESETS)
        (BEAM, 3.0, False),  # a plane model (2 voxels thick): the paper's
        (BLOCK + '[optimizer]\npreset = "paper"\n', 3.0, False),
        (BEAM + '[optimizer]\npreset = "3d"\n', 2.0, True),
        (
            BLOCK + '[optimizer]\npreset = "paper"\nhistory_average = true\n',
            3.0,
            True,
        ),  # a key given beats its preset
        (BLOCK + "[optimizer]\nfilter_radius = 3.1\n", 3.1, True),
    ],
)
def test_optimizer_preset_fills_the_absent_keys(text: str, rb: float, avg: bool) -> None:
    opt = load_text(text).optimizer
    assert (opt.filter_radius, opt.history_average) == (rb, avg)
    again = load_text(dumps(load_text(text))).optimizer  # the resolved file runs the same
    assert again == opt


def test_every_committed_paper_study_keeps_the_papers_settings() -> None:
    # the paper's r_b = 3 and no history average (docs/formulation.md §4) in every configuration
    # that reproduces the paper, so that the 3D defaults move no committed number; the topology
    # study's corner block adds the average for both backends on purpose (EXTRA_OPTIMIZER)
    from validation import cases, topology

    configs = {
        f"examples/{n}.toml": load(ROOT / "examples" / f"{n}.toml")
        for n in (
            "clamped_beam",
            "clamped_beam_finite",
            "clamped_beam_pad_finite",
            "clamped_beam_pad_top",
            "clamped_beam_top",
            "corner_block",
            "demo",
        )
    }
    configs |= {
        f"examples/tutorial/{p.name}": load(p)
        for p in (ROOT / "examples" / "tutorial").glob("*.toml")
    }
    configs["demo"] = load_demo()
    for problem in ("clamped_beam", "corner_block"):
        configs[f"cases {problem}"] = load_text(cases.case_text(problem, 0.5, 4, 1000.0, 2))
        configs[f"topology {problem}"] = topology.ieso_config(
            problem, 0.5, 0.2, 0.05, 0, "hmps", extra=""
        )
    assert len(configs) >= 12
    for name, cfg in configs.items():
        assert (
            cfg.optimizer.preset,
            cfg.optimizer.filter_radius,
            cfg.optimizer.history_average,
        ) == ("paper", 3.0, False), name
    block = topology.ieso_config("corner_block", 0.5, 0.05, 0.05, 20, "hmps").optimizer
    assert (block.filter_radius, block.history_average) == (3.0, True)
