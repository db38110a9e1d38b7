"""Before contact, does a residual push the way the person did? (issue 15, the image study)

    python experiments/analysis/residual_points_human_way.py data/ablations/update-method-<task>[-image]-<utc>

The question behind the wrist camera: a low-dim residual sees a pose estimate whose bias is
constant over an episode, so until the tool touches something nothing it observes says which
way the person will push; one that sees the scene at close range could. For every residual
model of the study (``compliant-residual-s*``, ``residual-s*``, ``residual-no-base-action-s*``),
on the study's labelled store, nothing touching the tool (the newest wrench sample under
``CONTACT_N``): the share of samples where the residual's lateral output (its first two
translation components, averaged over the horizon) points the person's way (positive dot
product; 50% is chance), and the mean cosine. Two sets of samples:

- ``before``: the residual's queries in the ``BEFORE_S`` before each correction's first touch
  (``meta.extra["corrections"]``' ``start_s``, where the person's force begins), against the
  direction of the person's correction ``AHEAD_S`` into it (the label of the query there). Its
  inputs are built from rows before the push, so only what the residual sees of the scene can
  tell it the direction — the deployment question, where no one pushes.
- ``during``: every query whose label moves the tool sideways by over ``MIN_LATERAL_M``, against
  its own label. Once the push moves the tool the inputs carry the push itself (under admittance
  the measured pose lags the base's command by the person's force over the stiffness, and the
  tool's own motion shows it), so a residual that reads its pose input points the person's way
  there whatever it sees; it says what the residual fits, not what it foresees.

Each is split into the episodes the model was validated on (held out from its fit: the split
:func:`crdagger.training.residual.train_residual` made, reproduced from the model's seed; the
best checkpoint was chosen on them, so they are not wholly unseen) and those it was fitted on.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

from crdagger.data.store import EpisodeStore
from crdagger.policies.base import BasePolicy
from crdagger.policies.checkpoint import load_policy, read_checkpoint
from crdagger.training.datasets import split_episodes
from crdagger.training.residual_data import ResidualDataConfig, build_residual_data

CONTACT_N = 1.0
MIN_LATERAL_M = 0.001
BEFORE_S = 0.06
AHEAD_S = 0.1
ARMS = ("compliant-residual", "residual", "residual-no-base-action")


def _lateral(actions: torch.Tensor) -> torch.Tensor:
    """``(B, 2)``: the translation's first two components, averaged over the horizon."""
    return actions[..., :2].mean(dim=1)


def before_pairs(
    store: EpisodeStore, episode: np.ndarray, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``(query, target)`` sample indices: each query in the ``BEFORE_S`` before a correction
    starts, and the sample ``AHEAD_S`` after that start in the same episode."""
    queries, targets = [], []
    for g in np.unique(episode):
        rows = np.flatnonzero(episode == g)
        rows = rows[np.argsort(t[rows])]
        meta = store.meta(int(g % 1_000_000))  # global id: store index * 1e6 + episode
        for c in meta.extra.get("corrections", []):
            s = float(c["start_s"])
            pre = rows[(t[rows] > s - BEFORE_S) & (t[rows] <= s)]
            k = rows[np.argmin(np.abs(t[rows] - (s + AHEAD_S)))]
            queries += pre.tolist()
            targets += [k] * len(pre)
    return np.asarray(queries, dtype=int), np.asarray(targets, dtype=int)


def agreement(model_dir: Path, store: EpisodeStore) -> dict[str, tuple[int, float, float]]:
    """``{"<held out | fitted>, <before | during>": (samples, share pointing the person's
    way, mean cosine)}``."""
    info = read_checkpoint(model_dir)
    cfg = info.model_config
    base = BasePolicy.load(info.raw["base_checkpoint"], expect_task=store.task)
    data = build_residual_data(
        [store],
        base,
        ResidualDataConfig(use_force=True, base_action=cfg.get("base_action", True)),
        store.task,
    )
    model = load_policy(model_dir)
    with torch.no_grad():
        y = model.predict(data.embedding, data.poses, data.wrench if cfg["use_force"] else None)
    human, own = _lateral(data.actions), _lateral(y)
    free = (data.wrench[:, -1, :3].norm(dim=-1) < CONTACT_N).numpy()
    episodes = sorted(set(data.episode.tolist()))
    _, val_eps = split_episodes(episodes, info.raw["fit"]["val_fraction"], info.raw["fit"]["seed"])
    held = np.isin(data.episode, val_eps)
    q, k = before_pairs(store, data.episode, data.times_s)
    during = np.flatnonzero((human.norm(dim=-1) > MIN_LATERAL_M).numpy())
    sets = {"before": (q, k), "during": (during, during)}
    out = {}
    for name, part in (("held out", held), ("fitted", ~held)):
        for which, (qi, ti) in sets.items():
            keep = free[qi] & part[qi] & (human[ti].norm(dim=-1) > 0).numpy()
            qi, ti = qi[keep], ti[keep]
            cos = torch.nn.functional.cosine_similarity(own[qi], human[ti], dim=-1)
            n = len(qi)
            out[f"{name}, {which}"] = (
                n,
                float((cos > 0).float().mean()) if n else float("nan"),
                float(cos.mean()) if n else float("nan"),
            )
    return out


def main(study_dir: str) -> None:
    study = Path(study_dir)
    labels = sorted((study / "stores").glob("labels-*.zarr"))
    if not labels:
        sys.exit(
            f"{study} has no labelled store (stores/labels-*.zarr): is it a shared-store study?"
        )
    store = EpisodeStore.open(labels[0])
    for arm in ARMS:
        for model_dir in sorted((study / "models").glob(f"{arm}-s*")):
            if model_dir.name.removeprefix(f"{arm}-s").isdigit():
                for part, (n, share, cos) in agreement(model_dir, store).items():
                    print(
                        f"{model_dir.name:28s} {part:16s} n={n:5d} before contact | "
                        f"pointing the person's way {share:6.1%} | mean cosine {cos:+.2f}"
                    )


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(sys.argv[1])
