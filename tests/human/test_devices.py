"""The one device interface (issue 17 item 2): fixed-rate sampling, the safety cap, the first
sample of a press, keyboard / SpaceMouse / viewer-mouse event streams, and the simulated human
through the same path. No display needed."""

import importlib.util
import math

import mujoco
import numpy as np
import pytest

from crdagger import geometry
from crdagger.human.corrector import HumanConfig, SimulatedHuman
from crdagger.human.cues import cue_for
from crdagger.human.devices import (
    KEY_DELETE,
    KEY_ENTER,
    KEY_KP,
    KEY_KP_ADD,
    KEY_SPACE,
    DeviceHuman,
    Keyboard,
    Keys,
    PerturbState,
    ScriptedDevice,
    SimulatedHumanDevice,
    SpaceMouse,
    ViewerMouse,
    open_spacemouse,
)
from crdagger.human.interactive import FollowPolicy
from crdagger.runtime.episode import RuntimeConfig, run_episode
from crdagger.sim.tasks import get_task

NO_DAMPING = HumanConfig(max_force_n=12.0, damping_n_s_per_m=0.0, damping_nm_s_per_rad=0.0)


@pytest.fixture(scope="module")
def gear():
    return get_task("gear-insert")


def _degraded(task, case):
    return task.expert(
        case, np.random.default_rng(case.seed + 1), source="observed", use_force=False
    )


def _run(task, human, duration_s=0.4, case_index=2, policy=None):
    case = task.test_case(case_index)
    return run_episode(
        task,
        case,
        policy or _degraded(task, case),
        seed=case.seed,
        human=human,
        mode=human.mode,
        config=RuntimeConfig(duration_s=duration_s),
    )


def test_a_device_is_read_at_its_fixed_rate(gear):
    dev = ScriptedDevice(lambda t: (np.zeros(6), False), rate_hz=200.0)
    _run(gear, DeviceHuman(dev, NO_DAMPING), duration_s=0.4)
    reads = np.array(dev.reads)
    # 200 Hz on a 2 ms tick: the first tick at or after each 5 ms mark, 80 reads in 0.4 s.
    assert len(reads) == 80
    expected = np.ceil(np.arange(80) * 5.0 / 2.0 - 1e-9) * 0.002
    np.testing.assert_allclose(reads, expected, atol=1e-12)


def test_the_first_sample_of_a_press_is_recorded(gear):
    """The sample that first says "pressed" is applied in the same tick, and the runtime
    records the button edge at that tick with that sample's wrench on the handle."""
    push = np.array([6.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    t_press = 0.105  # between two ticks' samples at 200 Hz: the first read at or after it

    def script(t):
        on = t >= t_press
        return (push if on else np.zeros(6)), on

    dev = ScriptedDevice(script, rate_hz=200.0)
    human = DeviceHuman(dev, NO_DAMPING)
    rec = _run(gear, human, duration_s=0.3)
    first_read = min(t for t in dev.reads if t >= t_press)
    b = rec.streams["buttons"]
    assert list(b["state"]) == [1] and b["t"][0] == pytest.approx(first_read, abs=1e-12)
    assert human.corrections[0]["start_s"] == pytest.approx(first_read, abs=1e-12)
    t = rec.streams["robot"]["t"]
    k = int(np.argmin(np.abs(t - first_read)))
    hw = rec.streams["human_wrench"]["wrench"]
    assert np.abs(hw[k - 1]).max() == 0.0  # nothing before the press...
    R = geometry.pose7_to_matrix(rec.streams["robot"]["pose_meas"][k])[:3, :3]
    np.testing.assert_allclose(R @ hw[k, :3], push[:3], atol=1e-9)  # ...all of it at its tick


def test_a_device_push_is_clamped_to_the_simulated_humans_cap(gear):
    caps = cue_for(gear).human
    dev = ScriptedDevice(lambda t: (np.array([100.0, 50.0, 0, 20.0, 0, 0]), True))
    rec = _run(gear, DeviceHuman(dev, caps), duration_s=0.3)
    hw = rec.streams["human_wrench"]["wrench"]
    assert np.linalg.norm(hw[:, :3], axis=1).max() == pytest.approx(caps.max_force_n, rel=1e-9)
    assert np.linalg.norm(hw[:, 3:], axis=1).max() <= caps.max_torque_nm + 0.05  # lever arm
    with pytest.raises(ValueError, match="non-finite"):
        _run(gear, DeviceHuman(ScriptedDevice(lambda t: (np.full(6, np.nan), True))))


def test_the_simulated_human_through_the_device_path_is_the_same_episode(gear):
    """The simulated corrector is one device: through DeviceHuman (read every tick, no extra
    damping) it gives the episode it gives as a Human on its own."""
    cue = cue_for(gear)
    direct = _run(gear, SimulatedHuman(cue, cue.human, seed=0), duration_s=8.0)
    via = _run(
        gear,
        DeviceHuman(SimulatedHumanDevice(SimulatedHuman(cue, cue.human, seed=0)), cue.human),
        duration_s=8.0,
    )
    assert len(direct.streams["buttons"]["t"]) >= 2  # it did correct
    np.testing.assert_array_equal(direct.streams["buttons"]["t"], via.streams["buttons"]["t"])
    for s, f in (("robot", "pose_meas"), ("human_wrench", "wrench")):
        np.testing.assert_allclose(direct.streams[s][f], via.streams[s][f], rtol=0, atol=1e-9)
    assert direct.success == via.success


def test_keys_queue_a_quick_tap_and_flag_discard_and_end():
    keys = Keys()
    assert keys.take_button() is False
    keys.on_key(KEY_SPACE)
    keys.on_key(KEY_SPACE)  # pressed and released before the next sample
    assert [keys.take_button() for _ in range(3)] == [True, False, False]
    assert not keys.discard and not keys.end
    keys.on_key(KEY_DELETE)
    keys.on_key(KEY_ENTER)
    assert keys.discard and keys.end
    keys.reset()
    assert not keys.discard and not keys.end and keys.take_button() is False


def test_keyboard_nudges_give_the_expected_wrench_and_button_sequence():
    keys = Keys(force_step_n=3.0, torque_step_nm=0.3)
    kb = Keyboard(keys)
    events = [
        [KEY_SPACE, KEY_KP[6], KEY_KP[6]],  # button down, +x twice
        [KEY_KP[2], KEY_KP_ADD],  # -y, +torque about y
        [KEY_KP[5]],  # zero
        [KEY_KP[9]],  # +z
        [KEY_SPACE],  # button up: the nudges are let go
    ]
    got = []
    for codes in events:
        for c in codes:
            keys.on_key(c)
        w, held = kb.read(0.0, None)
        got.append((w.tolist(), held))
    assert got == [
        ([6.0, 0, 0, 0, 0, 0], True),
        ([6.0, -3.0, 0, 0, 0.3, 0], True),
        ([0, 0, 0, 0, 0, 0], True),
        ([0, 0, 3.0, 0, 0, 0], True),
        ([0, 0, 0, 0, 0, 0], False),
    ]


class _HidStream:
    """A SpaceMouse's HID reports as pyspacemouse's device gives them: ``read()`` returns the
    state after one report; the stream's last state repeats once it is exhausted."""

    def __init__(self, states):
        self.states = list(states)
        self.closed = False

    def read(self):
        s = self.states.pop(0) if len(self.states) > 1 else self.states[0]
        return s

    def close(self):
        self.closed = True


class _State:
    def __init__(self, x=0.0, y=0.0, z=0.0, roll=0.0, pitch=0.0, yaw=0.0, buttons=(0, 0)):
        self.x, self.y, self.z = x, y, z
        self.roll, self.pitch, self.yaw = roll, pitch, yaw
        self.buttons = list(buttons)


def test_spacemouse_deflection_maps_to_force_and_a_tap_is_not_lost():
    stream = _HidStream(
        [
            _State(x=0.5, z=-1.0, yaw=0.2),  # read 1: deflected, no button
            _State(x=0.02, buttons=(1, 0)),  # read 2: inside the deadband, button tapped...
            _State(buttons=(0, 0)),  # ...and released within the same 5 ms
        ]
    )
    sm = SpaceMouse(Keys(), max_force_n=15.0, max_torque_nm=1.5, open_device=lambda: stream)
    sm.reports_per_read = 1
    w1, b1 = sm.read(0.0, None)
    np.testing.assert_allclose(w1, [7.5, 0, -15.0, 0, 0, 0.3])
    assert b1 is False
    sm.reports_per_read = 2
    w2, b2 = sm.read(0.005, None)
    np.testing.assert_allclose(w2, np.zeros(6))  # deadband
    assert b2 is True  # the tap between two samples still gives one pressed sample
    w3, b3 = sm.read(0.010, None)
    assert b3 is False
    sm.close()
    assert stream.closed and sm.rate_hz == 200.0


@pytest.mark.skipif(
    importlib.util.find_spec("pyspacemouse") is not None, reason="pyspacemouse is installed"
)
def test_a_missing_spacemouse_package_is_a_clear_error():
    with pytest.raises(RuntimeError, match=r"pyspacemouse package.*\[spacemouse\]"):
        open_spacemouse()


def test_viewer_mouse_drag_on_the_handle_is_a_spring_force_only_on_the_robot(gear):
    physics = gear.make_physics(gear.test_case(0))
    mujoco.mj_forward(physics.model, physics.data)
    p = mujoco.MjvPerturb()  # the viewer's own perturbation state, as its mouse handler sets it
    keys = Keys()
    mouse = ViewerMouse(
        lambda: PerturbState.of(p), keys, stiffness_n_per_m=300.0, stiffness_nm_per_rad=3.0
    )
    mouse.reset(physics)
    hid = physics.model.body("handle").id
    d = physics.data
    assert mouse.read(0.0, physics)[0].tolist() == [0.0] * 6  # no drag
    p.select, p.active = hid, int(mujoco.mjtPertBit.mjPERT_TRANSLATE)
    p.localpos[:] = [0.01, 0.0, 0.0]
    grabbed = d.xpos[hid] + d.xmat[hid].reshape(3, 3) @ p.localpos
    p.refselpos[:] = grabbed + [0.02, 0.0, -0.01]
    keys.on_key(KEY_SPACE)
    w, held = mouse.read(0.0, physics)
    np.testing.assert_allclose(w, [6.0, 0, -3.0, 0, 0, 0], atol=1e-9)
    assert held
    # A rotation drag: 0.1 rad about z -> 0.3 N·m about z.
    p.active = int(mujoco.mjtPertBit.mjPERT_ROTATE)
    q = np.empty(4)
    mujoco.mju_axisAngle2Quat(q, np.array([0.0, 0.0, 1.0]), 0.1)
    mujoco.mju_mulQuat(p.refquat, q, d.xquat[hid].copy())
    w, _ = mouse.read(0.0, physics)
    np.testing.assert_allclose(w, [0, 0, 0, 0, 0, 0.3], atol=1e-9)
    # Dragging any other body (the gear, the board) pushes nothing.
    other = next(b for b in range(1, physics.model.nbody) if b not in mouse._bodies)
    p.select, p.active = other, int(mujoco.mjtPertBit.mjPERT_TRANSLATE)
    assert np.abs(mouse.read(0.0, physics)[0]).max() == 0.0


def test_follow_policy_lets_the_persons_push_move_the_robot(gear):
    """Offline demonstrations: the reference follows the measured pose, so a steady push
    moves the robot (damped by the hand) and pose_ref records where it went."""
    caps = cue_for(gear).human
    push = np.array([0.0, 5.0, 0.0, 0.0, 0.0, 0.0])
    dev = ScriptedDevice(lambda t: (push, True), needs_hand_damping=True)
    rec = _run(gear, DeviceHuman(dev, caps), duration_s=0.8, policy=FollowPolicy())
    p = rec.streams["robot"]["pose_meas"][:, :3]
    ref = rec.streams["robot"]["pose_ref"][:, :3]
    moved = p[-1] - p[0]
    assert moved[1] > 0.02 and abs(moved[0]) < 0.005  # along the push, several cm
    speed = np.linalg.norm(np.diff(p, axis=0), axis=1).max() / 0.002
    assert speed < 5.0 / caps.damping_n_s_per_m + 0.05  # the hand's damping bounds it
    assert np.abs(ref[1:] - p[:-1]).max() < 1e-3  # the label follows the demonstration
    assert math.isfinite(speed)


@pytest.mark.parametrize(
    "error, message",
    [
        (RuntimeError("No connected or supported devices found."), "no SpaceMouse found"),
        (
            RuntimeError("HID API is probably not installed."),
            "hidapi library is missing or cannot be loaded",
        ),
    ],
)
def test_a_missing_spacemouse_or_hidapi_is_a_clear_error(monkeypatch, error, message):
    """pyspacemouse's own errors for the two cases (its ``open`` raises them), through a
    stand-in module: the real one needs the hardware to get past them."""
    import sys
    import types

    def open_():
        raise error

    monkeypatch.setitem(sys.modules, "pyspacemouse", types.SimpleNamespace(open=open_))
    with pytest.raises(RuntimeError, match=message):
        SpaceMouse(Keys())


def test_make_device_builds_each_named_device():
    from crdagger.human.devices import DEVICES, make_device

    class _Session:
        def perturb_state(self):
            return None

    keys = Keys()
    assert make_device("viewer", keys, _Session()).name == "viewer"
    assert make_device("keyboard", keys).name == "keyboard"
    assert set(DEVICES) == {"viewer", "keyboard", "spacemouse"}
    with pytest.raises(ValueError, match="unknown device 'joystick'"):
        make_device("joystick", keys)
    with pytest.raises(ValueError, match="needs the viewer window"):
        make_device("viewer", keys, None)
