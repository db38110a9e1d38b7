"""Run a scripted policy over many cases: demos for the base policy, or a measurement of the
expert / degraded expert on the fixed test cases. Each finished episode goes to ``on_episode``
(e.g. the episode store's writer), so nothing accumulates in RAM."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from crdagger.runtime.episode import EpisodeRecording, RuntimeConfig, run_episode
from crdagger.sim.tasks.base import Case, Task

Scripted = Literal["expert", "degraded"]
"""``expert``: privileged state + force rules; ``degraded``: noisy observations, no force."""
Cases = Literal["train", "test"]


@dataclass
class CollectConfig:
    """Attributes:
    policy: which scripted policy runs.
    episodes: how many episodes (with ``cases="test"``: at most the test list, cycled if more).
    cases: ``train`` = fresh cases from the training distribution; ``test`` = the fixed list.
    seed: seeds case sampling, expert variation and observation noise.
    case_seed: with ``cases="test"``, draw a fresh list from the test distribution with this
        seed instead of the fixed one.
    runtime: loop settings.
    """

    policy: Scripted = "expert"
    episodes: int = 10
    cases: Cases = "train"
    seed: int = 0
    case_seed: int | None = None
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)

    def __post_init__(self):
        if self.policy not in ("expert", "degraded"):
            raise ValueError(f"policy must be 'expert' or 'degraded', got {self.policy!r}")
        if self.cases not in ("train", "test"):
            raise ValueError(f"cases must be 'train' or 'test', got {self.cases!r}")
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes}")


@dataclass
class CollectSummary:
    """Per-episode stage results (ordered) and wall time."""

    stages: tuple[str, ...]
    results: list[dict[str, bool]] = field(default_factory=list)
    wall_s: float = 0.0

    def rates(self) -> dict[str, tuple[int, int, float, float]]:
        """stage -> (successes, n, Wilson 95% low, high)."""
        from scipy.stats import binomtest

        n = len(self.results)
        out = {}
        for s in self.stages:
            k = sum(r[s] for r in self.results)
            ci = binomtest(k, n).proportion_ci(method="wilson") if n else None
            out[s] = (k, n, ci.low if ci else 0.0, ci.high if ci else 0.0)
        return out


def plan_cases(task: Task, cfg: CollectConfig) -> list[tuple[Case, int]]:
    """``(case, episode seed)`` for every episode, fixed by ``cfg.seed``."""
    rng = np.random.default_rng(cfg.seed)
    if cfg.cases == "test":
        tc = task.test_cases(case_seed=cfg.case_seed)
        cases = [tc[i % len(tc)] for i in range(cfg.episodes)]
    else:
        cases = [task.sample_training_case(rng) for _ in range(cfg.episodes)]
    return [(c, int(rng.integers(2**31))) for c in cases]


def collect(
    task: Task,
    cfg: CollectConfig,
    on_episode: Callable[[int, EpisodeRecording], None] | None = None,
) -> CollectSummary:
    """Run ``cfg.episodes`` episodes; returns the stage-wise summary."""
    import time

    summary = CollectSummary(stages=task.stages)
    t0 = time.perf_counter()
    privileged = cfg.policy == "expert"
    mode = "expert" if privileged else "none"
    for i, (case, seed) in enumerate(plan_cases(task, cfg)):
        policy = task.expert(
            case,
            np.random.default_rng(seed + 1),
            source="privileged" if privileged else "observed",
            use_force=privileged,
        )
        rec = run_episode(task, case, policy, seed=seed, config=cfg.runtime, mode=mode)
        rec.meta["policy"] = "expert" if privileged else "degraded-expert"
        summary.results.append(rec.stage_results)
        if on_episode is not None:
            on_episode(i, rec)
    summary.wall_s = time.perf_counter() - t0
    return summary
