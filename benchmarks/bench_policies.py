"""Cost of the policies, as ratios to their budgets (DESIGN.md §6).

    python benchmarks/bench_policies.py [--threads 2] [--obs-dim 12] [--representation relative]
                                        [--json]

Diffusion base policy: the batch-1 inference time of one re-plan (encode + 16 DDIM denoiser
steps -> 32 poses) as a ratio to the 1 s budget and to the 50 ms target, the parameter count,
and training speed (optimiser steps/s and samples/s at batch 128).

Compliant residual: one batch-1 step as the 50 Hz stack calls it (``ResidualRunner.predict``:
numpy embedding, pose history and force window in -> 5 delta poses and target wrenches out),
per head, as a ratio to the 20 ms budget and to the 1 ms target. Best of several repeats: the
machine is shared.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from crdagger.policies.base import BasePolicy
from crdagger.policies.diffusion import DiffusionConfig, DiffusionPolicy, relative_layout
from crdagger.policies.residual import HEADS, CompliantResidualPolicy, ResidualConfig
from crdagger.policies.residual_runner import ResidualRunner, ResidualTiming

BUDGET_S, TARGET_S = 1.0, 0.050
RESIDUAL_BUDGET_S, RESIDUAL_TARGET_S = 0.020, 0.001


def _best(fn, n: int, repeats: int) -> float:
    fn()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t0) / n)
    return best


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--obs-dim", type=int, default=12)
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--down-dims", type=int, nargs="+", default=None)
    ap.add_argument("--kernel-size", type=int, default=None)
    ap.add_argument(
        "--representation",
        choices=("relative", "world"),
        default="relative",
        help="relative: tool-relative actions/observations, as `crdagger train` builds "
        "(tool_pose9 + the rest of the obs); world: the legacy absolute representation",
    )
    ap.add_argument("--ddim-steps", type=int, default=None)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    over: dict = {}
    if args.down_dims:
        over["down_dims"] = tuple(args.down_dims)
    if args.kernel_size:
        over["kernel_size"] = args.kernel_size
    if args.ddim_steps:
        over["num_inference_steps"] = args.ddim_steps
    if args.representation == "relative":
        over.update(relative_layout([["tool_pose9", 9], ["rest", args.obs_dim - 9]]))
    cfg = DiffusionConfig(obs_dim=args.obs_dim, **over)
    model = DiffusionPolicy(cfg)
    # Plausible statistics: unit-norm 6-D rotations so the relative conversion is defined.
    n = max(256, args.batch)
    obs = torch.randn(n, cfg.n_obs_steps, cfg.obs_dim)
    act = torch.randn(n, cfg.horizon, cfg.action_dim)
    eye6 = torch.tensor([1.0, 0, 0, 0, 1, 0])
    obs[..., 3:9], act[..., 3:9] = eye6, eye6
    model.fit_normalizers(
        *((obs, act) if not cfg.legacy else (obs.flatten(0, 1), act.flatten(0, 1)))
    )
    policy = BasePolicy(model, seed=0)
    hist = obs[0].numpy()
    infer_s = _best(lambda: policy.act(hist), n=5, repeats=5)

    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=3e-4)
    batch = {"obs": obs[: args.batch], "action": act[: args.batch]}

    def step() -> None:
        loss, _ = model.compute_loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()

    step_s = _best(step, n=5, repeats=3)
    residual = {head: _residual_step_s(cfg.embed_dim, head) for head in HEADS}
    out = {
        "threads": args.threads,
        "obs_dim": cfg.obs_dim,
        "down_dims": list(cfg.down_dims),
        "kernel_size": cfg.kernel_size,
        "representation": args.representation,
        "parameters": model.n_parameters(),
        "encoder_parameters": sum(p.numel() for p in model.encoder.parameters()),
        "denoiser_parameters": sum(p.numel() for p in model.denoiser.parameters()),
        "ddim_steps": cfg.num_inference_steps,
        "inference_batch1_s": infer_s,
        "inference_ratio_to_budget_1s": infer_s / BUDGET_S,
        "inference_ratio_to_target_50ms": infer_s / TARGET_S,
        "train_batch": args.batch,
        "train_steps_per_s": 1.0 / step_s,
        "train_samples_per_s": args.batch / step_s,
        "residual": {
            head: {
                "parameters": p,
                "step_batch1_s": t,
                "step_ratio_to_budget_20ms": t / RESIDUAL_BUDGET_S,
                "step_ratio_to_target_1ms": t / RESIDUAL_TARGET_S,
            }
            for head, (p, t) in residual.items()
        },
    }
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(
            f"diffusion base policy: {out['parameters']:,} parameters "
            f"(encoder {out['encoder_parameters']:,}, U-Net {out['denoiser_parameters']:,}), "
            f"{args.threads} thread(s)"
        )
        print(
            f"  batch-1 re-plan ({cfg.num_inference_steps} DDIM steps): {infer_s * 1e3:.1f} ms = "
            f"{out['inference_ratio_to_budget_1s']:.3f} x the 1 s budget, "
            f"{out['inference_ratio_to_target_50ms']:.2f} x the 50 ms target"
        )
        print(
            f"  training at batch {args.batch}: {out['train_steps_per_s']:.1f} steps/s "
            f"({out['train_samples_per_s']:.0f} samples/s)"
        )
        for head, r in out["residual"].items():
            print(
                f"compliant residual, {head} head ({r['parameters']:,} parameters): batch-1 step "
                f"{r['step_batch1_s'] * 1e3:.2f} ms = {r['step_ratio_to_budget_20ms']:.3f} x "
                f"the 20 ms budget, {r['step_ratio_to_target_1ms']:.2f} x the 1 ms target"
            )
    return out


def _residual_step_s(embed_dim: int, head: str) -> tuple[int, float]:
    """(parameters, seconds) of one batch-1 residual step at the default sample geometry."""
    model = CompliantResidualPolicy(ResidualConfig(embed_dim=embed_dim, head=head)).eval()
    runner = ResidualRunner(model, ResidualTiming(lookahead_s=0.1), seed=0)
    g = runner.geometry
    rng = np.random.default_rng(0)
    emb = rng.standard_normal(embed_dim).astype(np.float32)
    poses9 = np.tile([0.0, 0, 0, 1, 0, 0, 0, 1, 0], (g.pose_history, 1))
    wrench = rng.standard_normal((g.force_window, 6))
    n_params = sum(p.numel() for p in model.parameters())
    return n_params, _best(lambda: runner.predict(emb, poses9, wrench), n=50, repeats=5)


if __name__ == "__main__":
    main()
