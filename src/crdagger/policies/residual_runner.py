"""The residual at deployment: numpy in, poses out, plus its checkpoint format.

A residual checkpoint is a regular policy checkpoint (``kind = "residual"``) whose
``model_config`` holds the sample geometry (:class:`~crdagger.policies.residual.ResidualGeometry`:
horizon, pose history, force window, strides, frame spacing) and whose config.json also records
the look-ahead the labels were made with (``residual_timing``) and the base checkpoint it was
trained on top of (``base_checkpoint``): a residual is only meaningful over that base.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from crdagger import geometry
from crdagger.policies.checkpoint import CheckpointError, load_policy, read_checkpoint
from crdagger.policies.residual import CompliantResidualPolicy, ResidualGeometry


@dataclass(frozen=True)
class ResidualTiming:
    """When the residual's output frames are meant to be reached."""

    lookahead_s: float
    """The decomposition look-ahead L: frame k is executed L before its label time."""

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> ResidualTiming:
        # Checkpoints from before the sample geometry also held its frame spacing and strides
        # here (always the defaults, which the geometry now declares).
        return cls(lookahead_s=float(d["lookahead_s"]))


class ResidualRunner:
    """Implements :class:`crdagger.runtime.stack.ResidualModel` for a trained residual."""

    def __init__(
        self, model: CompliantResidualPolicy, timing: ResidualTiming, seed: int = 0, info=None
    ):
        self.model = model.eval()
        self.timing = timing
        self.info = info
        self.geometry: ResidualGeometry = model.config.geometry
        self.use_force = model.config.use_force
        self.base_action = model.config.base_action
        self.lookahead_s = timing.lookahead_s
        self._gen = torch.Generator().manual_seed(seed)

    @classmethod
    def load(
        cls, directory: str | os.PathLike[str], *, expect_task: str | None = None, seed: int = 0
    ) -> ResidualRunner:
        model = load_policy(directory, expect_task=expect_task, expect_kind="residual")
        info = read_checkpoint(directory)
        timing = info.raw.get("residual_timing")
        if not isinstance(timing, dict) or "lookahead_s" not in timing:
            raise CheckpointError(f"{directory} lacks residual_timing: not a residual checkpoint")
        return cls(model, ResidualTiming.from_json(timing), seed, info)  # type: ignore[arg-type]

    @property
    def base_checkpoint(self) -> Path | None:
        p = None if self.info is None else self.info.raw.get("base_checkpoint")
        return None if p is None else Path(p)

    def reset(self, seed: int) -> None:
        self._gen.manual_seed(seed)

    def predict(
        self, embedding: np.ndarray, poses9: np.ndarray, wrench: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(E,)``, ``(P, 9)``, ``(W, 6)`` -> deltas ``(H, 4, 4)`` and target wrenches ``(H, 6)``.

        A force window with non-finite samples is repaired by holding the last finite value
        (a dropped sensor packet must not poison the network input)."""
        ((deltas, wrenches),) = ResidualRunner.predict_episodes(
            [self], [(embedding, poses9, wrench)]
        )
        return deltas, wrenches

    @staticmethod
    def predict_episodes(
        runners: list[ResidualRunner], inputs: list[tuple]
    ) -> list[tuple[np.ndarray, np.ndarray]]:
        """:meth:`predict` for several episodes in one network call (the runners share one
        model; each sampling head draws its noise from its own episode's generator)."""
        r0 = runners[0]
        if any(r.model is not r0.model for r in runners):
            raise ValueError("predict_episodes: the runners must share one model")
        c = r0.model.config
        emb = torch.as_tensor(np.stack([np.asarray(e, dtype=np.float32) for e, _, _ in inputs]))
        p = torch.as_tensor(np.stack([np.asarray(q, dtype=np.float32) for _, q, _ in inputs]))
        w = None
        if r0.use_force:
            ws = []
            for _, _, wrench in inputs:
                w_np = np.asarray(wrench, dtype=np.float32)
                ws.append(w_np if np.all(np.isfinite(w_np)) else _hold_last_finite(w_np))
            w = torch.from_numpy(np.stack(ws))
        noise = None
        if c.head != "mlp":
            noise = torch.cat([r.draw_noise() for r in runners])
        out = r0.model.predict(emb, p, w, noise=noise).double().numpy()
        deltas = geometry.pose9_to_matrix(out[:, :, :9])
        wrenches = out[:, :, 9:] if r0.use_force else np.zeros((len(runners), c.horizon, 6))
        return [(deltas[i], wrenches[i]) for i in range(len(runners))]

    def draw_noise(self) -> torch.Tensor:
        """The noise ``(1, H, A)`` of this episode's next sampled prediction (Gaussian and flow
        heads), from its own generator."""
        c = self.model.config
        return torch.randn((1, c.horizon, c.action_dim), generator=self._gen)


def _hold_last_finite(w: np.ndarray) -> np.ndarray:
    w = w.copy()
    ok = np.isfinite(w).all(axis=1)
    last = np.zeros(w.shape[1], dtype=w.dtype)
    for i in range(len(w)):
        if ok[i]:
            last = w[i]
        else:
            w[i] = last
    return w
