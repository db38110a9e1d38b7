"""The Compliant Residual Policy (paper §3.2, Fig. "Policy Update Methods").

Inputs at 50 Hz (shapes for a batch of B):

- ``embedding``: ``(B, E)`` the base policy's *frozen* observation embedding;
- ``poses``: ``(B, P, 9)`` the last P measured TCP poses, each relative to the current base
  pose command (pose9 of ``inv(T_base) @ T_meas``);
- ``wrench``: ``(B, W, 6)`` [N, N·m] the contact wrench (wrist minus handle) in the TCP frame,
  W = 32 samples taken every 4 robot steps (~250 ms) — absent for the no-force ablation.

What the no-force ablation (``--method residual``) still sees: under admittance the measured pose
lags the command in proportion to the contact wrench (x ≈ F / K), so ``poses`` relative to the
base command carry a filtered, low-bandwidth trace of the force (a tilt is a torque, a stall a
push). The paper's Residual had the same on its robot; removing it would remove the pose input
the method needs. Results should be read as "no force sensor", not "no contact information".

The contact-blind arm (``--method residual --no-base-action``, ``base_action=False``; the
authors' ``online_correction_single_arm_no_base_action_no_force``) removes that trace too:

- ``poses`` are the same P measured poses relative to the *newest measured pose* (pose9 of
  ``inv(T_meas[now]) @ T_meas``): the newest is always the identity, the others the tool's
  own motion over the last (P - 1) query periods. The base's command enters no input, so
  neither does the lag behind it;
- no ``wrench`` (it is built on ``use_force=False``);
- ``embedding`` unchanged: the frozen base encoder on the 10 Hz observation history, the
  same information the base itself plans from (so whatever the base can infer about contact
  from its own observation, this arm can too; nothing more).

Its output is still a delta on the base command (the labels are the same): it is applied to
a command it does not see.

Output: ``(B, H, 15)`` — H = 5 frames 20 ms apart of a 9-D delta pose (relative to the base
command at the same time) and a 6-D target wrench; ``(B, H, 9)`` without force.

Force encoder as the authors': 5 causal temporal convolutions (kernel 2, stride 2, LeakyReLU
0.1) taking 32 samples down to one 768-D feature. Heads: ``mlp`` (3×256, GELU, dropout 0.1,
MSE on normalised actions — the paper's), ``gaussian`` (the same MLP predicting mean and
log-variance, beta-NLL; actions sampled when a generator is given), ``flow`` (a small
transformer over the H action tokens trained by flow matching, Euler ODE sampling).
The policy owns its normalisation statistics (buffers), so they travel with the weights.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Literal

import torch
from torch import nn

Head = Literal["mlp", "gaussian", "flow"]
HEADS: tuple[str, ...] = ("mlp", "gaussian", "flow")
IDENTITY_POSE9 = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0)


@dataclass(frozen=True)
class ResidualGeometry:
    """Where one residual sample's inputs and outputs sit in time — one declaration, stored in
    the checkpoint (inside ``model_config``) and read by the dataset builder
    (:mod:`crdagger.training.residual_data`), the runner and the runtime stack, so training and
    deployment cannot disagree. The defaults are the authors' (DESIGN.md §5)."""

    horizon: int = 5
    """Output frames per query."""
    frame_dt_s: float = 0.02
    """Spacing of the output frames, and the query period (50 Hz)."""
    pose_history: int = 3
    """Measured poses per input (the query's and earlier ones)."""
    pose_history_stride: int = 1
    """Pose-history samples are this many query periods apart."""
    force_window: int = 32
    """Contact-wrench samples per input."""
    wrench_stride: int = 4
    """Force-window samples are this many 500 Hz control ticks apart (~250 ms over 32)."""

    def __post_init__(self):
        for name in (
            "horizon",
            "pose_history",
            "pose_history_stride",
            "force_window",
            "wrench_stride",
        ):
            if int(getattr(self, name)) != getattr(self, name) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {getattr(self, name)}")
        if not (math.isfinite(self.frame_dt_s) and self.frame_dt_s > 0):
            raise ValueError(f"frame_dt_s must be > 0, got {self.frame_dt_s}")

    def query_ticks(self, dt_s: float) -> int:
        """The query period in ``dt_s`` control ticks (500 Hz rows): 10 at the defaults.
        ValueError when it is not a whole number."""
        ratio = self.frame_dt_s / dt_s
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ValueError(
                f"the residual period {self.frame_dt_s:g} s must be a whole number of "
                f"{dt_s:g} s control ticks"
            )
        return int(round(ratio))


_GEOMETRY_KEYS = ("horizon", "pose_history", "force_window")  # flat in configs before geometry


@dataclass
class ResidualConfig:
    embed_dim: int
    """Width of the base policy's observation embedding."""
    use_force: bool = True
    """False is the paper's "Residual Policy" ablation: no force input, no wrench output."""
    base_action: bool = True
    """True: ``poses`` relative to the base's pose command (the paper's). False: relative to
    the newest measured pose, the contact-blind arm (module docstring). Configs written
    before this field load as True, which is what they used."""
    head: Head = "mlp"
    geometry: ResidualGeometry = field(default_factory=ResidualGeometry)
    """Input and output sizes and timing (horizon, pose history, force window, strides)."""
    force_channels: tuple[int, ...] = (16, 32, 64, 128, 768)
    hidden: int = 256
    depth: int = 3
    dropout: float = 0.1
    flow_steps: int = 10
    flow_width: int = 128
    flow_layers: int = 2
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.head not in HEADS:
            raise ValueError(f"unknown head {self.head!r}; choose one of {', '.join(HEADS)}")
        if isinstance(self.geometry, dict):
            self.geometry = ResidualGeometry(**self.geometry)
        if self.embed_dim < 1:
            raise ValueError("embed_dim must be >= 1")
        if self.use_force and self.force_window != 2 ** len(self.force_channels):
            raise ValueError(
                f"force_window {self.force_window} must be 2**(number of conv layers) = "
                f"{2 ** len(self.force_channels)} so the stride-2 stack reduces it to one step"
            )
        self.force_channels = tuple(self.force_channels)

    @property
    def action_dim(self) -> int:
        return 15 if self.use_force else 9

    # The network's sizes, read from the geometry.
    @property
    def horizon(self) -> int:
        return self.geometry.horizon

    @property
    def pose_history(self) -> int:
        return self.geometry.pose_history

    @property
    def force_window(self) -> int:
        return self.geometry.force_window

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> ResidualConfig:
        """Also reads configs from before the geometry: their flat horizon, pose_history and
        force_window, the rest at the defaults (which is what those checkpoints used)."""
        d = dict(d)
        if "geometry" not in d:
            d["geometry"] = {k: d.pop(k) for k in _GEOMETRY_KEYS if k in d}
        return cls(**d)


class CausalForceEncoder(nn.Module):
    """``(B, W, 6) -> (B, C_last)``: stride-2 causal convolutions, each output sees only the
    past (kernel 2, stride 2 never looks ahead)."""

    def __init__(self, channels: tuple[int, ...]):
        super().__init__()
        layers, c_in = [], 6
        for c in channels:
            layers += [nn.Conv1d(c_in, c, kernel_size=2, stride=2), nn.LeakyReLU(0.1)]
            c_in = c
        self.net = nn.Sequential(*layers)

    def forward(self, wrench: torch.Tensor) -> torch.Tensor:
        return self.net(wrench.transpose(1, 2)).squeeze(-1)


def _mlp(d_in: int, hidden: int, depth: int, d_out: int, dropout: float) -> nn.Sequential:
    layers, d = [], d_in
    for _ in range(depth):
        layers += [nn.Linear(d, hidden), nn.GELU(), nn.Dropout(dropout)]
        d = hidden
    layers.append(nn.Linear(d, d_out))
    return nn.Sequential(*layers)


class _FlowHead(nn.Module):
    """Velocity field ``v(x_t, t | features)`` over the H action tokens."""

    def __init__(self, cfg: ResidualConfig, d_feat: int):
        super().__init__()
        w = cfg.flow_width
        self.inp = nn.Linear(cfg.action_dim, w)
        self.cond = nn.Linear(d_feat, w)
        self.time = nn.Sequential(nn.Linear(16, w), nn.GELU(), nn.Linear(w, w))
        self.pos = nn.Parameter(torch.zeros(1, cfg.horizon, w))
        layer = nn.TransformerEncoderLayer(
            w,
            nhead=4,
            dim_feedforward=2 * w,
            dropout=cfg.dropout,
            batch_first=True,
            norm_first=True,
        )
        self.blocks = nn.TransformerEncoder(layer, cfg.flow_layers, enable_nested_tensor=False)
        self.out = nn.Linear(w, cfg.action_dim)

    @staticmethod
    def _t_embed(t: torch.Tensor) -> torch.Tensor:
        freqs = torch.exp(torch.linspace(0, math.log(100.0), 8, device=t.device))
        ang = t[:, None] * freqs[None] * math.pi
        return torch.cat([ang.sin(), ang.cos()], dim=-1)

    def forward(self, x: torch.Tensor, t: torch.Tensor, feat: torch.Tensor) -> torch.Tensor:
        h = self.inp(x) + self.pos + (self.cond(feat) + self.time(self._t_embed(t)))[:, None]
        return self.out(self.blocks(h))


WRENCH_STD_FLOOR = 0.1
"""[N], [N·m]: the smallest wrench spread the force input is normalised by (below it, sensor
resolution). A residual whose training forces spread less than this has little to learn from
them and may react steeply to forces beyond them (the cable, docs/training.md session 9)."""


class CompliantResidualPolicy(nn.Module):
    """See the module docstring for inputs and outputs."""

    def __init__(self, config: ResidualConfig):
        super().__init__()
        self.config = c = config
        d_feat = c.embed_dim + c.pose_history * 9
        if c.use_force:
            self.force_encoder = CausalForceEncoder(c.force_channels)
            d_feat += c.force_channels[-1]
        out = c.horizon * c.action_dim
        if c.head == "mlp":
            self.head = _mlp(d_feat, c.hidden, c.depth, out, c.dropout)
        elif c.head == "gaussian":
            self.head = _mlp(d_feat, c.hidden, c.depth, 2 * out, c.dropout)
        else:
            self.trunk = _mlp(d_feat, c.hidden, 1, c.hidden, c.dropout)
            self.head = _FlowHead(c, c.hidden)
        # Normalisation statistics (fit from the training data, saved with the weights).
        self.register_buffer("pose_mean", torch.zeros(9))
        self.register_buffer("pose_std", torch.ones(9))
        self.register_buffer("wrench_std", torch.ones(6))
        self.register_buffer("action_mean", torch.zeros(c.action_dim))
        self.register_buffer("action_std", torch.ones(c.action_dim))

    # -- normalisation -------------------------------------------------------------------
    @torch.no_grad()
    def fit_normalizer(
        self, poses: torch.Tensor, actions: torch.Tensor, wrench: torch.Tensor | None = None
    ) -> None:
        """Mean/std from training tensors; a floor keeps near-constant dimensions finite."""
        self.pose_mean.copy_(poses.reshape(-1, 9).mean(0))
        self.pose_std.copy_(poses.reshape(-1, 9).std(0).clamp_min(1e-3))
        a = actions.reshape(-1, self.config.action_dim)
        self.action_mean.copy_(a.mean(0))
        floor = torch.full((self.config.action_dim,), 1e-3)
        if self.config.use_force:
            floor[9:] = WRENCH_STD_FLOOR
            self.wrench_std.copy_(wrench.reshape(-1, 6).std(0).clamp_min(WRENCH_STD_FLOOR))
        self.action_std.copy_(torch.maximum(a.std(0), floor))

    def _features(self, embedding, poses, wrench):
        c = self.config
        parts = [embedding, ((poses - self.pose_mean) / self.pose_std).flatten(1)]
        if c.use_force:
            if wrench is None:
                raise ValueError("this residual uses force: pass the wrench window")
            parts.append(self.force_encoder(wrench / self.wrench_std))
        f = torch.cat(parts, dim=-1)
        return self.trunk(f) if c.head == "flow" else f

    def normalize_actions(self, actions: torch.Tensor) -> torch.Tensor:
        return (actions - self.action_mean) / self.action_std

    def denormalize_actions(self, a: torch.Tensor) -> torch.Tensor:
        return a * self.action_std + self.action_mean

    # -- training and inference ----------------------------------------------------------
    def compute_loss(self, batch: dict, generator: torch.Generator | None = None):
        """The fit loop's interface: ``(loss, {name: value})`` on a batch dict."""
        loss = self.loss(
            batch["embedding"],
            batch["poses"],
            batch.get("wrench"),
            batch["actions"],
            generator=generator,
        )
        return loss, {"loss": float(loss.detach())}

    def loss(self, embedding, poses, wrench, actions, weight=None, generator=None) -> torch.Tensor:
        """Mean training loss over the batch; ``actions``: ``(B, H, A)`` unnormalised labels."""
        c = self.config
        f = self._features(embedding, poses, wrench)
        y = self.normalize_actions(actions)
        B = y.shape[0]
        if c.head == "mlp":
            per = ((self.head(f).view(B, c.horizon, c.action_dim) - y) ** 2).mean(dim=(1, 2))
        elif c.head == "gaussian":
            mu, logvar = self.head(f).view(B, c.horizon, 2, c.action_dim).unbind(2)
            logvar = logvar.clamp(-10.0, 5.0)
            # beta-NLL (Seitzer et al. 2022, beta = 0.5): plain NLL lets a hard dimension
            # "explain" its error by variance and stop learning its mean.
            nll = 0.5 * (logvar + (y - mu) ** 2 * torch.exp(-logvar))
            per = (nll * torch.exp(0.5 * logvar).detach()).mean(dim=(1, 2))
        else:
            x0 = torch.randn(y.shape, generator=generator, dtype=y.dtype)
            t = torch.rand(B, generator=generator, dtype=y.dtype)
            xt = (1 - t)[:, None, None] * x0 + t[:, None, None] * y
            per = ((self.head(xt, t, f) - (y - x0)) ** 2).mean(dim=(1, 2))
        return per.mean() if weight is None else (per * weight).sum() / weight.sum()

    @torch.no_grad()
    def predict(
        self,
        embedding,
        poses,
        wrench=None,
        generator: torch.Generator | None = None,
        noise: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``(B, H, A)`` unnormalised actions. The Gaussian head samples when a generator or
        ``noise`` is given (the paper samples) and returns the mean otherwise; flow always
        integrates from noise, ``noise (B, H, A)`` or drawn from ``generator`` (seed it for
        reproducible rollouts)."""
        c = self.config
        f = self._features(embedding, poses, wrench)
        B = f.shape[0]
        shape = (B, c.horizon, c.action_dim)
        if noise is not None and tuple(noise.shape) != shape:
            raise ValueError(f"noise must be {shape}, got {tuple(noise.shape)}")
        if c.head == "mlp":
            y = self.head(f).view(B, c.horizon, c.action_dim)
        elif c.head == "gaussian":
            mu, logvar = self.head(f).view(B, c.horizon, 2, c.action_dim).unbind(2)
            y = mu
            if noise is None and generator is not None:
                noise = torch.randn(mu.shape, generator=generator, dtype=mu.dtype)
            if noise is not None:
                y = mu + torch.exp(0.5 * logvar.clamp(-10.0, 5.0)) * noise
        else:
            y = torch.randn(shape, generator=generator, dtype=f.dtype) if noise is None else noise
            dt = 1.0 / c.flow_steps
            for k in range(c.flow_steps):
                t = torch.full((B,), k * dt, dtype=f.dtype)
                y = y + dt * self.head(y, t, f)
        return self.denormalize_actions(y)

    def trainable_bytes(self) -> int:
        return sum(p.numel() * p.element_size() for p in self.parameters() if p.requires_grad)
