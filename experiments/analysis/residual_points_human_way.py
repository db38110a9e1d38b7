"""Before contact, does a residual push the way the person did? (issue 15, the image study)

    python experiments/analysis/residual_points_human_way.py data/ablations/update-method-<task>[-image]-<utc>

The question behind the wrist camera: a low-dim residual sees a pose estimate whose bias is
constant over an episode, so until the tool touches something nothing it observes says which
way the person will push; one that sees the scene at close range could. For every residual
model of the study (``compliant-residual-s*``, ``residual-s*``, ``residual-no-base-action-s*``),
on the study's labelled store: the samples where the person's correction moves the tool
sideways (the label's lateral translation, averaged over the horizon, over ``MIN_LATERAL_M``)
while nothing touches the tool (the newest wrench sample under ``CONTACT_N``), and of those the
share where the residual's own lateral output points the same way (positive dot product; 50%
is chance), with the mean cosine.

Two sets of such samples. ``onset``: the first pushed sample of each correction (the previous
query, 20 ms earlier, was not pushed): its label already holds the push (it spans the next
100 ms) but its inputs do not yet, so only what the residual sees of the scene can tell it the
direction — the deployment question. ``all``: every pushed sample; once the push moves the
tool, the inputs carry the push itself (under admittance the measured pose lags the base's
command by the person's force over the stiffness, and the tool's own motion shows it), so a
residual that reads its pose input points the person's way there whatever it sees (measured:
~99% on the low-dim gear), which says nothing about deployment, where no one pushes.

Reported separately for the episodes the model was
validated on (held out from its fit: the split :func:`crdagger.training.residual.train_residual`
made, reproduced from the model's seed; the best checkpoint was chosen on them, so they are
not wholly unseen) and those it was fitted on.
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
ARMS = ("compliant-residual", "residual", "residual-no-base-action")


def _lateral(actions: torch.Tensor) -> torch.Tensor:
    """``(B, 2)``: the translation's first two components, averaged over the horizon."""
    return actions[..., :2].mean(dim=1)


def agreement(model_dir: Path, store: EpisodeStore) -> dict[str, tuple[int, float, float]]:
    """``{"<held out | fitted>, <onset | all>": (n samples, share pointing the person's way,
    mean cosine)}``."""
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
    free = data.wrench[:, -1, :3].norm(dim=-1) < CONTACT_N
    pushed = human.norm(dim=-1) > MIN_LATERAL_M
    cos = torch.nn.functional.cosine_similarity(own, human, dim=-1)
    episodes = sorted(set(data.episode.tolist()))
    _, val_eps = split_episodes(episodes, info.raw["fit"]["val_fraction"], info.raw["fit"]["seed"])
    held = torch.as_tensor(np.isin(data.episode, val_eps))
    onset = pushed & ~_previous(pushed, data.episode, data.times_s)
    out = {}
    for name, part in (("held out", held), ("fitted", ~held)):
        for which, sel in (("onset", onset), ("all", pushed)):
            m = free & sel & part
            n = int(m.sum())
            out[f"{name}, {which}"] = (
                n,
                float((cos[m] > 0).float().mean()) if n else float("nan"),
                float(cos[m].mean()) if n else float("nan"),
            )
    return out


def _previous(flag: torch.Tensor, episode: np.ndarray, t: np.ndarray) -> torch.Tensor:
    """Per sample: ``flag`` of the sample one query earlier in the same episode (False for an
    episode's first sample)."""
    prev = torch.zeros_like(flag)
    order = np.lexsort((t, episode))
    same = torch.as_tensor(episode[order][1:] == episode[order][:-1])
    idx = torch.as_tensor(order)
    prev[idx[1:]] = flag[idx[:-1]] & same
    return prev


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
                        f"{model_dir.name:28s} {part:16s} n={n:5d} pre-contact pushed | "
                        f"pointing the person's way {share:6.1%} | mean cosine {cos:+.2f}"
                    )


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(sys.argv[1])
