"""Issue 18's three speed figures in one run, each as a ratio to its goal.

    python benchmarks/bench_speed.py

- the closed simulated step's throughput vs raw ``mj_step`` (goal >= 0.5; bench_control.py);
- evaluation rollouts per second, 16 episodes in lockstep vs one at a time (goal >= 4x;
  bench_rollouts.py), on the gear and the book, with the bound each episode's own loop puts on
  it (what lockstep would give if batched policy calls cost nothing);
- the compliant residual's batch-1 step vs its 20 ms budget, one thread (bench_policies.py).
"""

from __future__ import annotations

import contextlib
import io
import json

import bench_control
import bench_policies
import bench_rollouts

TASKS = ("gear-insert", "book-flip")


def main() -> dict:
    quiet = io.StringIO()
    with contextlib.redirect_stdout(quiet):
        control = bench_control.main()
        rollouts = {t: bench_rollouts.main(["--task", t, "--envs", "16"]) for t in TASKS}
        policies = bench_policies.main(["--threads", "1"])
    res = policies["residual"]["mlp"]
    out = {
        "closed_vs_raw_mj_step": control["closed_throughput_ratio_to_raw_mj_step"],
        "closed_vs_raw_ratio_to_goal": control["closed_vs_raw_ratio_to_50pct_target"],
        "rollouts": {t: {k: r[k]["speedup"] for k in r} for t, r in rollouts.items()},
        "rollout_speedup_bound": {
            t: {k: r[k]["speedup_bound"] for k in r} for t, r in rollouts.items()
        },
        "residual_step_ms": res["step_batch1_s"] * 1e3,
        "residual_step_ratio_to_budget": res["step_ratio_to_budget_20ms"],
    }
    kernels = "compiled" if control["compiled_kernels"] else "Python references"
    print(f"500 Hz kernels: {kernels}")
    print(
        f"closed step: {out['closed_vs_raw_mj_step']:.2f} of raw mj_step throughput = "
        f"{out['closed_vs_raw_ratio_to_goal']:.2f} x the 0.5 goal"
    )
    for t, r in out["rollouts"].items():
        print(
            f"{t} evaluation rollouts, lockstep of 16 vs one at a time: base {r['base']:.2f}x, "
            f"base + residual {r['base+residual']:.2f}x = {r['base+residual'] / 4:.2f} x the "
            "4x goal"
        )
        b = out["rollout_speedup_bound"][t]["base+residual"]
        print(f"  (each episode's own loop bounds it at {b:.2f}x, even with free batched policies)")
    print(
        f"residual batch-1 step (mlp head, 1 thread): {out['residual_step_ms']:.2f} ms = "
        f"{out['residual_step_ratio_to_budget']:.3f} x the 20 ms budget"
    )
    return out


if __name__ == "__main__":
    print(json.dumps(main()))
