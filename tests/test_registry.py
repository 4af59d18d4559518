"""Backend lookup by name."""

from __future__ import annotations

import pytest

from voxel import Backend, Response

import optimize.registry as registry
from optimize import BackendError, get_backend


class _Fake:
    """A minimal object satisfying the Backend protocol."""

    name = "fake"

    def __init__(self, scale: float = 1.0) -> None:
        self.scale = scale

    def solve(self, model, load_factor: float = 1.0, initial: Response | None = None) -> Response:  # noqa: ANN001
        raise NotImplementedError


def test_unknown_backend_lists_known_ones() -> None:
    with pytest.raises(
        BackendError, match=r"unknown backend 'ansys'; known backends: hmps, fem-linear, fem-tl"
    ):
        get_backend("ansys")


def test_backend_whose_class_is_missing_is_not_built_yet(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(registry.BACKENDS, "future", ("voxel", "NoSuchBackend"))
    with pytest.raises(
        BackendError, match=r"backend 'future' is not built yet: voxel.NoSuchBackend"
    ):
        get_backend("future")


def test_backend_whose_module_is_missing_is_not_available(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(registry.BACKENDS, "gone", ("no_such_module_xyz", "X"))
    with pytest.raises(
        BackendError, match=r"backend 'gone' is not available: cannot import 'no_such_module_xyz'"
    ):
        get_backend("gone")


def test_registered_backend_is_constructed_with_params(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(registry.BACKENDS, "fake", (__name__, "_Fake"))
    b = get_backend("fake", scale=2.0)
    assert isinstance(b, Backend) and b.scale == 2.0


def test_non_backend_class_is_rejected(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(registry.BACKENDS, "material", ("voxel", "STEEL"))
    with pytest.raises((BackendError, TypeError)):
        get_backend("material")


def test_registry_names_the_three_backends() -> None:
    assert list(registry.BACKENDS) == ["hmps", "fem-linear", "fem-tl"]


def test_each_backend_declares_the_capabilities_its_docs_promise() -> None:
    # voxel/backend.py's table: what the judgement, the ranking and the checkpoints may use
    # of each backend; a capability lost (a method renamed) or gained silently changes which
    # solver a judgement takes, so each backend's set is pinned here.
    from voxel import backend as vb

    caps = (
        vb.TangentProducts,
        vb.AssembledTangent,
        vb.SharedPreconditioner,
        vb.HeldState,
        vb.DesignRanking,
        vb.RampOptions,
    )
    declared = {
        name: {c.__name__ for c in caps if isinstance(get_backend(name), c)}
        for name in ("hmps", "fem-linear", "fem-tl")
    }
    assert declared == {
        "hmps": {
            "TangentProducts",
            "SharedPreconditioner",
            "HeldState",
            "DesignRanking",
            "RampOptions",
        },
        "fem-linear": set(),
        "fem-tl": {"AssembledTangent"},
    }
    assert not any(isinstance(_Fake(), c) for c in caps)  # the bare protocol declares none


def test_no_library_code_probes_an_object_with_hasattr() -> None:
    # capabilities are declared (voxel/backend.py) and tested with isinstance
    import ast
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    probes = [
        f"{path.relative_to(root)}:{node.lineno}"
        for pkg in ("voxel", "numerics", "hmps", "fem_reference", "optimize", "validation")
        for path in sorted((root / pkg).glob("*.py"))
        for node in ast.walk(ast.parse(path.read_text()))
        if isinstance(node, ast.Call)
        and isinstance(node.func, ast.Name)
        and node.func.id == "hasattr"
    ]
    assert not probes, probes
