"""The wrist camera (issue 15 item 1): it looks at the tool, its per-episode noise is seeded,
and an episode with ``obs="image"`` records frames at the observation rate while every low-dim
stream stays bit-identical to ``obs="lowdim"``.

Real MuJoCo rendering throughout; skipped only where no offscreen GL context can be created.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from crdagger.runtime.episode import RuntimeConfig, run_episode
from crdagger.sim.camera import WristCamera, WristCameraConfig, draw_camera_noise
from crdagger.sim.tasks import get_task
from crdagger.sim.tasks.base import TaskConfig


@pytest.fixture(scope="module")
def gear():
    return get_task("gear-insert")


def _physics(task, case, seed=0):
    import mujoco

    p = task.make_physics(case)
    task.reset(p, np.random.default_rng(seed))
    mujoco.mj_forward(p.model, p.data)
    return p


def _project(T_world_cam: np.ndarray, point: np.ndarray, fovy_deg: float) -> np.ndarray:
    """Normalised image coordinates (-1..1 inside the frame) of a world point."""
    pc = T_world_cam[:3, :3].T @ (point - T_world_cam[:3, 3])
    assert pc[2] < 0, "point is behind the camera"
    f = 1.0 / np.tan(np.radians(fovy_deg) / 2)
    return np.array([f * pc[0] / -pc[2], f * pc[1] / -pc[2]])


@pytest.mark.parametrize("name", ["gear-insert", "book-flip", "belt-assembly"])
def test_frame_sees_the_tool_and_follows_it(gl, name):
    task = get_task(name)
    p = _physics(task, task.test_case(0))
    cam = WristCamera(p, task.config.camera, seed=0)
    frame = cam.render()
    assert frame.shape == (96, 96, 3) and frame.dtype == np.uint8
    assert frame.std() > 10, "frame is (nearly) constant"
    # The TCP (tool tip) projects near the image centre: the camera looks at the tool.
    tcp = p.data.site_xpos[p.robot._tcp].copy()
    uv = _project(cam.pose(), tcp, task.config.camera.fovy_deg)
    assert np.all(np.abs(uv) < 0.3), uv
    # Moving the tool moves the camera with it: the view changes.
    T = p.robot.tcp_pose()
    T[:3, 3] += (0.03, -0.02, 0.02)
    p.robot.reset(T)
    import mujoco

    mujoco.mj_forward(p.model, p.data)
    moved = cam.render()
    assert np.abs(moved.astype(int) - frame.astype(int)).mean() > 2.0


def test_same_seed_same_image_other_seed_other_noise(gl, gear):
    case = gear.test_case(1)
    cfg = gear.config.camera
    a = WristCamera(_physics(gear, case), cfg, seed=7).render()
    b = WristCamera(_physics(gear, case), cfg, seed=7).render()
    assert a.tobytes() == b.tobytes()
    n7, n8 = draw_camera_noise(cfg, 7, case.seed), draw_camera_noise(cfg, 8, case.seed)
    assert not np.allclose(n7.T_err, n8.T_err) and n7.light_scale != n8.light_scale
    # The calibration error is small: millimetres and about a degree.
    assert np.abs(n7.T_err[:3, 3]).max() < 5 * cfg.mount_jitter_pos_m
    c = WristCamera(_physics(gear, case), cfg, seed=8).render()
    assert c.tobytes() != a.tobytes()
    # Without noise every seed renders the same frame.
    quiet = dataclasses.replace(cfg, mount_jitter_pos_m=0, mount_jitter_rot_deg=0, light_jitter=0)
    q7 = WristCamera(_physics(gear, case), quiet, seed=7).render()
    q8 = WristCamera(_physics(gear, case), quiet, seed=8).render()
    assert q7.tobytes() == q8.tobytes()


@pytest.mark.parametrize(
    "kw, msg",
    [
        ({"width": 0}, "width"),
        ({"height": 96.0}, "height"),
        ({"fovy_deg": 200.0}, "fovy_deg"),
        ({"mount_pos_m": (0.0, float("nan"), 0.0)}, "mount_pos_m"),
        ({"mount_jitter_pos_m": -1.0}, "mount_jitter_pos_m"),
        ({"light_jitter": 1.5}, "light_jitter"),
        ({"near_m": 0.5, "far_m": 0.1}, "near_m"),
    ],
)
def test_camera_config_is_validated(kw, msg):
    with pytest.raises(ValueError, match=msg):
        WristCameraConfig(**kw)


def test_task_config_carries_a_camera():
    assert TaskConfig().camera == WristCameraConfig()
    with pytest.raises(ValueError, match="camera"):
        TaskConfig(camera={"width": 64})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="obs"):
        RuntimeConfig(obs="pixels")


def test_image_episode_records_frames_at_the_obs_rate(gl, gear):
    case = gear.test_case(0)
    cfg = RuntimeConfig(duration_s=1.0, stop_when_done=False)
    low = run_episode(gear, case, gear.expert(case, np.random.default_rng(3)), seed=3, config=cfg)
    img_cfg = dataclasses.replace(cfg, obs="image")
    img = run_episode(
        gear, case, gear.expert(case, np.random.default_rng(3)), seed=3, config=img_cfg
    )
    frames = img.streams["image"]
    # 1.0 s at 10 Hz: ticks 0, 50, ..., 450 -> 10 frames, on the obs stream's ticks.
    assert frames["rgb"].shape == (10, 96, 96, 3) and frames["rgb"].dtype == np.uint8
    np.testing.assert_array_equal(frames["t"], img.streams["obs"]["t"])
    np.testing.assert_allclose(np.diff(frames["t"]), 0.1)
    assert frames["rgb"].reshape(10, -1).std(axis=1).min() > 10
    # The camera draws its noise from its own generator: the low-dim streams are unchanged.
    assert "image" not in low.streams
    for s, fields in low.streams.items():
        for f, v in fields.items():
            assert img.streams[s][f].tobytes() == v.tobytes(), (s, f)
    assert img.meta["camera"]["width"] == 96 and "noise" in img.meta["camera"]
    assert img.to_episode().meta.extra["camera"]["noise"]["light_scale"] > 0


def test_no_gl_is_a_clear_error_naming_mujoco_gl(tmp_path):
    """Where MUJOCO_GL's library is missing (OSMesa here, unless installed), collect --obs image
    stops before creating a store, naming MUJOCO_GL; no traceback."""
    import os
    import subprocess
    import sys

    out = tmp_path / "s.zarr"
    env = {**os.environ, "MUJOCO_GL": "osmesa", "CRDAGGER_HOME": str(tmp_path)}
    env.pop("PYOPENGL_PLATFORM", None)
    code = "from crdagger.cli.main import app; app()"
    args = ["collect", "--mode", "expert", "--task", "gear-insert", "--episodes", "1"]
    r = subprocess.run(
        [sys.executable, "-c", code, *args, "--obs", "image", "--out", str(out), "--no-track"],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    if r.returncode == 0:
        pytest.skip("OSMesa is installed here: no missing GL library to report")
    flat = " ".join((r.stdout + r.stderr).split())
    assert r.returncode == 2, flat
    assert "MUJOCO_GL=osmesa" in flat and "--obs lowdim" in flat and "Traceback" not in flat
    assert not out.exists()
