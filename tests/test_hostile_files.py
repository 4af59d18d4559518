"""Hostile and damaged files: every file input is refused in one line, and nothing outside the
folder the user named is touched.

Each case builds its files in ``tmp_path / "case"`` beside a ``victim`` folder (a thesis and its
figures), runs a command of the tool in this process (``optimize.cli.main``,
``validation.cli.main``), and asserts

* exit status 2, exactly one line on stderr, starting ``error:``, naming the file, and no
  traceback (an unexpected exception fails the test with its own);
* no RuntimeWarning (the suite's warnings filter makes one an error) and nothing printed by a
  reader library;
* no change anywhere under ``tmp_path`` outside the case's folder: the tree and every file's
  SHA-256 are compared before and after.

The cases that would take memory (a 1e11-byte array, ``/dev/zero``, decompression bombs) run
again in a child process under an address-space cap (``resource.setrlimit``), so that a
regression fails the test instead of taking the machine down.  Hypothesis feeds damaged
copies of valid files to every reader.
"""

from __future__ import annotations

import base64
import contextlib
import hashlib
import io as pyio
import json
import logging
import os
import shutil
import subprocess
import sys
import zipfile
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import meshio
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from voxel import io
from voxel.config import load_demo

from optimize import runfolder
from optimize import sweep as sw

ROOT = Path(__file__).resolve().parents[1]
# the built-in demo beam, 46 x 15 x 2: what `show` and `run` use without a config
DEMO = load_demo().build_model()


# -- the harness -------------------------------------------------------------------------------
def snapshot(root: Path, skip: Path) -> dict[str, str]:
    """Every path under ``root`` but ``skip`` (and what is under it): a file's SHA-256, a link's
    target, ``dir`` for a folder."""
    out = {}
    for p in sorted(root.rglob("*")):
        if p == skip or skip in p.parents:
            continue
        rel = str(p.relative_to(root))
        if p.is_symlink():
            out[rel] = "-> " + os.readlink(p)
        elif p.is_dir():
            out[rel] = "dir"
        elif p.is_file():
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
        else:
            out[rel] = "special"
    return out


@pytest.fixture
def case(tmp_path: Path) -> Path:
    """The case's folder, beside a victim folder that must never change."""
    victim = tmp_path / "victim"
    (victim / "figures").mkdir(parents=True)
    (victim / "thesis.tex").write_text("\\chapter{Results}\n")
    (victim / "figures" / "fig1.png").write_bytes(b"\x89PNG not really")
    (tmp_path / "victim.txt").write_text("keep me\n")
    c = tmp_path / "case"
    c.mkdir()
    return c


def cli(argv: list[str], cwd: Path, entry: str = "hmps-topopt") -> tuple[int, str, str]:
    """Run a command in this process: (exit status, stdout, stderr)."""
    from optimize.cli import main as topopt

    from validation.cli import main as validate

    out, err = pyio.StringIO(), pyio.StringIO()
    logging.root.handlers.clear()  # main() configures logging on the stderr of this call
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), contextlib.chdir(cwd):
        try:
            rc = (topopt if entry == "hmps-topopt" else validate)(argv)
        except SystemExit as exc:  # argparse
            rc = exc.code
    logging.root.handlers.clear()
    return rc, out.getvalue(), err.getvalue()


def refused(case: Path, argv: list[str], *words: str, entry: str = "hmps-topopt") -> str:
    """Run ``argv`` in ``case``; assert exit 2, one ``error:`` line holding ``words``, and no
    change outside ``case``; the line."""
    root = case.parent
    before = snapshot(root, case)
    rc, out, err = cli(argv, case, entry)
    lines = [line for line in err.splitlines() if line.strip()]
    assert rc == 2, (rc, out, err)
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err + out and "Error: Couldn't" not in out
    for w in words:
        assert w in lines[0], lines[0]
    assert snapshot(root, case) == before
    return lines[0]


# -- the hostile files --------------------------------------------------------------------------
def sparse(path: Path, size: int) -> Path:
    with open(path, "wb") as fh:
        fh.truncate(size)
    return path


def npy(path: Path, a: np.ndarray) -> Path:
    with open(path, "wb") as fh:
        np.save(fh, a)
    return path


def npz(path: Path, **arrays: Any) -> Path:  # noqa: ANN401
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    return path


def design(path: Path, solid: Any, l0: Any = 1e-3, meta: str = "{}") -> Path:  # noqa: ANN401
    return npz(path, solid=solid, kind=DEMO.kind, l0=l0, meta=np.array(meta))


def npy_header(shape: tuple[int, ...], dtype: str = "|b1") -> bytes:
    """A ``.npy`` header (version 1.0) declaring ``shape`` of ``dtype``."""
    head = repr({"descr": dtype, "fortran_order": False, "shape": shape}).encode()
    pad = 64 - (10 + len(head) + 1) % 64
    return (
        b"\x93NUMPY\x01\x00"
        + (len(head) + pad + 1).to_bytes(2, "little")
        + head
        + b" " * pad
        + b"\n"
    )


def crafted_npz(path: Path, members: dict[str, bytes], compress: bool = True) -> Path:
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return path


def meta_member() -> bytes:
    buf = pyio.BytesIO()
    np.save(buf, np.array("{}"))
    return buf.getvalue()


def l0_member() -> bytes:
    buf = pyio.BytesIO()
    np.save(buf, np.float64(1e-3))
    return buf.getvalue()


def demo_vtu(path: Path, edit: Callable[[meshio.Mesh], None] | None = None) -> Path:
    io.write_vtu(path, DEMO, solid_only=True)
    if edit is not None:
        mesh = meshio.read(path)
        edit(mesh)
        meshio.write(path, mesh, file_format="vtu")
    return path


def sparse_vtu(path: Path, size: int) -> Path:
    """A sparse file of ``size`` bytes that starts as a VTU (no disk space taken)."""
    with open(path, "wb") as fh:
        fh.write(b'<?xml version="1.0"?>\n<VTKFile type="UnstructuredGrid">')
        fh.truncate(size)
    return path


def vtu_bomb(path: Path, expanded: int, declared: int | None = None) -> Path:
    """A VTU whose one compressed array holds ``expanded`` bytes of zeros (a few hundred kB on
    disk), its block header declaring ``declared`` bytes (default: the truth)."""
    comp = zlib.compress(bytes(expanded), 9)
    d = expanded if declared is None else declared
    header = np.array([1, d, d, len(comp)], dtype="<u8").tobytes()
    b64 = (base64.b64encode(header) + base64.b64encode(comp)).decode()
    path.write_text(
        '<?xml version="1.0"?>\n<VTKFile type="UnstructuredGrid" version="1.0" '
        'byte_order="LittleEndian" header_type="UInt64" '
        'compressor="vtkZLibDataCompressor"><UnstructuredGrid><Piece NumberOfPoints="8" '
        'NumberOfCells="1"><Points>'
        '<DataArray type="Float64" NumberOfComponents="3" '
        f'format="binary">{b64}</DataArray></Points>'
        "</Piece></UnstructuredGrid></VTKFile>\n"
    )
    return path


ASCII_CUBE = (
    "solid c\n"
    + "".join(
        "facet normal 0 0 0\nouter "
        f"loop\n{''.join(f'vertex {x} {y} {z}' + chr(10) for x, y, z in tri)}endloop\nendfacet\n"
        for tri in [
            ((0, 0, 0), (0.01, 0, 0), (0, 0.01, 0)),
            ((0, 0, 0), (0, 0.01, 0), (0, 0, 0.001)),
        ]
    )
    + "endsolid c\n"
)


CONFIGS: dict[str, Callable[[Path], str]] = {
    "dev-zero": lambda c: "/dev/zero",
    "dev-urandom": lambda c: "/dev/urandom",
    "link-to-dev-zero": lambda c: (os.symlink("/dev/zero", c / "z.toml"), "z.toml")[1],
    "fifo": lambda c: (os.mkfifo(c / "f.toml"), "f.toml")[1],
    "folder": lambda c: ((c / "d.toml").mkdir(), "d.toml")[1],
    "huge": lambda c: (sparse(c / "h.toml", 2**21), "h.toml")[1],
    "binary": lambda c: ((c / "b.toml").write_bytes(b"\x00\xff\xfe" * 100), "b.toml")[1],
    "deep-array": lambda c: (
        (c / "n.toml").write_text("a = " + "[" * 100000 + "]" * 100000 + "\n"),
        "n.toml",
    )[1],
    "deep-inline-table": lambda c: (
        (c / "t.toml").write_text("a = " + "{b = " * 3000 + "1" + "}" * 3000 + "\n"),
        "t.toml",
    )[1],
    "l0-301-digits": lambda c: (
        (c / "c.toml").write_text('[model]\nproblem = "clamped_beam"\nl0 = ' + "9" * 301 + "\n"),
        "c.toml",
    )[1],
    "l0-1e308": lambda c: (
        (c / "c.toml").write_text('[model]\nproblem = "clamped_beam"\nl0 = 1e308\n'),
        "c.toml",
    )[1],
    "integer-of-5000-digits": lambda c: (
        (c / "c.toml").write_text(
            '[model]\nproblem = "clamped_beam"\nscale = ' + "1" * 5000 + "\n"
        ),
        "c.toml",
    )[1],
    "box-domain-stl-is-a-device": lambda c: (
        os.symlink("/dev/zero", c / "z.stl"),
        (c / "box.toml").write_text(
            '[model]\nproblem = "box"\ndomain = "z.stl"\n[[model.support]]\nface = "-x"\n'
            '[[model.load]]\nface = "+x"\nforce = [0, -1, 0]\n'
        ),
        "box.toml",
    )[2],
}


@pytest.mark.parametrize("name", CONFIGS)
def test_a_hostile_configuration_is_refused_in_one_line(case: Path, name: str) -> None:
    path = CONFIGS[name](case)
    for argv in (["show", path], ["export", path, "-o", "out.vtu"], ["run", path, "-o", "out"]):
        refused(case, argv, path)


DESIGNS: dict[str, tuple[Callable[[Path], Path], str]] = {
    "npy-as-npz": (lambda c: npy(c / "d.npz", DEMO.solid), "a single numpy array"),
    "structured-solid": (
        lambda c: design(c / "d.npz", np.zeros(DEMO.shape, dtype=[("a", "<i4"), ("b", "<f8")])),
        "structured dtype",
    ),
    "l0-vector": (lambda c: design(c / "d.npz", DEMO.solid, l0=np.array([1e-3, 2e-3])), "'l0'"),
    "l0-nan": (lambda c: design(c / "d.npz", DEMO.solid, l0=np.nan), "'l0'"),
    "solid-nan": (lambda c: design(c / "d.npz", np.full(DEMO.shape, np.nan)), "NaN"),
    "solid-7": (lambda c: design(c / "d.npz", np.full(DEMO.shape, 7)), "holds 7"),
    "solid-minus-3": (lambda c: design(c / "d.npz", np.full(DEMO.shape, -3)), "holds -3"),
    "solid-0.3": (lambda c: design(c / "d.npz", np.full(DEMO.shape, 0.3)), "holds 0.3"),
    "solid-strings": (lambda c: design(c / "d.npz", np.full(DEMO.shape, "x")), "'solid'"),
    "solid-2d": (lambda c: design(c / "d.npz", DEMO.solid[:, :, 0]), "dimensions"),
    "header-1e11-bytes": (
        lambda c: crafted_npz(
            c / "d.npz",
            {
                "solid.npy": npy_header((100000, 1000, 1000)) + bytes(16),
                "l0.npy": l0_member(),
                "meta.npy": meta_member(),
            },
        ),
        "'solid'",
    ),
    "bomb-behind-a-small-header": (
        lambda c: crafted_npz(
            c / "d.npz",
            {
                "solid.npy": npy_header(DEMO.shape) + bytes(50_000_000),
                "l0.npy": l0_member(),
                "meta.npy": meta_member(),
            },
        ),
        "damaged",
    ),
    "deep-meta": (
        lambda c: design(c / "d.npz", DEMO.solid, meta="[" * 100000 + "]" * 100000),
        "nests deeper",
    ),
    "meta-not-json": (
        lambda c: design(c / "d.npz", DEMO.solid, meta="{not json"),
        "not valid JSON",
    ),
    "object-member": (
        lambda c: crafted_npz(
            c / "d.npz",
            {
                "solid.npy": npy_header(DEMO.shape, "|O") + bytes(8),
                "l0.npy": l0_member(),
                "meta.npy": meta_member(),
            },
        ),
        "object dtype",
    ),
    "truncated": (
        lambda c: (
            (c / "d.npz").write_bytes(design(c / "full.npz", DEMO.solid).read_bytes()[:300])
            and c / "d.npz"
        ),
        "d.npz",
    ),
    "garbage": (
        lambda c: ((c / "d.npz").write_bytes(os.urandom(4096)), c / "d.npz")[1],
        "not a zip archive",
    ),
    "link-to-dev-zero": (
        lambda c: (os.symlink("/dev/zero", c / "d.npz"), c / "d.npz")[1],
        "a device",
    ),
    "solid-all-false": (lambda c: design(c / "d.npz", np.zeros(DEMO.shape, dtype=bool)), "d.npz"),
    "kind-7": (
        lambda c: npz(
            c / "d.npz",
            solid=DEMO.solid,
            kind=np.full(DEMO.shape, 7, dtype=np.int8),
            l0=1e-3,
            meta=np.array("{}"),
        ),
        "kind",
    ),
    "bzip2-member": (lambda c: bz2_npz(c / "d.npz"), "method 12"),
    "meta-load-factor-1e400": (
        lambda c: design(c / "d.npz", DEMO.solid, meta='{"load_factor": 1e400}'),
        "not finite",
    ),
    "meta-load-factor-400-digits": (
        lambda c: design(c / "d.npz", DEMO.solid, meta='{"load_factor": ' + "9" * 400 + "}"),
        "beyond",
    ),
    "meta-unterminated-escapes": (
        lambda c: design(c / "d.npz", DEMO.solid, meta='"' + '\\"' * 20000),
        "not valid JSON",
    ),
}


def bz2_npz(path: Path) -> Path:
    """A design whose members are bzip2-compressed (zip method 12): zipfile decompresses such a
    member a whole block at a time, so a small file could expand without bound."""
    buf = pyio.BytesIO()
    np.save(buf, DEMO.solid)
    with zipfile.ZipFile(path, "w", zipfile.ZIP_BZIP2) as zf:
        zf.writestr("solid.npy", buf.getvalue())
        zf.writestr("l0.npy", l0_member())
        zf.writestr("meta.npy", meta_member())
    return path


@pytest.mark.parametrize("name", DESIGNS)
def test_a_hostile_design_is_refused_in_one_line(case: Path, name: str) -> None:
    build, word = DESIGNS[name]
    path = build(case)
    for argv in (
        ["show", "--design", str(path)],
        ["analyze", "--design", str(path)],
        ["run", "--from", str(path), "-o", "out"],
        ["certify", str(path)],
    ):
        refused(case, argv, str(path), word)


STARTS: dict[str, tuple[Callable[[Path], Path], str]] = {
    "vtu-cells-past-points": (
        lambda c: demo_vtu(c / "s.vtu", lambda m: m.cells[0].data.__setitem__((0, 0), 10**6)),
        "outside its",
    ),
    "vtu-point-at-inf": (
        lambda c: demo_vtu(c / "s.vtu", lambda m: m.points.__setitem__((0, 0), np.inf)),
        "non-finite",
    ),
    "vtu-not-xml": (
        lambda c: (
            (c / "s.vtu").write_text("<VTKFile type='UnstructuredGrid'>\x00\x01 garbage"),
            c / "s.vtu",
        )[1],
        "s.vtu",
    ),
    "vtu-truncated": (
        lambda c: (
            (c / "s.vtu").write_bytes(demo_vtu(c / "full.vtu").read_bytes()[:2000]),
            c / "s.vtu",
        )[1],
        "s.vtu",
    ),
    "vtu-bomb": (lambda c: vtu_bomb(c / "s.vtu", 100_000_000), "expand to"),
    "vtu-block-that-lies": (
        lambda c: vtu_bomb(c / "s.vtu", 100_000_000, declared=24),
        "does not expand to the 24 bytes",
    ),
    "vtu-sparse-4-GiB": (lambda c: sparse_vtu(c / "s.vtu", 4 * 2**30), "larger than any"),
    "vtu-link-to-dev-zero": (
        lambda c: (os.symlink("/dev/zero", c / "s.vtu"), c / "s.vtu")[1],
        "a device",
    ),
    "stl-coordinates-1e200": (
        lambda c: ((c / "s.stl").write_text(ASCII_CUBE.replace("0.01", "1e200")), c / "s.stl")[1],
        "s.stl",
    ),
    "stl-garbage": (
        lambda c: ((c / "s.stl").write_bytes(os.urandom(3000)), c / "s.stl")[1],
        "s.stl",
    ),
    "stl-claims-1e9-triangles": (
        lambda c: (
            (c / "s.stl").write_bytes(b"x" * 80 + (10**9).to_bytes(4, "little") + bytes(100)),
            c / "s.stl",
        )[1],
        "s.stl",
    ),
    "stl-fifo": (lambda c: (os.mkfifo(c / "s.stl"), c / "s.stl")[1], "a FIFO"),
}


@pytest.mark.parametrize("name", STARTS)
def test_a_hostile_start_is_refused_in_one_line(case: Path, name: str) -> None:
    build, word = STARTS[name]
    path = build(case)
    refused(case, ["run", "--from", str(path), "-o", "out"], str(path), word)


def test_an_ascii_stl_reads_without_a_warning(case: Path, capsys: pytest.CaptureFixture) -> None:
    """meshio warns of an overflow on every ASCII STL; the reader keeps it (and its prints) in
    (the suite's filter would make the warning an error)."""
    from voxel.stl import read_stl

    (case / "c.stl").write_text(ASCII_CUBE)
    tri = read_stl(case / "c.stl")
    # the file's own coordinates, back exactly
    assert tri.shape == (2, 3, 3) and tri.max() == pytest.approx(0.01)
    assert capsys.readouterr() == ("", "")


# -- size guards ---------------------------------------------------------------------------------
def test_a_sweep_of_a_million_points_is_refused_from_its_list_lengths(case: Path) -> None:
    (case / "s.toml").write_text(
        '[base.model]\nproblem = "clamped_beam"\n[grid]\n"solver.load_factor" = ['
        + ", ".join(str(i + 1) for i in range(1000))
        + ']\n"optimizer.volume_ratio" = ['
        + ", ".join(f"0.{i:03d}1" for i in range(1000))
        + "]\n"
    )
    for argv in (["show", "s.toml"], ["sweep", "s.toml", "-o", "out"]):
        refused(case, argv, "1000000 points (1000 x 1000)", f"the {sw.MAX_POINTS}")


def test_a_sweep_point_too_large_for_the_machine_is_refused_before_any_runs(case: Path) -> None:
    (case / "s.toml").write_text(
        '[base.model]\nproblem = "clamped_beam"\n[[point]]\n"model.scale" = '
        '0.1\n[[point]]\n"model.scale" = 2000.0\n'
    )
    refused(case, ["sweep", "s.toml", "-o", "out"], "1 of its 2 points will not fit", "scale=2000")
    assert not (case / "out" / "points").exists()  # nothing ran, not even the small point


def test_export_of_a_model_too_large_is_refused(case: Path) -> None:
    (case / "c.toml").write_text('[model]\nproblem = "clamped_beam"\nscale = 1000.0\n')
    refused(case, ["export", "c.toml", "-o", "x.vtu"], "too large for this machine")


def test_a_sweep_base_that_is_a_device_is_refused(case: Path) -> None:
    (case / "s.toml").write_text('base = "/dev/zero"\n[[point]]\n"model.scale" = 0.1\n')
    refused(case, ["sweep", "s.toml", "-o", "out"], "/dev/zero", "a device")
    # a point's start: refused when the sweep is read, not in a worker later
    os.symlink("/dev/zero", case / "z.npz")
    (case / "s.toml").write_text(
        '[base.model]\nproblem = "clamped_beam"\n[[point]]\n"model.scale" = '
        '0.1\n"optimizer.initial" = "z.npz"\n'
    )
    refused(case, ["sweep", "s.toml", "-o", "out"], "point #1", "z.npz", "a device")


def test_a_failed_record_that_is_a_list_reads_as_a_failure(case: Path) -> None:
    sweep = sw.parse_sweep(
        {
            "base": {"model": {"problem": "clamped_beam", "scale": 0.1}},
            "point": [{"solver.load_factor": 2.0}],
        },
        str(case / "s.toml"),
    )
    p = sweep.points[0]
    (case / "points" / p.name).mkdir(parents=True)
    (case / "points" / p.name / sw.FAILED).write_text("[1, 2]")
    row = sw.point_row(sweep, p, case)
    assert (
        row["status"] == "failed"
        and "unreadable failure record" in row["error"]
        and "not an object" in row["error"]
    )


# -- checkpoints, history, --force
# ------------------------------------------------------------------
@pytest.fixture(scope="module")
def finished_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished run folder of the cantilever example (fem-linear, 1 CA step: ~5 s)."""
    folder = tmp_path_factory.mktemp("run") / "run"
    rc, out, err = cli(
        ["run", str(ROOT / "examples" / "cantilever.toml"), "-o", str(folder), "--steps", "1"], ROOT
    )
    # 1: no design at the target within 1 step; the run is finished all the same
    assert rc in (0, 1) and (folder / runfolder.PREVIOUS).exists(), err
    return folder


def _craft(run: Path, name: str, edit: Callable[[dict[str, Any]], None]) -> None:
    """Rewrite ``run/name`` with its state edited and a *valid* checksum."""
    state, response, arrays = runfolder._read_checkpoint(run / name)
    edit(state)
    runfolder.save_checkpoint(run / "tmp.npz", state, response, arrays)
    (run / "tmp.npz").replace(run / name)


STATES: dict[str, Callable[[dict[str, Any]], None]] = {
    "no-step": lambda s: s.pop("step"),
    "step-a-string": lambda s: s.__setitem__("step", "12"),
    "history-rows-impossible": lambda s: s.__setitem__("history_rows", s["step"] - 1),
    "targets-not-a-list": lambda s: s.__setitem__("targets", {"a": 1}),
    "target-file-outside": lambda s: s["targets"].append(
        {"step": 0, "hash": "x", "compliance": 1.0, "converged": True, "file": "../../victim.txt"}
    ),
    "pvd-entry-outside": lambda s: s.__setitem__("pvd", [[0, "../victim.txt"]]),
    "times-not-numbers": lambda s: s.__setitem__("times", {"analysis": "slow"}),
    "times-empty": lambda s: s.__setitem__("times", {}),
    "no-best": lambda s: s.pop("best"),
    "target-without-converged": lambda s: (
        [t.pop("converged") for t in s["targets"]]
        or s["targets"].append(
            {"step": 0, "hash": "x", "compliance": 1.0, "file": "designs/step_0000.npz"}
        )
    ),
}


@pytest.mark.parametrize("name", STATES)
def test_a_crafted_checkpoint_falls_back_to_the_previous_one(
    case: Path, finished_run: Path, name: str
) -> None:
    """A checkpoint with a valid checksum but a wrong state is passed over for the previous
    generation, as damage is; with both crafted, resume refuses in one line, and no history
    row is dropped or rewritten."""
    run = case / "run"
    shutil.copytree(finished_run, run)
    history = (run / "history.csv").read_bytes()
    accounted = runfolder._read_checkpoint(run / runfolder.PREVIOUS)[0]["history_rows"]
    _craft(run, runfolder.CHECKPOINT, STATES[name])
    rc, out, err = cli(["resume", "run"], case)
    assert rc in (0, 1) and "resuming from checkpoint.prev.npz" in err and "Traceback" not in err, (
        err
    )
    # the previous checkpoint is one step back: the header and the rows it accounts for are kept
    # byte for byte
    assert (
        history.decode().splitlines()[: accounted + 1]
        == (run / "history.csv").read_text().splitlines()[: accounted + 1]
    )
    shutil.rmtree(run)
    shutil.copytree(finished_run, run)
    _craft(run, runfolder.CHECKPOINT, STATES[name])
    _craft(run, runfolder.PREVIOUS, STATES[name])
    refused(case, ["resume", "run"], "no good checkpoint", "not a run state")
    assert (run / "history.csv").read_bytes() == history


def test_a_history_with_foreign_columns_is_refused_and_leaves_no_temporary(
    case: Path, finished_run: Path
) -> None:
    run = case / "run"
    shutil.copytree(finished_run, run)
    text = (run / "history.csv").read_text().splitlines()
    (run / "history.csv").write_text(
        "\n".join([text[0] + ",evil"] + [t + ",1" for t in text[1:]]) + "\n"
    )
    _craft(run, runfolder.CHECKPOINT, lambda s: s.update(finished=False))  # a resume that goes on
    refused(case, ["resume", "run"], "history.csv", "'evil'")
    assert not list(run.glob("*.tmp"))


def test_force_empties_only_a_run_or_sweep_folder(case: Path, finished_run: Path) -> None:
    thesis = case / "thesis"
    (thesis / "figures").mkdir(parents=True)
    (thesis / "thesis.pdf").write_bytes(b"%PDF years of work")
    (thesis / "figures" / "a.png").write_bytes(b"png")
    line = refused(
        case,
        ["run", "-o", "thesis", "--force", "--steps", "0"],
        "not a run folder or a sweep folder",
        "thesis.pdf",
    )
    assert (
        "figures" in line
        and (thesis / "thesis.pdf").read_bytes() == b"%PDF years of work"
        and (thesis / "figures" / "a.png").exists()
    )
    # a run folder with a file the run did not write: refused too, naming it
    run = case / "run"
    shutil.copytree(finished_run, run)
    (run / "notes.txt").write_text("mine")
    (run / "designs" / "keep.npz").write_bytes(b"mine")
    refused(case, ["run", "-o", "run", "--force", "--steps", "0"], "notes.txt", "designs/keep.npz")
    assert (run / "notes.txt").exists() and (run / "designs" / "keep.npz").exists()
    # a run folder as the run leaves it, and a sweep folder: emptied (the run's layout made again)
    (run / "notes.txt").unlink()
    (run / "designs" / "keep.npz").unlink()
    runfolder.prepare(run, force=True)
    # the lock is spared
    assert sorted(p.name for p in run.iterdir() if p.name != runfolder.LOCK) == [
        "designs",
        "fields",
        "snapshots",
    ]
    sweep = case / "sweep"
    (sweep / "points" / "a-1234").mkdir(parents=True)
    (sweep / "summary.csv").write_text("point\n")
    (sweep / "sweep_load_factor.png").write_bytes(b"png")
    runfolder.prepare(sweep, force=True)
    assert sorted(p.name for p in sweep.iterdir()) == ["designs", "fields", "snapshots"]


def test_links_in_a_run_or_sweep_folder_are_never_written_through(
    case: Path, finished_run: Path
) -> None:
    """A run folder's lock, history or sub-folders, or a sweep's points, that are links to
    elsewhere are refused: a run would write through them, outside its folder."""
    (case / "t1").mkdir()
    os.symlink(case.parent / "victim.txt", case / "t1" / ".lock")
    refused(case, ["run", "-o", "t1", "--steps", "0"], ".lock is a link")
    run = case / "run"
    shutil.copytree(finished_run, run)
    _craft(run, runfolder.CHECKPOINT, lambda s: s.update(finished=False))
    shutil.rmtree(run / "fields")
    os.symlink(case.parent / "victim", run / "fields")
    refused(case, ["resume", "run"], "fields is a link")
    (run / "fields").unlink()
    (run / "fields").mkdir()
    os.symlink(case.parent / "victim.txt", run / "history.csv.tmp")
    refused(case, ["resume", "run"], "history.csv.tmp is a link")
    (run / "history.csv.tmp").unlink()
    run_text = (run / "history.csv").read_text()
    # the rewrite writes a fresh temporary file, whatever lies beside it
    runfolder.truncate_history(run / "history.csv", 3)
    assert (run / "history.csv").read_text().splitlines() == run_text.splitlines()[:4] and not (
        run / "history.csv"
    ).is_symlink()
    (case / "s.toml").write_text(
        '[base.model]\nproblem = "clamped_beam"\nscale = 0.1\n[[point]]\n"solver.load_factor" = '
        "1.0\n"
    )
    name = sw.load_sweep(case / "s.toml").points[0].name
    (case / "sw" / "points").mkdir(parents=True)
    os.symlink(case.parent / "victim", case / "sw" / "points" / name)
    refused(case, ["sweep", "s.toml", "-o", "sw"], name, "a link")


def test_force_on_a_sweep_folder_checks_each_point(case: Path, finished_run: Path) -> None:
    sweep = case / "sweep"
    (sweep / "points" / "thesis").mkdir(parents=True)
    (sweep / "points" / "thesis" / "thesis.pdf").write_bytes(b"%PDF")
    (sweep / "summary.csv").write_text("point\n")
    refused(case, ["run", "-o", "sweep", "--force", "--steps", "0"], "points/thesis")
    assert (sweep / "points" / "thesis" / "thesis.pdf").exists()
    shutil.rmtree(sweep / "points" / "thesis")
    # a point's run folder, as a sweep leaves it (with its lock)
    shutil.copytree(finished_run, sweep / "points" / "p-1")
    before = len(list(case.parent.rglob("*")))
    runfolder.check_output(sweep, force=True)  # accepted: nothing foreign
    assert len(list(case.parent.rglob("*"))) == before


def test_certify_refuses_a_design_whose_load_factor_is_not_one(case: Path) -> None:
    design(case / "d.npz", DEMO.solid, meta='{"load_factor": 1e-300}')
    refused(case, ["certify", "d.npz"], "d.npz", "is not a load factor")


def test_a_history_row_with_another_step_ends_the_history(case: Path, finished_run: Path) -> None:
    text = (finished_run / "history.csv").read_text().splitlines()
    fields = text[2].split(",")
    fields[0] = "\u00b2"  # a superscript two: isdigit() is True for it, int() refuses it
    (case / "history.csv").write_text("\n".join(text[:2] + [",".join(fields)] + text[3:]) + "\n")
    assert len(runfolder.read_history(case / "history.csv")) == 1  # the rows before the damage


def test_output_that_is_a_file_is_refused(case: Path) -> None:
    (case / "out").write_text("a file")
    refused(case, ["run", "-o", "out", "--force", "--steps", "0"], "not a folder")


# -- reports ------------------------------------------------------------------------------------
def _results(folder: Path, figures: list[str], studies: Any = None) -> Path:  # noqa: ANN401
    folder.mkdir(parents=True, exist_ok=True)
    payload = {
        "scale": "smoke",
        "date": "2026-12-23",
        "studies": studies
        if studies is not None
        else [
            {
                "name": "cantilever",
                "scale": "smoke",
                "date": "2026-12-23",
                "seconds": 1.0,
                "figures": figures,
                "data": {},
                "text": [],
                "checks": [
                    {
                        "study": "cantilever",
                        "quantity": "tip",
                        "ours": 1.0,
                        "reference": 1.0,
                        "tolerance": 0.01,
                        "kind": "rel",
                        "why": "closed form",
                    }
                ],
            }
        ],
    }
    (folder / "results.json").write_text(json.dumps(payload))
    return folder


def test_a_merge_never_writes_outside_its_folder(case: Path) -> None:
    src = _results(case / "src", ["../../victim.txt"])
    (case / "victim.txt").write_text("the attacker's")
    refused(
        case,
        ["--merge", "src", "-o", "out"],
        "../../victim.txt",
        "not a file name in the report's folder",
        entry="hmps-validate",
    )
    assert (case.parent / "victim.txt").read_text() == "keep me\n"
    # a figure that is a link to a file outside the source folder is not copied either
    shutil.rmtree(src)
    _results(src, ["fig.png"])
    os.symlink(case.parent / "victim" / "figures" / "fig1.png", src / "fig.png")
    refused(
        case, ["--merge", "src", "-o", "out"], "fig.png", "not a file in", entry="hmps-validate"
    )
    assert not (case / "out" / "fig.png").exists()


def test_a_nested_or_malformed_results_file_is_refused(case: Path) -> None:
    (case / "deep").mkdir()
    (case / "deep" / "results.json").write_text('{"studies": ' + "[" * 100000 + "]" * 100000 + "}")
    refused(case, ["--merge", "deep", "-o", "out"], "nests deeper", entry="hmps-validate")
    (case / "out").mkdir()
    shutil.copy(case / "deep" / "results.json", case / "out" / "results.json")
    refused(case, ["cantilever", "--keep", "-o", "out"], "nests deeper", entry="hmps-validate")
    _results(case / "bad", [], studies=[{"name": "x", "checks": [{"ours": "1"}]}])
    refused(case, ["--merge", "bad", "-o", "out2"], "a check", entry="hmps-validate")
    check = {
        "study": "x",
        "quantity": "q",
        "ours": 1.0,
        "reference": 1.0,
        "tolerance": 0.1,
        "kind": "rel",
        "why": "w",
    }
    for name, study, word in (
        (
            "no-ours",
            {"name": "x", "checks": [{k: v for k, v in check.items() if k != "ours"}]},
            "a check",
        ),
        ("seconds-null", {"name": "x", "seconds": None, "checks": []}, "'seconds'"),
        ("tolerance-null", {"name": "x", "checks": [check | {"tolerance": None}]}, "a check"),
    ):
        _results(case / name, [], studies=[study])
        refused(
            case,
            ["--merge", name, "-o", "out2"],
            f"{name}/results.json",
            word,
            entry="hmps-validate",
        )
    (case / "scale-list").mkdir()
    (case / "scale-list" / "results.json").write_text('{"scale": ["a"], "studies": []}')
    refused(case, ["--merge", "scale-list", "-o", "out2"], "'scale'", entry="hmps-validate")
    # the report merged into is read as warily
    refused(
        case,
        ["--merge", "bad", "-o", "out"],
        "out/results.json",
        "nests deeper",
        entry="hmps-validate",
    )


# -- under a memory cap ---------------------------------------------------------------------------
#: The address-space cap of the child processes [bytes]: `hmps-topopt show` of the demo runs in
#: 1.0 GB of address space (measured: ulimit -v 1000000); a 1e11-byte array, /dev/zero read to
#: the end, or a decompression bomb would need far more.
CAP = 1536 * 2**20


def _capped(argv: list[str], cwd: Path) -> subprocess.CompletedProcess:
    import resource

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (CAP, CAP))

    return subprocess.run(
        [sys.executable, "-m", "optimize.cli", *argv],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=300,
        preexec_fn=limit,
        env=os.environ | {"PYTHONPATH": str(ROOT)},
    )


@pytest.mark.parametrize("name", ["header-1e11-bytes", "bomb-behind-a-small-header"])
def test_size_cases_are_refused_under_a_memory_cap(case: Path, name: str) -> None:
    path = DESIGNS[name][0](case)
    for argv in (
        ["show", "--design", str(path)],
        ["show", "/dev/zero"],
        ["run", "--from", str(vtu_bomb(case / "b.vtu", 100_000_000)), "-o", "out"],
    ):
        p = _capped(argv, case)
        lines = p.stderr.strip().splitlines()
        assert p.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: "), p.stderr


# -- damaged copies of valid files, every reader -------------------------------------------------
def _readers(tmp: Path, finished: Path) -> dict[str, tuple[bytes, Callable[[Path], Any]]]:
    from voxel import initial
    from voxel.config import load
    from voxel.stl import read_stl

    from optimize.certify import Certificate

    from validation.report import load_results

    d = io.save_design(tmp / "d.npz", DEMO, step=1)
    v = demo_vtu(tmp / "v.vtu")
    s = io.write_stl(tmp / "s.stl", DEMO)
    r = _results(tmp / "r", ["f.png"]) / "results.json"
    cert = {
        "design": "x",
        "load_factor": 1.0,
        "max_ratio": 2.0,
        "hmps_judgement": "",
        "hmps_stable": True,
        "hmps_failure_factor": None,
        "hmps_snap_factor": None,
        "hmps_snap_bracket": None,
        "imperfection": 1e-3,
        "fem_bifurcation_factor": None,
        "fem_limit_factor": None,
        "fem_linear_compliance_J": 1.0,
        "hmps_compliance_J": 1.0,
        "margin_hmps": 2.0,
        "margin_fem": 2.0,
        "margin": 2.0,
        "carries": True,
        "verdict": "ok",
    }
    return {
        "config": ((ROOT / "examples" / "cantilever.toml").read_bytes(), load),
        "design": (d.read_bytes(), lambda p: io.load_design(p, DEMO)),
        "vtu start": (v.read_bytes(), lambda p: initial._read_vtu(p, DEMO)),
        "stl": (s.read_bytes(), read_stl),
        "checkpoint": ((finished / runfolder.CHECKPOINT).read_bytes(), runfolder._read_checkpoint),
        "history": ((finished / "history.csv").read_bytes(), runfolder.read_history),
        "results": (r.read_bytes(), load_results),
        "certificate": (json.dumps(cert).encode(), Certificate.load),
    }


@settings(
    max_examples=int(os.environ.get("HOSTILE_EXAMPLES", "60")),
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(data=st.data())
def test_damaged_copies_of_valid_files_are_read_or_refused(
    tmp_path: Path, finished_run: Path, data: st.DataObject
) -> None:
    """Flipped, cut, spliced and repeated bytes of each valid file: every reader either reads it
    or raises a ValueError that names the file (the command line's one-line exit 2)."""
    readers = _readers(tmp_path, finished_run)
    kind = data.draw(st.sampled_from(sorted(readers)))
    good, read = readers[kind]
    b = bytearray(good)
    for _ in range(data.draw(st.integers(1, 4))):
        op = data.draw(st.sampled_from(["flip", "cut", "splice", "repeat"]))
        i = data.draw(st.integers(0, max(len(b) - 1, 0)))
        if op == "flip" and b:
            b[i] ^= 1 << data.draw(st.integers(0, 7))
        elif op == "cut":
            del b[i:]
        elif op == "splice":
            b[i:i] = data.draw(st.binary(min_size=1, max_size=64))
        elif b:
            b[i:i] = b[i : i + 64] * data.draw(st.integers(2, 50))
    suffix = {
        "config": "toml",
        "design": "npz",
        "vtu start": "vtu",
        "stl": "stl",
        "checkpoint": "npz",
        "history": "csv",
        "results": "json",
        "certificate": "json",
    }[kind]
    path = tmp_path / f"damaged.{suffix}"
    path.write_bytes(bytes(b))
    try:
        read(path)
    except ValueError as exc:  # FileRefused, ConfigError, StartError: each names the file
        assert path.name in str(exc), exc
