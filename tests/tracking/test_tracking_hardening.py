"""What concurrency, kills and bad files did to tracking (issue 16), on real stores and processes.

* Two commands creating a fresh workspace's sqlite store at once: both runs land in the store.
* A store whose setup fails for any reason: the run is kept as a pending record, the command goes on.
* SIGTERM ends a run KILLED; a run left RUNNING by a killed process is marked KILLED later.
* A corrupt pending record is reported by name and kept.
"""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from crdagger.tracking import MlflowTracker

# A process that prepares everything slow (imports), waits at a barrier file, then opens a run on
# the workspace's default store: two of them hit a fresh store's creation at the same moment.
_RACER = """
import json, sys, time
from pathlib import Path
from crdagger.tracking import MlflowTracker
from crdagger.tracking.mlflow_tracker import import_mlflow
import_mlflow()
import mlflow.store.tracking.sqlalchemy_store
ws, me = Path(sys.argv[1]), sys.argv[2]
(ws / f"ready-{me}").touch()
while not (ws / "go").exists():
    time.sleep(0.002)
with MlflowTracker().run(f"collect-{me}", "gear-insert") as run:
    run.log_metrics({"x": 1.0})
print(json.dumps({"run_id": run.run_id, "pending": str(run.pending_path or "")}))
"""


def _env(home: Path) -> dict[str, str]:
    env = {
        k: v for k, v in os.environ.items() if k not in ("MLFLOW_TRACKING_URI", "CRDAGGER_NO_TRACK")
    }
    return {**env, "CRDAGGER_HOME": str(home), "MLFLOW_DISABLE_TELEMETRY": "true"}


def _race(home: Path) -> list[dict]:
    home.mkdir()
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", _RACER, str(home), me],
            env=_env(home),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for me in ("a", "b")
    ]
    deadline = time.monotonic() + 120
    while not all((home / f"ready-{me}").exists() for me in ("a", "b")):
        assert time.monotonic() < deadline and all(p.poll() is None for p in procs)
        time.sleep(0.01)
    (home / "go").touch()
    out = []
    for p in procs:
        stdout, stderr = p.communicate(timeout=120)
        assert p.returncode == 0, stderr
        out.append({**json.loads(stdout.strip().splitlines()[-1]), "stderr": stderr})
    return out


@pytest.mark.parametrize("attempt", range(2))
def test_two_processes_creating_a_fresh_store_both_log_live(tmp_path, attempt):
    home = tmp_path / f"ws{attempt}"
    a, b = _race(home)
    assert a["run_id"] and b["run_id"], (a["stderr"], b["stderr"])  # neither fell back
    assert not a["pending"] and not b["pending"]
    con = sqlite3.connect(home / "data" / "mlflow.db")
    names = sorted(n for (n,) in con.execute("select name from runs where status = 'FINISHED'"))
    con.close()
    assert names == ["collect-a", "collect-b"]


def _broken_store(path: Path) -> str:
    """A store whose creation fails inside MLflow's migrations (alembic ``CommandError``), the
    error the concurrent creation left behind: ``alembic_version`` holds two rows."""
    path.parent.mkdir(parents=True, exist_ok=True)
    con = sqlite3.connect(path)
    con.execute("create table alembic_version (version_num varchar(32) not null)")
    con.executemany("insert into alembic_version values (?)", [("451aebb31d03",)] * 2)
    con.commit()
    con.close()
    return f"sqlite:///{path}"


def test_a_store_that_fails_to_set_up_keeps_the_run_pending(tmp_path):
    warnings: list[str] = []
    tr = MlflowTracker(
        _broken_store(tmp_path / "mlflow.db"),
        pending_dir=tmp_path / "pending",
        warn=warnings.append,
    )
    with tr.run("collect-expert", "gear-insert", params={"episodes": 1}) as run:
        run.log_metrics({"collect.success": 1.0})
    assert run.run_id is None and run.pending_path.is_file()
    rec = json.loads(run.pending_path.read_text())
    assert rec["status"] == "FINISHED" and rec["params"] == {"episodes": "1"}
    (msg,) = warnings
    assert "CommandError" in msg and "Nothing is lost" in msg and str(run.pending_path) in msg
    with pytest.raises(Exception, match="CommandError"):  # a reading command still says why
        MlflowTracker(str(tr.uri), on_unavailable="raise").client()


def test_collect_on_a_store_that_fails_to_set_up_keeps_store_and_run(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from crdagger.cli.main import app

    monkeypatch.setenv("CRDAGGER_HOME", str(tmp_path))
    monkeypatch.delenv("CRDAGGER_NO_TRACK", raising=False)
    _broken_store(tmp_path / "data" / "mlflow.db")
    out = tmp_path / "a.zarr"
    r = CliRunner().invoke(
        app, ["collect", "--mode", "expert", "--episodes", "1", "--out", str(out), "--json"]
    )
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["episodes"] == 1 and (out / "zarr.json").is_file()
    (rec,) = [
        json.loads(p.read_text()) for p in (tmp_path / "data" / "pending-runs").glob("*.json")
    ]
    assert rec["status"] == "FINISHED" and rec["tags"]["crdagger.step"] == "collect"


# A process that opens a run on the given store, says so, and waits to be killed.
_SLEEPER = """
import sys, time
from crdagger.tracking import MlflowTracker
with MlflowTracker(sys.argv[1]).run("train-slow", "gear-insert") as run:
    print(run.run_id, flush=True)
    time.sleep(120)
"""


def _start_sleeper(store_uri: str, home: Path) -> tuple[subprocess.Popen, str]:
    p = subprocess.Popen(
        [sys.executable, "-c", _SLEEPER, store_uri],
        env=_env(home),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    run_id = p.stdout.readline().strip()
    assert run_id, p.communicate(timeout=30)[1]
    return p, run_id


def test_sigterm_ends_the_run_killed(workspace, store_uri, client):
    p, run_id = _start_sleeper(store_uri, workspace)
    p.send_signal(signal.SIGTERM)
    p.communicate(timeout=60)
    assert p.returncode != 0
    r = client.get_run(run_id)
    assert r.info.status == "KILLED" and "SIGTERM" in r.data.tags["crdagger.error"]
    assert r.info.end_time is not None


def test_a_run_left_running_by_a_killed_process_is_marked_killed_on_next_use(
    workspace, store_uri, client
):
    p, dead = _start_sleeper(store_uri, workspace)
    assert client.get_run(dead).data.tags["crdagger.pid"] == str(p.pid)
    p.kill()  # SIGKILL: nothing in the process runs
    p.communicate(timeout=60)
    assert client.get_run(dead).info.status == "RUNNING"
    with MlflowTracker(store_uri).run("alive", "gear-insert") as live:  # this process: alive
        MlflowTracker(store_uri).client()  # the next command opening the store
        assert client.get_run(live.run_id).info.status == "RUNNING"
    r = client.get_run(dead)
    assert r.info.status == "KILLED" and r.info.end_time is not None
    assert f"pid {p.pid}" in r.data.tags["crdagger.error"]


def test_a_corrupt_pending_record_is_named_and_kept(workspace):
    from typer.testing import CliRunner

    from crdagger.cli.main import app

    pending = workspace / "data" / "pending-runs"
    pending.mkdir()
    bad = pending / "0123abcd.json"
    bad.write_text('{"schema": 1, "id": "0123abcd", "name": ')  # cut off mid-write
    runner = CliRunner()
    r = runner.invoke(app, ["runs", "sync"])
    text = " ".join(r.output.split())
    assert r.exit_code == 1 and str(bad) in text and "not valid JSON" in text, r.output
    assert bad.is_file()
    r = runner.invoke(app, ["runs", "pending"])
    assert r.exit_code == 0 and str(bad) in " ".join(r.output.split())
    r = runner.invoke(app, ["runs", "list"])
    assert r.exit_code == 0 and "1 unreadable" in " ".join(r.output.split()), r.output
