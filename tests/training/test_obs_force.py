"""The base policy with force input (``crdagger train --method base --obs-force``): the
contact-wrench window is part of its observation, recorded in the checkpoint, and fed by the
runtime exactly as the training samples cut it. Tiny sizes, real MuJoCo (gear-insert)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from crdagger.cli.main import app
from crdagger.policies.base import BasePolicy
from crdagger.policies.checkpoint import read_checkpoint
from crdagger.policies.diffusion import FORCE_OBS

runner = CliRunner()
TASK = "gear-insert"


def _ok(args):
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    return r


@pytest.fixture(scope="module")
def force_base(tmp_path_factory):
    """Two expert demos of gear-insert and a base with force input trained 2 steps on them,
    through the CLI."""
    home = tmp_path_factory.mktemp("home")
    mp = pytest.MonkeyPatch()
    mp.setenv("CRDAGGER_HOME", str(home))
    store = home / "demos.zarr"
    _ok(
        [
            "collect",
            "--mode",
            "expert",
            "--task",
            TASK,
            "--episodes",
            "2",
            "--out",
            str(store),
            "--no-track",
        ]
    )
    r = _ok(
        [
            "train",
            "--method",
            "base",
            "--obs-force",
            "--task",
            TASK,
            "--data",
            str(store),
            "--max-steps",
            "2",
            "--batch-size",
            "16",
            "--threads",
            "1",
            "--no-track",
            "--json",
        ]
    )
    yield home, store, json.loads(r.stdout)["checkpoint"]
    mp.undo()


def test_the_checkpoint_records_the_wrench_window_and_old_configs_have_none(force_base):
    from crdagger.policies.diffusion import DiffusionConfig
    from crdagger.sim.tasks import get_task

    _, _, ckpt = force_base
    task = get_task(TASK)
    info = read_checkpoint(ckpt)
    W = FORCE_OBS["force_window"]
    assert info.model_config["force_window"] == W and info.model_config["force_stride"] == 4
    assert info.model_config["obs_dim"] == task.obs_dim + 6 * W
    assert info.obs_width == task.obs_dim  # what the runtime checks against the task
    ww = info.obs_spec["wrench_window"]
    assert ww["samples"] == W and ww["stride_ticks"] == 4 and ww["width"] == 6 * W
    policy = BasePolicy.load(ckpt, expect_task=TASK, expect_obs_width=task.obs_dim)
    assert policy.force_window == W and policy.obs_dim == task.obs_dim + 6 * W
    with pytest.raises(ValueError, match="sees force"):
        policy.observe(np.zeros(task.obs_dim))
    # A config written before the window (no such keys) loads as position-only.
    old = {k: v for k, v in info.model_config.items() if not k.startswith("force_")}
    old["obs_dim"] = task.obs_dim
    assert DiffusionConfig.from_json(old).force_window == 0


class _Recording(BasePolicy):
    """The trained policy, keeping each frame the runtime gave it."""

    def __init__(self, base: BasePolicy):
        super().__init__(base.model, base.info, base.seed)
        self.frames: list[np.ndarray] = []

    def observe(self, obs, wrench=None):
        hist = super().observe(obs, wrench)
        self.frames.append(hist[-1].copy())
        return hist


def test_the_runtime_feeds_the_window_the_training_samples_cut(force_base):
    """Run the policy in the stack for 1 s: each frame it saw ends with the wrench rows
    4 ticks apart ending at the newest tick that is a multiple of 4 (rows before the start:
    the first), which is what the dataset appends to the stored episode's observations.

    A simulated human holds the handle, so the recorded ``wrench_contact`` is wrist minus
    handle, what the stack reads (without one the recorder stores the wrist reading alone)."""
    from crdagger.human.corrector import SimulatedHuman
    from crdagger.human.cues import cue_for
    from crdagger.runtime.episode import RuntimeConfig, run_episode
    from crdagger.runtime.stack import PolicyStack
    from crdagger.sim.tasks import get_task
    from crdagger.training.datasets import wrench_windows

    _, _, ckpt = force_base
    task = get_task(TASK)
    policy = _Recording(BasePolicy.load(ckpt, expect_task=TASK))
    cue = cue_for(task)
    human = SimulatedHuman(cue, cue.human, mode="delta", seed=0)
    rec = run_episode(
        task,
        task.test_case(2),
        PolicyStack(policy, seed=0),
        seed=0,
        human=human,
        config=RuntimeConfig(duration_s=1.0),
        mode="delta",
    )
    robot, obs = rec.streams["robot"], rec.streams["obs"]
    frames = np.stack(policy.frames)
    assert len(frames) == len(obs["t"]) >= 10
    np.testing.assert_array_equal(frames[:, : task.obs_dim], obs["obs"].astype(np.float32))
    W, dt = FORCE_OBS["force_window"], robot["t"][1]
    for n, t in enumerate(obs["t"]):
        k = int(round(t / dt))
        rows = [max(0, k - k % 4 - 4 * j) for j in range(W - 1, -1, -1)]
        want = robot["wrench_contact"][rows].astype(np.float32).ravel()
        np.testing.assert_allclose(frames[n, task.obs_dim :], want, atol=1e-5)
    assert np.abs(frames[:, task.obs_dim :]).max() > 0.1  # the gear's weight at least
    cut = wrench_windows(obs["t"], robot["t"], robot["wrench_contact"], W, 4)
    np.testing.assert_allclose(cut, frames[:, task.obs_dim :], atol=1e-5)


def test_crdagger_eval_runs_the_force_base(force_base):
    _, _, ckpt = force_base
    r = _ok(
        [
            "eval",
            "--task",
            TASK,
            "--policy",
            ckpt,
            "--episodes",
            "1",
            "--workers",
            "1",
            "--no-track",
            "--json",
        ]
    )
    assert json.loads(r.stdout)


def test_obs_force_with_a_finetune_method_is_a_clear_error(force_base):
    r = runner.invoke(app, ["train", "--method", "finetune", "--obs-force", "--task", TASK])
    assert r.exit_code == 2
    assert "--obs-force builds a new base network" in " ".join(r.output.split())


def test_a_blind_residual_over_the_force_base_collects_trains_and_evaluates(force_base):
    """Delta corrections on the force base, the contact-blind residual trained on them over it
    (its embeddings need the same wrench window), and ``crdagger eval`` of the pair."""
    home, _, ckpt = force_base
    corr = home / "corrections.zarr"
    _ok(
        ["collect", "--mode", "delta", "--task", TASK, "--policy", ckpt, "--episodes", "2"]
        + ["--whole-episode", "2", "--out", str(corr), "--no-track"]
    )
    r = _ok(
        ["train", "--method", "residual", "--no-base-action", "--task", TASK, "--base", ckpt]
        + ["--data", str(corr), "--lookahead-ms", "20", "--max-steps", "2"]
        + ["--batch-size", "16", "--threads", "1", "--no-track", "--json"]
    )
    res = json.loads(r.stdout)["checkpoint"]
    assert read_checkpoint(res).model_config["base_action"] is False
    r = _ok(
        ["eval", "--task", TASK, "--policy", ckpt, "--residual", res, "--episodes", "1"]
        + ["--workers", "1", "--no-base-arm", "--no-track", "--json"]
    )
    assert json.loads(r.stdout)
