"""The driver: plan a study, run its jobs on an executor as their inputs appear, record each
finished job (``--resume`` reruns only the others), and write the report.

The parent MLflow run is opened here before any worker starts; every job is one child run of
it (:func:`crdagger.studies.ablate.jobs.run_job`). Finished jobs are recorded in
``data/ablations/<study>-<task>-<stamp>/state.json`` (outputs: stores, checkpoints, results);
a job counts as finished when its child run is FINISHED *and* its outputs are recorded.
"""

from __future__ import annotations

import json
import re
import time
from collections.abc import Callable
from dataclasses import MISSING, dataclass, fields, replace
from pathlib import Path
from typing import Any

from crdagger import workspace
from crdagger.studies.ablate.jobs import run_job
from crdagger.studies.ablate.plans import Job, StudyContext, plan_jobs, resolve_context
from crdagger.studies.specs import AblationConfig, SpecError, study_variants
from crdagger.studies.state import StudyState

__all__ = [
    "AblationResult",
    "AblationState",
    "arm_evals",
    "latest_state",
    "level_arms",
    "report_dir",
    "run_ablation",
]


class AblationState(StudyState):
    """``state.json`` of one study (see :class:`~crdagger.studies.state.StudyState`)."""


def obs_suffix(obs: str) -> str:
    """What an image study adds to its directory and report names (a low-dim one: nothing,
    so the names of the studies recorded before ``obs`` existed stay theirs)."""
    return "" if obs == "lowdim" else f"-{obs}"


def report_dir(study: str, task: str, obs: str = "lowdim") -> Path:
    """Where an ablation's summary, per-seed table and plots go: one directory per study,
    task and observation kind, so the same study on another task, or with the wrist camera,
    does not overwrite it."""
    return workspace.reports_dir() / f"ablate-{study}" / f"{task}{obs_suffix(obs)}"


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
    c = state.config
    levels = level_arms(c)
    order = tuple(levels.values()) if levels else study_variants(c["study"], c.get("rounds", 3))
    return sorted(
        out,
        key=lambda a: (
            not a.arm.startswith("base"),
            order.index(a.arm) if a.arm in order else len(order),
            a.arm,
            a.seed,
        ),
    )


INPUTS = ("base", "demos", "corrections")
"""What a study reads from the workspace (the latest unless a spec or an option names it)."""


def resume_context(cfg: AblationConfig, state: AblationState) -> StudyContext:
    """The inputs of a resumed study: the ones it started from (its ``state.inputs``), not the
    workspace's latest, which a later collection or training may have replaced. A recorded
    input that is gone is a :class:`~crdagger.workspace.MissingStepError` naming it. A study
    written before inputs were recorded resolves the latest, as it did."""
    started = {
        k: v for k, v in state.inputs.items() if k in INPUTS and v and getattr(cfg, k) is None
    }
    gone = [f"{k} {v}" for k, v in started.items() if not Path(v).exists()]
    if gone:
        raise workspace.MissingStepError(
            f"cannot resume {state.directory}: it started from {', '.join(gone)}, which no "
            "longer exists; rerun without --resume to start a new study on the latest inputs"
        )
    return resolve_context(replace(cfg, **started), state.directory)


def _config(config: dict) -> AblationConfig:
    """A recorded ``state.json`` config as an :class:`AblationConfig` (only the study's keys)."""
    known = {f.name for f in fields(AblationConfig)}
    return AblationConfig(**{k: v for k, v in config.items() if k in known})


def level_arms(config: dict) -> dict[int, str] | None:
    """correction-budget / base-quality: level (budget, demo count) -> its arm, in curve
    order, from a recorded config; None for the other studies."""
    if config.get("study") not in ("correction-budget", "base-quality"):
        return None
    cfg = _config(config)
    levels = cfg.levels()
    if levels is None:
        return None
    return dict(zip(levels, study_variants(cfg.study, cfg.rounds, levels), strict=True))


def _states_dir() -> Path:
    return workspace.data_dir() / "ablations"


_STAMP = re.compile(r"\d{8}T\d{12}Z")
"""A study directory's stamp (:func:`crdagger.workspace.stamp`)."""


def _state_dir_name(study: str, task: str, obs: str, stamp: str) -> str:
    return f"{study}-{task}{obs_suffix(obs)}-{stamp}"


def latest_state(study: str, task: str, obs: str = "lowdim") -> AblationState | None:
    """The latest run of ``study`` on ``task`` with ``obs`` (exactly: not the same study on a
    task whose name extends ``task``'s, gear-insert-nomesh for gear-insert, nor its image run)."""
    d = _states_dir()
    prefix = _state_dir_name(study, task, obs, "")
    found = (
        sorted(
            p
            for p in d.glob(f"{prefix}*")
            if _STAMP.fullmatch(p.name[len(prefix) :]) and (p / "state.json").is_file()
        )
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
    cost: Any = None
    """pandas DataFrame: where the jobs' time went (:func:`~crdagger.reports.ablation_summary.study_cost`)."""
    obs: str = "lowdim"
    """What the study's policies saw: ``lowdim`` or ``image`` (the wrist camera)."""


Event = Callable[[str, str, str], None]
"""``on_event(what, job, message)``: what = plan | start | done | reused | failed | skipped | report"""


def run_ablation(
    cfg: AblationConfig, tracker, *, resume: bool = False, on_event: Event | None = None
) -> AblationResult:
    """Plan and run ``cfg``'s study (see the module docstring); returns its tables and files.

    Failed jobs do not stop the others (their dependants are skipped); they are listed in
    ``result.failed`` and rerun by ``resume=True``.
    """
    from crdagger.studies.executors import make_executor

    t0 = time.perf_counter()
    note = on_event or (lambda what, job, msg: None)
    cfg = resolve_task_sizes(cfg)
    executor = make_executor(cfg.executor, cfg.workers, cfg.ray_address)  # fails early (no Ray)
    try:
        return _run(cfg, tracker, executor, resume, note, t0)
    finally:
        executor.close()


def resolve_task_sizes(cfg: AblationConfig) -> AblationConfig:
    """``cfg`` with its task (None: the workspace's default) and the epochs it left open set
    from that task's measured sizes: the residual's, and the base's for retraining from scratch."""
    from crdagger.sim.tasks import get_task, training_defaults

    task = cfg.task or workspace.default_task()
    try:
        get_task(task)
    except KeyError as e:
        raise SpecError(str(e.args[0])) from None
    sizes = training_defaults(task)
    return replace(
        cfg,
        task=task,
        residual_epochs=cfg.residual_epochs or sizes.residual_epochs,
        retrain_epochs=cfg.retrain_epochs or sizes.base_epochs,
    )


def _run(cfg, tracker, executor, resume, note, t0) -> AblationResult:
    from crdagger.tracking import step, tags

    task = cfg.task
    state = latest_state(cfg.study, task, cfg.obs) if resume else None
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
                f"no earlier {cfg.study} ablation of {task}"
                f"{' with --obs ' + cfg.obs if cfg.obs != 'lowdim' else ''} to resume; "
                "starting a new one",
            )
        d = _states_dir() / _state_dir_name(cfg.study, task, cfg.obs, workspace.stamp())
        # the inputs are checked before the directory is made: a refused study leaves none
        ctx = resolve_context(cfg, d)
        d.mkdir(parents=True)
        inputs = {k: getattr(ctx, k) for k in INPUTS}
        state = AblationState(directory=d, config=cfg.identity(), inputs=inputs)
        state.save()
    else:
        ctx = resume_context(cfg, state)
    jobs = plan_jobs(cfg, ctx)
    note(
        "plan",
        "",
        f"{len(jobs)} child runs ({sum(j.is_arm for j in jobs)} evaluated arms) in {state.directory}",
    )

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
        parent_ctx = step.open_parent(
            tracker,
            "ablate",
            task,
            name=f"ablate-{cfg.study}-{task}",
            params=params,
            tags={tags.STUDY: cfg.study},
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
        _cost(state.outputs),
        obs=cfg.obs,
    )


def _cost(outputs: dict):
    from crdagger.reports.ablation_summary import study_cost

    return study_cost(outputs)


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


def _level_curve(cfg: AblationConfig, summary, out_dir: Path, files: dict) -> dict:
    """correction-budget / base-quality: ``curve.csv``, ``curve.png``; returns the findings."""
    from crdagger.reports.ablation_curves import level_curve

    curve, findings, fig = level_curve(
        cfg.study,
        summary,
        level_arms(cfg.identity()),
        title=f"ablation {cfg.study} on {cfg.task}"
        f"{' (wrist camera)' if cfg.obs == 'image' else ''}: {cfg.seeds} seed(s), pooled",
    )
    curve.to_csv(out_dir / "curve.csv", index=False)
    fig.savefig(out_dir / "curve.png", dpi=120)
    from crdagger.reports.common import pyplot

    pyplot().close(fig)
    files["curve.csv"], files["curve.png"] = out_dir / "curve.csv", out_dir / "curve.png"
    return findings


_METRIC_KEY = re.compile(r"[^\w.\- /:]")


def _report(cfg: AblationConfig, jobs: list[Job], outputs: dict, parent, state: AblationState):
    """Per-seed and summary tables, the stage-wise plot; saved and logged to the parent run."""
    from crdagger.reports.ablation_summary import per_seed_table, study_cost, summary_table
    from crdagger.reports.stagewise import stagewise_success
    from crdagger.tracking import step

    arms = [j for j in jobs if j.is_arm and j.name in outputs]
    # base arms first, then the variants in the study's order
    arms.sort(
        key=lambda j: (
            not j.variant.startswith("base"),
            [j2.variant for j2 in jobs if j2.is_arm].index(j.variant),
            j.seed,
        )
    )
    per_seed = per_seed_table({**outputs[j.name], "seed": j.seed} for j in arms)
    summary = summary_table(per_seed)
    if per_seed.empty:
        return summary, per_seed, None, {}

    out_dir = report_dir(cfg.study, cfg.task, cfg.obs)
    out_dir.mkdir(parents=True, exist_ok=True)
    rep = stagewise_success(
        [outputs[j.name]["eval_store"] for j in arms], [outputs[j.name]["arm"] for j in arms]
    )
    fig = rep.figures["stagewise"]
    seen = " (wrist camera)" if cfg.obs == "image" else ""
    fig.suptitle(
        f"ablation {cfg.study} on {cfg.task}{seen}: {len(set(per_seed['seed']))} seed(s), same test cases for every arm",
        fontsize=11,
    )
    files = rep.save(out_dir)
    rep.close()
    cost = study_cost(outputs)
    for name, df in (("summary.csv", summary), ("per-seed.csv", per_seed), ("cost.csv", cost)):
        df.to_csv(out_dir / name, index=False)
        files[name] = out_dir / name
    meta = {
        "study": cfg.study,
        "task": cfg.task,
        "obs": cfg.obs,
        "config": cfg.identity(),
        "state": str(state.directory),
        "parent_run_id": parent.run_id,
        "failed": state.failed,
        "cost": cost.to_dict("records"),
    }
    if cfg.levels() is not None:  # the curve over the budgets / the bases, and its finding
        meta["findings"] = _level_curve(cfg, summary, out_dir, files)
    (out_dir / "ablation.json").write_text(json.dumps(meta, indent=2, default=str) + "\n")
    files["ablation.json"] = out_dir / "ablation.json"
    for f in files.values():
        parent.log_artifact(f, subdir="report")
    metrics = {}
    for r in summary.to_dict("records"):  # eval.<arm>.success, pooled over the seeds
        values = {"success": r["rate"], "ci_low": r["ci_low"], "ci_high": r["ci_high"]}
        metrics |= step.metric_names("eval", values, arm=_METRIC_KEY.sub("_", r["arm"]))
    parent.log_metrics(metrics)
    parent.log_output("report", out_dir)
    return summary, per_seed, out_dir, files
