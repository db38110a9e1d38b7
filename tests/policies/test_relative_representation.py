"""The relative representation: tool-relative actions (per-index normalised) and observations.

The runtime API is unchanged: ``sample`` / ``BasePolicy.act`` return absolute poses, so the
checks here are that the conversions are exact inverses, that the denoiser's training target
decodes back to the labels, that a plan moves rigidly with the scene (translation equivariance:
what makes a board raised 3 cm at test look like the training boards), and that checkpoints
with and without the new fields load as what they are.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from crdagger import geometry
from crdagger.policies.base import BasePolicy
from crdagger.policies.checkpoint import load_policy, save_policy
from crdagger.policies.diffusion import (
    DiffusionConfig,
    DiffusionPolicy,
    relative_layout,
    rotation_6d_to_matrix,
)

SMALL = {"down_dims": (16, 32), "embed_dim": 32, "encoder_hidden": (32,), "step_embed_dim": 16}
GEAR_FIELDS = [["tool_pose9", 9], ["axis_pos", 3]]
BOOK_FIELDS = [
    ["tool_pose9", 9],
    ["book0_edge_pose9", 9],
    ["book0_present", 1],
    ["book1_edge_pose9", 9],
    ["book1_present", 1],
]


def _random_pose9(g: np.random.Generator, shape: tuple[int, ...], scale: float = 0.1) -> np.ndarray:
    R = np.linalg.qr(g.normal(size=(*shape, 3, 3)))[0]
    R = R * np.sign(np.linalg.det(R))[..., None, None]  # proper rotations
    T = geometry.make_pose(g.normal(scale=scale, size=(*shape, 3)), R)
    return geometry.matrix_to_pose9(T).astype(np.float32)


def _gear_samples(n: int = 64, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Synthetic gear-like samples: obs = [tool pose9, axis position] x 2 frames; labels:
    poses that converge from the tool onto a point above the axis."""
    g = np.random.default_rng(seed)
    tool = _random_pose9(g, (n,), 0.05)
    axis = g.normal(scale=0.05, size=(n, 3)).astype(np.float32)
    f = np.concatenate([tool, axis], axis=1)
    obs = np.stack([f + g.normal(scale=1e-3, size=f.shape).astype(np.float32), f], axis=1)
    w = np.linspace(0.05, 1.0, 32)[None, :, None]
    act = np.repeat(tool[:, None], 32, axis=1)
    act[..., :3] = (1 - w) * tool[:, None, :3] + w * (axis[:, None] + [0, 0, 0.01])
    return torch.from_numpy(obs), torch.from_numpy(act.astype(np.float32))


def _rel_policy(seed: int = 0, **over) -> DiffusionPolicy:
    torch.manual_seed(seed)
    cfg = DiffusionConfig(obs_dim=12, **SMALL, **{**relative_layout(GEAR_FIELDS), **over})
    m = DiffusionPolicy(cfg)
    obs, act = _gear_samples(seed=seed)
    m.fit_normalizers(obs, act)
    return m.eval()


def test_relative_layout_names_the_position_slots_and_their_presence_flags():
    gear = relative_layout(GEAR_FIELDS)
    assert gear["action_frame"] == "tcp" and gear["obs_frame"] == "tool"
    assert gear["action_norm"] == "per_index" and gear["tool_pose_index"] == 0
    assert gear["rel_positions"] == [[0, -1], [9, -1]] and gear["obs_rotations"] == [3]
    book = relative_layout(BOOK_FIELDS)
    assert book["rel_positions"] == [[0, -1], [9, 18], [19, 28]]
    assert book["obs_rotations"] == [3, 12, 22]
    assert relative_layout([["obs", 5]]) == {}  # no tool pose: the legacy world frame
    assert DiffusionConfig(obs_dim=5).legacy


def test_action_conversion_round_trips_and_the_training_target_decodes_to_the_labels():
    m = _rel_policy()
    obs, act = _gear_samples(seed=3)
    y = m.to_model_action(obs, act)
    torch.testing.assert_close(m.from_model_action(obs, y), act, atol=2e-6, rtol=0)
    # the relative rotation of the label equal to the tool's own rotation is the identity
    y_rot = rotation_6d_to_matrix(y[:, 0, 3:])
    torch.testing.assert_close(y_rot, torch.eye(3).expand_as(y_rot), atol=1e-5, rtol=0)
    # per-index statistics: one (centre, half range) per (time index, dimension)
    assert m.action_normalizer.dim == 32 * 9
    nb = m.noisy_batch({"obs": obs, "action": act}, torch.Generator().manual_seed(0))
    x0 = m._unnormalize_action(nb.x0)
    torch.testing.assert_close(m.from_model_action(obs, x0), act, atol=2e-6, rtol=0)


def test_torch_6d_rotation_matches_numpy_geometry():
    r6 = np.random.default_rng(0).normal(size=(20, 6))
    np.testing.assert_allclose(
        rotation_6d_to_matrix(torch.from_numpy(r6)).numpy(),
        geometry.rotation_6d_to_matrix(r6),
        atol=1e-12,
    )


def test_act_returns_absolute_poses_that_move_rigidly_with_the_scene():
    """Shift the tool and the axis by the same vector: the encoder input is unchanged, so the
    plan (same noise) is the same plan shifted by that vector — absolute poses, world frame."""
    m = _rel_policy()
    obs, _ = _gear_samples(n=1, seed=5)
    hist = obs[0].numpy()
    # Positions on a 2^-16 m grid and a shift of whole grid steps: the float32 sums are exact,
    # so the encoder sees bit-identical inputs (an untrained net amplifies rounding otherwise).
    for i in (0, 9):
        hist[:, i : i + 3] = np.round(hist[:, i : i + 3] * 2**16) / 2**16
    shift = np.array([0.03125, -0.015625, 0.03125], dtype=np.float32)  # ~ a board raised 3 cm
    moved = hist.copy()
    moved[:, 0:3] += shift
    moved[:, 9:12] += shift
    z = np.random.default_rng(1).normal(size=(32, 9)).astype(np.float32)
    policy = BasePolicy(m, seed=0)
    a, b = policy.act(hist, z), policy.act(moved, z)
    assert a.shape == (32, 4, 4)
    np.testing.assert_allclose(b[:, :3, 3], a[:, :3, 3] + shift, atol=1e-6)
    np.testing.assert_allclose(b[:, :3, :3], a[:, :3, :3], atol=1e-6)
    np.testing.assert_allclose(
        np.swapaxes(a[:, :3, :3], 1, 2) @ a[:, :3, :3],
        np.broadcast_to(np.eye(3), (32, 3, 3)),
        atol=1e-5,
    )
    # the residual's embedding is translation invariant too
    np.testing.assert_array_equal(policy.encode(hist), policy.encode(moved))


def test_absent_slots_stay_zero_in_the_tool_frame():
    cfg = DiffusionConfig(obs_dim=29, **SMALL, **relative_layout(BOOK_FIELDS))
    m = DiffusionPolicy(cfg)
    obs = torch.zeros(1, 2, 29)
    obs[:, :, 0:3] = torch.tensor([0.1, 0.2, 0.3])
    obs[:, :, 9:12] = torch.tensor([0.15, 0.2, 0.1])
    obs[:, :, 18] = 1.0  # book 0 present, book 1 absent (all zeros)
    x = m.transform_obs(obs)
    torch.testing.assert_close(x[0, -1, 0:3], torch.zeros(3))
    torch.testing.assert_close(x[0, -1, 9:12], torch.tensor([0.05, 0.0, -0.2]))
    assert torch.all(x[:, :, 19:29] == 0)


def test_relative_checkpoint_round_trips_and_legacy_config_loads_as_world_frame(tmp_path):
    m = _rel_policy()

    def save(model, d):
        return save_policy(
            d,
            model,
            kind="diffusion",
            model_config=model.config,
            task="gear-insert",
            obs_spec={"fields": GEAR_FIELDS, "width": 12, "n_steps": 2},
            action_spec={"fields": [["tcp_pose9", 9]], "width": 9, "horizon": 32, "dt_s": 0.1},
            method="base",
            seed=0,
        )

    d = save(m, tmp_path / "rel")
    loaded = load_policy(d)
    assert loaded.config == m.config and not loaded.config.legacy
    hist = _gear_samples(n=1, seed=2)[0][0].numpy()
    np.testing.assert_array_equal(
        BasePolicy(m, seed=3).act(hist), BasePolicy(loaded, seed=3).act(hist)
    )

    # A checkpoint written before the relative representation (no such keys) loads as the
    # absolute world-frame model it is.
    torch.manual_seed(0)
    old = DiffusionPolicy(DiffusionConfig(obs_dim=12, **SMALL))
    old.fit_normalizers(torch.randn(50, 12), torch.randn(50, 9))
    d_old = save(old, tmp_path / "old")
    doc = json.loads((d_old / "config.json").read_text())
    new_keys = ("action_frame", "action_norm", "obs_frame", "tool_pose_index", "rel_positions")
    for k in (*new_keys, "rot_half_range_floor", "obs_rotations"):
        doc["model_config"].pop(k)
    (d_old / "config.json").write_text(json.dumps(doc))
    again = load_policy(d_old)
    assert again.config.legacy and again.action_normalizer.dim == 9


def test_relative_normalisers_need_whole_samples():
    cfg = DiffusionConfig(obs_dim=12, **SMALL, **relative_layout(GEAR_FIELDS))
    with pytest.raises(ValueError, match="samples"):
        DiffusionPolicy(cfg).fit_normalizers(torch.randn(10, 12), torch.randn(10, 9))
    with pytest.raises(ValueError, match="pose9"):
        DiffusionConfig(obs_dim=12, action_dim=3, horizon=32, action_frame="tcp")


def test_trailing_ddim_starts_from_pure_noise_and_old_configs_keep_leading():
    from crdagger.policies.diffusion import DDIMSampler, cosine_betas

    ac = torch.cumprod(1 - cosine_betas(100), dim=0)
    trailing = DDIMSampler(ac, 16, True, "trailing").timesteps
    assert trailing[0] == 99 and len(trailing) == 16 and trailing == sorted(trailing)[::-1]
    assert DDIMSampler(ac, 16, True, "leading").timesteps[0] == 90
    assert DiffusionConfig(obs_dim=3).timestep_spacing == "trailing"
    old = DiffusionConfig(obs_dim=3).to_json()
    old.pop("timestep_spacing")
    assert DiffusionConfig.from_json(old).timestep_spacing == "leading"
