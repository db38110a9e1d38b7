"""Policies: the diffusion base policy, the compliant residual, normalisers, checkpoints.

Runtime / evaluation::

    from crdagger.policies import BasePolicy
    policy = BasePolicy.load(ckpt_dir, expect_task=task.name)   # refuses another task's model
    poses = policy.act(policy.observe(obs))                     # (32, 4, 4) T_world_tcp

Training / the residual::

    from crdagger.policies import DiffusionConfig, DiffusionPolicy, load_policy
    base = load_policy(ckpt_dir, expect_task=task)               # DiffusionPolicy, eval mode
    emb = base.encode(obs)                                       # (B, To, Do) -> (B, E), frozen

Names are imported lazily so that importing this package does not import torch.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "Normalizer": "normalizer",
    "DiffusionConfig": "diffusion",
    "DiffusionPolicy": "diffusion",
    "DDIMSampler": "diffusion",
    "ObsEncoder": "nets",
    "ImageEncoder": "nets",
    "ConditionalUnet1D": "nets",
    "BasePolicy": "base",
    "ObsHistory": "base",
    "ObsFrames": "base",
    "CheckpointError": "checkpoint",
    "CheckpointInfo": "checkpoint",
    "load_policy": "checkpoint",
    "read_checkpoint": "checkpoint",
    "register_model_kind": "checkpoint",
    "save_policy": "checkpoint",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    try:
        module = _EXPORTS[name]
    except KeyError:
        raise AttributeError(f"module 'crdagger.policies' has no attribute {name!r}") from None
    return getattr(importlib.import_module(f"crdagger.policies.{module}"), name)


def __dir__() -> list[str]:
    return __all__
