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
TIMING = "wall_s"  # metrics ending in it differ from run to run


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
