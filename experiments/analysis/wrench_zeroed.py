"""Does an arm with force input use the force, and is the force what makes or breaks it?

    python experiments/analysis/wrench_zeroed.py data/ablations/<study>-<task>-<utc> [ARM]

ARM is any trained arm of the study (default ``force-base``, the update-method study's base
with force input; ``compliant-residual``; a decomposition study's ``zero-label``...). For
every ``ARM-s*`` model of the study: evaluate it again on its own arm's
episodes (the study's cases, seed and batch, so every pair meets the same case, noise and
perception bias) with every wrench window its networks see zeroed, i.e. the window they see
in free space all the time, and compare, pooled over seeds with the study's paired bootstrap,
the arm with its wrench against the same networks with the wrench zeroed, and against the
study's base. If the zeroed arm falls back to the base's rate, the force input is what lifted
it; if it keeps its rate, the lift came from its own (per-seed) training, not from force; if
it rises, the force input is what broke it (the cable's compliant residual, docs/training.md
session 9).

The zeroed rollouts are stored beside the study's (``analysis/ARM-wrench-zeroed-s<N>.zarr``)
and reused on a second run.
"""

from __future__ import annotations

import sys
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from crdagger.data.faults import failed_by
from crdagger.data.store import EpisodeStore
from crdagger.evaluation.evaluate import EvalConfig, evaluate_arms
from crdagger.policies.base import BasePolicy
from crdagger.policies.checkpoint import read_checkpoint
from crdagger.policies.residual_runner import ResidualRunner
from crdagger.reports.ablation import ArmEval, paired_comparison
from crdagger.runtime.policies import PolicySpec
from crdagger.sim.tasks import get_task
from crdagger.studies.ablate import AblationState, arm_evals

ZEROED = "wrench-zeroed"


@contextmanager
def wrench_zeroed():
    """Every network sees a zero wrench window: the base with force input, and the residual
    (networks without force input are unchanged)."""
    frame, predict = BasePolicy.frame, ResidualRunner.predict_episodes

    def zeroed_frame(self, obs, wrench=None):
        return frame(self, obs, None if wrench is None else np.zeros_like(wrench))

    def zeroed_predict(runners, inputs):
        inputs = [(e, p, None if w is None else np.zeros_like(w)) for e, p, w in inputs]
        return predict(runners, inputs)

    BasePolicy.frame = zeroed_frame
    ResidualRunner.predict_episodes = staticmethod(zeroed_predict)
    try:
        yield
    finally:
        BasePolicy.frame = frame
        ResidualRunner.predict_episodes = staticmethod(predict)


def policy_of(model: str) -> PolicySpec:
    """A base checkpoint alone, or a residual over the base it was trained on."""
    info = read_checkpoint(model)
    if info.kind != "residual":
        return PolicySpec(model)
    return PolicySpec(info.raw["base_checkpoint"], model)


def zeroed_eval(study: Path, arm: ArmEval, model: str) -> Path:
    """The arm's ``model`` re-run on ``arm``'s episodes with its wrench zeroed (stored once,
    then reused)."""
    out = study / "analysis" / f"{arm.arm}-{ZEROED}-s{arm.seed}.zarr"
    if out.exists():
        return out
    arm_store = EpisodeStore.open(arm.store)
    out.parent.mkdir(exist_ok=True)
    with wrench_zeroed():
        evaluate_arms(
            get_task(arm_store.task),
            [policy_of(model)],
            EvalConfig(episodes=len(arm_store.episode_ids), seed=arm.seed, workers=1),
            out,
        )
    return out


def main(study_dir: str, name: str = "force-base") -> None:
    study = Path(study_dir)
    state = AblationState.load(study)
    evals = arm_evals(state)
    chosen = [a for a in evals if a.arm == name]
    trained = sorted({a.arm for a in evals if "model" in state.outputs[f"{a.arm}-s{a.seed}"]})
    if not chosen or name not in trained:
        sys.exit(
            f"{study} has no evaluated, trained {name} arm; its trained arms: "
            f"{', '.join(trained) or 'none'} (or run the study, `--resume` it)"
        )
    base = {a.seed: a for a in evals if a.arm == "base"}
    arms = []
    for a in chosen:
        model = state.outputs[f"{name}-s{a.seed}"]["model"]
        arms += [a, ArmEval(ZEROED, a.seed, zeroed_eval(study, a, model)), base[a.seed]]
    rep = paired_comparison(arms, against=name)
    seeds = ", ".join(str(a.seed) for a in chosen)
    for _, r in rep.tables["paired"].iterrows():
        n = int(r["pairs"])
        print(
            f"{r['arm']:14s} vs {name}: {r['rate'] * n:.0f}/{n} vs {r['reference_rate'] * n:.0f}/{n}, "
            f"difference {r['difference']:+.1%} [{r['ci_low']:+.1%}, {r['ci_high']:+.1%}] "
            f"({r['wins']} won, {r['losses']} lost), seeds {seeds}"
        )
    for arm, mix in rep.summary.get("failure_modes", {}).items():
        print(failed_by(arm, mix))


if __name__ == "__main__":
    if len(sys.argv) not in (2, 3):
        sys.exit(__doc__)
    main(*sys.argv[1:])
