"""``crdagger collect``: run the scripted expert (or the degraded expert) and write an episode
store; prints the stage-wise success."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from crdagger.cli.common import console, fail, print_json

MODES = ("expert", "degraded")


def collect(
    task: Annotated[str, typer.Option("--task", help="Task name (see `crdagger tasks list`).")],
    out: Annotated[Path, typer.Option("--out", help="Episode store to create or append to.")],
    mode: Annotated[
        str,
        typer.Option(
            "--mode",
            help="expert (privileged, force-aware) or degraded (noisy observations, no force).",
        ),
    ] = "expert",
    episodes: Annotated[int, typer.Option("--episodes", min=1, help="Number of episodes.")] = 10,
    seed: Annotated[
        int, typer.Option("--seed", help="Seed of cases, expert variation and noise.")
    ] = 0,
    cases: Annotated[
        str,
        typer.Option("--cases", help="train (fresh training cases) or test (the fixed test list)."),
    ] = "train",
    case_seed: Annotated[
        int | None,
        typer.Option(
            "--case-seed", help="With --cases test: draw a fresh test list with this seed."
        ),
    ] = None,
    json: Annotated[
        bool, typer.Option("--json", help="Print machine-readable output only.")
    ] = False,
) -> None:
    """Collect episodes of a scripted policy into an episode store."""
    from crdagger.sim.tasks import get_task

    if mode not in MODES:
        fail(
            f"unknown mode {mode!r}; valid: {', '.join(MODES)} (correction modes arrive with the simulated human)"
        )
    if cases not in ("train", "test"):
        fail(f"unknown --cases {cases!r}; valid: train, test")
    try:
        t = get_task(task)
    except KeyError as e:
        fail(str(e.args[0]))
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from crdagger.data.errors import StoreError
    from crdagger.data.store import EpisodeStore
    from crdagger.runtime.collect import CollectConfig
    from crdagger.runtime.collect import collect as run

    try:
        store = EpisodeStore.create(out, t.name, exist_ok=True)
        writer = store.writer()
    except (StoreError, OSError) as e:
        fail(f"cannot write store {out}: {e}")
    cfg = CollectConfig(policy=mode, episodes=episodes, cases=cases, seed=seed, case_seed=case_seed)  # type: ignore[arg-type]
    ids: list[int] = []
    with (
        writer,
        Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            console=console,
            disable=json,
            transient=False,
        ) as progress,
    ):
        bar = progress.add_task(f"{t.name} {mode}", total=episodes)

        n_ok = 0

        def on_episode(i, rec):
            nonlocal n_ok
            ids.append(writer.append(rec.to_episode()))
            n_ok += rec.success
            progress.update(
                bar, advance=1, description=f"{t.name} {mode}: {n_ok}/{i + 1} succeeded"
            )

        summary = run(t, cfg, on_episode=on_episode)
    rates = summary.rates()
    payload = {
        "task": t.name,
        "mode": mode,
        "episodes": episodes,
        "store": str(out),
        "episode_ids": ids,
        "wall_s": summary.wall_s,
        "stages": {
            s: {"success": k, "n": n, "rate": k / n, "ci95": [lo, hi]}
            for s, (k, n, lo, hi) in rates.items()
        },
    }
    if json:
        print_json(payload)
        return
    from rich.table import Table

    table = Table(title=f"{t.name}: {mode} stage-wise success ({cases} cases)")
    for col in ("stage", "success", "rate", "95% CI (Wilson)"):
        table.add_column(col, justify="left" if col == "stage" else "right")
    for s, (k, n, lo, hi) in rates.items():
        table.add_row(s, f"{k}/{n}", f"{k / n:.0%}", f"{lo:.0%}–{hi:.0%}")
    console.print(table)
    console.print(
        f"{episodes} episodes in {summary.wall_s:.1f} s → {out} (episodes {ids[0]}..{ids[-1]})"
    )
