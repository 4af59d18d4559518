"""CA-IESO topology optimisation over any backend, the backend registry and the CLI."""

from .registry import BACKENDS, BackendError, backend_from_config, get_backend

__all__ = ["BACKENDS", "BackendError", "backend_from_config", "get_backend"]
