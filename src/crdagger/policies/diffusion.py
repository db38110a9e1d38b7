"""The diffusion base policy: DDPM training, DDIM inference (Chi et al. 2023), low-dim input and
optionally wrist-camera images.

Shapes (B batch, To = ``n_obs_steps`` observation frames, Do = obs width, Ta = ``horizon``
action frames, Da = ``action_dim``)::

    obs: (B, To, Do) raw  --encode-->  (B, E)  --denoise x16 (DDIM)-->  action: (B, Ta, Da) raw
    [image: (B, To, H, W, 3) uint8]  (with ``image_shape``)

With ``image_shape = (H, W, 3)`` (``crdagger train --method base --obs image``) every
observation frame also has the wrist camera's RGB frame taken at the same tick (the store's
``image`` stream; the runtime's ``physics.episode["image"]``). Each frame goes through a compact
CNN (:class:`~crdagger.policies.nets.ImageEncoder`: GroupNorm, spatial-softmax keypoints) to
``image_feature_dim`` features, which are concatenated with that frame's normalised low-dim
values (the proprioception) before the observation MLP, as Diffusion Policy's multi-modal
encoder does; the CNN trains end to end with the diffusion loss. Pixels are scaled to
``[-1, 1]`` (no statistics: nothing to fit), and training shifts each sample's frames by a
random offset of up to ``image_shift_px`` (replicate padding, DrQ's form of Diffusion Policy's
random crop; never at inference). The residual reuses this encoder frozen: ``encode(obs,
image)`` is its embedding.

Actions in and out (``compute_loss``'s labels, ``sample``'s result) are absolute TCP poses
``T_world_tcp`` as pose9 ``[x, y, z, r11..r13, r21..r23]`` (position [m] in the world/task frame +
first two rows of R), ``Ta = 32`` frames ``action_dt_s = 0.1`` s apart: frame ``j`` is the pose for
time ``t_obs + (j + 1) * 0.1`` s, where ``t_obs`` is the time of the newest observation frame.
Position only: no force out; force in only with the wrench window (below).

With ``force_window = W > 0`` (``crdagger train --method base --obs-force``, the paper's "base
with force" baseline) every observation frame ends with the contact wrench window: the task's
``obs_dim - 6 W`` values, then W samples of ``robot/wrench_contact`` [N, N·m] (wrist minus
handle, TCP frame), ``force_stride`` control ticks apart, oldest first, flattened sample-major
(``w0[0..5], w1[0..5], ...``), ending at the newest tick at or before the observation that is
a multiple of ``force_stride`` -- the residual's force window
(:class:`~crdagger.policies.residual.ResidualGeometry`). The training samples
(:mod:`crdagger.training.datasets`) and the runtime (:class:`~crdagger.runtime.stack.PolicyStack`
through :meth:`~crdagger.policies.base.BasePolicy.observe`) append it the same way.

What the networks see is a configurable *representation* of them (``DiffusionConfig``;
:func:`relative_layout` gives the one ``crdagger train`` uses): the denoiser predicts each pose
relative to the current measured TCP pose (position delta in world axes + relative rotation),
normalised per time index, and the encoder sees every observed position relative to the newest
tool position (what a wrist camera sees), as UMI / Diffusion Policy's relative trajectories. The
conversions live in the policy (``transform_obs``, ``to_model_action``, ``from_model_action``), so
the runtime API is unchanged. The defaults are the legacy absolute world-frame representation,
which is what checkpoints written before these fields load as.

The policy owns two :class:`~crdagger.policies.normalizer.Normalizer` s (observations and
actions, min-max to ``[-1, 1]``); the denoiser works in normalised action space and predicts the
noise (epsilon parameterisation). DDPM/DDIM are written here (a few lines each) rather than
pulled from ``diffusers``: they are the product, and the dependency would be large.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import torch
from torch import nn
from torch.nn import functional as F

from crdagger.policies.nets import ConditionalUnet1D, ImageEncoder, ObsEncoder
from crdagger.policies.normalizer import Normalizer

__all__ = [
    "DDIMSampler",
    "DiffusionConfig",
    "DiffusionPolicy",
    "FORCE_OBS",
    "NoisyBatch",
    "cosine_betas",
    "relative_layout",
    "rotation_6d_to_matrix",
]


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
        action_frame: what the denoiser predicts. ``"world"`` (legacy): absolute pose9.
            ``"tcp"``: each pose relative to the *current measured TCP pose* (the newest
            observation's ``tool_pose9``): position delta in world axes and relative rotation
            ``R_tcp^T R_j`` as 6-D (UMI's relative trajectory). :meth:`DiffusionPolicy.sample`
            always returns absolute pose9: the conversion is inside the policy.
        action_norm: ``"global"`` (legacy): one min-max per action dimension; ``"per_index"``:
            one per (time index, dimension), so the small near-term deltas are not squeezed by
            the range of the far ones.
        obs_frame: ``"world"`` (legacy): observations as recorded. ``"tool"``: every position
            slot in ``rel_positions`` of every history frame is re-expressed relative to the
            newest measured tool position (what a wrist camera sees; the history keeps the
            tool's own motion). Rotations stay in world axes.
        tool_pose_index: offset of the ``tool_pose9`` field in an observation frame.
        rel_positions: ``((offset, gate), ...)`` position 3-vectors made tool-relative with
            ``obs_frame="tool"``; ``gate >= 0`` is the offset of a 0/1 presence flag that
            multiplies the result (an absent book stays all zeros), ``-1`` none.
        rot_half_range_floor: smallest normaliser half range of a 6-D rotation entry (actions
            and the observation's ``obs_rotations``); 0 (legacy) = none. A rotation that is
            constant up to sensor noise (1 mrad) then stays near-constant in normalised space
            instead of becoming a full-scale noise input / target.
        obs_rotations: offsets of the 6-D rotations in an observation frame.
        timestep_spacing: DDIM step spacing, ``"trailing"`` (start from pure noise at
            ``k = K - 1``) or ``"leading"`` (what checkpoints without this key sampled with);
            see :class:`DDIMSampler`.
        force_window: contact-wrench samples ``W`` at the end of every observation frame
            (module docstring; its ``6 W`` values are part of ``obs_dim``); 0 (checkpoints
            without this key): none, position only.
        force_stride: control ticks between the window's samples.
        image_shape: ``(H, W, 3)`` of the wrist-camera frames the policy sees with every
            observation frame; ``None`` (checkpoints without this key): no image, the low-dim
            policy.
        image_channels: widths of the image CNN's 3x3 convolutions (stride 2 but the last);
            the default is sized so 150 gear demos train in well under an hour on one core
            (:class:`~crdagger.policies.nets.ImageEncoder` gives the measured cost).
        image_keypoints: spatial-softmax keypoints ``K`` (the CNN's output is ``2 K`` wide
            before its linear layer).
        image_feature_dim: features per frame concatenated with the low-dim frame.
        image_shift_px: largest random shift of a training sample's frames [px] (0: none).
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
    action_frame: str = "world"
    action_norm: str = "global"
    obs_frame: str = "world"
    tool_pose_index: int = 0
    rel_positions: tuple[tuple[int, int], ...] = ()
    rot_half_range_floor: float = 0.0
    obs_rotations: tuple[int, ...] = ()
    timestep_spacing: str = "trailing"
    force_window: int = 0
    force_stride: int = 4
    image_shape: tuple[int, int, int] | None = None
    image_channels: tuple[int, ...] = (16, 32, 32, 32)
    image_keypoints: int = 32
    image_feature_dim: int = 64
    image_shift_px: int = 4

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
        if self.force_window < 0 or self.force_stride < 1:
            raise ValueError("force_window must be >= 0 and force_stride >= 1")
        if 6 * self.force_window >= self.obs_dim:
            raise ValueError(
                f"obs_dim {self.obs_dim} leaves no task observation before the "
                f"{6 * self.force_window} wrench values of force_window {self.force_window}"
            )
        if not 1 <= self.num_inference_steps <= self.num_train_timesteps:
            raise ValueError("num_inference_steps must be in 1..num_train_timesteps")
        # JSON round trips give lists; keep the dataclass hashable and comparable.
        object.__setattr__(self, "encoder_hidden", tuple(self.encoder_hidden))
        object.__setattr__(self, "down_dims", tuple(self.down_dims))
        object.__setattr__(
            self, "rel_positions", tuple((int(i), int(g)) for i, g in self.rel_positions)
        )
        object.__setattr__(self, "obs_rotations", tuple(int(i) for i in self.obs_rotations))
        object.__setattr__(self, "image_channels", tuple(int(c) for c in self.image_channels))
        if self.image_shape is not None:
            shape = tuple(int(x) for x in self.image_shape)
            if len(shape) != 3 or shape[2] != 3 or min(shape[:2]) < 8:
                raise ValueError(
                    f"image_shape must be (height, width, 3) with sides >= 8 px, got "
                    f"{self.image_shape}"
                )
            object.__setattr__(self, "image_shape", shape)
            if not self.image_channels or any(c % self.n_groups for c in self.image_channels):
                raise ValueError(
                    f"image_channels {self.image_channels} must be non-empty and each divisible "
                    f"by n_groups {self.n_groups}"
                )
            if self.image_keypoints < 1 or self.image_feature_dim < 1:
                raise ValueError("image_keypoints and image_feature_dim must be >= 1")
            if not 0 <= self.image_shift_px < min(shape[:2]) // 2:
                raise ValueError(
                    f"image_shift_px must be in 0..{min(shape[:2]) // 2 - 1}, "
                    f"got {self.image_shift_px}"
                )
        if self.timestep_spacing not in ("leading", "trailing"):
            raise ValueError(
                f"timestep_spacing must be leading or trailing, got {self.timestep_spacing!r}"
            )
        if not self.rot_half_range_floor >= 0:
            raise ValueError("rot_half_range_floor must be >= 0")
        if any(not 0 <= i <= self.obs_dim - 6 for i in self.obs_rotations):
            raise ValueError(f"obs_rotations {self.obs_rotations} outside obs_dim {self.obs_dim}")
        if self.action_frame not in ("world", "tcp"):
            raise ValueError(f"action_frame must be world or tcp, got {self.action_frame!r}")
        if self.action_norm not in ("global", "per_index"):
            raise ValueError(f"action_norm must be global or per_index, got {self.action_norm!r}")
        if self.obs_frame not in ("world", "tool"):
            raise ValueError(f"obs_frame must be world or tool, got {self.obs_frame!r}")
        uses_tool = self.action_frame == "tcp" or self.obs_frame == "tool"
        if uses_tool and not 0 <= self.tool_pose_index <= self.obs_dim - 9:
            raise ValueError(
                f"tool_pose_index {self.tool_pose_index} leaves no tool_pose9 in obs_dim "
                f"{self.obs_dim}"
            )
        if self.action_frame == "tcp" and self.action_dim != 9:
            raise ValueError("action_frame='tcp' needs pose9 actions (action_dim 9)")
        for i, g in self.rel_positions:
            if not 0 <= i <= self.obs_dim - 3 or not -1 <= g < self.obs_dim:
                raise ValueError(f"rel_positions entry {(i, g)} is outside obs_dim {self.obs_dim}")

    @property
    def task_obs_dim(self) -> int:
        """Width of the task's own observation (what ``task.observe`` returns): ``obs_dim``
        less the wrench window."""
        return self.obs_dim - 6 * self.force_window

    @property
    def legacy(self) -> bool:
        """Absolute world-frame actions and observations (format-1 checkpoints)."""
        return (
            self.action_frame == "world"
            and self.action_norm == "global"
            and self.obs_frame == "world"
            and self.rot_half_range_floor == 0
        )

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["rel_positions"] = [list(x) for x in self.rel_positions]
        d["obs_rotations"] = list(self.obs_rotations)
        d["image_channels"] = list(self.image_channels)
        d["image_shape"] = None if self.image_shape is None else list(self.image_shape)
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> DiffusionConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown DiffusionConfig fields {sorted(unknown)}")
        # Checkpoints written before the relative representation lack these keys: the
        # dataclass defaults are that legacy (absolute, world-frame) representation. They
        # sampled with leading DDIM spacing, so they keep it (same actions as before).
        d = {"timestep_spacing": "leading", **d}
        return cls(**d)


# The wrench window of ``--obs-force``: the compliant residual's (32 samples 4 ticks apart,
# ~256 ms at 500 Hz), so base-with-force and the residual read the same sensor history.
FORCE_OBS = {"force_window": 32, "force_stride": 4}


def relative_layout(fields: Sequence[Sequence[Any]] | None) -> dict[str, Any]:
    """The relative-representation config for an observation layout (``obs_spec["fields"]``,
    ``[[name, width], ...]``): tool-relative actions (per-index normalised) and observations
    whose position slots (``*_pose9`` first 3, ``*_pos``) are relative to the tool, gated by a
    ``<prefix>_present`` flag where the task has one. ``{}`` (the legacy world frame) when the
    layout has no ``tool_pose9`` field."""
    offsets: dict[str, tuple[int, int]] = {}
    o = 0
    for name, width in fields or ():
        offsets[str(name)] = (o, int(width))
        o += int(width)
    if offsets.get("tool_pose9", (0, 0))[1] != 9:
        return {}
    rel, rots = [], []
    for name, (off, width) in offsets.items():
        if (name.endswith("pose9") and width == 9) or (name.endswith("_pos") and width == 3):
            gate = offsets.get(name.split("_")[0] + "_present")
            rel.append([off, gate[0] if gate is not None and gate[1] == 1 else -1])
        if name.endswith("pose9") and width == 9:
            rots.append(off + 3)
    return {
        "action_frame": "tcp",
        "action_norm": "per_index",
        "obs_frame": "tool",
        "tool_pose_index": offsets["tool_pose9"][0],
        "rel_positions": rel,
        "rot_half_range_floor": 0.05,
        "obs_rotations": rots,
    }


def rotation_6d_to_matrix(r6: torch.Tensor) -> torch.Tensor:
    """``(..., 6)`` first two rows -> ``(..., 3, 3)`` (Gram-Schmidt; as
    :func:`crdagger.geometry.rotation_6d_to_matrix`)."""
    a, b = r6[..., :3], r6[..., 3:]
    x = F.normalize(a, dim=-1, eps=1e-9)
    y = F.normalize(b - (x * b).sum(-1, keepdim=True) * x, dim=-1, eps=1e-9)
    return torch.stack([x, y, torch.linalg.cross(x, y, dim=-1)], dim=-2)


def cosine_betas(n: int, max_beta: float = 0.999) -> torch.Tensor:
    """The ``squaredcos_cap_v2`` schedule (Nichol & Dhariwal 2021), as Diffusion Policy uses."""

    def alpha_bar(t: float) -> float:
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = [min(1 - alpha_bar((i + 1) / n) / alpha_bar(i / n), max_beta) for i in range(n)]
    return torch.tensor(betas, dtype=torch.float64)


class NoisyBatch(NamedTuple):
    """One training draw: normalised ``obs (B, To, Do)``, clean ``x0 (B, Ta, Da)``, ``noise``
    like ``x0``, steps ``k (B,)``, ``x_k = sqrt(a_k) x0 + sqrt(1 - a_k) noise`` and, for an
    image policy, the frames as the CNN takes them, ``image (B, To, 3, H, W)`` in ``[-1, 1]``
    (randomly shifted in training mode). :meth:`DiffusionPolicy.embed` encodes it."""

    obs: torch.Tensor
    x0: torch.Tensor
    noise: torch.Tensor
    k: torch.Tensor
    x_k: torch.Tensor
    image: torch.Tensor | None = None


class DDIMSampler:
    """Deterministic DDIM (eta = 0) over ``num_inference_steps`` of a ``K``-step DDPM schedule,
    clean-sample estimate clipped to ``[-1, 1]``.

    ``spacing="trailing"`` (Lin et al. 2024, "Common diffusion noise schedules and sample steps
    are flawed"): steps ``round(K - i K / n) - 1``, so sampling starts at ``k = K - 1`` where
    ``x_k`` really is pure noise. ``"leading"`` (the legacy default, diffusers' ``leading`` with
    no offset): ``k = i (K // n)``, which with 16 of 100 steps starts at ``k = 90`` — there
    ``x_k`` still holds ``sqrt(a_90) ~ 0.16`` of the signal, and measured here (gear-insert,
    near the axis) the 16-step plans spread ~6 mm across seeds against ~1.7 mm for 100 steps.
    """

    def __init__(
        self,
        alphas_cumprod: torch.Tensor,
        num_inference_steps: int,
        clip: bool,
        spacing: str = "leading",
    ):
        K, n = len(alphas_cumprod), num_inference_steps
        if spacing == "leading":
            ratio = K // n
            self.timesteps = [i * ratio for i in reversed(range(n))]
        elif spacing == "trailing":
            ts = [int(round(K - i * K / n)) - 1 for i in range(n)]
            self.timesteps = sorted(set(ts), reverse=True)
        else:
            raise ValueError(f"spacing must be leading or trailing, got {spacing!r}")
        self._prev = {
            k: (self.timesteps[j + 1] if j + 1 < len(self.timesteps) else -1)
            for j, k in enumerate(self.timesteps)
        }
        self.clip = clip
        self.ac = alphas_cumprod.double()

    def step(self, eps: torch.Tensor, k: int, x: torch.Tensor) -> torch.Tensor:
        a_t = float(self.ac[k])
        k_prev = self._prev[k]
        a_prev = float(self.ac[k_prev]) if k_prev >= 0 else 1.0
        x0 = (x - math.sqrt(1 - a_t) * eps) / math.sqrt(a_t)
        if self.clip:
            x0 = x0.clamp(-1.0, 1.0)
        return math.sqrt(a_prev) * x0 + math.sqrt(1 - a_prev) * eps


class DiffusionPolicy(nn.Module):
    """Observation encoder (+ image encoder) + conditional U-Net denoiser + normalisers.

    ``encode(obs (B, To, Do)[, image]) -> (B, E)``; ``sample(obs (B, To, Do), image=...) -> (B,
    Ta, Da)`` raw pose9; ``compute_loss(batch)`` with ``batch = {"obs": (B, To, Do), "action":
    (B, Ta, Da)}`` raw, plus ``"image": (B, To, H, W, 3)`` uint8 for an image policy.
    """

    def __init__(self, config: DiffusionConfig):
        super().__init__()
        self.config = c = config
        self.obs_normalizer = Normalizer(c.obs_dim)
        n_act = c.horizon * c.action_dim if c.action_norm == "per_index" else c.action_dim
        self.action_normalizer = Normalizer(n_act)
        image_width = 0 if c.image_shape is None else c.image_feature_dim
        self.encoder = ObsEncoder(
            c.obs_dim + image_width, c.n_obs_steps, c.embed_dim, c.encoder_hidden
        )
        self.denoiser = ConditionalUnet1D(
            c.action_dim,
            c.embed_dim,
            down_dims=c.down_dims,
            kernel_size=c.kernel_size,
            n_groups=c.n_groups,
            step_embed_dim=c.step_embed_dim,
        )
        # Built after the low-dim networks, so a low-dim policy draws its initial weights
        # exactly as before the image encoder existed.
        self.image_encoder: ImageEncoder | None = None
        if c.image_shape is not None:
            self.image_encoder = ImageEncoder(
                c.image_shape[:2],
                c.image_channels,
                c.image_keypoints,
                c.image_feature_dim,
                c.n_groups,
            )
        ac = torch.cumprod(1 - cosine_betas(c.num_train_timesteps), dim=0)
        # Derived from the config, so not saved: a checkpoint holds only learned state + stats.
        self.register_buffer("alphas_cumprod", ac.float(), persistent=False)

    # -- set-up --------------------------------------------------------------------------------
    def fit_normalizers(self, obs: torch.Tensor, action: torch.Tensor) -> None:
        """Statistics from training data.

        Legacy config: raw frames ``obs (..., Do)``, ``action (..., Da)``. Relative
        representations: whole samples ``obs (N, To, Do)``, ``action (N, Ta, Da)`` (raw,
        absolute), so the statistics are of what the networks see."""
        c = self.config
        if c.legacy:
            self.obs_normalizer.fit(obs)
            self.action_normalizer.fit(action)
            return
        if obs.ndim != 3 or action.ndim != 3:
            raise ValueError(
                "a relative representation fits its normalisers on samples: obs (N, To, Do) "
                f"and action (N, Ta, Da), got {tuple(obs.shape)} and {tuple(action.shape)}"
            )
        self._check_obs(obs)
        f = c.rot_half_range_floor
        obs_floor = torch.zeros(c.obs_dim)
        for i in c.obs_rotations:
            obs_floor[i : i + 6] = f
        self.obs_normalizer.fit(self.transform_obs(obs), obs_floor)
        act_floor = torch.zeros(c.horizon, c.action_dim)
        if c.action_dim == 9:
            act_floor[:, 3:9] = f
        y = self.to_model_action(obs, action)
        if c.action_norm == "per_index":
            self.action_normalizer.fit(y.flatten(1), act_floor.flatten())
        else:
            self.action_normalizer.fit(y, act_floor[0])

    # -- representation (raw <-> what the networks see) ---------------------------------------
    def _tool(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Newest measured tool position ``(B, 3)`` and rotation ``(B, 3, 3)``."""
        i = self.config.tool_pose_index
        last = obs[:, -1]
        return last[:, i : i + 3], rotation_6d_to_matrix(last[:, i + 3 : i + 9])

    def transform_obs(self, obs: torch.Tensor) -> torch.Tensor:
        """Raw ``(B, To, Do)`` -> the encoder's input frame (``obs_frame``), unnormalised."""
        c = self.config
        if c.obs_frame == "world":
            return obs
        i0 = c.tool_pose_index
        p = obs[:, -1:, i0 : i0 + 3]
        x = obs.clone()
        for i, g in c.rel_positions:
            d = obs[:, :, i : i + 3] - p
            x[:, :, i : i + 3] = d if g < 0 else d * obs[:, :, g : g + 1]
        return x

    def to_model_action(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Raw absolute pose9 ``(B, Ta, 9)`` -> the denoiser's frame (``action_frame``)."""
        if self.config.action_frame == "world":
            return action
        p, R = self._tool(obs)
        Rj = rotation_6d_to_matrix(action[..., 3:9])
        rel = R.transpose(-1, -2)[:, None] @ Rj
        return torch.cat([action[..., :3] - p[:, None], rel[..., :2, :].flatten(-2)], dim=-1)

    def from_model_action(self, obs: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`to_model_action`: -> absolute pose9 (rotation re-orthonormalised
        in the relative frame)."""
        if self.config.action_frame == "world":
            return y
        p, R = self._tool(obs)
        Rj = R[:, None] @ rotation_6d_to_matrix(y[..., 3:9])
        return torch.cat([y[..., :3] + p[:, None], Rj[..., :2, :].flatten(-2)], dim=-1)

    def _normalize_action(self, y: torch.Tensor) -> torch.Tensor:
        if self.config.action_norm == "per_index":
            return self.action_normalizer.normalize(y.flatten(1)).view_as(y)
        return self.action_normalizer.normalize(y)

    def _unnormalize_action(self, y: torch.Tensor) -> torch.Tensor:
        if self.config.action_norm == "per_index":
            return self.action_normalizer.unnormalize(y.flatten(1)).view_as(y)
        return self.action_normalizer.unnormalize(y)

    def n_parameters(self, trainable_only: bool = False) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable_only)

    def freeze_encoder(self) -> None:
        """Freeze the observation encoder and the image encoder (finetuning); the normaliser
        is fixed anyway."""
        for p in self.encoder.parameters():
            p.requires_grad_(False)
        if self.image_encoder is not None:
            for p in self.image_encoder.parameters():
                p.requires_grad_(False)

    # -- the pieces ----------------------------------------------------------------------------
    def _check_obs(self, obs: torch.Tensor) -> None:
        c = self.config
        if obs.ndim != 3 or obs.shape[1:] != (c.n_obs_steps, c.obs_dim):
            raise ValueError(
                f"obs must be (B, To={c.n_obs_steps}, Do={c.obs_dim}), got {tuple(obs.shape)}"
            )

    def _image_input(
        self,
        image: torch.Tensor | None,
        batch: int,
        generator: torch.Generator | None = None,
        shift: bool = False,
    ) -> torch.Tensor | None:
        """uint8 ``(B, To, H, W, 3)`` -> the CNN's input ``(B, To, 3, H, W)`` in ``[-1, 1]``
        (``None`` for a low-dim policy); ``shift``: each sample's frames moved together by one
        random offset of up to ``image_shift_px`` (from ``generator``)."""
        c = self.config
        if c.image_shape is None:
            if image is not None:
                raise ValueError("this policy has no image input: pass no image")
            return None
        want = (batch, c.n_obs_steps, *c.image_shape)
        if image is None:
            raise ValueError(
                f"this policy sees the wrist camera: pass image (B, To, H, W, 3) = {want} uint8"
            )
        if tuple(image.shape) != want or image.dtype != torch.uint8:
            raise ValueError(f"image must be {want} uint8, got {tuple(image.shape)} {image.dtype}")
        x = image.permute(0, 1, 4, 2, 3).float() * (2.0 / 255.0) - 1.0
        p = c.image_shift_px
        if not shift or p == 0:
            return x
        # A crop of the replicate-padded frames per sample (measured: ~10 ms a batch of 128 at
        # 96 px, one thread; one advanced-indexing gather instead took ~60 ms).
        B, To, C, H, W = x.shape
        padded = F.pad(x.flatten(0, 1), (p, p, p, p), mode="replicate")
        padded = padded.view(B, To, C, H + 2 * p, W + 2 * p)
        off = torch.randint(0, 2 * p + 1, (B, 2), generator=generator).tolist()
        return torch.stack(
            [padded[b, :, :, dy : dy + H, dx : dx + W] for b, (dy, dx) in enumerate(off)]
        )

    def _embed(self, obs_n: torch.Tensor, image: torch.Tensor | None) -> torch.Tensor:
        """Normalised ``obs (B, To, Do)`` and CNN-ready ``image`` -> ``(B, E)``."""
        if self.image_encoder is None:
            return self.encoder(obs_n)
        B, To = obs_n.shape[:2]
        feats = self.image_encoder(image.flatten(0, 1)).view(B, To, -1)  # type: ignore[union-attr]
        return self.encoder(torch.cat([obs_n, feats], dim=-1))

    def embed(self, nb: NoisyBatch) -> torch.Tensor:
        """The observation embedding ``(B, E)`` of a :meth:`noisy_batch` (with gradients)."""
        return self._embed(nb.obs, nb.image)

    def encode(self, obs: torch.Tensor, image: torch.Tensor | None = None) -> torch.Tensor:
        """Observation embedding: raw ``obs (B, To, Do)`` (and, for an image policy, ``image
        (B, To, H, W, 3)`` uint8) -> ``(B, E)``. Never augmented."""
        self._check_obs(obs)
        img = self._image_input(image, obs.shape[0])
        return self._embed(self.obs_normalizer.normalize(self.transform_obs(obs)), img)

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
        x0 = self._normalize_action(self.to_model_action(obs, action))
        noise = torch.randn(x0.shape, generator=generator, dtype=x0.dtype)
        k = torch.randint(0, c.num_train_timesteps, (x0.shape[0],), generator=generator)
        a = self.alphas_cumprod[k][:, None, None]
        x_k = a.sqrt() * x0 + (1 - a).sqrt() * noise
        obs_n = self.obs_normalizer.normalize(self.transform_obs(obs))
        image = self._image_input(batch.get("image"), obs.shape[0], generator, self.training)
        return NoisyBatch(obs_n, x0, noise, k, x_k, image)

    def compute_loss(
        self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """DDPM loss: MSE between predicted and drawn noise (normalised action space)."""
        nb = self.noisy_batch(batch, generator)
        eps = self.predict_noise(nb.x_k, nb.k, self.embed(nb))
        loss = F.mse_loss(eps, nb.noise)
        return loss, {"loss": float(loss.detach())}

    # -- inference -----------------------------------------------------------------------------
    @torch.no_grad()
    def sample(
        self,
        obs: torch.Tensor,
        *,
        image: torch.Tensor | None = None,
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        num_inference_steps: int | None = None,
    ) -> torch.Tensor:
        """DDIM: raw ``obs (B, To, Do)`` (and ``image (B, To, H, W, 3)`` uint8 for an image
        policy) -> raw actions ``(B, Ta, Da)`` (absolute pose9 whatever the ``action_frame``).

        Deterministic given the initial ``noise (B, Ta, Da)`` (drawn from ``generator`` if not
        given), so a saved and reloaded policy reproduces its actions exactly.
        """
        c = self.config
        emb = self.encode(obs, image)
        shape = (obs.shape[0], c.horizon, c.action_dim)
        x = torch.randn(shape, generator=generator) if noise is None else noise.clone()
        if tuple(x.shape) != shape:
            raise ValueError(f"noise must be {shape}, got {tuple(x.shape)}")
        sampler = DDIMSampler(
            self.alphas_cumprod,
            num_inference_steps or c.num_inference_steps,
            c.clip_sample,
            c.timestep_spacing,
        )
        kk = torch.empty(obs.shape[0], dtype=torch.long)
        for k in sampler.timesteps:
            eps = self.predict_noise(x, kk.fill_(k), emb)
            x = sampler.step(eps, k, x)
        return self.from_model_action(obs, self._unnormalize_action(x))
