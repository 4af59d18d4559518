"""Backends by name: ``get_backend("hmps" | "fem-linear" | "fem-tl", **params)``.

Backends are imported lazily, so choosing the FEM reference never pays for compiling the
particle kernels and vice versa.
"""

from __future__ import annotations

import importlib
from typing import Any

from voxel.backend import Backend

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
        raise BackendError(f"backend {name!r} is not available: cannot import {module_name!r} ({exc})") from None
    cls = getattr(module, class_name, None)
    if cls is None:
        raise BackendError(f"backend {name!r} is not built yet: {module_name}.{class_name} does not exist in this version")
    backend = cls(**params)
    if not isinstance(backend, Backend):
        raise BackendError(f"{module_name}.{class_name} does not implement the Backend protocol")
    return backend
