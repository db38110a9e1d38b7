"""Network blocks of the diffusion base policy: the observation encoder, the wrist-camera image
encoder and the conditional 1-D temporal U-Net (after Diffusion Policy's ``ConditionalUnet1D``,
Chi et al. 2023).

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

__all__ = [
    "ConditionalUnet1D",
    "ImageEncoder",
    "ObsEncoder",
    "SinusoidalPosEmb",
    "SpatialSoftmax",
    "spatial_expectation",
]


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


def spatial_expectation(logits: torch.Tensor, temperature: torch.Tensor) -> torch.Tensor:
    """``(N, K, H, W)`` keypoint score maps -> ``(N, K, 2)`` expected ``(x, y)`` image
    coordinates in ``[-1, 1]`` (x left to right, y top to bottom) under
    ``softmax(logits / temperature)`` over the ``H W`` pixels: a peaked map gives its peak's
    coordinates, a flat one the image centre ``(0, 0)``."""
    n, k, h, w = logits.shape
    p = torch.softmax(logits.flatten(2) / temperature, dim=-1).view(n, k, h, w)
    ys = torch.linspace(-1.0, 1.0, h, dtype=p.dtype, device=p.device)
    xs = torch.linspace(-1.0, 1.0, w, dtype=p.dtype, device=p.device)
    x = (p.sum(2) * xs).sum(-1)  # marginal over rows, then E[x]
    y = (p.sum(3) * ys).sum(-1)
    return torch.stack([x, y], dim=-1)


class SpatialSoftmax(nn.Module):
    """robomimic's keypoint layer (Levine et al. 2016, "End-to-end training of deep visuomotor
    policies"): a 1x1 convolution to ``K`` score maps, then each map's soft-argmax
    (:func:`spatial_expectation`) with a learned temperature. ``(N, C, H, W) -> (N, 2 K)``.

    Why keypoints and not global pooling: the residual must tell *where* the gear sits against
    the axis, and average pooling throws the position away; ``2 K`` coordinates keep it in a
    vector a few dozen wide."""

    def __init__(self, in_channels: int, n_keypoints: int):
        super().__init__()
        self.n_keypoints = n_keypoints
        self.proj = nn.Conv2d(in_channels, n_keypoints, 1)
        self.log_temperature = nn.Parameter(torch.zeros(()))  # temperature 1 at the start

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return spatial_expectation(self.proj(x), self.log_temperature.exp()).flatten(1)


class ImageEncoder(nn.Module):
    """A compact CNN for one wrist-camera frame, robomimic / Diffusion Policy style with every
    BatchNorm a GroupNorm (as Diffusion Policy does: batch statistics interact badly with the
    EMA weights, and a frame's features must not depend on the others in its batch).

    ``image: (N, 3, H, W)`` float in ``[-1, 1]`` -> ``(N, feature_dim)``. 3x3 convolutions
    (``channels``, each followed by GroupNorm and ReLU), stride 2 in every one but the last
    (96 px -> 12 x 12 maps with four layers), then :class:`SpatialSoftmax` and a linear layer.
    Sized for 2 CPU cores rather than a ResNet-18 (11 M parameters, ~1.8 GFLOP a 224 px frame):
    the default is 29 k parameters and 6.5 M multiply-adds a 96 px frame. Measured on this
    machine (``benchmarks/bench_image_policy.py``, CPU time of one thread): a batch-1
    embedding of two frames ~1.4 ms, training ~250 samples/s at batch 128 against ~770 for the
    low-dim base (16-32-64-64 channels, 12 M multiply-adds: ~160-190 samples/s).
    """

    def __init__(
        self,
        image_hw: tuple[int, int],
        channels: Sequence[int] = (16, 32, 32, 32),
        n_keypoints: int = 32,
        feature_dim: int = 64,
        n_groups: int = 8,
    ):
        super().__init__()
        if not channels:
            raise ValueError("the image encoder needs at least one convolution")
        if any(c % n_groups for c in channels):
            raise ValueError(f"every image channel width must be divisible by {n_groups} groups")
        self.image_hw = (int(image_hw[0]), int(image_hw[1]))
        self.feature_dim = feature_dim
        layers: list[nn.Module] = []
        c_in = 3
        for i, c in enumerate(channels):
            stride = 2 if i < len(channels) - 1 else 1
            layers += [
                nn.Conv2d(c_in, c, 3, stride=stride, padding=1),
                nn.GroupNorm(n_groups, c),
                nn.ReLU(),
            ]
            c_in = c
        self.conv = nn.Sequential(*layers)
        self.keypoints = SpatialSoftmax(c_in, n_keypoints)
        self.out = nn.Linear(2 * n_keypoints, feature_dim)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        if image.ndim != 4 or tuple(image.shape[1:]) != (3, *self.image_hw):
            raise ValueError(
                f"image must be (N, 3, {self.image_hw[0]}, {self.image_hw[1]}), "
                f"got {tuple(image.shape)}"
            )
        return self.out(self.keypoints(self.conv(image)))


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
