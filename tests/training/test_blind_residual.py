"""The contact-blind residual (``--method residual --no-base-action``): its pose input is
relative to the newest measured pose, so the base's pose command reaches none of its inputs,
in training (the dataset) and at deployment (the stack); the compliant residual's inputs move
with that command. Tiny sizes."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from crdagger.cli.main import app
from crdagger.policies.base import BasePolicy
from crdagger.policies.checkpoint import read_checkpoint
from crdagger.policies.diffusion import DiffusionConfig, DiffusionPolicy
from crdagger.policies.residual import CompliantResidualPolicy, ResidualConfig
from crdagger.policies.residual_runner import ResidualRunner, ResidualTiming
from crdagger.training.fit import FitConfig
from crdagger.training.methods import resolve_request, train

SHIFT = np.array([0.03, -0.02, 0.01])  # [m] added to every base command


@pytest.fixture
def home(tmp_path, monkeypatch):
    monkeypatch.setenv("CRDAGGER_HOME", str(tmp_path))
    return tmp_path


class _Shifted(BasePolicy):
    """The same base, its plans moved by SHIFT: only the base pose command changes."""

    def act(self, obs_history, noise=None):
        poses = super().act(obs_history, noise).copy()
        poses[..., :3, 3] += SHIFT
        return poses


def _residual_outputs(task, physics, base: BasePolicy, residual: ResidualRunner) -> np.ndarray:
    """Drive the stack for 0.2 s (10 residual queries) and return what the residual output."""
    from crdagger.runtime.stack import PolicyStack

    residual.reset(0)
    stack = PolicyStack(base, residual, seed=0)
    stack.reset(physics)
    obs = task.observe(physics, np.random.default_rng(0))
    for k in range(100):
        stack.act(k * 0.002, physics, obs)
    assert stack.n_residual_calls == 10
    return np.stack([a for _, a in stack.residual_log])


@pytest.mark.parametrize("base_action", [False, True])
def test_at_deployment_only_the_blind_residual_ignores_the_base_command(base_action):
    from crdagger.sim.tasks import get_task

    task = get_task("gear-insert")
    physics = task.make_physics(task.test_case(0))
    task.reset(physics, np.random.default_rng(0))
    torch.manual_seed(0)
    cfg = DiffusionConfig(
        obs_dim=task.obs_dim, embed_dim=16, encoder_hidden=(16,), down_dims=(8, 16), n_groups=4
    )
    net = DiffusionPolicy(cfg)
    obs = torch.as_tensor(task.observe(physics, np.random.default_rng(0)), dtype=torch.float32)
    spread = torch.randn(64, task.obs_dim) * 0.01
    net.fit_normalizers(obs + spread, torch.randn(64, 9) * 0.1)  # untrained, but usable
    res = CompliantResidualPolicy(
        ResidualConfig(embed_dim=16, use_force=False, base_action=base_action, hidden=32)
    )
    runner = ResidualRunner(res, ResidualTiming(lookahead_s=0.0))
    assert runner.base_action is base_action
    a = _residual_outputs(task, physics, BasePolicy(net), runner)
    b = _residual_outputs(task, physics, _Shifted(net), runner)
    if base_action:  # the compliant residual's pose input is relative to the command
        assert np.abs(a - b).max() > 1e-4
    else:
        np.testing.assert_array_equal(a, b)


class _ShiftedRef:
    """A real store whose recorded base command (``robot/pose_ref``) reads SHIFT away."""

    def __init__(self, store):
        self._store = store

    def __getattr__(self, name):
        return getattr(self._store, name)

    def read(self, i, stream, fields=None):
        out = self._store.read(i, stream, fields) if fields else self._store.read(i, stream)
        if stream == "robot" and "pose_ref" in out:
            out = dict(out)
            out["pose_ref"] = np.asarray(out["pose_ref"]).copy()
            out["pose_ref"][:, :3] += SHIFT
        return out


def test_in_training_only_the_blind_residual_ignores_the_base_command(home, make_store):
    from crdagger.training.residual import ensure_labels
    from crdagger.training.residual_data import ResidualDataConfig, build_residual_data

    d = home / "data" / "stores" / "synthetic"
    demos = make_store(d / "demos-20250101T000000000000Z.zarr", n=3)
    corr = make_store(d / "corr.zarr", n=2, mode="delta", offset_m=(0, 0, 0.01))
    req = resolve_request("base", task="synthetic", data=[demos], fit=FitConfig(max_steps=1))
    train(req)
    base = BasePolicy.load(req.out_dir)
    store = ensure_labels(corr, "whole-episode", 20.0)
    for base_action in (False, True):
        cfg = ResidualDataConfig(use_force=False, base_action=base_action)
        a = build_residual_data([store], base, cfg, "synthetic")
        b = build_residual_data([_ShiftedRef(store)], base, cfg, "synthetic")
        assert torch.equal(a.embedding, b.embedding) and torch.equal(a.actions, b.actions)
        if base_action:
            assert (a.poses - b.poses).abs().max() > 1e-3
        else:
            assert torch.equal(a.poses, b.poses)
            ident = torch.tensor([0, 0, 0, 1, 0, 0, 0, 1, 0.0])
            torch.testing.assert_close(a.poses[:, -1], ident.expand_as(a.poses[:, -1]))


def test_cli_trains_the_blind_arm_and_the_checkpoint_says_so(home, make_store):
    d = home / "data" / "stores" / "synthetic"
    make_store(d / "demos-20250101T000000000000Z.zarr", n=3)
    make_store(
        d / "corrections-20250101T000000000000Z.zarr", n=2, mode="delta", offset_m=(0, 0, 0.01)
    )
    fast = ["--max-steps", "2", "--batch-size", "16", "--threads", "1", "--no-track", "--json"]
    r = CliRunner().invoke(app, ["train", "--method", "base", "--task", "synthetic", *fast])
    assert r.exit_code == 0, r.output
    args = ["train", "--method", "residual", "--no-base-action", "--lookahead-ms", "20"]
    r = CliRunner().invoke(app, [*args, "--task", "synthetic", *fast])
    assert r.exit_code == 0, r.output
    ckpt = json.loads(r.stdout)["checkpoint"]
    assert read_checkpoint(ckpt).model_config["base_action"] is False
    assert ResidualRunner.load(ckpt).base_action is False
    request = json.loads((read_checkpoint(ckpt).path / "train_request.json").read_text())
    assert request["options"]["base_action"] is False
    r = CliRunner().invoke(app, ["train", "--method", "base", "--no-base-action"])
    assert r.exit_code == 2 and "--no-base-action is a residual option" in " ".join(
        r.output.split()
    )
