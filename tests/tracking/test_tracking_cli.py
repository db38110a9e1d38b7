"""``crdagger runs list|show|compare|sync|pending`` and ``crdagger ui`` with typer's CliRunner."""

from __future__ import annotations

import json
import os
import shlex
import subprocess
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
    assert pipeline["train"][:8] in out and pipeline["train"] not in out  # short ids
    assert "eval-s1" in out and "75% success" in out  # success_rate: a name from before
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


def _list_at(columns: int, home: Path, *args: str) -> str:
    """``crdagger runs list`` (or ``runs ARGS``) as a terminal of ``columns`` shows it."""
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"}
    r = subprocess.run(
        [sys.executable, "-m", "crdagger.cli.main", "runs", *(args or ["list"])],
        env={**env, "COLUMNS": str(columns), "CRDAGGER_HOME": str(home)},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    return r.stdout


@pytest.mark.parametrize("columns", [80, 120])
def test_list_fits_the_terminal_with_short_ids(workspace, columns):
    tr = MlflowTracker()
    ids = {}
    for name, status, metrics in (
        ("train-compliant-residual-gear-insert", None, {"train.best_val_loss": 0.01234}),
        ("collect-expert-book-flip", None, {"collect.success": 1.0}),
        ("eval-base-gear-insert", None, {"eval.success": 0.45}),
        ("ablate-main-comparison-gear-insert", "boom", {}),
    ):
        try:
            with tr.run(name, "gear-insert", tags={T.STEP: name.split("-")[0]}) as r:
                ids[name] = r.run_id
                r.log_metrics(metrics)
                if status:
                    raise RuntimeError(status)
        except RuntimeError:
            pass
    out = _list_at(columns, workspace)
    title, *table = out.splitlines()  # the title names the store's path: as long as it is
    assert "…" not in out and title.startswith("runs in sqlite:///")
    assert max(len(line.rstrip()) for line in table) <= columns
    for name, rid in ids.items():
        (line,) = [ln for ln in out.splitlines() if rid[:8] in ln]  # one line per run
        assert name in line and rid not in line  # the short id, the whole name
    assert "val 0.0123" in out and "100% success" in out and "45% success" in out
    assert "FAILED" in out and "FINISHED" in out
    shown = _list_at(columns, workspace, "show", ids["collect-expert-book-flip"][:8])
    assert "…" not in shown and "collect.success" in shown


def test_show_and_compare_take_short_id_prefixes(pipeline, workspace):
    train, ev0, ev1 = pipeline["train"], pipeline["eval0"], pipeline["eval1"]
    d = json.loads(_ok(["runs", "show", train[:8], "--json"]).stdout)
    assert d["run_id"] == train
    d = json.loads(_ok(["runs", "compare", ev0[:8], ev1[:6], "--json"]).stdout)
    assert [r["run_id"] for r in d["runs"]] == [ev0, ev1]
    # 17 runs share a first character at least twice (16 hex digits)
    tr = MlflowTracker()
    for i in range(12):
        with tr.run(f"more-{i}", "gear-insert"):
            pass
    firsts = [
        r["run_id"][0]
        for r in json.loads(_ok(["runs", "list", "--limit", "50", "--json"]).stdout)["runs"]
    ]
    shared = next(c for c in firsts if firsts.count(c) > 1)
    r = runner.invoke(app, ["runs", "show", shared])
    text = " ".join(r.output.split())
    assert r.exit_code == 2 and f"run id prefix '{shared}' is ambiguous" in text
    assert "give more characters" in text
    _err(["runs", "show", "fffffff0"], "no run 'fffffff0'")


def test_list_reads_sqlite_as_mlflow_does_without_importing_it(pipeline, workspace):
    from crdagger.tracking import query

    uri = f"sqlite:///{workspace / 'data' / 'mlflow.db'}"
    for experiment, limit in ((None, 20), ("gear-insert", 3)):
        fast = query._list_sqlite(uri, workspace / "data" / "mlflow.db", experiment, limit)
        assert fast == query._list_client(uri, experiment, limit)
    code = (
        "import sys; from crdagger.tracking.query import list_runs; "
        "rows = list_runs(); assert len(rows) == 5, rows; "
        "assert 'mlflow' not in sys.modules, 'runs list imported mlflow'"
    )
    env = {**os.environ, "CRDAGGER_HOME": str(workspace)}
    env.pop("MLFLOW_TRACKING_URI", None)
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_list_marks_a_run_whose_process_is_gone_killed(workspace):
    tr = MlflowTracker()
    p = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    with tr.run("train-orphan", "gear-insert", tags={T.PID: p.pid}) as r:
        orphan = r.run_id
        p.kill()
        p.wait()
        d = json.loads(_ok(["runs", "list", "--json"]).stdout)
        assert {x["run_id"]: x["status"] for x in d["runs"]}[orphan] == "KILLED"
