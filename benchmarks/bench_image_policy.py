"""Cost of the wrist-camera image base and of the residual over it, as ratios to their budgets
(issue 15).

    python benchmarks/bench_image_policy.py [--threads 1] [--train-threads 2] [--size 96]
                                            [--channels 16 32 64 64] [--batch 128] [--json]

- image encoder: parameters, multiply-adds a frame, one batch-1 embedding (``To`` = 2 frames
  through the CNN, then the observation MLP), one thread;
- image-base re-plan at batch 1 (``BasePolicy.act`` on an :class:`ObsFrames` history: encode +
  16 DDIM denoiser steps -> 32 poses) against its 100 ms budget on one thread;
- the residual's worst 50 Hz tick over an image base: the tick a new observation arrives, when
  the stack embeds the new history through the frozen image encoder and then runs the residual
  (``ResidualRunner.predict``), against the 20 ms budget; and the plain residual step;
- training: optimiser steps/s and samples/s at ``--batch`` (diffusion loss, CNN end to end,
  random shift on), and what that makes of an epoch of 150 demos x ``--frames`` samples.

Best of several repeats, each as wall time and as this process's CPU time: on a shared,
loaded machine the wall time reads slower than the work is (the CPU time per thread is what an
idle core would take; the ratios use it, the wall times are printed beside).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from crdagger.policies.base import BasePolicy, ObsFrames
from crdagger.policies.diffusion import DiffusionConfig, DiffusionPolicy, relative_layout
from crdagger.policies.residual import CompliantResidualPolicy, ResidualConfig
from crdagger.policies.residual_runner import ResidualRunner, ResidualTiming

REPLAN_BUDGET_S = 0.100
RESIDUAL_BUDGET_S = 0.020


def _best(fn, n: int, repeats: int, threads: int = 1) -> tuple[float, float]:
    """``(wall s, CPU s per thread)`` per call, each the best of ``repeats`` runs of ``n``."""
    fn()
    wall = cpu = float("inf")
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(n):
            fn()
        wall = min(wall, (time.perf_counter() - t0) / n)
        cpu = min(cpu, (time.process_time() - c0) / n / threads)
    return wall, cpu


def _conv_macs(size: int, channels: tuple[int, ...], keypoints: int) -> int:
    """Multiply-adds of the image CNN on one ``size`` x ``size`` frame (convolutions only)."""
    macs, c_in, hw = 0, 3, size
    for i, c in enumerate(channels):
        if i < len(channels) - 1:
            hw = (hw + 1) // 2  # 3x3, padding 1, stride 2
        macs += hw * hw * c * c_in * 9
        c_in = c
    return macs + hw * hw * c_in * keypoints


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=1, help="inference threads (budget: 1)")
    ap.add_argument("--train-threads", type=int, default=1)
    ap.add_argument("--size", type=int, default=96, help="frame height = width [px]")
    ap.add_argument("--channels", type=int, nargs="+", default=None)
    ap.add_argument("--obs-dim", type=int, default=12)
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--frames", type=int, default=46, help="samples per demo, for the epoch")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    torch.manual_seed(0)
    over: dict = {"image_shape": (args.size, args.size, 3)}
    if args.channels:
        over["image_channels"] = tuple(args.channels)
    over.update(relative_layout([["tool_pose9", 9], ["rest", args.obs_dim - 9]]))
    cfg = DiffusionConfig(obs_dim=args.obs_dim, **over)
    model = DiffusionPolicy(cfg)
    n = max(256, args.batch)
    obs = torch.randn(n, cfg.n_obs_steps, cfg.obs_dim)
    act = torch.randn(n, cfg.horizon, cfg.action_dim)
    eye6 = torch.tensor([1.0, 0, 0, 0, 1, 0])
    obs[..., 3:9], act[..., 3:9] = eye6, eye6
    model.fit_normalizers(obs, act)
    images = torch.randint(0, 256, (n, cfg.n_obs_steps, *cfg.image_shape), dtype=torch.uint8)

    torch.set_num_threads(args.threads)
    model.eval()
    policy = BasePolicy(model, seed=0)
    hist = ObsFrames(obs[0].numpy(), images[0].numpy())
    encode_wall, encode_s = _best(lambda: policy.encode(hist), n=10, repeats=5)
    replan_wall, replan_s = _best(lambda: policy.act(hist), n=3, repeats=5)
    runner = ResidualRunner(
        CompliantResidualPolicy(ResidualConfig(embed_dim=cfg.embed_dim)).eval(),
        ResidualTiming(lookahead_s=0.1),
        seed=0,
    )
    g = runner.geometry
    poses9 = np.tile([0.0, 0, 0, 1, 0, 0, 0, 1, 0], (g.pose_history, 1))
    wrench = np.random.default_rng(0).standard_normal((g.force_window, 6))
    emb = policy.encode(hist)
    residual_wall, residual_s = _best(lambda: runner.predict(emb, poses9, wrench), 50, 5)
    tick_wall, worst_tick_s = _best(
        lambda: runner.predict(policy.encode(hist), poses9, wrench), n=10, repeats=5
    )

    torch.set_num_threads(args.train_threads)
    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=3e-4)
    batch = {"obs": obs[: args.batch], "action": act[: args.batch], "image": images[: args.batch]}
    gen = torch.Generator().manual_seed(0)

    def step() -> None:
        loss, _ = model.compute_loss(batch, gen)
        opt.zero_grad()
        loss.backward()
        opt.step()

    step_wall, step_s = _best(step, n=2, repeats=3, threads=args.train_threads)
    samples_per_s = args.batch / step_s
    epoch_samples = 150 * args.frames
    cnn = model.image_encoder
    out = {
        "threads": args.threads,
        "train_threads": args.train_threads,
        "image_shape": list(cfg.image_shape),
        "image_channels": list(cfg.image_channels),
        "parameters": model.n_parameters(),
        "image_encoder_parameters": sum(p.numel() for p in cnn.parameters()),
        "image_encoder_macs_per_frame": _conv_macs(
            args.size, cfg.image_channels, cfg.image_keypoints
        ),
        "encode_batch1_s": encode_s,
        "replan_batch1_s": replan_s,
        "replan_ratio_to_budget_100ms": replan_s / REPLAN_BUDGET_S,
        "residual_step_s": residual_s,
        "residual_tick_with_new_embedding_s": worst_tick_s,
        "residual_tick_ratio_to_budget_20ms": worst_tick_s / RESIDUAL_BUDGET_S,
        "train_batch": args.batch,
        "train_steps_per_s": 1.0 / step_s,
        "train_samples_per_s": samples_per_s,
        "wall_s": {
            "encode_batch1": encode_wall,
            "replan_batch1": replan_wall,
            "residual_step": residual_wall,
            "residual_tick_with_new_embedding": tick_wall,
            "train_step": step_wall,
        },
        "epoch_150_demos_s": epoch_samples / samples_per_s,
    }
    if args.json:
        print(json.dumps(out, indent=2))
        return out
    print(
        f"image base: {out['parameters']:,} parameters, image encoder "
        f"{out['image_encoder_parameters']:,} ({out['image_encoder_macs_per_frame'] / 1e6:.1f} M "
        f"multiply-adds a {args.size} px frame); inference on {args.threads} thread(s)"
    )
    print(
        f"  batch-1 embedding (2 frames + low-dim): {encode_s * 1e3:.2f} ms CPU "
        f"(wall {encode_wall * 1e3:.2f} ms)"
    )
    print(
        f"  batch-1 re-plan (16 DDIM steps): {replan_s * 1e3:.1f} ms CPU = "
        f"{out['replan_ratio_to_budget_100ms']:.2f} x the 100 ms budget "
        f"(wall {replan_wall * 1e3:.1f} ms)"
    )
    print(
        f"residual over it: step {residual_s * 1e3:.2f} ms CPU (wall {residual_wall * 1e3:.2f}); "
        f"the tick with a new embedding {worst_tick_s * 1e3:.2f} ms CPU = "
        f"{out['residual_tick_ratio_to_budget_20ms']:.2f} x the 20 ms budget "
        f"(wall {tick_wall * 1e3:.2f} ms)"
    )
    print(
        f"training at batch {args.batch} on {args.train_threads} thread(s): "
        f"{out['train_steps_per_s']:.2f} steps/s ({samples_per_s:.0f} samples/s, CPU per "
        f"thread; wall {args.batch / step_wall:.0f} samples/s); an epoch of 150 demos x "
        f"{args.frames} samples {out['epoch_150_demos_s']:.0f} s"
    )
    return out


if __name__ == "__main__":
    main()
