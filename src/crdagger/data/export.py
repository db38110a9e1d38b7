"""Export to the flat ReplayBuffer layout of the Diffusion Policy codebase (Chi et al.).

Their ``ReplayBuffer`` (``diffusion_policy/common/replay_buffer.py``) opens a zarr group with
``data/<key>`` arrays, all of the same length ``T`` (every episode's steps concatenated, one
rate), and ``meta/episode_ends`` (int64 cumulative end indices, ``episode_ends[-1] == T``).
That codebase pins zarr 2, so the default output is zarr format 2, which it can open directly.

Resampling: the grid is ``k / rate_hz`` from each episode's start to its last robot sample;
every key takes the latest sample at or before the grid time (sample-and-hold, no
interpolation: values are real measurements). Keys (poses as ``pose_repr``):

===================  ===========  ==========================================================
key                  shape        meaning
===================  ===========  ==========================================================
timestamp            (T,)         time since episode start [s]
robot_eef_pose       (T, 7|9)     measured tool pose T_world_tool
robot_eef_twist      (T, 6)       measured tool twist [m/s, rad/s], tool frame
action               (T, 7|9)     reference pose the policy asked for (``robot/pose_ref``)
robot_cmd_pose       (T, 7|9)     admittance output pose command
wrench               (T, 6)       contact wrench [N, N·m], tool frame (wrist minus human)
wrench_wrist         (T, 6)       wrist F/T sensor [N, N·m], tool frame
correction           (T,)         int8, 1 while the correction button is held
obs                  (T, D)       policy observation (only if every exported episode has obs)
===================  ===========  ==========================================================
"""

from __future__ import annotations

import datetime as _dt
import os
import shutil
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from crdagger import __version__, geometry
from crdagger.data.decompose import correction_mask
from crdagger.data.errors import StoreError
from crdagger.data.schema import CorrectionMode

__all__ = ["ExportConfig", "ExportReport", "export_diffusion_policy", "resample_indices"]

_CHUNK_ROWS = 1024


@dataclass(frozen=True)
class ExportConfig:
    """Attributes:
    rate_hz: output rate [Hz] (the base policy's 10 Hz by default).
    pose_repr: ``"pose9"`` (position + 6-D rotation, what a network should regress) or
        ``"pose7"`` (position + quaternion).
    zarr_format: 2 for the Diffusion Policy codebase (zarr 2), or 3.
    success_only: export only successful episodes.
    modes: export only these correction modes (``None``: all).
    """

    rate_hz: float = 10.0
    pose_repr: Literal["pose7", "pose9"] = "pose9"
    zarr_format: Literal[2, 3] = 2
    success_only: bool = False
    modes: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        if not np.isfinite(self.rate_hz) or self.rate_hz <= 0:
            raise ValueError(f"rate_hz must be > 0, got {self.rate_hz}")
        if self.pose_repr not in ("pose7", "pose9"):
            raise ValueError(f"pose_repr must be pose7 or pose9, got {self.pose_repr!r}")
        if self.zarr_format not in (2, 3):
            raise ValueError(f"zarr_format must be 2 or 3, got {self.zarr_format}")
        if self.modes is not None:
            object.__setattr__(self, "modes", tuple(CorrectionMode(m).value for m in self.modes))


@dataclass
class ExportReport:
    out: str
    episodes: list[int] = field(default_factory=list)
    steps: int = 0
    keys: dict[str, list[int]] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def resample_indices(t: np.ndarray, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Grid ``k / rate_hz`` over ``[t[0] .. t[-1]]`` and, per grid time, the index of the latest
    sample at or before it. Returns ``(grid_t, indices)``."""
    n = int(np.floor((t[-1] - t[0]) * rate_hz + 1e-9)) + 1
    grid = t[0] + np.arange(n) / rate_hz
    idx = np.clip(np.searchsorted(t, grid + 1e-9, side="right") - 1, 0, len(t) - 1)
    return grid, idx


def _pose(p7: np.ndarray, repr_: str) -> np.ndarray:
    return p7 if repr_ == "pose7" else geometry.matrix_to_pose9(geometry.pose7_to_matrix(p7))


def export_diffusion_policy(
    path: str | os.PathLike[str], out: str | os.PathLike[str], cfg: ExportConfig | None = None
) -> ExportReport:
    """Export the store at ``path`` to a ReplayBuffer zarr at ``out`` (must not exist; written
    next to it and renamed into place)."""
    import zarr
    from zarr.storage import LocalStore

    from crdagger.data.store import EpisodeStore

    cfg = cfg or ExportConfig()
    store = EpisodeStore.open(path)
    out = Path(out)
    if out.exists():
        raise StoreError(f"output {out} already exists; refusing to overwrite it")
    chosen = [
        i
        for i in store
        if (not cfg.success_only or store.meta(i).success)
        and (cfg.modes is None or store.meta(i).correction_mode in cfg.modes)
    ]
    if not chosen:
        raise StoreError(f"no episodes of {store.path} match the export filters")
    with_obs = all("obs" in store.streams(i) and store.rows(i, "obs") > 0 for i in chosen)
    report = ExportReport(out=str(out), episodes=chosen)
    if not with_obs and any("obs" in store.streams(i) for i in chosen):
        report.notes.append("key 'obs' omitted: not every exported episode has an obs stream")

    tmp = out.parent / f".{out.name}.exporting-{uuid.uuid4().hex}"
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        zs = LocalStore(tmp)
        root = zarr.create_group(
            zs,
            zarr_format=cfg.zarr_format,
            attributes={
                "source": str(store.path),
                "task": store.task,
                "exported_by": f"crdagger {__version__}",
                "created_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
                "config": asdict(cfg),
                "episodes": chosen,
            },
        )
        data = root.create_group("data")
        meta = root.create_group("meta")
        arrays: dict[str, Any] = {}
        ends: list[int] = []
        total = 0
        for i in chosen:
            block = _episode_block(store, i, cfg, with_obs)
            n = len(block["timestamp"])
            for key, x in block.items():
                if key not in arrays:
                    arrays[key] = data.create_array(
                        key,
                        shape=(0, *x.shape[1:]),
                        dtype=x.dtype,
                        chunks=(_CHUNK_ROWS, *x.shape[1:]),
                    )
                arrays[key].append(x, axis=0)
            total += n
            ends.append(total)
        meta.create_array("episode_ends", data=np.asarray(ends, dtype=np.int64))
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    report.steps = total
    report.keys = {k: [total, *a.shape[1:]] for k, a in arrays.items()}
    return report


def _episode_block(store: Any, i: int, cfg: ExportConfig, with_obs: bool) -> dict[str, np.ndarray]:
    robot = store.read(i, "robot")
    grid, idx = resample_indices(robot["t"], cfg.rate_hz)
    buttons = store.read(i, "buttons")
    block = {
        "timestamp": grid,
        "robot_eef_pose": _pose(robot["pose_meas"][idx], cfg.pose_repr),
        "robot_eef_twist": robot["twist_meas"][idx],
        "action": _pose(robot["pose_ref"][idx], cfg.pose_repr),
        "robot_cmd_pose": _pose(robot["pose_cmd"][idx], cfg.pose_repr),
        "wrench": robot["wrench_contact"][idx],
        "wrench_wrist": robot["wrench_wrist"][idx],
        "correction": correction_mask(grid, buttons["t"], buttons["state"]).astype(np.int8),
    }
    if with_obs:
        obs = store.read(i, "obs")
        k = np.clip(np.searchsorted(obs["t"], grid + 1e-9, side="right") - 1, 0, len(obs["t"]) - 1)
        block["obs"] = obs["obs"][k]
    return block
