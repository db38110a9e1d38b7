"""``crdagger dagger``: rounds of delta-correction collection and residual training."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from crdagger.cli.common import console, fail, print_json, styled


def dagger(
    task: Annotated[
        str | None, typer.Option("--task", help="Task (default: the workspace's).")
    ] = None,
    rounds: Annotated[
        int,
        typer.Option(
            help="DAgger rounds (collect with the current policy, then retrain the residual)."
        ),
    ] = 1,
    batch_size: Annotated[
        int, typer.Option("--batch-size", help="Correction episodes per round.")
    ] = 50,
    warmup: Annotated[
        int | None, typer.Option(help="Episodes of the first round (default: batch size).")
    ] = None,
    whole_episode: Annotated[
        int, typer.Option("--whole-episode", help="Whole-episode corrections per round.")
    ] = 0,
    base: Annotated[
        Path | None, typer.Option(help="Base checkpoint (default: the latest base).")
    ] = None,
    method: Annotated[
        str, typer.Option(help="compliant-residual | residual.")
    ] = "compliant-residual",
    cumulative: Annotated[
        bool,
        typer.Option(
            "--cumulative/--latest-only",
            help="Train each round on every round's data (default) or only the newest batch.",
        ),
    ] = True,
    finetune: Annotated[
        bool,
        typer.Option(
            "--finetune",
            help="With --latest-only: each round finetunes the previous round's residual (the "
            "paper's small-batch update, where forgetting can happen).",
        ),
    ] = False,
    sampler: Annotated[
        str | None, typer.Option(help="uniform | around-onset | post-onset (default: post-onset).")
    ] = None,
    head: Annotated[str | None, typer.Option(help="mlp | gaussian | flow (default: mlp).")] = None,
    epochs: Annotated[
        int | None,
        typer.Option(help="Residual epochs per round (default: the task's residual recipe)."),
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed.")] = 0,
    no_track: Annotated[bool, typer.Option("--no-track", help="Do not log to MLflow.")] = False,
    json: Annotated[
        bool, typer.Option("--json", help="Print machine-readable output only.")
    ] = False,
) -> None:
    """Alternate on-policy delta corrections and residual training, keeping every round."""
    from dataclasses import asdict

    from crdagger import workspace
    from crdagger.cli.train import residual_options
    from crdagger.sim.tasks import get_task
    from crdagger.studies.dagger import DaggerConfig, run_dagger
    from crdagger.tracking import get_tracker
    from crdagger.tracking.step import open_parent
    from crdagger.training.methods import default_fit

    task = task or workspace.default_task()
    try:
        get_task(task)
        base = base or workspace.latest_model(task, "base")
        cfg = DaggerConfig(
            task=task,
            rounds=rounds,
            batch_size=batch_size,
            warmup=warmup,
            whole_episode=whole_episode,
            method=method,
            cumulative=cumulative,
            finetune=finetune,
            options=residual_options(sampler=sampler, head=head),
            fit=default_fit(task, method, epochs=epochs, seed=seed),
            seed=seed,
        )
    except KeyError as e:
        fail(str(e.args[0]))
    except (ValueError, workspace.MissingStepError) as e:
        fail(str(e))
    tracker = get_tracker(no_track=no_track)
    with open_parent(tracker, "dagger", task, params={**asdict(cfg), "base": str(base)}) as parent:
        note = None if json else (lambda name: console.print(styled(name, "bold", " …")))
        results = run_dagger(cfg, Path(base), tracker, parent, on_step=note)
    rows = [
        {
            "round": r.round,
            "store": str(r.store),
            "model": str(r.model),
            "collect_success": r.collect_success,
            "corrections": r.corrections,
        }
        for r in results
    ]
    if json:
        print_json({"task": task, "base": str(base), "rounds": rows})
        return
    for r in rows:
        console.print(
            f"round {r['round']}: collection success {r['collect_success']:.0%}, {r['corrections']} corrections → {r['model']}"
        )
