"""Roll a policy out on the task's test cases and summarise stage by stage.

Every method meets the *same* cases: the fixed list of the task (or, with ``case_seed``, a
fresh list drawn from the same test distribution), and episode ``j`` always gets the seed
``hash(eval seed, case seed, j)`` — so two methods evaluated with the same seed see identical
perception biases and noise, and a result can be checked on fresh cases.

Rollouts fan out over worker processes (``workers``; spawned, one torch thread each), and come
back to the caller in case order, so the store written from them is deterministic.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from crdagger.runtime.episode import EpisodeRecording, Rollout, RuntimeConfig, run_lockstep
from crdagger.runtime.policies import PolicyFactory, PolicySpec


@dataclass
class EvalConfig:
    """Attributes:
    episodes: rollouts (default: one per test case; more cycles the list).
    seed: the evaluation seed (observation noise, policy sampling).
    case_seed: a fresh test list from the test distribution instead of the fixed one.
    workers: worker processes (1 = run here).
    batch: episodes each process runs in lockstep, their network calls batched
        (:func:`crdagger.runtime.episode.run_lockstep`); 1 = one after another, as before.
    """

    episodes: int | None = None
    seed: int = 0
    case_seed: int | None = None
    workers: int = 1
    batch: int = 1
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


def _run_chunk(args) -> list[EpisodeRecording]:
    """Worker entry point: one torch thread, its own task and loaded checkpoints."""
    task_name, spec, items, runtime, batch = args
    import torch

    from crdagger.sim.tasks import get_task

    torch.set_num_threads(1)
    return list(_iter_chunk(get_task(task_name), spec, items, runtime, batch))


def evaluate(
    task,
    spec: PolicySpec,
    cfg: EvalConfig | None = None,
    on_episode: Callable[[int, EpisodeRecording], None] | None = None,
) -> EvalResult:
    """Roll ``spec`` out on the test cases; ``on_episode(j, rec)`` in case order."""
    import time

    cfg = cfg or EvalConfig()
    t0 = time.perf_counter()
    items = [(c.to_json(), s) for c, s in plan(task, cfg)]
    res = EvalResult(spec.label, task.stages, [], [])

    def take(j, rec):
        res.results.append(rec.stage_results)
        res.case_index.append(int(rec.meta["case_index"]))
        if on_episode is not None:
            on_episode(j, rec)

    if cfg.workers == 1:
        for j, rec in enumerate(_iter_chunk(task, spec, items, cfg.runtime, cfg.batch)):
            take(j, rec)
    else:
        import multiprocessing as mp

        chunks = [items[w :: cfg.workers] for w in range(cfg.workers)]
        with ProcessPoolExecutor(cfg.workers, mp_context=mp.get_context("spawn")) as ex:
            args = [(task.name, spec, ch, cfg.runtime, cfg.batch) for ch in chunks]
            parts = list(ex.map(_run_chunk, args))
        for j in range(len(items)):
            take(j, parts[j % cfg.workers][j // cfg.workers])
    res.wall_s = time.perf_counter() - t0
    return res


def _iter_chunk(task, spec, items, runtime, batch: int = 1):
    """The chunk's rollouts, ``batch`` at a time in lockstep, yielded in order."""
    factory = PolicyFactory(task, spec)
    for b in range(0, len(items), batch):
        rollouts = []
        for case_json, seed in items[b : b + batch]:
            case = task.case_from_json(case_json)
            rollouts.append(Rollout(case, factory(case, seed), seed, mode="none"))
        for rec in run_lockstep(task, rollouts, runtime):
            rec.meta["policy"] = spec.label
            yield rec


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
