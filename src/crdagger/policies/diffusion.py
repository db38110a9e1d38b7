"""The diffusion base policy: DDPM training, DDIM inference (Chi et al. 2023), low-dim input.

Shapes (B batch, To = ``n_obs_steps`` observation frames, Do = obs width, Ta = ``horizon``
action frames, Da = ``action_dim``)::

    obs: (B, To, Do) raw  --encode-->  (B, E)  --denoise x16 (DDIM)-->  action: (B, Ta, Da) raw

Actions are absolute TCP poses ``T_world_tcp`` as pose9 ``[x, y, z, r11..r13, r21..r23]``
(position [m] in the world/task frame + first two rows of R), ``Ta = 32`` frames
``action_dt_s = 0.1`` s apart: frame ``j`` is the pose for time ``t_obs + (j + 1) * 0.1`` s, where
``t_obs`` is the time of the newest observation frame. Position only: no force in or out.

The policy owns two :class:`~crdagger.policies.normalizer.Normalizer` s (observations and
actions, min-max to ``[-1, 1]``); the denoiser works in normalised action space and predicts the
noise (epsilon parameterisation). DDPM/DDIM are written here (a few lines each) rather than
pulled from ``diffusers``: they are the product, and the dependency would be large.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import torch
from torch import nn
from torch.nn import functional as F

from crdagger.policies.nets import ConditionalUnet1D, ObsEncoder
from crdagger.policies.normalizer import Normalizer

__all__ = ["DDIMSampler", "DiffusionConfig", "DiffusionPolicy", "NoisyBatch", "cosine_betas"]


@dataclass(frozen=True)
class DiffusionConfig:
    """Architecture and diffusion settings of :class:`DiffusionPolicy` (saved in config.json).

    Attributes:
        obs_dim: observation width ``Do`` (the task's ``obs_dim``).
        n_obs_steps: stacked observation frames ``To`` (10 Hz apart, oldest first).
        horizon: predicted action frames ``Ta``.
        action_dim: width of one action frame ``Da`` (9: pose9).
        action_dt_s: time between action frames [s].
        n_action_steps: frames the runtime executes before re-planning (the authors: 12).
        embed_dim: observation embedding width ``E`` (the residual's frozen input).
        encoder_hidden: hidden widths of the observation MLP.
        down_dims: U-Net channel widths per resolution (horizon halves between them). The
            default (32, 64, 128) with kernel 3 (~1.35 M parameters) is sized for 2 CPU cores:
            Diffusion Policy's (256, 512, 1024) is ~50x the compute per step; (64, 128, 256)
            with kernel 5 (5.1 M) trains ~3x slower here for low-dimensional inputs.
        kernel_size: temporal convolution kernel.
        n_groups: GroupNorm groups.
        step_embed_dim: diffusion-step embedding width.
        num_train_timesteps: DDPM steps ``K`` at training.
        num_inference_steps: DDIM steps at inference.
        clip_sample: clip the clean-sample estimate to ``[-1, 1]`` while sampling.
    """

    obs_dim: int
    n_obs_steps: int = 2
    horizon: int = 32
    action_dim: int = 9
    action_dt_s: float = 0.1
    n_action_steps: int = 12
    embed_dim: int = 256
    encoder_hidden: tuple[int, ...] = (256, 256)
    down_dims: tuple[int, ...] = (32, 64, 128)
    kernel_size: int = 3
    n_groups: int = 8
    step_embed_dim: int = 64
    num_train_timesteps: int = 100
    num_inference_steps: int = 16
    clip_sample: bool = True

    def __post_init__(self) -> None:
        for name in ("obs_dim", "n_obs_steps", "horizon", "action_dim", "embed_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not (math.isfinite(self.action_dt_s) and self.action_dt_s > 0):
            raise ValueError(f"action_dt_s must be > 0, got {self.action_dt_s}")
        if not 1 <= self.n_action_steps <= self.horizon:
            raise ValueError(f"n_action_steps must be in 1..horizon, got {self.n_action_steps}")
        if self.horizon % 2 ** (len(self.down_dims) - 1):
            raise ValueError(f"horizon {self.horizon} must be divisible by 2**(len(down_dims)-1)")
        if not 1 <= self.num_inference_steps <= self.num_train_timesteps:
            raise ValueError("num_inference_steps must be in 1..num_train_timesteps")
        # JSON round trips give lists; keep the dataclass hashable and comparable.
        object.__setattr__(self, "encoder_hidden", tuple(self.encoder_hidden))
        object.__setattr__(self, "down_dims", tuple(self.down_dims))

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> DiffusionConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown DiffusionConfig fields {sorted(unknown)}")
        return cls(**d)


def cosine_betas(n: int, max_beta: float = 0.999) -> torch.Tensor:
    """The ``squaredcos_cap_v2`` schedule (Nichol & Dhariwal 2021), as Diffusion Policy uses."""

    def alpha_bar(t: float) -> float:
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = [min(1 - alpha_bar((i + 1) / n) / alpha_bar(i / n), max_beta) for i in range(n)]
    return torch.tensor(betas, dtype=torch.float64)


class NoisyBatch(NamedTuple):
    """One training draw: normalised ``obs (B, To, Do)``, clean ``x0 (B, Ta, Da)``, ``noise``
    like ``x0``, steps ``k (B,)`` and ``x_k = sqrt(a_k) x0 + sqrt(1 - a_k) noise``."""

    obs: torch.Tensor
    x0: torch.Tensor
    noise: torch.Tensor
    k: torch.Tensor
    x_k: torch.Tensor


class DDIMSampler:
    """Deterministic DDIM (eta = 0) over ``num_inference_steps`` evenly spaced ("leading")
    steps of a ``K``-step DDPM schedule, clean-sample estimate clipped to ``[-1, 1]``."""

    def __init__(self, alphas_cumprod: torch.Tensor, num_inference_steps: int, clip: bool):
        K = len(alphas_cumprod)
        ratio = K // num_inference_steps
        self.timesteps = [i * ratio for i in reversed(range(num_inference_steps))]
        self.ratio, self.clip = ratio, clip
        self.ac = alphas_cumprod.double()

    def step(self, eps: torch.Tensor, k: int, x: torch.Tensor) -> torch.Tensor:
        a_t = float(self.ac[k])
        a_prev = float(self.ac[k - self.ratio]) if k - self.ratio >= 0 else 1.0
        x0 = (x - math.sqrt(1 - a_t) * eps) / math.sqrt(a_t)
        if self.clip:
            x0 = x0.clamp(-1.0, 1.0)
        return math.sqrt(a_prev) * x0 + math.sqrt(1 - a_prev) * eps


class DiffusionPolicy(nn.Module):
    """Observation encoder + conditional U-Net denoiser + normalisers.

    ``encode(obs (B, To, Do)) -> (B, E)``; ``sample(obs (B, To, Do)) -> (B, Ta, Da)`` raw pose9;
    ``compute_loss(batch)`` with ``batch = {"obs": (B, To, Do), "action": (B, Ta, Da)}`` raw.
    """

    def __init__(self, config: DiffusionConfig):
        super().__init__()
        self.config = c = config
        self.obs_normalizer = Normalizer(c.obs_dim)
        self.action_normalizer = Normalizer(c.action_dim)
        self.encoder = ObsEncoder(c.obs_dim, c.n_obs_steps, c.embed_dim, c.encoder_hidden)
        self.denoiser = ConditionalUnet1D(
            c.action_dim,
            c.embed_dim,
            down_dims=c.down_dims,
            kernel_size=c.kernel_size,
            n_groups=c.n_groups,
            step_embed_dim=c.step_embed_dim,
        )
        ac = torch.cumprod(1 - cosine_betas(c.num_train_timesteps), dim=0)
        # Derived from the config, so not saved: a checkpoint holds only learned state + stats.
        self.register_buffer("alphas_cumprod", ac.float(), persistent=False)

    # -- set-up --------------------------------------------------------------------------------
    def fit_normalizers(self, obs: torch.Tensor, action: torch.Tensor) -> None:
        """Statistics from training data: ``obs (..., Do)``, ``action (..., Da)``."""
        self.obs_normalizer.fit(obs)
        self.action_normalizer.fit(action)

    def n_parameters(self, trainable_only: bool = False) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable_only)

    def freeze_encoder(self) -> None:
        """Freeze the observation encoder (finetuning); its normaliser is fixed anyway."""
        for p in self.encoder.parameters():
            p.requires_grad_(False)

    # -- the pieces ----------------------------------------------------------------------------
    def _check_obs(self, obs: torch.Tensor) -> None:
        c = self.config
        if obs.ndim != 3 or obs.shape[1:] != (c.n_obs_steps, c.obs_dim):
            raise ValueError(
                f"obs must be (B, To={c.n_obs_steps}, Do={c.obs_dim}), got {tuple(obs.shape)}"
            )

    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        """Observation embedding: raw ``obs (B, To, Do)`` -> ``(B, E)``."""
        self._check_obs(obs)
        return self.encoder(self.obs_normalizer.normalize(obs))

    def predict_noise(self, x_k: torch.Tensor, k: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        """``eps(x_k (B, Ta, Da) normalised, k (B,), emb (B, E)) -> (B, Ta, Da)``."""
        return self.denoiser(x_k, k, emb)

    def noisy_batch(
        self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None
    ) -> NoisyBatch:
        """Normalise a raw batch and draw ``k`` and the noise (from ``generator``)."""
        obs, action = batch["obs"], batch["action"]
        self._check_obs(obs)
        c = self.config
        if action.shape[1:] != (c.horizon, c.action_dim):
            raise ValueError(
                f"action must be (B, {c.horizon}, {c.action_dim}), got {tuple(action.shape)}"
            )
        x0 = self.action_normalizer.normalize(action)
        noise = torch.randn(x0.shape, generator=generator, dtype=x0.dtype)
        k = torch.randint(0, c.num_train_timesteps, (x0.shape[0],), generator=generator)
        a = self.alphas_cumprod[k][:, None, None]
        x_k = a.sqrt() * x0 + (1 - a).sqrt() * noise
        return NoisyBatch(self.obs_normalizer.normalize(obs), x0, noise, k, x_k)

    def compute_loss(
        self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """DDPM loss: MSE between predicted and drawn noise (normalised action space)."""
        nb = self.noisy_batch(batch, generator)
        eps = self.predict_noise(nb.x_k, nb.k, self.encoder(nb.obs))
        loss = F.mse_loss(eps, nb.noise)
        return loss, {"loss": float(loss.detach())}

    # -- inference -----------------------------------------------------------------------------
    @torch.no_grad()
    def sample(
        self,
        obs: torch.Tensor,
        *,
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        num_inference_steps: int | None = None,
    ) -> torch.Tensor:
        """DDIM: raw ``obs (B, To, Do)`` -> raw actions ``(B, Ta, Da)``.

        Deterministic given the initial ``noise (B, Ta, Da)`` (drawn from ``generator`` if not
        given), so a saved and reloaded policy reproduces its actions exactly.
        """
        c = self.config
        emb = self.encode(obs)
        shape = (obs.shape[0], c.horizon, c.action_dim)
        x = torch.randn(shape, generator=generator) if noise is None else noise.clone()
        if tuple(x.shape) != shape:
            raise ValueError(f"noise must be {shape}, got {tuple(x.shape)}")
        sampler = DDIMSampler(
            self.alphas_cumprod, num_inference_steps or c.num_inference_steps, c.clip_sample
        )
        kk = torch.empty(obs.shape[0], dtype=torch.long)
        for k in sampler.timesteps:
            eps = self.predict_noise(x, kk.fill_(k), emb)
            x = sampler.step(eps, k, x)
        return self.action_normalizer.unnormalize(x)
