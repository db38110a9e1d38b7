"""Input devices for a person at the handle, and the one interface they share.

An :class:`InputDevice` yields ``(wrench, button)`` at a fixed rate: the wrench ``(6,)`` [N, N·m]
in world axes that the person puts on the handle, and whether the correction button is held.
:class:`DeviceHuman` turns any device into the runtime's ``Human``
(:class:`crdagger.runtime.episode.Human`): it samples the device every ``1 / rate_hz`` seconds of
simulated time (holding the sample in between), clamps it to the task's safety cap (the same
cap as the simulated human's, :class:`~crdagger.human.corrector.HumanConfig`), adds the
damping of a hand holding the handle, and records each button press as a correction. The push
goes on the handle body, through the handle F/T sensor and the admittance controller, exactly
as the simulated human's does; episodes are recorded by the same loop.

Devices:

- :class:`ViewerMouse`: the MuJoCo viewer's mouse perturbation (Ctrl + right-drag on the tool
  or its handle; Ctrl + left-drag turns it). The viewer only records where the mouse pulls
  (``viewer.perturb``: ``refselpos``, ``refquat``); this device turns that into a spring force
  on the handle. The viewer's own ``mjv_applyPerturbForce`` scales by the dragged body's mass
  (the 50 g handle: a few mN per cm) and would push any body, a book included, so it is not
  used (:mod:`crdagger.human.interactive` undoes what the viewer writes into ``xfrc_applied``).
- :class:`Keyboard`: keypad nudges, each press adds a step of force or torque along one axis
  (the viewer's letter keys toggle its own display, so the keypad is used).
- :class:`SpaceMouse`: a 3Dconnexion SpaceMouse through ``pyspacemouse`` (and ``hidapi``), read
  at the authors' 200 Hz; deflection -> force and torque, its left button is the button.
- :class:`SimulatedHumanDevice`: the simulated corrector (:mod:`crdagger.human.corrector`), at
  every control tick, so the same code path runs with a person or without one.
- :class:`ScriptedDevice`: a function of time, for tests and scripted demos.

The first sample of a press is never lost: the button state of a sample is applied with that
sample's wrench in the same control tick (so the runtime records the onset at that tick and,
in take-over, switches the controller then), and key presses are queued, so a press and
release between two samples still yields one pressed sample (:class:`Keys`).

Keys (in the viewer window): Space toggles the correction button, Delete discards the episode
(nothing is stored for it), Enter ends it (kept). Keyboard nudges on the keypad, world axes:
4/6 -x/+x, 2/8 -y/+y, 3/9 -z/+z, 1/7 -/+ torque about z, / and * -/+ about x, - and + -/+ about
y, 5 zeroes the nudges.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from crdagger.human.corrector import HumanConfig

DEVICES = ("viewer", "keyboard", "spacemouse")
"""The devices ``crdagger collect --interactive --device`` offers."""

# GLFW key codes (what the MuJoCo viewer's key callback receives).
KEY_SPACE, KEY_ENTER, KEY_KP_ENTER, KEY_DELETE = 32, 257, 335, 261
KEY_KP = {d: 320 + d for d in range(10)}
KEY_KP_DIVIDE, KEY_KP_MULTIPLY, KEY_KP_SUBTRACT, KEY_KP_ADD = 331, 332, 333, 334

NUDGE_KEYS: dict[int, tuple[int, float]] = {
    KEY_KP[4]: (0, -1.0),
    KEY_KP[6]: (0, +1.0),
    KEY_KP[2]: (1, -1.0),
    KEY_KP[8]: (1, +1.0),
    KEY_KP[3]: (2, -1.0),
    KEY_KP[9]: (2, +1.0),
    KEY_KP_DIVIDE: (3, -1.0),
    KEY_KP_MULTIPLY: (3, +1.0),
    KEY_KP_SUBTRACT: (4, -1.0),
    KEY_KP_ADD: (4, +1.0),
    KEY_KP[1]: (5, -1.0),
    KEY_KP[7]: (5, +1.0),
}
"""Keypad key -> (wrench axis 0..5 in world axes, sign)."""


class InputDevice(Protocol):
    """A source of the person's push: ``read(t, physics) -> (wrench (6,) world [N, N·m], held)``
    called every ``1 / rate_hz`` seconds of simulated time. ``needs_hand_damping``: the device
    gives only the push, not the hand on the handle (:class:`DeviceHuman` adds its damping)."""

    name: str
    rate_hz: float
    needs_hand_damping: bool

    def reset(self, physics) -> None: ...

    def read(self, t_s: float, physics) -> tuple[np.ndarray, bool]: ...

    def close(self) -> None: ...


def cap_wrench(w: np.ndarray, max_force_n: float, max_torque_nm: float) -> np.ndarray:
    """Scale the force and the torque part of ``w`` (in place) down to their caps."""
    f = math.sqrt(float(w[:3] @ w[:3]))
    if f > max_force_n:
        w[:3] *= max_force_n / f
    tq = math.sqrt(float(w[3:] @ w[3:]))
    if tq > max_torque_nm:
        w[3:] *= max_torque_nm / tq
    return w


class DeviceHuman:
    """The runtime's ``Human`` from an :class:`InputDevice` (see the module docstring).

    Args:
        device: where the push and the button come from.
        caps: the task's demonstrator settings; its ``max_force_n`` / ``max_torque_nm`` are the
            safety cap, its ``damping_*`` the hand's damping (added while the person pushes or
            holds the button, for devices with ``needs_hand_damping``).
        mode: the correction mode the runtime sees (``delta`` or ``takeover``).
    """

    def __init__(self, device: InputDevice, caps: HumanConfig | None = None, mode: str = "delta"):
        if mode not in ("delta", "takeover"):
            raise ValueError(f"a device corrects in delta or takeover mode, got {mode!r}")
        if not (math.isfinite(device.rate_hz) and device.rate_hz > 0):
            raise ValueError(f"device rate must be > 0 Hz, got {device.rate_hz}")
        self.device = device
        self.caps = caps or HumanConfig()
        self.mode = mode
        self.corrections: list[dict] = []
        self.T_ref: np.ndarray | None = None
        self._sample = np.zeros(6)
        self._held = False
        self._next_k = 0

    def reset(self, physics) -> None:
        self.device.reset(physics)
        self.corrections = []
        self.T_ref = None
        self._sample = np.zeros(6)
        self._held = False
        self._next_k = 0

    def observe_reference(self, T_ref: np.ndarray) -> None:
        self.T_ref = T_ref
        observe = getattr(self.device, "observe_reference", None)
        if observe is not None:
            observe(T_ref)

    @property
    def pressed(self) -> bool:
        return self._held

    @property
    def sample(self) -> np.ndarray:
        """The device's latest push (capped), world axes, before the hand's damping."""
        return self._sample

    def act(self, t_s: float, physics) -> tuple[np.ndarray, bool]:
        c = self.caps
        period = 1.0 / self.device.rate_hz
        if t_s >= self._next_k * period - 1e-9:
            w, held = self.device.read(t_s, physics)
            w = np.array(w, dtype=float).reshape(6)
            if not np.isfinite(w).all():
                raise ValueError(f"device {self.device.name} gave a non-finite wrench: {w}")
            self._sample = cap_wrench(w, c.max_force_n, c.max_torque_nm)
            held = bool(held)
            if held and not self._held:
                self.corrections.append({"start_s": t_s, "reason": self.device.name, "end_s": None})
            elif self._held and not held:
                self.corrections[-1]["end_s"] = t_s
            self._held = held
            # The next sample is due one period after this one (a late tick does not bunch up).
            self._next_k = int(math.floor(t_s / period + 1e-9)) + 1
        out = self._sample.copy()
        if self.device.needs_hand_damping and (self._held or out.any()):
            robot = physics.robot
            R = robot.tcp_pose()[:3, :3]
            tw = robot.tcp_twist()  # TCP frame -> world
            out[:3] -= c.damping_n_s_per_m * (R @ tw[:3])
            out[3:] -= c.damping_nm_s_per_rad * (R @ tw[3:])
            out = cap_wrench(out, c.max_force_n, c.max_torque_nm)
        return out, self._held


class Keys:
    """What the viewer's keys say, shared between the viewer's key callback (its UI thread) and
    the control loop: the correction button (Space toggles it: the viewer reports presses, not
    releases), discard (Delete), end (Enter) and the keypad nudges.

    Button changes are queued and each :meth:`take_button` gives at most one, so a press and a
    release between two device samples still yield one pressed sample."""

    def __init__(self, force_step_n: float = 3.0, torque_step_nm: float = 0.3):
        self.force_step_n = force_step_n
        self.torque_step_nm = torque_step_nm
        self._lock = threading.Lock()
        self.reset()

    def reset(self) -> None:
        """A new episode: button up, no discard or end request, nudges zeroed."""
        with self._lock:
            self._button = False
            self._queue: deque[bool] = deque()
            self.discard = False
            self.end = False
            self._nudge = np.zeros(6)

    def on_key(self, keycode: int) -> None:
        """The viewer's ``key_callback``."""
        with self._lock:
            if keycode == KEY_SPACE:
                last = self._queue[-1] if self._queue else self._button
                self._queue.append(not last)
            elif keycode == KEY_DELETE:
                self.discard = True
            elif keycode in (KEY_ENTER, KEY_KP_ENTER):
                self.end = True
            elif keycode == KEY_KP[5]:
                self._nudge[:] = 0.0
            elif keycode in NUDGE_KEYS:
                axis, sign = NUDGE_KEYS[keycode]
                self._nudge[axis] += sign * (self.force_step_n if axis < 3 else self.torque_step_nm)

    def take_button(self) -> bool:
        """The button for this sample: the oldest queued change, else the current state."""
        with self._lock:
            if self._queue:
                self._button = self._queue.popleft()
                if not self._button:
                    self._nudge[:] = 0.0  # a correction ended: let go of the handle
            return self._button

    def nudge(self) -> np.ndarray:
        """The keypad push so far ``(6,)`` world axes (uncapped; the human caps it)."""
        with self._lock:
            return self._nudge.copy()


class ScriptedDevice:
    """``script(t_s) -> (wrench (6,) world, held)``, sampled at ``rate_hz``."""

    name = "scripted"
    needs_hand_damping = False

    def __init__(
        self,
        script: Callable[[float], tuple[np.ndarray, bool]],
        rate_hz: float = 200.0,
        needs_hand_damping: bool = False,
    ):
        self.script = script
        self.rate_hz = rate_hz
        self.needs_hand_damping = needs_hand_damping
        self.reads: list[float] = []
        """Times [s] of every read (the test of the fixed rate)."""

    def reset(self, physics) -> None:
        self.reads = []

    def read(self, t_s: float, physics) -> tuple[np.ndarray, bool]:
        self.reads.append(t_s)
        return self.script(t_s)

    def close(self) -> None:
        pass


class SimulatedHumanDevice:
    """The simulated corrector as a device, read at every control tick (500 Hz): it already
    models the hand (damping, tremor, bandwidth) and caps its own push."""

    name = "simulated-human"
    needs_hand_damping = False

    def __init__(self, human, rate_hz: float = 500.0):
        self.human = human
        self.rate_hz = rate_hz

    def reset(self, physics) -> None:
        self.human.reset(physics)

    def observe_reference(self, T_ref: np.ndarray) -> None:
        self.human.observe_reference(T_ref)

    def read(self, t_s: float, physics) -> tuple[np.ndarray, bool]:
        return self.human.act(t_s, physics)

    def close(self) -> None:
        pass


class Keyboard:
    """Keypad nudges (:data:`NUDGE_KEYS`) as a push on the handle; Space is the button."""

    name = "keyboard"
    needs_hand_damping = True

    def __init__(self, keys: Keys, rate_hz: float = 200.0):
        self.keys = keys
        self.rate_hz = rate_hz

    def reset(self, physics) -> None:
        pass

    def read(self, t_s: float, physics) -> tuple[np.ndarray, bool]:
        held = self.keys.take_button()
        return self.keys.nudge(), held

    def close(self) -> None:
        pass


@dataclass(frozen=True)
class PerturbState:
    """What the viewer's mouse drag says (a copy of ``mujoco.MjvPerturb``'s fields): ``active``
    (``mjPERT_TRANSLATE`` / ``mjPERT_ROTATE`` bits), the dragged body ``select``, the grabbed
    point ``localpos`` in that body's frame, and where the mouse pulls it: ``refselpos``
    (world) and ``refquat``."""

    active: int
    select: int
    localpos: np.ndarray
    refselpos: np.ndarray
    refquat: np.ndarray

    @classmethod
    def of(cls, pert) -> PerturbState:
        return cls(
            int(pert.active),
            int(pert.select),
            np.array(pert.localpos),
            np.array(pert.refselpos),
            np.array(pert.refquat),
        )


class ViewerMouse:
    """The viewer's mouse perturbation on the tool or its handle as a spring force.

    ``perturb()`` gives the drag's latest :class:`PerturbState` (``None``: no window). The
    interactive human copies it from the viewer once a frame (~60 Hz, the rate mouse events
    arrive at), under the lock it holds anyway to draw: taking the viewer's lock at 200 Hz
    stalled the loop behind the render thread (measured: real-time factor 0.70 instead of
    ~1). Each 200 Hz sample recomputes the spring from the body's current pose. While a drag
    is active on the ``handle`` body or its parent (the tool), the push is
    ``stiffness_n_per_m * (refselpos - grabbed point)`` [N] and, for a rotation drag
    (Ctrl + left-drag), ``stiffness_nm_per_rad * rotvec(refquat * conj(body quat))`` [N·m],
    both in world axes and applied at the handle. 300 N/m: a 5 cm drag reaches the 15 N cap;
    with the hand's damping (40 N·s/m on the controller's 0.6 kg virtual mass) the
    hand-and-mouse loop stays overdamped (damping ratio ~1.5) even in take-over, where the
    stiffness is zero."""

    name = "viewer"
    needs_hand_damping = True

    def __init__(
        self,
        perturb: Callable[[], PerturbState | None],
        keys: Keys,
        rate_hz: float = 200.0,
        stiffness_n_per_m: float = 300.0,
        stiffness_nm_per_rad: float = 3.0,
    ):
        self.perturb = perturb
        self.keys = keys
        self.rate_hz = rate_hz
        self.stiffness_n_per_m = stiffness_n_per_m
        self.stiffness_nm_per_rad = stiffness_nm_per_rad
        self._bodies: tuple[int, ...] = ()

    def reset(self, physics) -> None:
        m = physics.model
        handle = m.body("handle").id
        self._bodies = (handle, int(m.body_parentid[handle]))

    def read(self, t_s: float, physics) -> tuple[np.ndarray, bool]:
        import mujoco

        held = self.keys.take_button()
        w = np.zeros(6)
        p = self.perturb()
        if p is None or not p.active or p.select not in self._bodies:
            return w, held
        d, sel = physics.data, p.select
        if p.active & int(mujoco.mjtPertBit.mjPERT_TRANSLATE):
            grabbed = d.xpos[sel] + d.xmat[sel].reshape(3, 3) @ p.localpos
            w[:3] = self.stiffness_n_per_m * (p.refselpos - grabbed)
        if p.active & int(mujoco.mjtPertBit.mjPERT_ROTATE):
            q_err, q_conj, rotvec = np.empty(4), np.empty(4), np.empty(3)
            mujoco.mju_negQuat(q_conj, d.xquat[sel])
            mujoco.mju_mulQuat(q_err, p.refquat, q_conj)
            mujoco.mju_quat2Vel(rotvec, q_err, 1.0)
            w[3:] = self.stiffness_nm_per_rad * rotvec
        return w, held

    def close(self) -> None:
        pass


class SpaceMouse:
    """A 3Dconnexion SpaceMouse: deflection in [-1, 1] per axis -> force ``max_force_n *
    deflection`` and torque ``max_torque_nm * deflection`` (world axes, after a deadband), read
    at 200 Hz (the authors' rate). Its left button (or Space) is the correction button.

    ``open_device`` opens the device (default: ``pyspacemouse.open``); a missing package, a
    missing HID library or no device is a ``RuntimeError`` that names the problem."""

    name = "spacemouse"
    needs_hand_damping = True

    def __init__(
        self,
        keys: Keys,
        max_force_n: float = 15.0,
        max_torque_nm: float = 1.5,
        deadband: float = 0.05,
        rate_hz: float = 200.0,
        open_device: Callable[[], object] | None = None,
        reports_per_read: int = 8,
    ):
        self.keys = keys
        self.max_force_n, self.max_torque_nm = max_force_n, max_torque_nm
        self.deadband = deadband
        self.rate_hz = rate_hz
        self.reports_per_read = reports_per_read
        self._device = (open_device or open_spacemouse)()
        self._was_down = False

    def reset(self, physics) -> None:
        self._was_down = False

    def read(self, t_s: float, physics) -> tuple[np.ndarray, bool]:
        # A non-blocking read consumes at most one HID report (translation, rotation and buttons
        # come in separate reports): drain several so the state is current at 200 Hz.
        state = None
        pressed_meanwhile = False
        for _ in range(self.reports_per_read):
            state = self._device.read()
            buttons = list(getattr(state, "buttons", []) or [])
            pressed_meanwhile |= bool(buttons and buttons[0])
        axes = np.array(
            [state.x, state.y, state.z, state.roll, state.pitch, state.yaw], dtype=float
        )
        axes = np.where(np.abs(axes) < self.deadband, 0.0, np.clip(axes, -1.0, 1.0))
        w = np.concatenate([self.max_force_n * axes[:3], self.max_torque_nm * axes[3:]])
        buttons = list(getattr(state, "buttons", []) or [])
        down = bool(buttons and buttons[0])
        # A tap between two reads still gives one pressed sample (the first sample of a press).
        held = down or (pressed_meanwhile and not self._was_down) or self.keys.take_button()
        self._was_down = down
        return w, bool(held)

    def close(self) -> None:
        close = getattr(self._device, "close", None)
        if close is not None:
            close()


def open_spacemouse():
    """``pyspacemouse.open()`` with errors that say what is missing."""
    try:
        import pyspacemouse
    except (ImportError, OSError) as e:
        raise RuntimeError(
            "--device spacemouse needs the pyspacemouse package (and the system hidapi library): "
            "pip install -e '.[spacemouse]' and, on Debian/Ubuntu, apt-get install "
            f"libhidapi-hidraw0 ({e})"
        ) from None
    try:
        return pyspacemouse.open()
    except (RuntimeError, OSError, AttributeError) as e:
        if "HID API" in str(e) or not isinstance(e, RuntimeError):
            raise RuntimeError(
                f"--device spacemouse: the system hidapi library is missing or cannot be loaded "
                f"({e}): on Debian/Ubuntu apt-get install libhidapi-hidraw0"
            ) from None
        raise RuntimeError(
            f"no SpaceMouse found ({e}): plug it in, and on Linux give your user read and write "
            "access to its /dev/hidraw* node (a udev rule for vendor 256f or 046d)"
        ) from None


def make_device(name: str, keys: Keys, session=None, caps: HumanConfig | None = None):
    """The device ``--device NAME`` names (:data:`DEVICES`), reading the viewer's ``keys``
    and, for the mouse, the viewer ``session``; a SpaceMouse's full deflection is the cap."""
    if name == "viewer":
        if session is None:
            raise ValueError("the viewer mouse needs the viewer window")
        return ViewerMouse(session.perturb_state, keys)
    if name == "keyboard":
        return Keyboard(keys)
    if name == "spacemouse":
        c = caps or HumanConfig()
        return SpaceMouse(keys, max_force_n=c.max_force_n, max_torque_nm=c.max_torque_nm)
    raise ValueError(f"unknown device {name!r}; valid: {', '.join(DEVICES)}")
