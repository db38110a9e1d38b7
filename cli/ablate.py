"""``crdagger ablate NAME``: one of the paper's ablations, variants × seeds as MLflow child runs."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Annotated

import typer

from crdagger.cli.common import console, fail, print_json, styled


def ablate(
    name: Annotated[
        str | None,
        typer.Argument(
            help="sampling | decomposition | update-method | policy-head | correction-method | batch-size | multi-batch | tracking | main-comparison | correction-budget | base-quality (optional with --spec)."
        ),
    ] = None,
    task: Annotated[
        str | None, typer.Option("--task", help="Task (default: the spec's, else the workspace's).")
    ] = None,
    seeds: Annotated[
        int | None,
        typer.Option(
            help="Repeats: training, collection and evaluation seeds seed..seed+N-1 [default: 1]."
        ),
    ] = None,
    episodes: Annotated[
        int | None,
        typer.Option(
            help="Correction batch size (per round for batch-size/multi-batch) [default: 50]; for the shared-store studies it collects a fresh batch instead of using the latest store."
        ),
    ] = None,
    eval_episodes: Annotated[
        int | None,
        typer.Option("--eval-episodes", help="Rollouts per arm [default: one per test case]."),
    ] = None,
    executor: Annotated[
        str | None,
        typer.Option(help="local (process pool, inline with one worker) | ray [default: local]."),
    ] = None,
    workers: Annotated[
        int | None,
        typer.Option(
            help="Concurrent child runs, one torch thread each [default: the spec's, else 2: one per core of a 2-core machine; results do not depend on it]."
        ),
    ] = None,
    ray_address: Annotated[
        str | None,
        typer.Option(
            "--ray-address",
            help="Run the child runs on this running Ray cluster (its head's host:port; implies --executor ray) [default: RAY_ADDRESS, else a local Ray started here].",
        ),
    ] = None,
    obs: Annotated[
        str | None,
        typer.Option(
            "--obs",
            help="lowdim | image: the policies see the wrist camera too (needs an image base, `crdagger train --method base --obs image`, and offscreen GL: MUJOCO_GL=egl or osmesa); the study's directory and report are kept apart from the low-dim one's [default: lowdim].",
        ),
    ] = None,
    resume: Annotated[
        bool,
        typer.Option(
            "--resume",
            help="Continue the latest run of this ablation on the inputs it started from: finished children are not rerun.",
        ),
    ] = False,
    spec: Annotated[
        Path | None,
        typer.Option(
            "--spec", help="A TOML spec (experiments/*.toml); options given here override it."
        ),
    ] = None,
    no_track: Annotated[bool, typer.Option("--no-track", help="Do not log to MLflow.")] = False,
    json: Annotated[
        bool, typer.Option("--json", help="Print machine-readable output only.")
    ] = False,
) -> None:
    """Run an ablation: a parent run, one child per variant × seed, a matched base arm, a summary."""
    from crdagger import workspace
    from crdagger.studies.ablate import run_ablation
    from crdagger.studies.executors import ExecutorUnavailableError
    from crdagger.studies.specs import AblationConfig, SpecError, load_spec
    from crdagger.tracking import TrackingError, get_tracker

    if ray_address is not None and executor not in (None, "ray"):
        fail(f"--ray-address needs --executor ray (got --executor {executor})")
    over = {
        "task": task,
        "seeds": seeds,
        "episodes": episodes,
        "eval_episodes": eval_episodes,
        "executor": "ray" if ray_address is not None else executor,
        "workers": workers,
        "ray_address": ray_address,
        "obs": obs,
    }
    try:
        if spec is not None:
            cfg = load_spec(spec, **over)
            if name is not None and name != cfg.study:
                fail(
                    f"{spec} is a {cfg.study!r} spec, not {name!r}: drop NAME or pick the matching spec"
                )
        elif name is None:
            fail("give an ablation NAME or --spec experiments/<study>.toml")
        else:
            cfg = AblationConfig(study=name, **{k: v for k, v in over.items() if v is not None})
        if workers is None and not _spec_sets(spec, "workers"):
            # Child runs train with one thread each, so one at a time leaves a core idle.
            cfg = replace(cfg, workers=DEFAULT_WORKERS)
    except SpecError as e:
        fail(str(e))
    if cfg.obs == "image":
        from crdagger.sim.camera import get_renderer

        try:
            get_renderer()  # no GL: say so before the study directory is made
        except RuntimeError as e:
            fail(str(e))

    def note(what, job, msg):
        if not json:
            style = {"failed": "red", "skipped": "yellow", "done": "green"}.get(what, "dim")
            console.print(styled(f"{what:8s}", style, f" {job:28s} {msg}"))

    try:
        res = run_ablation(cfg, get_tracker(no_track=no_track), resume=resume, on_event=note)
    except (SpecError, ExecutorUnavailableError, workspace.MissingStepError, TrackingError) as e:
        fail(str(e))
    if json:
        print_json(
            {
                "study": res.study,
                "task": res.task,
                "obs": res.obs,
                "directory": str(res.directory),
                "parent_run_id": res.parent_run_id,
                "report": str(res.report_dir) if res.report_dir else None,
                "summary": res.summary.to_dict("records"),
                "ran": res.ran,
                "reused": res.reused,
                "failed": res.failed,
                "wall_s": res.wall_s,
                "cost": res.cost.to_dict("records"),
            }
        )
    else:
        _print_summary(res)
    if res.failed:
        fail(
            f"{len(res.failed)} child run(s) failed or were skipped ({', '.join(res.failed)}); rerun with --resume to retry them",
            code=1,
        )


DEFAULT_WORKERS = 2
"""Concurrent child runs when neither the option nor the spec says (as ``crdagger eval``)."""


def _spec_sets(spec: Path | None, key: str) -> bool:
    import tomllib

    if spec is None:
        return False
    with open(spec, "rb") as f:
        return key in tomllib.load(f)


def _print_summary(res) -> None:
    from rich.table import Table

    if res.summary.empty:
        console.print("no arm finished: nothing to summarise")
    else:
        _print_arms(res)
    cost = Table(title="where the jobs' time went (summed over jobs)")
    for c in ("part", "seconds", "share"):
        cost.add_column(c, justify="left" if c == "part" else "right")
    for r in res.cost.to_dict("records"):
        cost.add_row(r["part"], f"{r['seconds']:.0f}", f"{r['share']:.0%}")
    console.print(cost)


def _print_arms(res) -> None:
    from rich.table import Table

    seen = " (wrist camera)" if res.obs == "image" else ""
    tab = Table(
        title=f"ablation {res.study} on {res.task}{seen}: final-stage success (Wilson 95% CI)"
    )
    for c in ("arm", "seeds", "success", "95% CI", "vs matched base"):
        tab.add_column(c, justify="left" if c == "arm" else "right")
    for r in res.summary.to_dict("records"):
        vs = "" if r["base_rate"] is None or r["arm"].startswith("base") else f"{r['vs_base']:+.0%}"
        tab.add_row(
            r["arm"],
            str(r["seeds"]),
            f"{r['successes']}/{r['n']} = {r['rate']:.0%}",
            f"[{r['ci_low']:.0%}, {r['ci_high']:.0%}]",
            vs,
        )
    console.print(tab)
    console.print(
        f"report: {res.report_dir}   MLflow parent run: {res.parent_run_id}   ({res.wall_s:.0f} s; {len(res.ran)} ran, {len(res.reused)} reused)"
    )
