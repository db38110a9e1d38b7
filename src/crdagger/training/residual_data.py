"""Training samples for the (compliant) residual from decomposed correction stores.

One sample per residual query (every 20 ms = 10 robot rows) on frames the decomposition marked
``train``. Inputs are built exactly as :class:`crdagger.runtime.stack.PolicyStack` builds them
at deployment (same rows, same strides, same reference), so what the network sees in training
is what it sees when running:

- ``embedding`` ``(E,)``: the frozen base encoder on the observation history at the latest
  observation at or before the query (histories padded by repeating the first frame); for a
  base on wrist-camera images the history's camera frames go through its frozen image encoder
  too (the paper's residual "directly uses the base policy's frozen image encoder"). Each
  distinct history is encoded once (one 10 Hz history serves five 50 Hz queries), in chunks of
  ``EMBED_CHUNK`` histories, so an episode's frames never sit in memory as floats at once;
- ``poses`` ``(P, 9)``: measured TCP poses at the query and P-1 earlier queries, relative to
  the base reference at the query (pose9 of ``inv(T_base) @ T_meas``); with
  ``base_action=False`` (the contact-blind arm) relative to the measured pose at the query
  instead, so no base command enters the input;
- ``wrench`` ``(32, 6)``: the contact wrench every 4th row, ending at the last row ≤ the query
  that is a multiple of 4 (the stack samples its force ring on those ticks);
- ``actions`` ``(5, 15)``: the labels (delta pose9, smoothed contact wrench) at the 5 frame
  times ``query + (k + 1) · 20 ms``; ``(5, 9)`` without force.

``T_base`` is the reference the labels were made against: ``robot/pose_ref`` for data
collected without a residual, the interpolated ``base_commands`` otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from crdagger import geometry
from crdagger.data.samplers import SamplerConfig, sample_weights
from crdagger.policies.residual import ResidualGeometry
from crdagger.training.datasets import episode_images, training_episodes, wrench_windows

ROBOT_FIELDS = ("t", "pose_meas", "pose_ref", "wrench_contact")
LABEL_FIELDS = ("delta_pose9", "wrench", "train")
EMBED_CHUNK = 256


class ResidualDataError(ValueError):
    """The data cannot train a residual (no labels, no corrections, wrong task, ...)."""


@dataclass
class ResidualDataConfig:
    use_force: bool = True
    base_action: bool = True
    """False: poses relative to the measured pose at the query, not the base command
    (:attr:`crdagger.policies.residual.ResidualConfig.base_action`)."""
    geometry: ResidualGeometry = field(default_factory=ResidualGeometry)
    """Horizon, pose history, force window and strides: the residual's own, so samples are
    built as the runtime stack builds its inputs (the rows per query follow from the robot
    stream's rate)."""
    sampler: SamplerConfig = field(default_factory=SamplerConfig)
    include_faulted: bool = False
    """Also train on episodes collected under a sensor or controller fault (``meta.fault``)."""
    max_episodes: int | None = None
    """Only the first k training episodes (stores in order, each in episode order; None: all)."""


@dataclass
class ResidualData:
    embedding: torch.Tensor
    poses: torch.Tensor
    wrench: torch.Tensor | None
    actions: torch.Tensor
    episode: np.ndarray
    """Global episode id of each sample (store index * 1e6 + episode), for the split."""
    times_s: np.ndarray
    weights: np.ndarray
    n_nan_masked: int = 0
    sources: list[dict] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.actions)

    def subset(self, idx: np.ndarray) -> ResidualData:
        t = torch.as_tensor(idx)
        return ResidualData(
            self.embedding[t],
            self.poses[t],
            None if self.wrench is None else self.wrench[t],
            self.actions[t],
            self.episode[idx],
            self.times_s[idx],
            self.weights[idx],
            self.n_nan_masked,
            self.sources,
        )

    def tensors(self) -> dict[str, torch.Tensor]:
        out = {"embedding": self.embedding, "poses": self.poses, "actions": self.actions}
        if self.wrench is not None:
            out["wrench"] = self.wrench
        return out


def force_window_rows(q: np.ndarray, g: ResidualGeometry, n: int) -> np.ndarray:
    """``(len(q), force_window)``: the robot rows of the force input at query rows ``q`` of an
    episode of ``n`` rows, oldest first: ``wrench_stride`` apart, ending at the newest row at
    or before the query that is a multiple of the stride (the ticks the runtime stack samples
    its ring on), the episode's first row repeated before it."""
    last = q - q % g.wrench_stride
    return np.clip(
        last[:, None] - g.wrench_stride * np.arange(g.force_window)[::-1][None], 0, n - 1
    )


def _base_poses(store, i: int, t: np.ndarray, pose_ref: np.ndarray, reference: str) -> np.ndarray:
    if reference == "base_commands":
        from crdagger.data.decompose import base_reference

        b = store.read(i, "base_commands")
        return base_reference(t, b["t"], b["poses"], b["pose_t"])
    return geometry.pose7_to_matrix(pose_ref)


def _embeddings(base, store, i: int, t_obs, frames: np.ndarray, h_rows: np.ndarray) -> np.ndarray:
    """``base.encode`` of each query's history ``frames[h_rows]`` (``h_rows (Q, To)``), with
    the episode's camera frames for an image base; ``(Q, E)``."""
    from crdagger.policies.base import ObsFrames

    uniq, inverse = np.unique(h_rows, axis=0, return_inverse=True)
    images = None
    if getattr(base, "image_shape", None) is not None:
        images = episode_images(store, i, np.asarray(t_obs, dtype=np.float64))
    out = []
    for a in range(0, len(uniq), EMBED_CHUNK):
        rows = uniq[a : a + EMBED_CHUNK]
        hist = frames[rows] if images is None else ObsFrames(frames[rows], images[rows])
        out.append(base.encode(hist))
    return np.concatenate(out)[inverse.reshape(-1)]


def build_residual_data(stores, base, cfg: ResidualDataConfig, task: str) -> ResidualData:
    """Samples from every ``train`` query frame of every store (see the module docstring).

    ``base``: a :class:`crdagger.policies.base.BasePolicy` (its encoder gives the embedding).
    Raises :class:`ResidualDataError` naming the store when labels or corrections are missing.
    """
    g = cfg.geometry
    rows_per_query = None
    emb, poses, wrench, actions, ep_ids, times, onsets = [], [], [], [], [], [], {}
    n_nan = 0
    sources = []
    left = cfg.max_episodes
    for s_idx, store in enumerate(stores):
        if store.task != task:
            raise ResidualDataError(f"store {store.path} holds task {store.task!r}, not {task!r}")
        if not store.has_labels():
            raise ResidualDataError(
                f"store {store.path} has no labels: run `crdagger decompose {store.path}` first"
            )
        info = store.labels_info() or {}
        reference = (info.get("config") or {}).get("reference", "pose_ref")
        n_before = len(actions)
        used = []
        episodes = training_episodes(store, cfg.include_faulted)
        if left is not None:  # the first k of all stores together: nested subsets for k < k'
            episodes, left = episodes[:left], max(0, left - len(episodes))
        for i in episodes:
            try:
                lab = store.read(i, "labels", LABEL_FIELDS)
            except Exception:  # episodes added after decomposition have no labels
                continue
            if rows_per_query is None:  # 10 at 500 Hz and the default 20 ms period
                t_rob = store.read(i, "robot", ["t"])["t"]
                rows_per_query = g.query_ticks(float(np.median(np.diff(t_rob))))
            q = np.arange(0, len(lab["train"]), rows_per_query)
            q = q[lab["train"][q] == 1]
            if len(q) == 0:
                continue
            rob = store.read(i, "robot", ROBOT_FIELDS)
            obs = store.read(i, "obs")
            n = len(rob["t"])
            T_meas = geometry.pose7_to_matrix(rob["pose_meas"])
            T_base = _base_poses(store, i, rob["t"], rob["pose_ref"], reference)
            # Inputs at the query rows.
            hist_rows = (
                q[:, None]
                - rows_per_query * g.pose_history_stride * np.arange(g.pose_history)[::-1][None]
            )
            hist_rows = np.clip(hist_rows, 0, n - 1)
            # The pose input's reference: the base command, or (contact-blind) the newest
            # measured pose, hist_rows[:, -1] == q, as the stack's newest ring entry.
            T_ref = T_base[q] if cfg.base_action else T_meas[q]
            rel = np.einsum("qij,qhjk->qhik", geometry.invert(T_ref), T_meas[hist_rows])
            poses.append(geometry.matrix_to_pose9(rel))
            if cfg.use_force:
                wrench.append(rob["wrench_contact"][force_window_rows(q, g, n)])
            # Embeddings from the obs history at each query.
            j = np.searchsorted(obs["t"], rob["t"][q], side="right") - 1
            j = np.clip(j, 0, len(obs["t"]) - 1)
            To = base.n_obs_steps
            h_rows = np.clip(j[:, None] - np.arange(To)[::-1][None], 0, None)
            frames = np.asarray(obs["obs"], dtype=np.float32)
            if getattr(base, "force_window", 0):  # a base with force input: its wrench window
                ww = wrench_windows(
                    obs["t"], rob["t"], rob["wrench_contact"], base.force_window, base.force_stride
                )
                frames = np.concatenate([frames.reshape(len(frames), -1), ww], axis=1)
            emb.append(_embeddings(base, store, i, obs["t"], frames, h_rows))
            # Labels at the 5 frame times.
            a_rows = np.clip(
                q[:, None] + rows_per_query * (np.arange(g.horizon)[None] + 1), 0, n - 1
            )
            a = lab["delta_pose9"][a_rows]
            if cfg.use_force:
                a = np.concatenate([a, lab["wrench"][a_rows]], axis=-1)
            actions.append(a)
            gid = s_idx * 1_000_000 + i
            ep_ids.append(np.full(len(q), gid))
            times.append(rob["t"][q])
            onsets[gid] = np.asarray(store.label_attrs(i).get("onset_t", []), dtype=float)
            used.append(i)
        if len(actions) == n_before:
            raise ResidualDataError(
                f"store {store.path} has no correction frames to train on: collect corrections "
                f"with `crdagger collect --mode delta --task {task}` (and `crdagger decompose`)"
            )
        sources.append({"path": str(store.path), "episodes": used, "reference": reference})
    P = np.concatenate(poses).astype(np.float32)
    A = np.concatenate(actions).astype(np.float32)
    E = np.concatenate(emb).astype(np.float32)
    ep = np.concatenate(ep_ids)
    t = np.concatenate(times)
    W = np.concatenate(wrench).astype(np.float32) if cfg.use_force else None
    keep = np.isfinite(P).all(axis=(1, 2)) & np.isfinite(A).all(axis=(1, 2))
    if W is not None:
        keep &= np.isfinite(W).all(axis=(1, 2))
    n_nan = int((~keep).sum())
    if n_nan:
        P, A, E, ep, t = P[keep], A[keep], E[keep], ep[keep], t[keep]
        W = W[keep] if W is not None else None
    if len(A) == 0:
        raise ResidualDataError("every correction frame had non-finite inputs or labels")
    weights = sample_weights(t, ep, onsets, cfg.sampler)
    return ResidualData(
        torch.from_numpy(E),
        torch.from_numpy(P),
        None if W is None else torch.from_numpy(W),
        torch.from_numpy(A),
        ep,
        t,
        weights,
        n_nan,
        sources,
    )
