"""The job kinds of a study: what one child run does, in any process (spawned, Ray, or here).

Each kind is ``fn(job, params, cfg, ctx, run, tracker) -> outputs``: ``params`` are the job's
parameters with the ``@job.key`` references replaced by its dependencies' outputs, ``run`` the
open child run, and ``outputs`` JSON-able (they are recorded in ``state.json`` and handed to
the jobs that depend on this one):

* ``collect`` — correction episodes from the base (a batch of one correction method);
* ``labels`` — a labelled copy of a store (decomposition strategy + look-ahead; a copy, so
  variants that need different labels never write into the same store);
* ``dagger`` — rounds of collection + training (:func:`crdagger.studies.dagger.run_dagger`);
* ``train-base`` — a base policy from scratch on the first k demos (base-quality's bases);
* ``train-eval`` — train the variant, evaluate it; ``eval`` — evaluate a model made earlier;
  ``dagger-eval`` — DAgger rounds, then evaluate the last model.

:func:`run_job` opens the child run and calls the kind's function (the executors call it).
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

from crdagger.studies.ablate.plans import RESIDUAL_METHODS, Job, StudyContext
from crdagger.studies.specs import AblationConfig
from crdagger.tracking import step
from crdagger.tracking import tags as T

__all__ = ["JOB_KINDS", "run_job"]


def _resolve(x: Any, outputs: dict[str, dict]) -> Any:
    if isinstance(x, str) and x.startswith("@"):
        name, *path = x[1:].split(".")
        v: Any = outputs[name]
        for k in path:
            v = v[int(k)] if isinstance(v, list) else v[k]
        return v
    if isinstance(x, dict):
        return {k: _resolve(v, outputs) for k, v in x.items()}
    if isinstance(x, list):
        return [_resolve(v, outputs) for v in x]
    return x


def _runtime(cfg: AblationConfig, law: str | None, obs: str = "lowdim"):
    """The episodes' runtime: the spec's duration cap, ``law``'s admittance, and ``obs``
    (``image``: the wrist camera rendered and recorded, an image study's collections)."""
    from crdagger.runtime.episode import RuntimeConfig

    rt = RuntimeConfig(duration_s=cfg.episode_s, obs=obs)
    return replace(rt, admittance=replace(rt.admittance, law=law)) if law else rt


FROM_SCRATCH = ("retrain", "base")
"""Methods whose network trains from scratch (retrain on demos + corrections; force-base's new
base on the demos): no base under them, the base's learning rate and ``retrain_epochs``."""


def _fit(cfg: AblationConfig, method: str, seed: int):
    """The method's one recipe (:func:`~crdagger.training.methods.default_fit`) at the
    study's sizes."""
    from crdagger.training.methods import default_fit

    if method in RESIDUAL_METHODS:
        epochs = cfg.residual_epochs
    elif method in FROM_SCRATCH:  # at the base's learning rate (docs/training.md)
        epochs = cfg.retrain_epochs
    else:
        epochs = cfg.finetune_epochs
    return default_fit(
        cfg.task,
        method,
        epochs=epochs,
        seed=seed,
        batch_size=cfg.batch_size,
        max_steps=cfg.max_steps,
    )


def _fresh(path: Path) -> Path:
    """A job's own output path, emptied (a rerun after a crash starts clean)."""
    if path.exists():
        shutil.rmtree(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def _job_collect(job, p, cfg, ctx, run, tracker) -> dict:
    from crdagger.runtime.collect import CollectConfig, collect_to_store
    from crdagger.sim.tasks import get_task

    task = get_task(ctx.task)
    store = _fresh(Path(ctx.directory) / "stores" / f"{job.name}.zarr")
    policy = p.get("policy") or ctx.base
    ccfg = CollectConfig(
        mode=p["mode"],
        policy=policy,
        episodes=p["episodes"],
        whole_episode=p["whole_episode"],
        seed=p["collect_seed"],
        runtime=_runtime(cfg, p["law"], p.get("obs", "lowdim")),
    )
    step.log_policy(run, policy)
    summary, ids = collect_to_store(task, ccfg, store)
    success = summary.rates()[task.stages[-1]][0] / max(1, len(ids))
    step.log_collect(run, summary)
    step.wrote_store(run, store)
    return {
        "store": str(store),
        "episodes": len(ids),
        "success": success,
        "corrections": int(sum(summary.corrections)),
        "collect_s": summary.wall_s,
        "collect_policy_s": summary.policy_s,
    }


def _job_labels(job, p, cfg, ctx, run, tracker) -> dict:
    from crdagger.data.decompose import DecomposeConfig, decompose_store, estimate_store_lookahead_s
    from crdagger.data.store import EpisodeStore

    src = EpisodeStore.open(p["source"])
    step.read_stores(run, [src.path])
    if p.get("prefixes") and p["strategy"] == "whole-episode":
        modes = set(p["modes"])
        marked = [
            m.whole_episode_correction
            for m in (src.meta(i) for i in src.episode_ids)
            if m.correction_mode in modes
        ]
        check_prefix_shares(marked, p["prefixes"], src.path)
    # As ensure_labels: data collected with a residual running is labelled against the base.
    with_residual = any("residual" in src.streams(i) for i in src.episode_ids[:5])
    reference = "base_commands" if with_residual else "pose_ref"
    la = p["lookahead_ms"]
    if la == "auto":
        est = estimate_store_lookahead_s(src.path)
        la = 1000.0 * est["lookahead_s"]
        step.log_metrics(run, "labels", {"lookahead_fit_error_mm": est["error_mm"]})
    out = _fresh(Path(ctx.directory) / "stores" / f"{job.name}.zarr")
    t0 = time.perf_counter()
    rep = decompose_store(
        src.path,
        DecomposeConfig(
            lookahead_ms=float(la),
            strategy=p["strategy"],
            reference=reference,
            modes=tuple(p["modes"]),
        ),
        out=out,
    )
    labels_s = time.perf_counter() - t0
    if p["require_whole_episode"] and rep.whole_episode_episodes == 0:
        raise ValueError(
            f"store {src.path} has no whole-episode corrections, so the whole-episode arm would "
            f"train on button-held segments only: collect some with `crdagger collect --mode delta "
            f"--task {ctx.task} --episodes 50 --whole-episode 15` (or run the ablation with "
            "--episodes N to collect a fresh batch)"
        )
    step.log_metrics(
        run,
        "labels",
        {
            "lookahead_ms": float(la),
            "train_frames": rep.train_frames,
            "correction_frames": rep.correction_frames,
            "tracking_warnings": len(rep.warnings),
            "whole_episode_episodes": rep.whole_episode_episodes,
        },
    )
    run.log_dict(rep.to_json(), "decompose.json")
    step.wrote_store(run, out)
    return {
        "store": str(out),
        "lookahead_ms": float(la),
        "strategy": p["strategy"],
        "tracking_warnings": len(rep.warnings),
        "train_frames": rep.train_frames,
        "labels_s": labels_s,
    }


def _evaluate(job, p, cfg, ctx, run, spec) -> dict:
    from crdagger.evaluation import EvalConfig, evaluate_arms
    from crdagger.sim.tasks import get_task

    task = get_task(ctx.task)
    store = _fresh(Path(ctx.directory) / "evals" / f"{job.name}.zarr")
    ecfg = EvalConfig(
        episodes=cfg.eval_episodes, seed=job.seed, workers=1, runtime=_runtime(cfg, p.get("law"))
    )
    step.log_policy(run, spec.base, spec.residual)
    res = evaluate_arms(task, [spec], ecfg, store)[0]
    [tab] = step.log_eval(run, [res])
    step.wrote_store(run, store)
    return {
        "arm": p["arm"],
        "seed": job.seed,
        "matched": p.get("matched"),
        "eval_store": str(store),
        "stages": {r["stage"]: [int(r["success"]), int(r["n"])] for r in tab.to_dict("records")},
        "success": res.success_rate(),
        "n": len(res.results),
        "eval_s": res.wall_s,
        "eval_policy_s": res.policy_s,
        "failure_modes": res.failure_mix(),
    }


def check_prefix_shares(marked: list[bool], prefixes: list[int], store: Path | str) -> None:
    """Under the whole-episode decomposition, a residual on the first k episodes of a store
    (correction-budget) trains on the store's recipe only if those k hold its share of
    whole-episode corrections: with none it learns from button-held segments alone (nothing
    teaches it when not to act), with all it never sees a delta correction. ``marked``: per
    episode in store order, whether it is a whole-episode correction. Each prefix must hold
    the store's share within one episode (collection spreads them so; before session 14 it put
    them first)."""
    from crdagger.runtime.collect import WHOLE_EPISODE_SHARE

    n, w = len(marked), sum(marked)
    if w == 0:
        raise ValueError(
            f"store {store} has no whole-episode corrections, so under the whole-episode "
            "decomposition every budget trains on button-held segments only: let the study "
            "collect its store (name none), or collect one with `crdagger collect --mode delta "
            f"--episodes {n} --whole-episode {round(WHOLE_EPISODE_SHARE * n)}`"
        )
    for k in sorted(k for k in prefixes if k <= n):  # a larger budget fails its own arm
        got, share = sum(marked[:k]), k * w / n
        if abs(got - share) > 1:
            raise ValueError(
                f"the first {k} episodes of store {store} hold {got} whole-episode "
                f"corrections where the store's share ({w} of {n}) gives {share:.1f}: that "
                "budget would train on another recipe than the whole store (a store collected "
                "before session 14 puts them first). Let the study collect its store (name "
                f"none), or collect one with `crdagger collect --mode delta --episodes {n} "
                f"--whole-episode {w}`, which spreads them"
            )


def _check_enough(data: list[str], k: int | None) -> None:
    """A first-k subset needs k episodes: a smaller store would silently train on fewer."""
    from crdagger.data.store import EpisodeStore

    if k is None:
        return
    n = sum(len(EpisodeStore.open(d).episode_ids) for d in data)
    if n < k:
        raise ValueError(
            f"{', '.join(data)} hold {n} episode(s), fewer than the {k} this arm trains on: "
            "use a larger store, or smaller budgets / base_demos"
        )


def _job_train_eval(job, p, cfg, ctx, run, tracker) -> dict:
    from crdagger.runtime.policies import PolicySpec
    from crdagger.training.methods import TrainRequest, train

    method = p["method"]
    base = p.get("base") or ctx.base  # base-quality: the residual over its level's base
    out = _fresh(Path(ctx.directory) / "models" / job.name)
    step.read_stores(run, p["data"])
    _check_enough(p["data"], p.get("max_episodes"))
    residual = method in RESIDUAL_METHODS
    req = TrainRequest(
        method=method,
        task=ctx.task,
        data=tuple(p["data"]),
        out_dir=out,
        base=None if method in FROM_SCRATCH else Path(base),
        fit=_fit(cfg, method, job.seed),
        model=p.get("model") or {},
        kl_weight=cfg.kl_weight,
        options=p.get("options") or {},
        max_episodes=p.get("max_episodes"),
    )
    step.log_policy(run, req.base)  # retrain: none, it starts from scratch
    t0 = time.perf_counter()
    step.log_train(run, train(req, [step.FitMetrics(run)]))
    train_s = time.perf_counter() - t0
    spec = PolicySpec(base, str(out)) if residual else PolicySpec(str(out))
    return {**_evaluate(job, p, cfg, ctx, run, spec), "model": str(out), "train_s": train_s}


def _job_train_base(job, p, cfg, ctx, run, tracker) -> dict:
    """A base from scratch on the first ``max_episodes`` demos, at the base's learning rate
    and ``retrain_epochs`` (the task's base epochs unless the spec sets them)."""
    from crdagger.training.methods import TrainRequest, train

    out = _fresh(Path(ctx.directory) / "models" / job.name)
    step.read_stores(run, p["data"])
    _check_enough(p["data"], p["max_episodes"])
    req = TrainRequest(
        method="base",
        task=ctx.task,
        data=tuple(p["data"]),
        out_dir=out,
        fit=_fit(cfg, "retrain", job.seed),
        model=p.get("model") or {},
        max_episodes=p["max_episodes"],
    )
    t0 = time.perf_counter()
    step.log_train(run, train(req, [step.FitMetrics(run)]))
    return {"model": str(out), "demos": p["max_episodes"], "train_s": time.perf_counter() - t0}


def _job_eval(job, p, cfg, ctx, run, tracker) -> dict:
    from crdagger.runtime.policies import PolicySpec

    return _evaluate(job, p, cfg, ctx, run, PolicySpec(p["base"], p.get("residual")))


def _dagger(job, p, cfg, ctx, run, tracker) -> list:
    from crdagger.studies.dagger import DaggerConfig, run_dagger

    dcfg = DaggerConfig(
        task=ctx.task,
        rounds=p["rounds"],
        batch_size=p["batch_size"],
        warmup=p["warmup"],
        whole_episode=p["whole_episode"],
        method="compliant-residual",
        cumulative=p["cumulative"],
        finetune=p.get("finetune", False),
        options=p["options"],
        fit=_fit(cfg, "compliant-residual", job.seed),
        seed=p["collect_seed"],
        runtime=_runtime(cfg, None, p.get("obs", "lowdim")),
    )

    # each round's collect and train step is a grandchild run of the study, named after the job
    results = run_dagger(
        dcfg,
        Path(ctx.base),
        tracker,
        run,
        name_prefix=f"{job.name}/",
        tags=_study_tags(job, cfg),
    )
    for r in results:  # the rounds on the job's own run, one point per round
        step.log_metrics(
            run, "collect", {"success": r.collect_success, "corrections": r.corrections}, r.round
        )
    return results


def _rounds_cost(results) -> dict:
    """The rounds' collection and training time, in the keys of the study's cost split."""
    return {
        "collect_s": sum(r.collect_s for r in results),
        "collect_policy_s": sum(r.collect_policy_s for r in results),
        "train_s": sum(r.train_s for r in results),
    }


def _job_dagger(job, p, cfg, ctx, run, tracker) -> dict:
    results = _dagger(job, p, cfg, ctx, run, tracker)
    return {
        "models": [str(r.model) for r in results],
        "stores": [str(r.store) for r in results],
        "collect_success": [r.collect_success for r in results],
        **_rounds_cost(results),
    }


def _job_dagger_eval(job, p, cfg, ctx, run, tracker) -> dict:
    from crdagger.runtime.policies import PolicySpec

    results = _dagger(job, p, cfg, ctx, run, tracker)
    ev = _evaluate(job, p, cfg, ctx, run, PolicySpec(ctx.base, str(results[-1].model)))
    return {
        **ev,
        "model": str(results[-1].model),
        "models": [str(r.model) for r in results],
        "collect_success": [r.collect_success for r in results],
        **_rounds_cost(results),
    }


JOB_KINDS: dict[str, Callable] = {
    "collect": _job_collect,
    "labels": _job_labels,
    "dagger": _job_dagger,
    "train-base": _job_train_base,
    "train-eval": _job_train_eval,
    "eval": _job_eval,
    "dagger-eval": _job_dagger_eval,
}


JOB_STEPS = {
    "collect": "collect",
    "labels": "decompose",
    "dagger": "dagger",
    "train-base": "train",
    "train-eval": "train",
    "eval": "eval",
    "dagger-eval": "dagger",
}
"""The kind of tracked step (``crdagger.step``) each job kind is; the job kind is a param."""


def _study_tags(job: Job, cfg: AblationConfig) -> dict[str, Any]:
    tags: dict[str, Any] = {T.STUDY: cfg.study, T.SEED: job.seed}
    if job.variant:
        tags[T.VARIANT] = job.variant
    return tags


_TRACKERS: dict[tuple, Any] = {}


def _worker_tracker(ref):
    """One tracker per store and process: opening an MLflow sqlite client costs ~1 s."""
    from crdagger import tracking

    key = (ref.null, ref.tracking_uri, ref.pending_dir)
    if key not in _TRACKERS:
        _TRACKERS[key] = tracking.tracker_for(ref)
    return _TRACKERS[key]


def run_job(payload: dict[str, Any]) -> dict[str, Any]:
    """Run one job as a child run of ``payload["ref"]`` (any process: spawned, Ray, or here).

    ``payload``: ``job`` (:class:`Job`), ``cfg`` (:class:`AblationConfig`), ``ctx``
    (:class:`StudyContext`), ``ref`` (the parent's :class:`~crdagger.tracking.RunRef`),
    ``inputs`` (outputs of the job's dependencies). Returns the job's outputs (JSON-able).
    """
    import torch

    torch.set_num_threads(1)
    job: Job = payload["job"]
    cfg: AblationConfig = payload["cfg"]
    ctx: StudyContext = payload["ctx"]
    ref = payload["ref"]
    params = _resolve(job.params, payload["inputs"])
    tracker = _worker_tracker(ref)
    t0 = time.perf_counter()
    with step.open_step(
        tracker,
        JOB_STEPS[job.kind],
        ctx.task,
        name=job.name,
        params={"kind": job.kind, "variant": job.variant, "seed": job.seed, **params},
        tags=_study_tags(job, cfg),
        parent=ref,
    ) as run:
        out = JOB_KINDS[job.kind](job, params, cfg, ctx, run, tracker)
        out["wall_s"] = time.perf_counter() - t0
        out["run_id"] = run.run_id
        run.log_metrics({"wall_s": out["wall_s"]})
    return out
