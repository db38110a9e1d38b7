"""``crdagger pipeline``: demos → base → eval → corrections → compliant residual → eval → report."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from crdagger.cli.common import console, fail, print_json


def pipeline(
    task: Annotated[str | None, typer.Option("--task", help="Task (default: the workspace's).")] = None,
    quick: Annotated[bool, typer.Option("--quick", help="Small sizes: a few minutes on 2 cores (machinery end to end, not the paper's numbers).")] = False,
    demos: Annotated[int | None, typer.Option(help="Expert demos for the base policy.")] = None,
    corrections: Annotated[int | None, typer.Option(help="Delta-correction episodes.")] = None,
    eval_episodes: Annotated[int | None, typer.Option(help="Test rollouts per arm (default: all test cases).")] = None,
    workers: Annotated[int, typer.Option(help="Evaluation worker processes.")] = 2,
    seed: Annotated[int, typer.Option(help="Seed of every step.")] = 0,
    spec: Annotated[Path | None, typer.Option(help="A pipeline spec (TOML, e.g. experiments/pipeline.toml); options given here override it.")] = None,
    resume: Annotated[Path | None, typer.Option(help="Resume this pipeline directory (default: the latest unfinished one of the task).")] = None,
    fresh: Annotated[bool, typer.Option("--fresh", help="Start a new pipeline even if an unfinished one exists.")] = False,
    no_track: Annotated[bool, typer.Option("--no-track", help="Do not log to MLflow.")] = False,
    json: Annotated[bool, typer.Option("--json", help="Print machine-readable output only.")] = False,
) -> None:
    """Run the paper's loop for one task; every step an MLflow child run; resumable."""
    from dataclasses import asdict

    from crdagger import workspace
    from crdagger.sim.tasks import get_task
    from crdagger.studies.pipeline import (
        PipelineConfig,
        PipelineState,
        latest_state,
        load_pipeline_spec,
        new_state,
        run_pipeline,
    )
    from crdagger.tracking import get_tracker

    task_given = task
    task = task or workspace.default_task()
    try:
        get_task(task)
    except KeyError as e:
        fail(str(e.args[0]))
    over = {k: v for k, v in {"demos": demos, "corrections": corrections, "eval_episodes": eval_episodes, "workers": workers, "seed": seed}.items() if v is not None}
    try:
        if spec is not None:
            cfg = load_pipeline_spec(spec, task=task_given, **{k: v for k, v in over.items() if k not in ("workers", "seed")})
            task = cfg.task
        else:
            cfg = PipelineConfig.quick(task, **over) if quick else PipelineConfig(task=task, **over)
    except ValueError as e:
        fail(str(e))
    if resume is not None:
        if not (resume / "state.json").is_file():
            fail(f"{resume} is not a pipeline directory (no state.json)")
        state = PipelineState.load(resume)
        cfg = PipelineConfig(**state.config)  # a resumed pipeline keeps its own sizes
    else:
        prev = None if fresh else latest_state(task)
        state = prev if prev is not None and not prev.done and prev.config == asdict(cfg) else new_state(cfg)
    if state.outputs and not json:
        console.print(f"resuming {state.directory} ({len(state.outputs)} steps done)")

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    progress = Progress(TextColumn("[bold]{task.description:12s}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=console, disable=json)
    bars: dict[str, int] = {}

    def note(step, msg):
        if not json:
            progress.console.print(f"[bold]{step:12s}[/] {msg}")

    def tick(step, done, total):
        if step not in bars:
            bars[step] = progress.add_task(step, total=total)
        progress.update(bars[step], completed=done)

    try:
        with progress:
            run_pipeline(cfg, state, get_tracker(no_track=no_track), on_step=note, on_progress=tick)
    except (ValueError, RuntimeError, workspace.MissingStepError) as e:
        fail(f"{e} (state kept in {state.directory}; rerun to resume)")
    if json:
        print_json({"directory": str(state.directory), "parent_run_id": state.parent_run_id, "outputs": state.outputs})
        return
    from rich.table import Table

    final = state.outputs["eval"]["summary"]
    tab = Table(title=f"{task}: stage-wise success on the test cases")
    tab.add_column("stage")
    for arm in final:
        tab.add_column(arm, justify="right")
    for s in get_task(task).stages:
        tab.add_row(s, *[f"{final[a][s]:.0%}" for a in final])
    console.print(tab)
    console.print(f"report: {state.outputs['report']['path']}   MLflow parent run: {state.parent_run_id}")
