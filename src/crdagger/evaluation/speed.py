"""How fast a task simulates: the privileged expert on the first fixed test cases, timed.

What the task issues ask every task to state (physics steps per second, wall time per
episode), measured the same way for all of them: one process, the closed 500 Hz loop with its
controller and recording, nothing else running in it. Wall times depend on the machine and its
load; the real-time factor is simulated over wall time.
"""

from __future__ import annotations

import time

import numpy as np

from crdagger.runtime.episode import run_episode


def task_speed(task, episodes: int = 3) -> list[dict]:
    """One row per episode: ``case``, ``success``, ``sim_s``, ``wall_s``, ``control_hz`` (control
    ticks per wall second), ``physics_hz`` (physics steps per wall second: ticks × substeps)
    and ``realtime_factor``."""
    n = len(task.test_cases())
    if not 1 <= episodes <= n:
        raise ValueError(f"episodes must be in 1..{n} (the task's test cases), got {episodes}")
    rows = []
    for i in range(episodes):
        case = task.test_case(i)
        physics = task.make_physics(case)
        policy = task.expert(case, np.random.default_rng(i), source="privileged", use_force=True)
        t0 = time.perf_counter()
        rec = run_episode(task, case, policy, seed=i, physics=physics)
        wall = time.perf_counter() - t0
        ticks = len(rec.streams["robot"]["t"])
        rows.append(
            {
                "case": i,
                "success": rec.success,
                "sim_s": rec.meta["sim_time_s"],
                "wall_s": wall,
                "control_hz": ticks / wall,
                "physics_hz": ticks * physics.robot.substeps / wall,
                "realtime_factor": rec.meta["sim_time_s"] / wall,
            }
        )
    return rows
