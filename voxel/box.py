"""A user's own voxel problem: ``[model] problem = "box"`` (docs/problems.md).

A rectangular voxel domain (``shape``, or the voxels inside a closed STL mesh: ``domain``),
with lists of tables for what the built-in problems hard-code::

    [model]
    problem = "box"
    shape = [40, 40, 1]          # voxels (nx, ny, nz); or domain = "part.stl" (then origin)
    l0 = 1e-3                    # m
    symmetry = []                # mirror planes claimed: "x", "y", "z" (checked)
    initial = "solid"            # the design voxels start solid, or "void"

    [[model.support]]            # clamps every node of the region's voxels
    voxels = [[0, 16], [39, 40], [0, 1]]   # half-open voxel index ranges per axis
    fix = "xyz"                  # clamped components
    fixed_solid = true           # its solid voxels are fixed solid (the paper's blocks)

    [[model.load]]               # a force on a set of nodes
    nodes = [[40, 40], [16, 20], [0, 1]]  # inclusive node index ranges per axis
    force = [0.0, -1.0, 0.0]     # N in total at load factor 1
    spread = "tent"              # or "even"
    pad = true                   # the solid voxels touching the loaded nodes are fixed solid

    [[model.void]]               # passive: never material (passive = false: starts void)
    box = [[0.016, 0.040], [0.0, 0.024], [0.0, 0.001]]   # m, voxel centres inside

    [[model.solid]]              # passive: always material (passive = false: starts solid)

A region is exactly one of ``voxels`` (index ranges), ``box`` (model coordinates [m]: the
voxels whose centres lie inside; for loads, the nodes inside), and for loads and supports also
``nodes`` (inclusive node index ranges), ``face`` (``"-x"``, ``"+y"``...: every node of that
face of the box) or ``point`` ([m]: the nearest node).  A support on a voxel region holds every
node of its voxels, on a node region its nodes (a roller on one line of nodes, a symmetry plane
``face = "-x"`` with ``fix = "x"``); on a face, those of its nodes that belong to a solid voxel
(:func:`support_nodes`).  ``spread = "tent"`` weights the nodes of each
axis the region spans 1/2, 1, ..., 1, 1/2 (the consistent nodal loads of a pressure spread
evenly over the region; the built-ins' tent and pads), ``"even"`` gives every node the same
share.  Every error names the table and entry (``[[model.load]] #2``).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .model import (
    AXES,
    DESIGN,
    FIXED_SOLID,
    FIXED_VOID,
    Material,
    VoxelModel,
    mirror_field,
    node_counts,
    voxels_touching,
)
from .problems import pad_weights
from .spec import toml_value

log = logging.getLogger(__name__)

#: Keys of each table (anything else is an error that lists them).
MODEL_KEYS = (
    "problem",
    "shape",
    "domain",
    "origin",
    "l0",
    "symmetry",
    "initial",
    "name",
    "support",
    "load",
    "void",
    "solid",
)
REGION_KEYS = ("voxels", "box")
NODE_REGION_KEYS = ("voxels", "box", "nodes", "face", "point")
SUPPORT_KEYS = NODE_REGION_KEYS + ("fix", "fixed_solid")
#: Region kinds that name nodes, not voxels (a support on them holds those nodes only).
NODE_KINDS = ("nodes", "face", "point")
LOAD_KEYS = NODE_REGION_KEYS + ("force", "spread", "pad")
PASSIVE_KEYS = REGION_KEYS + ("passive",)
#: The largest box a config may state before the size guard looks at it (voxels per side):
#: a guard against a typo (a missing "e-3" on l0 over an STL), not against big models.
MAX_SIDE = 100_000


class BoxError(ValueError):
    """A box problem that cannot be built; the message names the table and entry."""


@dataclass(frozen=True)
class Region:
    """One of the region forms: ``kind`` in ``voxels``, ``box``, ``nodes``, ``face``, ``point``."""

    kind: str
    value: Any


@dataclass(frozen=True)
class Support:
    region: Region
    fix: str = "xyz"
    fixed_solid: bool = False


@dataclass(frozen=True)
class Load:
    region: Region
    force: tuple[float, float, float]
    spread: str = "tent"
    pad: bool = True


@dataclass(frozen=True)
class Passive:
    region: Region
    passive: bool = True


@dataclass(frozen=True)
class _Domain:
    """The keys of a box's ``[model]`` table that are not entries (shared by :class:`BoxParams`
    and the Python builder :class:`Box`)."""

    shape: tuple[int, int, int] | None = None
    domain: str | None = None
    origin: tuple[float, float, float] | None = None
    l0: float = 1e-3
    symmetry: tuple[str, ...] = ()
    initial: str = "solid"
    name: str = "box"


@dataclass(frozen=True)
class BoxParams(_Domain):
    """The parsed ``[model]`` table of ``problem = "box"`` (validated by :func:`parse`)."""

    supports: tuple[Support, ...] = field(default_factory=tuple)
    loads: tuple[Load, ...] = field(default_factory=tuple)
    voids: tuple[Passive, ...] = field(default_factory=tuple)
    solids: tuple[Passive, ...] = field(default_factory=tuple)
    base: str = "."  # folder a relative ``domain`` path is read from (the config's)


# -- parsing ---------------------------------------------------------------------------------
def _num_list(where: str, key: str, v: Any, n: int, kind: type = float) -> tuple:
    if (
        not isinstance(v, (list, tuple))
        or len(v) != n
        or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in v)
    ):
        raise BoxError(f"{where}: {key} must be a list of {n} numbers, got {v!r}")
    if kind is int and any(not float(x).is_integer() for x in v):
        raise BoxError(f"{where}: {key} must be integers, got {v!r}")
    out = tuple(kind(x) for x in v)
    if any(not math.isfinite(x) for x in out):
        raise BoxError(f"{where}: {key} must be finite, got {v!r}")
    return out


def _ranges(where: str, key: str, v: Any, kind: type) -> tuple[tuple, tuple, tuple]:
    if not isinstance(v, (list, tuple)) or len(v) != 3:
        raise BoxError(f"{where}: {key} must be three [low, high] pairs (x, y, z), got {v!r}")
    out = tuple(_num_list(where, f"{key}[{AXES[a]}]", v[a], 2, kind) for a in range(3))
    for a, (lo, hi) in enumerate(out):
        if hi < lo:
            raise BoxError(f"{where}: {key}[{AXES[a]}] = [{lo}, {hi}] is empty (high < low)")
    return out  # type: ignore[return-value]


def _region(where: str, t: dict, allowed: tuple[str, ...]) -> Region:
    given = [k for k in allowed if k in t]
    if len(given) != 1:
        raise BoxError(
            f"{where}: give exactly one region key of {', '.join(allowed)}; got "
            f"{', '.join(given) or 'none'}"
        )
    k = given[0]
    v = t[k]
    if k == "voxels" or k == "nodes":
        return Region(k, _ranges(where, k, v, int))
    if k == "box":
        return Region(k, _ranges(where, k, v, float))
    if k == "face":
        if v not in ("-x", "+x", "-y", "+y", "-z", "+z"):
            raise BoxError(f"{where}: face must be one of -x, +x, -y, +y, -z, +z, got {v!r}")
        return Region(k, v)
    return Region(k, _num_list(where, k, v, 3))


def _check_keys(where: str, t: Any, keys: tuple[str, ...]) -> dict:
    if not isinstance(t, dict):
        raise BoxError(f"{where} must be a table, got {t!r}")
    bad = [k for k in t if k not in keys]
    if bad:
        raise BoxError(f"{where}: unknown key {bad[0]!r}; known keys: {', '.join(keys)}")
    return t


def _bool(where: str, key: str, v: Any) -> bool:
    if not isinstance(v, bool):
        raise BoxError(f"{where}: {key} must be true or false, got {v!r}")
    return v


def _entries(table: dict, key: str) -> list:
    v = table.get(key, [])
    if isinstance(v, dict):
        v = [v]
    if not isinstance(v, list):
        raise BoxError(f"[[model.{key}]] must be an array of tables, got {v!r}")
    return v


def _parse_domain(table: dict[str, Any], kw: dict[str, Any]) -> None:
    """The domain of ``[model]`` into ``kw``: exactly one of ``shape`` (voxels) or ``domain`` (an
    STL file, with its ``origin``)."""
    if ("shape" in table) == ("domain" in table):
        raise BoxError(
            '[model]: give exactly one of shape = [nx, ny, nz] (voxels) or domain = "part.stl"'
        )
    if "shape" in table:
        shape = _num_list("[model]", "shape", table["shape"], 3, int)
        if any(s < 1 or s > MAX_SIDE for s in shape):
            raise BoxError(
                f"[model]: shape must be 1 to {MAX_SIDE} voxels per side, got {list(shape)}"
            )
        kw["shape"] = shape
        if "origin" in table:
            raise BoxError(
                "[model]: origin goes with domain (an STL file); a shape box starts at 0"
            )
    else:
        if not isinstance(table["domain"], str) or not table["domain"].lower().endswith(".stl"):
            raise BoxError(f"[model]: domain must name an .stl file, got {table['domain']!r}")
        kw["domain"] = table["domain"]
        if "origin" in table:
            kw["origin"] = _num_list("[model]", "origin", table["origin"], 3)


def _parse_options(table: dict[str, Any], kw: dict[str, Any]) -> None:
    """The scalar options of ``[model]`` into ``kw``: ``l0``, ``symmetry``, ``initial``,
    ``name``."""
    if "l0" in table:
        l0 = table["l0"]
        if (
            isinstance(l0, bool)
            or not isinstance(l0, (int, float))
            or not (math.isfinite(l0) and l0 > 0)
        ):
            raise BoxError(f"[model]: l0 must be a number > 0 [m], got {l0!r}")
        kw["l0"] = float(l0)
    sym = table.get("symmetry", [])
    if isinstance(sym, str):
        sym = [sym]
    if not isinstance(sym, list) or any(s not in AXES for s in sym) or len(set(sym)) != len(sym):
        raise BoxError(
            '[model]: symmetry must be a list of distinct axes from "x", "y", "z", got '
            f"{table.get('symmetry')!r}"
        )
    kw["symmetry"] = tuple(sym)
    initial = table.get("initial", "solid")
    if initial not in ("solid", "void"):
        raise BoxError(f'[model]: initial must be "solid" or "void", got {initial!r}')
    kw["initial"] = initial
    if "name" in table:
        if not isinstance(table["name"], str):
            raise BoxError(f"[model]: name must be a string, got {table['name']!r}")
        kw["name"] = table["name"]


def _parse_supports(table: dict[str, Any]) -> list[Support]:
    """The ``[[model.support]]`` entries (at least one)."""
    supports = []
    for i, t in enumerate(_entries(table, "support"), 1):
        where = f"[[model.support]] #{i}"
        t = _check_keys(where, t, SUPPORT_KEYS)
        fix = t.get("fix", "xyz")
        if (
            not isinstance(fix, str)
            or not fix
            or any(c not in "xyz" for c in fix)
            or len(set(fix)) != len(fix)
        ):
            raise BoxError(
                f'{where}: fix must name clamped components, e.g. "xyz" or "y", got {fix!r}'
            )
        supports.append(
            Support(
                _region(where, t, NODE_REGION_KEYS),
                "".join(sorted(fix)),
                _bool(where, "fixed_solid", t.get("fixed_solid", False)),
            )
        )
    if not supports:
        raise BoxError("[model]: no [[model.support]]: a model needs supports")
    return supports


def _parse_loads(table: dict[str, Any]) -> list[Load]:
    """The ``[[model.load]]`` entries (at least one)."""
    loads = []
    for i, t in enumerate(_entries(table, "load"), 1):
        where = f"[[model.load]] #{i}"
        t = _check_keys(where, t, LOAD_KEYS)
        if "force" not in t:
            raise BoxError(f"{where}: missing force = [fx, fy, fz] (N, the total at load factor 1)")
        force = _num_list(where, "force", t["force"], 3)
        if not any(force):
            raise BoxError(f"{where}: force is zero")
        spread = t.get("spread", "tent")
        if spread not in ("tent", "even"):
            raise BoxError(f'{where}: spread must be "tent" or "even", got {spread!r}')
        loads.append(
            Load(
                _region(where, t, NODE_REGION_KEYS),
                force,
                spread,
                _bool(where, "pad", t.get("pad", True)),
            )
        )
    if not loads:
        raise BoxError("[model]: no [[model.load]]: a model needs a load")
    return loads


def _parse_passive(table: dict[str, Any]) -> dict[str, tuple[Passive, ...]]:
    """The ``[[model.void]]`` and ``[[model.solid]]`` entries, by key."""
    passive = {}
    for key in ("void", "solid"):
        out = []
        for i, t in enumerate(_entries(table, key), 1):
            where = f"[[model.{key}]] #{i}"
            t = _check_keys(where, t, PASSIVE_KEYS)
            out.append(
                Passive(
                    _region(where, t, REGION_KEYS), _bool(where, "passive", t.get("passive", True))
                )
            )
        passive[key] = tuple(out)
    return passive


def parse(table: dict[str, Any], base: str = ".") -> BoxParams:
    """Validate the ``[model]`` table of a box problem (without ``problem``).

    Raises
    ------
    BoxError
        Naming the key, or the table and entry (``[[model.load]] #2: ...``).
    """
    table = _check_keys("[model]", dict(table, problem="box"), MODEL_KEYS)
    kw: dict[str, Any] = {"base": base}
    _parse_domain(table, kw)
    _parse_options(table, kw)
    supports = _parse_supports(table)
    loads = _parse_loads(table)
    passive = _parse_passive(table)
    return BoxParams(
        supports=tuple(supports),
        loads=tuple(loads),
        voids=passive["void"],
        solids=passive["solid"],
        **kw,
    )


# -- to TOML (config.resolved.toml) ------------------------------------------------------------
def dumps(p: BoxParams) -> list[str]:
    """The ``[model]`` table and its arrays of tables, as TOML lines (read back by
    :func:`parse`)."""
    lines = ["[model]", 'problem = "box"']
    if p.shape is not None:
        lines.append(f"shape = {toml_value(list(p.shape))}")
    else:
        # absolute: the resolved copy lives in the run folder
        lines.append(f"domain = {toml_value(str(_stl_path(p).resolve()))}")
        if p.origin is not None:
            lines.append(f"origin = {toml_value(list(p.origin))}")
    lines += [
        f"l0 = {p.l0!r}",
        f"symmetry = {toml_value(list(p.symmetry))}",
        f"initial = {toml_value(p.initial)}",
        f"name = {toml_value(p.name)}",
        "",
    ]

    def region(r: Region) -> str:
        v = [list(x) for x in r.value] if r.kind in ("voxels", "box", "nodes") else r.value
        return f"{r.kind} = {toml_value(v)}"

    for s in p.supports:
        lines += [
            "[[model.support]]",
            region(s.region),
            f"fix = {toml_value(s.fix)}",
            f"fixed_solid = {toml_value(s.fixed_solid)}",
            "",
        ]
    for ld in p.loads:
        lines += [
            "[[model.load]]",
            region(ld.region),
            f"force = {toml_value(list(ld.force))}",
            f"spread = {toml_value(ld.spread)}",
            f"pad = {toml_value(ld.pad)}",
            "",
        ]
    for key, entries in (("void", p.voids), ("solid", p.solids)):
        for e in entries:
            lines += [
                f"[[model.{key}]]",
                region(e.region),
                f"passive = {toml_value(e.passive)}",
                "",
            ]
    return lines


# -- building ----------------------------------------------------------------------------------
def domain_shape(p: BoxParams) -> tuple[int, int, int]:
    """The voxel box of ``p`` (for an STL domain: from the mesh's bounds, without voxelising)."""
    if p.shape is not None:
        return p.shape
    from .stl import read_stl

    tri = read_stl(_stl_path(p))
    lo, hi = tri.reshape(-1, 3).min(axis=0), tri.reshape(-1, 3).max(axis=0)
    origin = np.array(p.origin) if p.origin is not None else lo
    # 1e-6 voxel: an STL stores float32 coordinates (7 digits), so a 12 mm side reads 12.0000001 mm
    shape = tuple(int(max(1, math.ceil((hi[a] - origin[a]) / p.l0 - 1e-6))) for a in range(3))
    if any(s > MAX_SIDE for s in shape):
        raise BoxError(
            f"[model]: domain {p.domain} at l0 = {p.l0} m is {list(shape)} voxels: check l0 (in "
            "metres) and the STL's unit"
        )
    return shape  # type: ignore[return-value]


def _stl_path(p: BoxParams) -> Path:
    path = Path(p.domain)  # type: ignore[arg-type]
    return path if path.is_absolute() else Path(p.base) / path


def _axis_index(lo: float, hi: float, n: int, l0: float, origin: float) -> np.ndarray:
    """Indices ``i`` in 0..n-1 whose coordinate ``origin + l0 i`` (nodes) lies in [lo, hi]."""
    x = origin + l0 * np.arange(n)
    # an STL domain's origin (its lowest corner) carries float32 rounding, 6e-8 of the
    # coordinate: 2e-7 of it plus 1e-6 voxel for the arithmetic
    tol = 1e-6 * l0 + 2e-7 * max(abs(origin), abs(origin + l0 * n))
    return np.flatnonzero((x >= lo - tol) & (x <= hi + tol))


def _check_voxel_ranges(where: str, r: Region, shape: tuple[int, int, int]) -> None:
    """A ``voxels`` region: half-open ranges inside the domain, none empty."""
    for a, (lo, hi) in enumerate(r.value):
        if lo < 0 or hi > shape[a] or lo == hi:
            raise BoxError(
                f"{where}: voxels[{AXES[a]}] = [{lo}, {hi}] is "
                f"{'empty' if lo == hi else 'outside'} the domain's 0..{shape[a]} (half-open "
                "voxel ranges)"
            )


def _box_index(
    where: str,
    r: Region,
    counts: tuple[int, ...],
    l0: float,
    start: np.ndarray,
    what: str,
    origin: np.ndarray,
    shape: tuple[int, int, int],
) -> list[np.ndarray]:
    """A ``box`` region: per axis, the indices of the points ``start + l0 i`` (voxel centres or
    nodes, ``counts`` of them) inside it; an axis with none is an error."""
    idx = [_axis_index(lo, hi, counts[a], l0, start[a]) for a, (lo, hi) in enumerate(r.value)]
    for a, ix in enumerate(idx):
        if not len(ix):
            lo, hi = r.value[a]
            raise BoxError(
                f"{where}: box[{AXES[a]}] = [{lo:g}, {hi:g}] m holds no {what} of the domain "
                f"({origin[a]:g} to {origin[a] + shape[a] * l0:g} m)"
            )
    return idx


def _voxel_mask(
    where: str, r: Region, shape: tuple[int, int, int], l0: float, origin: np.ndarray
) -> np.ndarray:
    mask = np.zeros(shape, dtype=bool)
    if r.kind == "voxels":
        _check_voxel_ranges(where, r, shape)
        (x0, x1), (y0, y1), (z0, z1) = r.value
        mask[x0:x1, y0:y1, z0:z1] = True
        return mask
    mask[
        np.ix_(*_box_index(where, r, shape, l0, origin + 0.5 * l0, "voxel centre", origin, shape))
    ] = True
    return mask


def _node_weights(
    where: str, r: Region, shape: tuple[int, int, int], l0: float, origin: np.ndarray, spread: str
) -> np.ndarray:
    """Per-node weights (sum 1) of a load region, shape (nx+1, ny+1, nz+1)."""
    nshape = tuple(s + 1 for s in shape)
    if r.kind == "voxels":  # the nodes of those voxels
        _check_voxel_ranges(where, r, shape)
        idx = [np.arange(lo, hi + 1) for lo, hi in r.value]
    elif r.kind == "nodes":
        for a, (lo, hi) in enumerate(r.value):
            if lo < 0 or hi > shape[a]:
                raise BoxError(
                    f"{where}: nodes[{AXES[a]}] = [{lo}, {hi}] is outside the domain's nodes "
                    f"0..{shape[a]} (inclusive node ranges)"
                )
        idx = [np.arange(lo, hi + 1) for lo, hi in r.value]
    elif r.kind == "box":
        idx = _box_index(where, r, nshape, l0, origin, "node", origin, shape)
    elif r.kind == "face":
        a = AXES.index(r.value[1])
        idx = [np.arange(n) for n in nshape]
        idx[a] = np.array([0 if r.value[0] == "-" else shape[a]])
    else:  # point
        idx = []
        for a in range(3):
            d = float(r.value[a]) - float(origin[a])
            # far outside: no overflow
            i = int(round(d / l0)) if abs(d) < 10 * MAX_SIDE * l0 else -1
            if not 0 <= i <= shape[a]:
                raise BoxError(
                    f"{where}: point {AXES[a]} = {r.value[a]:g} m is outside the domain "
                    f"({origin[a]:g} to {origin[a] + shape[a] * l0:g} m)"
                )
            idx.append(np.array([i]))
    out = np.zeros(nshape)
    if spread == "even":
        out[np.ix_(*idx)] = 1.0 / math.prod(len(ix) for ix in idx)
        return out
    # the built-ins' pad weights
    per_axis = [pad_weights(len(ix) - 1) if len(ix) > 1 else np.ones(1) for ix in idx]
    out[np.ix_(*idx)] = np.einsum("i,j,k->ijk", *per_axis)
    return out


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal up to rounding (sums of overlapping loads differ in the last bits when mirrored)."""
    scale = max(float(np.abs(a).max(initial=0.0)), float(np.abs(b).max(initial=0.0)), 1e-300)
    return bool(np.allclose(a, b, rtol=0.0, atol=1e-12 * scale))


def _first_asymmetric(
    fields: list[np.ndarray], axes: tuple[str, ...], vector: bool
) -> tuple[int, str] | None:
    """The first entry whose mirror image no entry (itself included) reproduces, and the axis
    (None: the entries are symmetric as a whole)."""
    if not fields:
        return None
    for ax_name in axes:
        ax = AXES.index(ax_name)
        total = sum(fields)
        if _same(mirror_field(total, ax, vector), total):
            continue
        for i, f in enumerate(fields):
            m = mirror_field(f, ax, vector)
            if not any(_same(m, g) for g in fields):
                return i, ax_name
    return None


def _domain_inside(
    p: BoxParams, shape: tuple[int, int, int], l0: float
) -> tuple[np.ndarray, np.ndarray]:
    """The domain's origin ``(3,)`` [m] and its voxels ``(nx, ny, nz)`` bool: the whole box for a
    shape, the voxels whose centres lie inside the STL mesh for a domain."""
    if p.shape is not None:
        origin = np.zeros(3) if p.origin is None else np.array(p.origin)
        inside = np.ones(shape, dtype=bool)
        stl_note = ""  # noqa: F841
    else:
        from .stl import read_stl, voxelize

        tri = read_stl(_stl_path(p))
        origin = np.array(p.origin) if p.origin is not None else tri.reshape(-1, 3).min(axis=0)
        try:
            inside, vol_mesh = voxelize(tri, shape, l0, origin)
        except ValueError as exc:
            raise BoxError(f"[model]: domain {p.domain}: {exc}") from None
        if not inside.any():
            raise BoxError(
                f"[model]: domain {p.domain} has no voxel centre inside it at l0 = {l0} m"
            )
        vol_vox = float(inside.sum()) * l0**3
        stl_note = (
            f"{int(inside.sum())} voxels inside {p.domain} (volume {vol_vox:.4g} m^3, the mesh's "
            f"{vol_mesh:.4g} m^3: {100 * (vol_vox / vol_mesh - 1):+.2f} %)"
        )
        log.info("%s: %s", p.name, stl_note)
    return origin, inside


def _passive_masks(
    p: BoxParams,
    shape: tuple[int, int, int],
    l0: float,
    origin: np.ndarray,
    inside: np.ndarray,
    kind: np.ndarray,
    solid: np.ndarray,
) -> dict[str, list[np.ndarray]]:
    """The void and solid regions' voxel masks ``(nx, ny, nz)`` bool, by key; each is cut from
    or added to ``solid`` and, where passive, fixed in ``kind`` (both in place)."""
    masks: dict[str, list[np.ndarray]] = {"void": [], "solid": []}
    for key, entries in (("void", p.voids), ("solid", p.solids)):
        for i, e in enumerate(entries, 1):
            where = f"[[model.{key}]] #{i}"
            m = _voxel_mask(where, e.region, shape, l0, origin) & inside
            if not m.any():
                raise BoxError(f"{where}: its region holds no voxel of the domain")
            masks[key].append(m)
            if key == "void":
                solid &= ~m
                if e.passive:
                    kind[m] = FIXED_VOID
            else:
                solid |= m
                if e.passive:
                    kind[m] = FIXED_SOLID
    return masks


def _support_fields(
    p: BoxParams,
    shape: tuple[int, int, int],
    l0: float,
    origin: np.ndarray,
    solid: np.ndarray,
    kind: np.ndarray,
) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
    """The clamped components ``(nx+1, ny+1, nz+1, 3)`` bool, each support's own (int8, for the
    symmetry check) and the nodes of solid voxels ``(nx+1, ny+1, nz+1)`` bool; a support's
    ``fixed_solid`` voxels are fixed in ``kind`` (in place)."""
    nshape = tuple(s + 1 for s in shape)
    fixed = np.zeros(nshape + (3,), dtype=bool)
    sup_fields = []
    fixed_solid = np.zeros(shape, dtype=bool)
    solid_nodes = node_counts(solid) > 0
    for i, s in enumerate(p.supports, 1):
        where = f"[[model.support]] #{i}"
        nodes, m = support_nodes(where, s, shape, l0, origin, solid_nodes)
        if not (m & solid).any():
            raise BoxError(f"{where}: its region touches no solid voxel")
        f = np.zeros(nshape + (3,), dtype=bool)
        for comp in s.fix:
            f[..., AXES.index(comp)] = nodes
        fixed |= f
        sup_fields.append(f.astype(np.int8))
        if s.fixed_solid:
            fixed_solid |= m & solid
    kind[fixed_solid] = FIXED_SOLID
    return fixed, sup_fields, solid_nodes


def _load_fields(
    p: BoxParams,
    shape: tuple[int, int, int],
    l0: float,
    origin: np.ndarray,
    solid: np.ndarray,
    solid_nodes: np.ndarray,
    kind: np.ndarray,
) -> tuple[np.ndarray, list[np.ndarray]]:
    """The nodal forces at load factor 1 ``(nx+1, ny+1, nz+1, 3)`` [N] and each load's own; a
    padded load's voxels are fixed solid in ``kind`` (in place)."""
    nshape = tuple(s + 1 for s in shape)
    loads = np.zeros(nshape + (3,))
    load_fields = []
    for i, ld in enumerate(p.loads, 1):
        where = f"[[model.load]] #{i}"
        w = _node_weights(where, ld.region, shape, l0, origin, ld.spread)
        on = w > 0
        if not (on & solid_nodes).any():
            raise BoxError(f"{where}: it loads no node of a solid voxel")
        if (on & ~solid_nodes).any():
            raise BoxError(
                f"{where}: {int((on & ~solid_nodes).sum())} of its {int(on.sum())} nodes belong "
                "to no solid voxel (a load there acts on nothing)"
            )
        f = w[..., None] * np.asarray(ld.force)
        loads += f
        load_fields.append(f)
        if ld.pad:
            kind[voxels_touching(on) & solid] = FIXED_SOLID
    return loads, load_fields


def _check_symmetry(
    p: BoxParams,
    inside: np.ndarray,
    sup_fields: list[np.ndarray],
    load_fields: list[np.ndarray],
    masks: dict[str, list[np.ndarray]],
) -> None:
    """Every axis that ``symmetry`` lists mirrors the supports, loads, regions and domain."""
    # symmetry: the first entry that breaks it, by category
    for what, fields, vec in (
        ("support", sup_fields, False),
        ("load", load_fields, True),
        ("void", [m.astype(np.int8) for m in masks["void"]], False),
        ("solid", [m.astype(np.int8) for m in masks["solid"]], False),
    ):
        bad = _first_asymmetric(fields, p.symmetry, vec)
        if bad is not None:
            i, ax = bad
            raise BoxError(
                f"[[model.{what}]] #{i + 1}: not mirror-symmetric about the {ax} mid-plane, and "
                f"no other entry mirrors it, but symmetry lists {ax!r}"
            )
    for ax_name in p.symmetry:
        ax = AXES.index(ax_name)
        if not np.array_equal(mirror_field(inside, ax, False), inside):
            hint = (
                " (its voxel box is rounded up from the mesh's lowest corner: an origin that "
                "centres the part may restore it)"
                if p.domain
                else ""
            )
            raise BoxError(
                f"[model]: the domain {p.domain or ''} is not mirror-symmetric about the "
                f"{ax_name} mid-plane, but symmetry lists {ax_name!r}{hint}"
            )


def build(p: BoxParams, material: Material) -> VoxelModel:
    """The :class:`VoxelModel` of a box problem, after every check of its parameters.

    Raises
    ------
    BoxError
        A region outside the domain or empty, a support on no solid voxel, a load on no solid
        node, a claimed symmetry that the supports, loads or regions break, a model whose
        supports leave a part free to move (a mechanism).
    """
    shape = domain_shape(p)
    l0 = p.l0
    origin, inside = _domain_inside(p, shape, l0)
    kind = np.where(inside, DESIGN, FIXED_VOID).astype(np.int8)
    solid = inside.copy() if p.initial == "solid" else np.zeros(shape, dtype=bool)
    masks = _passive_masks(p, shape, l0, origin, inside, kind, solid)
    fixed, sup_fields, solid_nodes = _support_fields(p, shape, l0, origin, solid, kind)
    loads, load_fields = _load_fields(p, shape, l0, origin, solid, solid_nodes, kind)
    _check_symmetry(p, inside, sup_fields, load_fields, masks)
    try:
        model = VoxelModel(
            solid=solid,
            kind=kind,
            l0=l0,
            material=material,
            fixed=fixed,
            loads=loads,
            symmetry=p.symmetry,
            name=p.name,
        )
    except ValueError as exc:
        raise BoxError(f"[model]: {exc}") from None
    _check_held(model)
    return model


def support_nodes(
    where: str,
    s: Support,
    shape: tuple[int, int, int],
    l0: float,
    origin: np.ndarray,
    solid_nodes: np.ndarray,
    check: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """The nodes a support holds (bool, shape (nx+1, ny+1, nz+1)) and the voxels it touches (bool,
    shape (nx, ny, nz): those ``fixed_solid`` makes fixed solid).

    A voxel region (``voxels``, ``box``) holds every node of its voxels.  A node region holds its
    nodes: ``nodes`` and ``point`` exactly those, each of which must belong to a solid voxel (as for
    a load: a support there would hold nothing); ``face`` the face's nodes that belong to a solid
    voxel (a face of the box may cross voids or, on an STL domain, lie partly outside it), of which
    there must be one.  ``solid_nodes``: the nodes of solid voxels, bool (nx+1, ny+1, nz+1);
    ``check`` False skips the errors (``show``'s rows of a model with a design applied).

    Raises
    ------
    BoxError
        A region outside the domain, a node region on void nodes, a face with no solid node.
    """
    if s.region.kind not in NODE_KINDS:
        m = _voxel_mask(where, s.region, shape, l0, origin)
        return node_counts(m) > 0, m
    nodes = _node_weights(where, s.region, shape, l0, origin, "even") > 0
    if s.region.kind == "face":
        nodes &= solid_nodes
        if check and not nodes.any():
            raise BoxError(f"{where}: face {s.region.value} has no node of a solid voxel")
    elif check and (nodes & ~solid_nodes).any():
        n_off = int((nodes & ~solid_nodes).sum())
        raise BoxError(
            f"{where}: {n_off} of its {int(nodes.sum())} nodes belong to no solid voxel (a "
            "support there holds nothing)"
        )
    return nodes, voxels_touching(nodes)


def _region_text(r: Region) -> str:
    if r.kind in ("voxels", "nodes"):
        return f"{r.kind} " + " ".join(
            f"{AXES[a]} {lo}..{hi - 1 if r.kind == 'voxels' else hi}"
            for a, (lo, hi) in enumerate(r.value)
        )
    if r.kind == "box":
        return "box " + " ".join(
            f"{AXES[a]} {1e3 * lo:g}..{1e3 * hi:g} mm" for a, (lo, hi) in enumerate(r.value)
        )
    if r.kind == "face":
        return f"face {r.value}"
    return "point (" + ", ".join(f"{1e3 * v:g}" for v in r.value) + ") mm"


def _count(n: int) -> str:
    return f"{n:,}".replace(",", " ")


def describe(p: BoxParams, model: VoxelModel) -> list[tuple[str, str]]:
    """``show``'s rows for the resolved supports, loads and passive regions of a box problem."""
    shape = model.shape
    origin = (
        np.zeros(3)
        if p.shape is not None
        else (np.array(p.origin) if p.origin is not None else _stl_origin(p))
    )
    rows = []
    rep = domain_report(p)
    if rep:
        rows.append(("domain", rep))
    solid_nodes = node_counts(model.solid) > 0
    for i, s in enumerate(p.supports, 1):
        nodes, m = support_nodes("", s, shape, p.l0, origin, solid_nodes, check=False)
        # the nodes counted as the summary's "clamped components" counts them: those of solid voxels
        held, region = int((nodes & solid_nodes).sum()), int(nodes.sum())
        where = f"{_count(held)} nodes" + (
            f" (of {_count(region)} in its region; the rest touch no solid voxel)"
            if held != region
            else ""
        )
        rows.append(
            (
                f"support #{i}",
                f"{_region_text(s.region)}: fixes {s.fix} on {where}"
                + (f", {int((m & model.solid).sum())} voxels fixed solid" if s.fixed_solid else ""),
            )
        )
    for i, ld in enumerate(p.loads, 1):
        w = _node_weights("", ld.region, shape, p.l0, origin, ld.spread)
        f = ", ".join(f"{v:g}" for v in ld.force)
        rows.append(
            (
                f"load #{i}",
                f"{_region_text(ld.region)}: ({f}) N on {int((w > 0).sum())} nodes, {ld.spread}"
                + (", padded" if ld.pad else ""),
            )
        )
    for key, entries in (("void", p.voids), ("solid", p.solids)):
        for i, e in enumerate(entries, 1):
            m = _voxel_mask("", e.region, shape, p.l0, origin)
            rows.append(
                (
                    f"{key} #{i}",
                    f"{_region_text(e.region)}: {int(m.sum())} voxels, "
                    f"{'passive' if e.passive else 'initial ' + key + ', designable'}",
                )
            )
    if len(rows) > 24:  # the arch's 44 column tables: the first and a count
        rows = rows[:20] + [("...", f"{len(rows) - 20} more entries")]
    return rows


def frame_origin(p: BoxParams) -> np.ndarray:
    """Where the model's node (0, 0, 0) lies in the frame the box is written in [m], (3,): its
    ``origin``, else the STL domain's lowest corner, else zero (``[optimizer] initial`` reads an
    STL start in this frame)."""
    if p.origin is not None:
        return np.array(p.origin, dtype=np.float64)
    return np.zeros(3) if p.shape is not None else _stl_origin(p)


def _stl_origin(p: BoxParams) -> np.ndarray:
    from .stl import read_stl

    return read_stl(_stl_path(p)).reshape(-1, 3).min(axis=0)


def domain_report(p: BoxParams) -> str:
    """For an STL domain: its voxel count and the volume error against the mesh ("" for a shape
    box)."""
    if p.shape is not None:
        return ""
    from .stl import read_stl, voxelize

    tri = read_stl(_stl_path(p))
    origin = np.array(p.origin) if p.origin is not None else tri.reshape(-1, 3).min(axis=0)
    inside, vol_mesh = voxelize(tri, domain_shape(p), p.l0, origin)
    vol_vox = float(inside.sum()) * p.l0**3
    return (
        f"{int(inside.sum())} voxels inside {p.domain}: {vol_vox:.4g} m^3 against the mesh's "
        f"{vol_mesh:.4g} m^3 ({100 * (vol_vox / vol_mesh - 1):+.2f} %)"
    )


def _check_held(model: VoxelModel) -> None:
    from .topology import parts

    pt = parts(model)
    free = model.solid & ~pt.held_voxels()
    if free.any():
        x, y, z = (int(v) for v in np.argwhere(free)[0])
        n = int(free.sum())
        raise BoxError(
            f"[model]: the supports leave rigid-body freedom: {n} solid voxels (e.g. voxel ({x}, "
            f"{y}, {z})) form parts that can move; add or extend a [[model.support]] (fix more "
            "components)"
        )


# -- the same problem from Python ----------------------------------------------------------------
@dataclass(frozen=True)
class Box(_Domain):
    """A box problem written in Python: the ``[model] problem = "box"`` table, entry by entry.

    Immutable: each method returns a new :class:`Box` with one more entry, so a base problem
    can be shared and varied.  The keys are the TOML's (docs/problems.md), and so are the
    checks: :meth:`params` and :meth:`build` run :func:`parse` and :func:`build`, and their
    errors name the call (``Box.support() #2: point x = 0.07 m is outside the domain``).

    Parameters
    ----------
    shape : (nx, ny, nz), optional
        Voxels per axis; or ``domain``, an STL file (then ``origin`` [m]).
    l0 : float
        Voxel edge [m].
    symmetry : tuple of str
        Mirror planes claimed (``"x"``, ``"y"``, ``"z"``: the box's mid-planes; checked).
    initial : {"solid", "void"}
        How the design voxels start.
    name : str
        The model's name in reports.

    Examples
    --------
    >>> mbb = (Box(shape=(60, 20, 1), name="MBB half-beam")
    ...        .support(face="-x", fix="x")
    ...        .support(nodes=[[60, 60], [0, 0], [0, 1]], fix="y")
    ...        .support(voxels=[[0, 60], [0, 20], [0, 1]], fix="z")
    ...        .load(nodes=[[0, 0], [20, 20], [0, 1]], force=(0.0, -1.0, 0.0)))
    >>> mbb.build().shape
    (60, 20, 1)
    """

    entries: tuple[tuple[str, tuple[tuple[str, Any], ...]], ...] = ()

    def _with(self, key: str, values: dict[str, Any]) -> Box:
        return dataclasses.replace(self, entries=self.entries + ((key, tuple(values.items())),))

    def support(self, *, fix: str = "xyz", fixed_solid: bool = False, **region: Any) -> Box:
        """A support: ``fix`` components held on one region (``voxels``, ``box``, ``nodes``,
        ``face`` or ``point``, as ``[[model.support]]``)."""
        return self._with("support", region | {"fix": fix, "fixed_solid": fixed_solid})

    def load(
        self,
        *,
        force: tuple[float, float, float],
        spread: str = "tent",
        pad: bool = True,
        **region: Any,
    ) -> Box:
        """A load: ``force`` [N] in total at load factor 1 on one region (as ``[[model.load]]``)."""
        return self._with("load", region | {"force": list(force), "spread": spread, "pad": pad})

    def void(self, *, passive: bool = True, **region: Any) -> Box:
        """A region that is never material (``passive = False``: starts void), as
        ``[[model.void]]``."""
        return self._with("void", region | {"passive": passive})

    def solid(self, *, passive: bool = True, **region: Any) -> Box:
        """A region that is always material (``passive = False``: starts solid), as
        ``[[model.solid]]``."""
        return self._with("solid", region | {"passive": passive})

    def table(self) -> dict[str, Any]:
        """The ``[model]`` table this box is, as TOML would read it (``problem`` included)."""
        t: dict[str, Any] = {
            "problem": "box",
            "l0": self.l0,
            "symmetry": list(self.symmetry),
            "initial": self.initial,
            "name": self.name,
        }
        for key in ("shape", "domain", "origin"):
            v = getattr(self, key)
            if v is not None:
                t[key] = list(v) if isinstance(v, (tuple, list)) else v
        for key, values in self.entries:
            t.setdefault(key, []).append(
                {k: (list(v) if isinstance(v, tuple) else v) for k, v in values}
            )
        return t

    def params(self, base: str = ".") -> BoxParams:
        """The validated parameters (``base``: the folder a relative ``domain`` is read from).

        Raises
        ------
        BoxError
            Naming the call at fault.
        """
        table = self.table()
        table.pop("problem")
        try:
            return parse(table, base)
        except BoxError as exc:
            raise BoxError(_api_where(str(exc))) from None

    def build(self, material: Material | None = None) -> VoxelModel:
        """The :class:`VoxelModel` (``material`` default: the paper's steel), after every check.

        Raises
        ------
        BoxError
            Naming the call at fault.
        """
        from .model import STEEL

        try:
            return build(self.params(), STEEL if material is None else material)
        except BoxError as exc:
            raise BoxError(_api_where(str(exc))) from None


def _api_where(msg: str) -> str:
    """A box error as the Python calls name it: ``[[model.load]] #2`` -> ``Box.load() #2``,
    ``[model]`` -> ``Box(...)``."""
    import re

    msg = re.sub(r"\[\[model\.(\w+)\]\] #(\d+)", r"Box.\1() #\2", msg)
    msg = re.sub(r"\[\[model\.(\w+)\]\]", r"Box.\1()", msg)
    return msg.replace("[model]:", "Box(...):")


#: Its section of docs/config.md (the keys and checks are in docs/problems.md).
REFERENCE = (
    "A user's own voxel problem: a domain (`shape` or an STL `domain`), `[[model.support]]`,\n"
    "`[[model.load]]`, `[[model.void]]` and `[[model.solid]]` tables, `symmetry`. Its keys\n"
    "and checks are in [problems.md](problems.md)."
)

__all__ = [
    "Box",
    "BoxError",
    "BoxParams",
    "build",
    "describe",
    "domain_report",
    "domain_shape",
    "dumps",
    "parse",
]
