"""The denoiser learns a multi-modal trajectory distribution (what an MSE regressor cannot)."""

from __future__ import annotations

import numpy as np
import torch

from crdagger.policies.diffusion import DiffusionConfig, DiffusionPolicy
from crdagger.training.fit import FitCallback, FitConfig, TensorBatches, fit

H = 16


def _toy(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """obs o in {-1, 0, +1}; trajectory s * ramp with s = sign(o), or s = +-1 at random for
    o = 0 (two modes); 1-D actions, small noise."""
    g = torch.Generator().manual_seed(seed)
    o = torch.randint(-1, 2, (n,), generator=g).float()
    coin = torch.randint(0, 2, (n,), generator=g).float() * 2 - 1
    s = torch.where(o == 0, coin, o)
    ramp = torch.linspace(0.1, 1.0, H)
    a = s[:, None] * ramp[None, :] + 0.01 * torch.randn(n, H, generator=g)
    return o[:, None, None].expand(n, 2, 1).clone(), a[:, :, None]


class _Losses(FitCallback):
    def __init__(self):
        self.losses: list[float] = []

    def on_step(self, step, metrics):
        self.losses.append(metrics["loss"])


def test_ddpm_training_reduces_loss_and_ddim_samples_land_on_both_modes(tmp_path):
    torch.manual_seed(0)
    cfg = DiffusionConfig(
        obs_dim=1,
        action_dim=1,
        horizon=H,
        n_action_steps=4,
        down_dims=(32, 64),
        embed_dim=32,
        encoder_hidden=(32,),
        step_embed_dim=32,
    )
    model = DiffusionPolicy(cfg)
    obs, act = _toy(1024, seed=1)
    model.fit_normalizers(obs, act)
    losses = _Losses()
    fit(
        model,
        TensorBatches(obs=obs, action=act),
        None,
        FitConfig(
            epochs=40,
            batch_size=128,
            lr=3e-3,
            warmup_steps=20,
            num_threads=1,
            checkpoint_every=10**6,
        ),
        tmp_path,
        save_model=lambda m, d, s: None,
        callbacks=[losses],
    )
    first, last = np.mean(losses.losses[:30]), np.mean(losses.losses[-30:])
    assert last < 0.5 * first, (first, last)

    model.eval()
    ramp = torch.linspace(0.1, 1.0, H)
    g = torch.Generator().manual_seed(123)
    for o, allowed in ((-1.0, (-1,)), (1.0, (1,)), (0.0, (-1, 1))):
        x = model.sample(torch.full((100, 2, 1), o), generator=g)[:, :, 0]
        dist = torch.stack([(x - s * ramp).abs().mean(dim=1) for s in (-1, 1)], dim=1)
        nearest = torch.tensor([-1, 1])[dist.argmin(dim=1)]
        # samples sit on one of the two modes (the modes are 1.1 apart, the mean line 0.55
        # from each): what an MSE regressor would predict for o = 0 is excluded
        d = dist.min(dim=1).values
        assert float(d.median()) < 0.05 and float(d.quantile(0.9)) < 0.2, d
        share_up = float((nearest == 1).float().mean())
        if allowed == (-1, 1):
            assert 0.2 < share_up < 0.8, share_up  # both modes, roughly balanced
        else:
            assert abs(share_up - (1.0 if allowed == (1,) else 0.0)) <= 0.03, share_up
