"""Every ablation end to end in a tiny configuration (real collection, training, evaluation,
MLflow): sampling (2 worker processes, tracked: nothing lost; then --resume), policy-head (a
failing child, then --resume reruns only it), update-method, batch-size, decomposition,
correction-method, multi-batch, tracking and main-comparison.
"""

from __future__ import annotations

import json
import runpy
import sqlite3
from pathlib import Path

import numpy as np
import pytest
from textutil import plain

from crdagger.data.store import EpisodeStore
from crdagger.policies.base import BasePolicy
from crdagger.policies.residual import IDENTITY_POSE9
from crdagger.policies.residual_runner import ResidualRunner
from crdagger.studies.ablate import run_ablation
from crdagger.studies.specs import AblationConfig
from crdagger.tracking import get_tracker

TINY = {
    "task": "gear-insert",
    "eval_episodes": 1,
    "episode_s": 2.0,
    "residual_epochs": 1,
    "retrain_epochs": 1,
    "finetune_epochs": 1,
    "max_steps": 2,
    "batch_size": 32,
    "strategy": "zero-label",
}


def tiny(study, **kw):
    return AblationConfig(study=study, **{**TINY, **kw})


def children(db: Path, parent_id: str):
    con = sqlite3.connect(db)
    try:
        rows = con.execute(
            "select r.run_uuid, r.name, r.status from runs r join tags t on t.run_uuid = r.run_uuid "
            "where t.key = 'mlflow.parentRunId' and t.value = ?",
            (parent_id,),
        ).fetchall()
        metrics = {
            rid: {
                k
                for (k,) in con.execute(
                    "select distinct key from metrics where run_uuid = ?", (rid,)
                )
            }
            for rid, _, _ in rows
        }
    finally:
        con.close()
    return {name: (status, metrics[rid]) for rid, name, status in rows}, len(rows)


def tracked_steps(db: Path, parent_id: str):
    """Each child's ``crdagger.step``; the experiments of the parent and its children; and the
    runs that log the labels job's store as a dataset, with the context they log it in."""
    con = sqlite3.connect(db)
    try:
        kids = con.execute(
            "select r.run_uuid, r.name from runs r join tags t on t.run_uuid = r.run_uuid "
            "where t.key = 'mlflow.parentRunId' and t.value = ?",
            (parent_id,),
        ).fetchall()
        ids = [parent_id, *(rid for rid, _ in kids)]
        steps = {
            name: con.execute(
                "select value from tags where run_uuid = ? and key = 'crdagger.step'", (rid,)
            ).fetchone()[0]
            for rid, name in kids
        }
        experiments = {
            n
            for (n,) in con.execute(
                "select e.name from runs r join experiments e on e.experiment_id = r.experiment_id"
                f" where r.run_uuid in ({','.join('?' * len(ids))})",
                ids,
            )
        }
        by_id = dict(kids)
        labels_in = {
            by_id[rid]: ctx
            for rid, ctx in con.execute(
                "select i.destination_id, t.value from inputs i"
                " join datasets d on d.dataset_uuid = i.source_id"
                " join input_tags t on t.input_uuid = i.input_uuid"
                " where d.name = 'labels-zero-label.zarr' and t.name = 'mlflow.data.context'"
            )
            if rid in by_id and by_id[rid] in ("labels-zero-label", "post-onset-s0")
        }
    finally:
        con.close()
    return steps, experiments, labels_in


def test_sampling_two_workers_loses_nothing_then_resume_reruns_nothing(home):
    res = run_ablation(tiny("sampling", workers=2), get_tracker())
    assert not res.failed
    expected = {"labels-zero-label", "base-s0", "uniform-s0", "around-onset-s0", "post-onset-s0"}
    runs, n = children(home / "data" / "mlflow.db", res.parent_run_id)
    assert set(runs) == expected and n == len(expected)  # each child exactly once
    for name, (status, keys) in runs.items():
        assert status == "FINISHED", name
        assert "wall_s" in keys, name
        if name != "labels-zero-label":
            assert {"eval.success", "eval.fully_seated", "eval.aligned_over_axis"} <= keys, name
    assert {"train.best_val_loss", "train.n_train_samples"} <= runs["post-onset-s0"][1]
    # one vocabulary with the commands (tracking.step): the kind of step, the task's experiment,
    # and the labels job's store is the dataset the residual trained on (lineage in the UI)
    steps, experiments, labels_in = tracked_steps(home / "data" / "mlflow.db", res.parent_run_id)
    assert steps == {
        "labels-zero-label": "decompose",
        "base-s0": "eval",
        "uniform-s0": "train",
        "around-onset-s0": "train",
        "post-onset-s0": "train",
    }
    assert experiments == {"gear-insert"}  # the parent's and every child's
    assert labels_in == {"labels-zero-label": "output", "post-onset-s0": "training"}
    assert list(res.summary["arm"]) == ["base", "uniform", "around-onset", "post-onset"]
    # the inputs it started from are recorded, for a resume to read the same ones
    from crdagger import workspace

    inputs = json.loads((res.directory / "state.json").read_text())["inputs"]
    assert inputs["corrections"] == str(workspace.latest_store("gear-insert", "corrections"))
    assert (res.summary["n"] == 1).all() and set(res.summary["matched_base"].dropna()) == {"base"}
    for f in ("stagewise.png", "summary.csv", "per-seed.csv", "stagewise.csv"):
        assert (res.report_dir / f).stat().st_size > 0
    assert res.report_dir == home / "reports" / "ablate-sampling" / "gear-insert"

    # the paired report reads the finished study's evaluation stores
    from typer.testing import CliRunner

    from crdagger.cli.main import app

    out = CliRunner().invoke(app, ["report", "ablation", "sampling", "--json", "--no-track"])
    assert out.exit_code == 0, out.output
    paired = json.loads(out.output)
    assert set(paired["arms"]) == {"uniform", "around-onset", "post-onset"}
    assert all(a["reference"] == "base" and a["pairs"] == 1 for a in paired["arms"].values())
    assert (res.report_dir / "paired" / "paired.png").stat().st_size > 0
    named = CliRunner().invoke(
        app,
        [
            "report",
            "ablation",
            "sampling",
            "--study-dir",
            str(res.directory),
            "--json",
            "--no-track",
        ],
    )
    assert named.exit_code == 0 and json.loads(named.output)["arms"] == paired["arms"]
    wrong = CliRunner().invoke(
        app, ["report", "ablation", "tracking", "--study-dir", str(res.directory), "--no-track"]
    )
    assert wrong.exit_code != 0 and "is a sampling ablation, not tracking" in plain(wrong.output)
    d = str(res.directory)
    twice = CliRunner().invoke(
        app, ["report", "ablation", "sampling", "--study-dir", d, "--study-dir", d, "--no-track"]
    )  # pooling runs is for runs of other seeds: the same seed twice is refused
    assert twice.exit_code != 0 and "pool runs that hold different seeds" in plain(twice.output)

    again = run_ablation(tiny("sampling", workers=2), get_tracker(), resume=True)
    assert again.ran == [] and set(again.reused) == expected
    assert again.parent_run_id == res.parent_run_id and again.directory == res.directory
    assert children(home / "data" / "mlflow.db", res.parent_run_id)[1] == len(expected)


def test_a_resumed_study_reads_the_inputs_it_started_from(home, tmp_path, monkeypatch):
    """Not the workspace's latest: a collection after the start must not change what the
    study's remaining jobs read."""
    import shutil

    from crdagger import workspace
    from crdagger.studies.ablate import AblationState, resolve_context
    from crdagger.studies.ablate.driver import INPUTS, resume_context

    ws = tmp_path / "ws"
    shutil.copytree(home, ws)  # the module's workspace must not gain a store
    monkeypatch.setenv("CRDAGGER_HOME", str(ws))
    cfg = tiny("update-method")  # reads the base, the demos and the corrections
    started = resolve_context(cfg, ws / "study")
    state = AblationState(ws / "study", {}, inputs={k: getattr(started, k) for k in INPUTS})
    newer = workspace.new_store_path("gear-insert", "corrections")
    shutil.copytree(started.corrections, newer)
    assert workspace.latest_store("gear-insert", "corrections").resolve() == newer.resolve()

    assert resume_context(cfg, state) == started
    # a state written before inputs were recorded resolves the latest, as it did
    assert resume_context(cfg, AblationState(ws / "study", {})).corrections == str(newer.resolve())
    shutil.rmtree(started.corrections)
    with pytest.raises(workspace.MissingStepError, match="no longer exists"):
        resume_context(cfg, state)


def test_policy_head_resume_reruns_only_the_failed_child(home, monkeypatch):
    from crdagger.studies import ablate

    real = ablate.JOB_KINDS["train-eval"]

    def flaky(job, *a):
        if job.variant == "flow":
            raise RuntimeError("injected failure")
        return real(job, *a)

    monkeypatch.setitem(ablate.JOB_KINDS, "train-eval", flaky)
    first = run_ablation(tiny("policy-head"), get_tracker())
    assert set(first.failed) == {"flow-s0"} and "injected failure" in first.failed["flow-s0"]
    assert set(first.summary["arm"]) == {"base", "mlp", "gaussian"}
    runs, _ = children(home / "data" / "mlflow.db", first.parent_run_id)
    assert runs["flow-s0"][0] == "FAILED" and runs["mlp-s0"][0] == "FINISHED"

    monkeypatch.setitem(ablate.JOB_KINDS, "train-eval", real)
    second = run_ablation(tiny("policy-head"), get_tracker(), resume=True)
    assert second.ran == ["flow-s0"] and not second.failed
    assert list(second.summary["arm"]) == ["base", "mlp", "gaussian", "flow"]


def test_update_method_every_method_end_to_end(home, analysis_script):
    res = run_ablation(tiny("update-method"), get_tracker(no_track=True))
    assert not res.failed, res.failed
    assert list(res.summary["arm"]) == [
        "base",
        "compliant-residual",
        "residual",
        "retrain",
        "finetune",
        "finetune-kl",
        "residual-no-base-action",
        "force-base",
    ]
    per = res.per_seed
    assert (per.groupby("arm")["n"].first() == 1).all()

    # where the time went: every part measured, the parts add up to the jobs' wall time
    cost = res.cost.set_index("part")["seconds"]
    assert "unsplit (jobs run before the split was recorded)" not in cost.index
    for part in ("training", "evaluation: simulation", "evaluation: policy inference"):
        assert cost[part] > 0, part
    assert cost.drop("total").sum() == pytest.approx(cost["total"])
    assert cost["tracking and set-up"] >= 0
    walls = json.loads((res.directory / "state.json").read_text())["outputs"]
    assert cost["total"] == pytest.approx(sum(o["wall_s"] for o in walls.values()))
    assert json.loads((res.report_dir / "ablation.json").read_text())["cost"][-1]["part"] == "total"

    # the base with force input: a base (no residual) whose frames carry the wrench window
    from crdagger.policies.checkpoint import read_checkpoint
    from crdagger.policies.diffusion import FORCE_OBS

    force_base = read_checkpoint(walls["force-base-s0"]["model"])
    assert force_base.method == "base"
    assert force_base.model_config["force_window"] == FORCE_OBS["force_window"]

    # the post-hoc analyses of docs/training.md read this study's stores and models
    lines = analysis_script("residual_on_axis.py", res.directory)
    assert [line.split()[0] for line in lines] == [
        "compliant-residual-s0",
        "residual-no-base-action-s0",
        "residual-s0",
        "compliant-residual",
        "residual-no-base-action",
        "residual",
    ]
    lines = analysis_script("residual_points_human_way.py", res.directory)
    parts = ("held out, before", "held out, during", "fitted, before", "fitted, during")
    assert [(ln.split()[0], ln[29:45].strip()) for ln in lines] == [
        (f"{arm}-s0", part)
        for arm in ("compliant-residual", "residual", "residual-no-base-action")
        for part in parts
    ]
    lines = analysis_script("force_sensitivity.py", res.directory)
    assert lines and all(line.startswith("compliant-residual-s0") for line in lines)
    *contact, gain = lines
    assert contact and all("moved by zeroing the force" in line for line in contact)
    assert "gain to a 1 N step [mm/N]: x " in gain and "training contact force std [N]" in gain

    # the force-base re-run with its wrench zeroed, paired with its own evaluation and the base
    lines = analysis_script("wrench_zeroed.py", res.directory)
    assert [ln.split()[0] for ln in lines if " vs " in ln] == ["wrench-zeroed", "base"]
    assert all(ln.endswith("seeds 0") for ln in lines if " vs force-base: " in ln)
    zeroed = EpisodeStore.open(res.directory / "analysis" / "force-base-wrench-zeroed-s0.zarr")
    assert len(zeroed.episode_ids) == len(
        EpisodeStore.open(res.directory / "evals" / "force-base-s0.zarr").episode_ids
    )
    # and the compliant residual: the residual over its own base, its wrench zeroed too
    lines = analysis_script("wrench_zeroed.py", res.directory, "compliant-residual")
    assert [ln.split()[0] for ln in lines if " vs " in ln] == ["wrench-zeroed", "base"]
    assert (res.directory / "analysis" / "compliant-residual-wrench-zeroed-s0.zarr").is_dir()
    with pytest.raises(SystemExit, match="no evaluated, trained base arm; its trained arms: "):
        analysis_script("wrench_zeroed.py", res.directory, "base")  # the base arm is not trained
    script = Path(__file__).parents[2] / "experiments/analysis/wrench_zeroed.py"
    ns = runpy.run_path(str(script))
    base = BasePolicy.load(walls["force-base-s0"]["model"])
    width = 6 * base.force_window
    obs, wrench = np.ones(base.obs_dim - width), np.full((base.force_window, 6), 2.0)
    residual = ResidualRunner.load(walls["compliant-residual-s0"]["model"])
    g = residual.geometry
    emb, poses = (
        np.zeros(residual.model.config.embed_dim),
        np.tile(IDENTITY_POSE9, (g.pose_history, 1)),
    )
    pressed = np.full((g.force_window, 6), 50.0)
    with ns["wrench_zeroed"]():
        assert (base.frame(obs, wrench)[-width:] == 0).all()
        zeroed = residual.predict(emb, poses, pressed)
    free = residual.predict(emb, poses, np.zeros_like(pressed))
    for a, b in zip(zeroed, free, strict=True):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(residual.predict(emb, poses, pressed)[0], free[0])  # restored
    assert (base.frame(obs, wrench)[-width:] == 2).all()  # restored after


def test_batch_size_one_batch_vs_small_batches(home):
    res = run_ablation(
        tiny("batch-size", episodes=2, rounds=1, whole_episode=0), get_tracker(no_track=True)
    )
    assert not res.failed, res.failed
    assert list(res.summary["arm"]) == [
        "base",
        "one-batch",
        "small-batches",
        "small-batches-newest",
    ]
    import json

    from crdagger.policies.checkpoint import read_checkpoint

    state = json.loads((res.directory / "state.json").read_text())["outputs"]
    assert len(state["one-batch-s0"]["models"]) == 1
    # the last update: on both batches (cumulative) or on the newest batch only
    for arm, stores in (("small-batches", 2), ("small-batches-newest", 1)):
        models = state[f"{arm}-s0"]["models"]
        assert len(models) == 2, arm
        assert len(read_checkpoint(models[-1]).data) == stores, arm
    # the newest-batch arm finetunes the last update from the one before; the cumulative one
    # retrains from scratch
    newest = state["small-batches-newest-s0"]["models"]
    start = read_checkpoint(newest[-1]).raw["init_residual"]
    assert Path(start["path"]) == Path(newest[0]).resolve()
    assert read_checkpoint(state["small-batches-s0"]["models"][-1]).raw["init_residual"] is None


def test_ray_executor_runs_jobs_and_returns_errors(home):
    pytest.importorskip("ray")
    import os

    from crdagger.studies.executors import RayExecutor

    ex = RayExecutor(2)
    try:
        ok, bad = ex.submit(os.getenv, "CRDAGGER_HOME"), ex.submit(int, "not a number")
        got = {h: (success, v) for h, success, v in (ex.wait_one(), ex.wait_one())}
    finally:
        ex.close()
    assert got[ok] == (True, str(home))  # workers see the driver's workspace
    assert got[bad][0] is False and "not a number" in str(got[bad][1])


def _arms(res) -> list[str]:
    return list(res.summary["arm"])


def test_decomposition_trains_on_one_store_labelled_both_ways(home):
    # its own small batch (one whole-episode correction): the workspace's latest corrections
    # store depends on which tests ran before
    res = run_ablation(
        tiny("decomposition", episodes=2, whole_episode=1), get_tracker(no_track=True)
    )
    assert not res.failed, res.failed
    assert _arms(res) == ["base", "zero-label", "whole-episode"]
    import json

    outputs = json.loads((res.directory / "state.json").read_text())["outputs"]
    # one store labelled twice: zero-label trains on every frame (uncorrected ones with a zero
    # label), whole-episode only on the corrected segments and the whole-episode episode
    zl, we = outputs["labels-zero-label"], outputs["labels-whole-episode"]
    assert (zl["strategy"], we["strategy"]) == ("zero-label", "whole-episode")
    assert zl["lookahead_ms"] == we["lookahead_ms"]
    assert zl["train_frames"] > we["train_frames"] > 0


def test_correction_method_collects_each_method_then_trains(home):
    res = run_ablation(tiny("correction-method", episodes=2), get_tracker(no_track=True))
    assert not res.failed, res.failed
    assert _arms(res) == ["base", "delta", "takeover", "offline"]
    import json

    from crdagger.data.store import EpisodeStore

    outputs = json.loads((res.directory / "state.json").read_text())["outputs"]
    for c in ("delta", "takeover", "offline"):
        store = EpisodeStore.open(outputs[f"collect-{c}-s0"]["store"])
        modes = {store.meta(i).correction_mode for i in store.episode_ids}
        assert len(store.episode_ids) == 2 and modes <= {c, "whole-episode"}, (c, modes)


def test_multi_batch_evaluates_every_round(home):
    res = run_ablation(
        tiny("multi-batch", episodes=2, rounds=2, whole_episode=0), get_tracker(no_track=True)
    )
    assert not res.failed, res.failed
    assert _arms(res) == ["base", "1-batch", "2-batches"]
    import json

    outputs = json.loads((res.directory / "state.json").read_text())["outputs"]
    models = outputs["dagger-s0"]["models"]
    assert len(models) == 2 and models[0] != models[1]
    # the rounds' collection and training are in the cost split, not in "tracking and set-up"
    for k in ("collect_s", "collect_policy_s", "train_s"):
        assert outputs["dagger-s0"][k] > 0, k
    cost = res.cost.set_index("part")["seconds"]
    assert cost["training"] > cost["tracking and set-up"] >= 0
    assert "unsplit (jobs run before the split was recorded)" not in cost.index


def test_tracking_collects_under_each_law_with_matched_bases(home):
    res = run_ablation(tiny("tracking", episodes=1), get_tracker(no_track=True))
    assert not res.failed, res.failed
    assert _arms(res) == ["base-eq1", "base-eq2", "eq1", "eq1-lookahead", "eq2", "eq2-lookahead"]
    assert set(res.summary["matched_base"].dropna()) == {"base-eq1", "base-eq2"}


def test_main_comparison_every_collection_and_update_method(home):
    res = run_ablation(tiny("main-comparison", episodes=1), get_tracker(no_track=True))
    assert not res.failed, res.failed
    arms = _arms(res)
    assert arms[0] == "base" and len(arms) == 1 + 3 * 5
    assert {"delta/compliant-residual", "takeover/finetune", "offline/retrain"} <= set(arms)
