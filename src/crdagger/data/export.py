"""Export a store to the layouts other codebases read: Diffusion Policy's ReplayBuffer (zarr) and
LeRobotDataset v3 (parquet + JSON).

Both formats hold the same steps, built once per episode by :func:`episode_steps`:

- **Grid**: ``t0 + k / rate_hz`` for ``k = 0 .. K``, ``K = ceil((t_last - t0) * rate_hz)``, so the
  last robot sample always falls in a step: an episode whose length is not a whole number of
  steps keeps its final partial step (its timestamp is the next grid time, up to one step after
  the last sample; it holds the last sample).
- **States and commands** (poses, twist, obs, labels, the residual's action): the latest sample
  at or before the grid time (sample-and-hold, no interpolation: values are real measurements).
- **Wrenches** (contact, wrist, human) with ``wrench_agg="mean"`` (default): the mean of the
  500 Hz samples in the step's window ``(t_{k-1}, t_k]`` (step 0: the first sample alone). The
  window is causal, so a 10 Hz policy trained on it sees what it could compute at deployment;
  the windows partition the episode's samples. ``"last"`` point-samples like the states: the
  contact wrench of insertion changes by several N within 100 ms, so a point sample is up to
  about 1 N off the step's mean.

Keys (poses as ``pose_repr``; DP key, then the LeRobot feature where it is renamed):

===================  ============================  ===========  ==============================
key                  LeRobot feature               shape        meaning
===================  ============================  ===========  ==============================
timestamp            timestamp                     (T,)         time since episode start [s]
robot_eef_pose       observation.state             (T, 7|9)     measured tool pose
robot_eef_twist      observation.twist             (T, 6)       measured twist, tool frame
action               action                        (T, 7|9)     reference pose (``pose_ref``)
robot_cmd_pose       observation.pose_cmd          (T, 7|9)     admittance output command
wrench               observation.wrench            (T, 6)       contact wrench [N, N·m]
wrench_wrist         observation.wrench_wrist      (T, 6)       wrist F/T sensor [N, N·m]
correction           intervention                  (T,)         button held (int8 | bool)
obs                  observation.environment_state (T, D)       policy obs (every episode has)
camera_0             observation.images.wrist      (T, H, W, 3) wrist-camera RGB, uint8
===================  ============================  ===========  ==============================

``camera_0`` is there when every exported episode recorded the wrist camera (``crdagger
collect --obs image``): the frame at or before each step (sample-and-hold; at the default
10 Hz, the camera's own rate, one frame a step). Diffusion Policy's real-world image datasets
read it under that name (``shape_meta.obs.camera_0: {shape: [3, H, W], type: rgb}``; its
``real_data_to_replay_buffer`` writes ``camera_<i>`` the same way: uint8, channels last, one
frame per chunk; the dataset moves the channels first and divides by 255). In the LeRobot
export it is an ``image`` feature: one PNG per frame inside the data parquet (the struct
``{bytes, path}`` that ``datasets.Image`` decodes), not a video: LeRobot v3 stores cameras as
MP4 by default, and no video encoder is a dependency here. Its statistics are per channel in
``[0, 1]`` with shape ``(3, 1, 1)``, as LeRobot computes them for cameras.

LeRobot adds ``correction_source`` (per frame: who corrected, ``none`` outside corrections) and
its own ``frame_index``, ``episode_index``, ``index``, ``task_index``. ``include=("labels",)``
adds, under the same names in both formats, the decomposition labels of the store's current
label run (``crdagger decompose``) sampled at each step: ``delta_pose9`` (T, 9),
``label_wrench`` (T, 6) (already smoothed; not averaged again), ``label_correction``,
``label_onset`` (1 on the step whose window holds a correction onset), ``label_train``,
``label_zero`` (int8); and, where every exported episode recorded them, ``human_wrench`` (T, 6)
(aggregated like the wrenches) and ``residual_action`` (T, 5, 15) (the residual's latest
inference).
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import os
import shutil
import uuid
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from crdagger import __version__, geometry
from crdagger.data.decompose import correction_mask
from crdagger.data.errors import MissingLabelsError, StoreError
from crdagger.data.schema import CorrectionMode

__all__ = [
    "FORMATS",
    "ExportConfig",
    "ExportReport",
    "episode_steps",
    "export",
    "export_diffusion_policy",
    "export_digest",
    "export_lerobot",
    "step_grid",
]

_CHUNK_ROWS = 1024
INCLUDES = ("labels",)
LEROBOT_VERSION = "v3.0"
"""The LeRobotDataset layout written (``codebase_version`` of ``meta/info.json``)."""


@dataclass(frozen=True)
class ExportConfig:
    """Attributes:
    rate_hz: output rate [Hz] (the base policy's 10 Hz by default; a whole number for LeRobot,
        whose ``fps`` is an int).
    pose_repr: ``"pose9"`` (position + 6-D rotation, what a network should regress) or
        ``"pose7"`` (position + quaternion).
    zarr_format: Diffusion Policy only: 2 for its codebase (zarr 2), or 3 (zarr 3 readers only).
    success_only: export only successful episodes.
    modes: export only these correction modes (``None``: all).
    include: extra groups of keys: ``"labels"`` (decomposition labels, human wrench, residual).
    wrench_agg: ``"mean"`` over each step's window, or ``"last"`` (point sample).
    """

    rate_hz: float = 10.0
    pose_repr: Literal["pose7", "pose9"] = "pose9"
    zarr_format: Literal[2, 3] = 2
    success_only: bool = False
    modes: tuple[str, ...] | None = None
    include: tuple[str, ...] = ()
    wrench_agg: Literal["mean", "last"] = "mean"

    def __post_init__(self) -> None:
        if not np.isfinite(self.rate_hz) or self.rate_hz <= 0:
            raise ValueError(f"rate_hz must be > 0, got {self.rate_hz}")
        if self.pose_repr not in ("pose7", "pose9"):
            raise ValueError(f"pose_repr must be pose7 or pose9, got {self.pose_repr!r}")
        if self.zarr_format not in (2, 3):
            raise ValueError(f"zarr_format must be 2 or 3, got {self.zarr_format}")
        if self.modes is not None:
            object.__setattr__(self, "modes", tuple(CorrectionMode(m).value for m in self.modes))
        bad = sorted(set(self.include) - set(INCLUDES))
        if bad:
            raise ValueError(f"include {bad} unknown; valid: {', '.join(INCLUDES)}")
        object.__setattr__(self, "include", tuple(dict.fromkeys(self.include)))
        if self.wrench_agg not in ("mean", "last"):
            raise ValueError(f"wrench_agg must be mean or last, got {self.wrench_agg!r}")


@dataclass
class ExportReport:
    out: str
    format: str = "diffusion-policy"
    episodes: list[int] = field(default_factory=list)
    steps: int = 0
    keys: dict[str, list[int]] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


# ------------------------------------------------------------------------------ the step grid


def step_grid(t: np.ndarray, rate_hz: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The output steps of samples at times ``t`` (strictly increasing).

    Returns ``(grid_t, last, first)``: the grid ``t[0] + k / rate_hz`` up to the first grid time
    at or after ``t[-1]``; per step the index of the latest sample at or before it
    (sample-and-hold) and the first index of its window ``(grid_t[k-1], grid_t[k]]``. A window
    may be empty (``first > last``) where the samples have a gap longer than a step.
    """
    n = int(math.ceil((t[-1] - t[0]) * rate_hz - 1e-9)) + 1
    grid = t[0] + np.arange(n) / rate_hz
    last = np.clip(np.searchsorted(t, grid + 1e-9, side="right") - 1, 0, len(t) - 1)
    first = np.concatenate([[0], last[:-1] + 1])
    return grid, last, first


def _window_mean(x: np.ndarray, last: np.ndarray, first: np.ndarray) -> np.ndarray:
    """Mean of ``x[first[k] .. last[k]]`` per step; an empty window holds the latest sample."""
    cs = np.concatenate([np.zeros((1, *x.shape[1:])), np.cumsum(x, axis=0)])
    count = (last + 1 - first).reshape(-1, *([1] * (x.ndim - 1)))
    mean = (cs[last + 1] - cs[np.minimum(first, last + 1)]) / np.maximum(count, 1)
    return np.where(count > 0, mean, x[last])


def _hold(t_src: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Index of the latest ``t_src`` sample at or before each grid time (the first if none)."""
    return np.clip(np.searchsorted(t_src, grid + 1e-9, side="right") - 1, 0, len(t_src) - 1)


def _pose(p7: np.ndarray, repr_: str) -> np.ndarray:
    return p7 if repr_ == "pose7" else geometry.matrix_to_pose9(geometry.pose7_to_matrix(p7))


# ------------------------------------------------------------------------------ what is exported


@dataclass(frozen=True)
class _Plan:
    """Which episodes and optional keys an export holds (decided once, for every episode)."""

    episodes: list[int]
    obs: bool
    labels: bool
    human_wrench: bool
    residual: bool
    notes: list[str]
    image: bool = False


def _plan(store: Any, cfg: ExportConfig) -> _Plan:
    chosen = [
        i
        for i in store
        if (not cfg.success_only or store.meta(i).success)
        and (cfg.modes is None or store.meta(i).correction_mode in cfg.modes)
    ]
    if not chosen:
        raise StoreError(f"no episodes of {store.path} match the export filters")
    notes: list[str] = []

    def every(stream: str, key: str, needs: bool = True) -> bool:
        have = [i for i in chosen if stream in store.streams(i) and store.rows(i, stream) > 0]
        if needs and have and len(have) < len(chosen):
            notes.append(f"key {key!r} omitted: not every exported episode has a {stream} stream")
        return needs and len(have) == len(chosen)

    labels = "labels" in cfg.include
    if labels and not store.has_labels():
        raise MissingLabelsError(
            f"--include labels: store {store.path} has no labels; "
            f"run `crdagger decompose {store.path}` first"
        )
    return _Plan(
        episodes=chosen,
        obs=every("obs", "obs"),
        labels=labels,
        human_wrench=every("human_wrench", "human_wrench", labels),
        residual=every("residual", "residual_action", labels),
        notes=notes,
        image=every("image", "camera_0"),
    )


def episode_steps(store: Any, i: int, cfg: ExportConfig, plan: _Plan) -> dict[str, np.ndarray]:
    """The exported keys of episode ``i`` at the step grid (DP names; see the module doc)."""
    robot = store.read(i, "robot")
    grid, last, first = step_grid(robot["t"], cfg.rate_hz)

    def wrench(x: np.ndarray) -> np.ndarray:
        return _window_mean(x, last, first) if cfg.wrench_agg == "mean" else x[last]

    buttons = store.read(i, "buttons")
    steps = {
        "timestamp": grid,
        "robot_eef_pose": _pose(robot["pose_meas"][last], cfg.pose_repr),
        "robot_eef_twist": robot["twist_meas"][last],
        "action": _pose(robot["pose_ref"][last], cfg.pose_repr),
        "robot_cmd_pose": _pose(robot["pose_cmd"][last], cfg.pose_repr),
        "wrench": wrench(robot["wrench_contact"]),
        "wrench_wrist": wrench(robot["wrench_wrist"]),
        "correction": correction_mask(grid, buttons["t"], buttons["state"]).astype(np.int8),
    }
    if plan.obs:
        obs = store.read(i, "obs")
        steps["obs"] = obs["obs"][_hold(obs["t"], grid)]
    if plan.image:
        im = store.read(i, "image")
        steps["camera_0"] = im["rgb"][_hold(im["t"], grid)]
    if plan.labels:
        lab = store.read(i, "labels")
        rows = np.arange(len(lab["t"]))
        onsets = rows[lab["last_onset_row"] == rows]
        onset = np.zeros(len(grid), dtype=np.int8)
        onset[np.searchsorted(last, onsets, side="left")] = 1  # the step whose window holds it
        steps |= {
            "delta_pose9": lab["delta_pose9"][last],
            "label_wrench": lab["wrench"][last],
            "label_correction": lab["correction"][last],
            "label_onset": onset,
            "label_train": lab["train"][last],
            "label_zero": lab["zero_label"][last],
        }
    if plan.human_wrench:  # its own clock (500 Hz like the robot's): windows of its samples
        hw = store.read(i, "human_wrench")
        h_last = _hold(hw["t"], grid)
        h_first = np.concatenate([[0], h_last[:-1] + 1])
        x = hw["wrench"]
        steps["human_wrench"] = (
            _window_mean(x, h_last, h_first) if cfg.wrench_agg == "mean" else x[h_last]
        )
    if plan.residual:
        res = store.read(i, "residual")
        steps["residual_action"] = res["action"][_hold(res["t"], grid)]
    return steps


def _source_attrs(store: Any, cfg: ExportConfig, plan: _Plan) -> dict[str, Any]:
    attrs = {
        "source": str(store.path),
        "source_digest": store.digest(),
        "task": store.task,
        "exported_by": f"crdagger {__version__}",
        "created_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "config": asdict(cfg),
        "episodes": plan.episodes,
    }
    if plan.labels:
        info = store.labels_info() or {}
        attrs["labels"] = {"run": store._labels_run, "config": info.get("config")}
    return attrs


def _write_atomically(out: Path, write: Callable[[Path], None]) -> None:
    """Write into a hidden sibling and rename it into place: no half export under ``out``."""
    if out.exists():
        raise StoreError(f"output {out} already exists; refusing to overwrite it")
    tmp = out.parent / f".{out.name}.exporting-{uuid.uuid4().hex}"
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        write(tmp)
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def export_digest(path: str | os.PathLike[str]) -> str:
    """``"sha256:..."`` over every file of an export (relative path and bytes, in path order):
    the identity MLflow lineage records for it."""
    root = Path(path)
    h = hashlib.sha256()
    for p in sorted(q for q in root.rglob("*") if q.is_file()):
        h.update(p.relative_to(root).as_posix().encode() + b"\0")
        with open(p, "rb") as f:
            h.update(hashlib.file_digest(f, "sha256").digest())
    return "sha256:" + h.hexdigest()


# ------------------------------------------------------------------------------ Diffusion Policy


def export_diffusion_policy(
    path: str | os.PathLike[str], out: str | os.PathLike[str], cfg: ExportConfig | None = None
) -> ExportReport:
    """Export the store at ``path`` to a Diffusion Policy ReplayBuffer zarr at ``out``.

    ``data/<key>`` arrays of one length ``T`` (the episodes' steps concatenated) and
    ``meta/episode_ends`` (int64 cumulative ends). That codebase pins zarr 2, so the default is
    zarr format 2, which ``ReplayBuffer.copy_from_path`` opens; format 3 is for zarr 3 readers
    only. ``out`` must not exist."""
    import zarr
    from zarr.storage import LocalStore

    from crdagger.data.store import EpisodeStore

    cfg = cfg or ExportConfig()
    store = EpisodeStore.open(path)
    out = Path(out)
    plan = _plan(store, cfg)
    report = ExportReport(out=str(out), episodes=plan.episodes, notes=list(plan.notes))
    arrays: dict[str, Any] = {}

    def write(tmp: Path) -> None:
        root = zarr.create_group(
            LocalStore(tmp),
            zarr_format=cfg.zarr_format,
            attributes=_source_attrs(store, cfg, plan),
        )
        data = root.create_group("data")
        ends: list[int] = []
        for i in plan.episodes:
            for key, x in episode_steps(store, i, cfg, plan).items():
                if key not in arrays:
                    # Camera frames one per chunk, as Diffusion Policy writes them: a sampler
                    # reads a few frames of a window, not a thousand.
                    rows = 1 if key == "camera_0" else _CHUNK_ROWS
                    arrays[key] = data.create_array(
                        key,
                        shape=(0, *x.shape[1:]),
                        dtype=x.dtype,
                        chunks=(rows, *x.shape[1:]),
                    )
                arrays[key].append(x, axis=0)
            ends.append(arrays["timestamp"].shape[0])
        root.create_group("meta").create_array(
            "episode_ends", data=np.asarray(ends, dtype=np.int64)
        )
        report.steps = ends[-1]

    _write_atomically(out, write)
    report.keys = {k: list(a.shape) for k, a in arrays.items()}
    return report


# ------------------------------------------------------------------------------ LeRobot v3

_LEROBOT_NAMES = {
    "robot_eef_pose": "observation.state",
    "robot_eef_twist": "observation.twist",
    "robot_cmd_pose": "observation.pose_cmd",
    "wrench": "observation.wrench",
    "wrench_wrist": "observation.wrench_wrist",
    "correction": "intervention",
    "obs": "observation.environment_state",
    "camera_0": "observation.images.wrist",
}
_AXES = {
    "pose7": ["x", "y", "z", "qw", "qx", "qy", "qz"],
    "pose9": ["x", "y", "z", "r11", "r21", "r31", "r12", "r22", "r32"],
    "twist": ["vx", "vy", "vz", "wx", "wy", "wz"],
    "wrench": ["fx", "fy", "fz", "tx", "ty", "tz"],
}
_STATS_QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # LeRobot's DEFAULT_QUANTILES
_DATA_FILE_MB = 100  # LeRobot's default size limit of one data file
_CHUNK_FILES = 1000  # files per chunk directory


def _lerobot_names(key: str, width: int | None, pose_repr: str) -> list[str] | None:
    if key in ("robot_eef_pose", "action", "robot_cmd_pose"):
        return _AXES[pose_repr]
    if key == "delta_pose9":
        return _AXES["pose9"]
    if key == "robot_eef_twist":
        return _AXES["twist"]
    if "wrench" in key:
        return _AXES["wrench"]
    return None if width is None else [f"{key}_{j}" for j in range(width)]


def correction_source(meta: Any) -> str:
    """Who corrected an episode: the collector's record (``extra["correction_source"]``, e.g.
    ``person``), else ``simulated-human`` for the corrected modes and ``none`` otherwise."""
    src = getattr(meta, "correction_source", None) or meta.extra.get("correction_source")
    if src:
        return str(src)
    corrected = (CorrectionMode.DELTA, CorrectionMode.TAKEOVER, CorrectionMode.WHOLE_EPISODE)
    return "simulated-human" if meta.correction_mode in corrected else "none"


def _stats(x: np.ndarray) -> dict[str, list[Any]]:
    """LeRobot's per-feature statistics over frames (axis 0); a scalar's are 1-vectors."""
    x = x.astype(np.float64)
    stats = {
        "min": x.min(axis=0),
        "max": x.max(axis=0),
        "mean": x.mean(axis=0),
        "std": x.std(axis=0),
        "count": np.array([len(x)]),
    }
    for q in _STATS_QUANTILES:
        stats[f"q{round(q * 100):02d}"] = np.quantile(x, q, axis=0)
    return {k: np.atleast_1d(v).tolist() for k, v in stats.items()}


def _png_frames(frames: np.ndarray) -> np.ndarray:
    """``(n, H, W, 3)`` uint8 -> ``(n,)`` object array of PNG bytes (lossless)."""
    import io

    from PIL import Image  # matplotlib's dependency

    out = np.empty(len(frames), dtype=object)
    for k, f in enumerate(frames):
        buf = io.BytesIO()
        Image.fromarray(f).save(buf, format="PNG")
        out[k] = buf.getvalue()
    return out


def _channel_histogram(frames: np.ndarray) -> np.ndarray:
    """``(3, 256)`` pixel counts per channel: exact statistics summed over episodes."""
    return np.stack([np.bincount(frames[..., c].ravel(), minlength=256) for c in range(3)])


def _image_stats(hist: np.ndarray, n_frames: int) -> dict[str, list[Any]]:
    """LeRobot's camera statistics from channel histograms: values in ``[0, 1]``, per channel,
    shape ``(3, 1, 1)``; quantiles are the lowest value whose cumulative share reaches q."""
    v = np.arange(256) / 255.0
    total = hist.sum(axis=1)
    mean = hist @ v / total
    std = np.sqrt(np.maximum(hist @ v**2 / total - mean**2, 0.0))
    cdf = np.cumsum(hist, axis=1) / total[:, None]
    stats = {
        "min": v[(hist > 0).argmax(axis=1)],
        "max": v[255 - (hist[:, ::-1] > 0).argmax(axis=1)],
        "mean": mean,
        "std": std,
    }
    for q in _STATS_QUANTILES:
        stats[f"q{round(q * 100):02d}"] = v[(cdf >= q - 1e-12).argmax(axis=1)]
    out = {k: x.reshape(3, 1, 1).tolist() for k, x in stats.items()}
    out["count"] = [int(n_frames)]
    return out


def _feature(name: str, x: np.ndarray, key: str, pose_repr: str) -> dict[str, Any]:
    shape = list(x.shape[1:]) or [1]
    names = _lerobot_names(key, shape[0], pose_repr) if x.ndim == 2 else None
    return {
        "dtype": "string" if x.dtype.kind == "U" else str(x.dtype),
        "shape": shape,
        "names": names,
    }


def _arrow(x: np.ndarray) -> Any:
    """A column as ``datasets`` reads LeRobot's: scalars plain, vectors and matrices as
    fixed-size lists (``Sequence(length=n)``, ``Array2D``)."""
    import pyarrow as pa

    if x.dtype.kind == "U":
        return pa.array(x.tolist(), type=pa.string())
    if x.dtype == object:  # PNG frames: the struct datasets.Image stores
        return pa.StructArray.from_arrays(
            [pa.array(x.tolist(), type=pa.binary()), pa.nulls(len(x), type=pa.string())],
            names=["bytes", "path"],
        )
    arr = pa.array(x.reshape(-1))
    for d in reversed(x.shape[1:]):
        arr = pa.FixedSizeListArray.from_arrays(arr, d)
    return arr


def export_lerobot(
    path: str | os.PathLike[str], out: str | os.PathLike[str], cfg: ExportConfig | None = None
) -> ExportReport:
    """Export the store at ``path`` as a LeRobotDataset v3 directory at ``out`` (must not exist).

    Layout (LeRobot ``codebase_version`` v3.0)::

        out/meta/info.json                             fps, features, totals, path templates
        out/meta/stats.json                            per feature min/max/mean/std/count/q01..q99
        out/meta/tasks.parquet                         index: task (str); column task_index
        out/meta/episodes/chunk-000/file-000.parquet   one row per episode (below)
        out/data/chunk-000/file-000.parquet            one row per frame, episodes in order

    Episode rows: ``episode_index``, ``tasks``, ``length``, ``data/chunk_index``,
    ``data/file_index``, ``dataset_from_index``, ``dataset_to_index``,
    ``meta/episodes/chunk_index``, ``meta/episodes/file_index``, ``stats/<feature>/<stat>``, and
    ours: ``success``, ``correction_mode``, ``correction_source``, ``stage_results`` (JSON),
    ``fault`` ("" if none), ``source_episode`` (its index in the store). Floats are float32,
    ``intervention`` bool, other integers int64. Wrist-camera frames, where every episode has
    them, are the ``image`` feature ``observation.images.wrist`` (PNG bytes per frame in the
    data parquet; no videos: see the module doc).
    """
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    from crdagger.data.store import EpisodeStore

    cfg = cfg or ExportConfig()
    fps = round(cfg.rate_hz)
    if abs(cfg.rate_hz - fps) > 1e-9:
        raise ValueError(f"LeRobot needs a whole number of frames per second, got {cfg.rate_hz}")
    store = EpisodeStore.open(path)
    out = Path(out)
    plan = _plan(store, cfg)
    report = ExportReport(
        out=str(out), format="lerobot", episodes=plan.episodes, notes=list(plan.notes)
    )
    tasks: dict[str, int] = {}
    features: dict[str, dict[str, Any]] = {}
    frames: list[dict[str, np.ndarray]] = []  # per episode: feature -> (n, *shape)
    episodes: list[dict[str, Any]] = []
    camera = _LEROBOT_NAMES["camera_0"]
    camera_hist = np.zeros((3, 256), dtype=np.int64)
    start = 0
    for ep_index, i in enumerate(plan.episodes):
        meta = store.meta(i)
        steps = episode_steps(store, i, cfg, plan)
        n = len(steps.pop("timestamp"))  # LeRobot's timestamps are exactly frame_index / fps
        source = correction_source(meta)
        cols: dict[str, np.ndarray] = {}
        image_stats = {}
        if "camera_0" in steps:
            rgb = steps.pop("camera_0")
            hist = _channel_histogram(rgb)
            camera_hist += hist
            image_stats[camera] = _image_stats(hist, n)
            cols[camera] = _png_frames(rgb)
            features.setdefault(
                camera,
                {
                    "dtype": "image",
                    "shape": list(rgb.shape[1:]),
                    "names": ["height", "width", "channels"],
                },
            )
        for key, x in steps.items():
            name = _LEROBOT_NAMES.get(key, key)
            kind = (
                bool if name == "intervention" else np.float32 if x.dtype.kind == "f" else np.int64
            )
            cols[name] = x.astype(kind)
            features.setdefault(name, _feature(name, cols[name], key, cfg.pose_repr))
        cols["correction_source"] = np.where(steps["correction"] > 0, source, "none")
        cols |= {
            "timestamp": (np.arange(n) / fps).astype(np.float32),
            "frame_index": np.arange(n, dtype=np.int64),
            "episode_index": np.full(n, ep_index, dtype=np.int64),
            "index": start + np.arange(n, dtype=np.int64),
            "task_index": np.full(n, tasks.setdefault(meta.task, len(tasks)), dtype=np.int64),
        }
        for name in (
            "correction_source",
            "timestamp",
            "frame_index",
            "episode_index",
            "index",
            "task_index",
        ):
            features.setdefault(name, _feature(name, cols[name], name, cfg.pose_repr))
        frames.append(cols)
        stats = {
            k: _stats(x) for k, x in cols.items() if features[k]["dtype"] not in ("string", "image")
        }
        stats |= image_stats
        episodes.append(
            {
                "episode_index": ep_index,
                "tasks": [meta.task],
                "length": n,
                "dataset_from_index": start,
                "dataset_to_index": start + n,
                **{f"stats/{k}/{s}": v for k, st in stats.items() for s, v in st.items()},
                "success": meta.success,
                "correction_mode": meta.correction_mode,
                "correction_source": source,
                "stage_results": json.dumps(meta.stage_results),
                "fault": meta.fault or "",
                "source_episode": i,
            }
        )
        start += n
    report.steps = start

    def write(tmp: Path) -> None:
        # Data files: episodes in order; a new file where one would pass LeRobot's size limit.
        files: list[list[dict[str, np.ndarray]]] = [[]]
        size = 0.0
        for ep, cols in zip(episodes, frames, strict=True):
            mb = sum(_nbytes(x) for x in cols.values()) / 2**20
            if files[-1] and size + mb > _DATA_FILE_MB:
                files.append([])
                size = 0.0
            files[-1].append(cols)
            size += mb
            ep["data/chunk_index"], ep["data/file_index"] = divmod(len(files) - 1, _CHUNK_FILES)
            ep["meta/episodes/chunk_index"], ep["meta/episodes/file_index"] = 0, 0
        for k, group in enumerate(files):
            c, f = divmod(k, _CHUNK_FILES)
            p = tmp / "data" / f"chunk-{c:03d}" / f"file-{f:03d}.parquet"
            p.parent.mkdir(parents=True, exist_ok=True)
            table = pa.table({n: _arrow(np.concatenate([g[n] for g in group])) for n in features})
            pq.write_table(table, p)
        meta_dir = tmp / "meta"
        (meta_dir / "episodes" / "chunk-000").mkdir(parents=True)
        pq.write_table(
            pa.Table.from_pylist(episodes), meta_dir / "episodes" / "chunk-000" / "file-000.parquet"
        )
        pd.DataFrame({"task_index": list(tasks.values())}, index=list(tasks)).to_parquet(
            meta_dir / "tasks.parquet"
        )
        stats = {
            n: _stats(np.concatenate([c[n] for c in frames]))
            for n, ft in features.items()
            if ft["dtype"] not in ("string", "image")
        }
        if camera in features:
            stats[camera] = _image_stats(camera_hist, start)
        (meta_dir / "stats.json").write_text(json.dumps(stats, indent=2))
        info = {
            "codebase_version": LEROBOT_VERSION,
            "robot_type": None,
            "total_episodes": len(episodes),
            "total_frames": start,
            "total_tasks": len(tasks),
            "chunks_size": _CHUNK_FILES,
            "data_files_size_in_mb": _DATA_FILE_MB,
            "video_files_size_in_mb": 200,
            "fps": fps,
            "splits": {"train": f"0:{len(episodes)}"},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": None,
            "features": features,
            "crdagger": _source_attrs(store, cfg, plan),
        }
        (meta_dir / "info.json").write_text(json.dumps(info, indent=4))

    _write_atomically(out, write)
    report.keys = {k: [start, *ft["shape"]] for k, ft in features.items()}
    return report


def _nbytes(x: np.ndarray) -> int:
    return sum(len(b) for b in x) if x.dtype == object else x.nbytes


FORMATS: dict[str, Callable[..., ExportReport]] = {
    "diffusion-policy": export_diffusion_policy,
    "lerobot": export_lerobot,
}
"""``--format`` name -> exporter."""


def export(
    path: str | os.PathLike[str],
    out: str | os.PathLike[str],
    format: str = "diffusion-policy",
    cfg: ExportConfig | None = None,
) -> ExportReport:
    """Export in one of :data:`FORMATS`."""
    try:
        fn = FORMATS[format]
    except KeyError:
        raise ValueError(f"unknown format {format!r}; supported: {', '.join(FORMATS)}") from None
    return fn(path, out, cfg)
