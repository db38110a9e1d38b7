"""One tracked step: the run a step opens and the names it logs, the same everywhere.

Every step — ``crdagger collect``, ``train``, ``eval``, ``report``, each DAgger round, each step
of ``crdagger pipeline``, each ablation job — is one run opened with :func:`open_step` (a study's
parent with :func:`open_parent`) and logs through the helpers below, so a metric means one thing
whichever command logged it, and ``crdagger runs compare`` lines up runs of different commands.

Metric vocabulary: ``<phase>.<quantity>``; rates are shares in [0, 1]
    ``collect.success``         share of episodes that reached the task's last stage
    ``collect.<stage>``         share that reached ``<stage>`` (each stage of the task)
    ``collect.episodes``, ``collect.corrections`` (total), ``collect.rollouts_observed``,
    ``collect.wall_s``
    ``collect.episode_success``, ``collect.episode_corrections``  per episode (step = index)
    ``train.loss``              training loss every 10 optimiser steps (step = optimiser step)
    ``train.<key>``             the fit loop's validation numbers (``train.val_loss``,
                                ``train.train_loss`` = mean since the last one, ``train.epoch``)
    ``train.best_val_loss``, ``train.steps_per_s``, ``train.wall_s``, ``train.n_train_samples``
    ``eval.success``, ``eval.<stage>``, ``eval.episodes``, ``eval.wall_s``  the policy evaluated
    ``eval.base_arm.success``, ``eval.base_arm.<stage>``, ...   its matched base arm, if run
    ``labels.<quantity>``       a decomposition (the ablations' label jobs)
    ``report.<key path>``       every number of a report's summary (``report.tasks.<task>...``)

Tags (names in :mod:`crdagger.tracking.tags`): ``crdagger.step`` is the kind of step —
collect | decompose | train | eval | report | dagger | ablate | pipeline | export — and
``crdagger.task`` the task (also the experiment). What the step is within a pipeline or a study is its run name
(``eval-base-gear-insert``, ``post-onset-s0``) and its study tags.

Lineage: stores a step reads are MLflow dataset inputs (:func:`read_stores`, context training |
evaluation); a store it writes is one too, with context ``output``, plus the
``crdagger.output.dataset`` tag (:func:`wrote_store`). A store is named by its directory and
identified by its digest in both places, so in the MLflow UI the dataset a collect wrote is the
one its train read, and the eval's rollouts name the models they ran (``crdagger.input.model``).

Usage (a command)::

    with open_step(tracker, "collect", task, params=config) as run:
        log_policy(run, base, residual)
        summary = collect_to_store(..., on_episode=lambda i, rec: log_episode(run, i, rec))
        log_collect(run, summary)
        wrote_store(run, store_path)

Usage (an ablation job, a child of the study's parent run in a worker process)::

    with open_step(tracker_for(ref), "eval", ctx.task, name=job.name, params=params,
                   parent=ref, tags={tags.STUDY: cfg.study, tags.VARIANT: job.variant,
                                     tags.SEED: job.seed}) as run:
        log_policy(run, spec.base, spec.residual)
        res = evaluate_arms(task, [spec], ecfg, store)
        log_eval(run, res)                       # eval.success, eval.<stage>, eval.wall_s
        wrote_store(run, store)

A job that collects uses :func:`log_collect` (``collect.*``), one that trains
:func:`read_stores` + :func:`log_train` (``train.*``), one that labels :func:`log_metrics` with
phase ``labels``; a study's DAgger rounds pass ``tracker``/``parent`` to
:func:`crdagger.studies.dagger.run_dagger`, which opens them with :func:`open_step`.

Nothing here imports mlflow; the objects logged are duck-typed (a ``CollectSummary``, an
``EvalResult``, a ``TrainResult``), so tracking does not import the layers that make them.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping, Sequence
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any

from crdagger.tracking import tags as T
from crdagger.tracking.base import DatasetContext, ParentLike, RunHandle, Tracker

STEPS = (
    "collect",
    "decompose",
    "train",
    "eval",
    "report",
    "dagger",
    "ablate",
    "pipeline",
    "export",
)
PHASES = ("collect", "labels", "train", "eval", "report")
SCRIPTED_POLICIES = ("expert", "degraded-expert")
"""Policy names that are code, not checkpoints: no model lineage to record."""
BASE_ARM = "base_arm"
"""The second arm of an evaluation: the base alone, on the same cases as the policy."""

_RESERVED = {"success", "episodes", "corrections", "rollouts_observed", "wall_s", BASE_ARM}
_CHECKPOINT_FILES = ("config.json", "loss.csv", "loss.png")


def open_step(
    tracker: Tracker,
    step: str,
    task: str,
    *,
    name: str | None = None,
    params: Mapping[str, Any] | Any | None = None,
    tags: Mapping[str, Any] | None = None,
    parent: ParentLike = None,
) -> AbstractContextManager[RunHandle]:
    """Open the run of one step (``name`` default ``<step>-<task>``, experiment = the task)."""
    if step not in STEPS:
        raise ValueError(f"unknown step {step!r}; valid: {', '.join(STEPS)}")
    return tracker.run(
        name or f"{step}-{task}",
        task,
        params=params,
        tags={T.STEP: step, T.TASK: task, **(tags or {})},
        parent=parent,
    )


def open_parent(
    tracker: Tracker, step: str, task: str, **kw: Any
) -> AbstractContextManager[RunHandle]:
    """Open a study's or pipeline's parent run in the driver, before any worker starts (as
    ``Tracker.parent``: tagged ``crdagger.role`` = parent); ``kw`` as :func:`open_step`'s."""
    kw["tags"] = {T.ROLE: "parent", **(kw.get("tags") or {})}
    return open_step(tracker, step, task, **kw)


# ------------------------------------------------------------------------------ metric names


def metric_names(phase: str, values: Mapping[str, Any], arm: str | None = None) -> dict[str, float]:
    """``{"success": 0.5}`` -> ``{"eval.success": 0.5}`` (``eval.base_arm.success`` for the base
    arm); None becomes NaN so a missing number still shows as a row."""
    if phase not in PHASES:
        raise ValueError(f"unknown phase {phase!r}; valid: {', '.join(PHASES)}")
    prefix = f"{phase}.{arm}." if arm else f"{phase}."
    return {prefix + k: math.nan if v is None else float(v) for k, v in values.items()}


def log_metrics(
    run: RunHandle, phase: str, values: Mapping[str, Any], step: int | None = None
) -> None:
    """Log ``values`` under ``<phase>.``: for numbers no helper below covers (``labels.*``)."""
    run.log_metrics(metric_names(phase, values), step=step)


def _stage_rates(stages: Sequence[str], rates: Mapping[str, float]) -> dict[str, float]:
    clash = _RESERVED.intersection(stages)
    if clash:  # a stage named like a summary number would overwrite it
        raise ValueError(f"stage names {sorted(clash)} collide with metric names")
    return {s: rates[s] for s in stages}


# ------------------------------------------------------------------------------ what a step used


def log_policy(run: RunHandle, base: str | Path | None, residual: str | Path | None = None) -> None:
    """Record the checkpoints a step runs (``crdagger.input.model``; the residual wins if both)."""
    for p in (base, residual):
        if p is not None and str(p) not in SCRIPTED_POLICIES:
            run.use_model(p)


def store_digest(path: str | Path) -> str:
    from crdagger.data.store import EpisodeStore

    return EpisodeStore.open(path).digest()


def read_stores(
    run: RunHandle, paths: Iterable[str | Path], context: DatasetContext = "training"
) -> None:
    """Log episode stores a step reads as MLflow dataset inputs (named by directory, digest)."""
    for p in paths:
        run.log_dataset(p, store_digest(p), Path(p).name, context=context)


# ------------------------------------------------------------------------------ what a step made


def wrote_store(run: RunHandle, path: str | Path, digest: str | None = None) -> None:
    """The store a step wrote: ``crdagger.output.dataset`` and a dataset input, context output.
    ``digest``: its identity where it is not an episode store (an export's file digest)."""
    digest = digest or store_digest(path)
    run.log_output("dataset", path, digest=digest)
    run.log_dataset(path, digest, Path(path).name, context="output")


def log_episode(run: RunHandle, index: int, record: Any) -> None:
    """One collected episode (``record``: ``.success``, ``.meta["corrections"]``), at its index."""
    values = {
        "episode_success": float(record.success),
        "episode_corrections": len(record.meta.get("corrections", [])),
    }
    log_metrics(run, "collect", values, step=index)


def log_collect(run: RunHandle, summary: Any) -> None:
    """A collection's stage-wise rates and counts (``summary``: a ``CollectSummary``)."""
    counts = summary.rates()  # stage -> (successes, n, ci low, ci high)
    n = len(summary.results)
    rates = _stage_rates(summary.stages, {s: k / max(1, m) for s, (k, m, _, _) in counts.items()})
    values = {
        "success": rates[summary.stages[-1]] if n else None,
        **rates,
        "episodes": n,
        "corrections": sum(summary.corrections),
        "rollouts_observed": summary.rollouts_observed,
        "wall_s": summary.wall_s,
    }
    log_metrics(run, "collect", values)


def log_eval(run: RunHandle, results: Sequence[Any]) -> list[Any]:
    """Evaluated arms, the policy first then (optionally) its matched base arm: ``eval.*`` and
    ``eval.base_arm.*``, and each arm's stage-wise table as ``stagewise-<arm>.csv``.

    ``results``: ``EvalResult`` objects (``.table()``, ``.success_rate()``, ``.results``,
    ``.wall_s``). Returns the tables (pandas), in order.
    """
    if not 1 <= len(results) <= 2:
        raise ValueError(f"an evaluation logs one arm and at most its base arm, got {len(results)}")
    tables = []
    for i, r in enumerate(results):
        arm = BASE_ARM if i else None
        tab = r.table()
        rows = tab.to_dict("records")
        rates = _stage_rates(
            [row["stage"] for row in rows], {row["stage"]: row["rate"] for row in rows}
        )
        values = {
            "success": r.success_rate(),
            **rates,
            "episodes": len(r.results),
            "wall_s": r.wall_s,
        }
        run.log_metrics(metric_names("eval", values, arm=arm))
        run.log_table(tab, f"stagewise-{arm or 'policy'}.csv")
        tables.append(tab)
    return tables


def log_train(run: RunHandle, result: Any) -> None:
    """A training's numbers, its checkpoint (``crdagger.output.model``) and the checkpoint's
    small files as artifacts (``result``: a ``TrainResult``)."""
    f = result.fit
    values = {
        "best_val_loss": f.best_val_loss,
        "steps_per_s": f.steps_per_s,
        "wall_s": f.wall_s,
        "n_train_samples": result.n_train_samples,
    }
    log_metrics(run, "train", values)
    if result.warnings:  # searchable: tags."crdagger.train.warning" != ''
        run.set_tags({"crdagger.train.warning": " | ".join(result.warnings)})
    out = Path(result.out_dir)
    run.log_output("model", out)
    for name in _CHECKPOINT_FILES:
        if (out / name).is_file():
            run.log_artifact(out / name, subdir="checkpoint")


class FitMetrics:
    """A fit-loop callback logging ``train.loss`` every ``every`` steps and the validation rows
    (``train.val_loss``, ...); the tracker batches them."""

    def __init__(self, run: RunHandle, every: int = 10):
        self.run = run
        self.every = every

    def on_start(self, info: dict[str, Any]) -> None:
        return None

    def on_step(self, step: int, metrics: dict[str, float]) -> None:
        if step % self.every == 0:
            log_metrics(self.run, "train", {"loss": metrics["loss"]}, step=step)

    def on_eval(self, step: int, metrics: dict[str, float]) -> None:
        finite = {k: v for k, v in metrics.items() if v == v}  # NaN: no validation set
        log_metrics(self.run, "train", finite, step=step)

    def on_checkpoint(self, step: int, path: Path) -> None:
        return None

    def on_end(self, result: Any) -> None:
        return None


def log_report(run: RunHandle, report: Any, out_dir: str | Path) -> None:
    """A report: its inputs (datasets, context evaluation, named by their role), figures,
    tables, ``summary.json``, every number of the summary as ``report.<key path>``, and its
    directory (``crdagger.output.report``)."""
    for inp in report.inputs:
        run.log_dataset(inp["path"], inp["digest"], inp["role"], context="evaluation")
    for name, fig in report.figures.items():
        run.log_figure(fig, f"{name}.png")
    for name, df in report.tables.items():
        run.log_table(df, f"{name}.csv")
    run.log_dict(report.summary, "summary.json")
    run.log_metrics(summary_metrics(report.summary, "report."))
    run.log_output("report", out_dir)


def summary_metrics(summary: Any, prefix: str = "") -> dict[str, float]:
    """The numbers of a nested summary as metrics: dotted key paths, characters MLflow accepts
    (booleans and strings are not numbers)."""
    out: dict[str, float] = {}
    if isinstance(summary, dict):
        for k, v in summary.items():
            out.update(summary_metrics(v, f"{prefix}{k}."))
    elif isinstance(summary, list | tuple):
        for k, v in enumerate(summary):
            out.update(summary_metrics(v, f"{prefix}{k}."))
    elif isinstance(summary, int | float) and not isinstance(summary, bool):
        out[re.sub(r"[^A-Za-z0-9_\-. :/]", "_", prefix[:-1])[:250]] = float(summary)
    return out
