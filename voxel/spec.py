"""Declared parameters: one place that states each setting's type, range, unit and meaning.

A parameter is a dataclass field made with :func:`param`; :func:`check_value` validates a
user value against it and :func:`allowed` phrases its range for error messages and for
the generated configuration reference (``docs/config.md``).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from typing import Any

#: No number of a configuration (SI units) is beyond this magnitude: the largest the tool uses
#: are a modulus of 2.1e11 Pa and load factors of 3e4.  A value such as 1e308 would only
#: overflow in the first analysis.
MAX_MAGNITUDE = 1e30
#: ... and no count beyond this (steps, voxels, iterations).
MAX_INT = 10**15


@dataclass(frozen=True)
class Spec:
    """What a parameter accepts.

    Attributes
    ----------
    type : type
        ``float``, ``int``, ``str`` or ``bool``.
    doc : str
        One-line meaning, with the paper symbol where there is one.
    unit : str
        SI unit ("" for dimensionless).
    gt, ge, lt, le : float or None
        Open / closed bounds of a number.
    choices : tuple of str or None
        The allowed strings.
    optional : bool
        ``None`` (key absent) means "the backend's or preset's default".
    """

    type: type
    doc: str
    unit: str = ""
    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None
    choices: tuple[str, ...] | None = None
    optional: bool = False


def param(default: Any, type_: type, doc: str, unit: str = "", **bounds: Any) -> Any:
    """A dataclass field carrying its :class:`Spec` in ``metadata["spec"]``.

    ``default=None`` marks the parameter optional (resolved later by its owner).
    """
    spec = Spec(type=type_, doc=doc, unit=unit, optional=default is None, **bounds)
    return dataclasses.field(default=default, metadata={"spec": spec})


def spec_of(f: dataclasses.Field) -> Spec:
    """The :class:`Spec` of a field made by :func:`param`."""
    return f.metadata["spec"]


_TYPE_WORDS = {float: "a number", int: "an integer", str: "a string", bool: "true or false"}


def _fmt(x: float) -> str:
    return f"{x:g}"


def allowed(spec: Spec) -> str:
    """Phrase the accepted values, e.g. ``a number in (0, 0.5)`` or ``one of 'fire', 'kinetic'``."""
    if spec.choices is not None:
        return "one of " + ", ".join(repr(c) for c in spec.choices)
    words = _TYPE_WORDS[spec.type]
    if spec.type in (int, float):
        lo = spec.gt if spec.gt is not None else spec.ge
        hi = spec.lt if spec.lt is not None else spec.le
        if lo is None and hi is None:
            return words
        left = "(" if spec.gt is not None or lo is None else "["
        right = ")" if spec.lt is not None or hi is None else "]"
        lo_s = "-inf" if lo is None else _fmt(lo)
        hi_s = "inf" if hi is None else _fmt(hi)
        return f"{words} in {left}{lo_s}, {hi_s}{right}"
    return words


def check_value(spec: Spec, value: Any) -> Any:
    """Validate ``value`` against ``spec`` and return it coerced (int -> float where a float is
    wanted).

    Raises
    ------
    ValueError
        With a message that states what is allowed.
    """
    want = allowed(spec)
    given = value
    if spec.type is bool:
        if not isinstance(value, bool):
            raise ValueError(f"must be {want}, got {value!r}")
        return value
    if spec.type is str:
        if not isinstance(value, str):
            raise ValueError(f"must be {want}, got {value!r}")
        if spec.choices is not None and value not in spec.choices:
            raise ValueError(f"must be {want}, got {value!r}")
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"must be {want}, got {value!r}")
    if spec.type is int:
        if isinstance(value, float) or abs(value) > MAX_INT:
            raise ValueError(f"must be {want}, got {value!r:.40}")
    else:
        try:
            value = float(value)
        except OverflowError:  # an integer of hundreds of digits
            raise ValueError(
                f"must be {want}, got an integer of {len(str(abs(given)))} digits"
            ) from None
        if not math.isfinite(value) or abs(value) > MAX_MAGNITUDE:
            raise ValueError(
                f"must be {want} (and at most {MAX_MAGNITUDE:g} in magnitude), got {value!r}"
            )
    below = (spec.gt is not None and not value > spec.gt) or (
        spec.ge is not None and not value >= spec.ge
    )
    above = (spec.lt is not None and not value < spec.lt) or (
        spec.le is not None and not value <= spec.le
    )
    if below or above:
        raise ValueError(f"must be {want}, got {given!r}")
    return value


def build(cls: type, values: dict[str, Any]) -> Any:
    """Build dataclass ``cls`` from ``values``, checking every key against its spec.

    Raises
    ------
    KeyError
        For an unknown key (the message lists the known ones).
    ValueError
        ``"<key>: <what is allowed>"`` for a bad value.
    """
    fields = {f.name: f for f in dataclasses.fields(cls) if "spec" in f.metadata}
    kwargs = {}
    for key, value in values.items():
        if key not in fields:
            raise KeyError(key)
        try:
            kwargs[key] = check_value(spec_of(fields[key]), value)
        except ValueError as exc:
            raise ValueError(f"{key}: {exc}") from None
    return cls(**kwargs)


def toml_value(v: Any) -> str:
    """A value as TOML text: booleans, numbers, strings, and (nested) lists of them."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")


def table_lines(name: str, obj: Any, extra: dict[str, Any] | None = None) -> list[str]:
    """A dataclass of specs as a TOML table: ``[name]``, the ``extra`` keys first, then each field
    that is not None (absent optional keys stay absent), and a blank line."""
    lines = [f"[{name}]"]
    for k, v in (extra or {}).items():
        lines.append(f"{k} = {toml_value(v)}")
    for f in dataclasses.fields(obj):
        if "spec" not in f.metadata:
            continue
        v = getattr(obj, f.name)
        if v is None:
            continue
        lines.append(f"{f.name} = {toml_value(v)}")
    return lines + [""]


def known_keys(cls: type) -> list[str]:
    """The keys a dataclass of specs reads."""
    return [f.name for f in dataclasses.fields(cls) if "spec" in f.metadata]
