"""Cost of the wrist camera, as ratios to its budget (DESIGN.md §6, §8; issue 15).

    python benchmarks/bench_render.py [--json] [--size 96]

Prints, per task, the time to render one wrist-camera frame (the default 96×96 RGB, light
settings: no shadows, reflections or multisampling) as a fraction of the base's 100 ms period
(the rate frames are rendered at) and as a ratio to the 5 ms target, plus the stored size of
a frame (zstd + CRC32C, as the episode store writes it). The scene is the task's first test
case after reset (GL redraws every frame from scratch). Best of several repeats. Which GL backend ran (MUJOCO_GL, EGL by default) is printed with the numbers: on a
CPU-only machine EGL runs on Mesa's llvmpipe.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile

import mujoco
import numpy as np
from timing import best_of

from crdagger.sim.camera import WristCamera, get_renderer
from crdagger.sim.tasks import get_task, task_names

BUDGET_S = 0.1  # the base's 10 Hz period: one frame per re-plan observation
TARGET_S = 0.005


def _stored_bytes_per_frame(frames: np.ndarray) -> float:
    from crdagger.data.episode import Episode
    from crdagger.data.info import dir_size_bytes
    from crdagger.data.store import EpisodeStore
    from crdagger.data.synthetic import synthetic_episode

    ep = synthetic_episode(seed=0, task="bench", obs_width=1)
    t = np.arange(len(frames)) * 0.1
    ep = Episode(meta=ep.meta, streams={**ep.streams, "image": {"t": t, "rgb": frames}})
    with tempfile.TemporaryDirectory() as d:
        store = EpisodeStore.create(os.path.join(d, "s"), task="bench")
        with store.writer() as w:
            w.append(ep)
        return dir_size_bytes(store.episode_dir(0) / "image" / "rgb") / len(frames)


def main(size: int = 96) -> dict:
    import dataclasses

    get_renderer()  # the GL context is made once per process: not part of a frame's cost
    out: dict = {"mujoco_gl": os.environ.get("MUJOCO_GL", "egl"), "size_px": size, "tasks": {}}
    for name in task_names():
        task = get_task(name)
        cfg = dataclasses.replace(task.config.camera, width=size, height=size)
        case = task.test_case(0)
        physics = task.make_physics(case)
        task.reset(physics, np.random.default_rng(0))
        mujoco.mj_forward(physics.model, physics.data)
        cam = WristCamera(physics, cfg, seed=0)
        frames = []

        def render(n, cam=cam, frames=frames):
            for _ in range(n):
                frames.append(cam.render())

        render(3)  # the first frame uploads the model's meshes and textures
        t = best_of(render, 30)
        # For the stored size: frames of a moving tool (the timed ones are of one state; GL
        # redraws every frame from scratch, nothing is cached between them).
        T0 = physics.robot.tcp_pose()
        moving = []
        for k in range(20):
            T = T0.copy()
            T[:3, 3] += 0.02 * np.array([np.sin(k / 3), np.cos(k / 3) - 1, 0.0])
            physics.robot.reset(T)
            mujoco.mj_forward(physics.model, physics.data)
            moving.append(cam.render())
        out["tasks"][name] = {
            "frame_ms": t * 1e3,
            "frame_fraction_of_100ms_budget": t / BUDGET_S,
            "frame_ratio_to_5ms_target": t / TARGET_S,
            "stored_kib_per_frame": _stored_bytes_per_frame(np.stack(moving)) / 1024,
        }
    return out


if __name__ == "__main__":
    size = int(sys.argv[sys.argv.index("--size") + 1]) if "--size" in sys.argv else 96
    res = main(size)
    if "--json" in sys.argv:
        print(json.dumps(res, indent=2))
    else:
        print(f"wrist camera {size}x{size} RGB, MUJOCO_GL={res['mujoco_gl']}")
        for name, r in res["tasks"].items():
            print(
                f"{name:14s} {r['frame_ms']:6.2f} ms/frame = {r['frame_fraction_of_100ms_budget']:.3f}"
                f" x the 100 ms budget, {r['frame_ratio_to_5ms_target']:.2f} x the 5 ms target; "
                f"{r['stored_kib_per_frame']:.1f} KiB/frame stored"
            )
