"""Collect episodes: demos, plain rollouts, and the three kinds of correction data.

Modes (``CollectConfig.mode``; paper §5.3 "Correction data collection methods"):

- ``expert``: privileged scripted expert demos (for the base policy);
- ``none``: the policy alone (rollouts; also what evaluation runs);
- ``delta``: on-policy delta corrections — the policy keeps running, the simulated human pushes
  the handle through the admittance controller (the paper's method);
- ``takeover``: HG-DAgger as the paper implemented it — button down clears the command buffer
  and zeroes the stiffness, the human drives; button up resumes the policy;
- ``offline``: observe-then-collect — roll the policy out alone, note the cases where it
  failed, then record fresh expert demos from those initial conditions (same case, a new seed
  for the expert's variation and the noise);
- ``whole_episode`` (K, with delta): K of the episodes hold the button from start to end
  (the paper's second decomposition strategy: 15 of 50), spread evenly
  (:func:`is_whole_episode`) so that the first k episodes of a store hold their share
  (k·K/N rounded down): a correction-budget prefix trains on the same recipe as the whole.

Each finished episode goes to ``on_episode`` (e.g. the store writer), so nothing accumulates.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from crdagger.runtime.episode import EpisodeRecording, Rollout, RuntimeConfig, run_lockstep
from crdagger.runtime.policies import SCRIPTED, PolicyFactory, PolicySpec
from crdagger.sim.tasks.base import Case, Task

MODES = ("expert", "none", "delta", "takeover", "offline")
CASE_SETS = ("train", "deploy", "test")


@dataclass
class CollectConfig:
    """Attributes:
    mode: see the module docstring.
    policy: what runs under the controller (``expert``, ``degraded-expert`` or a checkpoint);
        ignored for ``mode="expert"``.
    residual: a residual checkpoint on top of a base checkpoint (DAgger rounds > 1).
    episodes: how many episodes to store (with ``cases="test"``: the test list, cycled).
    cases: ``train`` = fresh cases from the training distribution (where demos come from);
        ``deploy`` = fresh cases from the test distribution (:meth:`Task.deployment_cases`:
        where the policy is deployed, fails and is corrected — the paper collects its
        corrections there); ``test`` = the fixed evaluation list. Default (None): ``train``
        for expert demos, ``deploy`` for every other mode.
    seed: seeds case sampling, policy/expert variation, observation noise and the human.
    case_seed: with ``cases="test"``, draw a fresh list from the test distribution.
    whole_episode: with ``delta``, this many episodes are corrected throughout, spread evenly
        over the run (:func:`is_whole_episode`).
    max_rollouts: ``offline``: at most this many observation rollouts to find failures.
    first_episode: episodes already in the store being appended to. Case and episode-seed
        draws for an append come from ``(seed, first_episode)``, so appending with the same
        seed does not repeat the store's cases; 0 (a new store) keeps the draws of ``seed``.
    batch: episodes run in lockstep (:func:`crdagger.runtime.episode.run_lockstep`), their
        policy networks called once per tick for all; None: the evaluation's batch for a
        trained policy, 1 for the scripted ones (nothing to batch). Scripted episodes are the
        same bit for bit at any batch; a trained policy's differ at float rounding. A batch
        is stored when its last episode ends.
    runtime: loop settings (``runtime.faults`` injects sensor faults).
    """

    mode: str = "expert"
    policy: str = "degraded-expert"
    residual: str | None = None
    episodes: int = 10
    cases: str | None = None
    seed: int = 0
    case_seed: int | None = None
    whole_episode: int = 0
    max_rollouts: int | None = None
    first_episode: int = 0
    batch: int | None = None
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"unknown mode {self.mode!r}; valid: {', '.join(MODES)}")
        if self.cases is None:
            self.cases = "train" if self.mode == "expert" else "deploy"
        if self.cases not in CASE_SETS:
            raise ValueError(f"cases must be one of {', '.join(CASE_SETS)}, got {self.cases!r}")
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes}")
        if not (0 <= self.whole_episode <= self.episodes):
            raise ValueError(f"whole_episode must be in [0, episodes], got {self.whole_episode}")
        if self.whole_episode and self.mode != "delta":
            raise ValueError("whole-episode corrections are a delta-mode option")
        if self.first_episode < 0:
            raise ValueError(f"first_episode must be >= 0, got {self.first_episode}")
        spec = PolicySpec(self.policy, self.residual)  # validates the policy in every mode
        self.spec = PolicySpec("expert") if self.mode == "expert" else spec
        if self.batch is None:
            from crdagger.evaluation.evaluate import DEFAULT_BATCH

            self.batch = 1 if self.spec.base in SCRIPTED else DEFAULT_BATCH
        if self.batch < 1:
            raise ValueError(f"batch must be >= 1, got {self.batch}")


@dataclass
class CollectSummary:
    """Per-episode stage results (ordered), correction counts and wall time."""

    stages: tuple[str, ...]
    results: list[dict[str, bool]] = field(default_factory=list)
    corrections: list[int] = field(default_factory=list)
    wall_s: float = 0.0
    policy_s: float = 0.0
    """Of ``wall_s``, the time spent asking the policies (the rest: simulation, the human,
    stores)."""
    rollouts_observed: int = 0
    failures_found: int = 0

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


def plan_cases(task: Task, cfg: CollectConfig, n: int | None = None) -> list[tuple[Case, int]]:
    """``(case, episode seed)`` for every episode, fixed by ``cfg.seed`` and
    ``cfg.first_episode``."""
    n = cfg.episodes if n is None else n
    first = cfg.first_episode
    rng = np.random.default_rng(cfg.seed if first == 0 else [cfg.seed, first])
    if cfg.cases == "test":
        tc = task.test_cases(case_seed=cfg.case_seed)
        cases = [tc[(first + i) % len(tc)] for i in range(n)]
    elif cfg.cases == "deploy":
        cases = task.deployment_cases(n, rng)
    else:
        cases = [task.sample_training_case(rng) for _ in range(n)]
    return [(c, int(rng.integers(2**31))) for c in cases]


WHOLE_EPISODE_SHARE = 0.3
"""The paper's share of whole-episode corrections in a delta batch (15 of 50, appendix), where a
task decomposes with the whole-episode strategy."""


def is_whole_episode(i: int, k: int, n: int) -> bool:
    """Whether episode ``i`` of ``n`` is one of the ``k`` whole-episode corrections: the k are
    spread evenly (episode i is one where floor(i·k/n) steps up), so every prefix of m episodes
    holds floor(m·k/n) of them. Putting them first, as collection did until session 14, made a
    short prefix all whole-episode and a correction-budget store carry none."""
    return (i + 1) * k // n > i * k // n


def make_human(task: Task, mode: str, seed: int):
    from crdagger.human.corrector import SimulatedHuman
    from crdagger.human.cues import cue_for

    cue = cue_for(task)
    return SimulatedHuman(cue, cue.human, mode=mode, seed=seed)


def collect(
    task: Task,
    cfg: CollectConfig,
    on_episode: Callable[[int, EpisodeRecording], None] | None = None,
    on_rollout: Callable[[int, EpisodeRecording], None] | None = None,
) -> CollectSummary:
    """Run the episodes of ``cfg``; returns the stage-wise summary of the stored episodes."""
    import time

    summary = CollectSummary(stages=task.stages)
    t0 = time.perf_counter()
    factory = PolicyFactory(task, cfg.spec)
    if cfg.mode == "offline":
        plan = offline_plan(task, cfg, factory, summary, on_rollout)
        factory = PolicyFactory(task, PolicySpec("expert"))
    else:
        plan = plan_cases(task, cfg)
    for b in range(0, len(plan), cfg.batch):
        rollouts = []
        for i, (case, seed) in enumerate(plan[b : b + cfg.batch], start=b):
            human = None
            mode = cfg.mode
            if cfg.mode in ("delta", "takeover"):
                whole = is_whole_episode(i, cfg.whole_episode, cfg.episodes)
                hmode = "whole-episode" if whole else cfg.mode
                human = make_human(task, hmode, seed + 2)
                mode = "whole-episode" if hmode == "whole-episode" else cfg.mode
            rollouts.append(Rollout(case, factory(case, seed), seed, human, mode))
        for i, rec in enumerate(
            run_lockstep(task, rollouts, factory.runtime_for(cfg.runtime)), start=b
        ):
            rec.meta["policy"] = cfg.spec.label
            summary.results.append(rec.stage_results)
            summary.corrections.append(len(rec.meta.get("corrections", [])))
            summary.policy_s += float(rec.meta.get("policy_s", 0.0))
            if on_episode is not None:
                on_episode(i, rec)
    summary.wall_s = time.perf_counter() - t0
    return summary


def offline_plan(task, cfg, factory, summary, on_rollout) -> list[tuple[Case, int]]:
    """Observe the policy on up to ``max_rollouts`` cases; return demo slots on the failures."""
    n = cfg.max_rollouts or 2 * cfg.episodes
    failed: list[tuple[Case, int]] = []
    plan = plan_cases(task, cfg, n)
    for b in range(0, n, cfg.batch):
        rollouts = [
            Rollout(c, factory(c, seed), seed, mode="none") for c, seed in plan[b : b + cfg.batch]
        ]
        # In order, as if one at a time: the rollouts past the last failure needed are dropped.
        for j, rec in enumerate(
            run_lockstep(task, rollouts, factory.runtime_for(cfg.runtime)), start=b
        ):
            summary.rollouts_observed += 1
            summary.policy_s += float(rec.meta.get("policy_s", 0.0))
            if on_rollout is not None:
                on_rollout(j, rec)
            if not rec.success:
                failed.append(plan[j])
            if len(failed) >= cfg.episodes:
                break
        if len(failed) >= cfg.episodes:
            break
    summary.failures_found = len(failed)
    if not failed:
        raise RuntimeError(
            f"the policy succeeded in all {summary.rollouts_observed} observed rollouts: no failures to re-demonstrate"
        )
    rng = np.random.default_rng(
        [cfg.seed, 1] if cfg.first_episode == 0 else [cfg.seed, 1, cfg.first_episode]
    )
    return [(failed[i % len(failed)][0], int(rng.integers(2**31))) for i in range(cfg.episodes)]


def collect_to_store(
    task: Task,
    cfg: CollectConfig,
    path,
    on_episode: Callable[[int, EpisodeRecording], None] | None = None,
) -> tuple[CollectSummary, list[int]]:
    """:func:`collect` into an episode store (created, or appended to if it exists for the
    same task); each episode is committed as it finishes. Returns the summary and the new
    episode ids. An append draws new cases (``cfg.first_episode`` is set from the store)."""
    from dataclasses import replace

    from crdagger import workspace

    ids: list[int] = []
    # Marked complete only when the collection ends; a failed one leaves no empty store.
    with workspace.store_session(path, task.name) as writer:
        cfg = replace(cfg, first_episode=len(writer.store))

        def write(i: int, rec: EpisodeRecording) -> None:
            ids.append(writer.append(rec.to_episode()))
            if on_episode is not None:
                on_episode(i, rec)

        summary = collect(task, cfg, on_episode=write)
    return summary, ids
