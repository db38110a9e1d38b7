"""``crdagger train`` end to end on tiny synthetic stores, and its errors."""

from __future__ import annotations

import json
import sqlite3

import numpy as np
import pytest
from typer.testing import CliRunner

from crdagger.cli.main import app
from crdagger.policies.base import BasePolicy
from crdagger.policies.checkpoint import read_checkpoint

runner = CliRunner()
FAST = ["--max-steps", "2", "--batch-size", "16", "--threads", "1"]


@pytest.fixture
def home(tmp_path, monkeypatch):
    monkeypatch.setenv("CRDAGGER_HOME", str(tmp_path))
    return tmp_path


def _stores(home, make_store):
    d = home / "data" / "stores" / "synthetic"
    demos = make_store(d / "demos-20250101T000000000000Z.zarr", n=4)
    corr = make_store(
        d / "corrections-20250101T000000000000Z.zarr", n=3, mode="delta", offset_m=(0, 0, 0.01)
    )
    return demos, corr


def _flat(text: str) -> str:
    """rich wraps long error lines; compare on single-spaced text."""
    return " ".join(text.split())


def _train(*args):
    r = runner.invoke(app, ["train", *args, *FAST, "--json"])
    assert r.exit_code == 0, r.output
    return json.loads(r.stdout)


def test_base_then_finetune_kl_retrain_from_workspace_defaults(home, make_store):
    demos, corr = _stores(home, make_store)
    base = _train("--method", "base", "--task", "synthetic")
    ckpt = base["checkpoint"]
    info = read_checkpoint(ckpt)
    assert info.method == "base" and info.task == "synthetic" and info.obs_width == 5
    assert info.data[0]["path"] == str(demos.resolve()) and info.data[0]["digest"]
    assert base["n_train_episodes"] + base["n_val_episodes"] == 4
    assert base["n_parameters"] == base["n_trainable"]
    plan = BasePolicy.load(ckpt, expect_task="synthetic").act(np.zeros((2, 5)))
    assert plan.shape == (32, 4, 4) and np.isfinite(plan).all()

    kl = _train("--method", "finetune-kl", "--kl-weight", "0.5")  # latest base + corrections
    assert kl["n_trainable"] < kl["n_parameters"]  # encoder frozen
    info = read_checkpoint(kl["checkpoint"])
    assert info.raw["base"]["path"] == str(read_checkpoint(ckpt).path.resolve())
    assert info.raw["kl_weight"] == 0.5 and info.data[0]["labels"] == ["pose_meas"]

    re = _train("--method", "retrain", "--data", str(demos), "--data", str(corr))
    assert re["n_train_episodes"] + re["n_val_episodes"] == 7
    assert {d["labels"][0] for d in re["data"]} == {"pose_ref", "pose_meas"}


def test_resume_continues_a_run(home, make_store):
    _stores(home, make_store)
    out = home / "run"
    r = runner.invoke(
        app,
        [
            "train",
            "--method",
            "base",
            "--task",
            "synthetic",
            "--out",
            str(out),
            "--epochs",
            "2",
            "--batch-size",
            "16",
            "--threads",
            "1",
            "--json",
        ],
    )
    assert r.exit_code == 0, r.output
    first = json.loads(r.stdout)["fit"]
    again = json.loads(runner.invoke(app, ["train", "--resume", str(out), "--json"]).stdout)["fit"]
    assert again["start_step"] == first["steps"] == again["steps"]  # already complete
    r = runner.invoke(app, ["train", "--method", "base", "--task", "synthetic", "--out", str(out)])
    assert r.exit_code == 2 and "--resume" in _flat(r.output)


def test_progress_bar_and_summary_without_json(home, make_store):
    _stores(home, make_store)
    r = runner.invoke(app, ["train", "--method", "base", "--task", "synthetic", *FAST])
    assert r.exit_code == 0, r.output
    assert "trained base for synthetic" in r.output and "checkpoint:" in r.output


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ["--method", "base", "--task", "gear-insert"],
            "crdagger collect --mode expert --task gear-insert",
        ),
        (
            ["--method", "finetune", "--task", "synthetic"],
            "crdagger train --method base --task synthetic",
        ),
        (["--method", "base", "--task", "synthetic", "--data", "nowhere.zarr"], "does not exist"),
        (
            ["--method", "compliant-residual", "--task", "synthetic"],
            "crdagger train --method base --task synthetic",
        ),
        (
            ["--method", "compliant-residual", "--task", "synthetic", "--sampler", "dense"],
            "unknown sampler 'dense'",
        ),
        (["--method", "dance", "--task", "synthetic"], "unknown method 'dance'"),
        (["--resume", "nowhere"], "not a training run directory"),
    ],
)
def test_missing_inputs_name_the_step_to_run(home, make_store, args, message):
    d = home / "data" / "stores" / "synthetic"
    make_store(d / "corrections-20250101T000000000000Z.zarr", n=2, mode="delta")
    r = runner.invoke(app, ["train", *args])
    assert r.exit_code == 2, r.output
    assert message in _flat(r.output), r.output
    assert "Traceback" not in r.output


def test_wrong_task_or_no_demos_is_a_clear_error(home, make_store):
    book = make_store(home / "book.zarr", n=2, task="book-flip")
    r = runner.invoke(
        app, ["train", "--method", "base", "--task", "synthetic", "--data", str(book)]
    )
    assert r.exit_code == 2 and "holds task 'book-flip', not 'synthetic'" in _flat(r.output)
    corr = make_store(home / "c.zarr", n=2, mode="delta")
    r = runner.invoke(
        app, ["train", "--method", "base", "--task", "synthetic", "--data", str(corr)]
    )
    assert r.exit_code == 2 and "no training episodes for --method base" in _flat(r.output)


def test_base_on_a_store_with_a_tool_pose_trains_the_relative_representation(home):
    """A store whose episodes record ``tool_pose9`` (every real task) gets tool-relative actions
    and observations; ``act`` still returns absolute poses, which move with the scene."""
    import dataclasses

    from crdagger.data.store import EpisodeStore
    from crdagger.data.synthetic import synthetic_episode

    fields = [["tool_pose9", 9], ["axis_pos", 3]]
    p = home / "data" / "stores" / "synthetic" / "demos-20250101T000000000000Z.zarr"
    store = EpisodeStore.create(p, task="synthetic")
    with store.writer() as w:
        for k in range(4):
            ep = synthetic_episode(
                seed=k, task="synthetic", correction_mode="expert", obs_width=12, correction_s=None
            )
            meta = dataclasses.replace(ep.meta, extra={**ep.meta.extra, "obs_fields": fields})
            w.append(dataclasses.replace(ep, meta=meta))
    out = _train("--method", "base", "--task", "synthetic")
    cfg = read_checkpoint(out["checkpoint"]).model_config
    assert cfg["action_frame"] == "tcp" and cfg["obs_frame"] == "tool"
    assert cfg["rel_positions"] == [[0, -1], [9, -1]]
    hist = np.zeros((2, 12), dtype=np.float32)
    hist[:, 3], hist[:, 7] = 1.0, 1.0  # identity tool rotation
    hist[:, :3] = [0.5, -0.2, 0.3]
    policy = BasePolicy.load(out["checkpoint"], expect_task="synthetic")
    z = np.random.default_rng(0).normal(size=(32, 9))
    plan = policy.act(hist, z)
    assert plan.shape == (32, 4, 4) and np.isfinite(plan).all()
    moved = hist.copy()
    moved[:, 0:3] += 0.1
    moved[:, 9:12] += 0.1  # the whole scene 10 cm away: the same plan, 10 cm away
    np.testing.assert_allclose(policy.act(moved, z)[:, :3, 3], plan[:, :3, 3] + 0.1, atol=1e-4)


def test_epochs_and_lr_default_to_the_tasks_recipe(home, make_store):
    from crdagger.sim.tasks import training_defaults
    from crdagger.training.methods import default_fit

    cable = training_defaults("cable-routing")

    def sizes(method):
        f = default_fit("cable-routing", method)
        return f.epochs, f.lr, f.warmup_steps, f.ema

    assert sizes("base") == (cable.base_epochs, cable.base_lr, 100, True)
    assert sizes("retrain") == (cable.base_epochs, cable.base_lr, 100, True)
    assert sizes("compliant-residual") == (cable.residual_epochs, 3e-4, 50, False)
    assert sizes("residual") == (cable.residual_epochs, 3e-4, 50, False)
    assert sizes("finetune-kl") == (30, 3e-4, 100, True)
    assert default_fit("belt-assembly", "base").epochs != cable.base_epochs  # per task
    # what is given wins, None keeps the recipe's
    f = default_fit("cable-routing", "compliant-residual", epochs=3, lr=None, seed=7)
    assert (f.epochs, f.lr, f.seed, f.ema) == (3, 3e-4, 7, False)
    _stores(home, make_store)
    # unregistered (a robot's own task, here the synthetic stores'): the generic sizes
    base = _train("--method", "base", "--task", "synthetic")
    fit = json.loads((home.joinpath(base["checkpoint"], "train_request.json")).read_text())["fit"]
    assert (fit["epochs"], fit["lr"]) == (100, 1e-3)
    given = _train("--method", "base", "--task", "synthetic", "--epochs", "3", "--lr", "5e-4")
    fit = json.loads((home.joinpath(given["checkpoint"], "train_request.json")).read_text())["fit"]
    assert (fit["epochs"], fit["lr"]) == (3, 5e-4)
    r = runner.invoke(
        app, ["train", "--method", "compliant-residual", "--task", "synthetic", *FAST]
    )
    assert r.exit_code == 0, r.output
    assert "60 epochs at lr 0.0003" in _flat(r.output)
    residual = home / "data" / "models" / "synthetic"
    (req,) = [p for p in residual.glob("compliant-residual-*/train_request.json")]
    fit = json.loads(req.read_text())["fit"]
    assert (fit["warmup_steps"], fit["ema"]) == (50, False)  # the residual's one recipe


def test_force_input_without_spread_is_warned_about():
    from crdagger.policies.residual import WRENCH_STD_FLOOR
    from crdagger.training.residual import force_input_warnings

    assert force_input_warnings(None) == []  # no force input
    assert force_input_warnings([0.5, 0.02, 0.02, 0.0, 0.0, 0.0]) == []  # one axis is loaded
    (w,) = force_input_warnings([0.058, 0.058, 0.063, 0.01, 0.01, 0.01])  # the cable's
    assert "0.058, 0.058, 0.063 N" in w and f"{WRENCH_STD_FLOOR} N floor" in w


def test_train_prints_the_force_warning_for_a_compliant_residual_only(home, make_store):
    _stores(home, make_store)
    _train("--method", "base", "--task", "synthetic")
    warned = {}
    for method in ("compliant-residual", "residual"):
        out = _train("--method", method, "--task", "synthetic")
        warned[method] = out["warnings"]
        spread = read_checkpoint(out["checkpoint"]).raw["wrench_train_std"]
        assert (spread is None) == (method == "residual")  # recorded for a force input only
    # the synthetic corrections never touch anything: every force axis spreads 0 N
    assert len(warned["compliant-residual"]) == 1 and "floor" in warned["compliant-residual"][0]
    assert warned["residual"] == []
    r = runner.invoke(
        app, ["train", "--method", "compliant-residual", "--task", "synthetic", *FAST]
    )
    assert r.exit_code == 0 and "warning: the contact force" in _flat(r.output)
    con = sqlite3.connect(home / "data" / "mlflow.db")  # the runs' tag, where people search
    try:
        key = ("crdagger.train.warning",)
        tags = [v for (v,) in con.execute("select value from tags where key = ?", key)]
    finally:
        con.close()
    assert len(tags) == 2 and all("floor" in t for t in tags)  # the two compliant residuals
