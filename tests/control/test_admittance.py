import math

import numpy as np
import pytest

from crdagger.control import (
    AdmittanceConfig,
    AdmittanceController,
    TimedPoseBuffer,
    lookahead_delta,
)
from crdagger.control.so3 import exp_so3, log_so3
from crdagger.sim.tuning import spring_mass_damper

T0 = np.eye(4)
T0[:3, 3] = [0.1, -0.2, 0.4]


def _run(ctrl, ref, wrench, n, wrench_ref=None):
    out = []
    for _ in range(n):
        out.append(ctrl.step(ref, wrench, wrench_ref).copy())
    return np.array(out)


@pytest.mark.parametrize("axis", range(6))
def test_free_space_step_matches_closed_form(axis):
    """Each axis behaves as M x'' + D x' + K x = F (solve_ivp) to within 3% of F/K.

    The 3% is the first-order (semi-implicit Euler) discretisation at 2 ms: ω·dt = 0.08 here,
    and the measured worst deviation is 2.5% of F/K."""
    cfg = AdmittanceConfig()
    ctrl = AdmittanceController(cfg)
    ctrl.reset(T0)
    mag = 5.0 if axis < 3 else 0.5
    w = np.zeros(6)
    w[axis] = mag
    n = 750
    poses = _run(ctrl, T0, w, n)
    t = np.arange(1, n + 1) * cfg.dt_s
    if axis < 3:
        x = poses[:, axis, 3] - T0[axis, 3]
    else:
        x = np.array([log_so3(T0[:3, :3].T @ P[:3, :3])[axis - 3] for P in poses])
    K, D, M = cfg.stiffness[axis], cfg.damping[axis], cfg.inertia[axis]
    ideal = spring_mass_damper(M, D, K, mag, t)
    assert np.max(np.abs(x - ideal)) < 0.03 * mag / K
    assert x[-1] == pytest.approx(mag / K, rel=1e-3)  # steady-state deflection F/K
    others = [i for i in range(3) if i != axis] if axis < 3 else list(range(3))
    assert np.all(np.abs(poses[-1, others, 3] - T0[others, 3]) < 1e-12)


def test_underdamped_gains_overshoot_like_theory():
    cfg = AdmittanceConfig(damping=[10.0, 5.0])  # ζ ≈ 0.2 in translation
    ctrl = AdmittanceController(cfg)
    ctrl.reset(T0)
    n = 1000
    x = _run(ctrl, T0, np.array([5.0, 0, 0, 0, 0, 0]), n)[:, 0, 3] - T0[0, 3]
    zeta = cfg.critical_damping_ratio[0]
    theory = math.exp(-zeta * math.pi / math.sqrt(1 - zeta**2))
    assert (x.max() - 0.005) / 0.005 == pytest.approx(theory, rel=0.05)


def _moving_reference(n, dt, speed):
    refs = np.broadcast_to(T0, (n, 4, 4)).copy()
    refs[:, 0, 3] += speed * dt * np.arange(n)
    return refs


@pytest.mark.parametrize("speed", [0.1, 0.3])
def test_eq2_tracks_a_moving_reference_better_than_eq1(speed):
    errs = {}
    for law in ("eq1", "eq2"):
        ctrl = AdmittanceController(AdmittanceConfig(law=law))
        ctrl.reset(T0)
        refs = _moving_reference(1000, 0.002, speed)
        e = [abs(ctrl.step(r, np.zeros(6))[0, 3] - r[0, 3]) for r in refs]
        errs[law] = max(e[-200:])
    # eq. 1 lags by the damper's D v / K at constant speed; eq. 2 removes it.
    assert errs["eq1"] == pytest.approx(50.0 * speed / 1000.0, rel=0.05)
    # eq. 2 is left with one control period of phase (the command is integrated from the
    # reference of the same step), i.e. speed * dt.
    assert errs["eq2"] <= speed * 0.002 * 1.01


def test_reference_wrench_offsets_the_target_in_free_space():
    ctrl = AdmittanceController()
    ctrl.reset(T0)
    w_ref = np.array([0, 0, 6.0, 0, 0, 0.35])
    P = _run(ctrl, T0, np.zeros(6), 1500, w_ref)[-1]
    # The tool moves by -F_ref / K (the authors' virtual-target offset).
    assert P[2, 3] - T0[2, 3] == pytest.approx(-6.0 / 1000, rel=1e-3)
    assert log_so3(P[:3, :3])[2] == pytest.approx(-0.35 / 70, rel=1e-3)


def test_spring_force_is_capped():
    ctrl = AdmittanceController()
    ctrl.reset(T0)
    far = T0.copy()
    far[0, 3] += 0.1  # 100 N of spring uncapped
    ctrl.step(far, np.zeros(6))
    assert ctrl.twist[0] == pytest.approx(20.0 / 0.6 * 0.002)


def test_velocity_and_workspace_limits():
    cfg = AdmittanceConfig(workspace_max_m=[1.0, 1.0, 0.45])
    ctrl = AdmittanceController(cfg)
    ctrl.reset(T0)
    jog = np.array([0, 0, 200.0, 0, 0, 0])  # a strong push upward while jogging
    ctrl.set_jogging(True)
    speeds = []
    for _ in range(400):
        P = ctrl.step(T0, jog)
        speeds.append(np.linalg.norm(ctrl.twist[:3]))
        assert P[2, 3] <= 0.45 + 1e-12
    assert max(speeds) <= cfg.max_speed_m_s + 1e-12
    assert P[2, 3] == pytest.approx(0.45)


def test_free_jogging_has_no_spring_and_terminal_velocity_f_over_d():
    cfg = AdmittanceConfig()
    ctrl = AdmittanceController(cfg)
    ctrl.reset(T0)
    ctrl.set_jogging(True)
    far = T0.copy()
    far[0, 3] -= 0.3  # a reference far away must not pull while jogging
    for _ in range(1500):
        ctrl.step(far, np.array([2.0, 0, 0, 0, 0, 0]))
    assert ctrl.twist[0] == pytest.approx(2.0 / cfg.jog_damping[0], rel=1e-3)
    ctrl.set_jogging(False)
    for _ in range(3000):
        P = ctrl.step(far, np.zeros(6))
    assert P[0, 3] == pytest.approx(far[0, 3], abs=1e-5)


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"inertia": [0.0, 0.05]}, "inertia"),
        ({"inertia": [-1.0, 0.05]}, "inertia"),
        ({"damping": [0.0, 5.0]}, "damping"),
        ({"stiffness": [-10.0, 70.0]}, "stiffness"),
        ({"stiffness": [float("nan"), 70.0]}, "stiffness"),
        ({"dt_s": 0.0}, "dt_s"),
        ({"law": "eq3"}, "law"),
        ({"stiffness": [1e7, 70.0]}, "too stiff"),
        ({"workspace_min_m": [0, 0, 1], "workspace_max_m": [1, 1, 0.5]}, "workspace"),
    ],
)
def test_bad_config_is_refused(kw, match):
    with pytest.raises(ValueError, match=match):
        AdmittanceConfig(**kw)


def test_run_time_gain_changes_are_validated():
    ctrl = AdmittanceController()
    with pytest.raises(ValueError):
        ctrl.set_gains(stiffness=[-1.0, 70])
    with pytest.raises(ValueError):
        ctrl.set_gains(damping=[0.0, 1.0])


def _faulting_inputs():
    nan_ref = T0.copy()
    nan_ref[1, 3] = np.nan
    inf_ref = T0.copy()
    inf_ref[0, 0] = np.inf
    jump = T0.copy()
    jump[2, 3] += 0.05
    twist = T0.copy()
    twist[:3, :3] = exp_so3(np.array([0.0, 0.0, 0.5]))
    z = np.zeros(6)
    return [
        ("nan wrench", T0, np.array([np.nan, 0, 0, 0, 0, 0]), None, "non-finite external wrench"),
        ("inf torque", T0, np.array([0, 0, 0, 0, np.inf, 0]), None, "non-finite external wrench"),
        ("huge force", T0, np.array([0, 500.0, 0, 0, 0, 0]), None, "out of range"),
        ("huge torque", T0, np.array([0, 0, 0, 0, 0, 80.0]), None, "out of range"),
        ("nan wrench ref", T0, z, np.array([0, 0, np.nan, 0, 0, 0]), "reference wrench"),
        ("nan reference", nan_ref, z, None, "non-finite reference"),
        ("inf reference", inf_ref, z, None, "non-finite reference"),
        ("position jump", jump, z, None, "jumped"),
        ("rotation jump", twist, z, None, "jumped"),
    ]


@pytest.mark.parametrize("name, ref, wrench, wref, match", _faulting_inputs())
def test_bad_input_faults_and_holds_the_last_safe_pose(name, ref, wrench, wref, match):
    ctrl = AdmittanceController()
    ctrl.reset(T0)
    push = np.array([3.0, 0, 0, 0, 0, 0])
    for _ in range(50):
        safe = ctrl.step(T0, push).copy()
    out = ctrl.step(ref, wrench, wref)
    assert ctrl.fault is not None and match in ctrl.fault
    assert np.all(np.isfinite(out))
    np.testing.assert_allclose(out, safe, atol=1e-12)
    # It keeps holding, even when good input returns, until reset.
    np.testing.assert_allclose(ctrl.step(T0, push), safe, atol=1e-12)
    np.testing.assert_array_equal(ctrl.twist, np.zeros(6))
    ctrl.reset(T0)
    assert ctrl.fault is None


def test_reset_refuses_non_finite_pose():
    ctrl = AdmittanceController()
    bad = T0.copy()
    bad[0, 3] = np.nan
    with pytest.raises(ValueError):
        ctrl.reset(bad)


def test_lookahead_delta_recovers_a_correction_under_latency():
    """The robot follows the command 70 ms late plus a 3 mm human offset along y."""
    buf = TimedPoseBuffer(capacity=10_000)
    dt, latency = 0.002, 0.07
    t = np.arange(1000) * dt
    for tk in t:
        T = T0.copy()
        T[0, 3] += 0.3 * tk  # moving at 0.3 m/s along x
        buf.append(tk, T)
    t_now = 1.5
    T_meas = buf.at(t_now - latency)
    T_meas[1, 3] += 0.003
    naive = lookahead_delta(buf, t_now, T_meas, 0.0)
    matched = lookahead_delta(buf, t_now, T_meas, latency)
    np.testing.assert_allclose(matched[:3, 3], [0, 0.003, 0], atol=1e-9)
    # Without look-ahead the 21 mm lag dominates and points backwards along x.
    assert naive[0, 3] == pytest.approx(-0.021, abs=1e-9)


def test_pose_buffer_interpolates_and_replaces_chunks():
    buf = TimedPoseBuffer()
    A, B = T0.copy(), T0.copy()
    B[:3, 3] += [0.1, 0, 0]
    B[:3, :3] = exp_so3(np.array([0, 0, 0.4]))
    buf.append(0.0, A)
    buf.append(1.0, B)
    mid = buf.at(0.5)
    np.testing.assert_allclose(mid[:3, 3], T0[:3, 3] + [0.05, 0, 0])
    np.testing.assert_allclose(log_so3(mid[:3, :3]), [0, 0, 0.2], atol=1e-12)
    np.testing.assert_allclose(buf.at(-1.0), A)
    np.testing.assert_allclose(buf.at(5.0), B)
    buf.replace_from(np.array([0.5, 0.6]), np.stack([A, A]))
    assert list(buf.times) == [0.0, 0.5, 0.6]
    with pytest.raises(ValueError):
        buf.append(0.6, A)
    buf.clear()
    with pytest.raises(LookupError):
        buf.at(0.0)


def test_pose_buffer_reads_each_change_not_a_kept_segment():
    """``at`` keeps the segment it last read: every change of the buffer (a re-plan over the
    same times, an append, the oldest entry dropped, a clear) must be read anew, bit for bit
    what interpolating the stored poses gives."""
    from crdagger.control.buffer import interpolate_pose

    rng = np.random.default_rng(0)

    def pose():
        T = T0.copy()
        T[:3, :3] = exp_so3(rng.normal(size=3) * 0.3)
        T[:3, 3] += rng.normal(size=3) * 0.05
        return T

    buf = TimedPoseBuffer(capacity=3)
    P = [pose() for _ in range(3)]
    for i, T in enumerate(P):
        buf.append(float(i), T)
    np.testing.assert_array_equal(buf.at(0.25), interpolate_pose(P[0], P[1], 0.25))
    Q = [pose(), pose()]  # a re-plan over the same times: the segment [0, 1] is new
    buf.replace_from(np.array([1.0, 2.0]), np.stack(Q))
    np.testing.assert_array_equal(buf.at(0.25), interpolate_pose(P[0], Q[0], 0.25))
    R = pose()  # over capacity: [0, 1] drops out, index 1 is now the segment [1, 2]
    buf.append(3.0, R)
    np.testing.assert_array_equal(buf.at(1.5), interpolate_pose(Q[0], Q[1], 0.5))
    np.testing.assert_array_equal(buf.at(2.5), interpolate_pose(Q[1], R, 0.5))
    buf.clear()
    buf.append(0.0, P[2])
    buf.append(1.0, P[0])
    np.testing.assert_array_equal(buf.at(0.5), interpolate_pose(P[2], P[0], 0.5))
