"""Roll a policy out on the task's test cases and summarise stage by stage.

Every method meets the *same* cases: the fixed list of the task (or, with ``case_seed``, a
fresh list drawn from the same test distribution), and episode ``j`` always gets the seed
``hash(eval seed, case seed, j)`` — so two methods evaluated with the same seed see identical
perception biases and noise, and a result can be checked on fresh cases.

Rollouts run in lockstep batches (``batch``: their policy networks called once per tick for the
whole batch), fan out over worker processes (``workers``; spawned, one torch thread each), and
come back to the caller in case order, so the store written from them is deterministic.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from crdagger.runtime.episode import EpisodeRecording, Rollout, RuntimeConfig, run_lockstep
from crdagger.runtime.policies import PolicyFactory, PolicySpec

DEFAULT_BATCH = 10
"""Episodes in lockstep per batch. Measured (benchmarks/bench_rollouts.py): batching the
networks of 10-16 episodes cuts the base's re-plan cost per episode about 3x."""


@dataclass
class EvalConfig:
    """Attributes:
    episodes: rollouts (default: one per test case; more cycles the list).
    seed: the evaluation seed (observation noise, policy sampling).
    case_seed: a fresh test list from the test distribution instead of the fixed one.
    workers: worker processes (1 = run here).
    batch: episodes run in lockstep, their network calls batched
        (:func:`crdagger.runtime.episode.run_lockstep`); 1 = one after another. The default
        cuts the task's 20 fixed cases into two batches, one per core here.
    """

    episodes: int | None = None
    seed: int = 0
    case_seed: int | None = None
    workers: int = 1
    batch: int = DEFAULT_BATCH
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)

    def __post_init__(self):
        if self.episodes is not None and self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes}")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        if self.batch < 1:
            raise ValueError(f"batch must be >= 1, got {self.batch}")


@dataclass
class EvalResult:
    label: str
    stages: tuple[str, ...]
    results: list[dict[str, bool]]
    case_index: list[int]
    wall_s: float = 0.0
    policy_s: float = 0.0
    """Time spent asking the policies, summed over the episodes: with one worker the part of
    ``wall_s`` that is not simulation or stores; with several, summed over their processes."""
    failures: list[str | None] = field(default_factory=list)
    """Per episode, how it failed where the task names its failure modes
    (:meth:`~crdagger.sim.tasks.base.Task.failure_mode`; None: succeeded, or not named)."""

    def failure_mix(self) -> dict[str, int]:
        """``{failure mode: episodes}`` over the named failures, most frequent first."""
        return dict(Counter(f for f in self.failures if f is not None).most_common())

    def table(self) -> pd.DataFrame:
        return stagewise_table(self.results, self.stages, self.label)

    def success_rate(self) -> float:
        return float(np.mean([r[self.stages[-1]] for r in self.results]))


def stagewise_table(results: list[dict[str, bool]], stages, label: str = "") -> pd.DataFrame:
    """One row per stage: successes, n, rate, Wilson 95% interval (scipy)."""
    from scipy.stats import binomtest

    rows = []
    n = len(results)
    for s in stages:
        k = int(sum(bool(r[s]) for r in results))
        ci = binomtest(k, n).proportion_ci(method="wilson")
        rows.append(
            {
                "policy": label,
                "stage": s,
                "success": k,
                "n": n,
                "rate": k / n,
                "ci_low": ci.low,
                "ci_high": ci.high,
            }
        )
    return pd.DataFrame(rows)


def plan(task, cfg: EvalConfig) -> list[tuple[object, int]]:
    cases = task.test_cases(case_seed=cfg.case_seed)
    n = cfg.episodes or len(cases)
    out = []
    for j in range(n):
        c = cases[j % len(cases)]
        seed = int(np.random.default_rng([cfg.seed, c.seed, j]).integers(2**31))
        out.append((c, seed))
    return out


def _run_batches(args) -> list[list[EpisodeRecording]]:
    """Worker entry point: one torch thread, its own task and loaded checkpoints."""
    task_name, spec, batches, runtime = args
    import torch

    from crdagger.sim.tasks import get_task

    torch.set_num_threads(1)
    task = get_task(task_name)
    factory = PolicyFactory(task, spec)
    return [_run_batch(task, spec, factory, b, runtime) for b in batches]


def evaluate(
    task,
    spec: PolicySpec,
    cfg: EvalConfig | None = None,
    on_episode: Callable[[int, EpisodeRecording], None] | None = None,
) -> EvalResult:
    """Roll ``spec`` out on the test cases; ``on_episode(j, rec)`` in case order.

    The rollouts run ``cfg.batch`` at a time in lockstep; the batches are cut from the plan
    before they are dealt to the workers, so what shares a batch (and so every result) depends
    on the seed and the batch size, never on the number of workers."""
    import time

    cfg = cfg or EvalConfig()
    t0 = time.perf_counter()
    items = [(c.to_json(), s) for c, s in plan(task, cfg)]
    batches = [items[b : b + cfg.batch] for b in range(0, len(items), cfg.batch)]
    res = EvalResult(spec.label, task.stages, [], [])

    def take(j, rec):
        res.results.append(rec.stage_results)
        res.case_index.append(int(rec.meta["case_index"]))
        res.failures.append(rec.meta.get("failure_mode"))
        res.policy_s += float(rec.meta.get("policy_s", 0.0))
        if on_episode is not None:
            on_episode(j, rec)

    def done(recs):
        for rec in recs:
            take(len(res.results), rec)

    workers = min(cfg.workers, len(batches))
    if workers == 1:
        factory = PolicyFactory(task, spec)
        for b in batches:
            done(_run_batch(task, spec, factory, b, cfg.runtime))
    else:
        import multiprocessing as mp

        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as ex:
            args = [(task.name, spec, batches[w::workers], cfg.runtime) for w in range(workers)]
            parts = list(ex.map(_run_batches, args))
        for i in range(len(batches)):
            done(parts[i % workers][i // workers])
    res.wall_s = time.perf_counter() - t0
    return res


def _run_batch(task, spec, factory, items, runtime) -> list[EpisodeRecording]:
    rollouts = []
    for case_json, seed in items:
        case = task.case_from_json(case_json)
        rollouts.append(Rollout(case, factory(case, seed), seed, mode="none"))
    recs = run_lockstep(task, rollouts, factory.runtime_for(runtime))
    for rec in recs:
        rec.meta["policy"] = spec.label
    return recs


def evaluate_arms(
    task,
    specs: list[PolicySpec],
    cfg: EvalConfig,
    path,
    on_episode: Callable[[PolicySpec, int, EpisodeRecording], None] | None = None,
) -> list[EvalResult]:
    """Evaluate each spec on the same cases and seeds, writing every rollout to one store
    (episode metadata ``policy`` tells the arms apart). The store is marked complete only when
    every arm has run; an evaluation that fails before its first rollout leaves no store
    (:func:`crdagger.workspace.store_session`)."""
    from crdagger import workspace

    out = []
    with workspace.store_session(path, task.name) as writer:
        for spec in specs:

            def write(j: int, rec: EpisodeRecording, spec=spec) -> None:
                writer.append(rec.to_episode())
                if on_episode is not None:
                    on_episode(spec, j, rec)

            out.append(evaluate(task, spec, cfg, on_episode=write))
    return out
