"""Backends by name: ``get_backend("hmps" | "fem-linear" | "fem-tl", **params)``.

Backends are imported lazily, so choosing the FEM reference never pays for compiling the
particle kernels and vice versa.
"""

from __future__ import annotations

import importlib
from typing import Any

from voxel.backend import Backend
from voxel.config import Config

#: name -> (module, class).  The class is constructed with the caller's keyword parameters.
BACKENDS: dict[str, tuple[str, str]] = {
    "hmps": ("hmps", "HMPSBackend"),
    "fem-linear": ("fem_reference", "LinearFEMBackend"),
    "fem-tl": ("fem_reference", "TotalLagrangianBackend"),
}


class BackendError(ValueError):
    """An unknown backend, or one that is not available in this installation."""


def get_backend(name: str, **params: Any) -> Backend:
    """Construct the backend registered as ``name``.

    Parameters
    ----------
    name : str
        ``"hmps"``, ``"fem-linear"`` or ``"fem-tl"``.
    **params
        Passed to the backend's constructor.

    Raises
    ------
    BackendError
        For an unknown name (the message lists the known ones), or a backend whose
        module or class is not built yet.
    """
    if name not in BACKENDS:
        raise BackendError(f"unknown backend {name!r}; known backends: {', '.join(BACKENDS)}")
    module_name, class_name = BACKENDS[name]
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise BackendError(
            f"backend {name!r} is not available: cannot import {module_name!r} ({exc})"
        ) from None
    cls = getattr(module, class_name, None)
    if cls is None:
        raise BackendError(
            f"backend {name!r} is not built yet: {module_name}.{class_name} does not exist in "
            "this version"
        )
    backend = cls(**params)
    if not isinstance(backend, Backend):
        raise BackendError(f"{module_name}.{class_name} does not implement the Backend protocol")
    return backend


def backend_from_config(cfg: Config, name: str | None = None, **overrides: Any) -> Backend:
    """The backend a configuration asks for (``[solver] backend`` unless ``name`` is given).

    ``[solver.hmps]`` configures ``hmps`` (absent keys take the preset's value) and
    ``[solver.fem]`` the FEM backends (absent keys take the backend's default).
    """
    name = name or cfg.solver.backend
    if name == "hmps":
        from hmps import HMPSParams

        return get_backend("hmps", params=HMPSParams.from_config(cfg.solver.hmps, **overrides))
    if name in BACKENDS:
        fem = {k: v for k, v in vars(cfg.solver.fem).items() if v is not None}
        return get_backend(name, **(fem | overrides))
    return get_backend(name)  # raises the unknown-backend error
