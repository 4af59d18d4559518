"""Reading files from strangers: every file the tool reads goes through these readers.

A file handed to the tool (a configuration, a sweep file, an STL domain, a design ``.npz`` or
``.vtu``, a checkpoint, ``history.csv``, a point's ``failed.json``, a report's
``results.json``, a certificate) may be damaged or made to hurt.  Each reader here

* checks the kind and size of the file before reading it: a regular file (not a device, a
  FIFO or a folder), at most a size bound;
* for an archive (``.npz``) reads every member's declared shape and dtype from its header
  before any data, refuses object and structured dtypes and a declared size above the memory
  at hand, and bounds what is decompressed by what is declared (a zip member is never read
  past its declared size);
* for a ``.vtu``, adds up the decompressed sizes its compressed blocks declare, and
  decompresses each block itself to at most its declared size, before meshio (which bounds
  nothing) reads the file;
* parses text with depth limits (TOML and JSON nesting, :data:`MAX_DEPTH`), and refuses NaN and
  infinity in JSON;
* raises one :class:`FileRefused` (a ``ValueError``: the command line prints one ``error:``
  line and exits 2) that names the file and what is wrong with it.

meshio's warnings and prints (an overflow warning on every ASCII STL, its own "Error: Couldn't
read file" line, an exit on XML it cannot parse) are caught inside the readers.

The schema of each kind of file (a design's keys, dtypes, shapes and values; a checkpoint's
state) is checked by its own module with :func:`require`; this module holds what every kind
shares.
"""

from __future__ import annotations

import base64
import contextlib
import io as _io
import json
import math
import os
import re
import stat
import tomllib
import warnings
import zipfile
import zlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .spec import MAX_MAGNITUDE

#: Largest text file read (configurations, sweep files, JSON, CSV) [bytes].  The committed
#: validation report's ``results.json`` is 134 kB and a 1 000-step ``history.csv`` ~300 kB; a
#: configuration is a few kB.  64 MiB is 200 times the largest and still reads in a second.
MAX_TEXT_BYTES = 64 * 2**20
#: Deepest nesting of tables / arrays (TOML) and objects / arrays (JSON) accepted.  The tool's
#: own files nest at most 6 levels (a report's study data); 64 leaves room and stays far below
#: Python's recursion limit (1 000), which a 100 000-deep document would otherwise hit.
MAX_DEPTH = 64
#: Largest file of the binary kinds (``.npz``, ``.vtu``, ``.stl``) [bytes], before any size
#: the content declares: a checkpoint of a 2e6-voxel model with its parent path holds ~16 node
#: fields of 2.1e6 x 3 float64 (~0.8 GB); 8 GiB leaves room and refuses what no model needs.
MAX_BINARY_BYTES = 8 * 2**30
#: Largest STL file read [bytes]: 50 bytes a triangle in binary, so 2e7 triangles, far more than
#: any voxel model's domain needs (a 1 mm sphere of 0.2 m radius: ~1e6 triangles).
MAX_STL_BYTES = 2**30
#: Largest ``.npy`` header read [bytes] (numpy's ``max_header_size``): the tool's own are 128
#: bytes; numpy refuses above 10 000 by default, 64 KiB still parses in microseconds.
NPY_MAX_HEADER = 2**16


class FileRefused(ValueError):
    """A file that cannot be read as what it was handed in as; the message names the file."""

    def __init__(self, path: str | Path, what: str) -> None:
        super().__init__(f"{path}: {what}")
        self.path = Path(path)


def require(ok: bool, path: str | Path, what: str) -> None:
    """Raise :class:`FileRefused` ``path: what`` unless ``ok``."""
    if not ok:
        raise FileRefused(path, what)


def bytes_text(n: float) -> str:
    """A size in bytes for a message: "3.89 MiB" (binary units; also the size guard's)."""
    for unit, size in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20)):
        if n >= size:
            return f"{n / size:.3g} {unit}"
    return f"{n / 1024:.3g} KiB"


def is_int(v: Any) -> bool:  # noqa: ANN401
    """A JSON integer (not a boolean)."""
    return isinstance(v, int) and not isinstance(v, bool)


def is_number(v: Any, finite: bool = True) -> bool:  # noqa: ANN401
    """A JSON number (not a boolean); finite unless ``finite`` is False."""
    return (
        isinstance(v, (int, float)) and not isinstance(v, bool) and (not finite or math.isfinite(v))
    )


def regular_file(path: str | Path, kind: str, max_bytes: int) -> os.stat_result:
    """The ``stat`` of ``path`` if it is a regular file of at most ``max_bytes``.

    Parameters
    ----------
    path : path
    kind : str
        What the file was handed in as ("configuration file", "design file", ...), for the
        messages.
    max_bytes : int
        The size bound.

    Raises
    ------
    FileRefused
        No such file, not a regular file (a folder, a device such as ``/dev/zero``, a FIFO, a
        socket), unreadable, or larger than ``max_bytes``.
    """
    path = Path(path)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise FileRefused(path, f"no such {kind}") from None
    except OSError as exc:
        raise FileRefused(path, f"cannot read the {kind}: {exc.strerror or exc}") from None
    if stat.S_ISDIR(st.st_mode):
        raise FileRefused(path, f"a folder, not a {kind}")
    if not stat.S_ISREG(st.st_mode):
        what = (
            "a device"
            if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode)
            else ("a FIFO" if stat.S_ISFIFO(st.st_mode) else "a socket or other special file")
        )
        raise FileRefused(path, f"{what}, not a regular file: not read as a {kind}")
    if st.st_size > max_bytes:
        raise FileRefused(
            path,
            f"{bytes_text(st.st_size)}, larger than any {kind} the tool reads "
            f"({bytes_text(max_bytes)})",
        )
    return st


def read_bytes(path: str | Path, kind: str, max_bytes: int = MAX_BINARY_BYTES) -> bytes:
    """The bytes of a regular file of at most ``max_bytes`` (:func:`regular_file`)."""
    st = regular_file(path, kind, max_bytes)
    try:
        with open(path, "rb") as fh:
            # one byte more than the stat said (read(n) allocates n): a file that grew since is
            # still bounded
            data = fh.read(min(st.st_size, max_bytes) + 1)
    except OSError as exc:
        raise FileRefused(path, f"cannot read the {kind}: {exc.strerror or exc}") from None
    require(
        len(data) <= min(st.st_size, max_bytes),
        path,
        f"it grew while being read: not read as a {kind}",
    )
    return data


def read_text(path: str | Path, kind: str, max_bytes: int = MAX_TEXT_BYTES) -> str:
    """The UTF-8 text of a regular file of at most ``max_bytes``."""
    data = read_bytes(path, kind, max_bytes)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise FileRefused(
            path,
            f"not a UTF-8 text file, so not a {kind} (byte {exc.start} is 0x{data[exc.start]:02x})",
        ) from None


def _walk(obj: Any) -> tuple[int, Any]:  # noqa: ANN401
    """The nesting depth of dicts and lists in ``obj`` (0 for a scalar) and its first number that
    is not finite or beyond :data:`MAX_NUMBER` (None if none): one pass, without recursion."""
    deepest, bad, stack = 0, None, [(obj, 1)]
    while stack:
        o, d = stack.pop()
        if isinstance(o, dict):
            deepest = max(deepest, d)
            stack.extend((v, d + 1) for v in o.values())
        elif isinstance(o, (list, tuple)):
            deepest = max(deepest, d)
            stack.extend((v, d + 1) for v in o)
        # NaN fails it too; no float() of a huge int
        elif bad is None and is_number(o, finite=False) and not (abs(o) <= MAX_NUMBER):
            bad = o
    return deepest, bad


def depth(obj: Any) -> int:  # noqa: ANN401
    """Nesting depth of dicts and lists in ``obj`` (0 for a scalar), without recursion."""
    return _walk(obj)[0]


def loads_toml(text: str, source: str | Path, kind: str = "TOML file") -> dict[str, Any]:
    """Parse TOML text with a depth limit; ``source`` names it in the errors.

    Raises
    ------
    FileRefused
        Not valid TOML, or nested deeper than :data:`MAX_DEPTH`.
    """
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise FileRefused(source, f"not valid TOML: {exc}") from None
    except RecursionError:  # tomllib recurses on nested arrays and inline tables
        raise FileRefused(
            source, f"not a {kind}: its tables or arrays nest deeper than Python can parse"
        ) from None
    except ValueError as exc:  # int() of an integer beyond Python's 4 300-digit limit
        raise FileRefused(source, f"not a {kind}: {' '.join(str(exc).split())[:120]}") from None
    require(
        depth(data) <= MAX_DEPTH,
        source,
        f"not a {kind}: its tables or arrays nest deeper than {MAX_DEPTH} levels",
    )
    return data


def read_toml(
    path: str | Path, kind: str = "TOML file", max_bytes: int = MAX_TEXT_BYTES
) -> dict[str, Any]:
    """A TOML file: :func:`read_text` then :func:`loads_toml`."""
    return loads_toml(read_text(path, kind, max_bytes), path, kind)


def _no_constant(name: str) -> None:
    raise ValueError(f"{name} is not a JSON number")


def loads_json(
    text: str, source: str | Path, kind: str = "JSON file", allow_nan: bool = False
) -> Any:  # noqa: ANN401
    """Parse strict JSON (no NaN or infinity, unless ``allow_nan``: the tool's own caches of
    numbers that may be NaN) with a depth limit; ``source`` names it.

    Raises
    ------
    FileRefused
        Not valid JSON, a NaN or infinity, or nested deeper than :data:`MAX_DEPTH`.
    """
    try:
        data = json.loads(text) if allow_nan else json.loads(text, parse_constant=_no_constant)
    except RecursionError:  # json's C scanner recurses once per level and raises this past ~1 000
        raise FileRefused(source, f"not a {kind}: it nests deeper than Python can parse") from None
    except ValueError as exc:  # JSONDecodeError is one; so is int() past 4 300 digits
        raise FileRefused(
            source, f"not a {kind}: not valid JSON ({' '.join(str(exc).split())[:120]})"
        ) from None
    deepest, bad = _walk(data)
    require(deepest <= MAX_DEPTH, source, f"not a {kind}: it nests deeper than {MAX_DEPTH} levels")
    require(
        allow_nan or bad is None,
        source,
        f"not a {kind}: it holds the number {bad!s:.40}, which is not finite or beyond "
        f"{MAX_NUMBER:g}",
    )
    return data


#: The largest magnitude of a number in a JSON file the tool reads: its own hold load factors,
#: energies and seconds (at most ~1e12); 1e400 parses as infinity, a 400-digit integer overflows.
MAX_NUMBER = 1e100


def read_json(
    path: str | Path,
    kind: str = "JSON file",
    max_bytes: int = MAX_TEXT_BYTES,
    allow_nan: bool = False,
) -> Any:  # noqa: ANN401
    """A JSON file: :func:`read_text` then :func:`loads_json`."""
    return loads_json(read_text(path, kind, max_bytes), path, kind, allow_nan)


def json_object(
    path: str | Path, kind: str, max_bytes: int = MAX_TEXT_BYTES, allow_nan: bool = False
) -> dict[str, Any]:
    """A JSON file whose top level is an object."""
    data = read_json(path, kind, max_bytes, allow_nan)
    require(
        isinstance(data, dict),
        path,
        f"not a {kind}: its top level is a {type(data).__name__}, not an object",
    )
    return data


# -- .npz ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Member:
    """What one member of an ``.npz`` must be.

    Attributes
    ----------
    kinds : str
        The dtype kinds allowed (numpy's ``dtype.kind``: ``"b"`` bool, ``"i"``/``"u"``
        integers, ``"f"`` floats, ``"U"`` text).
    ndim : int or None
        The number of dimensions required (None: any).
    shape : tuple of int or None
        The exact shape required (None: any of ``ndim``).
    max_items : int or None
        The most elements accepted (None: the memory at hand bounds it).
    finite : bool
        Floats must be finite.
    too_many : str
        What a member of more than ``max_items`` elements is, for the message (e.g. "another
        grid than the model's").
    """

    kinds: str
    ndim: int | None = None
    shape: tuple[int, ...] | None = None
    max_items: int | None = None
    finite: bool = True
    too_many: str = ""


def available_memory() -> float | None:
    """``MemAvailable`` of ``/proc/meminfo`` [bytes], else the free physical pages, else None
    (also the model size guard's, :func:`numerics.sizing.estimate`)."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return None


def memory_budget() -> int:
    """The most bytes an untrusted file may declare: half the memory available now (8 GiB where
    that is unknown), and half what this process's address-space limit (``ulimit -v``) leaves,
    so that reading it can never take the machine, or the process, down."""
    try:
        import resource
    except ImportError:  # pragma: no cover - not on a POSIX system
        resource = None

    have = available_memory()
    budget = int(0.5 * have) if have else 8 * 2**30
    soft, _ = resource.getrlimit(resource.RLIMIT_AS) if resource is not None else (None, None)
    if resource is not None and soft != resource.RLIM_INFINITY:
        used = 0
        with contextlib.suppress(OSError, ValueError, IndexError):
            with open("/proc/self/status") as fh:
                used = next(
                    int(line.split()[1]) * 1024 for line in fh if line.startswith("VmSize:")
                )
        budget = min(budget, max(int(0.5 * (soft - used)), 0))
    return budget


def _npy_header(fh: Any, name: str, path: Path) -> tuple[tuple[int, ...], bool, np.dtype]:  # noqa: ANN401
    fmt = np.lib.format
    try:
        version = fmt.read_magic(fh)
        if version == (1, 0):
            return fmt.read_array_header_1_0(fh, max_header_size=NPY_MAX_HEADER)
        if version == (2, 0):
            return fmt.read_array_header_2_0(fh, max_header_size=NPY_MAX_HEADER)
    except (
        ValueError,
        EOFError,
        OSError,
        SyntaxError,
        TypeError,
        zipfile.BadZipFile,
        zlib.error,
    ) as exc:
        raise FileRefused(
            path, f"member {name!r} is not a numpy array ({type(exc).__name__}: {exc})"
        ) from None
    raise FileRefused(
        path, f"member {name!r} has a numpy format version {version} the tool does not read"
    )


def _admit(path: Path, what: str, spec: Member, shape: tuple[int, ...], dtype: np.dtype) -> int:
    """Check a ``.npy`` header (``what``: "member 'solid'") against ``spec``; the bytes it
    declares."""
    require(
        not dtype.hasobject and dtype.fields is None and dtype.subdtype is None,
        path,
        f"{what} has a "
        f"{'structured' if dtype.fields else ('sub-array' if dtype.subdtype else 'object')} dtype "
        f"{dtype}; only plain numbers and text are read",
    )
    require(dtype.kind in spec.kinds, path, f"{what} is {dtype}, expected {_kinds(spec.kinds)}")
    require(
        all(isinstance(n, int) and n >= 0 for n in shape),
        path,
        f"{what} has an impossible shape {shape}",
    )
    require(
        spec.ndim is None or len(shape) == spec.ndim,
        path,
        f"{what} has {len(shape)} dimensions {shape}, expected {spec.ndim}",
    )
    require(
        spec.shape is None or tuple(shape) == tuple(spec.shape),
        path,
        f"{what} has shape {tuple(shape)}, expected {tuple(spec.shape or ())}",
    )
    items = math.prod(shape)
    require(
        spec.max_items is None or items <= spec.max_items,
        path,
        f"{what} of shape {tuple(shape)} holds {items} elements, more than the {spec.max_items} "
        "it can have" + (f": {spec.too_many}" if spec.too_many else ""),
    )
    return items * dtype.itemsize


def _read_checked(fh: Any, path: Path, what: str, spec: Member) -> np.ndarray:  # noqa: ANN401
    """The array at ``fh`` (its header admitted already), finite where ``spec`` says so."""
    try:
        a = np.lib.format.read_array(fh, allow_pickle=False, max_header_size=NPY_MAX_HEADER)
    except (zipfile.BadZipFile, zlib.error, OSError, EOFError, ValueError, RuntimeError) as exc:
        raise FileRefused(
            path, f"damaged: {what} does not read ({type(exc).__name__}: {exc})"
        ) from None
    if spec.finite and a.dtype.kind == "f":
        require(bool(np.isfinite(a).all()), path, f"{what} holds NaN or infinite values")
    return a


def _open_zip(path: Path, kind: str) -> zipfile.ZipFile:
    """The ``.npz`` at ``path`` opened as a zip archive (a bare ``.npy`` is refused by name)."""
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as exc:
        what = (
            "a single numpy array (.npy), not an archive of named arrays"
            if _is_npy(path)
            else f"not a zip archive ({exc})"
        )
        raise FileRefused(path, f"not a {kind}: {what}") from None
    return zf


def _npz_names(zf: zipfile.ZipFile, path: Path, kind: str) -> dict[str, zipfile.ZipInfo]:
    """The archive's members by array name: stored or deflated ``.npy`` files, each once."""
    infos = [i for i in zf.infolist() if not i.is_dir()]
    for info in infos:
        # numpy writes stored or deflated members, and zipfile bounds a deflated member's read by
        # what is asked; a bzip2 member is decompressed a whole block at a time, unbounded
        require(
            info.compress_type in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED),
            path,
            f"not a {kind}: member {info.filename!r} is compressed by method "
            f"{info.compress_type}; only stored or deflated members are read",
        )
    names: dict[str, zipfile.ZipInfo] = {}
    for info in infos:
        require(
            info.filename.endswith(".npy"),
            path,
            f"not a {kind}: member {info.filename!r} is not a numpy array",
        )
        key = info.filename[:-4]
        require(key not in names, path, f"not a {kind}: member {key!r} appears twice")
        names[key] = info
    return names


def _npz_specs(
    names: Mapping[str, zipfile.ZipInfo],
    members: Mapping[str, Member],
    optional: Mapping[str, Member],
    other: Member | None,
    path: Path,
    kind: str,
) -> dict[str, Member]:
    """Each member's :class:`Member`: the required ones all there, no unknown one."""
    missing = [k for k in members if k not in names]
    require(not missing, path, f"not a {kind}: no {', '.join(repr(m) for m in missing)} in it")
    specs: dict[str, Member] = {}
    for key in names:
        spec = members.get(key) or optional.get(key) or other
        require(spec is not None, path, f"not a {kind}: an unknown member {key!r}")
        specs[key] = spec  # type: ignore[assignment]
    return specs


def _npz_check_sizes(
    zf: zipfile.ZipFile,
    names: Mapping[str, zipfile.ZipInfo],
    specs: Mapping[str, Member],
    budget: int,
    path: Path,
) -> None:
    """Every member's header against its spec, the declared total against ``budget`` [bytes],
    and each stored size against its header, before any data is read."""
    declared = 0
    for key, info in names.items():
        try:
            with zf.open(info) as fh:
                shape, _, dtype = _npy_header(fh, key, path)
                offset = fh.tell()
        except (
            zipfile.BadZipFile,
            zlib.error,
            OSError,
            EOFError,
            RuntimeError,
            NotImplementedError,
        ) as exc:
            raise FileRefused(
                path, f"damaged: member {key!r} does not read ({type(exc).__name__}: {exc})"
            ) from None
        size = _admit(path, f"member {key!r}", specs[key], shape, dtype)
        declared += size
        require(
            declared <= budget,
            path,
            f"its arrays declare {bytes_text(declared)} or more, above the "
            f"{bytes_text(budget)} the tool may take for one file now",
        )
        # a member is never decompressed past the size in its zip entry: that size must be
        # the header plus the data the header declares, so a bomb cannot hide behind a small
        # header
        require(
            info.file_size == offset + size,
            path,
            f"damaged: member {key!r} stores {info.file_size - offset} bytes of data where "
            f"its header declares {size}",
        )


def read_npz(
    path: str | Path,
    kind: str,
    members: Mapping[str, Member],
    optional: Mapping[str, Member] | None = None,
    other: Member | None = None,
    budget: int | None = None,
) -> dict[str, np.ndarray]:
    """The arrays of an ``.npz``, each checked against its :class:`Member` before its data is read.

    Parameters
    ----------
    path : path
    kind : str
        What the file was handed in as, for the messages ("design file", "checkpoint").
    members : mapping of str to Member
        The members required.
    optional : mapping of str to Member, optional
        Members that may be there.
    other : Member, optional
        What any other member must be; None: no other member is accepted.
    budget : int, optional
        The most bytes all members together may declare (default :func:`memory_budget`).

    Returns
    -------
    dict of str to ndarray
        Every member, read.

    Raises
    ------
    FileRefused
        Not a regular file, not a zip archive, a member missing, unknown or of the wrong dtype,
        shape or size, a declared size above ``budget``, a member whose stored size is not what
        its header declares, damaged data (CRC), non-finite floats.
    """
    path = Path(path)
    optional = dict(optional or {})
    regular_file(path, kind, MAX_BINARY_BYTES)
    budget = memory_budget() if budget is None else budget
    zf = _open_zip(path, kind)
    out: dict[str, np.ndarray] = {}
    with zf:
        names = _npz_names(zf, path, kind)
        specs = _npz_specs(names, members, optional, other, path, kind)
        _npz_check_sizes(zf, names, specs, budget, path)
        for key, info in names.items():
            with zf.open(info) as fh:
                out[key] = _read_checked(fh, path, f"member {key!r}", specs[key])
    return out


def read_npy(path: str | Path, kind: str, spec: Member, budget: int | None = None) -> np.ndarray:
    """One ``.npy`` array, checked against ``spec`` from its header before its data is read
    (what :func:`read_npz` checks for each member; ``budget`` as there).

    Raises
    ------
    FileRefused
        As :func:`read_npz`.
    """
    path = Path(path)
    st = regular_file(path, kind, MAX_BINARY_BYTES)
    budget = memory_budget() if budget is None else budget
    with open(path, "rb") as fh:
        shape, _, dtype = _npy_header(fh, "array", path)
        size = _admit(path, f"the {kind}", spec, shape, dtype)
        require(
            size <= budget,
            path,
            f"the {kind} declares {bytes_text(size)}, above the {bytes_text(budget)} the tool may "
            "take for one file now",
        )
        require(
            st.st_size == fh.tell() + size,
            path,
            f"damaged: it stores {st.st_size - fh.tell()} bytes of data where its header declares "
            f"{size}",
        )
        fh.seek(0)
        return _read_checked(fh, path, f"the {kind}", spec)


def _kinds(kinds: str) -> str:
    names = {"b": "bool", "i": "integers", "u": "unsigned integers", "f": "floats", "U": "text"}
    return " or ".join(names.get(k, k) for k in kinds)


def _is_npy(path: Path) -> bool:
    try:
        with open(path, "rb") as fh:
            return fh.read(6) == b"\x93NUMPY"
    except OSError:
        return False


def scalar(a: np.ndarray, path: str | Path, name: str) -> float:
    """A finite float from a 0-d (or one-element) numeric member."""
    require(
        a.dtype.kind in "biuf" and a.size == 1 and a.ndim <= 1,
        path,
        f"member {name!r} must be one number, got {a.dtype} of shape {a.shape}",
    )
    v = float(a.reshape(()))
    require(math.isfinite(v), path, f"member {name!r} is not finite ({v})")
    return v


def text(a: np.ndarray, path: str | Path, name: str) -> str:
    """The string of a 0-d text member."""
    require(
        a.dtype.kind == "U" and a.ndim == 0,
        path,
        f"member {name!r} must be one string, got {a.dtype} of shape {a.shape}",
    )
    return str(a)


def mask(a: np.ndarray, path: str | Path, name: str) -> np.ndarray:
    """A boolean array from a member that is boolean, or numbers exactly 0 and 1.

    Raises
    ------
    FileRefused
        Any other value (NaN, 7, -3, 0.3; text), naming the first one.
    """
    if a.dtype.kind == "b":
        return np.array(a, dtype=bool)
    require(
        a.dtype.kind in "iuf", path, f"member {name!r} must be boolean (or 0 / 1), got {a.dtype}"
    )
    bad = ~((a == 0) | (a == 1))
    if bad.any():
        where = tuple(int(i) for i in np.argwhere(bad)[0])
        raise FileRefused(
            path,
            f"member {name!r} must be boolean (or 0 / 1); it holds {a[where].item()!r} at {where} "
            f"({int(bad.sum())} such values)",
        )
    return a.astype(bool)


# -- meshio (.vtu, .stl) -----------------------------------------------------------------------
@contextlib.contextmanager
def quiet() -> Iterator[None]:
    """Silence what a reader library prints or warns (meshio): warnings, stdout, stderr, numpy's
    floating-point warnings, and its ``sys.exit`` on a file it cannot parse (made an error)."""
    sink = _io.StringIO()
    with (
        warnings.catch_warnings(),
        np.errstate(all="ignore"),
        contextlib.redirect_stdout(sink),
        contextlib.redirect_stderr(sink),
    ):
        warnings.simplefilter("ignore")
        try:
            yield
        except SystemExit as exc:
            raise RuntimeError(f"the reader gave up ({sink.getvalue().strip() or exc})") from None


_VTU_TYPES = {
    "Float32": 4,
    "Float64": 8,
    "Int8": 1,
    "Int16": 2,
    "Int32": 4,
    "Int64": 8,
    "UInt8": 1,
    "UInt16": 2,
    "UInt32": 4,
    "UInt64": 8,
}


def _vtu_split(raw: bytes, path: str | Path) -> tuple[bytes, bytes | None, bool]:
    """A VTU file's XML without its appended data, the appended data (after its ``_`` marker;
    None without an AppendedData section) and whether that data is raw (not base64)."""
    start = raw.find(b"<AppendedData")
    appended: bytes | None = None
    if start >= 0:
        open_end = raw.find(b">", start)
        stop = raw.find(b"</AppendedData>", open_end)
        require(
            open_end > 0 and stop > 0,
            path,
            "not a VTU file: its AppendedData section is not closed",
        )
        head_xml, appended, tail = raw[: open_end + 1], raw[open_end + 1 : stop], raw[stop:]
        xml_text = head_xml + tail
        encoding = re.search(rb'encoding="([^"]*)"', raw[start:open_end])
        raw_appended = encoding is not None and encoding.group(1) == b"raw"
        body = appended.split(b"_", 1)
        appended = body[1] if len(body) == 2 else b""
        if not raw_appended:
            appended = appended.strip()
    else:
        xml_text, raw_appended = raw, False
    return xml_text, appended, raw_appended


def _vtu_stream(
    da: Any,
    appended: bytes | None,
    raw_appended: bool,
    path: str | Path,  # noqa: ANN401
) -> tuple[bytes, bool] | None:
    """A binary DataArray's stream (from its header on) and whether it is raw; None for an ascii
    array."""
    fmt = da.get("format", "ascii")
    if fmt == "ascii":
        return None
    if fmt == "binary":  # the array's own base64 text
        stream, raw_stream = (da.text or "").strip().encode(), False
    elif fmt == "appended":  # the appended data from the array's offset on, raw or base64
        try:
            offset = int(da.get("offset", "0"))
        except ValueError:
            raise FileRefused(
                path, f"not a VTU file: a DataArray offset {da.get('offset')!r}"
            ) from None
        require(
            appended is not None and 0 <= offset <= len(appended),
            path,
            "not a VTU file: a DataArray points past its appended data",
        )
        stream, raw_stream = appended[offset:], raw_appended
    else:
        raise FileRefused(path, f"not a VTU file: a DataArray of format {fmt!r}")
    return stream, raw_stream


def _vtu_decoded(stream: bytes, raw_stream: bool, start: int, n: int) -> bytes:
    """``n`` bytes of the stream from byte ``start`` of its header (base64: the header and the
    blocks are encoded apart, as VTK and meshio write them; ``start`` is 0 or the header's
    end)."""
    if raw_stream:
        return stream[start : start + n]
    begin = 0 if start == 0 else 4 * math.ceil(start / 3)  # the header's base64 length
    return _b64(stream[begin : begin + 4 * math.ceil(n / 3)])[:n]


def _vtu_check_blocks(
    stream: bytes,
    raw_stream: bool,
    blocks: tuple[int, int, int],
    item: int,
    dt: np.dtype,
    compressor: str,
    n_raw: int,
    path: str | Path,
    name: str,
) -> None:
    """Decompress every block of one array (``stream``: :func:`_vtu_stream`'s; ``blocks``: its
    header's ``n_blocks, block_size, last_block_size``), each to at most its declared size;
    ``n_raw``: the file's bytes."""
    n_blocks, block, last = blocks
    require(
        n_blocks <= n_raw,
        path,
        f"damaged: the compressed array {name!r} declares {n_blocks} blocks",
    )
    n_head = (3 + n_blocks) * item
    header = _vtu_decoded(stream, raw_stream, 0, n_head)
    sizes = np.frombuffer(header, dt)[3:] if len(header) == n_head else np.zeros(0, dt)
    data = (
        _vtu_decoded(stream, raw_stream, n_head, int(sizes.sum()))
        if len(sizes) == n_blocks
        else b""
    )
    require(
        len(sizes) == n_blocks and len(data) >= int(sizes.sum()),
        path,
        f"damaged: the compressed array {name!r} is shorter than its header says",
    )
    at = 0
    for k, size in enumerate(int(x) for x in sizes):
        expect = block if (k < n_blocks - 1 or last == 0) else last
        _bounded_decompress(data[at : at + size], expect, compressor, path, name)
        at += size


def vtu_declared_bytes(raw: bytes, path: str | Path, bound: int | None = None) -> int:
    """The bytes the compressed arrays of a VTU file decompress to, from their block headers
    (VTK's ``[n_blocks, block_size, last_block_size, compressed sizes...]``); 0 for a file
    without a compressor (its arrays are no larger than the file).

    With ``bound``, the declared total must be at most ``bound``, and then every block is
    decompressed here, each to at most its declared size: meshio decompresses blocks without a
    bound, so a block that would expand past what its header says (a lie of 1 000 : 1 fits in
    a few MB) is refused before meshio reads it.

    Raises
    ------
    FileRefused
        Not VTK XML, headers that cannot be read, a total above ``bound``, a block that expands
        past its declared size or does not decompress.
    """
    import xml.etree.ElementTree as ET

    xml_text, appended, raw_appended = _vtu_split(raw, path)
    try:
        root = ET.fromstring(xml_text)
    except ET.ParseError as exc:
        raise FileRefused(path, f"not a VTU file: not well-formed XML ({exc})") from None
    require(
        root.tag == "VTKFile",
        path,
        f"not a VTU file: its root element is <{root.tag}>, not <VTKFile>",
    )
    if root.get("compressor") is None:
        return 0
    header_type = root.get("header_type", "UInt32")
    require(
        header_type in ("UInt32", "UInt64"), path, f"not a VTU file: header_type {header_type!r}"
    )
    item = _VTU_TYPES[header_type]
    order = "<" if root.get("byte_order", "LittleEndian") == "LittleEndian" else ">"
    dt = np.dtype(f"{order}u{item}")
    total = 0
    for da in root.iter("DataArray"):
        found = _vtu_stream(da, appended, raw_appended, path)
        if found is None:
            continue
        stream, raw_stream = found
        name = da.get("Name", "?")
        head = _vtu_decoded(stream, raw_stream, 0, 3 * item)
        require(
            len(head) == 3 * item,
            path,
            f"damaged: the compressed array {name!r} has no block header",
        )
        n_blocks, block, last = (int(v) for v in np.frombuffer(head, dt, count=3))
        total += block * n_blocks if last == 0 else block * max(n_blocks - 1, 0) + last
        if bound is None:
            continue
        require(
            total <= bound,
            path,
            f"its compressed arrays expand to {bytes_text(total)} or more, more than it can hold "
            f"({bytes_text(bound)})",
        )
        _vtu_check_blocks(
            stream,
            raw_stream,
            (n_blocks, block, last),
            item,
            dt,
            root.get("compressor", ""),
            len(raw),
            path,
            name,
        )
    return total


def _bounded_decompress(
    comp: bytes, expect: int, compressor: str, path: str | Path, name: str
) -> None:
    """Decompress one VTU block to at most ``expect`` bytes; refuse it if it holds more."""
    import lzma

    try:
        if compressor == "vtkLZMADataCompressor":
            d = lzma.LZMADecompressor()
            out = d.decompress(comp, max_length=expect)
            more = not d.eof
        else:
            require(
                compressor == "vtkZLibDataCompressor",
                path,
                f"not a VTU file the tool reads: compressor {compressor!r}",
            )
            z = zlib.decompressobj()
            out = z.decompress(comp, expect)
            more = bool(z.unconsumed_tail) or not z.eof
    except (zlib.error, lzma.LZMAError, ValueError) as exc:
        raise FileRefused(
            path, f"damaged: a block of the array {name!r} does not decompress ({exc})"
        ) from None
    require(
        not more and len(out) == expect,
        path,
        f"damaged: a block of the array {name!r} does not expand to the {expect} bytes its header "
        "declares",
    )


def _b64(chunk: bytes) -> bytes:
    try:
        return base64.b64decode(chunk, validate=True)
    except ValueError:  # binascii.Error is one
        return b""


def _admit_mesh_file(path: Path, file_format: str, kind: str, max_expanded: int | None) -> None:
    """The file's size bound and, for a VTU, its start and its arrays' declared expansion."""
    # a file holds its arrays once, base64 (4/3) at most, and some XML: what the arrays may
    # expand to bounds the file too (a sparse 4 GiB file is refused unread); an STL of 2e7
    # triangles is 1 GB
    limit = (
        MAX_STL_BYTES
        if file_format == "stl"
        else (MAX_BINARY_BYTES if max_expanded is None else 2 * max_expanded + 2**20)
    )
    if file_format != "vtu":
        regular_file(path, kind, limit)
    else:
        raw = read_bytes(path, kind, limit)
        require(
            b"<VTKFile" in raw[:4096],
            path,
            f"not a VTU file (no <VTKFile> element at its start), so not a {kind}",
        )
        bound = memory_budget() if max_expanded is None else max_expanded
        vtu_declared_bytes(raw, path, bound)


def _check_mesh(mesh: Any, path: Path, kind: str) -> None:  # noqa: ANN401
    """The mesh's points finite and of a sane magnitude, its cells' nodes inside its points."""
    points = np.asarray(mesh.points)
    require(
        points.ndim == 2 and points.shape[1] in (2, 3) and points.dtype.kind in "iuf",
        path,
        f"not a readable {kind}: points of shape {points.shape}",
    )
    with np.errstate(all="ignore"):
        require(
            bool(np.isfinite(points).all()),
            path,
            f"the {kind} has non-finite coordinates (NaN or infinite)",
        )
        require(
            not points.size or float(np.abs(points).max()) < MAX_MAGNITUDE,
            path,
            f"the {kind} has coordinates of {float(np.abs(points).max()):.3g}, beyond any model",
        )
    for block in mesh.cells:
        c = np.asarray(block.data)
        if c.size:
            require(
                c.dtype.kind in "iu" and int(c.min()) >= 0 and int(c.max()) < len(points),
                path,
                f"damaged: its {block.type} cells refer to nodes outside its {len(points)} points",
            )


def read_meshio(
    path: str | Path, file_format: str, kind: str, max_expanded: int | None = None
) -> Any:  # noqa: ANN401
    """A meshio mesh of a regular file, read quietly (:func:`quiet`), its points finite and its
    cells' node indices inside its points.

    Parameters
    ----------
    path : path
    file_format : str
        ``"vtu"`` or ``"stl"``.
    kind : str
        For the messages.
    max_expanded : int, optional
        ``vtu``: the most bytes its compressed arrays may decompress to
        (:func:`vtu_declared_bytes`; default :func:`memory_budget`).

    Raises
    ------
    FileRefused
        What :func:`regular_file` refuses, a VTU whose arrays expand past ``max_expanded``, a
        file meshio cannot read, non-finite points, cells pointing past the points.
    """
    import meshio

    path = Path(path)
    _admit_mesh_file(path, file_format, kind, max_expanded)
    try:
        with quiet():
            mesh = meshio.read(path, file_format=file_format)
    except MemoryError:
        raise FileRefused(path, f"not a readable {kind}: reading it ran out of memory") from None
    except Exception as exc:  # noqa: BLE001  (meshio raises ReadError, KeyError, ValueError, IndexError, AssertionError... on a bad file)
        raise FileRefused(
            path,
            f"not a readable {kind} ({type(exc).__name__}: "
            f"{' '.join(str(exc).split()) or 'no detail'})",
        ) from None
    _check_mesh(mesh, path, kind)
    return mesh


__all__ = [
    "FileRefused",
    "MAX_BINARY_BYTES",
    "available_memory",
    "bytes_text",
    "is_int",
    "is_number",
    "MAX_DEPTH",
    "MAX_TEXT_BYTES",
    "Member",
    "depth",
    "json_object",
    "loads_json",
    "loads_toml",
    "mask",
    "memory_budget",
    "quiet",
    "read_bytes",
    "read_json",
    "read_meshio",
    "read_npy",
    "read_npz",
    "read_text",
    "read_toml",
    "regular_file",
    "require",
    "scalar",
    "text",
    "vtu_declared_bytes",
]
