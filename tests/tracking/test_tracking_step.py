"""The one tracked-step module: the names a step logs, on a real MLflow store and real results."""

from __future__ import annotations

import math

import pytest

from crdagger.evaluation.evaluate import EvalResult
from crdagger.runtime.collect import CollectSummary
from crdagger.tracking import tags as T
from crdagger.tracking.step import (
    log_collect,
    log_eval,
    metric_names,
    open_step,
    read_stores,
    summary_metrics,
    wrote_store,
)

STAGES = ("aligned_over_axis", "started_on_axis", "fully_seated")


def _results(*reached: int) -> list[dict[str, bool]]:
    """Per episode, how many stages it reached."""
    return [{s: i < k for i, s in enumerate(STAGES)} for k in reached]


def test_collect_and_eval_use_one_vocabulary(tracker, client):
    summary = CollectSummary(STAGES, _results(3, 1, 0, 3), corrections=[2, 0, 1, 0], wall_s=4.0)
    arms = [
        EvalResult("base+residual", STAGES, _results(3, 3), [0, 1], wall_s=2.0),
        EvalResult("base", STAGES, _results(3, 0), [0, 1], wall_s=1.0),
    ]
    with open_step(tracker, "collect", "gear-insert", params={"episodes": 4}) as run:
        log_collect(run, summary)
    with open_step(tracker, "eval", "gear-insert", name="eval-base-gear-insert") as ev:
        log_eval(ev, arms)
    r = client.get_run(run.run_id)
    assert r.info.run_name == "collect-gear-insert"
    assert r.data.tags[T.STEP] == "collect" and r.data.tags[T.TASK] == "gear-insert"
    assert r.data.metrics == {
        "collect.success": 0.5,
        "collect.aligned_over_axis": 0.75,
        "collect.started_on_axis": 0.5,
        "collect.fully_seated": 0.5,
        "collect.episodes": 4.0,
        "collect.corrections": 3.0,
        "collect.rollouts_observed": 0.0,
        "collect.wall_s": 4.0,
    }
    m = client.get_run(ev.run_id).data.metrics
    assert m["eval.success"] == 1.0 and m["eval.fully_seated"] == 1.0 and m["eval.episodes"] == 2
    assert m["eval.base_arm.success"] == 0.5 and m["eval.base_arm.aligned_over_axis"] == 0.5
    arts = {a.path for a in client.list_artifacts(ev.run_id)}
    assert arts == {"stagewise-policy.csv", "stagewise-base_arm.csv"}


def test_a_written_store_and_a_read_store_are_one_mlflow_dataset(tracker, client, tmp_path):
    from crdagger.data.store import EpisodeStore

    path = tmp_path / "demos-1.zarr"
    EpisodeStore.create(path, task="gear-insert")
    with open_step(tracker, "collect", "gear-insert") as made:
        wrote_store(made, path)
    with open_step(tracker, "train", "gear-insert") as used:
        read_stores(used, [path])
    (out,) = client.get_run(made.run_id).inputs.dataset_inputs
    (inp,) = client.get_run(used.run_id).inputs.dataset_inputs
    assert {t.key: t.value for t in out.tags}[T.DATASET_CONTEXT] == "output"
    assert {t.key: t.value for t in inp.tags}[T.DATASET_CONTEXT] == "training"
    assert (out.dataset.name, out.dataset.digest) == (inp.dataset.name, inp.dataset.digest)
    assert out.dataset.name == "demos-1.zarr"
    tags = client.get_run(made.run_id).data.tags
    assert tags[T.OUTPUT_DATASET] == str(path) and tags[T.OUTPUT_DATASET_DIGEST].startswith(
        "sha256:"
    )


def test_names_and_refusals():
    assert metric_names("eval", {"success": None}, arm="base_arm") == {
        "eval.base_arm.success": pytest.approx(math.nan, nan_ok=True)
    }
    with pytest.raises(ValueError, match="unknown phase"):
        metric_names("evaluate", {"success": 1})
    assert summary_metrics({"a": {"b": [1, 2]}, "ok": True, "s": "x"}, "report.") == {
        "report.a.b.0": 1.0,
        "report.a.b.1": 2.0,
    }
    with pytest.raises(ValueError, match="collide"):
        log_collect(None, CollectSummary(("reach", "success"), _results()))
