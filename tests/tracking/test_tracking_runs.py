"""Runs round-trip through a real MLflow sqlite store: params, metrics, artifacts, datasets, lineage."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from crdagger.tracking import (
    MlflowTracker,
    NullTracker,
    RunNotFoundError,
    RunRef,
    default_tracking_uri,
    flatten_params,
    get_tracker,
    tracker_for,
)
from crdagger.tracking import tags as T


@dataclasses.dataclass
class Opt:
    lr: float = 3e-4
    betas: tuple = (0.9, 0.999)


@dataclasses.dataclass
class TrainConfig:
    task: str = "gear-insert"
    batch: int = 128
    opt: Opt = dataclasses.field(default_factory=Opt)
    out: Path = Path("/tmp/x")


def test_flatten_params_dotted_keys_and_limits():
    flat = flatten_params({"train": TrainConfig(), "seed": np.int64(3), "empty": {}, "w": None})
    assert flat == {
        "train.task": "gear-insert",
        "train.batch": "128",
        "train.opt.lr": "0.0003",
        "train.opt.betas": "[0.9, 0.999]",
        "train.out": "/tmp/x",
        "seed": "3",
        "empty": "{}",
        "w": "None",
    }
    long = flatten_params({"x": "a" * 10_000})["x"]
    assert len(long) == 6000 and long.endswith("[truncated]")
    with pytest.raises(TypeError, match="mapping or a dataclass"):
        flatten_params(5)


def test_default_uri_is_the_workspace_store_unless_env(workspace, monkeypatch):
    assert default_tracking_uri() == f"sqlite:///{workspace / 'data' / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://example:5000")
    assert default_tracking_uri() == "http://example:5000"
    assert MlflowTracker().uri == "http://example:5000"


def test_round_trip(tracker, client, tmp_path):
    ckpt = tmp_path / "model-1"
    ckpt.mkdir()
    (ckpt / "weights.pt").write_bytes(b"\0" * 100)
    (ckpt / "config.json").write_text("{}")
    store = tmp_path / "corrections-1.zarr"
    params = {"train": TrainConfig(), "seed": 0}
    with tracker.run(
        "train-gear-insert-s0",
        "t-roundtrip",
        params=params,
        tags={T.STEP: "train", T.TASK: "gear-insert"},
    ) as run:
        run.log_dataset(store, "sha256:" + "ab" * 32, "corrections", context="training")
        for i in range(1000):
            run.log_metrics({"loss": 1.0 / (i + 1), "lr": 3e-4}, step=i)
        run.log_metric("success_rate", 0.8)
        run.log_params({"extra": {"k": 1}})
        run.log_artifact(ckpt, subdir="checkpoint")
        run.log_artifact(ckpt / "config.json")
        run.log_dict({"a": [1, 2], "p": Path("/x")}, "configs/train")
        run.log_table(
            pd.DataFrame({"method": ["base", "residual"], "success": [0.2, 0.8]}), "summary"
        )
        run.log_output("model", ckpt)
        run_id = run.run_id
    r = client.get_run(run_id)
    assert r.info.status == "FINISHED" and r.info.run_name == "train-gear-insert-s0"
    assert r.data.params["train.opt.lr"] == "0.0003" and r.data.params["extra.k"] == "1"
    assert len(r.data.params) == len(flatten_params(params)) + 1
    assert r.data.tags[T.STEP] == "train" and r.data.tags[T.OUTPUT_MODEL] == str(ckpt.resolve())
    hist = client.get_metric_history(run_id, "loss")
    assert len(hist) == 1000 and sorted(m.step for m in hist) == list(range(1000))
    assert r.data.metrics["loss"] == pytest.approx(1e-3) and r.data.metrics["success_rate"] == 0.8
    arts = {a.path for a in client.list_artifacts(run_id)}
    assert arts == {"checkpoint", "config.json", "configs", "summary.csv"}
    assert {a.path for a in client.list_artifacts(run_id, "checkpoint/model-1")} == {
        "checkpoint/model-1/weights.pt",
        "checkpoint/model-1/config.json",
    }
    art_dir = Path(r.info.artifact_uri.removeprefix("file://"))
    assert art_dir.is_relative_to(tracker.pending_dir.parent / "mlartifacts")  # beside the store
    assert json.loads((art_dir / "configs" / "train.json").read_text()) == {"a": [1, 2], "p": "/x"}
    assert pd.read_csv(art_dir / "summary.csv")["success"].tolist() == [0.2, 0.8]
    (di,) = r.inputs.dataset_inputs
    assert di.dataset.name == "corrections" and di.dataset.digest == ("sha256:" + "ab" * 32)[:36]
    assert json.loads(di.dataset.source)["uri"] == str(store.resolve())
    itags = {t.key: t.value for t in di.tags}
    assert itags[T.DATASET_CONTEXT] == "training" and itags[T.DATASET_FULL_DIGEST].endswith(
        "ab" * 32
    )


def test_metrics_are_batched(tracker, client, monkeypatch):
    calls = []
    real = client.log_batch
    monkeypatch.setattr(
        client,
        "log_batch",
        lambda *a, **k: calls.append(len(k.get("metrics", []))) or real(*a, **k),
    )
    with tracker.run("batched", "t-batched") as run:
        calls.clear()
        for i in range(2500):
            run.log_metrics({"x": float(i)}, step=i)
    # 3 round trips for 2500 metrics, the last on close (the cost is a benchmark matter, not a
    # timed assertion: this machine's load makes wall-clock checks flaky).
    assert calls[:3] == [1000, 1000, 500]
    assert len(client.get_metric_history(run.run_id, "x")) == 2500


def test_failed_and_killed_runs(tracker, client):
    with pytest.raises(ValueError, match="bad gain"):
        with tracker.run("fails", "t-fail") as run:
            run.log_metrics({"loss": 1.0})
            raise ValueError("bad gain -5")
    r = client.get_run(run.run_id)
    assert r.info.status == "FAILED" and r.data.tags[T.ERROR] == "ValueError: bad gain -5"
    assert r.data.metrics["loss"] == 1.0  # the buffer was flushed before the run ended
    with pytest.raises(KeyboardInterrupt):
        with tracker.run("interrupted", "t-fail") as run2:
            raise KeyboardInterrupt
    assert client.get_run(run2.run_id).info.status == "KILLED"


def test_parent_children_resume(tracker, client):
    with tracker.parent(
        "ablate-sampling",
        "t-study",
        params={"seeds": [0, 1]},
        tags={T.STEP: "ablate", T.STUDY: "sampling"},
    ) as parent:
        ref = parent.ref
        assert isinstance(ref, RunRef) and ref.run_id == parent.run_id and ref.step == "ablate"
        for v in ("uniform", "post-onset"):
            with tracker_for(ref).run(
                f"{v}-s0", ref.experiment, tags={T.VARIANT: v}, parent=ref
            ) as c:
                c.log_metrics({"success_rate": 0.5})
    kids = tracker.children(ref)
    assert set(kids) == {"uniform-s0", "post-onset-s0"}
    assert tracker.children(ref, status="FINISHED") == kids
    for rid in kids.values():
        t = client.get_run(rid).data.tags
        assert t[T.MLFLOW_PARENT_RUN_ID] == ref.run_id and t[T.PARENT_STEP] == "ablate"
    assert client.get_run(ref.run_id).data.tags[T.ROLE] == "parent"
    # resume: reopen a finished child by id and log more
    with tracker.resume(kids["uniform-s0"]) as again:
        again.log_metrics({"extra": 2.0})
    r = client.get_run(kids["uniform-s0"])
    assert r.data.metrics == {"success_rate": 0.5, "extra": 2.0} and r.info.status == "FINISHED"
    with pytest.raises(RunNotFoundError, match="no run 'f00'"):
        with tracker.resume("f00"):
            pass


def test_tracker_and_ref_pickle(tracker):
    import pickle

    tracker.client()
    clone = pickle.loads(pickle.dumps(tracker))
    assert clone.uri == tracker.uri and clone._client_obj is None
    ref = RunRef(run_id="x", experiment="e", tracking_uri=tracker.uri)
    assert pickle.loads(pickle.dumps(ref)) == ref


def test_null_tracker_does_nothing_and_costs_nothing(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    tr = NullTracker()
    t = time.perf_counter()
    with tr.parent("p", "e", params={"a": 1}) as p:
        with tracker_for(p.ref).run("c", "e", parent=p) as run:
            for i in range(100_000):
                run.log_metrics({"loss": 1.0}, step=i)
            run.log_artifact(tmp_path / "does-not-matter")
            run.log_dataset("x.zarr", "d", "demos")
            run.set_tags({"a": 1})
    per_call_us = (time.perf_counter() - t) / 100_000 * 1e6
    assert per_call_us < 5  # ~0.2 µs here
    assert run.run_id is None and run.pending_path is None and p.ref.null
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(RuntimeError, match="propagates"):
        with tr.run("x", "e"):
            raise RuntimeError("propagates")
    assert isinstance(get_tracker(no_track=True), NullTracker)
    monkeypatch.setenv("CRDAGGER_NO_TRACK", "1")
    assert isinstance(get_tracker(), NullTracker)


def test_importing_tracking_and_null_runs_do_not_import_mlflow():
    code = (
        "import sys\n"
        "from crdagger.tracking import NullTracker, get_tracker, tags\n"
        "with NullTracker().run('a', 'e') as r: r.log_metrics({'x': 1})\n"
        "get_tracker()\n"
        "print('mlflow' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_telemetry_is_off_by_default_unless_the_user_set_it(monkeypatch):
    import os

    from crdagger.tracking.mlflow_tracker import import_mlflow

    monkeypatch.delenv("MLFLOW_DISABLE_TELEMETRY", raising=False)
    import_mlflow()
    assert os.environ["MLFLOW_DISABLE_TELEMETRY"] == "true"
    monkeypatch.setenv("MLFLOW_DISABLE_TELEMETRY", "false")
    import_mlflow()
    assert os.environ["MLFLOW_DISABLE_TELEMETRY"] == "false"
