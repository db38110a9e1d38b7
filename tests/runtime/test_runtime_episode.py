import re

import numpy as np
import pytest

from crdagger.runtime import EpisodeRecording, RuntimeConfig, run_episode
from crdagger.runtime.collect import CollectConfig, collect
from crdagger.sim.tasks import get_task


@pytest.fixture(scope="module")
def gear_run():
    task = get_task("gear-insert")
    case = task.test_case(1)
    rec = run_episode(task, case, task.expert(case, np.random.default_rng(3)), seed=3)
    return task, case, rec


def test_streams_have_the_schema_shapes_and_rates(gear_run):
    task, case, rec = gear_run
    r = rec.streams["robot"]
    n = len(r["t"])
    assert n == round(rec.meta["sim_time_s"] / 0.002)
    np.testing.assert_allclose(np.diff(r["t"]), 0.002)
    for k in ("pose_meas", "pose_cmd", "pose_ref"):
        assert r[k].shape == (n, 7)
        np.testing.assert_allclose(np.linalg.norm(r[k][:, 3:], axis=1), 1.0, atol=1e-9)
    for k in ("twist_meas", "wrench_wrist", "wrench_contact"):
        assert r[k].shape == (n, 6)
    assert rec.streams["human_wrench"]["wrench"].shape == (n, 6)
    assert not rec.streams["human_wrench"]["wrench"].any()
    o = rec.streams["obs"]
    np.testing.assert_allclose(np.diff(o["t"]), 0.1)  # 10 Hz
    assert o["obs"].shape == (len(o["t"]), task.obs_dim) and o["obs"].dtype == np.float32
    assert rec.streams["buttons"]["t"].shape == (0,)
    m = rec.meta
    assert m["task"] == "gear-insert" and m["case_index"] == 1 and m["mode"] == "expert"
    assert list(m["stage_results"]) == list(task.stages) and m["success"] is True
    assert m["wall_time_s"] > 0


def test_recording_converts_to_a_store_episode_and_round_trips_npz(gear_run, tmp_path):
    task, case, rec = gear_run
    ep = rec.to_episode(policy="expert")
    assert ep.meta.task == "gear-insert" and ep.meta.success and ep.meta.case_index == 1
    assert task.case_from_json(ep.meta.extra["case"]) == case
    assert ep.obs_width == task.obs_dim
    p = tmp_path / "ep.npz"
    rec.save_npz(p)
    back = EpisodeRecording.load_npz(p)
    assert back.meta == rec.meta
    np.testing.assert_array_equal(
        back.streams["robot"]["pose_meas"], rec.streams["robot"]["pose_meas"]
    )


def test_open_loop_replay_reproduces_the_episode(gear_run):
    from crdagger.sim import render

    task, case, rec = gear_run
    # Re-simulate from the recorded commands without rendering: the physics must match.
    physics = task.make_physics(case)
    task.reset(physics, np.random.default_rng(0))
    from crdagger import geometry

    T_cmd = geometry.pose7_to_matrix(rec.streams["robot"]["pose_cmd"])
    for T in T_cmd:
        physics.robot.command(T)
        physics.robot.step()
    final = geometry.matrix_to_pose7(physics.robot.tcp_pose())
    np.testing.assert_allclose(final[:3], rec.streams["robot"]["pose_meas"][-1, :3], atol=1e-4)
    assert render.CameraSpec(**task.camera_spec(physics)).distance > 0


def test_runtime_config_is_validated():
    with pytest.raises(ValueError):
        RuntimeConfig(obs_rate_hz=0)
    with pytest.raises(ValueError):
        CollectConfig(policy="oracle")


def test_collect_runs_training_cases_and_summarises():
    task = get_task("gear-insert")
    got = []
    s = collect(task, CollectConfig(episodes=2, seed=5), on_episode=lambda i, r: got.append(r))
    assert len(got) == 2 and all(r.meta["case"]["split"] == "train" for r in got)
    k, n, lo, hi = s.rates()["fully_seated"]
    assert n == 2 and k == 2 and 0 < lo < hi <= 1


def test_expert_demos_vary_like_a_human_but_all_succeed():
    task = get_task("gear-insert")
    case = task.test_case(4)
    recs = [
        run_episode(task, case, task.expert(case, np.random.default_rng(s)), seed=s) for s in (0, 1)
    ]
    assert all(r.success for r in recs)
    a, b = (r.streams["robot"]["pose_ref"] for r in recs)
    assert len(a) != len(b) or np.abs(a - b).max() > 1e-3  # speed and path differ
    # ...but both end centred on the axis (the precision point is hit exactly).
    np.testing.assert_allclose(a[-1, :2], b[-1, :2], atol=1e-6)


def test_the_controller_runs_with_the_tasks_own_gains(monkeypatch):
    """``Task.admittance`` decides the gains an episode's controller gets (the belt's
    25 N·m/rad): the same episode under a task with softer gains moves differently."""
    import dataclasses

    from crdagger.sim.tasks import get_task

    task = get_task("belt-assembly")
    k = task.admittance(RuntimeConfig().admittance).stiffness
    assert list(k[3:]) == [25.0, 25.0, 25.0]
    assert list(k[:3]) == list(RuntimeConfig().admittance.stiffness[:3])
    gear = get_task("gear-insert")
    case = gear.test_case(0)

    def poses():
        policy = gear.expert(case, np.random.default_rng(0))
        rec = run_episode(gear, case, policy, seed=0, config=RuntimeConfig(duration_s=1.0))
        return rec.streams["robot"]["pose_meas"][:, :3]

    default = poses()
    soft = lambda c: dataclasses.replace(c, stiffness=np.asarray(c.stiffness) * 0.25)  # noqa: E731
    monkeypatch.setattr(type(gear), "admittance", lambda self, c: soft(c))
    assert np.abs(poses() - default).max() > 1e-4


class _LeapingExpert:
    """The gear's expert, except that its reference leaps 3 cm up for one tick at 0.5 s: more
    than the controller accepts in one step (``max_reference_jump_m``), so it holds the robot."""

    def __init__(self, expert):
        self.expert, self.done = expert, False

    def __getattr__(self, name):  # the optional hooks of the wrapped expert
        return getattr(self.expert, name)

    def act(self, t_s, physics, obs):
        T, w = self.expert.act(t_s, physics, obs)
        self.done = self.expert.done
        if abs(t_s - 0.5) < 1e-9:
            T = T.copy()
            T[2, 3] += 0.03
        return T, w


def test_a_rollout_the_controller_held_fails_by_the_fault_whatever_the_task_names():
    from crdagger.data.faults import HELD

    task = get_task("gear-insert")
    case = task.test_case(1)
    expert = _LeapingExpert(task.expert(case, np.random.default_rng(3)))
    rec = run_episode(task, case, expert, seed=3, config=RuntimeConfig(duration_s=2.0))
    jump = re.fullmatch(r"reference jumped ([\d.]+) mm / [\d.]+ deg in one step", rec.meta["fault"])
    assert jump and abs(float(jump[1]) - 30.0) < 1.0  # the leap, plus the expert's own step
    assert rec.meta["success"] is False and rec.meta["failure_mode"] == HELD
    # the robot stayed where the fault found it: the stored episode says why it is faulted
    ep = rec.to_episode()
    assert ep.meta.fault.startswith("controller fault: reference jumped")
