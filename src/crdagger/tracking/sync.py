"""``crdagger runs sync``: replay pending-run records into a reachable store.

Each record becomes one run (or completes the live run it came from, when the store failed
mid-run), with its original start/end times, params, tags, metrics (timestamps and steps kept),
dataset inputs and artifacts, then its status. The record is deleted only after that. Replay is
idempotent: a replayed run carries ``crdagger.pending_id``; a record whose run is already
terminated is just deleted, and a half-replayed run (still RUNNING) is deleted and redone.
Parents are replayed before their children (a child written while its parent was itself pending
refers to it by pending id). Records of a process that is still running are left alone. A file
that is not a record (cut off, edited) gets an ``unreadable`` row naming it and is kept.

This module sits on top of :mod:`~crdagger.tracking.mlflow_tracker` (which never imports it).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from crdagger.tracking import store as S
from crdagger.tracking import tags as T
from crdagger.tracking.base import TrackingUnavailableError
from crdagger.tracking.mlflow_tracker import MlflowTracker, dataset_input
from crdagger.tracking.pending import PendingRecord, now_ms, process_alive, scan_records

_BATCH = 1000


def sync_pending(tracker: MlflowTracker, pending_dir: Path | None = None) -> list[dict[str, Any]]:
    """Log every pending record in ``pending_dir`` (default: the tracker's) to ``tracker``'s
    store; one report row each (``status``: logged | already-logged | skipped | failed |
    unreadable).

    Raises :class:`TrackingUnavailableError` (nothing deleted) if the store is still unavailable.
    """
    records, unreadable = scan_records(Path(pending_dir or tracker.pending_dir))
    report = [
        {
            "pending_id": None,
            "path": str(path),
            "name": None,
            "experiment": None,
            "run_status": None,
            "status": "unreadable",
            "run_id": None,
            "note": f"{problem}; kept: fix or delete it",
        }
        for path, problem in unreadable
    ]
    if not records:
        return report
    client = tracker.client(strict=True)
    done: dict[str, str] = {}  # pending id -> run id
    # parents first: a record's parent is either a live run or another record
    remaining = list(records)
    while remaining:
        progressed = False
        for rec in list(remaining):
            ppid = rec.data.get("parent_pending_id")
            if ppid and ppid not in done and any(r.id == ppid for r in remaining):
                continue
            remaining.remove(rec)
            progressed = True
            report.append(_sync_one(tracker, client, rec, done))
        if not progressed:  # a cycle cannot happen, but never loop forever on a bad file
            for rec in remaining:
                report.append(_row(rec, "skipped", note="parent record could not be replayed"))
            break
    return report


def _row(rec: PendingRecord, status: str, run_id: str | None = None, note: str = "") -> dict:
    return {
        "pending_id": rec.id,
        "path": str(rec.path),
        "name": rec.data["name"],
        "experiment": rec.data["experiment"],
        "run_status": rec.data["status"],
        "status": status,
        "run_id": run_id,
        "note": note,
    }


def _find_by_pending_id(tracker: MlflowTracker, pending_id: str) -> Any | None:
    runs = tracker.find_runs(None, f"tags.`{T.PENDING_ID}` = '{pending_id}'", max_results=5)
    return runs[0] if runs else None


def _sync_one(tracker: MlflowTracker, client: Any, rec: PendingRecord, done: dict) -> dict:
    d = rec.data
    if d["status"] == "RUNNING" and process_alive(rec):
        return _row(rec, "skipped", note=f"process {d['pid']} is still writing it")
    try:
        run_id, note = _replay(tracker, client, rec, done)
    except TrackingUnavailableError:
        raise
    except Exception as e:
        if S.is_unavailable(e):
            raise TrackingUnavailableError(tracker.uri, S.describe(e)) from e
        return _row(rec, "failed", note=f"{type(e).__name__}: {e}")
    done[rec.id] = run_id
    rec.delete()
    return _row(rec, "logged" if note != "already logged" else "already-logged", run_id, note)


def _replay(tracker: MlflowTracker, client: Any, rec: PendingRecord, done: dict) -> tuple[str, str]:
    from mlflow.entities import Metric, Param, RunTag

    d = rec.data
    tags = dict(d["tags"])
    parent = d.get("parent_run_id")
    if not parent and d.get("parent_pending_id"):
        parent = done.get(d["parent_pending_id"])
        if parent is None:
            prev = _find_by_pending_id(tracker, d["parent_pending_id"])
            parent = prev.info.run_id if prev else None
    if parent:
        tags[T.MLFLOW_PARENT_RUN_ID] = parent

    existing_params: dict[str, str] = {}
    if d.get("run_id"):  # the store failed mid-run: complete that run
        run = client.get_run(d["run_id"])
        if run.data.tags.get(T.PENDING_ID) == rec.id and run.info.status != "RUNNING":
            return run.info.run_id, "already logged"
        run_id = run.info.run_id
        existing_params = run.data.params
    else:
        prev = _find_by_pending_id(tracker, rec.id)
        if prev is not None and prev.info.status != "RUNNING":
            return prev.info.run_id, "already logged"
        if prev is not None:
            client.delete_run(prev.info.run_id)  # a replay that died half-way: redo it whole
        eid = tracker.experiment_id(d["experiment"])
        run_id = client.create_run(
            eid,
            start_time=d["start_time_ms"],
            run_name=d["name"],
            tags={**tags, T.PENDING_ID: rec.id},
        ).info.run_id

    params = [Param(k, v) for k, v in d["params"].items() if k not in existing_params]
    for i in range(0, len(params), 100):
        client.log_batch(run_id, params=params[i : i + 100])
    tag_items = [RunTag(k, v) for k, v in tags.items()]
    for i in range(0, len(tag_items), 100):
        client.log_batch(run_id, tags=tag_items[i : i + 100])
    metrics = d["metrics"]
    for i in range(0, len(metrics), _BATCH):
        client.log_batch(
            run_id, metrics=[Metric(k, v, ts, s) for k, v, ts, s in metrics[i : i + _BATCH]]
        )
    if d["datasets"]:
        client.log_inputs(run_id, [dataset_input(**e) for e in d["datasets"]])
    missing = []
    for a in d["artifacts"]:
        p = Path(a["path"])
        if not p.exists():
            missing.append(a.get("source") or a["path"])
        elif p.is_dir():
            sub = a["subdir"]
            client.log_artifacts(run_id, str(p), artifact_path=f"{sub}/{p.name}" if sub else p.name)
        else:
            client.log_artifact(run_id, str(p), artifact_path=a["subdir"])
    status = d["status"]
    note = ""
    if status == "RUNNING":  # its process ended without closing the run (crash, kill -9)
        status = "KILLED"  # as end_orphaned_runs marks a live run whose process is gone
        note = (
            f"the process (pid {d.get('pid')} on {d.get('host')}) ended without closing the run "
            "(killed?); logged as KILLED"
        )
        client.set_tag(run_id, T.ERROR, note)
    if missing:
        note = (note + "; " if note else "") + f"artifacts missing on disk: {', '.join(missing)}"
        client.set_tag(run_id, "crdagger.missing_artifacts", ", ".join(missing)[:8000])
    if d.get("run_id"):
        client.set_tag(run_id, T.PENDING_ID, rec.id)  # last: marks the completion as done
    client.set_terminated(run_id, status, end_time=d["end_time_ms"] or now_ms())
    return run_id, note
