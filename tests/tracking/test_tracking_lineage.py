"""Real commands and a real DAgger round log through the one step module: the vocabulary's names,
and lineage collect -> train -> eval that MLflow can follow (the same dataset on both ends)."""

from __future__ import annotations

import json
from pathlib import Path

from typer.testing import CliRunner

from crdagger.cli.main import app
from crdagger.tracking import MlflowTracker
from crdagger.tracking import tags as T

runner = CliRunner()


def _inputs(run) -> dict[str, tuple[str, str]]:
    """context -> (dataset name, digest) of a run's dataset inputs."""
    out = {}
    for di in run.inputs.dataset_inputs:
        ctx = {t.key: t.value for t in di.tags}[T.DATASET_CONTEXT]
        out[ctx] = (di.dataset.name, di.dataset.digest)
    return out


def test_collect_and_eval_commands(workspace, client):
    store = workspace / "a.zarr"
    r = runner.invoke(
        app, ["collect", "--mode", "expert", "--episodes", "1", "--out", str(store), "--json"]
    )
    assert r.exit_code == 0, r.output
    (run,) = MlflowTracker().find_runs("gear-insert", f"tags.`{T.STEP}` = 'collect'")
    m = run.data.metrics
    assert {"collect.success", "collect.fully_seated", "collect.episodes"} <= set(m)
    assert {"collect.episode_success", "collect.episode_corrections"} <= set(m)
    assert not {"success", "rate.fully_seated", "corrections"} & set(m)  # the old names
    assert _inputs(run) == {"output": ("a.zarr", run.data.tags[T.OUTPUT_DATASET_DIGEST][:36])}
    assert run.data.tags[T.PID] and run.data.tags[T.HOST]

    ev = workspace / "ev.zarr"
    args = ["eval", "--policy", "degraded-expert", "--episodes", "1", "--workers", "1"]
    r = runner.invoke(app, [*args, "--out", str(ev), "--json"])
    assert r.exit_code == 0, r.output
    (run,) = MlflowTracker().find_runs("gear-insert", f"tags.`{T.STEP}` = 'eval'")
    assert {"eval.success", "eval.fully_seated", "eval.wall_s"} <= set(run.data.metrics)
    assert run.data.tags[T.OUTPUT_DATASET] == str(ev) and "output" in _inputs(run)


def test_a_dagger_round_links_its_collection_to_its_training(workspace, tracker, client):
    import torch

    from crdagger import workspace as ws
    from crdagger.runtime.collect import CollectConfig, collect_to_store
    from crdagger.runtime.episode import RuntimeConfig
    from crdagger.sim.tasks import get_task
    from crdagger.studies.dagger import DaggerConfig, run_dagger
    from crdagger.training.fit import FitConfig
    from crdagger.training.methods import TrainRequest, train

    torch.set_num_threads(1)
    task = get_task("gear-insert")
    demos = ws.new_store_path(task.name, "demos")
    collect_to_store(task, CollectConfig(mode="expert", episodes=2), demos)
    base = ws.new_model_dir(task.name, "base")
    tiny_fit = FitConfig(epochs=1, max_steps=2, batch_size=32, warmup_steps=1)
    tiny = {"down_dims": (16, 32), "encoder_hidden": (32,), "embed_dim": 16}
    train(TrainRequest("base", task.name, (demos,), base, model=tiny, fit=tiny_fit))
    cfg = DaggerConfig(
        task=task.name,
        batch_size=2,
        fit=tiny_fit,
        options={"strategy": "zero-label"},
        runtime=RuntimeConfig(duration_s=2.0),
    )
    with tracker.parent("dagger-gear-insert", task.name, tags={T.STEP: "dagger"}) as parent:
        (rnd,) = run_dagger(cfg, Path(base), tracker, parent, tags={T.STUDY: "t"})
    kids = tracker.children(parent.ref)
    assert set(kids) == {"dagger-round0-collect", "dagger-round0-train"}
    col = client.get_run(kids["dagger-round0-collect"])
    fit = client.get_run(kids["dagger-round0-train"])
    assert (col.data.tags[T.STEP], fit.data.tags[T.STEP]) == ("collect", "train")
    assert col.data.tags[T.ROUND] == fit.data.tags[T.ROUND] == "0"
    assert col.data.tags[T.STUDY] == "t" and col.data.tags[T.PARENT_STEP] == "dagger"
    assert "collect.success" in col.data.metrics and "train.best_val_loss" in fit.data.metrics
    assert "train.val_loss" in fit.data.metrics  # the fit callback logs the curves
    assert _inputs(col)["output"] == _inputs(fit)["training"]  # one dataset in MLflow
    assert fit.data.tags[T.OUTPUT_MODEL] == str(rnd.model)
    assert json.loads(fit.data.params["data"]) == [str(rnd.store)]
