"""Evaluation rollouts per second: episodes in lockstep with batched networks vs one at a time.

    python benchmarks/bench_rollouts.py [--task gear-insert] [--envs 16] [--seconds 3]

Runs the same ``--envs`` rollouts of the task under a paper-size diffusion base (untrained: the
cost of a network does not depend on its weights), alone and under a compliant residual, first
one after another (batch 1, what evaluation did before lockstep) and then all in one lockstep
batch, in this one process with one torch thread. Prints rollouts/s of each and the speed-up
as a ratio to the 4x goal of issue 18 (at 16 environments). Worker processes multiply both
by the cores on top (``crdagger eval --workers``). Lockstep batches the networks only:
each episode's physics and controller still cost what they cost alone, so the speed-up is
bounded by the share of a rollout that is inference, which a task with many contacts (the
meshing gear's teeth) makes smaller. Hence the split it also prints, per episode tick: the
episode's own loop (physics, servo, sensors, controller, recording: ``sim``) and the policy
stack (networks and the stack's per-episode interpolation: ``policy``, from each recording's
``policy_s``), and the bound on the speed-up that follows from it: even with batched policy
calls that cost nothing, lockstep gives at most (single sim + single policy) / batched sim.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from crdagger import geometry
from crdagger.policies.base import BasePolicy
from crdagger.policies.diffusion import DiffusionConfig, DiffusionPolicy
from crdagger.policies.residual import CompliantResidualPolicy, ResidualConfig
from crdagger.policies.residual_runner import ResidualRunner, ResidualTiming
from crdagger.runtime.episode import Rollout, RuntimeConfig, run_lockstep
from crdagger.runtime.stack import PolicyStack
from crdagger.sim.tasks import get_task

GOAL = 4.0


def models(task):
    """Paper-size base and residual, seeded; normalisers fit around the start pose so the
    untrained plans stay near it and the controller never faults."""
    torch.manual_seed(0)
    base = DiffusionPolicy(DiffusionConfig(obs_dim=task.obs_dim))
    physics = task.make_physics(task.test_case(0))
    task.reset(physics, np.random.default_rng(0))
    obs = np.stack([task.observe(physics, np.random.default_rng(k)) for k in range(8)])
    obs = torch.tensor(obs, dtype=torch.float32)[:, None].repeat(1, 2, 1)
    p9 = torch.tensor(geometry.matrix_to_pose9(physics.robot.tcp_pose()), dtype=torch.float32)
    base.fit_normalizers(obs, p9 + 0.002 * torch.randn(64, 32, 9))
    res = CompliantResidualPolicy(ResidualConfig(embed_dim=base.config.embed_dim))
    with torch.no_grad():
        res.head[-1].weight.mul_(0.01)
        res.head[-1].bias.zero_()
        res.action_mean.copy_(torch.tensor([0, 0, 0, 1, 0, 0, 0, 1, 0] + [0.0] * 6))
    return base.eval(), res.eval()


def rollouts_per_s(task, base, res, envs: int, batch: int, seconds: float) -> dict:
    """Rollouts/s of ``envs`` rollouts run ``batch`` at a time, and the per-tick split of their
    time: ``sim_us`` (the episodes' own loops) and ``policy_us`` (the policy stacks)."""
    cases = task.test_cases()
    ro = []
    for j in range(envs):
        r = None if res is None else ResidualRunner(res, ResidualTiming(lookahead_s=0.028), j)
        stack = PolicyStack(BasePolicy(base, seed=j), r, seed=j)
        ro.append(Rollout(cases[j % len(cases)], stack, seed=j, mode="none"))
    cfg = RuntimeConfig(duration_s=seconds)
    recs = []
    t0 = time.perf_counter()
    for b in range(0, envs, batch):
        recs += run_lockstep(task, ro[b : b + batch], cfg)
    wall = time.perf_counter() - t0
    ticks = sum(len(r.streams["robot"]["t"]) for r in recs)
    policy = sum(r.meta["policy_s"] for r in recs)
    return {
        "per_s": envs / wall,
        "sim_us": 1e6 * (wall - policy) / ticks,
        "policy_us": 1e6 * policy / ticks,
    }


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="gear-insert")
    ap.add_argument("--envs", type=int, default=16)
    ap.add_argument("--seconds", type=float, default=3.0, help="simulated seconds per rollout")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    task = get_task(args.task)
    base, res = models(task)
    out = {}
    for label, r in (("base", None), ("base+residual", res)):
        one = rollouts_per_s(task, base, r, args.envs, 1, args.seconds)
        lock = rollouts_per_s(task, base, r, args.envs, args.envs, args.seconds)
        speedup = lock["per_s"] / one["per_s"]
        bound = (one["sim_us"] + one["policy_us"]) / lock["sim_us"]
        out[label] = {
            "single_per_s": one["per_s"],
            "batched_per_s": lock["per_s"],
            "speedup": speedup,
            "single_us_per_tick": {"sim": one["sim_us"], "policy": one["policy_us"]},
            "batched_us_per_tick": {"sim": lock["sim_us"], "policy": lock["policy_us"]},
            "speedup_bound": bound,
        }
        print(
            f"{task.name}, {label}: {one['per_s']:.2f} rollouts/s one at a time, "
            f"{lock['per_s']:.2f} in lockstep of {args.envs} ({args.seconds:g} s each): "
            f"{speedup:.2f}x = {speedup / GOAL:.2f} x the {GOAL:g}x goal"
        )
        print(
            f"  per episode tick: one at a time sim {one['sim_us']:.0f} us + policy "
            f"{one['policy_us']:.0f} us; lockstep sim {lock['sim_us']:.0f} us + policy "
            f"{lock['policy_us']:.0f} us; bound with free batched policies {bound:.2f}x"
        )
    return out


if __name__ == "__main__":
    print(json.dumps(main()))
