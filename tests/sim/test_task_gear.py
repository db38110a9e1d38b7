import mujoco
import numpy as np
import pytest

from crdagger.runtime import run_episode
from crdagger.sim.tasks import _script
from crdagger.sim.tasks.gear_insert import AXIS_HEIGHT, CLEARANCE, GearInsertTask


@pytest.fixture(scope="module")
def task():
    return GearInsertTask()


def _physics_at(task, case, offset_xy, dz):
    """Physics with the gear's bottom face (TCP) placed relative to the axis tip."""
    ph = task.make_physics(case)
    task.reset(ph, np.random.default_rng(0))
    tip = task.axis_tip(ph)
    ph.robot.reset(_script.pose(tip + np.array([offset_xy[0], offset_xy[1], dz])))
    mujoco.mj_forward(ph.model, ph.data)
    return ph


def test_seated_gear_is_seated_and_rim_gear_is_not(task):
    case = task.test_case(0)
    ph = _physics_at(task, case, (0.0, 0.0), -AXIS_HEIGHT)
    assert task.is_seated(ph)
    h = task.new_history()
    task.update_history(ph, h)
    assert h.reached["started_on_axis"]
    # Resting on the rim, 1.5 mm off the axis: not started, not seated.
    ph = _physics_at(task, case, (0.0015, 0.0), 0.0)
    h = task.new_history()
    task.update_history(ph, h)
    assert not h.reached["started_on_axis"] and not h.reached["aligned_over_axis"]
    assert task.stage_results(ph, h) == {
        "aligned_over_axis": False,
        "started_on_axis": False,
        "fully_seated": False,
    }
    # Next to the axis at board height (a bore that missed it): not seated.
    ph = _physics_at(task, case, (0.02, 0.0), -AXIS_HEIGHT)
    assert not task.is_seated(ph)
    # Hovering centred right over the tip: aligned only.
    ph = _physics_at(task, case, (CLEARANCE, 0.0), 0.002)
    h = task.new_history()
    task.update_history(ph, h)
    assert task.stage_results(ph, h) == {
        "aligned_over_axis": True,
        "started_on_axis": False,
        "fully_seated": False,
    }


def test_observation_is_biased_noisy_and_not_privileged(task):
    case = task.test_case(2)
    ph = task.make_physics(case)
    rng = np.random.default_rng(0)
    task.reset(ph, rng)
    obs = np.array([task.observe(ph, rng) for _ in range(200)])
    assert obs.shape == (200, task.obs_dim)
    truth = task.axis_tip(ph)
    err = obs[:, 9:12] - truth
    assert err.std(axis=0).min() > 2e-4  # per-frame noise
    np.testing.assert_allclose(
        err.mean(axis=0), ph.episode["axis_bias"], atol=2e-4
    )  # per-episode bias
    # The bias belongs to the case: another episode of the same case sees the same bias.
    ph2 = task.make_physics(case)
    task.reset(ph2, np.random.default_rng(99))
    np.testing.assert_array_equal(ph2.episode["axis_bias"], ph.episode["axis_bias"])
    priv = task.privileged(ph)
    np.testing.assert_allclose(priv["axis_tip"], truth)


def test_expert_seats_the_gear_with_sane_physics(task):
    for i in (0, 7):
        case = task.test_case(i)
        rec = run_episode(task, case, task.expert(case, np.random.default_rng(i)), seed=i)
        m = rec.meta
        assert m["success"], m["stage_results"]
        assert m["health"]["finite"] and m["health"]["warnings"] == {}
        assert m["health"]["max_penetration_m"] < 1e-3
        assert m["fault"] is None
        assert np.abs(rec.streams["robot"]["wrench_contact"][:, :3]).max() < 30.0


def test_degraded_expert_sits_on_the_rim_when_the_bias_exceeds_the_capture_radius(task):
    # Pick the test case with the largest perception bias: position-only control must fail there.
    biases = []
    for c in task.test_cases():
        ph = task.make_physics(c)
        task.reset(ph, np.random.default_rng(0))
        biases.append(np.hypot(*ph.episode["axis_bias"][:2]))
    i = int(np.argmax(biases))
    assert biases[i] > 1.5e-3
    case = task.test_case(i)
    rec = run_episode(
        task,
        case,
        task.expert(case, np.random.default_rng(0), source="observed", use_force=False),
        seed=0,
    )
    assert not rec.meta["stage_results"]["started_on_axis"]
    # It presses on the rim: a sustained vertical contact force, and the torque says where the axis is.
    w = rec.streams["robot"]["wrench_contact"][-200:]
    assert w[:, 2].mean() > 3.0
    assert np.linalg.norm(w[:, 3:5].mean(axis=0)) > 0.005
