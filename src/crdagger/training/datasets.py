"""Training samples for the diffusion base policy, read from episode stores.

One sample per observation frame ``k`` of an episode (observations at the policy rate, 10 Hz)::

    obs:    (To, Do)  frames k-To+1 .. k, oldest first (the first frame repeated before the start)
    action: (Ta, 9)   pose9 of the label pose column at t_obs[k] + (j + 1) * action_dt_s,
                      j = 0..Ta-1, i.e. the next 32 poses 10 Hz apart; past the episode's end the
                      last pose is repeated.

The label pose comes from the 500 Hz ``robot`` stream, world frame (``T_world_tcp``):

- expert demos (``correction_mode`` ``expert``, and ``offline`` observe-then-collect demos):
  ``pose_ref``, the reference the expert asked for;
- correction episodes (``delta``, ``takeover``, ``whole-episode``): by default ``pose_meas``,
  the *corrected robot pose* — where the robot actually went with the human pushing it. This
  is what the retrain / finetune baselines learn as absolute poses (``pose_cmd``, the
  admittance output, is the alternative: it leads the measured pose by the tracking lag).

Rollouts without a human (``none``) are never training data here.

With ``SampleConfig.force_window = W > 0`` (a base with force input) each observation row gets
the contact-wrench window appended, ``(Do + 6 W,)``: ``robot/wrench_contact`` at W rows
``force_stride`` apart, oldest first, ending at the newest row at or before the observation
that is a multiple of ``force_stride`` (rows before the episode's start repeat its first),
as :class:`crdagger.runtime.stack.PolicyStack` keeps it (:func:`wrench_windows`).

With ``SampleConfig.image = True`` (an image base, ``crdagger train --obs image``) a sample
also has ``image (To, H, W, 3)`` uint8: the ``image`` stream's frames of the same observation
ticks (the stream's ``t`` equals the ``obs`` stream's; checked). The frames are kept in RAM as
uint8 (one copy, indexed like the observation rows; never float, never per sample): 150 demos
of ~46 frames at 96x96 are ~190 MB, fine here. A store without an ``image`` stream is refused,
naming ``crdagger collect --obs image``.

"Resampled" means the robot sample nearest in time (500 Hz: within 1 ms), so no rotation
interpolation is needed. Lazy enough for thousands of episodes: each episode is read once
(``obs`` and two columns of ``robot``: ``t`` and the label pose), and only what samples need is
kept: the observation rows, the label poses at the distinct label times (about ``n_obs + Ta``
rows a 10 Hz episode), and int32 index tables. A 10 s episode costs ~20 kB of RAM.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from crdagger import geometry

__all__ = [
    "CORRECTION_MODES",
    "DEMO_MODES",
    "LABEL_COLUMNS",
    "BaseDataset",
    "EpisodeItem",
    "EpisodeSource",
    "SampleConfig",
    "build_base_dataset",
    "episode_images",
    "label_column_for",
    "obs_spec_of",
    "image_shape_of",
    "split_episodes",
    "store_identity",
    "training_episodes",
    "wrench_windows",
]

LABEL_COLUMNS = ("pose_ref", "pose_meas", "pose_cmd")
DEMO_MODES = frozenset({"expert", "offline"})
CORRECTION_MODES = frozenset({"delta", "takeover", "whole-episode"})


class EpisodeSource(Protocol):
    """What the dataset needs from a store (:class:`crdagger.data.EpisodeStore` is one)."""

    path: Path

    @property
    def task(self) -> str: ...

    @property
    def obs_width(self) -> int | None: ...

    @property
    def episode_ids(self) -> list[int]: ...

    def meta(self, i: int) -> Any: ...

    def read(self, i: int, stream: str, fields: Sequence[str]) -> dict[str, np.ndarray]: ...


@dataclass(frozen=True)
class SampleConfig:
    """How base-policy samples are cut.

    Attributes:
        n_obs_steps: observation frames per sample ``To``.
        horizon: label poses per sample ``Ta``.
        action_dt_s: time between label poses [s].
        force_window: contact-wrench samples appended to every observation row (0: none).
        force_stride: robot rows (control ticks) between those samples.
        image: also cut the wrist-camera frames of the observation ticks (``image`` stream).
    """

    n_obs_steps: int = 2
    horizon: int = 32
    action_dt_s: float = 0.1
    force_window: int = 0
    force_stride: int = 4
    image: bool = False

    def __post_init__(self) -> None:
        if self.n_obs_steps < 1 or self.horizon < 1 or not self.action_dt_s > 0:
            raise ValueError("n_obs_steps, horizon must be >= 1 and action_dt_s > 0")
        if self.force_window < 0 or self.force_stride < 1:
            raise ValueError("force_window must be >= 0 and force_stride >= 1")


def wrench_windows(
    t_obs: np.ndarray, t_rob: np.ndarray, wrench: np.ndarray, window: int, stride: int
) -> np.ndarray:
    """``(n_obs, 6 window)``: for each observation time the wrench rows ``stride`` apart,
    oldest first, ending at the newest robot row at or before it that is a multiple of
    ``stride`` (the stack samples its ring on those ticks), flattened sample-major."""
    r = np.clip(np.searchsorted(t_rob, t_obs + 1e-9, side="right") - 1, 0, len(t_rob) - 1)
    last = r - r % stride
    rows = np.clip(last[:, None] - stride * np.arange(window)[::-1][None], 0, len(t_rob) - 1)
    return np.asarray(wrench, dtype=np.float32)[rows].reshape(len(t_obs), 6 * window)


@dataclass(frozen=True)
class EpisodeItem:
    """One episode to cut samples from, and which robot column labels it."""

    source: EpisodeSource
    episode: int
    label: str


def training_episodes(store: EpisodeSource, include_faulted: bool = False) -> list[int]:
    """The episodes of ``store`` that training reads: all but those collected under a sensor
    or controller fault (``meta.fault``; masked samples and spikes are not data to imitate),
    unless ``include_faulted``."""
    if include_faulted:
        return list(store.episode_ids)
    return [i for i in store.episode_ids if getattr(store.meta(i), "fault", None) is None]


def label_column_for(mode: str, correction_label: str = "pose_meas") -> str | None:
    """The label pose column for an episode of ``correction_mode`` ``mode`` (``None``: not
    training data for the base policy)."""
    if mode in DEMO_MODES:
        return "pose_ref"
    if mode in CORRECTION_MODES:
        return correction_label
    return None


NO_IMAGES_HINT = (
    "an image policy trains on wrist-camera frames: record them with "
    "`crdagger collect --obs image` (or train a low-dim policy: --obs lowdim)"
)


def image_shape_of(stores: Sequence[Any]) -> tuple[int, int, int]:
    """The ``(H, W, 3)`` frame shape the stores share (what an image base is built for).
    Raises ValueError naming a store without an ``image`` stream, or the stores' differing
    shapes."""
    shapes = {}
    for s in stores:
        shape = getattr(s, "image_shape", None)
        if shape is None:
            raise ValueError(f"store {s.path} has no image stream; {NO_IMAGES_HINT}")
        shapes[tuple(int(x) for x in shape)] = s.path
    if len(shapes) > 1:
        raise ValueError(f"the stores' camera frames differ in size: {sorted(shapes)}")
    return next(iter(shapes))


def episode_images(src: EpisodeSource, i: int, t_obs: np.ndarray) -> np.ndarray:
    """Episode ``i``'s camera frames ``(n, H, W, 3)`` uint8, one per observation row (``t_obs``
    the ``obs`` stream's times; ValueError naming the episode when the frames are missing or
    at other ticks)."""
    try:
        im = src.read(i, "image", ["t", "rgb"])
    except KeyError:  # MissingStreamError is one: the episode was recorded without the camera
        raise ValueError(
            f"episode {i} of {src.path} has no image stream; {NO_IMAGES_HINT}"
        ) from None
    t_im = np.asarray(im["t"], dtype=np.float64)
    if t_im.shape != t_obs.shape or not np.allclose(t_im, t_obs, rtol=0, atol=1e-6):
        raise ValueError(
            f"episode {i} of {src.path}: its {len(t_im)} image frames are not at its "
            f"{len(t_obs)} observation ticks"
        )
    return np.asarray(im["rgb"], dtype=np.uint8)


def _episode_arrays(
    item: EpisodeItem, cfg: SampleConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """``obs (n, Do) f32, poses (m, 9) f32, obs_idx (n, To) i32, pose_idx (n, Ta) i32,
    images (n, H, W, 3) u8 or None`` (indices local to this episode)."""
    src, i = item.source, item.episode
    if item.label not in LABEL_COLUMNS:
        raise ValueError(f"label column must be one of {LABEL_COLUMNS}, got {item.label!r}")
    try:
        o = src.read(i, "obs", ["t", "obs"])
    except Exception as e:
        raise ValueError(
            f"episode {i} of {src.path} has no readable `obs` stream ({e}); the base policy "
            "trains on observations recorded at the policy rate"
        ) from None
    W = cfg.force_window
    r = src.read(i, "robot", ["t", item.label] + (["wrench_contact"] if W else []))
    t_obs, obs = np.asarray(o["t"], dtype=np.float64), np.asarray(o["obs"], dtype=np.float32)
    t_rob, pose7 = np.asarray(r["t"], dtype=np.float64), np.asarray(r[item.label])
    n = len(t_obs)
    images = episode_images(src, i, t_obs) if cfg.image else None
    if W and n and len(t_rob):
        ww = wrench_windows(t_obs, t_rob, r["wrench_contact"], W, cfg.force_stride)
        obs = np.concatenate([obs.reshape(n, -1), ww], axis=1)
    if n == 0 or len(t_rob) == 0:
        return (
            np.zeros((0, obs.shape[1] if obs.ndim == 2 else 0), np.float32),
            np.zeros((0, 9), np.float32),
            np.zeros((0, cfg.n_obs_steps), np.int32),
            np.zeros((0, cfg.horizon), np.int32),
            None if images is None else images[:0],
        )
    k = np.arange(n)
    obs_idx = np.clip(k[:, None] + np.arange(-cfg.n_obs_steps + 1, 1)[None, :], 0, n - 1)
    tq = t_obs[:, None] + cfg.action_dt_s * np.arange(1, cfg.horizon + 1)[None, :]
    hi = np.clip(np.searchsorted(t_rob, tq), 0, len(t_rob) - 1)
    lo = np.clip(hi - 1, 0, len(t_rob) - 1)
    rows = np.where(np.abs(t_rob[lo] - tq) <= np.abs(t_rob[hi] - tq), lo, hi)
    uniq, pose_idx = np.unique(rows, return_inverse=True)
    poses = geometry.matrix_to_pose9(geometry.pose7_to_matrix(pose7[uniq])).astype(np.float32)
    return (
        obs,
        poses,
        obs_idx.astype(np.int32),
        pose_idx.reshape(rows.shape).astype(np.int32),
        images,
    )


class BaseDataset:
    """Base-policy samples from a list of episodes, all in a few compact arrays.

    ``batch(indices) -> {"obs": (B, To, Do) float32, "action": (B, Ta, 9) float32}`` (raw,
    unnormalised; the policy normalises), plus ``"image": (B, To, H, W, 3)`` uint8 with
    ``cfg.image`` (gathered per batch from the one uint8 copy of the frames). ``episode_of[n]`` is the :class:`EpisodeItem` index of
    sample ``n``. Implements the fit loop's ``BatchSource``.
    """

    def __init__(
        self,
        items: Sequence[EpisodeItem],
        cfg: SampleConfig | None = None,
        on_episode: Callable[[int, int], None] | None = None,
    ):
        self.cfg = cfg or SampleConfig()
        self.items = list(items)
        obs, poses, oi, pi, ep, images = [], [], [], [], [], []
        n_obs = n_pose = 0
        width = None
        for e, item in enumerate(self.items):
            o, p, a, b, im = _episode_arrays(item, self.cfg)
            if len(o):
                if width is None:
                    width = o.shape[1]
                elif o.shape[1] != width:
                    raise ValueError(
                        f"observation width {o.shape[1]} in episode {item.episode} of "
                        f"{item.source.path} differs from {width} in the other episodes"
                    )
                obs.append(o)
                poses.append(p)
                oi.append(a + n_obs)
                pi.append(b + n_pose)
                ep.append(np.full(len(o), e, np.int32))
                if im is not None:
                    if images and im.shape[1:] != images[0].shape[1:]:
                        raise ValueError(
                            f"camera frames {im.shape[1:]} in episode {item.episode} of "
                            f"{item.source.path} differ from {images[0].shape[1:]} in the "
                            "other episodes"
                        )
                    images.append(im)
                n_obs, n_pose = n_obs + len(o), n_pose + len(p)
            if on_episode is not None:
                on_episode(e + 1, len(self.items))
        if width is None:
            raise ValueError("the selected episodes hold no observation frames (no samples)")
        self.obs_dim = int(width)
        self._obs = torch.from_numpy(np.concatenate(obs))
        self._poses = torch.from_numpy(np.concatenate(poses))
        self._obs_idx = torch.from_numpy(np.concatenate(oi)).long()
        self._pose_idx = torch.from_numpy(np.concatenate(pi)).long()
        self.episode_of = np.concatenate(ep)
        self._images = torch.from_numpy(np.concatenate(images)) if self.cfg.image else None
        self.sample_weights: np.ndarray | None = None

    @property
    def image_shape(self) -> tuple[int, int, int] | None:
        """``(H, W, 3)`` of the samples' camera frames (``None`` without ``cfg.image``)."""
        return None if self._images is None else tuple(self._images.shape[1:])  # type: ignore[return-value]

    def __len__(self) -> int:
        return len(self._obs_idx)

    def batch(self, indices: np.ndarray, images: bool = True) -> dict[str, torch.Tensor]:
        """The samples at ``indices``; ``images=False`` leaves the frames out (normaliser
        statistics over every sample need only the low-dim part)."""
        idx = torch.as_tensor(np.asarray(indices), dtype=torch.long)
        out = {
            "obs": self._obs[self._obs_idx[idx]],
            "action": self._poses[self._pose_idx[idx]],
        }
        if images and self._images is not None:
            out["image"] = self._images[self._obs_idx[idx]]
        return out

    def all_obs(self) -> torch.Tensor:
        """Every stored observation frame ``(N_frames, Do)`` (for normaliser statistics)."""
        return self._obs

    def all_actions(self) -> torch.Tensor:
        """Every distinct label pose ``(N_poses, 9)`` (for normaliser statistics)."""
        return self._poses

    def nbytes(self) -> int:
        tensors = [self._obs, self._poses, self._obs_idx, self._pose_idx]
        if self._images is not None:
            tensors.append(self._images)
        return sum(t.numel() * t.element_size() for t in tensors)


def build_base_dataset(
    items: Sequence[EpisodeItem],
    cfg: SampleConfig | None = None,
    on_episode: Callable[[int, int], None] | None = None,
) -> BaseDataset:
    return BaseDataset(items, cfg, on_episode)


def split_episodes(
    keys: Sequence[Any], val_fraction: float, seed: int
) -> tuple[list[Any], list[Any]]:
    """Split episodes (not samples: frames of one episode are strongly correlated) into
    ``(train, val)``. At least one validation episode when ``val_fraction > 0`` and there are
    two or more episodes; at least one training episode always."""
    keys = list(keys)
    n = len(keys)
    n_val = int(round(val_fraction * n))
    if val_fraction > 0 and n >= 2:
        n_val = max(n_val, 1)
    n_val = min(n_val, n - 1) if n else 0
    perm = np.random.default_rng([seed, 7]).permutation(n)
    val = {int(j) for j in perm[:n_val]}
    return [k for j, k in enumerate(keys) if j not in val], [keys[j] for j in sorted(val)]


def store_identity(store: EpisodeSource, episodes: Iterable[int] | None = None) -> dict[str, Any]:
    """The data's identity for lineage: path, task and the store's digest
    (:meth:`crdagger.data.store.EpisodeStore.digest`: metadata only, no array data). In-memory
    sources without a digest hash the metadata they expose."""
    path = Path(store.path)
    ids = list(store.episode_ids if episodes is None else episodes)
    if hasattr(store, "digest"):
        digest = store.digest(ids)
    else:
        h = hashlib.sha256()
        for i in ids:
            h.update(str(i).encode())
            h.update(json.dumps(_meta_json(store.meta(i)), sort_keys=True, default=str).encode())
        digest = "sha256:" + h.hexdigest()
    return {
        "path": str(path.resolve()) if path.exists() else str(path),
        "task": store.task,
        "digest": digest,
        "n_episodes": len(ids),
        "episodes": ids,
    }


def _meta_json(meta: Any) -> Any:
    return meta.to_json() if hasattr(meta, "to_json") else meta


def obs_spec_of(store: EpisodeSource, n_steps: int, rate_hz: float | None = None) -> dict[str, Any]:
    """Observation spec for a checkpoint: field names and widths as the collector recorded
    them (episode ``extra["obs_fields"]``), else one unnamed ``obs`` field."""
    width = store.obs_width
    fields: list[list[Any]] | None = None
    for i in store.episode_ids[:1]:
        extra = getattr(store.meta(i), "extra", {}) or {}
        f = extra.get("obs_fields")
        if f and sum(int(w) for _, w in f) == width:
            fields = [[str(n), int(w)] for n, w in f]
    return {
        "fields": fields or [["obs", width]],
        "width": width,
        "n_steps": n_steps,
        "rate_hz": rate_hz,
    }
