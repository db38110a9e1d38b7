"""What runs under the controller: a policy spec resolved into a per-episode policy object.

Specs (what ``--policy`` accepts):

- ``expert``: the privileged, force-aware scripted expert (demos);
- ``degraded-expert``: the same script on noisy observations without force — a stand-in for a
  position-only policy until a base policy is trained, and kept for tests;
- a checkpoint directory of a base policy (``crdagger train --method base|retrain|finetune...``),
  optionally with a residual checkpoint on top (``--residual DIR``).

Models are loaded once per process; each episode gets a fresh, seeded policy state.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

SCRIPTED = ("expert", "degraded-expert")


@dataclass(frozen=True)
class PolicySpec:
    base: str
    """``expert``, ``degraded-expert`` or a base checkpoint directory."""
    residual: str | None = None
    """A residual checkpoint directory (only over a base checkpoint)."""

    def __post_init__(self):
        if self.base not in SCRIPTED and not Path(self.base).is_dir():
            raise ValueError(
                f"policy {self.base!r} is neither {' nor '.join(SCRIPTED)} nor a checkpoint directory"
            )
        if self.residual is not None:
            if self.base in SCRIPTED:
                raise ValueError(
                    "a residual runs on top of a trained base policy, not a scripted one"
                )
            if not Path(self.residual).is_dir():
                raise ValueError(f"residual checkpoint {self.residual!r} is not a directory")

    @property
    def label(self) -> str:
        if self.base in SCRIPTED:
            return self.base
        name = Path(self.base).name
        return name if self.residual is None else f"{name}+{Path(self.residual).name}"


class PolicyFactory:
    """Builds the policy for each episode of one task (loads checkpoints once)."""

    def __init__(self, task, spec: PolicySpec):
        self.task, self.spec = task, spec
        self._base = self._residual = None
        if spec.base not in SCRIPTED:
            import torch

            from crdagger.policies.base import BasePolicy

            # Batch-1 inference is latency-bound: one thread is as fast as two on an idle
            # machine and far faster on a loaded one (measured: 2 threads collapse under load).
            torch.set_num_threads(1)

            self._base = BasePolicy.load(
                spec.base, expect_task=task.name, expect_obs_width=task.obs_dim
            )
            if spec.residual is not None:
                from crdagger.policies.residual_runner import ResidualRunner

                self._residual = ResidualRunner.load(spec.residual, expect_task=task.name)
                trained_on = self._residual.base_checkpoint
                if trained_on is not None and trained_on.resolve() != Path(spec.base).resolve():
                    import warnings

                    warnings.warn(
                        f"residual {spec.residual} was trained over base {trained_on}, "
                        f"not {spec.base}",
                        stacklevel=2,
                    )

    def runtime_for(self, runtime):
        """``runtime`` as this factory's policies need it: a base trained on wrist-camera
        images gets the camera rendered (``obs="image"``)."""
        from dataclasses import replace

        sees = self._base is not None and self._base.image_shape is not None
        return replace(runtime, obs="image") if sees and runtime.obs != "image" else runtime

    def __call__(self, case, seed: int):
        task, spec = self.task, self.spec
        if spec.base == "expert":
            return task.expert(
                case, np.random.default_rng(seed + 1), source="privileged", use_force=True
            )
        if spec.base == "degraded-expert":
            return task.expert(
                case, np.random.default_rng(seed + 1), source="observed", use_force=False
            )
        from crdagger.policies.base import BasePolicy
        from crdagger.policies.residual_runner import ResidualRunner
        from crdagger.runtime.stack import PolicyStack

        # Each episode its own state (observation history, noise generators) over the shared
        # networks, so episodes can run side by side (runtime.episode.run_lockstep).
        b, r = self._base, self._residual
        base = BasePolicy(b.model, b.info, seed, b.num_inference_steps)
        residual = None if r is None else ResidualRunner(r.model, r.timing, seed, r.info)
        return PolicyStack(base, residual, seed=seed)
