"""``--executor ray`` on a local Ray cluster gives the same study as the local executor: the same
success per arm and seed, and the same MLflow child runs (names, params, tags, metrics) in the
workspace's real sqlite store. Skipped only where Ray is not installed (the ``ray`` extra)."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest

pytest.importorskip("ray", reason="Ray is not installed: pip install -e '.[ray]'")

from crdagger.studies.ablate import run_ablation  # noqa: E402
from crdagger.studies.specs import AblationConfig  # noqa: E402
from crdagger.tracking import get_tracker  # noqa: E402
from crdagger.tracking import tags as T  # noqa: E402

# the smallest study with a dependency chain (labels -> residual) and a matched base arm; a fixed
# look-ahead skips its estimation
TINY = {
    "study": "sampling",
    "variants": ["post-onset"],
    "task": "gear-insert",
    "eval_episodes": 1,
    "episode_s": 2.0,
    "residual_epochs": 1,
    "max_steps": 2,
    "batch_size": 32,
    "strategy": "zero-label",
    "lookahead_ms": 50.0,
}
TIMING = ("wall_s", "steps_per_s")  # metrics ending in these differ from run to run


def child_runs(db: Path, res) -> dict[str, dict]:
    """Each child run of ``res``'s parent by name: status, params, tags, latest metrics; the
    study's own directory (a new one per run) written as <study>."""
    con = sqlite3.connect(db)
    try:
        rows = con.execute(
            "select r.run_uuid, r.name, r.status from runs r join tags t on t.run_uuid = r.run_uuid "
            "where t.key = 'mlflow.parentRunId' and t.value = ?",
            (res.parent_run_id,),
        ).fetchall()

        def table(sql, rid):
            return {
                k: v.replace(str(res.directory), "<study>") if isinstance(v, str) else v
                for k, v in con.execute(sql, (rid,))
            }

        out = {}
        for rid, name, status in rows:
            tags = table("select key, value from tags where run_uuid = ?", rid)
            tags.pop("mlflow.parentRunId")
            tags.pop(T.PID, None)  # the process that ran it differs by design
            # a written store's digest covers its episodes' metadata, which names the models of
            # the study's own directory (the residual evaluated), so it differs by design too
            tags.pop(T.OUTPUT_DATASET_DIGEST, None)
            metrics = table("select key, value from latest_metrics where run_uuid = ?", rid)
            out[name] = {
                "status": status,
                "params": table("select key, value from params where run_uuid = ?", rid),
                "tags": tags,
                "metrics": {k: (None if k.endswith(TIMING) else v) for k, v in metrics.items()},
            }
    finally:
        con.close()
    return out


def test_ray_executor_gives_the_local_executors_study(home):
    local = run_ablation(AblationConfig(**TINY, executor="local"), get_tracker())
    ray = run_ablation(AblationConfig(**TINY, executor="ray", workers=2), get_tracker())
    assert not local.failed and not ray.failed, (local.failed, ray.failed)

    cols = ["arm", "seed", "stage", "successes", "n"]
    assert ray.per_seed[cols].to_dict("records") == local.per_seed[cols].to_dict("records")
    assert list(ray.per_seed["arm"].unique()) == ["base", "post-onset"]

    db = home / "data" / "mlflow.db"
    runs_local, runs_ray = child_runs(db, local), child_runs(db, ray)
    assert set(runs_ray) == {"labels-zero-label", "base-s0", "post-onset-s0"}
    for name, run in runs_ray.items():
        for part in ("status", "params", "tags", "metrics"):
            assert run[part] == runs_local[name][part], (name, part)
    assert all(r["status"] == "FINISHED" for r in runs_ray.values())
    # the residual trained on the same samples to the same loss in a Ray worker
    assert runs_ray["post-onset-s0"]["metrics"]["train.best_val_loss"] is not None


def test_ray_address_joins_a_running_cluster_and_leaves_it_running(home):
    # a cluster started apart from the driver (`ray start --head`, as on a real cluster's head
    # node); the executor only connects to it and disconnects at the end
    import os
    import shutil
    import socket
    import subprocess
    import sys
    import tempfile
    import time

    import ray

    from crdagger.studies.executors import RayExecutor

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    address = f"127.0.0.1:{port}"
    # the head's own temp dir (short: Ray's socket paths), so its ray_current_cluster record
    # never reaches another test
    tmp = tempfile.mkdtemp(prefix="ray", dir="/tmp")
    head = subprocess.Popen(
        [
            shutil.which("ray", path=os.path.dirname(sys.executable)),
            "start",
            "--head",
            "--block",
            "--node-ip-address=127.0.0.1",
            f"--port={port}",
            "--num-cpus=2",
            "--include-dashboard=false",
            "--disable-usage-stats",
            f"--temp-dir={tmp}",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        # up once `ray start` has recorded its address (bounded: a head that cannot start fails)
        deadline = time.monotonic() + 120
        while not os.path.exists(os.path.join(tmp, "ray_current_cluster")):
            assert head.poll() is None and time.monotonic() < deadline, "ray start failed"
            time.sleep(0.2)
        ex = RayExecutor(2, address=address)
        try:
            handle = ex.submit(os.getenv, "CRDAGGER_HOME")
            assert ex.wait_one() == (handle, True, str(home))  # the driver's workspace
            assert ray.get_runtime_context().gcs_address == address
        finally:
            ex.close()
        assert not ray.is_initialized() and head.poll() is None  # disconnected, cluster up
    finally:
        head.terminate()  # --block: the head stops its own Ray processes
        head.wait(60)
        shutil.rmtree(tmp, ignore_errors=True)


def test_cli_ray_address_needs_the_ray_executor(tmp_path):
    from typer.testing import CliRunner

    from crdagger.cli.main import app

    r = CliRunner().invoke(
        app,
        [
            "ablate",
            "sampling",
            "--executor",
            "local",
            "--ray-address",
            "127.0.0.1:6379",
            "--no-track",
        ],
    )
    assert r.exit_code == 2, r.output
    assert "--ray-address needs --executor ray" in " ".join(r.output.split())


def test_a_stale_ray_start_record_does_not_stop_a_local_ray(home, monkeypatch):
    # `ray start` records its cluster in <ray temp>/ray_current_cluster and a head that died
    # leaves the record behind; ray.init() without an address connects to it (and refuses
    # num_cpus), so the executor asks for a local Ray explicitly
    import os
    import shutil
    import tempfile

    from crdagger.studies.executors import RayExecutor

    tmp = tempfile.mkdtemp(prefix="ray", dir="/tmp")  # Ray's socket paths must stay short
    try:
        os.mkdir(os.path.join(tmp, "ray"))  # Ray's temp dir: $RAY_TMPDIR/ray
        with open(os.path.join(tmp, "ray", "ray_current_cluster"), "w") as f:
            f.write("127.0.0.1:1")
        monkeypatch.setenv("RAY_TMPDIR", tmp)
        monkeypatch.delenv("RAY_ADDRESS", raising=False)
        ex = RayExecutor(1)
        try:
            handle = ex.submit(os.getenv, "CRDAGGER_HOME")
            assert ex.wait_one() == (handle, True, str(home))
        finally:
            ex.close()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def test_a_spec_names_its_cluster_and_resume_ignores_it(tmp_path):
    from crdagger.studies.specs import SpecError, load_spec

    p = tmp_path / "s.toml"
    p.write_text('study = "sampling"\nexecutor = "ray"\nray_address = "127.0.0.1:6379"\n')
    cfg = load_spec(p)
    assert cfg.ray_address == "127.0.0.1:6379" and "ray_address" not in cfg.identity()
    p.write_text('study = "sampling"\nray_address = "127.0.0.1:6379"\n')
    with pytest.raises(SpecError, match='ray_address needs executor = "ray"'):
        load_spec(p)
