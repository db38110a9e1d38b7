"""Does the base with force input use the force, or is its lift another training's luck?

    python experiments/analysis/force_base_wrench_zeroed.py data/ablations/update-method-<task>-<utc>

For every ``force-base-s*`` model of an update-method study: evaluate it again on its own arm's
episodes (the study's cases, seed and batch, so every pair meets the same case, noise and
perception bias) with its wrench window zeroed, i.e. the window it sees in free space all the
time, and compare, pooled over seeds with the study's paired bootstrap, the force-base with its
wrench against the same network with the wrench zeroed, and against the study's base. If the
zeroed network falls back to the base's rate, the force input is what lifted it; if it keeps
its rate, the lift came from its own (per-seed) training, not from force.

The zeroed rollouts are stored beside the study's (``analysis/force-base-wrench-zeroed-s<N>.zarr``)
and reused on a second run.
"""

from __future__ import annotations

import sys
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from crdagger.data.store import EpisodeStore
from crdagger.evaluation.evaluate import EvalConfig, evaluate_arms
from crdagger.policies.base import BasePolicy
from crdagger.reports.ablation import ArmEval, paired_comparison
from crdagger.runtime.policies import PolicySpec
from crdagger.sim.tasks import get_task
from crdagger.studies.ablate import AblationState, arm_evals

ARM = "force-base"
ZEROED = "wrench-zeroed"


@contextmanager
def wrench_zeroed():
    """Every base with force input sees a zero wrench window (a base without one is unchanged)."""
    frame = BasePolicy.frame

    def zeroed(self, obs, wrench=None):
        return frame(self, obs, None if wrench is None else np.zeros_like(wrench))

    BasePolicy.frame = zeroed
    try:
        yield
    finally:
        BasePolicy.frame = frame


def zeroed_eval(study: Path, arm: ArmEval, model: str) -> Path:
    """The force base ``model`` re-run on ``arm``'s episodes with its wrench zeroed (stored
    once, then reused)."""
    out = study / "analysis" / f"{ARM}-{ZEROED}-s{arm.seed}.zarr"
    if out.exists():
        return out
    arm_store = EpisodeStore.open(arm.store)
    out.parent.mkdir(exist_ok=True)
    with wrench_zeroed():
        evaluate_arms(
            get_task(arm_store.task),
            [PolicySpec(model)],
            EvalConfig(episodes=len(arm_store.episode_ids), seed=arm.seed, workers=1),
            out,
        )
    return out


def main(study_dir: str) -> None:
    study = Path(study_dir)
    state = AblationState.load(study)
    evals = arm_evals(state)
    force = [a for a in evals if a.arm == ARM]
    if not force:
        sys.exit(f"{study} has no evaluated {ARM} arm: run (or `--resume`) the update-method study")
    base = {a.seed: a for a in evals if a.arm == "base"}
    arms = []
    for a in force:
        model = state.outputs[f"{ARM}-s{a.seed}"]["model"]
        arms += [a, ArmEval(ZEROED, a.seed, zeroed_eval(study, a, model)), base[a.seed]]
    rep = paired_comparison(arms, against=ARM)
    seeds = ", ".join(str(a.seed) for a in force)
    for _, r in rep.tables["paired"].iterrows():
        n = int(r["pairs"])
        print(
            f"{r['arm']:14s} vs {ARM}: {r['rate'] * n:.0f}/{n} vs {r['reference_rate'] * n:.0f}/{n}, "
            f"difference {r['difference']:+.1%} [{r['ci_low']:+.1%}, {r['ci_high']:+.1%}] "
            f"({r['wins']} won, {r['losses']} lost), seeds {seeds}"
        )


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(sys.argv[1])
