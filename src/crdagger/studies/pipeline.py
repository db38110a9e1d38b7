"""``crdagger pipeline``: the paper's loop for one task, one command, resumable step by step.

    demos -> base policy -> base evaluation -> delta corrections -> compliant residual
          -> evaluation (residual + the matched base arm on the same cases) -> report

Every step is an MLflow child run of one parent run, and its output (a store, a checkpoint,
a report directory) is recorded in ``data/pipelines/<task>-<stamp>/state.json`` as soon as it
exists, so an interrupted pipeline resumes at the first unfinished step and nothing finished is
redone. ``quick`` sizes finish in a few minutes on 2 cores; the default sizes are the paper's
(150 demos, 50 corrections of which 15 whole-episode where the task uses that strategy, 20 test
rollouts per arm) and the epochs measured for the task (``Task.training``; see
:func:`resolve_pipeline_config` for how a spec and flags override them).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

from crdagger import workspace
from crdagger.studies.state import StudyState

STEPS = ("demos", "base", "eval-base", "corrections", "residual", "eval", "report")


TRAINING_SIZES = ("demos", "base_epochs", "base_lr", "corrections", "residual_epochs")
"""The sizes a task measures for itself (:class:`~crdagger.sim.tasks.TrainingDefaults`)."""
QUICK_SIZES = {
    "demos": 40,
    "base_epochs": 40,
    "corrections": 12,
    "residual_epochs": 30,
    "eval_episodes": 10,
}
"""``--quick``: a few minutes on 2 cores (the machinery end to end, not the result)."""


@dataclass
class PipelineConfig:
    """The pipeline's sizes. ``None`` (the default) for one of :data:`TRAINING_SIZES` takes the
    task's measured value (``Task.training``: e.g. the base 90 epochs on gear-insert, 30 on
    book-flip, whose episodes are longer), so a task trains as it was measured unless a spec
    or a flag says otherwise."""

    task: str
    demos: int | None = None
    base_epochs: int | None = None
    base_lr: float | None = None
    """At the fit loop's default 3e-4 the base's validation loss was still falling steeply when
    the schedule ended; 1e-3 is what landed it in the paper's regime (docs/training.md)."""
    corrections: int | None = None
    whole_episode: int | None = None
    """Whole-episode corrections among them (default: 15 for tasks that decompose with the
    whole-episode strategy, 0 for zero-label tasks, as the paper's Appendix)."""
    residual_epochs: int | None = None
    eval_episodes: int | None = None
    """Rollouts per arm (default: the task's 20 test cases)."""
    workers: int = 2
    fit_threads: int = 1
    """Torch threads of the two trainings (the fit loop's default, 1: on a shared machine two
    collapse). The pipeline trains alone, so on an idle 2-core machine 2 fits a base 1.4x
    faster (measured on book-flip); the weights then differ at float rounding."""
    seed: int = 0

    def __post_init__(self):
        from crdagger.sim.tasks import training_defaults

        try:
            measured = training_defaults(self.task)
        except KeyError as e:
            raise ValueError(str(e.args[0])) from None
        for k in TRAINING_SIZES:
            if getattr(self, k) is None:
                setattr(self, k, getattr(measured, k))
        for k in (
            "demos",
            "base_epochs",
            "corrections",
            "residual_epochs",
            "workers",
            "fit_threads",
        ):
            if getattr(self, k) < 1:
                raise ValueError(f"{k} must be >= 1, got {getattr(self, k)}")
        if not self.base_lr > 0:
            raise ValueError(f"base_lr must be > 0, got {self.base_lr}")
        if self.whole_episode is None:
            from crdagger.runtime.collect import WHOLE_EPISODE_SHARE
            from crdagger.training.residual import DEFAULT_STRATEGY

            zero = DEFAULT_STRATEGY.get(self.task, "whole-episode") == "zero-label"
            self.whole_episode = 0 if zero else round(WHOLE_EPISODE_SHARE * self.corrections)
        if not 0 <= self.whole_episode <= self.corrections:
            raise ValueError("whole_episode must be in [0, corrections]")

    @classmethod
    def quick(cls, task: str, **kw) -> PipelineConfig:
        """:data:`QUICK_SIZES` (``kw`` overrides them)."""
        return cls(task=task, **{**QUICK_SIZES, **kw})


def resolve_pipeline_config(
    task: str | None, *, spec: str | Path | None = None, quick: bool = False, **flags
) -> tuple[PipelineConfig, dict[str, str]]:
    """The pipeline's config from the task, a spec file and the command line's flags, and where
    each of :data:`TRAINING_SIZES` and ``eval_episodes`` came from (``"flag"``, ``"spec
    <path>"``, ``"quick"`` or ``"<task> default"``).

    Precedence: a flag (``flags``; None values ignored) over the spec over ``quick`` (the
    flag's or the spec's ``quick = true``) over the task's measured defaults. ``task``: the
    flag (None: the spec's). A spec is TOML with top-level keys named as
    :class:`PipelineConfig` fields and an optional ``quick``; unknown keys are refused.
    """
    import dataclasses

    from crdagger.studies.specs import read_toml

    doc: dict = {}
    if spec is not None:
        doc = {k: v for k, v in read_toml(spec).items() if k != "description"}
        fields = {f.name for f in dataclasses.fields(PipelineConfig)}
        unknown = sorted(set(doc) - fields - {"quick"})
        if unknown:
            raise ValueError(
                f"pipeline spec {spec}: unknown keys {unknown}; valid: quick, {', '.join(sorted(fields))}"
            )
        quick = quick or bool(doc.pop("quick", False))
        task = task or doc.get("task")
        if task is None:
            raise ValueError(f"pipeline spec {spec} needs a task")
    doc.pop("task", None)
    flags = {k: v for k, v in flags.items() if v is not None}
    kw = {**(QUICK_SIZES if quick else {}), **doc, **flags}
    cfg = PipelineConfig(task=task, **kw)
    sources = {}
    for k in (*TRAINING_SIZES, "eval_episodes"):
        if k in flags:
            sources[k] = "flag"
        elif k in doc:
            sources[k] = f"spec {spec}"
        elif quick and k in QUICK_SIZES:
            sources[k] = "quick"
        else:
            sources[k] = f"{task} default"
    return cfg, sources


def load_pipeline_spec(path, **overrides) -> PipelineConfig:
    """A pipeline spec (see :func:`resolve_pipeline_config`); ``overrides`` (None ignored,
    ``task`` included) replace its values."""
    return resolve_pipeline_config(overrides.pop("task", None), spec=path, **overrides)[0]


class PipelineState(StudyState):
    """``state.json`` of one pipeline (see :class:`~crdagger.studies.state.StudyState`)."""

    @property
    def done(self) -> bool:
        return all(s in self.outputs for s in STEPS)


def latest_state(task: str) -> PipelineState | None:
    d = workspace.data_dir() / "pipelines"
    runs = (
        sorted(p for p in d.glob(f"{task}-*") if (p / "state.json").is_file()) if d.is_dir() else []
    )
    return PipelineState.load(runs[-1]) if runs else None


def new_state(cfg: PipelineConfig) -> PipelineState:
    d = workspace.data_dir() / "pipelines" / f"{cfg.task}-{workspace.stamp()}"
    d.mkdir(parents=True)
    st = PipelineState(directory=d, config=asdict(cfg))
    st.save()
    return st


def run_pipeline(
    cfg: PipelineConfig,
    state: PipelineState,
    tracker,
    on_step: Callable[[str, str], None] | None = None,
    on_progress: Callable[[str, int, int], None] | None = None,
) -> PipelineState:
    """Run every unfinished step of ``state`` (see the module docstring).

    ``on_step(step, message)`` reports step starts/ends; ``on_progress(step, done, total)``
    counts episodes within the collection and evaluation steps."""
    from crdagger.evaluation import EvalConfig, evaluate_arms
    from crdagger.reports.stagewise import stagewise_success
    from crdagger.runtime.collect import CollectConfig, collect_to_store
    from crdagger.runtime.policies import PolicySpec
    from crdagger.sim.tasks import get_task
    from crdagger.tracking.step import (
        FitMetrics,
        log_collect,
        log_eval,
        log_policy,
        log_report,
        log_train,
        open_parent,
        open_step,
        read_stores,
        wrote_store,
    )
    from crdagger.training.methods import TrainRequest, default_fit, train

    task = get_task(cfg.task)
    out = state.outputs
    note = on_step or (lambda step, msg: None)
    tick = on_progress or (lambda step, done, total: None)

    def counter(name: str, total: int):
        done = [0]

        def on_episode(*_):
            done[0] += 1
            tick(name, done[0], total)

        return on_episode

    if state.parent_run_id is not None:
        parent_ctx = tracker.resume(state.parent_run_id)  # a resumed pipeline keeps its parent run
    else:
        parent_ctx = open_parent(tracker, "pipeline", task.name, params=asdict(cfg))
    with parent_ctx as parent:
        state.parent_run_id = parent.run_id
        state.save()

        def step(name: str, kind: str, fn):
            if name in out:
                note(name, f"done earlier → {out[name]['path']}")
                return
            note(name, "running")
            with open_step(
                tracker,
                kind,
                task.name,
                name=f"{name}-{task.name}",
                params={"step": name, **asdict(cfg)},
                parent=parent,
            ) as run:
                path, summary = fn(run)
                out[name] = {"path": str(path), "run_id": run.run_id, "summary": summary}
                state.save()
            note(name, f"→ {path}")

        def demos(run):
            p = workspace.new_store_path(task.name, "demos")
            s, _ = collect_to_store(
                task,
                CollectConfig(mode="expert", episodes=cfg.demos, seed=cfg.seed),
                p,
                on_episode=counter("demos", cfg.demos),
            )
            log_collect(run, s)
            wrote_store(run, p)
            return p, {"success": s.rates()[task.stages[-1]][0] / cfg.demos}

        def fit_config(method, **sizes):  # the method's one recipe at the pipeline's sizes
            return default_fit(
                task.name, method, seed=cfg.seed, num_threads=cfg.fit_threads, **sizes
            )

        def base(run):
            d = Path(out["demos"]["path"])
            o = workspace.new_model_dir(task.name, "base")
            read_stores(run, [d], context="training")
            r = train(
                TrainRequest(
                    method="base",
                    task=task.name,
                    data=(d,),
                    out_dir=o,
                    fit=fit_config("base", epochs=cfg.base_epochs, lr=cfg.base_lr),
                ),
                [FitMetrics(run)],
            )
            log_train(run, r)
            return o, {"best_val_loss": r.fit.best_val_loss, "wall_s": r.fit.wall_s}

        def evaluate(run, specs, kind, labels):
            log_policy(run, specs[0].base, specs[0].residual)
            p = workspace.new_store_path(task.name, "evaluations")
            n = cfg.eval_episodes or len(task.test_cases())
            results = evaluate_arms(
                task,
                specs,
                EvalConfig(episodes=n, seed=cfg.seed, workers=cfg.workers),
                p,
                on_episode=counter(kind, n * len(specs)),
            )
            tables = log_eval(run, results)  # the policy, then its matched base arm
            wrote_store(run, p)
            summary = {
                label: {row["stage"]: row["rate"] for row in tab.to_dict("records")}
                for label, tab in zip(labels, tables, strict=True)
            }
            return p, summary

        def corrections(run):
            p = workspace.new_store_path(task.name, "corrections")
            base_dir = out["base"]["path"]
            log_policy(run, base_dir)
            s, _ = collect_to_store(
                task,
                CollectConfig(
                    mode="delta",
                    policy=base_dir,
                    episodes=cfg.corrections,
                    whole_episode=cfg.whole_episode,
                    seed=cfg.seed + 1,
                ),
                p,
                on_episode=counter("corrections", cfg.corrections),
            )
            log_collect(run, s)
            wrote_store(run, p)
            return p, {
                "success": s.rates()[task.stages[-1]][0] / cfg.corrections,
                "corrections": sum(s.corrections),
            }

        def residual(run):
            d, b = Path(out["corrections"]["path"]), Path(out["base"]["path"])
            o = workspace.new_model_dir(task.name, "compliant-residual")
            read_stores(run, [d], context="training")
            log_policy(run, b)
            r = train(
                TrainRequest(
                    method="compliant-residual",
                    task=task.name,
                    data=(d,),
                    out_dir=o,
                    base=b,
                    fit=fit_config("compliant-residual", epochs=cfg.residual_epochs),
                ),
                [FitMetrics(run)],
            )
            log_train(run, r)
            return o, {"best_val_loss": r.fit.best_val_loss, "n_train_samples": r.n_train_samples}

        def report(run):
            rep = stagewise_success([Path(out["eval"]["path"])])
            d = workspace.reports_dir() / "pipeline" / state.directory.name
            rep.save(d)
            log_report(run, rep, d)
            rep.close()
            return d, rep.summary

        step("demos", "collect", demos)
        step("base", "train", base)
        step(
            "eval-base",
            "eval",
            lambda run: evaluate(run, [PolicySpec(out["base"]["path"])], "eval-base", ["base"]),
        )
        step("corrections", "collect", corrections)
        step("residual", "train", residual)
        step(
            "eval",
            "eval",
            lambda run: evaluate(
                run,
                [
                    PolicySpec(out["base"]["path"], out["residual"]["path"]),
                    PolicySpec(out["base"]["path"]),
                ],
                "eval",
                ["base + compliant residual", "base"],
            ),
        )
        step("report", "report", report)
    return state
