import math

import mujoco
import numpy as np
import pytest

from crdagger.control import AdmittanceConfig
from crdagger.runtime import run_episode
from crdagger.sim.tasks import Policy
from crdagger.sim.tasks.belt_assembly import (
    BOARD_POSITIONS,
    FAILURE_MODES,
    GRASP_ANGLES_DEG,
    MAX_STRETCH,
    ORIENTATION_STIFFNESS,
    SEATED_WRAP_RAD,
    BeltAssemblyTask,
)


@pytest.fixture(scope="module")
def task():
    return BeltAssemblyTask()


def _state(task, case, points=None, grasped=True):
    """Physics of ``case`` with the belt placed at ``points`` (hand-made), at rest."""
    ph = task.make_physics(case)
    task.reset(ph, np.random.default_rng(0))
    if points is not None:
        task.set_belt_points(ph, points(ph) if callable(points) else points)
    task.set_grasp(ph, grasped)
    mujoco.mj_forward(ph.model, ph.data)
    return ph


def test_32_cases_are_16_conditions_twice_and_bad_indices_are_refused(task):
    cases = task.test_cases()
    assert len(cases) == 32 and [c.index for c in cases] == list(range(32))
    conditions = [(c.board_xy, c.grasp_angle_deg) for c in cases]
    assert set(conditions) == {(b, g) for b in BOARD_POSITIONS for g in GRASP_ANGLES_DEG}
    assert all(conditions.count(k) == 2 for k in set(conditions))
    assert len({c.seed for c in cases}) == 32  # two rollouts of a condition differ
    with pytest.raises(IndexError, match="valid: 0..31"):
        task.test_case(32)
    with pytest.raises(ValueError, match="unknown case fields"):
        task.case_from_json({**cases[0].to_json(), "pulley": 3})
    assert task.case_from_json(cases[7].to_json()) == cases[7]
    dep = task.deployment_cases(10, np.random.default_rng(1))
    assert all(c.split == "deploy" for c in dep)
    assert not {c.seed for c in dep} & {c.seed for c in cases}


def test_stage_predicates_on_hand_made_states(task):
    case = task.test_case(3)
    # The start: the loop lies on the board around the small pulley, grasped: no stage.
    ph = _state(task, case)
    h = task.new_history()
    task.update_history(ph, h)
    assert not any(task.stage_results(ph, h).values())
    assert task.wrap_rad(ph, "small") == 0.0 and not task.tunnelled(ph)
    # Laid in both grooves and let go, at rest: every stage.
    ph = _state(task, case, task.seated_points, grasped=False)
    np.testing.assert_allclose(task.belt_points(ph), task.seated_points(ph), atol=1e-9)
    assert task.wrap_rad(ph, "small") >= SEATED_WRAP_RAD
    assert task.wrap_rad(ph, "big") >= math.radians(170)
    assert not task.tunnelled(ph) and abs(task.stretch(ph)) < MAX_STRETCH
    h = task.new_history()
    task.update_history(ph, h)
    assert all(task.stage_results(ph, h).values())
    # The same belt still in the fingers: seated but not released.
    ph = _state(task, case, task.seated_points, grasped=True)
    h = task.new_history()
    task.update_history(ph, h)
    r = task.stage_results(ph, h)
    assert r["tightened"] and not r["released_seated"]
    # Missed slotting: the big pulley's side of the belt 8 mm too high (on the top flange).
    ph = _state(task, case, lambda p: task.seated_points(p, lift_m=0.008), grasped=False)
    h = task.new_history()
    task.update_history(ph, h)
    assert task.wrap_rad(ph, "big") == 0.0
    assert task.stage_results(ph, h) == {
        "on_small_pulley": True,
        "slotted_on_big_pulley": False,
        "tightened": False,
        "released_seated": False,
    }

    # A belt vertex inside the big pulley's flange is tunnelling.
    def through(p):
        pts = task.seated_points(p)
        c = p.data.xpos[p.ids["big"]]
        pts[len(pts) // 4] = c + np.array([0.02, 0.0, 0.017])
        return pts

    assert task.tunnelled(_state(task, case, through))


def test_failure_modes_on_hand_made_states(task):
    case = task.test_case(3)

    def judged(points, grasped, history_points=None):
        """The failure named for an end state, with the history latched on ``history_points``
        (default: the end state itself)."""
        h = task.new_history()
        task.update_history(_state(task, case, history_points or points, grasped=True), h)
        return task.failure_mode(_state(task, case, points, grasped=grasped), h)

    assert judged(task.seated_points, grasped=False) is None
    # Still in the fingers at the end: in both grooves but not released.
    assert judged(task.seated_points, grasped=True) == "not seated"
    # The big pulley's side 8 mm too high (over the top flange) all along: missed slotting.
    over = lambda p: task.seated_points(p, lift_m=0.008)  # noqa: E731
    assert judged(over, grasped=False) == "missed slotting"
    # Slotted while it ran, at the end lying on the board around the small pulley: slippage.
    assert judged(None, grasped=False, history_points=task.seated_points) == "slippage"
    # Never threaded: the start state all along.
    assert judged(None, grasped=True) == "not on the small pulley"
    assert set(FAILURE_MODES) == {
        "not on the small pulley",
        "missed slotting",
        "slippage",
        "not seated",
    }


def test_orientation_stiffness_replaces_only_the_rotational_gains(task):
    base = AdmittanceConfig(stiffness=[800.0, 900.0, 1000.0, 70.0, 60.0, 50.0], law="eq1")
    cfg = task.admittance(base)
    np.testing.assert_array_equal(
        cfg.stiffness, [800.0, 900.0, 1000.0] + [ORIENTATION_STIFFNESS] * 3
    )
    assert ORIENTATION_STIFFNESS == 25.0
    assert cfg.law == "eq1" and cfg.damping.tolist() == base.damping.tolist()
    assert base.stiffness.tolist() == [800.0, 900.0, 1000.0, 70.0, 60.0, 50.0]  # not mutated


def _kinks_beside_the_fingers_deg(task):
    """Lift the grasped belt 0.2 m off the board (1 s, then 0.5 s still); return the angles
    [deg] by which the belt turns at the two ends of the held piece (vertices 1 and n-1)."""
    case = task.test_case(0)
    ph = task.make_physics(case)
    task.reset(ph, np.random.default_rng(0))
    T0 = ph.robot.tcp_pose()
    steps = int(1.5 / ph.robot.dt_s)
    for k in range(steps):
        T = T0.copy()
        T[2, 3] += 0.2 * min(1.0, k / (steps * 2 / 3))
        ph.robot.command(T)
        ph.robot.step()
    assert task.grasped(ph) and np.isfinite(task.belt_points(ph)).all()
    p = task.belt_points(ph)

    def turn(a, b):
        return math.degrees(
            math.acos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))
        )

    return turn(p[1] - p[0], p[2] - p[1]), turn(p[-1] - p[0], p[-2] - p[-1])


@pytest.mark.slow
def test_the_grasp_clamps_the_belt_so_its_bending_acts(monkeypatch):
    """The three stiff connect equalities clamp the held piece as a ``<pin>`` would, so the
    belt's bending stiffness reaches past the fingers: lifted, the stiff belt turns at the held
    piece's ends by about its own ring angle (360°/n), a limp one folds down there."""
    from crdagger.sim.tasks import belt_assembly

    n = 16
    stiff = _kinks_beside_the_fingers_deg(BeltAssemblyTask(n_vertices=n))
    monkeypatch.setattr(belt_assembly, "BELT_YOUNG_PA", 1.0)
    limp = _kinks_beside_the_fingers_deg(BeltAssemblyTask(n_vertices=n))
    assert max(stiff) < 1.5 * 360.0 / n, stiff
    assert min(limp) > 60.0, limp


def test_expert_assembles_the_belt_with_sane_physics(task):
    case = task.test_case(9)
    rec = run_episode(task, case, task.expert(case, np.random.default_rng(9)), seed=9)
    m = rec.meta
    assert m["success"], m["stage_results"]
    assert "failure_mode" not in m  # only a failed episode names how it failed
    assert m["fault"] is None
    assert m["health"]["finite"] and m["health"]["warnings"] == {}
    # Contact penetration stays within the belt's radius (2 mm): nothing passed through.
    assert m["health"]["max_penetration_m"] < 0.003


def test_physics_sanity_over_an_expert_run(task):
    """Step an expert episode by hand: no NaN, no tunnelling through a flange, bounded stretch."""
    case = task.test_case(20)
    ph = task.make_physics(case)
    rng = np.random.default_rng(0)
    task.reset(ph, rng)
    pol = task.expert(case, np.random.default_rng(20))
    pol.reset(ph)
    h = task.new_history()
    worst = 0.0
    obs = task.observe(ph, rng)
    for k in range(int(9.0 / ph.robot.dt_s)):
        T, _ = pol.act(k * ph.robot.dt_s, ph, obs)
        ph.robot.command(T)
        ph.robot.step()
        if k % 10 == 0:
            task.update_history(ph, h)
            assert np.isfinite(task.belt_points(ph)).all()
            assert not task.tunnelled(ph), k
            worst = max(worst, abs(task.stretch(ph)))
    assert worst < MAX_STRETCH
    assert int(sum(w.number for w in ph.data.warning)) == 0


class _Corrupting(Policy):
    """Runs the expert and, from ``at_s`` on, writes NaN into one belt vertex (a state gone
    unstable, as a too-stiff belt or a tunnelled contact would leave it)."""

    def __init__(self, inner, task, at_s):
        self.inner, self.task, self.at_s = inner, task, at_s

    def reset(self, physics):
        self.inner.reset(physics)

    @property
    def done(self):
        return self.inner.done

    def act(self, t_s, physics, obs):
        if t_s >= self.at_s:
            q = physics.ids["belt_qpos"][3]
            physics.data.qpos[q] = np.nan
        return self.inner.act(t_s, physics, obs)


def test_a_belt_state_gone_non_finite_ends_the_episode_flagged_and_keeps_earlier_ones(tmp_path):
    from crdagger import workspace
    from crdagger.data.store import EpisodeStore
    from crdagger.runtime import RuntimeConfig

    task = BeltAssemblyTask(n_vertices=12)
    case = task.test_case(0)
    cfg = RuntimeConfig(duration_s=0.6)
    clean = run_episode(task, case, task.expert(case, np.random.default_rng(0)), 0, config=cfg)
    assert clean.meta["fault"] is None
    # cut at 0.6 s the pull along the board has not wrapped the small pulley yet
    assert clean.meta["failure_mode"] == "not on the small pulley"
    bad = run_episode(
        task,
        case,
        _Corrupting(task.expert(case, np.random.default_rng(0)), task, 0.2),
        1,
        config=cfg,
    )
    assert "non-finite" in bad.meta["fault"]
    assert bad.meta["sim_time_s"] < 0.3 and not bad.meta["success"]
    with workspace.store_session(tmp_path / "s.zarr", task.name) as w:
        w.append(clean.to_episode())
        w.append(bad.to_episode())
    store = EpisodeStore.open(tmp_path / "s.zarr")
    assert len(store) == 2 and store.meta(0).fault is None
    assert store.meta(0).extra["failure_mode"] == "not on the small pulley"
    assert "non-finite" in store.meta(1).fault
