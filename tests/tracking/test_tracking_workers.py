"""Concurrent child runs from worker processes lose nothing (real sqlite store, real processes)."""

from __future__ import annotations

import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor

import pytest
from _tracking_workers import N_METRICS, child_run

from crdagger.tracking import tags as T


@pytest.mark.parametrize(("start_method", "workers"), [("fork", 4), ("spawn", 3)])
def test_concurrent_children_lose_nothing(tracker, client, tmp_path, start_method, workers):
    jobs = [(v, s) for v in ("uniform", "post-onset") for s in range(workers)]  # 2x the workers
    with tracker.parent(
        f"study-{start_method}", f"t-workers-{start_method}", tags={T.STEP: "ablate"}
    ) as parent:
        ref = parent.ref
        ctx = mp.get_context(start_method)
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            ids = list(
                pool.map(
                    child_run, *zip(*[(ref, v, s, str(tmp_path)) for v, s in jobs], strict=True)
                )
            )
    assert len(set(ids)) == len(jobs) and None not in ids
    kids = tracker.children(ref, status="FINISHED")
    assert sorted(kids) == sorted(f"{v}-s{s}" for v, s in jobs)
    for (v, s), rid in zip(jobs, ids, strict=True):
        r = client.get_run(rid)
        assert r.data.params == {"variant": v, "seed": str(s)}
        assert r.data.tags[T.MLFLOW_PARENT_RUN_ID] == ref.run_id
        total = 0
        for key in ("loss", "success", "lr"):
            hist = client.get_metric_history(rid, key)
            assert sorted(m.step for m in hist) == list(range(N_METRICS // 3)), key
            total += len(hist)
        assert total == N_METRICS
        assert [a.path for a in client.list_artifacts(rid, "notes")] == [f"notes/{v}-{s}.txt"]
    assert not any(tracker.pending_dir.glob("*.json"))  # nothing fell back to pending
