"""Normaliser, checkpoint round trip, refusal of foreign checkpoints, the runtime API."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from crdagger.policies.base import BasePolicy, ObsHistory
from crdagger.policies.checkpoint import (
    CheckpointError,
    load_policy,
    read_checkpoint,
    save_policy,
)
from crdagger.policies.diffusion import DiffusionConfig, DiffusionPolicy
from crdagger.policies.normalizer import Normalizer

SMALL = {"down_dims": (16, 32), "embed_dim": 32, "encoder_hidden": (32,), "step_embed_dim": 16}


def _policy(obs_dim: int = 5, seed: int = 0) -> DiffusionPolicy:
    torch.manual_seed(seed)
    m = DiffusionPolicy(DiffusionConfig(obs_dim=obs_dim, **SMALL))
    g = torch.Generator().manual_seed(seed)
    act = torch.randn(200, 9, generator=g) * 0.05
    act[:, 3:] = torch.tensor([1.0, 0, 0, 0, 1, 0])  # identity rotation rows
    m.fit_normalizers(torch.randn(200, obs_dim, generator=g), act)
    return m


def _save(m: DiffusionPolicy, d, task: str = "gear-insert"):
    return save_policy(
        d,
        m,
        kind="diffusion",
        model_config=m.config,
        task=task,
        obs_spec={"fields": [["obs", m.config.obs_dim]], "width": m.config.obs_dim, "n_steps": 2},
        action_spec={"fields": [["tcp_pose9", 9]], "width": 9, "horizon": 32, "dt_s": 0.1},
        method="base",
        seed=0,
        data=[{"path": "/x.zarr", "digest": "sha256:00"}],
    )


def test_normalizer_maps_data_to_unit_box_and_keeps_constant_features_finite():
    x = torch.tensor([[0.0, 5.0, 2.0], [1.0, 5.0, 4.0], [0.5, 5.0, 3.0]])
    n = Normalizer(3).fit(x)
    y = n.normalize(x)
    assert torch.allclose(y[:, 0], torch.tensor([-1.0, 1.0, 0.0]))
    assert torch.allclose(y[:, 1], torch.zeros(3))  # constant: centred, not divided by ~0
    assert torch.allclose(n.unnormalize(y), x)
    assert {"center", "half_range", "fitted"} <= set(n.state_dict())
    with pytest.raises(RuntimeError, match="before fit"):
        Normalizer(3).normalize(x)


def test_saved_and_reloaded_policy_gives_identical_actions(tmp_path):
    m = _policy()
    d = _save(m, tmp_path / "ckpt")
    hist = np.random.default_rng(0).normal(size=(2, 5)).astype(np.float32)
    a = BasePolicy(m, seed=7).act(hist)
    b = BasePolicy.load(d, expect_task="gear-insert", seed=7).act(hist)
    assert a.shape == (32, 4, 4)
    np.testing.assert_array_equal(a, b)
    # the same explicit noise gives the same plan whatever the seed
    z = np.random.default_rng(1).normal(size=(32, 9))
    np.testing.assert_array_equal(
        BasePolicy(m, seed=1).act(hist, z), BasePolicy(m, seed=2).act(hist, z)
    )
    # normaliser statistics travel with the weights
    loaded = load_policy(d)
    assert torch.equal(loaded.action_normalizer.center, m.action_normalizer.center)
    assert not loaded.training


def test_checkpoint_for_another_task_or_obs_width_is_refused(tmp_path):
    d = _save(_policy(obs_dim=5), tmp_path / "ckpt", task="book-flip")
    with pytest.raises(CheckpointError, match="trained for task 'book-flip', not 'gear-insert'"):
        load_policy(d, expect_task="gear-insert")
    with pytest.raises(CheckpointError, match="width 5 .*has width 12"):
        BasePolicy.load(d, expect_obs_width=12)
    with pytest.raises(CheckpointError, match="not a checkpoint"):
        load_policy(tmp_path)
    info = read_checkpoint(d)
    assert info.task == "book-flip" and info.obs_width == 5 and info.data[0]["digest"]
    assert json.loads((d / "config.json").read_text())["versions"]["torch"] == torch.__version__


class _Evil:
    def __reduce__(self):
        return (print, ("this would run on load",))


def test_weights_are_never_unpickled_as_objects(tmp_path):
    d = _save(_policy(), tmp_path / "ckpt")
    torch.save({"x": _Evil()}, d / "weights.pt")
    with pytest.raises(CheckpointError, match="does not load"):
        load_policy(d)


def test_plan_is_valid_poses_with_documented_timing_and_history_padding():
    p = BasePolicy(_policy(), seed=0)
    h = ObsHistory(2, 5)
    first = h.push(np.arange(5))
    np.testing.assert_array_equal(first[0], first[1])  # start: first frame repeated
    hist = h.push(np.arange(5) + 1)
    np.testing.assert_array_equal(hist[1], np.arange(5) + 1)
    T = p.act(hist)
    R = T[:, :3, :3]
    np.testing.assert_allclose(
        R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-9
    )
    np.testing.assert_allclose(p.action_offsets_s[[0, -1]], [0.1, 3.2])
    assert p.n_action_steps == 12 and p.horizon == 32
    assert p.encode(hist).shape == (32,) and p.encode(hist[None].repeat(3, 0)).shape == (3, 32)
    p.reset()
    a = p.act(hist)
    p.reset()
    np.testing.assert_array_equal(a, p.act(hist))  # reset re-seeds: episodes replay
    with pytest.raises(ValueError, match=r"obs_history must be \(2, 5\)"):
        p.act(np.zeros((3, 5)))


def test_default_size_and_shapes():
    m = DiffusionPolicy(DiffusionConfig(obs_dim=12))
    assert 1.0e6 < m.n_parameters() < 2.0e6  # sized for 2 CPU cores (see DiffusionConfig)
    m.fit_normalizers(torch.randn(10, 12), torch.randn(10, 9))
    assert m.encode(torch.zeros(4, 2, 12)).shape == (4, 256)
    loss, terms = m.compute_loss({"obs": torch.zeros(4, 2, 12), "action": torch.zeros(4, 32, 9)})
    assert loss.ndim == 0 and "loss" in terms
    m.freeze_encoder()
    assert m.n_parameters(trainable_only=True) == m.n_parameters() - sum(
        p.numel() for p in m.encoder.parameters()
    )


def test_a_residual_checkpoint_loads_in_a_fresh_interpreter(tmp_path):
    """``load_policy`` knows every kind the package writes, whatever was imported before."""
    import subprocess
    import sys

    from crdagger.policies.residual import CompliantResidualPolicy, ResidualConfig

    torch.manual_seed(0)
    m = CompliantResidualPolicy(ResidualConfig(embed_dim=8))
    m.fit_normalizer(torch.randn(50, 3, 9), torch.randn(50, 5, 15), torch.randn(50, 32, 6))
    save_policy(
        tmp_path / "r",
        m,
        kind="residual",
        model_config=m.config,
        task="gear-insert",
        obs_spec={},
        action_spec={},
        method="compliant-residual",
        seed=0,
    )
    code = (
        "import sys, torch; from crdagger.policies.checkpoint import load_policy; "
        "m = load_policy(sys.argv[1]); print(type(m).__name__, m.config.action_dim)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path / "r")], capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["CompliantResidualPolicy", "15"]
