"""A person in the loop: the MuJoCo viewer as the correction interface.

:class:`InteractiveHuman` is a ``Human`` (:class:`crdagger.runtime.episode.Human`) like the
simulated one, so an interactive episode runs through the same 500 Hz loop and is recorded
field for field like a simulated one. It wraps a :class:`~crdagger.human.devices.DeviceHuman`
(the person's push through a device, capped like the simulated human's) and, inside its
``act``, every 8 ticks (16 ms, ~60 Hz):

- paces the loop to wall-clock real time (it sleeps until the wall clock has caught up with
  simulated time: a person cannot react faster than real time, so the loop must not run
  faster; when the machine is too slow it runs slower, the real-time factor on screen says
  so, and the lag is not made up later by a burst faster than real time);
- draws the overlay: the base policy's current plan as a ghost trajectory (the policy stack's
  latest plan, ``base_log``; for a scripted policy, its reference pose), the residual's offset
  when one runs (an arrow from the TCP, 10x, and its numbers), stage progress (latched for
  display only), the correction state and the real-time factor;
- syncs the viewer (:class:`ViewerSession`), restoring ``xfrc_applied`` afterwards: the passive
  viewer's ``sync`` clears every body's applied force and applies its own perturbation force
  to whatever body is dragged, which would let the mouse push a book or a gear directly.

:class:`PersonPolicy` wraps the policy so the person can end an episode (Enter) or discard it
(Delete); :class:`FollowPolicy` is what runs while a person demonstrates from a failed case
(offline mode): its reference is the measured pose, so the handle push moves the robot freely
and ``pose_ref`` records the demonstration (the label the base policy learns demos from).
"""

from __future__ import annotations

import threading
import time

import numpy as np

from crdagger.human.corrector import HumanConfig
from crdagger.human.devices import DeviceHuman, InputDevice, Keys, PerturbState
from crdagger.sim.tasks.base import Policy

SYNC_EVERY_TICKS = 8
"""Viewer sync and pacing period in 2 ms control ticks (16 ms: ~60 Hz)."""
MAX_CATCH_UP_S = 0.016
"""At most one frame of lag is made up by running faster than real time."""
GHOST_RGBA = (0.2, 0.9, 1.0, 0.6)
RESIDUAL_ARROW_GAIN = 10.0
"""The residual's position offset is drawn this many times longer than it is (mm -> cm)."""


def display_error() -> str | None:
    """Why no viewer window can open here (``None`` if one can)."""
    import os
    import sys

    if sys.platform.startswith("linux") and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    ):
        return (
            "--interactive opens the MuJoCo viewer and needs a display: DISPLAY is not set "
            "(on a machine without a screen run it under a virtual one, e.g. "
            "xvfb-run -a crdagger collect --interactive ..., from Debian's xvfb package)"
        )
    return None


class ViewerSession:
    """The viewer window of an interactive collection (``mujoco.viewer.launch_passive``).

    Each case compiles its own model, so the window is reopened for every episode
    (:meth:`open`), keeping the camera where the person left it."""

    def __init__(self, keys: Keys):
        self.keys = keys
        self.key_callback = keys.on_key
        """What the viewer calls with each pressed key's GLFW code."""
        self.handle = None
        self._physics = None
        self._camera: tuple | None = None
        self._texts: list | None = None
        self._stop = False
        self._window_threads: set[threading.Thread] = set()
        self._perturb: PerturbState | None = None
        self._texts_cv = threading.Condition()
        self._text_thread = threading.Thread(target=self._push_texts, daemon=True)
        self._text_thread.start()

    def show_texts(self, texts: list) -> None:
        """Overlay ``texts`` (``Handle.set_texts`` rows) soon, without waiting: the viewer's
        ``set_texts`` blocks until its render thread has drawn a frame (measured: ~30-80 ms on
        a software renderer), which would stall the 500 Hz loop, so a thread hands them over."""
        with self._texts_cv:
            self._texts = texts
            self._texts_cv.notify()

    def _push_texts(self) -> None:
        while True:
            with self._texts_cv:
                while self._texts is None and not self._stop:
                    self._texts_cv.wait()
                if self._stop:
                    return
                texts, self._texts, handle = self._texts, None, self.handle
            if handle is not None and handle.is_running():
                handle.set_texts(texts)

    def open(self, physics) -> None:
        import mujoco
        import mujoco.viewer

        if self.handle is not None and self._physics is physics and self.handle.is_running():
            return
        self.close()
        # Visual settings only (physics never reads them): no shadow map, no multisampling.
        # On a software renderer (Xvfb, llvmpipe) a frame with shadows takes ~50 ms of CPU
        # that the 500 Hz loop needs (DESIGN.md §8).
        physics.model.vis.quality.shadowsize = 0
        physics.model.vis.quality.offsamples = 0
        before = set(threading.enumerate())
        self.handle = mujoco.viewer.launch_passive(
            physics.model,
            physics.data,
            key_callback=self.key_callback,
            show_left_ui=False,
            show_right_ui=False,
        )
        self._physics = physics
        self._perturb = None
        # The viewer's window thread: joined on close, so no window outlives its session (a
        # window torn down at interpreter exit was seen to crash the process).
        self._window_threads = set(threading.enumerate()) - before - {self._text_thread}
        cam = self.handle.cam
        if self._camera is None:
            cam.lookat[:] = physics.robot.tcp_pose()[:3, 3] - [0.0, 0.0, 0.03]
            cam.distance, cam.azimuth, cam.elevation = 0.35, 135.0, -20.0
        else:
            cam.lookat[:], cam.distance, cam.azimuth, cam.elevation = self._camera

    @property
    def running(self) -> bool:
        return self.handle is not None and self.handle.is_running()

    def remember_perturb(self, pert) -> None:
        """Copy the viewer's ``perturb`` (under its lock) for :meth:`perturb_state`."""
        self._perturb = PerturbState.of(pert)

    def perturb_state(self):
        """The mouse drag as of the last frame (:class:`~crdagger.human.devices.PerturbState`;
        ``None`` without a window)."""
        return self._perturb if self.running else None

    def current(self):
        """The open viewer handle (``None`` when closed): what the viewer mouse reads."""
        return self.handle if self.running else None

    def close(self) -> None:
        """Close the window (the next :meth:`open` reopens one)."""
        with self._texts_cv:
            self._texts = None
        if self.handle is not None:
            c = self.handle.cam
            self._camera = (c.lookat.copy(), c.distance, c.azimuth, c.elevation)
            self.handle.close()
            for th in self._window_threads:
                th.join(timeout=5.0)
        self.handle = None
        self._physics = None

    def shutdown(self) -> None:
        """Close the window and stop the overlay thread (the end of a collection)."""
        self.close()
        with self._texts_cv:
            self._stop = True
            self._texts_cv.notify()
        self._text_thread.join(timeout=5.0)


class PersonPolicy(Policy):
    """The running policy, done early when the person ends (Enter) or discards (Delete) the
    episode or closes the window; everything else is the wrapped policy's."""

    def __init__(self, policy: Policy, keys: Keys, session: ViewerSession | None = None):
        self.policy, self.keys, self.session = policy, keys, session

    @property
    def done(self) -> bool:  # type: ignore[override]
        closed = self.session is not None and not self.session.running
        return bool(self.policy.done or self.keys.end or self.keys.discard or closed)

    def reset(self, physics) -> None:
        self.policy.reset(physics)

    def act(self, t_s, physics, obs):
        return self.policy.act(t_s, physics, obs)

    def clear_commands(self) -> None:
        self.policy.clear_commands()

    def resume(self, t_s: float) -> None:
        self.policy.resume(t_s)

    def streams(self):
        return self.policy.streams()


class FollowPolicy(Policy):
    """Offline demonstrations by a person: the reference is the measured TCP pose, so the
    admittance spring never pulls back and the person's push (with the hand's damping) moves
    the robot; no target wrench. It never ends by itself (Enter ends the demonstration)."""

    def act(self, t_s, physics, obs):
        return physics.robot.tcp_pose(), None


class InteractiveHuman:
    """A person at a device, shown the scene in the viewer (see the module docstring).

    Args:
        device: the person's input device.
        keys: the viewer's keys (button, end, discard), reset at each episode's start.
        session: the viewer window (opened on each episode's physics in :meth:`reset`);
            ``None`` runs the same loop without a window (a scripted device, in tests).
        caps: the task's demonstrator settings (safety cap and the hand's damping).
        mode: ``delta`` or ``takeover`` (what the runtime sees; offline demos run ``delta`` on a
            :class:`FollowPolicy`).
        task: for stage progress on screen.
        policy: the running policy, read for the ghost plan and the residual's offset.
        label: the header line (e.g. ``episode 2/5 | delta``).
        realtime: pace to the wall clock (off only for tests that check the overlay fast).
    """

    def __init__(
        self,
        device: InputDevice,
        keys: Keys,
        session: ViewerSession | None = None,
        caps: HumanConfig | None = None,
        mode: str = "delta",
        task=None,
        policy=None,
        label: str = "",
        realtime: bool = True,
    ):
        self.inner = DeviceHuman(device, caps, mode=mode)
        self.keys = keys
        self.session = session
        self.task = task
        self.policy = policy
        self.label = label
        self.realtime = realtime
        self.rtf_samples: list[float] = []
        """Real-time factor (simulated / wall seconds) per ~0.5 s window of the episode."""
        self._history = None

    @property
    def mode(self) -> str:
        return self.inner.mode

    @property
    def corrections(self) -> list[dict]:
        return self.inner.corrections

    def reset(self, physics) -> None:
        self.keys.reset()
        if self.session is not None:
            self.session.open(physics)
        self.inner.reset(physics)
        self._history = self.task.new_history() if self.task is not None else None
        self._tick = 0
        self._wall0 = time.perf_counter()
        self._rtf_t, self._rtf_wall = 0.0, self._wall0
        self._rtf = float("nan")
        self.rtf_samples = []

    def observe_reference(self, T_ref: np.ndarray) -> None:
        self.inner.observe_reference(T_ref)

    def act(self, t_s: float, physics) -> tuple[np.ndarray, bool]:
        out = self.inner.act(t_s, physics)
        if self._tick % SYNC_EVERY_TICKS == 0:
            self._frame(t_s, physics)
        self._tick += 1
        return out

    @property
    def rtf(self) -> float:
        """The latest real-time factor (NaN before the first 0.5 s)."""
        return self._rtf

    def _frame(self, t_s: float, physics) -> None:
        if self.realtime:
            lag = (time.perf_counter() - self._wall0) - t_s
            if lag < 0:
                time.sleep(-lag)
            elif lag > MAX_CATCH_UP_S:
                # Behind (a base re-plan, a slow machine): forget the debt rather than run
                # faster than real time to repay it — a person would see the robot jump ahead.
                self._wall0 += lag - MAX_CATCH_UP_S
        now = time.perf_counter()
        if t_s - self._rtf_t >= 0.5:
            self._rtf = (t_s - self._rtf_t) / max(now - self._rtf_wall, 1e-9)
            self.rtf_samples.append(self._rtf)
            self._rtf_t, self._rtf_wall = t_s, now
        if self._history is not None:
            self.task.update_history(physics, self._history)
        v = self.session.current() if self.session is not None else None
        if v is None:
            return
        self._draw(v, t_s, physics)
        saved = physics.data.xfrc_applied.copy()
        v.sync()
        physics.data.xfrc_applied[:] = saved

    def _draw(self, v, t_s: float, physics) -> None:
        import mujoco

        robot = physics.robot
        p_tcp = robot.tcp_pose()[:3, 3]
        ghost = self._ghost_positions()
        residual = self._residual_offset()
        with v.lock():
            self.session.remember_perturb(v.perturb)
            scn = v.user_scn
            scn.ngeom = 0
            # The plan as a tube through its poses, with a bead every 4th (every 0.4 s).
            ghost = ghost[: (scn.maxgeom - 4) // 2]
            for j, p in enumerate(ghost):
                if j % 4 == 0:
                    _add_geom(scn, mujoco.mjtGeom.mjGEOM_SPHERE, [0.003, 0, 0], p, GHOST_RGBA)
                if j + 1 < len(ghost):
                    g = scn.geoms[scn.ngeom]
                    _add_geom(scn, mujoco.mjtGeom.mjGEOM_CAPSULE, [0.0015, 0, 0], p, GHOST_RGBA)
                    mujoco.mjv_connector(g, mujoco.mjtGeom.mjGEOM_CAPSULE, 0.0015, p, ghost[j + 1])
            if residual is not None and scn.ngeom < scn.maxgeom:
                tip = p_tcp + RESIDUAL_ARROW_GAIN * residual[0]
                g = scn.geoms[scn.ngeom]
                mujoco.mjv_initGeom(
                    g, mujoco.mjtGeom.mjGEOM_ARROW, np.zeros(3), np.zeros(3), np.eye(3).ravel(),
                    np.array((1.0, 0.5, 0.0, 0.9), dtype=np.float32),
                )  # fmt: skip
                mujoco.mjv_connector(g, mujoco.mjtGeom.mjGEOM_ARROW, 0.003, p_tcp, tip)
                scn.ngeom += 1
            if self.inner.pressed and scn.ngeom < scn.maxgeom:
                _add_geom(
                    scn, mujoco.mjtGeom.mjGEOM_SPHERE, [0.012, 0, 0], p_tcp, (1.0, 0.2, 0.2, 0.3)
                )
        left, right = self._texts(t_s, residual)
        self.session.show_texts(
            [
                (
                    mujoco.mjtFontScale.mjFONTSCALE_150,
                    mujoco.mjtGridPos.mjGRID_TOPLEFT,
                    left,
                    right,
                ),
                (
                    mujoco.mjtFontScale.mjFONTSCALE_100,
                    mujoco.mjtGridPos.mjGRID_BOTTOMLEFT,
                    "keys",
                    "Space button | Enter end | Delete discard | Ctrl+right-drag the handle",
                ),
            ]
        )

    def _texts(self, t_s: float, residual) -> tuple[str, str]:
        rows: list[tuple[str, str]] = []
        if self.label:
            rows.append(("episode", self.label))
        rows.append(("time", f"{t_s:5.1f} s"))
        rtf = self._rtf
        rows.append(("real time", "-" if rtf != rtf else f"{rtf:.2f}x"))
        state = "CORRECTING" if self.inner.pressed else "watching"
        rows.append(("button", f"{state} ({len(self.inner.corrections)} so far)"))
        f = self.inner.sample
        rows.append(("push", f"{np.linalg.norm(f[:3]):4.1f} N  {np.linalg.norm(f[3:]):4.2f} Nm"))
        if residual is not None:
            dp, fw = residual
            rows.append(
                ("residual", f"{1000 * np.linalg.norm(dp):4.1f} mm  {np.linalg.norm(fw):4.1f} N")
            )
        if self._history is not None:
            reached = self._history.reached
            rows.append(
                ("stages", " ".join(("[x] " if reached[s] else "[ ] ") + s for s in reached))
            )
        return "\n".join(r[0] for r in rows), "\n".join(r[1] for r in rows)

    def _ghost_positions(self) -> np.ndarray:
        """The base's current plan (positions, world), or the reference pose for a policy
        without one."""
        log = getattr(self.policy, "base_log", None)
        if log:
            return np.asarray(log[-1][2])[:, :3, 3]
        T_ref = self.inner.T_ref
        return np.zeros((0, 3)) if T_ref is None else T_ref[None, :3, 3]

    def _residual_offset(self):
        """``(position offset (3,) world [m], target wrench (6,))`` of the residual's latest
        output, first frame; ``None`` without a residual."""
        log = getattr(self.policy, "residual_log", None)
        if not log:
            return None
        action = np.asarray(log[-1][1])[0]  # (9 pose9 delta in the TCP frame + 6 wrench)
        T_ref = self.inner.T_ref
        R = T_ref[:3, :3] if T_ref is not None else np.eye(3)
        return R @ action[:3], action[9:15]


def _add_geom(scn, kind, size, pos, rgba) -> None:
    import mujoco

    mujoco.mjv_initGeom(
        scn.geoms[scn.ngeom],
        kind,
        np.asarray(size, dtype=float),
        np.asarray(pos, dtype=float),
        np.eye(3).ravel(),
        np.asarray(rgba, dtype=np.float32),
    )
    scn.ngeom += 1
