"""Replay a recorded episode as a video by re-simulating it open loop.

Object states are not stored, but they need not be: the robot's only input is the pose command
(recorded at 500 Hz as ``pose_cmd``) plus the human's wrench, and the simulation is
deterministic, so rebuilding the case's scene and feeding the same commands reproduces the
episode (exactly for a recording made with the same servo settings and code version).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from crdagger import geometry
from crdagger.sim.robot import ServoConfig
from crdagger.sim.tasks.base import Case, Task


def replay_frames(
    task: Task,
    case: Case,
    robot_stream: dict[str, np.ndarray],
    human_stream: dict[str, np.ndarray] | None = None,
    fps: float = 25.0,
    width: int = 320,
    height: int = 240,
    max_frames: int = 1000,
    servo: ServoConfig | None = None,
) -> list[np.ndarray]:
    """Re-simulate and render; returns RGB frames ``(H, W, 3)``."""
    from crdagger.sim.render import CameraSpec, SceneRenderer, ensure_gl

    ensure_gl()  # before anything imports mujoco: the GL backend is chosen at import
    physics = task.make_physics(case, servo=servo)
    task.reset(physics, np.random.default_rng(0))
    robot = physics.robot
    T_cmd = geometry.pose7_to_matrix(robot_stream["pose_cmd"])
    T_meas = geometry.pose7_to_matrix(robot_stream["pose_meas"])
    n = len(T_cmd)
    every = max(1, int(round(1.0 / (fps * robot.dt_s))))
    renderer = SceneRenderer(physics.model, width, height, CameraSpec(**task.camera_spec(physics)))
    frames: list[np.ndarray] = []
    hw = human_stream["wrench"] if human_stream is not None else None
    try:
        for k in range(n):
            if hw is not None and np.any(hw[k]):
                # Recorded in the TCP frame about the TCP: back to world axes at the TCP.
                R = T_meas[k, :3, :3]
                w = np.concatenate((R @ hw[k, :3], R @ hw[k, 3:]))
                robot.apply_human_wrench(w, about_world=T_meas[k, :3, 3])
            if k % every == 0:
                frames.append(renderer.render(physics.data))
                if len(frames) >= max_frames:
                    break
            robot.command(T_cmd[k])
            robot.step()
    finally:
        renderer.close()
    return frames


def render_case(
    task: Task, case: Case, out: str | Path, width: int = 320, height: int = 240
) -> None:
    """Render a case's initial scene to an image file."""
    from crdagger.sim.render import CameraSpec, SceneRenderer, ensure_gl, save_image

    ensure_gl()
    physics = task.make_physics(case)
    task.reset(physics, np.random.default_rng(0))
    r = SceneRenderer(physics.model, width, height, CameraSpec(**task.camera_spec(physics)))
    try:
        save_image(r.render(physics.data), out)
    finally:
        r.close()
