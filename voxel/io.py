"""Files: VTU (ParaView) of a model and a solve, PVD series, STL of the solid, npz designs.

Every writer is atomic (write to a temporary file in the same folder, then rename), so a
crash never leaves a half-written file under the final name.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import tempfile
import xml.sax.saxutils as saxutils
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import meshio
import numpy as np
import scipy.sparse
import scipy.sparse.csgraph

from .model import VoxelModel
from .response import Response

log = logging.getLogger(__name__)

_UMASK = os.umask(0)
os.umask(_UMASK)


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    os.chmod(tmp_path, 0o666 & ~_UMASK)  # mkstemp creates 0600; give the file the usual mode
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically (UTF-8)."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def jsonable(obj: Any) -> Any:  # noqa: ANN401
    """``obj`` as strict JSON holds it: numpy arrays and scalars as Python lists and numbers,
    tuples as lists, NaN and infinity as null (strict JSON has neither)."""
    if isinstance(obj, (np.ndarray, np.generic)):
        obj = obj.tolist()
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    return obj


def atomic_write_json(path: str | Path, obj: Any, indent: int = 1) -> None:  # noqa: ANN401
    """Write ``obj`` to ``path`` atomically as strict JSON (:func:`jsonable`)."""
    atomic_write_text(path, json.dumps(jsonable(obj), indent=indent, allow_nan=False))


# -- VTU ----------------------------------------------------------------------------------
def model_mesh(
    model: VoxelModel, response: Response | None = None, solid_only: bool = False
) -> meshio.Mesh:
    """A meshio hexahedron mesh of the voxel box with model and solve fields.

    Parameters
    ----------
    model : VoxelModel
        The model.
    response : Response, optional
        Adds point data ``displacement`` [m] and cell data ``element_energy`` [J].
    solid_only : bool
        Keep only the solid voxels and their nodes (smaller files for design series);
        otherwise every voxel of the box is a cell and ``solid`` tells them apart.

    Returns
    -------
    meshio.Mesh
        Points (N, 3) [m] in node-grid C order (all nodes, or the active ones);
        cell data ``solid`` (uint8, the density 0/1), ``kind`` (int8),
        ``element_energy``; point data ``active`` (uint8), ``fixed`` (uint8, (N, 3)),
        ``load`` [N] at load factor 1 and, with a response, ``displacement``.
    """
    points = model.node_coordinates().reshape(-1, 3)
    cells = model.voxel_nodes()
    cell_keep = np.flatnonzero(model.solid.ravel()) if solid_only else np.arange(model.n_voxels)
    point_data: dict[str, np.ndarray] = {
        "active": model.active_nodes.ravel().astype(np.uint8),
        "fixed": model.effective_fixed.reshape(-1, 3).astype(np.uint8),
        "load": model.loads.reshape(-1, 3),
    }
    cell_data: dict[str, np.ndarray] = {
        "solid": model.solid.ravel().astype(np.uint8),
        "kind": model.kind.ravel().astype(np.int8),
    }
    if response is not None:
        if response.u.shape != model.node_shape + (3,):
            raise ValueError(
                f"response.u has shape {response.u.shape}, the model's node grid is "
                f"{model.node_shape}"
            )
        point_data["displacement"] = response.u.reshape(-1, 3)
        cell_data["element_energy"] = response.element_energy.ravel()
    else:
        cell_data["element_energy"] = np.zeros(model.n_voxels)
    cells = cells[cell_keep]
    cell_data = {k: v[cell_keep] for k, v in cell_data.items()}
    if solid_only:
        keep = np.flatnonzero(model.active_nodes.ravel())
        remap = np.full(model.n_nodes, -1, dtype=np.int64)
        remap[keep] = np.arange(keep.size)
        cells = remap[cells]
        points = points[keep]
        point_data = {k: v[keep] for k, v in point_data.items()}
    return meshio.Mesh(
        points=np.ascontiguousarray(points),
        cells=[("hexahedron", np.ascontiguousarray(cells))],
        point_data={k: np.ascontiguousarray(v) for k, v in point_data.items()},
        cell_data={k: [np.ascontiguousarray(v)] for k, v in cell_data.items()},
    )


def write_vtu(
    path: str | Path, model: VoxelModel, response: Response | None = None, solid_only: bool = False
) -> Path:
    """Write :func:`model_mesh` as a VTU file (zlib-compressed binary) and return its path."""
    path = Path(path)
    mesh = model_mesh(model, response, solid_only)
    with atomic_path(path) as tmp:
        meshio.write(tmp, mesh, file_format="vtu")
    return path


@dataclass
class PVDSeries:
    """A ParaView collection (``.pvd``) of VTU files, rewritten atomically after each entry.

    Parameters
    ----------
    path : path
        The ``.pvd`` file.  Entries refer to their VTU files relative to its folder.
    entries : list of (float, str)
        ``(time, relative file)`` pairs already in the series (e.g. after a resume).
    """

    path: Path
    entries: list[tuple[float, str]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.path = Path(self.path)

    def add(self, time: float, vtu: str | Path) -> None:
        """Append ``vtu`` at ``time`` (a step number or load factor) and rewrite the file."""
        rel = os.path.relpath(Path(vtu), self.path.parent)
        self.entries.append((float(time), Path(rel).as_posix()))
        self.write()

    def write(self) -> None:
        """Write the collection file."""
        lines = [
            '<?xml version="1.0"?>',
            '<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">',
            "  <Collection>",
        ]
        for t, f in self.entries:
            lines.append(
                f'    <DataSet timestep="{t:.17g}" group="" part="0" file={saxutils.quoteattr(f)}/>'
            )
        lines += ["  </Collection>", "</VTKFile>", ""]
        atomic_write_text(self.path, "\n".join(lines))


def read_pvd(path: str | Path) -> list[tuple[float, str]]:
    """Read the ``(time, file)`` entries of a ``.pvd`` collection."""
    import xml.etree.ElementTree as ET

    from . import untrusted as u

    try:
        root = ET.fromstring(u.read_bytes(path, "ParaView collection", u.MAX_TEXT_BYTES))
        return [(float(d.get("timestep")), str(d.get("file"))) for d in root.iter("DataSet")]
    except (ET.ParseError, TypeError, ValueError) as exc:
        raise u.FileRefused(path, f"not a ParaView collection ({exc})") from None


# -- STL ----------------------------------------------------------------------------------
#: Offset, in units of l0, that separates the copies of a non-manifold vertex (where solid
#: voxels touch only along an edge or at a corner).  1e-3 l0 is ~70x the float32 resolution
#: of STL coordinates at 0.2 m (1.5e-8 m = 1.5e-5 l0 for l0 = 1 mm) and changes the enclosed
#: volume by at most ~2e-3 l0^3 per such vertex.
NONMANIFOLD_OFFSET = 1e-3


def boundary_faces(solid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The square faces between solid voxels and void or outside.

    Parameters
    ----------
    solid : ndarray of bool, shape (nx, ny, nz)

    Returns
    -------
    owner : ndarray of int64, shape (F, 3)
        Voxel index ``(a, b, c)`` of the solid voxel each face bounds.
    axis : ndarray of int64, shape (F,)
        Normal axis (0, 1, 2).
    sign : ndarray of int64, shape (F,)
        Outward normal direction along ``axis``: +1 or -1.
    """
    padded = np.pad(solid, 1, constant_values=False)
    owners, axes, signs = [], [], []
    for ax in range(3):
        for sgn in (-1, 1):
            nb = np.roll(padded, -sgn, axis=ax)  # neighbour in the +sgn direction
            face = padded & ~nb
            idx = np.argwhere(face[1:-1, 1:-1, 1:-1])
            owners.append(idx)
            axes.append(np.full(len(idx), ax))
            signs.append(np.full(len(idx), sgn))
    return np.concatenate(owners).astype(np.int64), np.concatenate(axes), np.concatenate(signs)


def _face_corners(owner: np.ndarray, axis: np.ndarray, sign: np.ndarray) -> np.ndarray:
    """Node-grid corners of each face, int64, shape (F, 4, 3), in cyclic order."""
    F = len(owner)
    t1 = (axis + 1) % 3
    t2 = (axis + 2) % 3
    base = owner.copy()
    base[np.arange(F), axis] += (sign > 0).astype(np.int64)
    corners = np.repeat(base[:, None, :], 4, axis=1)
    for k, (d1, d2) in enumerate(((0, 0), (1, 0), (1, 1), (0, 1))):
        corners[np.arange(F), k, t1] += d1
        corners[np.arange(F), k, t2] += d2
    return corners


def _paired_sides(
    node: np.ndarray, owner: np.ndarray, shape: tuple[int, int, int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The faces' sides grouped by grid edge (``node``: the corners' node ids ``(F, 4)``): the
    face and slot of each sorted side ``(4 F,)``, the first sorted side of each 4-face edge
    ``(G,)`` and the pairs of sorted sides that meet ``(P,)`` each."""
    F = len(owner)
    # Face sides k -> k+1, grouped by undirected grid edge.
    e1 = np.roll(node, -1, axis=1)
    lo, hi = np.minimum(node, e1).ravel(), np.maximum(node, e1).ravel()
    face_of = np.repeat(np.arange(F), 4)
    slot = np.tile(np.arange(4), F)
    own = np.ravel_multi_index(owner.T, shape)
    order = np.lexsort((own[face_of], hi, lo))  # within an edge, sides sorted by owner voxel
    lo, hi, face_of, slot = lo[order], hi[order], face_of[order], slot[order]
    starts = np.flatnonzero(np.r_[True, (lo[1:] != lo[:-1]) | (hi[1:] != hi[:-1])])
    counts = np.diff(np.r_[starts, len(lo)])
    # Around an edge the 4 voxels alternate solid/void an even number of times: 2 or 4 faces.
    assert np.all((counts == 2) | (counts == 4)), (
        "a voxel surface edge is not shared by 2 or 4 faces"
    )
    two, four = starts[counts == 2], starts[counts == 4]
    # Pairs of sides that meet: the 2 faces of a manifold edge; at a 4-face edge the two
    # faces of each solid voxel (consecutive after the sort by owner).
    pa = np.concatenate([two, four, four + 2])
    pb = np.concatenate([two + 1, four + 1, four + 3])
    return face_of, slot, four, pa, pb


def _vertex_copies(
    node: np.ndarray,
    corners: np.ndarray,
    centre: np.ndarray,
    face_of: np.ndarray,
    slot: np.ndarray,
    pa: np.ndarray,
    pb: np.ndarray,
    offset: float,
) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """The vertices: one per sheet at each node. Their count, each corner incidence's vertex
    ``(4 F,)``, their positions ``(n_vert, 3)`` (grid units; a node's copies moved by ``offset``
    towards their sheet's material) and which are copies ``(n_vert,)`` bool."""
    F = len(node)
    # Vertex copies: corner incidences (face, k) joined across each paired side.
    fa, sa, fb, sb = face_of[pa], slot[pa], face_of[pb], slot[pb]
    inc = lambda f, k: f * 4 + (k % 4)  # noqa: E731
    same = node[fa, sa] == node[fb, sb]  # the other face may run the side the other way
    rows = np.concatenate([inc(fa, sa), inc(fa, sa + 1)])
    cols = np.concatenate(
        [np.where(same, inc(fb, sb), inc(fb, sb + 1)), np.where(same, inc(fb, sb + 1), inc(fb, sb))]
    )
    graph = scipy.sparse.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(4 * F, 4 * F))
    n_vert, label = scipy.sparse.csgraph.connected_components(graph, directed=False)
    vert_node = np.empty(n_vert, dtype=np.int64)
    vert_node[label] = node.ravel()
    _, inverse, copies = np.unique(vert_node, return_inverse=True, return_counts=True)
    positions = np.zeros((n_vert, 3))
    positions[label] = corners.reshape(-1, 3)
    multi = copies[inverse] > 1
    if multi.any():
        pull = np.zeros((n_vert, 3))
        np.add.at(pull, label, np.repeat(centre, 4, axis=0) - corners.reshape(-1, 3))
        positions[multi] += offset * _unit(pull[multi])
    return n_vert, label, positions, multi


def _midpoint_copies(
    corners: np.ndarray,
    centre: np.ndarray,
    face_of: np.ndarray,
    slot: np.ndarray,
    four: np.ndarray,
    n_vert: int,
    offset: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Each face side's midpoint vertex ``(F, 4)`` (-1 on a manifold side) and the midpoints'
    positions ``(2 G, 3)`` (grid units)."""
    F = len(corners)
    # Midpoint copies of 4-face edges: one per sheet (pair), pulled towards its voxel.
    mid = np.full((F, 4), -1, dtype=np.int64)
    G = len(four)
    mid_ids = n_vert + np.arange(2 * G).reshape(G, 2)
    for j in range(4):
        mid[face_of[four + j], slot[four + j]] = mid_ids[:, j // 2]
    first = np.stack([four, four + 2], axis=1).ravel()
    f1, k1 = face_of[first], slot[first]
    midpoint = 0.5 * (corners[f1, k1] + corners[f1, (k1 + 1) % 4])
    mid_pos = midpoint + offset * _unit(centre[f1] - midpoint)
    return mid, mid_pos


def _triangulate(
    label: np.ndarray, mid: np.ndarray, n_vert: int, G: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The triangles' vertices ``(T, 3)``, which quads are plain ``(F,)`` bool and the fanned
    quads ``(n_fan,)``."""
    F = len(mid)
    # Triangles: two per plain quad; a quad with a split side is a fan from its centre.
    quad = label.reshape(F, 4)
    plain = np.all(mid < 0, axis=1)
    tris = [quad[plain][:, [0, 1, 2]], quad[plain][:, [0, 2, 3]]]
    fan = np.flatnonzero(~plain)
    fan_centre = n_vert + 2 * G + np.arange(len(fan))
    for k in range(4):
        q0, q1, m = quad[fan, k], quad[fan, (k + 1) % 4], mid[fan, k]
        whole = m < 0
        tris.append(np.stack([fan_centre[whole], q0[whole], q1[whole]], axis=1))
        tris.append(np.stack([fan_centre[~whole], q0[~whole], m[~whole]], axis=1))
        tris.append(np.stack([fan_centre[~whole], m[~whole], q1[~whole]], axis=1))
    tri = np.concatenate(tris)
    return tri, plain, fan


def surface_triangles(model: VoxelModel, offset: float = NONMANIFOLD_OFFSET) -> np.ndarray:
    """A closed, consistently outward-oriented triangulation of the solid region's boundary.

    Every edge is shared by exactly two triangles, also where solid voxels touch only along
    an edge or at a corner.  Voxels touching along an edge are not connected (as in the
    optimiser's face connectivity): the four faces at such an edge form two sheets, one
    around each solid voxel, and each sheet gets its own copy of the edge's midpoint, moved
    by ``offset * l0`` towards its voxel (the quads beside it are triangulated as a fan from
    their centre through that midpoint).  A vertex where separate sheets meet gets one copy
    per sheet, moved the same way towards that sheet's material.

    Parameters
    ----------
    model : VoxelModel
    offset : float
        Separation of non-manifold points, in units of ``l0``.

    Returns
    -------
    ndarray of float64, shape (T, 3, 3)
        Triangle vertices [m], counter-clockwise seen from outside.
    """
    owner, axis, sign = boundary_faces(model.solid)
    F = len(owner)
    if F == 0:
        return np.zeros((0, 3, 3))
    corners = _face_corners(owner, axis, sign)  # (F, 4, 3) grid units
    centre = owner.astype(np.float64) + 0.5  # owner voxel centres, grid units
    # (F, 4)
    node = np.ravel_multi_index(
        (corners[..., 0], corners[..., 1], corners[..., 2]), model.node_shape
    )
    face_of, slot, four, pa, pb = _paired_sides(node, owner, model.shape)
    n_vert, label, positions, multi = _vertex_copies(
        node, corners, centre, face_of, slot, pa, pb, offset
    )
    mid, mid_pos = _midpoint_copies(corners, centre, face_of, slot, four, n_vert, offset)
    G = len(four)
    tri, plain, fan = _triangulate(label, mid, n_vert, G)
    positions = np.concatenate([positions, mid_pos, corners[fan].mean(axis=1)])
    if G or multi.any():
        log.debug("STL: %d split edges, %d vertex copies separated", G, int(multi.sum()))
    # Orient outward: compare each triangle's normal with its face's outward normal.
    p = positions[tri]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    flip = (n * _tri_face_normal(axis, sign, plain, fan, mid)).sum(axis=1) < 0
    tri[flip] = tri[flip][:, ::-1]
    return positions[tri] * model.l0


def _unit(v: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(v, axis=1, keepdims=True)
    return np.divide(v, norm, out=np.zeros_like(v), where=norm > 1e-12)


def _tri_face_normal(
    axis: np.ndarray, sign: np.ndarray, plain: np.ndarray, fan: np.ndarray, mid: np.ndarray
) -> np.ndarray:
    """Outward normal of the face each triangle of :func:`surface_triangles` came from, in its
    order."""
    face_n = np.zeros((len(axis), 3))
    face_n[np.arange(len(axis)), axis] = sign
    parts = [face_n[plain], face_n[plain]]
    for k in range(4):
        whole = mid[fan, k] < 0
        parts += [face_n[fan[whole]], face_n[fan[~whole]], face_n[fan[~whole]]]
    return np.concatenate(parts)


def write_stl(path: str | Path, model: VoxelModel, unit: float = 1.0) -> Path:
    """Write the solid region's boundary as a binary STL (see :func:`surface_triangles`).

    Parameters
    ----------
    path : path
        Output file.
    model : VoxelModel
    unit : float
        Length of one STL unit in metres: 1 (default, SI) or 1e-3 to write millimetres,
        the unit slicers for 3D printing assume.
    """
    tris = surface_triangles(model) / unit
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)
    rec = np.zeros(len(tris), dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    rec["n"] = n
    rec["v"] = tris
    header = f"hmps-topopt STL {model.name} solid={model.solid_count} unit={unit:g} m".encode()[
        :80
    ].ljust(80, b" ")
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(header)
            fh.write(np.uint32(len(tris)).tobytes())
            fh.write(rec.tobytes())
    return Path(path)


def read_stl(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a binary STL as :func:`write_stl` writes it: ``(normals (T, 3), vertices (T, 3, 3))``
    as float64 (any STL, ASCII too, as a design domain: :func:`voxel.stl.read_stl`)."""
    from . import untrusted as u

    data = u.read_bytes(path, "binary STL file")
    u.require(len(data) >= 84, path, "not a binary STL file: shorter than its 84-byte header")
    count = int(np.frombuffer(data[80:84], dtype="<u4")[0])
    u.require(
        len(data) == 84 + 50 * count,
        path,
        f"not a binary STL file: {len(data)} bytes for the {count} triangles its header declares",
    )
    rec = np.frombuffer(
        data[84:], dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")], count=count
    )
    return rec["n"].astype(np.float64), rec["v"].astype(np.float64)


# -- designs ------------------------------------------------------------------------------
@dataclass(frozen=True)
class Design:
    """A saved design: the solid mask and what was known about it."""

    solid: np.ndarray
    l0: float
    meta: dict[str, Any]


def save_design(path: str | Path, model: VoxelModel, **meta: Any) -> Path:
    """Save a model's solid mask (and ``l0``, kinds, JSON-serialisable ``meta``) as npz.

    Parameters
    ----------
    path : path
        Output ``.npz`` file.
    model : VoxelModel
        The design to save.
    **meta
        E.g. ``compliance=..., step=..., load_factor=...``; must be JSON-serialisable.
    """
    if any(isinstance(v, float) and not np.isfinite(v) for v in meta.values()):
        raise ValueError(f"design metadata must be finite, got {meta}")
    payload = json.dumps(meta, sort_keys=True)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(
                fh,
                solid=model.solid,
                kind=model.kind,
                l0=np.float64(model.l0),
                meta=np.array(payload),
            )
    return Path(path)


def load_design(path: str | Path, model: VoxelModel | None = None) -> Design:
    """Load a design saved by :func:`save_design`.

    Parameters
    ----------
    path : path
    model : VoxelModel, optional
        If given, the design must fit it (same voxel grid and ``l0``).

    Raises
    ------
    ValueError
        If the file is not a design or does not fit ``model``.
    """
    from . import untrusted as u

    path = Path(path)
    # with a model, a design larger than its grid is refused from the file's header, unread
    voxels = None if model is None else int(np.prod(model.shape))
    other = "" if model is None else f"a design grid that does not match the model's {model.shape}"
    members = u.read_npz(
        path,
        "design file",
        {
            "solid": u.Member("biuf", ndim=3, max_items=voxels, too_many=other),
            "l0": u.Member("iuf", max_items=1),
            "meta": u.Member("U", ndim=0, max_items=1),
        },
        optional={"kind": u.Member("iu", ndim=3, max_items=voxels, too_many=other)},
    )
    solid = u.mask(members["solid"], path, "solid")
    l0 = u.scalar(members["l0"], path, "l0")
    u.require(l0 > 0.0, path, f"not a design file: voxel size l0 = {l0} m")
    u.require(solid.size > 0, path, f"not a design file: an empty grid {solid.shape}")
    meta = u.loads_json(u.text(members["meta"], path, "meta"), path, "design file's meta")
    u.require(isinstance(meta, dict), path, "not a design file: its meta is not a JSON object")
    if "kind" in members:
        u.require(
            members["kind"].shape == solid.shape,
            path,
            f"not a design file: kind of shape {members['kind'].shape}, solid {solid.shape}",
        )
        u.require(
            bool(np.isin(members["kind"], (0, 1, 2)).all()),
            path,
            "not a design file: its kind holds codes other than 0, 1, 2 (design, fixed solid, "
            "fixed void)",
        )
    if model is not None:
        if solid.shape != model.shape:
            raise ValueError(
                f"{path}: design grid {solid.shape} does not match the model's {model.shape}"
            )
        if not np.isclose(l0, model.l0, rtol=1e-12):
            raise ValueError(
                f"{path}: design voxel size {l0} m does not match the model's {model.l0} m"
            )
    return Design(solid=solid, l0=l0, meta=meta)
