"""Shared by the runtime tests: stream digests of a recording, and a tiny seeded policy stack
(an untrained base and a small random residual) that exercises the path evaluation spends its
time in without any training."""

from __future__ import annotations

import hashlib
import json

import numpy as np


def digest_stream(fields: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for name in sorted(fields):
        a = np.ascontiguousarray(fields[name])
        h.update(f"{name}:{a.dtype.str}:{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def digests(rec) -> dict[str, str]:
    """One digest per recorded stream and one of the metadata (less its clock readings)."""
    out = {name: digest_stream(fields) for name, fields in sorted(rec.streams.items())}
    clocks = ("wall_time_s", "policy_s")  # the episode's wall time, its policy calls' time
    meta = {k: v for k, v in rec.meta.items() if k not in clocks}
    out["meta"] = hashlib.sha256(
        json.dumps(meta, sort_keys=True, default=repr).encode()
    ).hexdigest()[:16]
    return out


def tiny_stack_models(task):
    """``(base DiffusionPolicy, CompliantResidualPolicy)``, seeded, untrained and tiny; the
    residual's output layer is scaled down so its deltas stay small and the controller never
    faults."""
    import torch

    from crdagger import geometry
    from crdagger.policies.diffusion import DiffusionConfig, DiffusionPolicy
    from crdagger.policies.residual import CompliantResidualPolicy, ResidualConfig

    torch.manual_seed(0)
    base = DiffusionPolicy(
        DiffusionConfig(
            obs_dim=task.obs_dim, down_dims=(16, 32), encoder_hidden=(32,), embed_dim=16
        )
    )
    physics = task.make_physics(task.test_case(0))
    task.reset(physics, np.random.default_rng(0))
    obs = np.stack([task.observe(physics, np.random.default_rng(k)) for k in range(8)])
    obs = torch.tensor(obs, dtype=torch.float32)[:, None].repeat(1, 2, 1)
    p9 = torch.tensor(geometry.matrix_to_pose9(physics.robot.tcp_pose()), dtype=torch.float32)
    base.fit_normalizers(obs, p9 + 0.002 * torch.randn(64, 32, 9))
    res = CompliantResidualPolicy(ResidualConfig(embed_dim=16))
    with torch.no_grad():
        res.head[-1].weight.mul_(0.01)
        res.head[-1].bias.zero_()
        res.action_mean.copy_(torch.tensor([0, 0, 0, 1, 0, 0, 0, 1, 0] + [0.0] * 6))
    return base.eval(), res.eval()


def tiny_stack(base, residual, base_seed: int, residual_seed: int, seed: int):
    """A :class:`PolicyStack` with its own state over the shared networks."""
    from crdagger.policies.base import BasePolicy
    from crdagger.policies.residual_runner import ResidualRunner, ResidualTiming
    from crdagger.runtime.stack import PolicyStack

    runner = None
    if residual is not None:
        runner = ResidualRunner(residual, ResidualTiming(lookahead_s=0.028), seed=residual_seed)
    return PolicyStack(BasePolicy(base, seed=base_seed), runner, seed=seed)


def tiny_base(demos: int, batch_size: int, obs: str = "lowdim"):
    """In the workspace of ``CRDAGGER_HOME``: ``demos`` expert demos of gear-insert (with the
    wrist camera for ``obs="image"``) and a base trained on them for two steps, on one torch
    thread. Returns (task, base checkpoint dir)."""
    import torch

    from crdagger import workspace
    from crdagger.runtime.collect import CollectConfig, collect_to_store
    from crdagger.runtime.episode import RuntimeConfig
    from crdagger.sim.tasks import get_task
    from crdagger.training.fit import FitConfig
    from crdagger.training.methods import TrainRequest, train

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        task = get_task("gear-insert")
        store = workspace.new_store_path(task.name, "demos")
        runtime = RuntimeConfig(obs=obs)
        collect_to_store(task, CollectConfig(mode="expert", episodes=demos, runtime=runtime), store)
        base = workspace.new_model_dir(task.name, "base")
        model = {"down_dims": (16, 32), "encoder_hidden": (32,), "embed_dim": 16}
        if obs == "image":
            model["image_shape"] = (96, 96, 3)
        train(
            TrainRequest(
                method="base",
                task=task.name,
                data=(store,),
                out_dir=base,
                model=model,
                fit=FitConfig(epochs=1, max_steps=2, batch_size=batch_size, warmup_steps=1),
            )
        )
    finally:
        torch.set_num_threads(threads)
    return task, base
