"""Does a compliant residual use its force input? (docs/training.md, session 3)

    python experiments/analysis/force_sensitivity.py data/ablations/update-method-<task>-<utc>
    python experiments/analysis/force_sensitivity.py data/ablations/correction-budget-<...> '*-episodes-s*'

For every ``compliant-residual-s*`` model of the study (or those matching the pattern given:
correction-budget's compliant residuals are ``<k>-episodes-s<seed>``), on up to 4000 of its training samples
(the study's labelled store, the model's own frozen base): how far its translation output moves
when the force window is zeroed or shuffled across samples, beside the output and label sizes,
split by whether the tool touches anything (last wrench sample over 1 N). Then its gain: how far
the translation output moves when a 1 N step is added to each contact-force axis over the
newest 8 samples of the window (32 ms, as a sudden contact would), beside the spread of the
contact force it was trained on. A gain of several mm per N on a task whose training forces
spread ~0.05 N is an extrapolation: the residual's own motion can make a newton (cable
routing, docs/training.md session 9).
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

from crdagger.data.store import EpisodeStore
from crdagger.policies.base import BasePolicy
from crdagger.policies.checkpoint import load_policy, read_checkpoint
from crdagger.training.residual_data import ResidualDataConfig, build_residual_data

CONTACT_N = 1.0
TRANSLATION, WRENCH = slice(0, 3), slice(9, 12)
STEP_SAMPLES = 8


def _mm(x: torch.Tensor) -> float:
    return float(x.mean()) * 1e3


def _moved(y: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
    """Per sample: mean over the horizon of the translation difference [m]."""
    return (y[..., TRANSLATION] - other[..., TRANSLATION]).norm(dim=-1).mean(-1)


def main(study_dir: str, pattern: str = "compliant-residual-s*") -> None:
    study = Path(study_dir)
    (labels,) = sorted((study / "stores").glob("labels-*.zarr"))[:1]
    store = EpisodeStore.open(labels)
    samples: dict[str, tuple[torch.Tensor, ...]] = {}  # per base checkpoint: built once
    for model_dir in sorted((study / "models").glob(pattern)):
        base_dir = read_checkpoint(model_dir).raw["base_checkpoint"]
        if base_dir not in samples:
            base = BasePolicy.load(base_dir, expect_task=store.task)
            data = build_residual_data(
                [store], base, ResidualDataConfig(use_force=True), store.task
            )
            idx = torch.randperm(len(data), generator=torch.Generator().manual_seed(0))[:4000]
            samples[base_dir] = (
                data.embedding[idx],
                data.poses[idx],
                data.wrench[idx],
                data.actions[idx],
            )
        E, P, W, A = samples[base_dir]
        model = load_policy(model_dir)
        y = model.predict(E, P, W)
        zeroed = model.predict(E, P, torch.zeros_like(W))
        shuffled = model.predict(
            E, P, W[torch.randperm(len(W), generator=torch.Generator().manual_seed(1))]
        )
        by_zero, by_shuffle = (_moved(y, other) for other in (zeroed, shuffled))
        contact = W[:, -1, :3].norm(dim=-1) > CONTACT_N
        for name, m in (("in contact", contact), ("in the air", ~contact)):
            if not m.any():
                continue
            print(
                f"{model_dir.name:22s} {name:10s} n={int(m.sum()):4d} | translation out "
                f"{_mm(y[m][..., TRANSLATION].norm(dim=-1)):.2f} mm (label "
                f"{_mm(A[m][..., TRANSLATION].norm(dim=-1)):.2f}), moved by zeroing the force "
                f"{_mm(by_zero[m]):.2f} mm, by shuffling it {_mm(by_shuffle[m]):.2f} mm "
                f"| target wrench {float(y[m][..., WRENCH].norm(dim=-1).mean()):.2f} N (label "
                f"{float(A[m][..., WRENCH].norm(dim=-1).mean()):.2f})"
            )
        gains = []
        for axis in range(3):
            moved = []
            for sign in (1.0, -1.0):
                stepped = W.clone()
                stepped[:, -STEP_SAMPLES:, axis] += sign
                moved.append(_mm(_moved(model.predict(E, P, stepped), y)))
            gains.append(f"{'xyz'[axis]} {max(moved):.1f}")
        spread = ", ".join(f"{'xyz'[a]} {float(W[..., a].std()):.3f}" for a in range(3))
        print(
            f"{model_dir.name:22s} gain to a 1 N step [mm/N]: {', '.join(gains)} | training "
            f"contact force std [N]: {spread}"
        )


if __name__ == "__main__":
    if len(sys.argv) not in (2, 3):
        sys.exit(__doc__)
    main(*sys.argv[1:])
