"""``crdagger eval``: stage-wise success of a policy on the task's fixed test cases."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from crdagger.cli.common import console, fail, print_json
from crdagger.data.faults import failed_by


def resolve_residual(task: str, residual: str | None) -> str | None:
    from crdagger import workspace

    if residual in (None, "none"):
        return None
    if residual in ("latest", "compliant-residual", "residual"):
        method = "compliant-residual" if residual == "latest" else residual
        try:
            return str(workspace.latest_model(task, method))
        except workspace.MissingStepError as e:
            fail(str(e))
    return residual


def eval_command(
    task: Annotated[
        str | None, typer.Option("--task", help="Task (default: the workspace's).")
    ] = None,
    policy: Annotated[
        str | None,
        typer.Option(
            "--policy", help="Base checkpoint dir, degraded-expert, expert, or 'latest' (default)."
        ),
    ] = None,
    residual: Annotated[
        str | None,
        typer.Option(
            "--residual",
            help="Residual checkpoint dir, or latest / compliant-residual / residual for the newest of that method.",
        ),
    ] = None,
    episodes: Annotated[
        int | None, typer.Option("--episodes", help="Rollouts (default: one per test case).")
    ] = None,
    seed: Annotated[int, typer.Option("--seed", help="Evaluation seed (noise, sampling).")] = 0,
    case_seed: Annotated[
        int | None,
        typer.Option("--case-seed", help="Draw a fresh test list from the test distribution."),
    ] = None,
    workers: Annotated[int, typer.Option("--workers", help="Worker processes.")] = 2,
    batch: Annotated[
        int | None,
        typer.Option(
            "--batch",
            help="Rollouts run in lockstep, their networks called once per tick for all "
            "(default 10; results depend on it at float rounding; 1 = one at a time).",
        ),
    ] = None,
    base_arm: Annotated[
        bool,
        typer.Option(
            "--base-arm/--no-base-arm",
            help="With --residual, also evaluate the base alone on the same cases.",
        ),
    ] = True,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out", help="Store for the rollouts (default: new under data/stores/<task>/)."
        ),
    ] = None,
    no_track: Annotated[bool, typer.Option("--no-track", help="Do not log an MLflow run.")] = False,
    json: Annotated[
        bool, typer.Option("--json", help="Print machine-readable output only.")
    ] = False,
) -> None:
    """Evaluate a policy (and its matched base arm) stage by stage, with Wilson 95% CIs."""
    from crdagger import workspace
    from crdagger.cli.collect import resolve_policy
    from crdagger.sim.tasks import get_task

    task = task or workspace.default_task()
    try:
        t = get_task(task)
    except KeyError as e:
        fail(str(e.args[0]))
    pol = policy if policy in ("expert", "degraded-expert") else resolve_policy(t.name, policy)
    res = resolve_residual(t.name, residual)
    try:
        out = out or workspace.new_store_path(t.name, "evaluations")
        payload = run_eval(
            t,
            pol,
            res,
            episodes,
            seed,
            case_seed,
            workers,
            base_arm,
            out,
            no_track,
            quiet=json,
            batch=batch,
        )
    except (ValueError, RuntimeError) as e:
        fail(str(e))
    except OSError as e:  # an unwritable --out or workspace, a full disk
        fail(f"cannot use {e.filename or out}: {e.strerror or e}")
    if json:
        print_json(payload)
        return
    from rich.table import Table

    arms = payload["arms"]
    table = Table(
        title=f"{t.name}: stage-wise success on {payload['episodes']} test rollouts (Wilson 95% CI)"
    )
    table.add_column("stage")
    for a in arms:
        table.add_column(a["label"], justify="right")
    for i, s in enumerate(t.stages):
        table.add_row(
            s,
            *[
                f"{a['stages'][i]['success']}/{a['stages'][i]['n']} {a['stages'][i]['rate']:.0%} [{a['stages'][i]['ci_low']:.0%}, {a['stages'][i]['ci_high']:.0%}]"
                for a in arms
            ],
        )
    console.print(table)
    for a in arms:
        if a["failure_modes"]:
            console.print(failed_by(a["label"], a["failure_modes"]))
    console.print(f"rollouts → {out}")


def run_eval(
    t,
    pol,
    res,
    episodes,
    seed,
    case_seed,
    workers,
    base_arm,
    out,
    no_track,
    quiet=False,
    batch=None,
) -> dict:
    """Evaluate and store; returns the JSON payload."""
    from rich.progress import Progress

    from crdagger.evaluation import EvalConfig, evaluate_arms
    from crdagger.runtime.policies import PolicySpec
    from crdagger.tracking import get_tracker
    from crdagger.tracking.step import log_eval, log_policy, open_step, wrote_store

    specs = [PolicySpec(pol, res)]
    if res is not None and base_arm:
        specs.append(PolicySpec(pol))
    size = {} if batch is None else {"batch": batch}  # None: the evaluation's default
    cfg = EvalConfig(episodes=episodes, seed=seed, case_seed=case_seed, workers=workers, **size)
    n = episodes or len(t.test_cases(case_seed=case_seed))
    params = {
        "task": t.name,
        "policy": pol,
        "residual": res,
        "episodes": n,
        "seed": seed,
        "case_seed": case_seed,
        "workers": workers,
        "batch": cfg.batch,
    }
    with open_step(get_tracker(no_track=no_track), "eval", t.name, params=params) as mlrun:
        log_policy(mlrun, pol, res)
        with Progress(console=console, disable=quiet) as progress:
            bars = {s.label: progress.add_task(f"eval {s.label}", total=n) for s in specs}
            results = evaluate_arms(
                t,
                specs,
                cfg,
                out,
                on_episode=lambda spec, j, rec: progress.advance(bars[spec.label]),
            )
        tables = log_eval(mlrun, results)  # the policy, then its matched base arm
        wrote_store(mlrun, out)
    arms = [
        {
            "label": spec.label,
            "policy": spec.base,
            "residual": spec.residual,
            "success_rate": r.success_rate(),
            "wall_s": r.wall_s,
            "stages": tab.to_dict("records"),
            "failure_modes": r.failure_mix(),
        }
        for spec, r, tab in zip(specs, results, tables, strict=True)
    ]
    return {
        "task": t.name,
        "episodes": n,
        "store": str(out),
        "seed": seed,
        "case_seed": case_seed,
        "arms": arms,
    }
