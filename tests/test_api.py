"""The Python API: ``examples/api.py`` end to end, and the builder's errors."""

from __future__ import annotations

import importlib.util
import inspect
from pathlib import Path

import pytest

from voxel.box import Box, BoxError
from voxel.config import ConfigError, from_tables, load

from optimize import api

ROOT = Path(__file__).resolve().parents[1]


def _example():  # noqa: ANN202
    spec = importlib.util.spec_from_file_location("api_example", ROOT / "examples" / "api.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)  # type: ignore[union-attr]
    return mod


def test_the_api_example_runs_and_its_numbers_agree(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    ex = _example()
    assert ex.main(tmp_path) == 0  # the certificate carries
    out = capsys.readouterr().out
    res = api.RunResult.read(tmp_path / "run")
    assert (
        res.finished
        and res.best_step is not None
        and (tmp_path / "history_api.png").stat().st_size > 1000
    )
    # the box built in code is the TOML example's model (the same regions at 40 x 12)
    toml = (
        (ROOT / "examples" / "box" / "mbb.toml")
        .read_text()
        .replace("[60, 20, 1]", "[40, 12, 1]")
        .replace("[[60, 60], [0, 0]", "[[40, 40], [0, 0]")
        .replace("[20, 20]", "[12, 12]")
    )
    path = tmp_path / "mbb.toml"
    path.write_text(toml)
    a, b = load(path).build_model(), ex.mbb().build()
    assert (a.fixed == b.fixed).all() and (a.loads == b.loads).all() and (a.kind == b.kind).all()
    # HMPS against FEM on the same voxels: the full domain within 2 % (measured 1.0114) and the
    # best design within 3 % (0.9944), the backends' agreement on plane members 12 voxels deep
    # (docs/hmps.md: HMPS is within 1-4 % of hexahedra at these depths)
    cfg = res.config
    full = {k: api.analyse(cfg, backend=k).compliance for k in ("hmps", "fem-linear")}
    assert abs(full["hmps"] / full["fem-linear"] - 1) < 0.02, full
    best = res.best_design()
    assert (
        abs(api.analyse(cfg, backend="fem-linear", model=best).compliance / res.best_compliance - 1)
        < 0.03
    )
    assert best.design_solid_count <= 0.5 * best.design_count + 1  # at the target volume
    assert "certificate:" in out and "carries" in out


def test_every_public_name_the_example_uses_is_documented() -> None:
    names = [
        api.RunResult,
        api.RunResult.read,
        api.RunResult.best_design,
        api.analyse,
        api.run,
        api.certify,
        api.history_figure,
        api.design_iou,
        Box,
        Box.support,
        Box.load,
        Box.void,
        Box.solid,
        Box.table,
        Box.params,
        Box.build,
        from_tables,
    ]
    assert all(inspect.getdoc(n) for n in names), [n for n in names if not inspect.getdoc(n)]


def test_errors_name_the_argument_at_fault(tmp_path: Path) -> None:
    ex = _example()
    box = ex.mbb()
    with pytest.raises(
        BoxError, match=r"Box.support\(\) #5: point x = 0.07 m is outside the domain"
    ):
        box.support(point=[0.07, 0.0, 0.0]).build()
    with pytest.raises(BoxError, match=r"Box.load\(\) #2: force is zero"):
        box.load(face="+y", force=(0, 0, 0)).build()
    with pytest.raises(BoxError, match=r"Box\(...\): shape must be a list of 3 numbers"):
        Box(shape=(4, 4)).support(face="-x").load(face="+x", force=(0, -1, 0)).build()
    with pytest.raises(
        ConfigError, match=r"<python>: \[optimizer\] volume_ratio: must be a number in \(0, 1\]"
    ):
        from_tables(box, optimizer={"volume_ratio": 2})
    with pytest.raises(ConfigError, match=r"<python>: \[solver\] unknown key 'backnd'"):
        from_tables(box, solver={"backnd": "hmps"})
    cfg = from_tables(box)
    with pytest.raises(
        ConfigError, match=r"backend must be one of 'hmps', 'fem-linear', 'fem-tl', got 'fem'"
    ):
        api.analyse(cfg, backend="fem")
    with pytest.raises(ConfigError, match=r"load_factor must be a number > 0, got -1"):
        api.run(cfg, tmp_path / "r", load_factor=-1)
