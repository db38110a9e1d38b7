"""``crdagger runs list|show|compare|sync|pending`` and ``crdagger ui`` with typer's CliRunner."""

from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path

import pytest
from textutil import plain
from typer.testing import CliRunner

from crdagger.cli.main import app
from crdagger.tracking import MlflowTracker
from crdagger.tracking import tags as T

runner = CliRunner()
UNREACHABLE = "http://127.0.0.1:9"


def _ok(args: list[str]):
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    return r


def _err(args: list[str], *needles: str):
    r = runner.invoke(app, args)
    assert r.exit_code != 0, r.output
    for n in needles:
        assert n in plain(r.output), (n, r.output)
    assert "Traceback" not in r.output
    return r


@pytest.fixture(autouse=True)
def wide_console(monkeypatch):
    """Rich sizes tables to the terminal (80 columns under CliRunner): room for full run ids."""
    from crdagger.cli.common import console

    monkeypatch.setattr(console, "width", 220)


@pytest.fixture
def pipeline(workspace: Path) -> dict[str, str]:
    """A tiny pipeline: collect -> train -> eval x2, children of one parent run."""
    tr = MlflowTracker()
    store, ckpt = workspace / "data" / "demos-1.zarr", workspace / "data" / "base-1"
    store.mkdir()
    ckpt.mkdir()
    (ckpt / "weights.pt").write_bytes(b"w")
    ids = {}
    with tr.parent("pipeline-gear-insert", "gear-insert", tags={T.STEP: "pipeline"}) as p:
        ids["pipeline"] = p.run_id
        with tr.run(
            "collect", "gear-insert", params={"episodes": 30}, tags={T.STEP: "collect"}, parent=p
        ) as r:
            r.log_output("dataset", store, digest="d1")
            ids["collect"] = r.run_id
        with tr.run(
            "train",
            "gear-insert",
            params={"opt": {"lr": 3e-4}, "batch": 128},
            tags={T.STEP: "train"},
            parent=p,
        ) as r:
            r.log_dataset(store, "d1", "demos", context="training")
            for i in range(10):
                r.log_metrics({"loss": 1.0 / (i + 1)}, step=i)
            r.log_output("model", ckpt)
            r.log_artifact(ckpt / "weights.pt", subdir="checkpoint")
            ids["train"] = r.run_id
        for seed, rate in ((0, 0.25), (1, 0.75)):
            with tr.run(
                f"eval-s{seed}",
                "gear-insert",
                params={"seed": seed, "episodes": 20},
                tags={T.STEP: "eval"},
                parent=p,
            ) as r:
                r.use_model(ckpt, producer_run_id=ids["train"])
                r.log_metrics({"success_rate": rate, "stage1_success": rate + 0.1})
                ids[f"eval{seed}"] = r.run_id
    return ids


def test_list(pipeline):
    d = json.loads(_ok(["runs", "list", "--json"]).stdout)
    assert [r["name"] for r in d["runs"]][-1] == "pipeline-gear-insert"
    assert len(d["runs"]) == 5 and d["pending"] == []
    by_name = {r["name"]: r for r in d["runs"]}
    assert by_name["train"]["params"] == {"opt.lr": "0.0003", "batch": "128"}
    assert by_name["eval-s1"]["metrics"]["success_rate"] == 0.75
    assert by_name["train"]["parent_run_id"] == pipeline["pipeline"]
    assert by_name["train"]["status"] == "FINISHED" and by_name["train"]["step"] == "train"
    assert len(json.loads(_ok(["runs", "list", "--limit", "2", "--json"]).stdout)["runs"]) == 2
    out = _ok(["runs", "list"]).output
    assert pipeline["train"] in out and "eval-s1" in out and "success_rate=0.75" in out
    _err(["runs", "list", "--experiment", "nope"], "no experiment 'nope'", "gear-insert")


def test_show_with_lineage(pipeline):
    d = json.loads(_ok(["runs", "show", pipeline["train"], "--json"]).stdout)
    assert d["params"]["opt.lr"] == "0.0003" and d["metrics"]["loss"] == pytest.approx(0.1)
    assert d["artifacts"] == [{"path": "checkpoint/weights.pt", "bytes": 1}]
    lin = d["lineage"]
    assert lin["parent"] == {"run_id": pipeline["pipeline"], "name": "pipeline-gear-insert"}
    (ds,) = lin["datasets"]
    assert ds["name"] == "demos" and ds["context"] == "training" and ds["digest"] == "d1"
    assert ds["produced_by"] == {"run_id": pipeline["collect"], "name": "collect"}
    assert lin["model"]["output"].endswith("base-1")
    assert {u["name"] for u in lin["model_used_by"]} == {"eval-s0", "eval-s1"}
    ev = json.loads(_ok(["runs", "show", "eval-s0", "--json"]).stdout)  # by unique name
    assert ev["lineage"]["model"]["input_run"] == pipeline["train"]
    parent = json.loads(_ok(["runs", "show", pipeline["pipeline"], "--json"]).stdout)
    assert len(parent["lineage"]["children"]) == 4
    out = _ok(["runs", "show", pipeline["train"]]).output
    assert "dataset (training): demos" in out and "<- run collect" in out and "used by" in out
    _err(["runs", "show", "0123456789abcdef"], "no run '0123456789abcdef'", "crdagger runs list")


def test_compare(pipeline):
    d = json.loads(_ok(["runs", "compare", pipeline["eval0"], pipeline["eval1"], "--json"]).stdout)
    assert d["params"] == {"seed": {pipeline["eval0"]: "0", pipeline["eval1"]: "1"}}
    assert d["same_params"] == {"episodes": "20"}
    assert d["metrics"]["success_rate"] == {pipeline["eval0"]: 0.25, pipeline["eval1"]: 0.75}
    d = json.loads(
        _ok(["runs", "compare", "eval-s0", "eval-s1", "--metric", "success_rate", "--json"]).stdout
    )
    assert list(d["metrics"]) == ["success_rate"]
    out = _ok(["runs", "compare", "eval-s0", "eval-s1"]).output
    assert "metric: success_rate" in out and "0.75" in out and "param: seed" in out
    _err(
        ["runs", "compare", "eval-s0", "eval-s1", "--metric", "nope"],
        "no metric 'nope'",
        "success_rate",
    )
    _err(["runs", "compare", "eval-s0", "missing-run"], "no run 'missing-run'")


def test_no_runs_yet(tmp_path, monkeypatch):
    monkeypatch.setenv("CRDAGGER_HOME", str(tmp_path))
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    out = _ok(["runs", "list"]).output
    assert "no runs yet" in out and "crdagger pipeline --quick" in out
    assert json.loads(_ok(["runs", "list", "--json"]).stdout)["runs"] == []
    _err(["runs", "show", "abc"], "no runs yet", "crdagger pipeline --quick")
    assert not (tmp_path / "data" / "mlflow.db").exists()  # reading never creates the store


def test_unreachable_server_then_sync(workspace, monkeypatch):
    monkeypatch.setenv("MLFLOW_TRACKING_URI", UNREACHABLE)
    with MlflowTracker(warn=lambda m: None).run("train", "gear-insert", params={"a": 1}) as r:
        r.log_metrics({"loss": 0.5})
    _err(["runs", "list"], f"tracking store {UNREACHABLE} is unavailable", "connection refused")
    _err(["runs", "sync"], "unavailable", "nothing was deleted")
    (p,) = json.loads(_ok(["runs", "pending", "--json"]).stdout)
    assert p["name"] == "train" and p["metrics"] == 1 and "connection refused" in p["reason"]
    monkeypatch.delenv("MLFLOW_TRACKING_URI")  # back to the workspace store
    d = json.loads(_ok(["runs", "sync", "--json"]).stdout)
    (row,) = d["records"]
    assert row["status"] == "logged" and d["tracking_uri"].endswith("mlflow.db")
    shown = json.loads(_ok(["runs", "show", row["run_id"], "--json"]).stdout)
    assert shown["metrics"] == {"loss": 0.5} and shown["params"] == {"a": "1"}
    assert "nothing to sync" in _ok(["runs", "sync"]).output


def test_ui_dry_run(workspace, monkeypatch):
    d = json.loads(_ok(["ui", "--port", "5123", "--dry-run", "--json"]).stdout)
    cmd = d["command"]
    assert cmd[:4] == [sys.executable, "-m", "mlflow", "server"]
    assert cmd[cmd.index("--host") + 1] == "127.0.0.1" and cmd[cmd.index("--port") + 1] == "5123"
    assert (
        cmd[cmd.index("--backend-store-uri") + 1] == f"sqlite:///{workspace / 'data' / 'mlflow.db'}"
    )
    assert d["url"] == "http://127.0.0.1:5123"
    assert shlex.split(_ok(["ui", "--dry-run"]).stdout.strip()) == [*cmd[:-1], "5000"]
    _err(["ui", "--port", "0", "--dry-run"], "port must be in 1..65535")
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://tracking.example:5000")
    _err(["ui", "--dry-run"], "is a tracking server", "open it in a browser")
