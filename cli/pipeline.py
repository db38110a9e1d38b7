"""``crdagger pipeline``: demos → base → eval → corrections → compliant residual → eval → report."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from crdagger.cli.common import console, fail, print_json, styled


def pipeline(
    task: Annotated[
        str | None, typer.Option("--task", help="Task (default: the workspace's).")
    ] = None,
    quick: Annotated[
        bool,
        typer.Option(
            "--quick",
            help="Small sizes: a few minutes on 2 cores (machinery end to end, not the paper's numbers).",
        ),
    ] = False,
    demos: Annotated[
        int | None,
        typer.Option(
            help="Expert demos for the base policy (default: the task's measured size, 150)."
        ),
    ] = None,
    base_epochs: Annotated[
        int | None,
        typer.Option(
            help="Epochs of the base policy (default: the task's measured size: gear-insert 90, book-flip 30)."
        ),
    ] = None,
    corrections: Annotated[
        int | None, typer.Option(help="Delta-correction episodes (default: the task's, 50).")
    ] = None,
    residual_epochs: Annotated[
        int | None, typer.Option(help="Epochs of the compliant residual (default: the task's, 40).")
    ] = None,
    eval_episodes: Annotated[
        int | None, typer.Option(help="Test rollouts per arm (default: all test cases).")
    ] = None,
    workers: Annotated[
        int | None, typer.Option(help="Evaluation worker processes (default: 2).")
    ] = None,
    seed: Annotated[int | None, typer.Option(help="Seed of every step (default: 0).")] = None,
    spec: Annotated[
        Path | None,
        typer.Option(
            help="A pipeline spec (TOML, e.g. experiments/pipeline.toml); options given here override it."
        ),
    ] = None,
    resume: Annotated[
        Path | None,
        typer.Option(
            help="Resume this pipeline directory (default: the latest unfinished one of the task)."
        ),
    ] = None,
    fresh: Annotated[
        bool, typer.Option("--fresh", help="Start a new pipeline even if an unfinished one exists.")
    ] = False,
    no_track: Annotated[bool, typer.Option("--no-track", help="Do not log to MLflow.")] = False,
    json: Annotated[
        bool, typer.Option("--json", help="Print machine-readable output only.")
    ] = False,
) -> None:
    """Run the paper's loop for one task; every step an MLflow child run; resumable."""
    from dataclasses import asdict

    from crdagger import workspace
    from crdagger.sim.tasks import get_task
    from crdagger.studies.pipeline import (
        PipelineConfig,
        PipelineState,
        latest_state,
        new_state,
        resolve_pipeline_config,
        run_pipeline,
    )
    from crdagger.tracking import get_tracker

    flags = {
        "demos": demos,
        "base_epochs": base_epochs,
        "corrections": corrections,
        "residual_epochs": residual_epochs,
        "eval_episodes": eval_episodes,
        "workers": workers,
        "seed": seed,
    }
    try:
        if spec is None:
            task = task or workspace.default_task()
        cfg, sources = resolve_pipeline_config(task, spec=spec, quick=quick, **flags)
    except ValueError as e:
        fail(str(e))
    task = cfg.task
    if resume is not None:
        if not (resume / "state.json").is_file():
            fail(f"{resume} is not a pipeline directory (no state.json)")
        state = PipelineState.load(resume)
        cfg = PipelineConfig(**state.config)  # a resumed pipeline keeps its own sizes
        task = cfg.task
        sources = dict.fromkeys(sources, f"resumed {resume}")
    else:
        prev = None if fresh else latest_state(task)
        state = (
            prev
            if prev is not None and not prev.done and prev.config == asdict(cfg)
            else new_state(cfg)
        )
    if state.outputs and not json:
        console.print(f"resuming {state.directory} ({len(state.outputs)} steps done)")
    sizes = {k: {"value": getattr(cfg, k), "from": src} for k, src in sources.items()}
    if not json:
        console.print(_sizes_line(cfg, sources))

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    progress = Progress(
        TextColumn("[bold]{task.description:12s}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
        disable=json,
    )
    bars: dict[str, int] = {}

    def note(step, msg):
        if not json:
            progress.console.print(styled(f"{step:12s}", "bold", f" {msg}"))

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
        print_json(
            {
                "directory": str(state.directory),
                "parent_run_id": state.parent_run_id,
                "sizes": sizes,
                "outputs": state.outputs,
            }
        )
        return
    from rich.table import Table

    final = state.outputs["eval"]["summary"]
    tab = Table(title=f"{task}: stage-wise success on the test cases (Wilson 95% CI)")
    tab.add_column("stage")
    for arm in final:
        tab.add_column(arm, justify="right")
    cells = _stage_cells(Path(state.outputs["report"]["path"]) / "summary.json", task, final)
    for s in get_task(task).stages:
        tab.add_row(s, *[cells[a][s] for a in final])
    console.print(tab)
    console.print(
        f"report: {state.outputs['report']['path']}   MLflow parent run: {state.parent_run_id}"
    )


def _stage_cells(summary_json: Path, task: str, final: dict) -> dict[str, dict[str, str]]:
    """``arm -> stage -> "16/20 80% [58%, 92%]"`` from the stage-wise report's summary (its
    Wilson intervals); the bare rates of ``final`` where the report has no such arm."""
    import json

    try:
        arms = json.loads(summary_json.read_text())["tasks"][task]
    except (OSError, ValueError, KeyError):
        arms = {}
    out: dict[str, dict[str, str]] = {}
    for arm, rates in final.items():
        stages = arms.get(arm, {}).get("stages", {})
        out[arm] = {}
        for s, rate in rates.items():
            r = stages.get(s)
            if r is None:
                out[arm][s] = f"{rate:.0%}"
            else:
                lo, hi = r["ci"]
                n = arms[arm]["n"]
                out[arm][s] = f"{r['successes']}/{n} {r['rate']:.0%} [{lo:.0%}, {hi:.0%}]"
    return out


def _sizes_line(cfg, sources: dict[str, str]) -> str:
    """``sizes for T: demos 150 (T default), ...`` — what this pipeline trains with and why."""
    shown = {**{k: getattr(cfg, k) for k in sources}, "whole_episode": cfg.whole_episode}
    if shown["eval_episodes"] is None:
        shown["eval_episodes"] = "one per test case"
    parts = [f"{k} {v} ({sources[k]})" if k in sources else f"{k} {v}" for k, v in shown.items()]
    return f"sizes for {cfg.task}: " + ", ".join(parts)
