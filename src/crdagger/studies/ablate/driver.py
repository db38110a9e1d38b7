"""``crdagger ablate``: the paper's ablations (§5.3–§5.5, Appendix) as variant × seed sweeps.

A study is planned as a small graph of *jobs*, each one MLflow child run of the study's parent
run (created in the driver before any worker starts):

* preparation jobs — ``collect`` (correction episodes from the base), ``labels`` (a labelled
  copy of a store: decomposition strategy + look-ahead; a copy, so variants that need different
  labels never write into the same store), ``dagger`` (rounds of collection + training);
* arm jobs — one per variant × seed (``train-eval``: train the variant, evaluate it;
  ``eval``: evaluate a model made earlier; ``dagger-eval``: run DAgger rounds, evaluate the
  last model) and the *matched base arm* per seed (``base-s<k>``).

Every arm of repeat ``k`` is evaluated with ``EvalConfig(seed=seed + k)`` on the task's fixed
test cases, so all arms of a repeat meet the same cases, perception biases and noise. A job
starts as soon as its inputs exist; finished jobs are recorded in
``data/ablations/<study>-<task>-<stamp>/state.json`` (outputs: stores, checkpoints, results) and
``--resume`` reruns only the jobs that did not finish (FINISHED child run *and* recorded
outputs). At the end a summary table, the per-seed table and a stage-wise success plot with
Wilson intervals go to ``reports/ablate-<study>/<task>/`` and into the parent run's artifacts;
``crdagger report ablation <study>`` adds the paired comparison (each arm vs its matched base on
the same rollouts, :mod:`crdagger.reports.ablation`).

The studies (variants; what is shared; what differs):

``sampling``  uniform / around-onset / post-onset — one corrections store, one base; only the
    residual's sample weights differ (4x over the sampler window, :mod:`crdagger.data.samplers`).
``decomposition``  zero-label / whole-episode — the same store labelled both ways; it must hold
    whole-episode episodes (a collected batch gets 30%, the paper's 15 of 50).
``update-method``  compliant-residual, residual, retrain (demos + corrections, from scratch, the
    base's architecture), finetune, finetune-kl — one store.
``policy-head``  mlp / gaussian / flow heads of the compliant residual — one store.
``correction-method``  delta / takeover / offline (observe-then-collect) — each arm collects its
    own batch from the same base, then trains the compliant residual. Offline demos are fresh
    *expert* episodes: there is no base command under them and no button, so decomposing them
    against their own reference gives only the expert's tracking error, and the code labels them
    with the zero-label strategy (all frames, zero residual). The residual then has nothing to
    learn and behaves like the base — a known limitation of pairing observe-then-collect with a
    residual; the paper pairs it with retrain/finetune, which ``main-comparison`` covers (retrain
    and finetune learn offline demos' own ``pose_ref`` as the action label).
``batch-size``  one batch of ``episodes`` (50) vs a warm-up of 40% (20) then ``rounds`` (3)
    updates of 20% (10) each, via :func:`crdagger.studies.dagger.run_dagger`. By default each
    update retrains the residual on every batch so far (``cumulative = true``: the same data and
    epochs as the one-batch arm, only its collection differs: the later batches are collected
    with the intermediate residual running). ``cumulative = false`` trains each update on the
    newest batch only — the closest ``run_dagger`` offers to the paper's small-batch arm, which
    finetuned on the newest data (run_dagger trains from scratch; it has no warm start).
``multi-batch``  1, 2, 3 batches of ``episodes``: one DAgger run of ``rounds`` rounds per seed,
    every round's residual evaluated.
``tracking``  eq. 1 vs eq. 2 × look-ahead off (0 ms) / on (the latency estimated from the
    store) — the intention-misinterpretation study, default task gear-insert: corrections are
    collected under each control law (``RuntimeConfig(admittance=AdmittanceConfig(law=...))``
    carried by ``CollectConfig.runtime``), decomposed with both look-aheads, trained, and
    evaluated under the law they were collected with, beside a base arm under that law.
``main-comparison``  the paper's Fig. "Results": {delta, takeover, offline} ×
    {compliant-residual, residual, retrain, finetune, finetune-kl}.
"""

from __future__ import annotations

import json
import re
import shutil
import time
from collections.abc import Callable
from dataclasses import MISSING, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from crdagger import workspace
from crdagger.studies.specs import AblationConfig, SpecError
from crdagger.studies.state import StudyState

__all__ = [
    "AblationResult",
    "AblationState",
    "Job",
    "StudyContext",
    "latest_state",
    "plan_jobs",
    "resolve_context",
    "run_ablation",
    "run_job",
    "study_variants",
]

SHARED_STORE_STUDIES = ("sampling", "decomposition", "update-method", "policy-head")
CORRECTION_METHODS = ("delta", "takeover", "offline")
UPDATE_METHODS = ("compliant-residual", "residual", "retrain", "finetune", "finetune-kl")
RESIDUAL_METHODS = ("compliant-residual", "residual")
TRACKING_VARIANTS = {
    "eq1": ("eq1", 0.0),
    "eq1-lookahead": ("eq1", "auto"),
    "eq2": ("eq2", 0.0),
    "eq2-lookahead": ("eq2", "auto"),
}
ALL_MODES = ["delta", "whole-episode", "takeover", "offline"]
DEFAULT_EPISODES = 50
ARM_KINDS = ("train-eval", "eval", "dagger-eval")


def study_variants(study: str, rounds: int = 3) -> tuple[str, ...]:
    """The variants of ``study`` (``rounds``: multi-batch's number of batches)."""
    from crdagger.data.samplers import SAMPLER_KINDS
    from crdagger.policies.residual import HEADS

    return {
        "sampling": tuple(SAMPLER_KINDS),
        "decomposition": ("zero-label", "whole-episode"),
        "update-method": UPDATE_METHODS,
        "policy-head": tuple(HEADS),
        "correction-method": CORRECTION_METHODS,
        "batch-size": ("one-batch", "small-batches"),
        "multi-batch": tuple(
            f"{r}-batch" if r == 1 else f"{r}-batches" for r in range(1, rounds + 1)
        ),
        "tracking": tuple(TRACKING_VARIANTS),
        "main-comparison": tuple(f"{c}/{m}" for c in CORRECTION_METHODS for m in UPDATE_METHODS),
    }[study]


# ------------------------------------------------------------------------------------ planning


@dataclass(frozen=True)
class Job:
    """One child run. ``params`` values starting with ``@job.key[.index]`` are replaced by that
    job's outputs when this one starts (``deps`` lists those jobs)."""

    name: str
    kind: str
    """collect | labels | dagger | train-eval | eval | dagger-eval"""
    variant: str
    """The study variant, the base arm's label (``base``, ``base-eq1``), or ``""`` (preparation)."""
    seed: int
    params: dict[str, Any]
    deps: tuple[str, ...] = ()

    @property
    def is_arm(self) -> bool:
        return self.kind in ARM_KINDS


@dataclass
class StudyContext:
    """The resolved inputs every job sees (absolute paths)."""

    task: str
    directory: str
    base: str
    demos: str | None = None
    corrections: str | None = None
    """The shared corrections store (None: collected by a ``collect-shared`` job)."""
    base_model: dict[str, Any] = field(default_factory=dict)
    """The base's architecture, for retrain (the same network, trained from scratch)."""


def _strategy(cfg: AblationConfig, task: str) -> str:
    from crdagger.training.residual import DEFAULT_STRATEGY

    return cfg.strategy or DEFAULT_STRATEGY.get(task, "whole-episode")


def _whole(cfg: AblationConfig, task: str, n: int) -> int:
    if cfg.whole_episode is not None:
        return min(cfg.whole_episode, n)
    return 0 if _strategy(cfg, task) == "zero-label" else round(0.3 * n)


def _lookahead(cfg: AblationConfig) -> float | str:
    """The labels' look-ahead of the studies that do not vary it: the spec's, else estimated."""
    return "auto" if cfg.lookahead_ms is None else float(cfg.lookahead_ms)


def _slug(variant: str) -> str:
    return variant.replace("/", "-")


def _selected(cfg: AblationConfig) -> tuple[str, ...]:
    return tuple(cfg.variants or study_variants(cfg.study, cfg.rounds))


def _base_arm(seed: int, ctx: StudyContext, law: str | None = None) -> Job:
    arm = "base" if law is None else f"base-{law}"
    return Job(
        f"{arm}-s{seed}",
        "eval",
        arm,
        seed,
        {"arm": arm, "base": ctx.base, "residual": None, "law": law},
    )


def _residual_options(
    strategy: str, labels: str, sampler: str = "post-onset", head: str = "mlp"
) -> dict[str, Any]:
    return {
        "sampler": sampler,
        "sampler_weight": 4.0,
        "sampler_window_s": 0.3,
        "strategy": strategy,
        "head": head,
        "lookahead_ms": f"@{labels}.lookahead_ms",
    }


def _train_arm(
    variant: str,
    seed: int,
    method: str,
    labels: str,
    ctx: StudyContext,
    options: dict | None = None,
    law: str | None = None,
    matched: str = "base",
    demos: bool = False,
) -> Job:
    data = [f"@{labels}.store"]
    params: dict[str, Any] = {"arm": variant, "matched": matched, "method": method, "law": law}
    if method == "retrain":
        data = [ctx.demos, *data]
        params["model"] = ctx.base_model
    params["data"] = data
    if method in RESIDUAL_METHODS:
        params["options"] = options or {}
    return Job(f"{_slug(variant)}-s{seed}", "train-eval", variant, seed, params, (labels,))


def _labels_job(
    name: str,
    source: str,
    strategy: str,
    lookahead: float | str,
    seed: int,
    deps=(),
    modes=None,
    require_whole: bool = False,
    law: str | None = None,
) -> Job:
    return Job(
        name,
        "labels",
        "",
        seed,
        {
            "source": source,
            "strategy": strategy,
            "lookahead_ms": lookahead,
            "modes": modes or ["delta", "whole-episode"],
            "require_whole_episode": require_whole,
            "law": law,
        },
        tuple(deps),
    )


def plan_jobs(cfg: AblationConfig, ctx: StudyContext) -> list[Job]:
    """Every job of the study (pure: nothing runs, nothing is read)."""
    study, task = cfg.study, ctx.task
    n = cfg.episodes or DEFAULT_EPISODES
    seeds = [cfg.seed + k for k in range(cfg.seeds)]
    jobs: list[Job] = []
    strategy = _strategy(cfg, task)

    if study in SHARED_STORE_STUDIES:
        strategies = ["zero-label", "whole-episode"] if study == "decomposition" else [strategy]
        deps: tuple[str, ...] = ()
        source = ctx.corrections
        if source is None:
            whole = (
                cfg.whole_episode
                if cfg.whole_episode is not None
                else (round(0.3 * n) if study == "decomposition" else _whole(cfg, task, n))
            )
            jobs.append(
                Job(
                    "collect-shared",
                    "collect",
                    "",
                    cfg.seed,
                    {
                        "mode": "delta",
                        "episodes": n,
                        "whole_episode": min(whole, n),
                        "collect_seed": cfg.seed + 1,
                        "law": None,
                    },
                )
            )
            source, deps = "@collect-shared.store", ("collect-shared",)
        for st in strategies:
            jobs.append(
                _labels_job(
                    f"labels-{st}",
                    source,
                    st,
                    _lookahead(cfg),
                    cfg.seed,
                    deps,
                    require_whole=(study == "decomposition" and st == "whole-episode"),
                )
            )
        for s in seeds:
            jobs.append(_base_arm(s, ctx))
            for v in study_variants(study):
                if study == "sampling":
                    jobs.append(
                        _train_arm(
                            v,
                            s,
                            "compliant-residual",
                            f"labels-{strategy}",
                            ctx,
                            _residual_options(strategy, f"labels-{strategy}", sampler=v),
                        )
                    )
                elif study == "decomposition":
                    jobs.append(
                        _train_arm(
                            v,
                            s,
                            "compliant-residual",
                            f"labels-{v}",
                            ctx,
                            _residual_options(v, f"labels-{v}"),
                        )
                    )
                elif study == "policy-head":
                    jobs.append(
                        _train_arm(
                            v,
                            s,
                            "compliant-residual",
                            f"labels-{strategy}",
                            ctx,
                            _residual_options(strategy, f"labels-{strategy}", head=v),
                        )
                    )
                else:  # update-method
                    jobs.append(
                        _train_arm(
                            v,
                            s,
                            v,
                            f"labels-{strategy}",
                            ctx,
                            _residual_options(strategy, f"labels-{strategy}"),
                        )
                    )

    elif study in ("correction-method", "main-comparison"):
        for s in seeds:
            jobs.append(_base_arm(s, ctx))
            for c in CORRECTION_METHODS:
                st = "zero-label" if c == "offline" else strategy
                whole = _whole(cfg, task, n) if c == "delta" else 0
                jobs.append(
                    Job(
                        f"collect-{c}-s{s}",
                        "collect",
                        "",
                        s,
                        {
                            "mode": c,
                            "episodes": n,
                            "whole_episode": whole,
                            "collect_seed": s + 1,
                            "law": None,
                        },
                    )
                )
                lab = f"labels-{c}-s{s}"
                jobs.append(
                    _labels_job(
                        lab,
                        f"@collect-{c}-s{s}.store",
                        st,
                        _lookahead(cfg),
                        s,
                        (f"collect-{c}-s{s}",),
                        modes=ALL_MODES,
                    )
                )
                methods = (
                    ("compliant-residual",) if study == "correction-method" else UPDATE_METHODS
                )
                for m in methods:
                    v = c if study == "correction-method" else f"{c}/{m}"
                    jobs.append(_train_arm(v, s, m, lab, ctx, _residual_options(st, lab)))

    elif study == "tracking":
        for s in seeds:
            for law in ("eq1", "eq2"):
                jobs.append(_base_arm(s, ctx, law))
                jobs.append(
                    Job(
                        f"collect-{law}-s{s}",
                        "collect",
                        "",
                        s,
                        {
                            "mode": "delta",
                            "episodes": n,
                            "whole_episode": _whole(cfg, task, n),
                            "collect_seed": s + 1,
                            "law": law,
                        },
                    )
                )
            for v, (law, la) in TRACKING_VARIANTS.items():
                lab = f"labels-{law}-{'la-est' if la == 'auto' else 'la0'}-s{s}"
                if not any(j.name == lab for j in jobs):
                    jobs.append(
                        _labels_job(
                            lab,
                            f"@collect-{law}-s{s}.store",
                            strategy,
                            la,
                            s,
                            (f"collect-{law}-s{s}",),
                            law=law,
                        )
                    )
                jobs.append(
                    _train_arm(
                        v,
                        s,
                        "compliant-residual",
                        lab,
                        ctx,
                        _residual_options(strategy, lab),
                        law=law,
                        matched=f"base-{law}",
                    )
                )

    elif study == "batch-size":
        small, first = max(1, round(0.2 * n)), max(1, round(0.4 * n))
        arms = {
            "one-batch": {"rounds": 1, "batch_size": n, "warmup": None},
            "small-batches": {"rounds": 1 + cfg.rounds, "batch_size": small, "warmup": first},
        }
        for s in seeds:
            jobs.append(_base_arm(s, ctx))
            for v, a in arms.items():
                whole = _whole(cfg, task, a["batch_size"])
                jobs.append(
                    Job(
                        f"{v}-s{s}",
                        "dagger-eval",
                        v,
                        s,
                        {
                            "arm": v,
                            "matched": "base",
                            "base": ctx.base,
                            **a,
                            "whole_episode": whole,
                            "collect_seed": s + 1,
                            "cumulative": cfg.cumulative,
                            "options": {
                                "sampler": "post-onset",
                                "head": "mlp",
                                "strategy": strategy,
                            },
                        },
                    )
                )

    elif study == "multi-batch":
        for s in seeds:
            jobs.append(_base_arm(s, ctx))
            dj = f"dagger-s{s}"
            jobs.append(
                Job(
                    dj,
                    "dagger",
                    "",
                    s,
                    {
                        "rounds": cfg.rounds,
                        "batch_size": n,
                        "warmup": None,
                        "whole_episode": _whole(cfg, task, n),
                        "collect_seed": s + 1,
                        "cumulative": cfg.cumulative,
                        "options": {"sampler": "post-onset", "head": "mlp", "strategy": strategy},
                    },
                )
            )
            for r, v in enumerate(study_variants(study, cfg.rounds)):
                jobs.append(
                    Job(
                        f"{v}-s{s}",
                        "eval",
                        v,
                        s,
                        {
                            "arm": v,
                            "matched": "base",
                            "base": ctx.base,
                            "residual": f"@{dj}.models.{r}",
                            "law": None,
                        },
                        (dj,),
                    )
                )
    else:  # pragma: no cover - AblationConfig validates the name
        raise SpecError(f"unknown ablation {study!r}")
    return _prune(jobs, set(_selected(cfg)))


def _prune(jobs: list[Job], keep: set[str]) -> list[Job]:
    """Drop unselected variants and the preparation only they needed (base arms stay)."""
    arms = [j for j in jobs if j.is_arm and (j.variant in keep or j.variant.startswith("base"))]
    need = {j.name for j in arms}
    by_name = {j.name: j for j in jobs}
    stack = [d for j in arms for d in j.deps]
    while stack:
        d = stack.pop()
        if d not in need:
            need.add(d)
            stack.extend(by_name[d].deps)
    return [j for j in jobs if j.name in need]


def _needs(cfg: AblationConfig) -> tuple[bool, bool]:
    """(needs demos, needs a shared corrections store from the workspace)."""
    selected = _selected(cfg)
    demos = cfg.study in ("update-method", "main-comparison") and any(
        v.endswith("retrain") for v in selected
    )
    collect = cfg.corrections == "collect" or (cfg.corrections is None and cfg.episodes is not None)
    return demos, cfg.study in SHARED_STORE_STUDIES and not collect


def resolve_context(cfg: AblationConfig, directory: Path) -> StudyContext:
    """Resolve the inputs (default: the workspace's latest); :class:`MissingStepError` names
    the step to run when one is missing."""
    from crdagger.policies.checkpoint import read_checkpoint

    task = cfg.task or workspace.default_task()
    hint = f" (or `crdagger pipeline --task {task}`, which makes demos, a base and corrections)"

    def existing(p: str | None, what: str, latest: Callable[[], Path]) -> str:
        if p is None:
            try:
                return str(latest().resolve())
            except workspace.MissingStepError as e:
                raise workspace.MissingStepError(f"{e}{hint}") from None
        path = Path(p).resolve()
        if not path.exists():
            raise workspace.MissingStepError(f"{what} {path} does not exist{hint}")
        return str(path)

    base = existing(cfg.base, "base checkpoint", lambda: workspace.latest_model(task, "base"))
    needs_demos, needs_corr = _needs(cfg)
    demos = (
        existing(cfg.demos, "demos store", lambda: workspace.latest_store(task, "demos"))
        if needs_demos
        else None
    )
    corr = (
        existing(
            cfg.corrections,
            "corrections store",
            lambda: workspace.latest_store(task, "corrections"),
        )
        if needs_corr
        else None
    )
    model: dict[str, Any] = {}
    if needs_demos:
        model = {k: v for k, v in read_checkpoint(base).model_config.items() if k != "obs_dim"}
    return StudyContext(
        task=task,
        directory=str(directory.resolve()),
        base=base,
        demos=demos,
        corrections=corr,
        base_model=model,
    )


# ------------------------------------------------------------------------------------ the jobs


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


def _runtime(cfg: AblationConfig, law: str | None):
    from crdagger.runtime.episode import RuntimeConfig

    rt = RuntimeConfig(duration_s=cfg.episode_s)
    return replace(rt, admittance=replace(rt.admittance, law=law)) if law else rt


def _fit(cfg: AblationConfig, method: str, seed: int):
    from crdagger.studies.pipeline import PipelineConfig
    from crdagger.training.fit import FitConfig

    kw: dict[str, Any] = {"seed": seed}
    if cfg.batch_size is not None:
        kw["batch_size"] = cfg.batch_size
    if cfg.max_steps is not None:
        kw["max_steps"] = cfg.max_steps
    if method in RESIDUAL_METHODS:  # the residual's own defaults (ResidualTrainConfig)
        return FitConfig(epochs=cfg.residual_epochs, warmup_steps=50, ema=False, **kw)
    if method == "retrain":  # from scratch, so at the base's learning rate (docs/training.md)
        return FitConfig(epochs=cfg.retrain_epochs, lr=PipelineConfig.base_lr, **kw)
    return FitConfig(epochs=cfg.finetune_epochs, **kw)


def _fresh(path: Path) -> Path:
    """A job's own output path, emptied (a rerun after a crash starts clean)."""
    if path.exists():
        shutil.rmtree(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def _job_collect(job, p, cfg, ctx, run, tracker) -> dict:
    from crdagger.data.store import EpisodeStore
    from crdagger.runtime.collect import CollectConfig, collect_to_store
    from crdagger.sim.tasks import get_task

    task = get_task(ctx.task)
    store = _fresh(Path(ctx.directory) / "stores" / f"{job.name}.zarr")
    ccfg = CollectConfig(
        mode=p["mode"],
        policy=ctx.base,
        episodes=p["episodes"],
        whole_episode=p["whole_episode"],
        seed=p["collect_seed"],
        runtime=_runtime(cfg, p["law"]),
    )
    run.use_model(ctx.base)
    summary, ids = collect_to_store(task, ccfg, store)
    success = summary.rates()[task.stages[-1]][0] / max(1, len(ids))
    run.log_metrics(
        {
            "collect.success": success,
            "collect.corrections": float(sum(summary.corrections)),
            "collect.episodes": float(len(ids)),
            "collect.rollouts_observed": float(summary.rollouts_observed),
            "collect.wall_s": summary.wall_s,
        }
    )
    run.log_output("dataset", store, digest=EpisodeStore.open(store).digest())
    return {
        "store": str(store),
        "episodes": len(ids),
        "success": success,
        "corrections": int(sum(summary.corrections)),
    }


def _job_labels(job, p, cfg, ctx, run, tracker) -> dict:
    from crdagger.data.decompose import DecomposeConfig, decompose_store, estimate_store_lookahead_s
    from crdagger.data.store import EpisodeStore

    src = EpisodeStore.open(p["source"])
    run.log_dataset(src.path, src.digest(), src.path.name, context="training")
    # As ensure_labels: data collected with a residual running is labelled against the base.
    with_residual = any("residual" in src.streams(i) for i in src.episode_ids[:5])
    reference = "base_commands" if with_residual else "pose_ref"
    la = p["lookahead_ms"]
    if la == "auto":
        est = estimate_store_lookahead_s(src.path)
        la = 1000.0 * est["lookahead_s"]
        run.log_metrics({"labels.lookahead_fit_error_mm": est["error_mm"]})
    out = _fresh(Path(ctx.directory) / "stores" / f"{job.name}.zarr")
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
    if p["require_whole_episode"] and rep.whole_episode_episodes == 0:
        raise ValueError(
            f"store {src.path} has no whole-episode corrections, so the whole-episode arm would "
            f"train on button-held segments only: collect some with `crdagger collect --mode delta "
            f"--task {ctx.task} --episodes 50 --whole-episode 15` (or run the ablation with "
            "--episodes N to collect a fresh batch)"
        )
    run.log_metrics(
        {
            "labels.lookahead_ms": float(la),
            "labels.train_frames": float(rep.train_frames),
            "labels.correction_frames": float(rep.correction_frames),
            "labels.tracking_warnings": float(len(rep.warnings)),
            "labels.whole_episode_episodes": float(rep.whole_episode_episodes),
        }
    )
    run.log_dict(rep.to_json(), "decompose.json")
    run.log_output("dataset", out)
    return {
        "store": str(out),
        "lookahead_ms": float(la),
        "strategy": p["strategy"],
        "tracking_warnings": len(rep.warnings),
        "train_frames": rep.train_frames,
    }


def _evaluate(job, p, cfg, ctx, run, spec) -> dict:
    from crdagger.evaluation import EvalConfig, evaluate_arms
    from crdagger.sim.tasks import get_task

    task = get_task(ctx.task)
    store = _fresh(Path(ctx.directory) / "evals" / f"{job.name}.zarr")
    ecfg = EvalConfig(
        episodes=cfg.eval_episodes, seed=job.seed, workers=1, runtime=_runtime(cfg, p.get("law"))
    )
    run.use_model(spec.residual or spec.base)
    res = evaluate_arms(task, [spec], ecfg, store)[0]
    tab = res.table()
    run.log_table(tab, "stagewise.csv")
    run.log_metrics(
        {f"eval.{r['stage']}": r["rate"] for r in tab.to_dict("records")}
        | {"eval.success": res.success_rate(), "eval.wall_s": res.wall_s}
    )
    run.log_output("dataset", store)
    return {
        "arm": p["arm"],
        "seed": job.seed,
        "matched": p.get("matched"),
        "eval_store": str(store),
        "stages": {r["stage"]: [int(r["success"]), int(r["n"])] for r in tab.to_dict("records")},
        "success": res.success_rate(),
        "n": len(res.results),
    }


def _job_train_eval(job, p, cfg, ctx, run, tracker) -> dict:
    from crdagger.data.store import EpisodeStore
    from crdagger.runtime.policies import PolicySpec
    from crdagger.training.methods import TrainRequest, train

    method = p["method"]
    out = _fresh(Path(ctx.directory) / "models" / job.name)
    for d in p["data"]:
        s = EpisodeStore.open(d)
        run.log_dataset(s.path, s.digest(), s.path.name, context="training")
    residual = method in RESIDUAL_METHODS
    req = TrainRequest(
        method=method,
        task=ctx.task,
        data=tuple(p["data"]),
        out_dir=out,
        base=None if method == "retrain" else Path(ctx.base),
        fit=_fit(cfg, method, job.seed),
        model=p.get("model") or {},
        kl_weight=cfg.kl_weight,
        options=p.get("options") or {},
    )
    if method != "retrain":
        run.use_model(ctx.base)
    t0 = time.perf_counter()
    res = train(req)
    run.log_metrics(
        {
            "train.best_val_loss": res.fit.best_val_loss
            if res.fit.best_val_loss is not None
            else float("nan"),
            "train.n_train_samples": float(res.n_train_samples),
            "train.wall_s": time.perf_counter() - t0,
        }
    )
    run.log_output("model", out)
    spec = PolicySpec(ctx.base, str(out)) if residual else PolicySpec(str(out))
    return {**_evaluate(job, p, cfg, ctx, run, spec), "model": str(out)}


def _job_eval(job, p, cfg, ctx, run, tracker) -> dict:
    from crdagger.runtime.policies import PolicySpec

    return _evaluate(job, p, cfg, ctx, run, PolicySpec(p["base"], p.get("residual")))


def _dagger(job, p, cfg, ctx, run, tracker) -> list:
    from crdagger import tracking
    from crdagger.studies.dagger import DaggerConfig, run_dagger

    dcfg = DaggerConfig(
        task=ctx.task,
        rounds=p["rounds"],
        batch_size=p["batch_size"],
        warmup=p["warmup"],
        whole_episode=p["whole_episode"],
        method="compliant-residual",
        cumulative=p["cumulative"],
        options=p["options"],
        fit=_fit(cfg, "compliant-residual", job.seed),
        seed=p["collect_seed"],
    )

    def run_step(name, params, fn):  # each round's step is a grandchild run of the study
        tags = {
            tracking.tags.STEP: name,
            tracking.tags.TASK: ctx.task,
            tracking.tags.STUDY: cfg.study,
            tracking.tags.SEED: job.seed,
        }
        with tracker.run(
            f"{job.name}/{name}", run.ref.experiment, params=params, tags=tags, parent=run
        ) as r:
            return fn(r)

    results = run_dagger(dcfg, Path(ctx.base), run_step=run_step)
    for r in results:
        run.log_metrics(
            {
                "dagger.collect_success": r.collect_success,
                "dagger.corrections": float(r.corrections),
            },
            step=r.round,
        )
    return results


def _job_dagger(job, p, cfg, ctx, run, tracker) -> dict:
    results = _dagger(job, p, cfg, ctx, run, tracker)
    return {
        "models": [str(r.model) for r in results],
        "stores": [str(r.store) for r in results],
        "collect_success": [r.collect_success for r in results],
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
    }


JOB_KINDS: dict[str, Callable] = {
    "collect": _job_collect,
    "labels": _job_labels,
    "dagger": _job_dagger,
    "train-eval": _job_train_eval,
    "eval": _job_eval,
    "dagger-eval": _job_dagger_eval,
}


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

    from crdagger import tracking

    torch.set_num_threads(1)
    job: Job = payload["job"]
    cfg: AblationConfig = payload["cfg"]
    ctx: StudyContext = payload["ctx"]
    ref = payload["ref"]
    params = _resolve(job.params, payload["inputs"])
    tracker = _worker_tracker(ref)
    T = tracking.tags
    tags = {T.STEP: f"ablate-{job.kind}", T.TASK: ctx.task, T.STUDY: cfg.study, T.SEED: job.seed}
    if job.variant:
        tags[T.VARIANT] = job.variant
    t0 = time.perf_counter()
    with tracker.run(
        job.name,
        ref.experiment,
        params={"kind": job.kind, "variant": job.variant, "seed": job.seed, **params},
        tags=tags,
        parent=ref,
    ) as run:
        out = JOB_KINDS[job.kind](job, params, cfg, ctx, run, tracker)
        out["wall_s"] = time.perf_counter() - t0
        out["run_id"] = run.run_id
        run.log_metrics({"wall_s": out["wall_s"]})
    return out


# ------------------------------------------------------------------------------------ the driver


class AblationState(StudyState):
    """``state.json`` of one study (see :class:`~crdagger.studies.state.StudyState`)."""


def report_dir(study: str, task: str) -> Path:
    """Where an ablation's summary, per-seed table and plots go: one directory per study and
    task, so the same study on another task does not overwrite it."""
    return workspace.reports_dir() / f"ablate-{study}" / task


def arm_evals(state: AblationState) -> list:
    """The evaluated arms of a study's state, for :func:`crdagger.reports.ablation.paired_comparison`."""
    from crdagger.reports.ablation import ArmEval

    out = []
    for name, o in state.outputs.items():
        if "eval_store" not in o:
            continue
        seed = o.get("seed")
        if seed is None:  # states written before the seed was recorded: the job name's suffix
            m = re.search(r"-s(\d+)$", name)
            seed = int(m.group(1)) if m else 0
        out.append(ArmEval(o["arm"], int(seed), o["eval_store"], o.get("matched")))
    order = study_variants(state.config["study"], state.config.get("rounds", 3))
    return sorted(
        out,
        key=lambda a: (
            not a.arm.startswith("base"),
            order.index(a.arm) if a.arm in order else len(order),
            a.arm,
            a.seed,
        ),
    )


def _states_dir() -> Path:
    return workspace.data_dir() / "ablations"


def latest_state(study: str, task: str) -> AblationState | None:
    d = _states_dir()
    found = (
        sorted(p for p in d.glob(f"{study}-{task}-*") if (p / "state.json").is_file())
        if d.is_dir()
        else []
    )
    return AblationState.load(found[-1]) if found else None


@dataclass
class AblationResult:
    study: str
    task: str
    directory: Path
    parent_run_id: str | None
    summary: Any
    """pandas DataFrame: one row per arm (variants and base arms), pooled over seeds."""
    per_seed: Any
    """pandas DataFrame: one row per arm × seed × stage."""
    report_dir: Path | None
    files: dict[str, Path]
    ran: list[str]
    reused: list[str]
    failed: dict[str, str]
    wall_s: float


Event = Callable[[str, str, str], None]
"""``on_event(what, job, message)``: what = plan | start | done | reused | failed | skipped | report"""


def run_ablation(
    cfg: AblationConfig, tracker, *, resume: bool = False, on_event: Event | None = None
) -> AblationResult:
    """Plan and run ``cfg``'s study (see the module docstring); returns its tables and files.

    Failed jobs do not stop the others (their dependants are skipped); they are listed in
    ``result.failed`` and rerun by ``resume=True``.
    """
    from crdagger.sim.tasks import get_task
    from crdagger.studies.executors import make_executor

    t0 = time.perf_counter()
    note = on_event or (lambda what, job, msg: None)
    task = cfg.task or workspace.default_task()
    try:
        get_task(task)
    except KeyError as e:
        raise SpecError(str(e.args[0])) from None
    cfg = replace(cfg, task=task)
    executor = make_executor(cfg.executor, cfg.workers)  # fails early (e.g. Ray missing)
    try:
        return _run(cfg, tracker, executor, resume, note, t0)
    finally:
        executor.close()


def _run(cfg, tracker, executor, resume, note, t0) -> AblationResult:
    from crdagger import tracking

    task = cfg.task
    state = latest_state(cfg.study, task) if resume else None
    if state is not None:
        # a setting added after the study started counts as its default there
        defaults = {f.name: f.default for f in fields(AblationConfig) if f.default is not MISSING}
        state.config = {k: state.config.get(k, defaults.get(k)) for k in cfg.identity()}
    if state is not None and state.config != cfg.identity():
        diff = [
            f"{k}: {state.config.get(k)!r} -> {v!r}"
            for k, v in cfg.identity().items()
            if state.config.get(k) != v
        ]
        raise SpecError(
            f"cannot resume {state.directory}: it ran with other settings ({'; '.join(diff)}); rerun with the same options, or without --resume"
        )
    if state is None:
        if resume:
            note(
                "plan",
                "",
                f"no earlier {cfg.study} ablation of {task} to resume; starting a new one",
            )
        d = _states_dir() / f"{cfg.study}-{task}-{workspace.stamp()}"
        d.mkdir(parents=True)
        state = AblationState(directory=d, config=cfg.identity())
        state.save()
    ctx = resolve_context(cfg, state.directory)
    jobs = plan_jobs(cfg, ctx)
    note(
        "plan",
        "",
        f"{len(jobs)} child runs ({sum(j.is_arm for j in jobs)} evaluated arms) in {state.directory}",
    )

    T = tracking.tags
    if state.parent_run_id is not None:
        parent_ctx = tracker.resume(state.parent_run_id)
    else:
        params = {
            **cfg.identity(),
            "base": ctx.base,
            "demos": ctx.demos,
            "corrections": ctx.corrections,
            "jobs": [j.name for j in jobs],
        }
        parent_ctx = tracker.parent(
            f"ablate-{cfg.study}-{task}",
            f"ablate-{cfg.study}",
            params=params,
            tags={T.STEP: "ablate", T.STUDY: cfg.study, T.TASK: task},
        )
    with parent_ctx as parent:
        # a --no-track resume keeps the recorded parent (a null run has no id)
        state.parent_run_id = parent.run_id or state.parent_run_id
        state.save()
        finished = set(state.outputs)
        children = getattr(tracker, "children", None)
        if children is not None and parent.run_id:
            finished &= set(children(parent.ref, status="FINISHED"))
        reused = [j.name for j in jobs if j.name in finished]
        for name in reused:
            note("reused", name, "finished earlier")
        state.failed = {}
        todo = [j for j in jobs if j.name not in finished]
        outputs = {k: v for k, v in state.outputs.items() if k in finished}
        base_payload = {"cfg": cfg, "ctx": ctx, "ref": parent.ref}
        ran = _schedule(todo, outputs, state, executor, base_payload, note)
        summary, per_seed, report_dir, files = _report(cfg, jobs, outputs, parent, state)
        if report_dir is not None:
            note("report", "", str(report_dir))
        parent.log_metrics(
            {
                "jobs.ran": float(len(ran)),
                "jobs.reused": float(len(reused)),
                "jobs.failed": float(len(state.failed)),
            }
        )
    return AblationResult(
        cfg.study,
        task,
        state.directory,
        state.parent_run_id,
        summary,
        per_seed,
        report_dir,
        files,
        ran,
        reused,
        dict(state.failed),
        time.perf_counter() - t0,
    )


def _schedule(
    todo: list[Job], outputs: dict, state: AblationState, executor, base_payload: dict, note
) -> list[str]:
    """Start every job whose inputs exist, record each as it ends; returns the jobs that ran.
    A failed job's dependants are skipped (recorded in ``state.failed``, rerun on resume)."""
    ran: list[str] = []
    running: dict[int, Job] = {}
    while todo or running:
        for j in list(todo):
            bad = [d for d in j.deps if d in state.failed]
            if bad:
                todo.remove(j)
                state.failed[j.name] = f"skipped: its input {bad[0]} failed"
                note("skipped", j.name, state.failed[j.name])
            elif all(d in outputs for d in j.deps):
                todo.remove(j)
                payload = {**base_payload, "job": j, "inputs": {d: outputs[d] for d in j.deps}}
                running[executor.submit(run_job, payload)] = j
                note("start", j.name, j.kind)
        if not running:
            break
        handle, ok, value = executor.wait_one()
        j = running.pop(handle)
        if ok:
            outputs[j.name] = state.outputs[j.name] = value
            ran.append(j.name)
            msg = f"{value['success']:.0%} success ({value['n']} rollouts) " if j.is_arm else ""
            note("done", j.name, f"{msg}{value['wall_s']:.1f} s")
        else:
            state.outputs.pop(j.name, None)
            state.failed[j.name] = f"{type(value).__name__}: {value}"
            note("failed", j.name, state.failed[j.name])
        state.save()
    return ran


_METRIC_KEY = re.compile(r"[^\w.\- /:]")


def _report(cfg: AblationConfig, jobs: list[Job], outputs: dict, parent, state: AblationState):
    """Per-seed and summary tables, the stage-wise plot; saved and logged to the parent run."""
    import pandas as pd
    from scipy.stats import binomtest

    from crdagger.reports.stagewise import stagewise_success

    arms = [j for j in jobs if j.is_arm and j.name in outputs]
    # base arms first, then the variants in the study's order
    arms.sort(
        key=lambda j: (
            not j.variant.startswith("base"),
            [j2.variant for j2 in jobs if j2.is_arm].index(j.variant),
            j.seed,
        )
    )
    rows = []
    for j in arms:
        o = outputs[j.name]
        for stage, (k, n) in o["stages"].items():
            rows.append(
                {
                    "arm": o["arm"],
                    "seed": j.seed,
                    "stage": stage,
                    "successes": k,
                    "n": n,
                    "rate": k / n if n else float("nan"),
                    "matched_base": o.get("matched"),
                    "run_id": o.get("run_id"),
                    "eval_store": o["eval_store"],
                }
            )
    per_seed = pd.DataFrame(
        rows,
        columns=[
            "arm",
            "seed",
            "stage",
            "successes",
            "n",
            "rate",
            "matched_base",
            "run_id",
            "eval_store",
        ],
    )
    if per_seed.empty:
        return pd.DataFrame(), per_seed, None, {}
    stages = list(dict.fromkeys(per_seed["stage"]))
    final = per_seed[per_seed["stage"] == stages[-1]]
    summary_rows = []
    for arm, g in final.groupby("arm", sort=False):
        k, n = int(g["successes"].sum()), int(g["n"].sum())
        ci = binomtest(k, n).proportion_ci(method="wilson")
        row = {
            "arm": arm,
            "seeds": len(g),
            "successes": k,
            "n": n,
            "rate": k / n,
            "ci_low": ci.low,
            "ci_high": ci.high,
            "seed_mean": g["rate"].mean(),
            "seed_std": g["rate"].std(ddof=1) if len(g) > 1 else 0.0,
            "matched_base": g["matched_base"].iloc[0],
        }
        for st in stages:
            gs = per_seed[(per_seed["arm"] == arm) & (per_seed["stage"] == st)]
            row[f"rate:{st}"] = gs["successes"].sum() / gs["n"].sum()
        summary_rows.append(row)
    summary = pd.DataFrame(summary_rows)
    rate = dict(zip(summary["arm"], summary["rate"], strict=True))
    summary["base_rate"] = [
        rate.get(b) if isinstance(b, str) else None for b in summary["matched_base"]
    ]
    summary["vs_base"] = summary["rate"] - summary["base_rate"].astype(float)

    out_dir = report_dir(cfg.study, cfg.task)
    out_dir.mkdir(parents=True, exist_ok=True)
    rep = stagewise_success(
        [outputs[j.name]["eval_store"] for j in arms], [outputs[j.name]["arm"] for j in arms]
    )
    fig = rep.figures["stagewise"]
    fig.suptitle(
        f"ablation {cfg.study} on {cfg.task}: {len(set(per_seed['seed']))} seed(s), same test cases for every arm",
        fontsize=11,
    )
    files = rep.save(out_dir)
    rep.close()
    for name, df in (("summary.csv", summary), ("per-seed.csv", per_seed)):
        df.to_csv(out_dir / name, index=False)
        files[name] = out_dir / name
    meta = {
        "study": cfg.study,
        "task": cfg.task,
        "config": cfg.identity(),
        "state": str(state.directory),
        "parent_run_id": parent.run_id,
        "failed": state.failed,
    }
    (out_dir / "ablation.json").write_text(json.dumps(meta, indent=2, default=str) + "\n")
    files["ablation.json"] = out_dir / "ablation.json"
    for f in files.values():
        parent.log_artifact(f, subdir="report")
    metrics = {}
    for r in summary.to_dict("records"):
        key = _METRIC_KEY.sub("_", r["arm"])
        metrics |= {
            f"{key}.success": r["rate"],
            f"{key}.ci_low": r["ci_low"],
            f"{key}.ci_high": r["ci_high"],
        }
    parent.log_metrics(metrics)
    parent.log_output("report", out_dir)
    return summary, per_seed, out_dir, files
