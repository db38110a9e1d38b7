"""The runtime's handle on a trained diffusion base policy.

::

    policy = BasePolicy.load(ckpt_dir, expect_task="gear-insert", seed=0)
    policy.reset()                                  # new episode: clear history, re-seed noise
    hist = policy.observe(obs)                      # every 10 Hz observation (Do,) -> (To, Do)
    poses = policy.act(hist)                        # (32, 4, 4) T_world_tcp
    times = t_obs + policy.action_offsets_s         # (32,) [s] episode time of each pose
    # execute poses[:policy.n_action_steps] (12 by default), then re-plan (about every 1.2 s)

Frame ``j`` of a plan is for time ``t_obs + (j + 1) * action_dt_s``, where ``t_obs`` is the time
of the newest observation in the history (the same convention as the training labels,
:mod:`crdagger.training.datasets`). Poses are absolute, world (task) frame, rotation
re-orthonormalised from the predicted 6-D rotation.

A base trained with ``--obs-force`` (``force_window > 0``) also needs the contact-wrench window
with every observation, ``observe(obs, wrench)`` with ``wrench`` ``(force_window, 6)`` sampled
every ``force_stride`` control ticks (the stack keeps that ring; see
:mod:`crdagger.policies.diffusion`).

A base trained on wrist-camera images (``image_shape`` set, ``crdagger train --obs image``)
needs the frame taken at each observation, ``observe(obs, image=rgb)`` with ``rgb (H, W, 3)``
uint8 (the runtime's ``physics.episode["image"]`` under ``RuntimeConfig(obs="image")``). Its
history is then an :class:`ObsFrames` (low-dim ``(To, Do)`` and frames ``(To, H, W, 3)``)
instead of an array; :meth:`~BasePolicy.act`, :meth:`~BasePolicy.encode` and the batched
:meth:`~BasePolicy.act_episodes` / :meth:`~BasePolicy.encode_episodes` take either kind
(:func:`stack_histories` stacks several along a new batch axis).
"""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch

from crdagger import geometry
from crdagger.policies.checkpoint import CheckpointInfo, load_policy, read_checkpoint
from crdagger.policies.diffusion import DiffusionPolicy

__all__ = ["BasePolicy", "ObsFrames", "ObsHistory", "stack_histories"]


class ObsFrames(NamedTuple):
    """An image policy's observation history: ``lowdim (To, Do)`` float32 and the wrist-camera
    frames taken with them, ``image (To, H, W, 3)`` uint8 (both with a leading batch axis when
    batched)."""

    lowdim: np.ndarray
    image: np.ndarray


def stack_histories(histories: Sequence[np.ndarray | ObsFrames]) -> np.ndarray | ObsFrames:
    """Several episodes' histories along a new batch axis: ``(B, To, Do)``, or an
    :class:`ObsFrames` of ``(B, To, Do)`` and ``(B, To, H, W, 3)``."""
    if histories and isinstance(histories[0], ObsFrames):
        return ObsFrames(
            np.stack([h.lowdim for h in histories]), np.stack([h.image for h in histories])
        )
    return np.stack(histories)


class ObsHistory:
    """The last ``n_steps`` observation frames, oldest first; before ``n_steps`` frames have
    arrived the oldest is repeated (as the training samples are padded at an episode's start).
    With ``image_shape`` each frame comes with its camera frame, kept the same way."""

    def __init__(self, n_steps: int, obs_dim: int, image_shape: tuple[int, int, int] | None = None):
        self.n_steps, self.obs_dim, self.image_shape = n_steps, obs_dim, image_shape
        self._frames: deque[np.ndarray] = deque(maxlen=n_steps)
        self._images: deque[np.ndarray] = deque(maxlen=n_steps)

    def reset(self) -> None:
        self._frames.clear()
        self._images.clear()

    def push(self, obs: np.ndarray, image: np.ndarray | None = None) -> np.ndarray | ObsFrames:
        """Add one frame ``(Do,)`` (and its ``image (H, W, 3)`` uint8 where the history has
        images); return the stacked history ``(To, Do)`` float32, or an :class:`ObsFrames`."""
        obs = np.asarray(obs, dtype=np.float32)
        if obs.shape != (self.obs_dim,):
            raise ValueError(f"observation must be ({self.obs_dim},), got {obs.shape}")
        if self.image_shape is not None:
            if image is None:
                raise ValueError(
                    f"this base policy sees the wrist camera: pass the frame {self.image_shape} "
                    "uint8 with every observation (the runtime has it under "
                    'RuntimeConfig(obs="image"), i.e. --obs image)'
                )
            image = np.asarray(image)
            if image.shape != self.image_shape or image.dtype != np.uint8:
                raise ValueError(
                    f"camera frame must be {self.image_shape} uint8, got {image.shape} "
                    f"{image.dtype}"
                )
            # A copy: the runtime reuses its frame buffer.
            self._push(self._images, image.copy())
        self._push(self._frames, obs)
        lowdim = np.stack(self._frames)
        if self.image_shape is None:
            return lowdim
        return ObsFrames(lowdim, np.stack(self._images))

    def _push(self, ring: deque[np.ndarray], x: np.ndarray) -> None:
        if not ring:
            ring.extend([x] * self.n_steps)
        else:
            ring.append(x)


class BasePolicy:
    """A :class:`DiffusionPolicy` for the runtime: numpy in, 4x4 poses out, seeded noise.

    Args:
        model: the trained network (its normalisers inside).
        info: the checkpoint it came from (task, specs, lineage), if any.
        seed: seeds the DDIM initial noise; :meth:`reset` re-seeds, so an episode is
            reproducible.
        num_inference_steps: DDIM steps (default: the model config's, 16).
    """

    def __init__(
        self,
        model: DiffusionPolicy,
        info: CheckpointInfo | None = None,
        seed: int = 0,
        num_inference_steps: int | None = None,
    ):
        self.model = model.eval()
        self.info = info
        self.seed = seed
        self.num_inference_steps = num_inference_steps
        c = model.config
        self.history = ObsHistory(c.n_obs_steps, c.obs_dim, c.image_shape)
        self._gen = torch.Generator().manual_seed(seed)

    @classmethod
    def load(
        cls,
        directory: str | os.PathLike[str],
        *,
        expect_task: str | None = None,
        expect_obs_width: int | None = None,
        seed: int = 0,
        num_inference_steps: int | None = None,
    ) -> BasePolicy:
        model = load_policy(
            directory,
            expect_task=expect_task,
            expect_obs_width=expect_obs_width,
            expect_kind="diffusion",
        )
        return cls(model, read_checkpoint(directory), seed, num_inference_steps)  # type: ignore[arg-type]

    # -- facts the runtime needs ------------------------------------------------------------
    @property
    def task(self) -> str | None:
        return None if self.info is None else self.info.task

    @property
    def n_obs_steps(self) -> int:
        return self.model.config.n_obs_steps

    @property
    def obs_dim(self) -> int:
        """Width of one frame the network sees (the task's observation, then any wrench
        window)."""
        return self.model.config.obs_dim

    @property
    def force_window(self) -> int:
        """Contact-wrench samples :meth:`observe` needs with each observation (0: none)."""
        return self.model.config.force_window

    @property
    def force_stride(self) -> int:
        """Control ticks between those samples."""
        return self.model.config.force_stride

    @property
    def image_shape(self) -> tuple[int, int, int] | None:
        """``(H, W, 3)`` of the camera frame :meth:`observe` needs with each observation
        (``None``: a low-dim policy)."""
        return self.model.config.image_shape

    @property
    def horizon(self) -> int:
        return self.model.config.horizon

    @property
    def action_dt_s(self) -> float:
        return self.model.config.action_dt_s

    @property
    def n_action_steps(self) -> int:
        """Poses to execute before re-planning (config default 12, as the authors)."""
        return self.model.config.n_action_steps

    @property
    def action_offsets_s(self) -> np.ndarray:
        """``(Ta,)`` time of each planned pose after the newest observation [s]."""
        return self.action_dt_s * np.arange(1, self.horizon + 1)

    # -- episode -------------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> None:
        """Start an episode: clear the observation history and re-seed the sampler noise."""
        if seed is not None:
            self.seed = seed
        self.history.reset()
        self._gen.manual_seed(self.seed)

    def observe(
        self,
        obs: np.ndarray,
        wrench: np.ndarray | None = None,
        image: np.ndarray | None = None,
    ) -> np.ndarray | ObsFrames:
        """Push one observation (the task's, ``(Do - 6 W,)``) and, for a base with force input,
        its wrench window ``wrench (W, 6)``, oldest first, and for an image base the camera
        frame ``image (H, W, 3)`` uint8; returns the stacked history ``(To, Do)`` (an image
        base: :class:`ObsFrames`). A low-dim base ignores ``image``, so one runtime call serves
        both kinds when the episode renders the camera."""
        return self.history.push(
            self.frame(obs, wrench), image if self.image_shape is not None else None
        )

    def frame(self, obs: np.ndarray, wrench: np.ndarray | None = None) -> np.ndarray:
        """One network input frame ``(Do,)``: the task observation, then the flattened wrench
        window when the policy has one."""
        W = self.force_window
        if W == 0:
            if wrench is not None:
                raise ValueError("this base policy has no force input: pass no wrench window")
            return obs
        if wrench is None:
            raise ValueError(f"this base policy sees force: pass the wrench window ({W}, 6)")
        w = np.asarray(wrench, dtype=np.float32)
        if w.shape != (W, 6):
            raise ValueError(f"wrench window must be ({W}, 6), got {w.shape}")
        if not np.isfinite(w).all():
            # A dropped sensor packet: hold the last finite sample (as the residual runner),
            # zeros before the first one; a NaN must not end the plan.
            w = w.copy()
            last = np.zeros(6, np.float32)
            for i in range(W):
                if np.isfinite(w[i]).all():
                    last = w[i]
                else:
                    w[i] = last
        return np.concatenate([np.asarray(obs, dtype=np.float32).ravel(), w.ravel()])

    # -- inference -----------------------------------------------------------------------------
    def _as_batch(
        self, obs_history: np.ndarray | ObsFrames
    ) -> tuple[torch.Tensor, torch.Tensor | None, bool]:
        """``(obs (B, To, Do), image (B, To, H, W, 3) or None, single)`` tensors."""
        images = None
        if isinstance(obs_history, ObsFrames):
            obs_history, images = obs_history
        elif self.image_shape is not None:
            raise ValueError(
                "this base policy sees the wrist camera: pass the ObsFrames history that "
                "observe(obs, image=frame) returns"
            )
        x = np.asarray(obs_history, dtype=np.float32)
        single = x.ndim == 2
        x = x[None] if single else x
        if x.ndim != 3 or x.shape[1:] != (self.n_obs_steps, self.obs_dim):
            raise ValueError(
                f"obs_history must be ({self.n_obs_steps}, {self.obs_dim}) or (B, "
                f"{self.n_obs_steps}, {self.obs_dim}), got {np.shape(obs_history)}"
            )
        if not np.all(np.isfinite(x)):
            raise ValueError("obs_history contains NaN or inf")
        img = None
        if images is not None:
            im = np.asarray(images)
            im = im[None] if single else im
            if im.dtype != np.uint8 or im.shape[:2] != x.shape[:2]:
                raise ValueError(
                    f"the history's images must be uint8 with the same (B, To) {x.shape[:2]} "
                    f"as its observations, got {im.shape} {im.dtype}"
                )
            img = torch.from_numpy(np.ascontiguousarray(im))
        return torch.from_numpy(x), img, single

    def act_pose9(
        self, obs_history: np.ndarray | ObsFrames, noise: np.ndarray | None = None
    ) -> np.ndarray:
        """``(To, Do)`` -> ``(Ta, 9)`` pose9 plan (or batched ``(B, To, Do)`` -> ``(B, Ta, 9)``;
        an image base takes the :class:`ObsFrames` history).

        ``noise`` ``([B,] Ta, 9)`` fixes the DDIM start; otherwise it is drawn from the policy's
        seeded generator."""
        obs, image, single = self._as_batch(obs_history)
        z = None
        if noise is not None:
            z = torch.as_tensor(np.asarray(noise, dtype=np.float32))
            z = z[None] if single else z
        out = self.model.sample(
            obs,
            image=image,
            noise=z,
            generator=self._gen,
            num_inference_steps=self.num_inference_steps,
        )
        a = out.double().numpy()
        return a[0] if single else a

    def act(
        self, obs_history: np.ndarray | ObsFrames, noise: np.ndarray | None = None
    ) -> np.ndarray:
        """``(To, Do)`` -> ``(Ta, 4, 4)`` planned ``T_world_tcp`` (batched: ``(B, Ta, 4, 4)``)."""
        return geometry.pose9_to_matrix(self.act_pose9(obs_history, noise))

    def draw_noise(self) -> torch.Tensor:
        """The DDIM start ``(1, Ta, Da)`` of this policy's next plan, from its own generator
        (what :meth:`act` draws)."""
        c = self.model.config
        return torch.randn((1, c.horizon, c.action_dim), generator=self._gen)

    @staticmethod
    def act_episodes(
        policies: list[BasePolicy], histories: list[np.ndarray | ObsFrames]
    ) -> np.ndarray:
        """One plan for each of several episodes' policies in one network call:
        ``(B, Ta, 4, 4)``. Each episode's noise comes from its own generator, so an episode's
        plan does not depend on which others share the batch beyond float rounding (a batch of
        one is :meth:`act` bit for bit). The policies must share one model."""
        model = policies[0].model
        if any(p.model is not model for p in policies):
            raise ValueError("act_episodes: the policies must share one model")
        noise = torch.cat([p.draw_noise() for p in policies]).numpy()
        return policies[0].act(stack_histories(histories), noise)

    @staticmethod
    def encode_episodes(
        policies: list[BasePolicy], histories: list[np.ndarray | ObsFrames]
    ) -> np.ndarray:
        """:meth:`encode` of several episodes' histories in one call ``(B, E)`` (the policies
        must share one model)."""
        model = policies[0].model
        if any(p.model is not model for p in policies):
            raise ValueError("encode_episodes: the policies must share one model")
        return policies[0].encode(stack_histories(histories))

    def encode(self, obs_history: np.ndarray | ObsFrames) -> np.ndarray:
        """Observation embedding ``(To, Do) -> (E,)`` (batched ``(B, E)``; an image base takes
        the :class:`ObsFrames` history and its frozen image encoder sees the frames), as the
        residual sees it."""
        obs, image, single = self._as_batch(obs_history)
        with torch.no_grad():
            e = self.model.encode(obs, image).numpy()
        return e[0] if single else e
