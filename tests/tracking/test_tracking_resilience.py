"""Unreachable server / locked or unwritable store: a clear warning, a pending record, then sync."""

from __future__ import annotations

import json
import shutil
import sqlite3
import time
from pathlib import Path

import pytest

from crdagger.tracking import MlflowTracker, TrackingUnavailableError
from crdagger.tracking import tags as T
from crdagger.tracking.pending import PendingRecord
from crdagger.tracking.sync import sync_pending

UNREACHABLE = "http://127.0.0.1:9"  # the discard port: nothing listens


def _log_a_step(tracker, tmp_path: Path, name: str = "train-gear-insert-s0", parent=None):
    """What a training command does; returns its handle."""
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir(exist_ok=True)
    (ckpt / "weights.pt").write_bytes(b"w" * 64)
    temp_plot = tmp_path / "loss.png"
    temp_plot.write_bytes(b"png")
    with tracker.run(
        name,
        "t-resilience",
        params={"opt": {"lr": 3e-4}, "seed": 0},
        tags={T.STEP: "train"},
        parent=parent,
    ) as run:
        run.log_dataset(tmp_path / "demos.zarr", "abc123", "demos", context="training")
        for i in range(250):
            run.log_metrics({"loss": 1.0 / (i + 1)}, step=i)
        run.log_artifact(ckpt, subdir="checkpoint")
        run.log_artifact(temp_plot, subdir="plots")
        run.log_dict({"lr": 3e-4}, "config")
        run.log_output("model", ckpt)
    temp_plot.unlink()  # the command cleans up its temp file: the record kept a copy
    return run


def _check_synced(client, run_id: str, tmp_path: Path, status: str = "FINISHED"):
    r = client.get_run(run_id)
    assert r.info.status == status and r.info.run_name == "train-gear-insert-s0"
    assert r.data.params == {"opt.lr": "0.0003", "seed": "0"}
    assert r.data.tags[T.STEP] == "train" and r.data.tags[T.OUTPUT_MODEL] == str(
        (tmp_path / "ckpt").resolve()
    )
    hist = client.get_metric_history(run_id, "loss")
    assert sorted(m.step for m in hist) == list(range(250))
    assert {a.path for a in client.list_artifacts(run_id)} == {"checkpoint", "plots", "config.json"}
    assert [a.path for a in client.list_artifacts(run_id, "plots")] == ["plots/loss.png"]
    assert [a.path for a in client.list_artifacts(run_id, "checkpoint/ckpt")] == [
        "checkpoint/ckpt/weights.pt"
    ]
    (di,) = r.inputs.dataset_inputs
    assert (di.dataset.name, di.dataset.digest) == ("demos", "abc123")


def test_unreachable_server_keeps_the_run_and_sync_logs_it(workspace, tracker, client, tmp_path):
    warnings = []
    down = MlflowTracker(UNREACHABLE, preflight_timeout_s=1.0, warn=warnings.append)
    t = time.perf_counter()
    run = _log_a_step(down, tmp_path)
    assert time.perf_counter() - t < 20.0  # no minutes of HTTP retries (MLflow's default)
    (msg,) = warnings
    assert UNREACHABLE in msg and "connection refused" in msg and "crdagger runs sync" in msg
    assert "start the server, or set MLFLOW_TRACKING_URI" in msg
    assert run.run_id is None and run.pending_path.parent == workspace / "data" / "pending-runs"
    rec = json.loads(run.pending_path.read_text())
    assert rec["status"] == "FINISHED" and rec["tracking_uri"] == UNREACHABLE
    assert rec["params"] == {"opt.lr": "0.0003", "seed": "0"} and len(rec["metrics"]) == 250
    assert len(rec["artifacts"]) == 3 and rec["datasets"][0]["digest"] == "abc123"
    # strict mode: the clear error instead
    with pytest.raises(TrackingUnavailableError, match=r"127\.0\.0\.1:9 is unavailable"):
        with MlflowTracker(UNREACHABLE, on_unavailable="raise").run("x", "e"):
            pass
    # the store is back (here: the workspace's sqlite store): sync logs it and deletes the record
    (row,) = sync_pending(tracker)
    assert row["status"] == "logged" and row["note"] == ""
    _check_synced(client, row["run_id"], tmp_path)
    assert client.get_run(row["run_id"]).data.tags[T.PENDING_ID] == rec["id"]
    assert not list(tracker.pending_dir.iterdir())
    assert sync_pending(tracker) == []


def test_locked_store_falls_back_then_syncs(tracker, client, store_uri, tmp_path):
    warnings = []
    locked = MlflowTracker(store_uri, preflight_timeout_s=0.2, warn=warnings.append)
    holder = sqlite3.connect(store_uri.removeprefix("sqlite:///"), isolation_level=None)
    holder.execute("BEGIN EXCLUSIVE")  # another process is writing and does not let go
    try:
        run = _log_a_step(locked, tmp_path)
    finally:
        holder.execute("ROLLBACK")
        holder.close()
    assert "database is locked" in warnings[0] and store_uri in warnings[0]
    assert "wait for it or stop it" in warnings[0]
    assert run.pending_path.exists()
    (row,) = sync_pending(tracker)
    _check_synced(client, row["run_id"], tmp_path)


def test_unwritable_store_path_falls_back(tmp_path):
    (tmp_path / "a-file").write_text("not a directory")
    warnings = []
    bad = MlflowTracker(
        f"sqlite:///{tmp_path / 'a-file' / 'mlflow.db'}",
        pending_dir=tmp_path / "pending",
        warn=warnings.append,
    )
    with bad.run("x", "e", params={"a": 1}) as run:
        run.log_metrics({"m": 1.0})
    assert "unavailable" in warnings[0] and "a-file" in warnings[0]
    assert json.loads(run.pending_path.read_text())["metrics"][0][:2] == ["m", 1.0]


def test_store_lost_mid_run_completes_the_same_run_on_sync(
    tracker, client, store_uri, tmp_path, monkeypatch
):
    flaky = MlflowTracker(store_uri, warn=lambda m: None)
    real = None

    def broken(*a, **k):
        raise sqlite3.OperationalError("database is locked")

    with flaky.run(
        "train-gear-insert-s0",
        "t-resilience",
        params={"opt": {"lr": 3e-4}, "seed": 0},
        tags={T.STEP: "train"},
    ) as run:
        for i in range(100):
            run.log_metrics({"loss": 1.0 / (i + 1)}, step=i)
        run.flush()  # 100 logged for real
        real = flaky.client()
        monkeypatch.setattr(real, "log_batch", broken)
        for i in range(100, 250):
            run.log_metrics({"loss": 1.0 / (i + 1)}, step=i)
        run.flush()  # fails -> the handle switches to a pending record of this run
        assert run.pending_path is not None and run.run_id is not None
        ckpt = tmp_path / "ckpt"
        ckpt.mkdir()
        (ckpt / "weights.pt").write_bytes(b"w")
        (tmp_path / "loss.png").write_bytes(b"png")
        run.log_artifact(ckpt, subdir="checkpoint")
        run.log_artifact(tmp_path / "loss.png", subdir="plots")
        run.log_dict({"lr": 3e-4}, "config")
        run.log_dataset(tmp_path / "demos.zarr", "abc123", "demos")
        run.log_output("model", ckpt)
    monkeypatch.undo()
    assert client.get_run(run.run_id).info.status == "RUNNING"  # as the store last saw it
    rec = json.loads(run.pending_path.read_text())
    assert rec["run_id"] == run.run_id and len(rec["metrics"]) == 150
    (row,) = sync_pending(tracker)
    assert row["run_id"] == run.run_id
    _check_synced(client, run.run_id, tmp_path)


def test_sync_is_idempotent_and_keeps_parents_first(workspace, tracker, client, tmp_path):
    down = MlflowTracker(UNREACHABLE, warn=lambda m: None)
    with down.parent("study", "t-resilience", tags={T.STEP: "ablate"}) as parent:
        _log_a_step(down, tmp_path, parent=parent.ref)
    assert parent.ref.pending_id and parent.ref.run_id is None
    recs = sorted(tracker.pending_dir.glob("*.json"))
    backup = tmp_path / "backup"
    backup.mkdir()
    for p in recs:
        shutil.copy(p, backup / p.name)
    rows = sync_pending(tracker)
    assert [r["name"] for r in rows] == ["study", "train-gear-insert-s0"]
    child = client.get_run(rows[1]["run_id"])
    assert child.data.tags[T.MLFLOW_PARENT_RUN_ID] == rows[0]["run_id"]
    assert child.data.tags[T.PARENT_STEP] == "ablate"
    # a crash between logging and deleting leaves the records: syncing again adds nothing
    for p in backup.iterdir():
        shutil.copy(p, tracker.pending_dir / p.name)
    again = sync_pending(tracker)
    assert {r["status"] for r in again} == {"already-logged"}
    assert len(tracker.find_runs("t-resilience")) == 2
    assert len(client.get_metric_history(rows[1]["run_id"], "loss")) == 250


def test_crashed_process_record_is_logged_killed(tracker, client, tmp_path):
    rec = PendingRecord.create(
        tracker.pending_dir,
        tracking_uri=UNREACHABLE,
        reason="test",
        experiment="t-resilience",
        name="crashed",
        params={"a": "1"},
    )
    rec.data["pid"] = 2**22 + 12345  # no such process
    rec.add_metrics([("loss", 0.5, 1, 0)])
    rec.save()
    (row,) = sync_pending(tracker)
    r = client.get_run(row["run_id"])
    # as a live run whose process is gone: KILLED (see end_orphaned_runs)
    assert r.info.status == "KILLED" and "ended without closing the run" in r.data.tags[T.ERROR]
    # a record its (live) process is still writing is left alone
    live = PendingRecord.create(
        tracker.pending_dir,
        tracking_uri=UNREACHABLE,
        reason="test",
        experiment="t-resilience",
        name="live",
    )
    (row,) = sync_pending(tracker)
    assert row["status"] == "skipped" and live.path.exists()


def test_sync_while_still_unavailable_deletes_nothing(tmp_path):
    down = MlflowTracker(UNREACHABLE, pending_dir=tmp_path / "p", warn=lambda m: None)
    with down.run("x", "e"):
        pass
    with pytest.raises(TrackingUnavailableError, match="unavailable"):
        sync_pending(down)
    assert len(list((tmp_path / "p").glob("*.json"))) == 1
