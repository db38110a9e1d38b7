"""Read side for ``crdagger runs ...``: runs as plain dicts and pandas tables.

Everything here raises :class:`TrackingUnavailableError` (store down), :class:`RunNotFoundError`
(unknown id) or :class:`NoRunsError` (empty store) with a message the CLI prints as is. A sqlite
store that does not exist yet is "no runs" — reading never creates it.
"""

from __future__ import annotations

import json
import os
import re
import socket
import sys
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from crdagger.tracking import store as S
from crdagger.tracking import tags as T
from crdagger.tracking.base import RunNotFoundError, TrackingError, TrackingUnavailableError
from crdagger.tracking.mlflow_tracker import MlflowTracker, end_orphaned_runs
from crdagger.tracking.pending import pid_alive, scan_records, summarize, summarize_unreadable
from crdagger.tracking.sync import sync_pending

FIRST_STEP_HINT = "run `crdagger pipeline --quick` first"
SHORT_ID = 8
"""Characters of a run id shown in lists (as git shortens commits); any unique prefix resolves."""


class NoRunsError(TrackingError, LookupError):
    """The store holds no runs (yet)."""


def _tracker(uri: str | None) -> MlflowTracker:
    return MlflowTracker(uri, on_unavailable="raise", preflight_timeout_s=5.0)


def _iso(ms: int | None) -> str | None:
    return datetime.fromtimestamp(ms / 1000, UTC).isoformat(timespec="seconds") if ms else None


def _summary(run: Any, experiments: dict[str, str]) -> dict[str, Any]:
    info, data = run.info, run.data
    end = info.end_time
    return {
        "run_id": info.run_id,
        "name": info.run_name,
        "experiment": experiments.get(info.experiment_id, info.experiment_id),
        "status": info.status,
        "start_time": _iso(info.start_time),
        "end_time": _iso(end),
        "duration_s": round((end - info.start_time) / 1000, 3) if end and info.start_time else None,
        "parent_run_id": data.tags.get(T.MLFLOW_PARENT_RUN_ID),
        "step": data.tags.get(T.STEP),
        "params": dict(data.params),
        "metrics": dict(data.metrics),
        "tags": {k: v for k, v in data.tags.items() if not k.startswith("mlflow.")},
    }


def _empty_message(uri: str, experiment: str | None = None) -> str:
    where = f"experiment {experiment!r} in {uri}" if experiment else uri
    return f"no runs yet in {where}: {FIRST_STEP_HINT}"


def list_runs(
    uri: str | None = None, experiment: str | None = None, limit: int = 20
) -> list[dict[str, Any]]:
    """Newest runs first (all experiments unless ``experiment``); [] for an empty store.

    A sqlite store is read with the standard library's ``sqlite3``: importing mlflow and opening
    its store costs 3-5 s on this machine, the queries themselves a few ms, and listing is what
    people run most. Other stores (a server) go through MLflow's client. Both return the same rows
    (tested). A RUNNING run whose process is gone is marked KILLED on the way (that one opens the
    store with MLflow).
    """
    uri = uri or S.default_tracking_uri()
    if not S.store_exists(uri):
        return []
    db = S.sqlite_path(uri)
    rows = _list_sqlite(uri, db, experiment, limit) if db is not None else None
    if rows is None:
        rows = _list_client(uri, experiment, limit)
    here = socket.gethostname()
    orphans = [
        r
        for r in rows
        if r["status"] == "RUNNING"
        and r["tags"].get(T.HOST) == here
        and not pid_alive(r["tags"].get(T.PID), here)
    ]
    if orphans:
        ended = set(end_orphaned_runs(_tracker(uri).client(strict=True)))
        for r in rows:
            if r["run_id"] in ended:
                r["status"] = "KILLED"
    return rows


def _no_experiment(uri: str, experiment: str, known: Any) -> NoRunsError:
    names = ", ".join(sorted(known)) or "none"
    return NoRunsError(f"no experiment {experiment!r} in {uri} (experiments: {names})")


def _list_client(uri: str, experiment: str | None, limit: int) -> list[dict[str, Any]]:
    client = _tracker(uri).client(strict=True)
    exps = {e.experiment_id: e.name for e in client.search_experiments()}
    ids = [i for i, n in exps.items() if experiment is None or n == experiment]
    if experiment is not None and not ids:
        raise _no_experiment(uri, experiment, exps.values())
    if not ids:
        return []
    runs = client.search_runs(ids, max_results=limit, order_by=["attributes.start_time DESC"])
    return [_summary(r, exps) for r in runs]


def _list_sqlite(
    uri: str, db: Path, experiment: str | None, limit: int
) -> list[dict[str, Any]] | None:
    """The rows of :func:`_list_client`, read from MLflow's sqlite schema (active experiments
    and runs, newest first, ties by id, metrics = ``latest_metrics``), or None if the file's
    schema is not the one this knows (another MLflow version): then MLflow reads it."""
    import sqlite3

    try:
        con = sqlite3.connect(f"{db.as_uri()}?mode=ro", uri=True, timeout=5.0)
    except sqlite3.Error as e:
        raise TrackingUnavailableError(uri, S.describe(e)) from e
    try:
        exps = dict(
            con.execute(
                "SELECT experiment_id, name FROM experiments WHERE lifecycle_stage = 'active'"
            )
        )
        ids = [i for i, n in exps.items() if experiment is None or n == experiment]
        if experiment is not None and not ids:
            raise _no_experiment(uri, experiment, exps.values())
        if not ids:
            return []
        runs = con.execute(
            "SELECT run_uuid, name, experiment_id, status, start_time, end_time FROM runs "
            f"WHERE lifecycle_stage = 'active' AND experiment_id IN ({_marks(ids)}) "
            "ORDER BY start_time DESC, run_uuid LIMIT ?",
            (*ids, limit),
        ).fetchall()
        run_ids = [r[0] for r in runs]
        per_run: dict[str, dict[str, dict]] = {
            r: {"tags": {}, "params": {}, "metrics": {}} for r in run_ids
        }
        where = f"WHERE run_uuid IN ({_marks(run_ids)})"
        for rid, k, v in con.execute(f"SELECT run_uuid, key, value FROM tags {where}", run_ids):
            per_run[rid]["tags"][k] = v
        for rid, k, v in con.execute(f"SELECT run_uuid, key, value FROM params {where}", run_ids):
            per_run[rid]["params"][k] = v
        q = f"SELECT run_uuid, key, value, is_nan FROM latest_metrics {where}"
        for rid, k, v, nan in con.execute(q, run_ids):
            per_run[rid]["metrics"][k] = float("nan") if nan else float(v)
    except sqlite3.OperationalError as e:
        if "no such" in str(e):  # table or column: a schema this does not know
            return None
        raise TrackingUnavailableError(uri, S.describe(e)) from e
    except sqlite3.Error as e:
        raise TrackingUnavailableError(uri, S.describe(e)) from e
    finally:
        con.close()
    out = []
    for rid, name, eid, status, start, end in runs:
        d = per_run[rid]
        out.append(
            {
                "run_id": rid,
                "name": name,
                "experiment": exps.get(eid, str(eid)),
                "status": status,
                "start_time": _iso(start),
                "end_time": _iso(end),
                "duration_s": round((end - start) / 1000, 3) if end and start else None,
                "parent_run_id": d["tags"].get(T.MLFLOW_PARENT_RUN_ID),
                "step": d["tags"].get(T.STEP),
                "params": d["params"],
                "metrics": d["metrics"],
                "tags": {k: v for k, v in d["tags"].items() if not k.startswith("mlflow.")},
            }
        )
    return out


def _marks(values: list) -> str:
    return ", ".join("?" * len(values))


def resolve_run(tr: MlflowTracker, run: str) -> Any:
    """A run by id, by unique run name, or by a unique prefix of its id (as ``runs list`` shows
    them, 8 characters); clear errors for an ambiguous or unknown one."""
    from mlflow.exceptions import MlflowException

    client = tr.client(strict=True)
    if _HEX.fullmatch(run) and len(run) == 32:
        try:
            return client.get_run(run)
        except MlflowException as e:
            if getattr(e, "error_code", None) not in (
                "RESOURCE_DOES_NOT_EXIST",
                "INVALID_PARAMETER_VALUE",
            ):
                raise
    name = run.replace("'", "\\'")
    matches = tr.find_runs(None, f"attributes.run_name = '{name}'", max_results=10)
    if len(matches) == 1:
        return matches[0]
    if len(matches) > 1:
        raise RunNotFoundError(f"run name {run!r} is ambiguous ({_listed(matches)}): pass an id")
    if _HEX.fullmatch(run) and len(run) < 32:
        matches = tr.find_runs(None, f"attributes.run_id LIKE '{run.lower()}%'", max_results=10)
        if len(matches) == 1:
            return matches[0]
        if len(matches) > 1:
            raise RunNotFoundError(
                f"run id prefix {run!r} is ambiguous ({_listed(matches)}): give more characters"
            )
    if not tr.find_runs(None, "", max_results=1):
        raise NoRunsError(_empty_message(tr.uri))
    raise RunNotFoundError(
        f"no run {run!r} in {tr.uri}: `crdagger runs list` shows run ids and names"
    )


_HEX = re.compile(r"[0-9a-fA-F]+")


def _listed(runs: list[Any]) -> str:
    return ", ".join(f"{r.info.run_id[:SHORT_ID]} {r.info.run_name}" for r in runs)


def _open(uri: str | None) -> MlflowTracker:
    uri = uri or S.default_tracking_uri()
    if not S.store_exists(uri):
        raise NoRunsError(_empty_message(uri))
    return _tracker(uri)


def _artifacts(client: Any, run_id: str, path: str | None = None, limit: int = 200) -> list[dict]:
    out: list[dict] = []
    stack = [path]
    while stack and len(out) < limit:
        for f in client.list_artifacts(run_id, stack.pop()):
            if f.is_dir:
                stack.append(f.path)
            else:
                out.append({"path": f.path, "bytes": f.file_size})
    return sorted(out, key=lambda a: a["path"])


def show_run(run: str, uri: str | None = None) -> dict[str, Any]:
    """Params, metrics, tags, artifacts and lineage (parent, children, datasets, models)."""
    tr = _open(uri)
    client = tr.client(strict=True)
    r = resolve_run(tr, run)
    exps = {e.experiment_id: e.name for e in client.search_experiments()}
    out = _summary(r, exps)
    out["tags"] = dict(r.data.tags)
    out["artifact_uri"] = r.info.artifact_uri
    try:
        out["artifacts"] = _artifacts(client, r.info.run_id)
    except Exception as e:  # an artifact store we cannot list must not hide the rest
        out["artifacts"] = []
        out["artifacts_error"] = str(e).splitlines()[0][:200]
    out["lineage"] = lineage(tr, r)
    return out


def _producer(tr: MlflowTracker, tag: str, path: str) -> dict | None:
    value = path.replace("'", "\\'")
    runs = tr.find_runs(None, f"tags.`{tag}` = '{value}'", max_results=1)
    return {"run_id": runs[0].info.run_id, "name": runs[0].info.run_name} if runs else None


def lineage(tr: MlflowTracker, r: Any) -> dict[str, Any]:
    client = tr.client(strict=True)
    tags = r.data.tags
    parent = None
    if tags.get(T.MLFLOW_PARENT_RUN_ID):
        pid = tags[T.MLFLOW_PARENT_RUN_ID]
        try:
            parent = {"run_id": pid, "name": client.get_run(pid).info.run_name}
        except Exception:
            parent = {"run_id": pid, "name": None}
    children = [
        {"run_id": c.info.run_id, "name": c.info.run_name, "status": c.info.status}
        for c in tr.find_runs(None, f"tags.`{T.MLFLOW_PARENT_RUN_ID}` = '{r.info.run_id}'")
    ]
    datasets = []
    for di in r.inputs.dataset_inputs if r.inputs else []:
        itags = {t.key: t.value for t in di.tags}
        try:
            src = json.loads(di.dataset.source).get("uri", di.dataset.source)
        except (ValueError, AttributeError):
            src = di.dataset.source
        datasets.append(
            {
                "name": di.dataset.name,
                "digest": itags.get(T.DATASET_FULL_DIGEST, di.dataset.digest),
                "source": src,
                "context": itags.get(T.DATASET_CONTEXT),
                # a store this run wrote (context output) was produced by this run
                "produced_by": None
                if itags.get(T.DATASET_CONTEXT) == "output"
                else _producer(tr, T.OUTPUT_DATASET, src),
            }
        )
    model_in = tags.get(T.INPUT_MODEL)
    model = {
        "input": model_in,
        "input_run": tags.get(T.INPUT_MODEL_RUN)
        or ((_producer(tr, T.OUTPUT_MODEL, model_in) or {}).get("run_id") if model_in else None),
        "output": tags.get(T.OUTPUT_MODEL),
    }
    outputs = {k: tags[v] for k, v in T.OUTPUT_KINDS.items() if v in tags}
    used_by = []
    if tags.get(T.OUTPUT_MODEL):
        value = tags[T.OUTPUT_MODEL].replace("'", "\\'")
        used_by = [
            {"run_id": u.info.run_id, "name": u.info.run_name}
            for u in tr.find_runs(None, f"tags.`{T.INPUT_MODEL}` = '{value}'", max_results=50)
        ]
    return {
        "parent": parent,
        "children": children,
        "datasets": datasets,
        "model": model,
        "outputs": outputs,
        "model_used_by": used_by,
    }


def compare_runs(
    runs: list[str], metrics: list[str] | None = None, uri: str | None = None
) -> tuple[Any, dict[str, Any]]:
    """Side-by-side table: one column per run; params that differ, then metrics.

    Returns ``(DataFrame, json_payload)``. ``metrics`` restricts the metric rows (unknown names
    are an error listing the known ones).
    """
    import pandas as pd

    if len(runs) < 1:
        raise ValueError("give at least one run id")
    tr = _open(uri)
    resolved = [resolve_run(tr, r) for r in runs]
    cols = []
    for r in resolved:
        base = r.info.run_name or r.info.run_id[:8]
        cols.append(base if base not in cols else f"{base} ({r.info.run_id[:8]})")
    all_params = sorted({k for r in resolved for k in r.data.params})
    differing = [
        k
        for k in all_params
        if len({r.data.params.get(k) for r in resolved}) > 1 or len(resolved) == 1
    ]
    all_metrics = sorted({k for r in resolved for k in r.data.metrics})
    if metrics:
        unknown = [m for m in metrics if m not in all_metrics]
        if unknown:
            raise RunNotFoundError(
                f"no metric {', '.join(map(repr, unknown))} in these runs; "
                f"metrics: {', '.join(all_metrics) or 'none'}"
            )
        shown_metrics = list(metrics)
    else:
        shown_metrics = all_metrics
    rows: dict[str, list[Any]] = {}
    for k in differing:
        rows[f"param: {k}"] = [r.data.params.get(k) for r in resolved]
    for k in shown_metrics:
        rows[f"metric: {k}"] = [r.data.metrics.get(k) for r in resolved]
    rows["status"] = [r.info.status for r in resolved]
    df = pd.DataFrame.from_dict(rows, orient="index", columns=cols)
    payload = {
        "runs": [
            {"run_id": r.info.run_id, "name": r.info.run_name, "column": c}
            for r, c in zip(resolved, cols, strict=True)
        ],
        "params": {k: {r.info.run_id: r.data.params.get(k) for r in resolved} for k in differing},
        "metrics": {
            k: {r.info.run_id: r.data.metrics.get(k) for r in resolved} for k in shown_metrics
        },
        "same_params": {
            k: resolved[0].data.params.get(k) for k in all_params if k not in differing
        },
    }
    return df, payload


def pending(pending_dir: str | Path | None = None) -> list[dict[str, Any]]:
    """Summaries of the pending-run records waiting for ``crdagger runs sync``, then one row
    (``status`` "unreadable", ``reason`` what is wrong) per file there that is not a record."""
    records, unreadable = scan_records(Path(pending_dir or S.default_pending_dir()))
    return [summarize(r) for r in records] + [summarize_unreadable(*u) for u in unreadable]


def sync(uri: str | None = None, pending_dir: str | Path | None = None) -> list[dict[str, Any]]:
    """Replay pending records into ``uri``'s store (raises if it is still unavailable)."""
    return sync_pending(MlflowTracker(uri, pending_dir=pending_dir, on_unavailable="raise"))


def ui_command(port: int = 5000, uri: str | None = None, host: str = "127.0.0.1") -> list[str]:
    """The ``mlflow server`` command line for the store (bound to ``host``, localhost by default)."""
    uri = uri or S.default_tracking_uri()
    if S.is_http(uri):
        raise TrackingError(
            f"MLFLOW_TRACKING_URI is a tracking server ({uri}): open it in a browser; "
            "`crdagger ui` serves a local store"
        )
    if not 1 <= port <= 65535:
        raise ValueError(f"port must be in 1..65535, got {port}")
    cmd = [sys.executable, "-m", "mlflow", "server", "--backend-store-uri", uri]
    db = S.sqlite_path(uri)
    if db is not None:
        # artifacts of experiments created from the UI land beside the store, like ours
        cmd += ["--artifacts-destination", str(db.parent / S.ARTIFACTS_DIRNAME)]
    return cmd + ["--host", host, "--port", str(port)]


def ui_env() -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    return env
