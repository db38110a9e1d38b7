"""The wrist-camera image encoder of the diffusion base (issue 15 item 3): the spatial-softmax
keypoints in closed form, GroupNorm's per-frame independence, the image policy's shapes and
errors, the training-time shift, gradients reaching the CNN, the checkpoint round trip, low-dim
checkpoints written before the image fields loading unchanged, and the runtime handle
(observe with a frame, batched plans and embeddings over episodes). Tiny images and nets."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from crdagger.policies.base import BasePolicy, ObsFrames, stack_histories
from crdagger.policies.checkpoint import load_policy, save_policy
from crdagger.policies.diffusion import DiffusionConfig, DiffusionPolicy
from crdagger.policies.nets import ImageEncoder, SpatialSoftmax, spatial_expectation

HW = (32, 32)
TINY = {
    "down_dims": (16, 32),
    "embed_dim": 16,
    "encoder_hidden": (32,),
    "step_embed_dim": 16,
    "image_shape": (*HW, 3),
    "image_channels": (8, 16),
    "image_keypoints": 4,
    "image_feature_dim": 8,
}
OBS_DIM = 5


def _policy(seed: int = 0, **kw) -> DiffusionPolicy:
    torch.manual_seed(seed)
    m = DiffusionPolicy(DiffusionConfig(obs_dim=OBS_DIM, **{**TINY, **kw}))
    g = torch.Generator().manual_seed(seed)
    act = torch.randn(200, 9, generator=g) * 0.05
    act[:, 3:] = torch.tensor([1.0, 0, 0, 0, 1, 0])
    m.fit_normalizers(torch.randn(200, OBS_DIM, generator=g), act)
    return m.eval()


def _images(b: int, seed: int = 0, to: int = 2) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (b, to, *HW, 3), generator=g, dtype=torch.uint8)


def _save(m: DiffusionPolicy, d):
    return save_policy(
        d,
        m,
        kind="diffusion",
        model_config=m.config,
        task="gear-insert",
        obs_spec={"fields": [["obs", OBS_DIM]], "width": OBS_DIM, "n_steps": 2},
        action_spec={"fields": [["tcp_pose9", 9]], "width": 9, "horizon": 32, "dt_s": 0.1},
        method="base",
        seed=0,
    )


# -- the blocks ---------------------------------------------------------------------------------
def test_spatial_expectation_is_the_peak_or_the_centre():
    logits = torch.zeros(1, 3, 5, 7)
    logits[0, 0, 1, 6] = 50.0  # row 1 of 5, column 6 of 7 (the right edge)
    logits[0, 2, 4, 0] = 50.0  # bottom-left corner
    kp = spatial_expectation(logits, torch.tensor(1.0))
    assert kp.shape == (1, 3, 2)
    np.testing.assert_allclose(kp[0, 0].numpy(), [1.0, -0.5], atol=1e-5)
    np.testing.assert_allclose(kp[0, 1].numpy(), [0.0, 0.0], atol=1e-6)  # a flat map
    np.testing.assert_allclose(kp[0, 2].numpy(), [-1.0, 1.0], atol=1e-5)
    # A hotter softmax spreads the mass: the keypoint moves toward the centre.
    two = torch.zeros(1, 1, 5, 7)
    two[0, 0, 2, 6] = 1.0
    cold = spatial_expectation(two, torch.tensor(0.01))[0, 0, 0]
    hot = spatial_expectation(two, torch.tensor(10.0))[0, 0, 0]
    assert cold > 0.99 and 0 < hot < 0.1


def test_spatial_softmax_module_shape_and_learned_temperature():
    layer = SpatialSoftmax(in_channels=6, n_keypoints=4)
    out = layer(torch.randn(3, 6, 8, 8))
    assert out.shape == (3, 8) and out.abs().max() <= 1.0
    out.sum().backward()
    assert layer.log_temperature.grad is not None


def test_image_encoder_shapes_and_groupnorm_keeps_frames_independent():
    torch.manual_seed(0)
    enc = ImageEncoder(HW, channels=(8, 16), n_keypoints=4, feature_dim=8).train()
    x = torch.rand(4, 3, *HW) * 2 - 1
    out = enc(x)
    assert out.shape == (4, 8)
    # GroupNorm normalises each frame by its own statistics (BatchNorm would not): a frame's
    # features do not depend on which frames share its batch, even in training mode.
    other = x.clone()
    other[1:] = torch.rand(3, 3, *HW) * 10
    torch.testing.assert_close(enc(other)[0], out[0], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(enc(x[:1])[0], out[0], rtol=1e-5, atol=1e-6)
    assert any(isinstance(m, torch.nn.GroupNorm) for m in enc.modules())
    assert not any(isinstance(m, torch.nn.modules.batchnorm._BatchNorm) for m in enc.modules())
    with pytest.raises(ValueError, match=r"image must be \(N, 3, 32, 32\)"):
        enc(torch.zeros(2, 3, 16, 16))


def test_config_validation_and_json_round_trip():
    c = DiffusionConfig(obs_dim=OBS_DIM, **TINY)
    back = DiffusionConfig.from_json(json.loads(json.dumps(c.to_json())))
    assert back == c and back.image_shape == (32, 32, 3)
    with pytest.raises(ValueError, match="image_shape"):
        DiffusionConfig(obs_dim=OBS_DIM, image_shape=(32, 32, 1))
    with pytest.raises(ValueError, match="divisible"):
        DiffusionConfig(obs_dim=OBS_DIM, image_shape=(32, 32, 3), image_channels=(12,))
    with pytest.raises(ValueError, match="image_shift_px"):
        DiffusionConfig(obs_dim=OBS_DIM, image_shape=(32, 32, 3), image_shift_px=16)


# -- the image policy ----------------------------------------------------------------------------
def test_image_policy_shapes_and_refusals():
    m = _policy()
    obs = torch.randn(3, 2, OBS_DIM)
    img = _images(3)
    assert m.encode(obs, img).shape == (3, 16)
    assert m.sample(obs, image=img, num_inference_steps=2).shape == (3, 32, 9)
    with pytest.raises(ValueError, match="sees the wrist camera"):
        m.encode(obs)
    with pytest.raises(ValueError, match=r"image must be \(3, 2, 32, 32, 3\) uint8"):
        m.encode(obs, img.float())
    low = DiffusionPolicy(DiffusionConfig(obs_dim=OBS_DIM, down_dims=(16, 32)))
    assert low.image_encoder is None
    with pytest.raises(ValueError, match="no image input"):
        low.encode(obs, img)
    # The embedding depends on the pixels: the residual sees what the camera sees.
    assert not torch.allclose(m.encode(obs, img), m.encode(obs, _images(3, seed=1)))


def test_the_cnn_trains_end_to_end_with_the_diffusion_loss():
    m = _policy().train()
    batch = {
        "obs": torch.randn(4, 2, OBS_DIM),
        "action": torch.randn(4, 32, 9) * 0.05,
        "image": _images(4),
    }
    loss, _ = m.compute_loss(batch, torch.Generator().manual_seed(0))
    loss.backward()
    grads = [p.grad for p in m.image_encoder.parameters()]
    assert all(g is not None for g in grads) and sum(float(g.abs().sum()) for g in grads) > 0
    m.freeze_encoder()
    assert not any(p.requires_grad for p in m.image_encoder.parameters())


def test_training_shifts_each_sample_by_one_offset_and_inference_never():
    m = _policy(image_shift_px=3)
    batch = {
        "obs": torch.randn(6, 2, OBS_DIM),
        "action": torch.zeros(6, 32, 9),
        "image": _images(6),
    }
    batch["action"][..., 3] = batch["action"][..., 7] = 1.0
    plain = (batch["image"].permute(0, 1, 4, 2, 3).float() * (2 / 255) - 1).numpy()
    m.eval()
    np.testing.assert_array_equal(m.noisy_batch(batch, torch.Generator()).image.numpy(), plain)
    m.train()
    a = m.noisy_batch(batch, torch.Generator().manual_seed(5)).image.numpy()
    b = m.noisy_batch(batch, torch.Generator().manual_seed(5)).image.numpy()
    np.testing.assert_array_equal(a, b)  # seeded: a resumed run draws the same shifts
    assert a.shape == plain.shape and not np.array_equal(a, plain)
    p, H = 3, HW[0]
    for s in range(6):  # the interior is the frame translated by one (dy, dx) for both frames
        found = [
            (dy, dx)
            for dy in range(-p, p + 1)
            for dx in range(-p, p + 1)
            if np.array_equal(
                a[s, :, :, p : H - p, p : H - p],
                plain[s, :, :, p + dy : H - p + dy, p + dx : H - p + dx],
            )
        ]
        assert found, f"sample {s} is not a shifted copy"


def test_image_checkpoint_round_trip_gives_identical_actions(tmp_path):
    m = _policy(seed=3)
    _save(m, tmp_path / "ckpt")
    back = load_policy(tmp_path / "ckpt", expect_kind="diffusion")
    assert back.config == m.config
    obs, img = torch.randn(2, 2, OBS_DIM), _images(2)
    noise = torch.randn(2, 32, 9)
    torch.testing.assert_close(
        back.sample(obs, image=img, noise=noise), m.sample(obs, image=img, noise=noise)
    )


def test_a_lowdim_checkpoint_written_before_the_image_fields_loads_unchanged(tmp_path):
    torch.manual_seed(0)
    low = DiffusionPolicy(DiffusionConfig(obs_dim=OBS_DIM, down_dims=(16, 32), embed_dim=16))
    g = torch.Generator().manual_seed(0)
    act = torch.randn(100, 9, generator=g) * 0.05
    act[:, 3:] = torch.tensor([1.0, 0, 0, 0, 1, 0])
    low.fit_normalizers(torch.randn(100, OBS_DIM, generator=g), act)
    d = _save(low, tmp_path / "old")
    # As written before this change: no image_* keys, and no image weights.
    doc = json.loads((d / "config.json").read_text())
    doc["model_config"] = {k: v for k, v in doc["model_config"].items() if "image" not in k}
    (d / "config.json").write_text(json.dumps(doc))
    state = torch.load(d / "weights.pt", weights_only=True)
    assert not any("image" in k for k in state)
    back = load_policy(d)
    assert back.config.image_shape is None and back.image_encoder is None
    obs, noise = torch.randn(2, 2, OBS_DIM), torch.randn(2, 32, 9)
    torch.testing.assert_close(back.sample(obs, noise=noise), low.eval().sample(obs, noise=noise))
    assert BasePolicy(back).image_shape is None


# -- the runtime handle --------------------------------------------------------------------------
def _frame(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (*HW, 3), dtype=np.uint8)


def test_observe_keeps_frames_with_observations_padded_like_training():
    policy = BasePolicy(_policy())
    policy.reset()
    with pytest.raises(ValueError, match="sees the wrist camera"):
        policy.observe(np.zeros(OBS_DIM))
    with pytest.raises(ValueError, match=r"camera frame must be \(32, 32, 3\) uint8"):
        policy.observe(np.zeros(OBS_DIM), image=np.zeros((16, 16, 3), np.uint8))
    policy.reset()
    f0, f1 = _frame(0), _frame(1)
    h = policy.observe(np.zeros(OBS_DIM), image=f0)
    assert isinstance(h, ObsFrames) and h.image.shape == (2, *HW, 3)
    np.testing.assert_array_equal(h.image[0], f0)  # the first frame repeated, as in training
    np.testing.assert_array_equal(h.image[1], f0)
    f0_copy = f0.copy()
    f0[:] = 0  # the runtime reuses its frame buffer: the history kept its own copy
    h = policy.observe(np.ones(OBS_DIM), image=f1)
    np.testing.assert_array_equal(h.image[0], f0_copy)
    np.testing.assert_array_equal(h.image[1], f1)
    np.testing.assert_array_equal(h.lowdim[:, 0], [0.0, 1.0])
    assert policy.act(h).shape == (32, 4, 4) and policy.encode(h).shape == (16,)
    with pytest.raises(ValueError, match="ObsFrames"):
        policy.act(h.lowdim)
    # A low-dim base ignores a frame, so one runtime call serves both kinds.
    low = BasePolicy(DiffusionPolicy(DiffusionConfig(obs_dim=OBS_DIM, down_dims=(16, 32))))
    assert low.observe(np.zeros(OBS_DIM), image=f1).shape == (2, OBS_DIM)


def test_batched_plans_and_embeddings_over_episodes_match_one_at_a_time():
    model = _policy()
    policies = [BasePolicy(model, seed=s) for s in range(3)]
    hists = []
    for k, p in enumerate(policies):
        p.reset()
        p.observe(np.full(OBS_DIM, 0.1 * k), image=_frame(k))
        hists.append(p.observe(np.full(OBS_DIM, 0.2 * k), image=_frame(10 + k)))
    stacked = stack_histories(hists)
    assert stacked.lowdim.shape == (3, 2, OBS_DIM) and stacked.image.shape == (3, 2, *HW, 3)
    embs = BasePolicy.encode_episodes(policies, hists)
    for k in range(3):
        np.testing.assert_allclose(embs[k], policies[k].encode(hists[k]), rtol=1e-5, atol=1e-6)
    # Each episode's history pairs with its own frames and noise: the batched plan is one
    # network call on the stacked histories (an untrained net's 16 DDIM steps amplify the
    # batch's float rounding to ~1e-3, so compare against that call, not one at a time).
    plans = BasePolicy.act_episodes(policies, hists)
    for p in policies:
        p.reset()
    noise = torch.cat([p.draw_noise() for p in policies])
    want = model.sample(
        torch.from_numpy(stacked.lowdim), image=torch.from_numpy(stacked.image), noise=noise
    )
    np.testing.assert_array_equal(plans[:, :, :3, 3], want[..., :3].double().numpy())
    # A batch of one is act bit for bit.
    policies[1].reset()
    one = BasePolicy.act_episodes([policies[1]], [hists[1]])[0]
    policies[1].reset()
    np.testing.assert_array_equal(one, policies[1].act(hists[1]))
