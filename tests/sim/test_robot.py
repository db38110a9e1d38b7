import numpy as np
import pytest

from crdagger.control import AdmittanceConfig, AdmittanceController
from crdagger.control.so3 import exp_so3
from crdagger.sim.robot import ServoConfig, SimRobot
from crdagger.sim.scene import SceneSpec, build_model
from crdagger.sim.tuning import step_response, tracking_error

T0 = np.eye(4)
T0[:3, 3] = [0.0, 0.0, 0.35]
TABLE_Z = 0.2
TABLE = f'<geom name="table" type="box" pos="0 0 {TABLE_Z - 0.02}" size="0.3 0.3 0.02" rgba="0.6 0.5 0.4 1"/>'


def _robot(world="", **servo):
    return SimRobot(build_model(SceneSpec(world_xml=world)), servo=ServoConfig(**servo))


@pytest.mark.parametrize("rotvec", [[0, 0, 0], [0.6, 0, 0], [0, -1.2, 0.3], [2.5, 0.4, 0]])
def test_gravity_compensated_wrenches_read_zero_at_rest(rotvec):
    robot = _robot()
    T = T0.copy()
    T[:3, :3] = exp_so3(np.array(rotvec, dtype=float))
    robot.reset(T)
    for _ in range(150):  # let the compliant tip settle under its weight
        robot.command(T)
        robot.step()
    np.testing.assert_allclose(robot.wrist_wrench(), 0, atol=0.01)
    np.testing.assert_allclose(robot.handle_wrench(), 0, atol=0.01)


def test_human_push_reads_on_both_sensors_and_contact_is_their_difference():
    robot = _robot()
    robot.reset(T0)
    push = np.array([0.0, 4.0, -2.0, 0, 0, 0])
    robot.apply_human_wrench(push, about_world=robot.tcp_pose()[:3, 3])
    for _ in range(150):  # the servo holds the pose: a stiff, non-back-drivable arm
        robot.command(T0)
        robot.step()
    np.testing.assert_allclose(robot.wrist_wrench(), push, atol=0.05)
    np.testing.assert_allclose(robot.handle_wrench(), push, atol=0.05)
    np.testing.assert_allclose(robot.contact_wrench(), 0, atol=0.05)
    # The tip hangs ~0.5 mm on its compliance (m g / k_w); the arm itself does not yield.
    assert np.linalg.norm(robot.tcp_pose()[:3, 3] - T0[:3, 3]) < 1e-3


def test_command_latency_and_lag():
    robot = _robot(latency_s=0.04, lag_s=0.03)
    robot.reset(T0)
    T1 = T0.copy()
    T1[0, 3] += 0.002
    xs = []
    for _ in range(300):
        robot.command(T1)
        robot.step()
        xs.append(robot.tcp_pose()[0, 3] - T0[0, 3])
    xs = np.array(xs)
    assert np.all(np.abs(xs[:18]) < 2e-5)  # nothing moves during the 40 ms delay
    assert xs[-1] == pytest.approx(0.002, abs=2e-5)
    # First-order lag after the delay: 63% of the step about one time constant later.
    k63 = int(np.argmax(xs > 0.63 * 0.002))
    # (plus ~10-20 ms of servo and tool dynamics)
    assert 0.07 <= 0.002 * (k63 + 1) <= 0.095


def test_rigid_tool_chatters_on_a_rigid_table():
    """Why tools are compliant by default: the same press with a rigid tool limit-cycles."""
    from crdagger.sim.scene import ToolSpec

    robot = SimRobot(
        build_model(SceneSpec(world_xml=TABLE, tool=ToolSpec(compliance_n_per_m=None)))
    )
    fz = _press(robot, 6.0)
    assert np.std(fz[-250:]) > 5.0


def _press(robot, f_ref):
    start = T0.copy()
    start[2, 3] = TABLE_Z + 0.01
    robot.reset(start)
    ctrl = AdmittanceController(AdmittanceConfig(max_wrench_force_n=1e4))
    ctrl.reset(start)
    ref = start.copy()
    ref[2, 3] = TABLE_Z
    fz = []
    for _ in range(1500):
        robot.command(ctrl.step(ref, robot.wrist_wrench(), np.array([0, 0, f_ref, 0, 0, 0])))
        robot.step()
        fz.append(robot.contact_wrench()[2])
    return np.array(fz)


def test_reference_wrench_presses_the_wall_with_f_ref():
    robot = _robot(world=TABLE)
    start = T0.copy()
    start[2, 3] = TABLE_Z + 0.01
    robot.reset(start)
    ctrl = AdmittanceController()
    ctrl.reset(start)
    ref = start.copy()
    ref[2, 3] = TABLE_Z  # the reference sits on the surface; F_ref asks for 6 N of contact
    w_ref = np.array([0, 0, 6.0, 0, 0, 0])
    fz = []
    for _ in range(1500):
        robot.command(ctrl.step(ref, robot.wrist_wrench(), w_ref))
        robot.step()
        fz.append(robot.contact_wrench()[2])
    # The controller's spring (K) and the tool's compliance (k_w) act in series with the
    # reference on the surface: the press settles at F_ref · k_w / (k_w + K).
    k_w = 2000.0
    assert np.mean(fz[-250:]) == pytest.approx(6.0 * k_w / (k_w + 1000.0), rel=0.1)
    assert np.std(fz[-250:]) < 0.05
    assert ctrl.fault is None


def test_sim_step_response_settles_at_f_over_k_near_the_ideal():
    res = step_response("y", 6.0, duration_s=1.5)
    s = res.summary
    # The measured TCP adds the servo's own deflection under the force (a stiff arm, not rigid)
    # and the tool's compliance is unloaded (the wrench acts at the TCP, through the tool).
    assert s["measured"]["steady_state"] == pytest.approx(0.006, rel=0.03)
    assert s["commanded"]["steady_state"] == pytest.approx(0.006, rel=0.01)
    # Sensed tool inertia and servo latency bend the transient, but not by much.
    assert s["rms_commanded_vs_ideal"] < 0.1 * 0.006
    assert s["measured"]["overshoot_pct"] < 20


def test_sim_rotation_step_response():
    res = step_response("rx", 0.4, duration_s=1.5)
    assert res.summary["commanded"]["steady_state"] == pytest.approx(0.4 / 70, rel=0.01)
    # Measured adds the wrist servo's deflection (2000 N·m/rad); the tool's own compliance is
    # not loaded because the human's wrench enters on the rigid handle side.
    assert res.summary["measured"]["steady_state"] == pytest.approx(0.4 / 70 + 0.4 / 2000, rel=0.02)


def test_tracking_error_shrinks_with_eq2_and_lookahead():
    rows, _ = tracking_error(cycles=1)
    err = {(r.law, r.lookahead_s > 0): r.max_error_mm for r in rows}
    assert err[("eq1", False)] > 30  # the paper's ~30 mm regime at a fast move
    assert err[("eq2", False)] < err[("eq1", False)]
    assert err[("eq1", True)] < err[("eq1", False)]
    assert err[("eq2", True)] < 8.0
    assert err[("eq2", True)] < 0.25 * err[("eq1", False)]


@pytest.mark.parametrize("kw", [{"latency_s": -0.1}, {"lag_s": 2.0}, {"control_dt_s": 0.0}])
def test_bad_servo_config(kw):
    with pytest.raises(ValueError):
        ServoConfig(**kw)


def test_control_period_must_be_whole_physics_steps():
    with pytest.raises(ValueError, match="whole number"):
        SimRobot(build_model(SceneSpec(timestep_s=0.0015)), servo=ServoConfig(control_dt_s=0.002))


def test_bad_human_wrench_is_refused():
    robot = _robot()
    with pytest.raises(ValueError):
        robot.apply_human_wrench(np.array([np.nan, 0, 0, 0, 0, 0]))


def test_simulation_is_deterministic():
    def run():
        robot = _robot(world=TABLE)
        robot.reset(T0)
        ctrl = AdmittanceController(AdmittanceConfig())
        ctrl.reset(T0)
        ref = T0.copy()
        ref[2, 3] = TABLE_Z - 0.005
        for _ in range(400):
            robot.command(ctrl.step(ref, robot.wrist_wrench()))
            robot.step()
        return robot.tcp_pose(), robot.wrist_wrench()

    (Pa, wa), (Pb, wb) = run(), run()
    np.testing.assert_array_equal(Pa, Pb)
    np.testing.assert_array_equal(wa, wb)
