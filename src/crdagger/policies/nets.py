"""Network blocks of the diffusion base policy: the observation encoder and the conditional
1-D temporal U-Net (after Diffusion Policy's ``ConditionalUnet1D``, Chi et al. 2023).

Why a temporal U-Net and not a transformer on 2 CPU cores: every layer is a 1-D convolution over
32 time steps (cost linear in the horizon, well served by oneDNN), it has no attention or
positional-encoding hyper-parameters to tune, Diffusion Policy found it the robust default on
low-dimensional tasks, and it is what the authors' base policy uses (DESIGN.md §5). The down
path halves the horizon twice (32 -> 16 -> 8), which gives the trajectory its smoothness prior.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

__all__ = ["ConditionalUnet1D", "ObsEncoder", "SinusoidalPosEmb"]


class ObsEncoder(nn.Module):
    """MLP over ``To`` stacked low-dimensional frames.

    ``obs: (B, To, Do)`` (already normalised) ``-> (B, E)``. The residual policy reuses this
    embedding frozen (``DiffusionPolicy.encode``), so it stays a plain function of the
    observations: no noise, no diffusion step.
    """

    def __init__(self, obs_dim: int, n_obs_steps: int, embed_dim: int, hidden: Sequence[int]):
        super().__init__()
        self.obs_dim, self.n_obs_steps, self.embed_dim = obs_dim, n_obs_steps, embed_dim
        layers: list[nn.Module] = []
        width = obs_dim * n_obs_steps
        for h in hidden:
            layers += [nn.Linear(width, h), nn.Mish()]
            width = h
        layers += [nn.Linear(width, embed_dim), nn.LayerNorm(embed_dim)]
        self.net = nn.Sequential(*layers)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        if obs.ndim != 3 or obs.shape[1:] != (self.n_obs_steps, self.obs_dim):
            raise ValueError(
                f"obs must be (B, {self.n_obs_steps}, {self.obs_dim}), got {tuple(obs.shape)}"
            )
        return self.net(obs.flatten(1))


class SinusoidalPosEmb(nn.Module):
    """Diffusion step ``k: (B,)`` -> ``(B, dim)`` sinusoidal features."""

    def __init__(self, dim: int):
        super().__init__()
        half = dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half) / max(half - 1, 1))
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, k: torch.Tensor) -> torch.Tensor:
        x = k.float()[:, None] * self.freqs[None, :]
        return torch.cat([x.sin(), x.cos()], dim=-1)


class _ConvBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish, length preserving."""

    def __init__(self, c_in: int, c_out: int, kernel: int, groups: int):
        super().__init__()
        self.block = nn.Sequential(
            nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2),
            nn.GroupNorm(groups, c_out),
            nn.Mish(),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.block(x)


class _FiLMResBlock(nn.Module):
    """Two conv blocks; the condition sets a per-channel scale and bias (FiLM) between them."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int, groups: int):
        super().__init__()
        self.conv1 = _ConvBlock(c_in, c_out, kernel, groups)
        self.conv2 = _ConvBlock(c_out, c_out, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        h = self.conv1(x)
        scale, bias = self.film(cond)[:, :, None].chunk(2, dim=1)
        h = self.conv2(h * (1 + scale) + bias)
        return h + self.skip(x)


class ConditionalUnet1D(nn.Module):
    """Noise predictor ``eps(x_k, k, cond)``.

    ``x: (B, Ta, Da)`` noisy normalised actions, ``k: (B,)`` diffusion steps, ``cond: (B, C)``
    -> ``(B, Ta, Da)``. ``Ta`` must be divisible by ``2 ** (len(down_dims) - 1)``.
    """

    def __init__(
        self,
        action_dim: int,
        cond_dim: int,
        down_dims: Sequence[int] = (64, 128, 256),
        kernel_size: int = 5,
        n_groups: int = 8,
        step_embed_dim: int = 64,
    ):
        super().__init__()
        if any(d % n_groups for d in down_dims):
            raise ValueError(f"every down_dims entry must be divisible by n_groups={n_groups}")
        self.down_factor = 2 ** (len(down_dims) - 1)
        self.step_encoder = nn.Sequential(
            SinusoidalPosEmb(step_embed_dim),
            nn.Linear(step_embed_dim, 4 * step_embed_dim),
            nn.Mish(),
            nn.Linear(4 * step_embed_dim, step_embed_dim),
        )
        c = step_embed_dim + cond_dim
        dims = [action_dim, *down_dims]
        pairs = list(zip(dims[:-1], dims[1:], strict=True))
        self.down = nn.ModuleList()
        for i, (a, b) in enumerate(pairs):
            last = i == len(pairs) - 1
            self.down.append(
                nn.ModuleList(
                    [
                        _FiLMResBlock(a, b, c, kernel_size, n_groups),
                        _FiLMResBlock(b, b, c, kernel_size, n_groups),
                        nn.Conv1d(b, b, 3, stride=2, padding=1) if not last else nn.Identity(),
                    ]
                )
            )
        mid = down_dims[-1]
        self.mid = nn.ModuleList(
            [_FiLMResBlock(mid, mid, c, kernel_size, n_groups) for _ in range(2)]
        )
        self.up = nn.ModuleList()
        # One up stage per down-sampling, each taking the skip of the matching resolution
        # (coarsest first); the full-resolution skip is unused, as in Diffusion Policy.
        for a, b in reversed(pairs[1:]):
            self.up.append(
                nn.ModuleList(
                    [
                        _FiLMResBlock(2 * b, a, c, kernel_size, n_groups),
                        _FiLMResBlock(a, a, c, kernel_size, n_groups),
                        nn.ConvTranspose1d(a, a, 4, stride=2, padding=1),
                    ]
                )
            )
        self.final = nn.Sequential(
            _ConvBlock(down_dims[0], down_dims[0], kernel_size, n_groups),
            nn.Conv1d(down_dims[0], action_dim, 1),
        )

    def forward(self, x: torch.Tensor, k: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        if x.shape[1] % self.down_factor:
            raise ValueError(f"horizon {x.shape[1]} must be divisible by {self.down_factor}")
        g = torch.cat([self.step_encoder(k), cond], dim=-1)
        h = x.transpose(1, 2)  # (B, Da, Ta): convolve along time
        skips = []
        for res1, res2, downsample in self.down:
            h = res2(res1(h, g), g)
            skips.append(h)
            h = downsample(h)
        for block in self.mid:
            h = block(h, g)
        for res1, res2, upsample in self.up:
            h = torch.cat([h, skips.pop()], dim=1)
            h = res2(res1(h, g), g)
            h = upsample(h)
        return self.final(h).transpose(1, 2)
