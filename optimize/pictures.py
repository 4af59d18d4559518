"""PNG pictures of designs and of a run's history (matplotlib, Agg backend, no windows)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from voxel import io  # noqa: E402
from voxel.config import PLANE_VOXELS  # noqa: E402

#: A model this thin along an axis is drawn as one 2D image (the paper's 184 x 60 x 2 beam): a
#: plane model, as ``[optimizer] preset = "auto"`` calls it.
THIN = PLANE_VOXELS


def save_png(fig: plt.Figure, path: Path) -> Path:
    """Write ``fig`` to ``path`` as a 110-dpi PNG, atomically (folders created), and close it."""
    with io.atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return Path(path)


def depth_image(solid: np.ndarray, along: int) -> np.ndarray:
    """A 3D design seen from the high end of axis ``along``: per pixel 0.25 (the nearest layer)
    to 1 (the farthest), NaN where no voxel is; shape: ``solid``'s without that axis."""
    occ = solid.any(axis=along)
    img = np.full(occ.shape, np.nan)
    first = np.argmax(np.flip(solid, axis=along), axis=along)
    img[occ] = 0.25 + 0.75 * first[occ] / max(solid.shape[along] - 1, 1)
    return img


def show_depth(ax: Any, solid: np.ndarray, along: int) -> None:
    """Draw :func:`depth_image` of ``solid`` along axis ``along`` on the matplotlib axes ``ax``
    (grey: the nearest voxels darkest; no voxel: blank)."""
    ax.imshow(
        depth_image(solid, along).T,
        origin="lower",
        cmap="Greys_r",
        vmin=0.0,
        vmax=1.0,
        interpolation="nearest",
    )


def design_png(path: Path, solid: np.ndarray, energy: np.ndarray | None, title: str) -> Path:
    """A design as an image: one view for a thin (plane) model, three views for 3D.

    A plane model's solid voxels are shaded by the log of their element energy when it is
    given (voids white).  A 3D view is a depth image seen from the high end of each axis
    (y from above): nearer voxels darker, so the form shows where a plain projection would
    only show the silhouette.
    """
    shape = solid.shape
    thin = [a for a in range(3) if shape[a] <= THIN]
    views = [thin[0]] if thin else [2, 0, 1]  # axis looked along
    fig, axes = plt.subplots(1, len(views), figsize=(4.5 * len(views), 3.6), squeeze=False)
    for ax, along in zip(axes[0], views):
        occ = solid.any(axis=along)
        img = np.full(occ.shape, np.nan)
        if not thin:  # depth from the high end of the axis
            show_depth(ax, solid, along)
        elif energy is not None:
            e = np.where(solid, energy, 0.0).sum(axis=along) / np.maximum(solid.sum(axis=along), 1)
            pos = e[occ]
            lo = np.log10(pos[pos > 0].min()) if np.any(pos > 0) else 0.0
            img[occ] = np.log10(np.maximum(e[occ], 10.0**lo))
            ax.imshow(img.T, origin="lower", cmap="viridis", interpolation="nearest")
        else:  # one value: pin the range, or imshow maps it to the colormap's white end
            img[occ] = 1.0
            ax.imshow(
                img.T, origin="lower", cmap="Greys", vmin=0.0, vmax=1.0, interpolation="nearest"
            )
        rest = [a for a in range(3) if a != along]  # the image's horizontal and vertical axes
        ax.set_title(f"along {'xyz'[along]}", fontsize=9)
        ax.set_xlabel("xyz"[rest[0]])
        ax.set_ylabel("xyz"[rest[1]])
        ax.set_aspect("equal")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_png(fig, path)


def history_png(path: Path, rows: list[dict[str, str]], best_step: int | None) -> Path:
    """Compliance and volume ratio against the step, designs at the target marked (as a PNG)."""
    return save_png(history_figure(rows, best_step), path)


def history_figure(rows: list[dict[str, str]], best_step: int | None) -> plt.Figure:
    """The figure of :func:`history_png` (``rows``: ``history.csv``'s, as
    :func:`optimize.runfolder.read_history` reads them); the caller shows, saves or closes it."""
    step = np.array([int(r["step"]) for r in rows])
    C = np.array([float(r["compliance_J"]) for r in rows])
    vol = np.array([float(r["volume_ratio"]) for r in rows])
    tgt = np.array([r["at_target"] == "True" for r in rows])
    conv = np.array([r["converged"] == "True" for r in rows])
    fig, ax = plt.subplots(figsize=(7, 3.8))
    ax.plot(step, C, "-", color="0.6", lw=1)
    ax.plot(step[tgt & conv], C[tgt & conv], "o", ms=4, label="design at the target")
    if np.any(~conv):
        ax.plot(step[~conv], C[~conv], "x", color="red", label="not converged")
    if best_step is not None and best_step in step:
        k = int(np.flatnonzero(step == best_step)[0])
        ax.plot(step[k], C[k], "*", ms=14, color="gold", mec="k", label=f"best (step {best_step})")
    ax.set_xlabel("step")
    ax.set_ylabel("compliance C [J]")
    ax.set_yscale("log")
    ax2 = ax.twinx()
    ax2.plot(step, vol, "--", color="tab:green", lw=1)
    ax2.set_ylabel("volume ratio (design voxels)", color="tab:green")
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    return fig
