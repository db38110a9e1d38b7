"""Data-quality plot of one episode: is the correction there, and is it what the labels say?

Panels over episode time (button-held spans shaded in every panel):

1. tool position x, y, z relative to the first measured pose: measured (solid), reference
   (dashed), command (dotted) [mm];
2. tracking: measured minus reference and command minus reference, world frame [mm] (what a
   correction must stand out from);
3. contact wrench forces [N] (tool frame), wrist forces thin;
4. the human's wrench forces [N] when recorded (ground truth);
5. the label's delta position [mm] when the store has labels.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from crdagger.data.decompose import correction_mask
from crdagger.data.errors import MissingLabelsError
from crdagger.data.store import EpisodeStore

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ["episode_figure", "plot_episode"]

_AXES = ("x", "y", "z")
_COLORS = ("tab:red", "tab:green", "tab:blue")


def _shade(ax, t: np.ndarray, mask: np.ndarray) -> None:
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    for a, b in zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1), strict=True):
        ax.axvspan(t[a], t[b - 1], color="gold", alpha=0.25, lw=0)


def episode_figure(store: EpisodeStore, i: int) -> Figure:
    """Build the figure (no pyplot state: safe in worker processes)."""
    from matplotlib.figure import Figure

    robot = store.read(i, "robot")
    buttons = store.read(i, "buttons")
    t = robot["t"]
    mask = correction_mask(t, buttons["t"], buttons["state"])
    has_human = "human_wrench" in store.streams(i)
    try:
        labels = store.read(i, "labels", ["delta_pose9", "train"]) if store.has_labels() else None
    except MissingLabelsError:
        labels = None
    n_panels = 3 + int(has_human) + int(labels is not None)
    fig = Figure(figsize=(10, 2.4 * n_panels), layout="constrained")
    axes = fig.subplots(n_panels, 1, sharex=True)
    meta = store.meta(i)
    fig.suptitle(
        f"{store.path.name} episode {i}: {meta.task}, mode {meta.correction_mode}, "
        f"success {meta.success}"
    )
    ax = axes[0]
    p0 = robot["pose_meas"][0, :3]
    meas, ref, cmd = ((robot[k][:, :3] - p0) * 1e3 for k in ("pose_meas", "pose_ref", "pose_cmd"))
    for k, (name, c) in enumerate(zip(_AXES, _COLORS, strict=True)):
        ax.plot(t, meas[:, k], color=c, lw=1.2, label=f"{name} measured")
        ax.plot(t, ref[:, k], color=c, lw=1.0, ls="--", label=f"{name} reference")
        ax.plot(t, cmd[:, k], color=c, lw=0.8, ls=":", label=f"{name} command")
    ax.set_ylabel("position - start [mm]")
    ax.legend(ncol=3, fontsize=7, loc="upper left")
    ax = axes[1]
    for k, (name, c) in enumerate(zip(_AXES, _COLORS, strict=True)):
        ax.plot(t, meas[:, k] - ref[:, k], color=c, lw=1.2, label=f"{name} measured - ref")
        ax.plot(t, cmd[:, k] - ref[:, k], color=c, lw=0.8, ls=":", label=f"{name} command - ref")
    ax.set_ylabel("tracking [mm]")
    ax.legend(ncol=3, fontsize=7, loc="upper left")
    ax = axes[2]
    for k, (name, c) in enumerate(zip(("fx", "fy", "fz"), _COLORS, strict=True)):
        ax.plot(t, robot["wrench_contact"][:, k], color=c, lw=1.2, label=f"{name} contact")
        ax.plot(t, robot["wrench_wrist"][:, k], color=c, lw=0.6, alpha=0.6, label=f"{name} wrist")
    ax.set_ylabel("force [N]")
    ax.legend(ncol=3, fontsize=7, loc="upper left")
    row = 3
    if has_human:
        hw = store.read(i, "human_wrench")
        ax = axes[row]
        for k, (name, c) in enumerate(zip(("fx", "fy", "fz"), _COLORS, strict=True)):
            ax.plot(hw["t"], hw["wrench"][:, k], color=c, lw=1.0, label=f"{name} human")
        ax.set_ylabel("human force [N]")
        ax.legend(ncol=3, fontsize=7, loc="upper left")
        row += 1
    if labels is not None:
        ax = axes[row]
        for k, (name, c) in enumerate(zip(_AXES, _COLORS, strict=True)):
            ax.plot(t, labels["delta_pose9"][:, k] * 1e3, color=c, lw=1.0, label=f"delta {name}")
        ax.set_ylabel("label delta [mm]")
        ax.legend(ncol=3, fontsize=7, loc="upper left")
    for ax in axes:
        _shade(ax, t, mask)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("episode time [s] (shaded: correction button held)")
    return fig


def plot_episode(
    store: EpisodeStore | str | os.PathLike[str], i: int, out: str | os.PathLike[str]
) -> Path:
    """Write the episode figure as a PNG to ``out``; returns the path."""
    if not isinstance(store, EpisodeStore):
        store = EpisodeStore.open(store)
    fig = episode_figure(store, i)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    return out
