"""DAgger rounds (paper §3, §5.5 "Training frequency and batch size").

Round r collects ``batch`` on-policy delta-correction episodes with the *current* policy (the
base, plus the residual of round r-1 from the second round on) and trains a new residual. By
default each round's residual is trained from scratch on every round's corrections so far
(stable; the paper warns that finetuning on the newest batch only forgets). With
``cumulative=False`` each round trains on its own batch only: from scratch, or with
``finetune=True`` from round r-1's residual (weights and normalisers, see
:mod:`crdagger.training.residual`) — the paper's small-batch DAgger, where catastrophic
forgetting can happen. Every round's store and model are kept either way.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from crdagger import workspace
from crdagger.runtime.episode import RuntimeConfig
from crdagger.tracking import NullTracker, Tracker
from crdagger.tracking import tags as T
from crdagger.tracking.base import ParentLike
from crdagger.tracking.step import (
    FitMetrics,
    log_collect,
    log_policy,
    log_train,
    open_step,
    read_stores,
    wrote_store,
)
from crdagger.training.fit import FitConfig
from crdagger.training.request import ResidualOptions
from crdagger.training.residual import RESIDUAL_FIT


@dataclass
class DaggerConfig:
    task: str
    rounds: int = 1
    batch_size: int = 50
    """Correction episodes per round."""
    warmup: int | None = None
    """Episodes of the first round (default: batch_size). The paper's small-batch arm: 20 then
    10 per update."""
    whole_episode: int = 0
    """Whole-episode corrections per round (the paper: 15 of 50)."""
    method: str = "compliant-residual"
    cumulative: bool = True
    """Train each round on every round's corrections so far (False: on its own batch only)."""
    finetune: bool = False
    """With ``cumulative=False``: round r > 0 starts from round r-1's residual instead of from
    scratch (round 0 always from scratch). The fit config is each round's, as given."""
    options: ResidualOptions | dict | None = None
    """Residual options (``None``: the defaults; a dict of their flat keys is validated)."""
    fit: FitConfig = field(default_factory=lambda: FitConfig(epochs=30, **RESIDUAL_FIT))
    seed: int = 0
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    """Loop settings of the collection (control law, servo model, episode length)."""

    def __post_init__(self):
        if self.rounds < 1 or self.batch_size < 1 or (self.warmup is not None and self.warmup < 1):
            raise ValueError("rounds, batch_size and warmup must be >= 1")
        if self.method not in ("compliant-residual", "residual"):
            raise ValueError(f"DAgger trains a residual method, got {self.method!r}")
        if self.finetune and self.cumulative:
            raise ValueError(
                "finetune trains each round on the newest batch only, from the last round's "
                "residual: set cumulative=False (--latest-only) with it (cumulative rounds "
                "retrain from scratch)"
            )

    def round_size(self, r: int) -> int:
        return self.warmup if (r == 0 and self.warmup is not None) else self.batch_size


@dataclass
class RoundResult:
    round: int
    store: Path
    model: Path
    collect_success: float
    corrections: int
    collect_s: float = 0.0
    """The round's collection: its wall time, and of it the time asking the policies."""
    collect_policy_s: float = 0.0
    train_s: float = 0.0


def run_dagger(
    cfg: DaggerConfig,
    base: Path,
    tracker: Tracker | None = None,
    parent: ParentLike = None,
    *,
    name_prefix: str = "",
    tags: Mapping[str, Any] | None = None,
    on_episode: Callable | None = None,
    on_step: Callable[[str], None] | None = None,
) -> list[RoundResult]:
    """Run the rounds; each round's collection and training is a tracked step (a child of
    ``parent`` in ``tracker``, named ``<name_prefix>dagger-round<r>-collect|train``, with
    ``tags`` and ``crdagger.round``; no tracker: nothing is logged). ``on_step(name)`` is called
    as each step starts.
    """
    from crdagger.runtime.collect import CollectConfig, collect_to_store
    from crdagger.sim.tasks import get_task
    from crdagger.training.methods import TrainRequest, train

    task = get_task(cfg.task)
    tracker = tracker or NullTracker()

    def step(kind: str, r: int, params: dict, fn: Callable):
        name = f"dagger-round{r}-{kind}"
        if on_step is not None:
            on_step(name)
        with open_step(
            tracker,
            kind,
            task.name,
            name=name_prefix + name,
            params=params,
            tags={T.ROUND: r, **(tags or {})},
            parent=parent,
        ) as run:
            return fn(run)

    results: list[RoundResult] = []
    residual: Path | None = None
    stores: list[Path] = []
    for r in range(cfg.rounds):
        n = cfg.round_size(r)
        store = workspace.new_store_path(task.name, "corrections")
        ccfg = CollectConfig(
            mode="delta",
            policy=str(base),
            residual=None if residual is None else str(residual),
            episodes=n,
            whole_episode=min(cfg.whole_episode, n),
            seed=cfg.seed + 1000 * r,
            runtime=cfg.runtime,
        )

        def collect(run, ccfg=ccfg, store=store):
            log_policy(run, ccfg.policy, ccfg.residual)
            summary, _ = collect_to_store(task, ccfg, store, on_episode=on_episode)
            log_collect(run, summary)
            wrote_store(run, store)
            return summary

        summary = step(
            "collect", r, {"round": r, "episodes": n, "residual": str(residual)}, collect
        )
        stores.append(store)
        data = tuple(stores) if cfg.cumulative else (store,)
        out = workspace.new_model_dir(task.name, cfg.method)
        req = TrainRequest(
            method=cfg.method,
            task=task.name,
            data=data,
            out_dir=out,
            base=base,
            fit=cfg.fit,
            options=cfg.options,
            init_residual=residual if cfg.finetune else None,
        )

        def fit(run, req=req):
            read_stores(run, req.data, context="training")
            log_policy(run, req.base, req.init_residual)
            t0 = time.perf_counter()
            res = train(req, [FitMetrics(run)])
            res_s = time.perf_counter() - t0
            log_train(run, res)
            return res_s

        params = {"round": r, "data": [str(p) for p in data]}
        if req.init_residual is not None:
            params["init_residual"] = str(req.init_residual)
        train_s = step("train", r, params, fit)
        residual = out
        k = summary.rates()[task.stages[-1]][0]
        results.append(
            RoundResult(
                r,
                store,
                out,
                k / n,
                sum(summary.corrections),
                summary.wall_s,
                summary.policy_s,
                train_s,
            )
        )
    return results
