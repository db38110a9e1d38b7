"""``crdagger runs ...`` and ``crdagger ui``: the MLflow runs every step logged.

The store is ``MLFLOW_TRACKING_URI`` if set, else ``data/mlflow.db``. Runs kept on disk while the
store was unavailable (``data/pending-runs/``) are logged with ``crdagger runs sync``.
"""

from __future__ import annotations

from typing import Annotated, Any

import typer
from rich.text import Text

from crdagger.cli.common import console, err_console, fail, print_json, styled, warn

app = typer.Typer(
    help="Tracked runs: list, show, compare, sync pending runs.", no_args_is_help=True
)

Json = Annotated[bool, typer.Option("--json", help="Print machine-readable output only.")]


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return "-" if v is None else str(v)


def _result(metrics: dict[str, float]) -> str:
    """A run's headline in a few characters: its success rate, else its validation loss (the
    names of :mod:`crdagger.tracking.step`, then those of runs logged before it)."""
    for key in ("eval.success", "collect.success", "success_rate"):
        v = metrics.get(key)
        if v is not None and v == v:
            return f"{v:.0%} success"
    for key in ("train.best_val_loss", "best_val_loss"):
        v = metrics.get(key)
        if v is not None and v == v:
            return f"val {v:.3g}"
    return "-"


@app.command("list")
def list_cmd(
    experiment: Annotated[
        str | None, typer.Option(help="Only this experiment (default: all).")
    ] = None,
    limit: Annotated[int, typer.Option(min=1, help="Newest N runs.")] = 20,
    json: Json = False,
) -> None:
    """Newest runs first: short id, status, start (UTC), name, headline result. Any unique
    prefix of an id works in `runs show` and `runs compare`, which have the detail."""
    from rich import box
    from rich.table import Table

    from crdagger.tracking import TrackingError, default_tracking_uri
    from crdagger.tracking.query import FIRST_STEP_HINT, SHORT_ID, list_runs, pending

    try:
        runs = list_runs(experiment=experiment, limit=limit)
    except TrackingError as e:
        fail(str(e))
    waiting = pending()
    if json:
        print_json({"tracking_uri": default_tracking_uri(), "runs": runs, "pending": waiting})
        return
    if not runs:
        console.print(f"no runs yet in {default_tracking_uri()}: {FIRST_STEP_HINT}")
    else:
        # No borders and one space between columns (as `git log --oneline`): at 80 columns a
        # 36-character name still fits beside the id, status, time and result.
        table = Table(box=box.SIMPLE_HEAD, show_edge=False, padding=0)
        for col in ("id", "status", "started", "name", "result"):
            table.add_column(col, no_wrap=col != "name", overflow="fold")
        colour = {"FINISHED": "green", "FAILED": "red", "RUNNING": "yellow", "KILLED": "red"}
        for r in runs:
            st = r["status"]
            started = (r["start_time"] or "-").replace("T", " ")[5:16] if r["start_time"] else "-"
            table.add_row(
                r["run_id"][:SHORT_ID],
                Text(st, style=colour.get(st, "")),
                started,
                Text(r["name"] or "-"),
                _result(r["metrics"]),
            )
        console.print(Text(f"runs in {default_tracking_uri()} (times UTC)"), soft_wrap=True)
        console.print(table)
    _warn_pending(waiting)


def _warn_pending(rows: list[dict[str, Any]]) -> None:
    """Say what waits in data/pending-runs/: records to sync, and files that are not records."""
    unreadable = [r for r in rows if r["status"] == "unreadable"]
    if len(rows) > len(unreadable):
        warn(
            f"{len(rows) - len(unreadable)} pending run(s) kept on disk while the store was "
            "unavailable: run `crdagger runs sync` to log them"
        )
    if unreadable:
        warn(
            f"{len(unreadable)} unreadable file(s) in the pending-runs directory, kept: "
            + "; ".join(f"{r['path']}: {r['reason']}" for r in unreadable)
        )


@app.command("show")
def show_cmd(
    run: Annotated[str, typer.Argument(help="Run id, a unique prefix of one, or a run name.")],
    json: Json = False,
) -> None:
    """Params, metrics, tags, artifacts and lineage (parent, children, datasets, model)."""
    from rich.table import Table

    from crdagger.tracking import TrackingError
    from crdagger.tracking.query import SHORT_ID, show_run

    try:
        d = show_run(run)
    except TrackingError as e:
        fail(str(e))
    if json:
        print_json(d)
        return
    started = (d["start_time"] or "-").replace("T", " ").replace("+00:00", " UTC")
    console.print(Text(d["name"] or "-", style="bold"), soft_wrap=True)
    _line(f"  id {d['run_id']}  experiment {d['experiment']}  step {d['step'] or '-'}")
    _line(f"  {d['status']}  started {started}  ({_fmt(d['duration_s'])} s)")
    if d["tags"].get("crdagger.error"):
        console.print(Text.assemble(("error:", "red"), " ", d["tags"]["crdagger.error"]))
    tags = {k: v for k, v in d["tags"].items() if k.startswith("crdagger.")}
    for title, items in (("params", d["params"]), ("metrics", d["metrics"]), ("tags", tags)):
        table = Table(title=title)
        table.add_column("key", overflow="fold")  # long keys and digests fold, never cut
        table.add_column(
            "value", justify="right" if title == "metrics" else "left", overflow="fold"
        )
        for k in sorted(items):
            table.add_row(k, Text(_fmt(items[k])))
        console.print(table if items else f"{title}: none")
    arts = d["artifacts"]
    _line(
        f"artifacts ({d['artifact_uri']}): "
        + (", ".join(a["path"] for a in arts) if arts else d.get("artifacts_error", "none"))
    )
    lin = d["lineage"]
    if lin["parent"]:
        _line(f"parent: {lin['parent']['name']} ({lin['parent']['run_id'][:SHORT_ID]})")
    if lin["children"]:
        kids = ", ".join(
            f"{c['name']} {c['run_id'][:SHORT_ID]} {c['status']}" for c in lin["children"]
        )
        _line(f"children: {kids}")
    for ds in lin["datasets"]:
        by = ds["produced_by"]
        _line(
            f"dataset ({ds['context']}): {ds['name']} {ds['source']} digest {ds['digest']}"
            + (f" <- run {by['name']} ({by['run_id'][:SHORT_ID]})" if by else "")
        )
    m = lin["model"]
    if m["input"]:
        by = f" <- run {m['input_run'][:SHORT_ID]}" if m["input_run"] else ""
        _line(f"model in: {m['input']}{by}")
    if m["output"]:
        used = ", ".join(u["name"] for u in lin["model_used_by"])
        _line(f"model out: {m['output']}" + (f" -> used by {used}" if used else ""))


def _line(text: str) -> None:
    """Plain text (a path with brackets prints as typed), not wrapped (paths stay copyable)."""
    console.print(Text(text), soft_wrap=True)


@app.command("compare")
def compare_cmd(
    runs: Annotated[
        list[str], typer.Argument(help="Run ids (or unique id prefixes or names), two or more.")
    ],
    metric: Annotated[
        list[str] | None, typer.Option(help="Only these metrics (repeatable; default: all).")
    ] = None,
    json: Json = False,
) -> None:
    """Runs side by side: the params that differ, then metrics."""
    from crdagger.tracking import TrackingError
    from crdagger.tracking.query import compare_runs

    try:
        df, payload = compare_runs(runs, metrics=metric)
    except TrackingError as e:
        fail(str(e))
    if json:
        print_json(payload)
        return
    from rich.table import Table

    table = Table(title=f"{len(runs)} runs")
    table.add_column("")
    for c in df.columns:
        table.add_column(str(c), justify="right")
    for key, row in df.iterrows():
        table.add_row(str(key), *(_fmt(v) for v in row.tolist()))
    console.print(table)
    if payload["same_params"]:
        console.print(f"{len(payload['same_params'])} params identical across these runs")


@app.command("sync")
def sync_cmd(json: Json = False) -> None:
    """Log the runs kept in data/pending-runs/ to the (now reachable) store, then delete them."""
    from crdagger.tracking import TrackingError, default_tracking_uri
    from crdagger.tracking.query import sync

    try:
        rows = sync()
    except TrackingError as e:
        fail(f"{e}. The pending runs stay in data/pending-runs/; nothing was deleted.")
    if json:
        print_json({"tracking_uri": default_tracking_uri(), "records": rows})
    elif not rows:
        console.print("no pending runs: nothing to sync")
    else:
        for r in rows:
            colour = {"logged": "green", "already-logged": "green", "skipped": "yellow"}.get(
                r["status"], "red"
            )
            what = r["path"] if r["status"] == "unreadable" else f"{r['experiment']}/{r['name']}"
            console.print(
                Text.assemble(
                    (r["status"], colour),
                    f" {what} -> {r['run_id'] or '-'}" + (f"  ({r['note']})" if r["note"] else ""),
                ),
                soft_wrap=True,
            )
    if any(r["status"] in ("failed", "unreadable") for r in rows):
        raise typer.Exit(1)


@app.command("pending")
def pending_cmd(json: Json = False) -> None:
    """Runs kept on disk while the store was unavailable (log them with `runs sync`)."""
    from crdagger.tracking.query import pending

    rows = pending()
    if json:
        print_json(rows)
        return
    if not rows:
        console.print("no pending runs")
    for r in rows:
        if r["status"] == "unreadable":
            line = f"unreadable  {r['path']}  ({r['reason']})"
        else:
            line = (
                f"{r['created']}  {r['experiment']}/{r['name']}  {r['status']}  "
                f"{r['metrics']} metrics  {r['artifacts']} artifacts  ({r['reason']})  {r['path']}"
            )
        console.print(Text(line), soft_wrap=True)


def ui(
    port: Annotated[int, typer.Option(help="Port on 127.0.0.1.")] = 5000,
    dry_run: Annotated[
        bool, typer.Option("--dry-run", help="Print the command that would run, and exit.")
    ] = False,
    json: Json = False,
) -> None:
    """Start the MLflow UI on 127.0.0.1 for the workspace's store (Ctrl-C stops it)."""
    import shlex
    import subprocess

    from crdagger.tracking import TrackingError
    from crdagger.tracking.query import ui_command, ui_env

    try:
        cmd = ui_command(port)
    except (TrackingError, ValueError) as e:
        fail(str(e))
    url = f"http://127.0.0.1:{port}"
    if dry_run:
        if json:
            print_json({"command": cmd, "url": url})
        else:
            typer.echo(shlex.join(cmd))  # plain, unwrapped: copy-pastable
        return
    err_console.print(styled("MLflow UI at ", "", url) + " (Ctrl-C stops it)")
    try:
        rc = subprocess.call(cmd, env=ui_env())
    except KeyboardInterrupt:
        rc = 0
    raise typer.Exit(rc)
