"""``crdagger data ...``: inspect, check, merge, plot and export episode stores."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from crdagger.cli.common import console, err_console, fail, print_json, styled

app = typer.Typer(help="Episode stores: info, validate, merge, plot, export.", no_args_is_help=True)

StoreArg = Annotated[Path, typer.Argument(help="Path of an episode store (a zarr directory).")]
Json = Annotated[bool, typer.Option("--json", help="Print machine-readable output only.")]


def _human_bytes(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return str(n)


def _num(x: float | None) -> str:
    # Settings derived in floating point ("auto" look-ahead: seconds * 1000) carry noise like
    # 51.99999999999427; a millisecond or a second setting never needs more than 3 decimals.
    return "-" if x is None else f"{round(float(x), 3):g}"


def _print_faulted(faulted: dict) -> None:
    if not faulted:
        return
    console.print(
        styled(
            f"{len(faulted)} faulted episode(s)",
            "yellow",
            " (collected under a sensor or controller fault; training skips them):",
        )
    )
    for i, reason in faulted.items():
        console.print(f"  episode {i}: {reason}")


@app.command("info")
def info_cmd(store: StoreArg, json: Json = False) -> None:
    """Episodes, streams (rows, estimated rates, sizes), modes and success of a store."""
    from rich.table import Table

    from crdagger.data.errors import StoreError
    from crdagger.data.info import store_info

    try:
        info = store_info(store)
    except StoreError as e:
        fail(str(e))
    if json:
        print_json(info)
        return
    rate = f"{info['success_rate']:.0%}" if info["success_rate"] is not None else "-"
    console.print(
        styled(
            str(info["path"]), "bold", f"  task {info['task']}  schema v{info['schema_version']}"
        )
        + f"  {info['episodes']} episodes ({info['duration_s_total']:.1f} s)  success {rate}"
        f"  {_human_bytes(info['bytes'])} on disk"
        + (
            f", {_human_bytes(info['bytes_per_episode'])} per episode"
            if info["bytes_per_episode"] is not None
            else ""
        )
    )
    if info["corrupt_episodes"]:
        console.print(
            styled(
                "corrupt episodes:",
                "red",
                f" {info['corrupt_episodes']} (run `crdagger data validate`)",
            )
        )
    _print_faulted(info["faulted_episodes"])
    table = Table(title="streams")
    for col in ("stream", "episodes", "rows", "rate [Hz]", "size", "per episode"):
        table.add_column(col, justify="left" if col == "stream" else "right")
    for name, s in info["streams"].items():
        if s["rate_hz"] is not None:
            r = f"{s['rate_hz']:.1f}"
        elif s["events_per_episode"] is not None:
            r = f"{s['events_per_episode']:.1f} events/ep"
        else:
            r = "-"
        per = s["bytes_per_episode"]
        table.add_row(
            name,
            str(s["episodes"]),
            str(s["rows"]),
            r,
            _human_bytes(s["bytes"]),
            _human_bytes(per) if per is not None else "-",
        )
    console.print(table)
    modes = Table(title="correction modes")
    modes.add_column("mode")
    modes.add_column("episodes", justify="right")
    for m, k in info["modes"].items():
        modes.add_row(m, str(k))
    console.print(modes)
    lab = info["labels"]
    if lab and "error" in lab:
        console.print(styled("labels:", "red", f" {lab['error']}"))
    elif lab:
        cfg = lab.get("config") or {}
        console.print(
            f"labels: run {lab['run']} ({cfg.get('strategy')}, look-ahead "
            f"{_num(cfg.get('lookahead_ms'))} ms, wrench window {_num(cfg.get('wrench_window_s'))} s, "
            f"reference {cfg.get('reference')}): {lab['episodes']} episodes, "
            f"{lab['warnings']} tracking warnings"
        )
    else:
        console.print("labels: none (run `crdagger decompose`)")


@app.command("validate")
def validate_cmd(
    store: StoreArg,
    quick: Annotated[
        bool,
        typer.Option(
            "--quick", help="Check metadata, row counts and chunk files only; skip decoding."
        ),
    ] = False,
    json: Json = False,
) -> None:
    """Check schema version, required streams, shapes, chunks and their checksums, timestamps,
    finite values.

    Exit code 0 when the store is sound, 1 when there are problems (each named).
    """
    from crdagger.data.validate import validate_store

    report = validate_store(store, deep=not quick)
    if json:
        print_json(report.to_json())
    else:
        for note in report.notes:
            console.print(f"note: {note}")
        for i, reason in report.faulted.items():
            console.print(f"faulted: episode {i}: {reason}")
        if report.ok:
            console.print(styled("ok", "green", f" {report.path}: {report.episodes} episodes"))
        else:
            # One line per problem ("episode 3 stream 'robot' field 't': ..."): a table would
            # squeeze the message into a narrow column at 80 columns.
            err_console.print(
                f"{len(report.problems)} problem(s) in {report.path}:",
                markup=False,
                highlight=False,
            )
            for p in report.problems:
                err_console.print(f"  {p}")
    if not report.ok:
        raise typer.Exit(1)


@app.command("merge")
def merge_cmd(
    inputs: Annotated[list[Path], typer.Argument(help="Stores to merge (read only).")],
    out: Annotated[Path, typer.Option("--out", help="New store to create (must not exist).")],
    allow_mixed_tasks: Annotated[
        bool,
        typer.Option("--allow-mixed-tasks", help="Merge stores of different tasks (task 'mixed')."),
    ] = False,
    json: Json = False,
) -> None:
    """Copy the episodes of several stores into a new one (labels are not carried over)."""
    from crdagger.data.errors import StoreError
    from crdagger.data.merge import merge_stores

    try:
        merged = merge_stores(inputs, out, allow_mixed_tasks=allow_mixed_tasks)
    except StoreError as e:
        fail(str(e))
    if json:
        print_json({"out": str(merged.path), "episodes": len(merged), "task": merged.task})
    else:
        console.print(f"wrote {merged.path}: {len(merged)} episodes, task {merged.task}")


@app.command("plot")
def plot_cmd(
    store: StoreArg,
    episode: Annotated[int, typer.Option("--episode", "-e", help="Episode index.")],
    out: Annotated[
        Path | None, typer.Option(help="PNG to write (default reports/<store>-episode-<K>.png).")
    ] = None,
) -> None:
    """Pose (measured, reference, command), wrenches and button presses of one episode."""
    from crdagger.data.errors import StoreError
    from crdagger.data.plots import plot_episode
    from crdagger.data.store import EpisodeStore

    try:
        s = EpisodeStore.open(store)
        if episode not in s:
            fail(
                f"store {store} has no episode {episode} (episodes {s.episode_ids[:1]}..{s.episode_ids[-1:]})"
            )
        out = (
            out
            or Path("reports") / f"{Path(store).name.removesuffix('.zarr')}-episode-{episode}.png"
        )
        path = plot_episode(s, episode, out)
    except StoreError as e:
        fail(str(e))
    console.print(f"wrote {path}")


@app.command("export")
def export_cmd(
    store: StoreArg,
    out: Annotated[
        Path, typer.Option("--out", help="Output zarr or LeRobot directory (must not exist).")
    ],
    format: Annotated[
        str,
        typer.Option(
            "--format",
            help="diffusion-policy (ReplayBuffer zarr) or lerobot (LeRobotDataset v3 parquet).",
        ),
    ] = "diffusion-policy",
    rate_hz: Annotated[
        float, typer.Option(help="Output rate [Hz] (a whole number for lerobot, its fps).")
    ] = 10.0,
    pose_repr: Annotated[
        str,
        typer.Option(help="Pose columns: pose9 (pos + 6-D rotation) or pose7 (pos + quaternion)."),
    ] = "pose9",
    zarr_format: Annotated[
        int,
        typer.Option(
            help="diffusion-policy: 2 (default) or 3. Format 3 cannot be read by zarr 2, so "
            "not by the Diffusion Policy codebase, which pins zarr 2."
        ),
    ] = 2,
    include: Annotated[
        list[str] | None,
        typer.Option(
            help="labels: add the decomposition labels (delta_pose9, label_wrench, correction "
            "mask and onsets), human_wrench and the residual stream (needs `crdagger decompose`)."
        ),
    ] = None,
    wrench_agg: Annotated[
        str,
        typer.Option(
            help="Wrenches per output step: mean (of the 500 Hz samples in the step) or last "
            "(point sample)."
        ),
    ] = "mean",
    success_only: Annotated[
        bool, typer.Option("--success-only", help="Only successful episodes.")
    ] = False,
    mode: Annotated[
        list[str] | None, typer.Option(help="Only these correction modes (repeatable).")
    ] = None,
    no_track: Annotated[bool, typer.Option("--no-track", help="Do not log an MLflow run.")] = False,
    json: Json = False,
) -> None:
    """Export for other codebases: Diffusion Policy's ReplayBuffer (data/<key>, meta/episode_ends)
    or a LeRobotDataset v3 (meta/info.json, stats, tasks and episodes tables, data parquet).

    The MLflow run (step export) records the store as a dataset input and the export as its
    output.
    """
    from crdagger.data.errors import StoreError
    from crdagger.data.export import FORMATS, ExportConfig, export, export_digest
    from crdagger.data.store import EpisodeStore
    from crdagger.tracking import get_tracker
    from crdagger.tracking.step import open_step, read_stores, wrote_store

    if format not in FORMATS:
        fail(f"unknown --format {format!r}; supported: {', '.join(FORMATS)}")
    try:
        cfg = ExportConfig(
            rate_hz=rate_hz,
            pose_repr=pose_repr,  # type: ignore[arg-type]
            zarr_format=zarr_format,  # type: ignore[arg-type]
            success_only=success_only,
            modes=tuple(mode) if mode else None,
            include=tuple(include or ()),
            wrench_agg=wrench_agg,  # type: ignore[arg-type]
        )
        task = EpisodeStore.open(store).task
    except (StoreError, ValueError) as e:
        fail(str(e))
    params = {"store": str(store), "format": format, "out": str(out), **cfg.__dict__}
    with open_step(
        get_tracker(no_track=no_track),
        "export",
        task,
        name=f"export-{format}-{task}",
        params=params,
    ) as run:
        try:
            report = export(store, out, format, cfg)
        except (StoreError, ValueError) as e:
            fail(str(e))
        except OSError as e:
            fail(f"cannot write {e.filename or out}: {e.strerror or e}")
        read_stores(run, [store])
        wrote_store(run, out, digest=export_digest(out))
    if json:
        print_json(report.to_json())
        return
    for note in report.notes:
        console.print(styled("note:", "yellow", f" {note}"))
    keys = ", ".join(f"{k} {tuple(v)}" for k, v in report.keys.items())
    n = len(report.episodes)
    console.print(f"wrote {report.out} ({format}): {n} episodes, {report.steps} steps; {keys}")
