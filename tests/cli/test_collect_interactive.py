"""``crdagger collect --interactive`` (issue 17 item 1): a person corrects in the MuJoCo viewer.

Without a display: the clear error, and the collection loop with a scripted device (the same
code path as a person's, without the window). Under Xvfb (Debian's ``xvfb``; skipped only where
it is absent): the real viewer, a perturbation set through the viewer's own perturbation state,
the button pressed through the key callback, the stored correction checked, a screenshot."""

import os
import shutil
import struct
import subprocess
import time

import mujoco
import numpy as np
import pytest
from textutil import plain
from typer.testing import CliRunner

from crdagger import geometry
from crdagger.cli.main import app
from crdagger.data.export import correction_source
from crdagger.data.store import EpisodeStore
from crdagger.human.devices import KEY_DELETE, KEY_SPACE, ScriptedDevice, ViewerMouse
from crdagger.runtime.collect import CollectConfig, plan_cases
from crdagger.runtime.episode import RuntimeConfig, run_episode
from crdagger.runtime.interactive import collect_interactive
from crdagger.runtime.policies import PolicyFactory
from crdagger.sim.tasks import get_task

runner = CliRunner()


@pytest.fixture(scope="module")
def gear():
    return get_task("gear-insert")


def _cfg(mode="delta", episodes=2, duration_s=0.6):
    return CollectConfig(
        mode=mode,
        policy="degraded-expert",
        episodes=episodes,
        cases="test",
        runtime=RuntimeConfig(duration_s=duration_s),
    )


def test_interactive_without_a_display_names_display_and_xvfb(monkeypatch, tmp_path):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    out = tmp_path / "s.zarr"
    r = runner.invoke(
        app, ["collect", "--interactive", "--policy", "degraded-expert", "--out", str(out)]
    )
    assert r.exit_code == 2
    text = plain(r.output)
    assert "DISPLAY is not set" in text and "xvfb-run" in text
    assert not out.exists()


@pytest.mark.parametrize(
    "args, message",
    [
        (
            ["--device", "joystick"],
            "unknown --device 'joystick'; valid: viewer, keyboard, spacemouse",
        ),
        (["--mode", "expert"], "--interactive corrects in delta, takeover, offline mode"),
        (["--whole-episode", "1"], "--whole-episode is the simulated human's"),
    ],
)
def test_interactive_bad_options_are_clear_errors(args, message, tmp_path):
    r = runner.invoke(
        app,
        ["collect", "--interactive", "--policy", "degraded-expert", "--out", str(tmp_path / "s")]
        + args,
    )
    assert r.exit_code == 2 and message in plain(r.output)


def test_scripted_person_episodes_are_stored_as_person_corrections(gear, tmp_path):
    """The interactive loop without the window: Space at 0.2 s with a push is stored as a
    correction from that tick; an episode where Delete is pressed is not stored at all."""
    push = np.array([0.0, 4.0, 0.0, 0.0, 0.0, 0.0])
    episode = {"n": 0}

    def make_device(keys, session):
        assert session is None

        def script(t):
            if t == 0.0:
                episode["n"] += 1
            if episode["n"] == 2 and t >= 0.1:
                keys.on_key(KEY_DELETE)
            if abs(t - 0.2) < 1e-9:
                keys.on_key(KEY_SPACE)
            held = keys.take_button()
            return (push if held else np.zeros(6)), held

        return ScriptedDevice(script, rate_hz=200.0)

    path = tmp_path / "person.zarr"
    res = collect_interactive(gear, _cfg(episodes=3), path, make_device, viewer=False)
    assert res.discarded == 1 and len(res.ids) == 2
    store = EpisodeStore.open(path)
    assert len(store) == 2
    for i in store.episode_ids:
        meta = store.meta(i)
        assert meta.correction_mode == "delta"
        assert meta.extra["correction_source"] == "person"
        assert meta.extra["input_device"] == "scripted"
        # Real time: never faster than simulated time (paced every 16 ms).
        assert meta.wall_time_s >= 0.6 - 0.016
        b = store.read(i, "buttons")
        assert b["t"][0] == pytest.approx(0.2, abs=1e-12) and b["state"][0] == 1
        hw = store.read(i, "human_wrench")
        k = int(round(0.2 / 0.002))
        assert np.abs(hw["wrench"][k - 1]).max() == 0.0 and np.linalg.norm(hw["wrench"][k]) > 3.9
        assert correction_source(meta) == "person"  # what the LeRobot export writes per frame
    # Downstream commands read it unchanged: decompose labels the correction at its onset.
    r = runner.invoke(app, ["decompose", str(path), "--lookahead-ms", "28"])
    assert r.exit_code == 0, r.output
    store = EpisodeStore.open(path)
    for i in store.episode_ids:
        assert store.label_attrs(i)["onset_t"] == [pytest.approx(0.2, abs=1e-9)]


@pytest.mark.parametrize("mode", ["takeover", "offline"])
def test_takeover_and_offline_run_interactively(gear, mode, tmp_path):
    """Take-over: Space clears the plan and zeroes the stiffness, so the person's push moves
    the robot freely. Offline: the policy's failures are found without the window, then the
    person demonstrates from each failed case on the follow policy (pose_ref = where the
    person took the robot, the demo label)."""
    push = np.array([0.0, 6.0, 0.0, 0.0, 0.0, 0.0])

    def make_device(keys, session):
        def script(t):
            if abs(t - 0.1) < 1e-9:
                keys.on_key(KEY_SPACE)
            held = keys.take_button()
            return (push if held else np.zeros(6)), held

        return ScriptedDevice(script, rate_hz=200.0, needs_hand_damping=True)

    path = tmp_path / f"{mode}.zarr"
    res = collect_interactive(gear, _cfg(mode, episodes=1), path, make_device, viewer=False)
    store = EpisodeStore.open(path)
    meta = store.meta(res.ids[0])
    assert meta.correction_mode == mode and meta.extra["correction_source"] == "person"
    rob = store.read(res.ids[0], "robot")
    y = rob["pose_meas"][:, 1]
    assert y[-1] - y[int(0.1 / 0.002)] > 0.01  # centimetres, not the millimetres of delta mode
    if mode == "offline":
        assert meta.policy == "person" and res.summary.rollouts_observed >= 1
        np.testing.assert_allclose(rob["pose_ref"][1:, :3], rob["pose_meas"][:-1, :3], atol=1e-3)


def test_every_discarded_episode_leaves_no_store(gear, tmp_path):
    def make_device(keys, session):
        return ScriptedDevice(lambda t: (keys.on_key(KEY_DELETE), (np.zeros(6), False))[1])

    path = tmp_path / "none.zarr"
    with pytest.raises(RuntimeError, match="no episode kept"):
        collect_interactive(gear, _cfg(episodes=1, duration_s=0.3), path, make_device, viewer=False)
    assert not path.exists()


# -- under Xvfb ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def xvfb():
    """One virtual screen (Debian's xvfb) for this module's viewer tests; DISPLAY points at it.
    One per module: a viewer opened on a second server in the same process was seen to abort."""
    if shutil.which("Xvfb") is None:
        pytest.skip("Xvfb is missing (apt-get install xvfb; .ci/run installs it)")
    r, w = os.pipe()
    proc = subprocess.Popen(
        ["Xvfb", "-displayfd", str(w), "-screen", "0", "1280x800x24", "-nolisten", "tcp"],
        pass_fds=(w,),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    os.close(w)
    with os.fdopen(r) as f:
        display = f.readline().strip()
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("DISPLAY", f":{display}")
        yield f":{display}"
        import glfw

        # Let go of the X connection the viewer's GLFW opened before the server goes away
        # (Xlib exits the process on a lost connection).
        glfw.terminate()
    proc.terminate()
    proc.wait(timeout=10)


def _screenshot(path) -> np.ndarray:
    """The root window as (H, W, 3) uint8, through ``xwd`` (x11-apps) if present."""
    subprocess.run(["xwd", "-root", "-silent", "-out", str(path)], check=True, timeout=20)
    raw = path.read_bytes()
    # XWD: a big-endian header of 25 uint32 (size, ..., width [4], height [5], ...,
    # bits_per_pixel [11], bytes_per_line [12], ..., ncolors [19]), a colormap, then the rows.
    hdr = struct.unpack(">25I", raw[:100])
    width, height, bpp, bpl, ncolors = hdr[4], hdr[5], hdr[11], hdr[12], hdr[19]
    data = np.frombuffer(raw, np.uint8, count=height * bpl, offset=hdr[0] + 12 * ncolors)
    px = bpp // 8
    return data.reshape(height, bpl)[:, : width * px].reshape(height, width, px)[..., :3]


class _ScriptedPerson:
    """A person's hand on the mouse and Space bar, scripted: at ``t_grab`` a Ctrl+right-drag
    on the handle is set in the viewer's own perturbation state (``viewer.perturb``: select,
    active, refselpos, as the viewer's mouse handler sets them) 2 cm along +y of where it was
    grabbed; at ``t_press`` Space goes through the viewer's key callback; both end at
    ``t_release``. Reads go to the real :class:`ViewerMouse`."""

    def __init__(self, keys, session, shot_path=None):
        self.mouse = ViewerMouse(session.perturb_state, keys)
        self.keys, self.session = keys, session
        self.name, self.rate_hz, self.needs_hand_damping = "viewer", 200.0, True
        self.t_grab, self.t_press, self.t_release, self.t_shot = 0.3, 0.31, 1.0, 0.8
        self.shot_path, self.shot = shot_path, None
        self.episode = 0

    def reset(self, physics):
        self.mouse.reset(physics)
        self.episode += 1
        self._grabbed = self._pressed = self._released = False

    def read(self, t, physics):
        v = self.session.current()
        hid = physics.model.body("handle").id
        if self.episode == 2 and t >= 0.2:
            self.keys.on_key(KEY_DELETE)  # the second episode is discarded
        if self.episode == 1:
            if t >= self.t_grab and not self._grabbed:
                with v.lock():
                    p = v.perturb
                    p.select, p.active = hid, int(mujoco.mjtPertBit.mjPERT_TRANSLATE)
                    p.localpos[:] = 0.0
                    p.refselpos[:] = physics.data.xpos[hid] + [0.0, 0.02, 0.0]
                self._grabbed = True
            if t >= self.t_press and not self._pressed:
                self.session.key_callback(KEY_SPACE)
                self._pressed = True
            if t >= self.t_release and not self._released:
                with v.lock():
                    v.perturb.active = 0
                self.session.key_callback(KEY_SPACE)
                self._released = True
            blank = self.shot is None or self.shot.std() < 10
            if self.shot_path is not None and blank and self.t_shot <= t < 1.35:
                self.shot = _screenshot(self.shot_path)  # again while blank (a slow first frame)
        return self.mouse.read(t, physics)

    def close(self):
        pass


@pytest.mark.slow  # two real-time episodes in the viewer (10-40 s on a loaded 2-core machine)
@pytest.mark.skipif(shutil.which("xwd") is None, reason="xwd is missing (apt-get install x11-apps)")
def test_viewer_drag_and_space_under_xvfb_store_a_person_correction(gear, xvfb, tmp_path):
    persons = []

    def make_device(keys, session):
        persons.append(_ScriptedPerson(keys, session, tmp_path / "shot.xwd"))
        return persons[0]

    path = tmp_path / "viewer.zarr"
    res = collect_interactive(gear, _cfg(episodes=2, duration_s=1.4), path, make_device)
    person = persons[0]
    assert res.discarded == 1 and len(res.ids) == 1 and not res.closed
    store = EpisodeStore.open(path)
    assert len(store) == 1
    meta = store.meta(0)
    assert meta.extra["correction_source"] == "person" and meta.extra["input_device"] == "viewer"
    assert meta.wall_time_s >= 1.4 - 0.016  # paced: not faster than real time
    # The correction segment starts at the first device sample after the key press.
    b = store.read(0, "buttons")
    assert list(b["state"]) == [1, 0]
    assert 0.31 <= b["t"][0] <= 0.31 + 0.005 + 1e-9 and 1.0 <= b["t"][1] <= 1.0 + 0.005 + 1e-9
    rob = store.read(0, "robot")
    t = rob["t"]
    during = (t > 0.45) & (t < 1.0)
    # The handle sensor reads the person's push (wrist - contact = handle, TCP frame): the
    # drag along +y, with the hand's damping against the robot's own motion.
    handle = rob["wrench_wrist"] - rob["wrench_contact"]
    T = geometry.pose7_to_matrix(rob["pose_meas"])
    f_world = np.einsum("nij,nj->ni", T[:, :3, :3], handle[:, :3])
    assert f_world[during, 1].mean() > 2.0  # the drag's spring, ~300 N/m x the 2 cm left
    applied = store.read(0, "human_wrench")["wrench"]  # what was put on the handle
    np.testing.assert_allclose(handle[during, :3], applied[during, :3], atol=0.3)
    # ...and the robot moves compliantly with it: +y of the same episode without the person.
    cfg = _cfg(episodes=2, duration_s=1.4)
    case, seed = plan_cases(gear, cfg)[0]
    alone = run_episode(
        gear, case, PolicyFactory(gear, cfg.spec)(case, seed), seed=seed, config=cfg.runtime
    )
    p_alone = alone.streams["robot"]["pose_meas"]
    n = min(len(p_alone), len(t))
    dy = rob["pose_meas"][:n, 1] - p_alone[:n, 1]
    assert dy[during[:n]].max() > 0.001
    np.testing.assert_allclose(rob["pose_meas"][t[:n] < 0.3], p_alone[:n][t[:n] < 0.3], atol=1e-9)
    # The window was drawn, not blank: the scene and the overlay differ from the background.
    img = person.shot
    assert img is not None and img.std() > 10 and len(np.unique(img.reshape(-1, 3), axis=0)) > 50
    assert res.rtf


@pytest.mark.skipif(
    shutil.which("xdotool") is None, reason="xdotool is missing (apt-get install xdotool)"
)
def test_real_key_presses_reach_the_viewers_key_callback(gear, xvfb):
    """X key events typed into the viewer window (not a call of the callback): Space, two
    keypad nudges and Delete arrive as the button, a +x push and a discard."""
    from crdagger.human.devices import Keys
    from crdagger.human.interactive import ViewerSession

    keys = Keys(force_step_n=3.0)
    session = ViewerSession(keys)
    try:
        session.open(gear.make_physics(gear.test_case(0)))
        wid = ""
        for _ in range(50):  # the window appears a moment after launch_passive returns
            r = subprocess.run(
                ["xdotool", "search", "--name", "MuJoCo"], capture_output=True, text=True
            )
            wid = r.stdout.split()[0] if r.stdout.split() else ""
            if wid:
                break
            time.sleep(0.1)
        assert wid, "no viewer window found"
        subprocess.run(
            ["xdotool", "windowfocus", "--sync", wid, "key", "space", "KP_6", "KP_6", "Delete"],
            check=True,
            timeout=20,
        )
        for _ in range(100):  # the viewer's UI thread delivers them as it polls events
            if keys.discard:
                break
            session.handle.sync()
            time.sleep(0.05)
        assert keys.discard and keys.take_button() is True
        np.testing.assert_allclose(keys.nudge(), [6.0, 0, 0, 0, 0, 0])
    finally:
        session.shutdown()


@pytest.mark.slow  # its own process: imports, a viewer and an 8 s episode ended by Enter (~20-60 s)
@pytest.mark.skipif(
    shutil.which("xdotool") is None, reason="xdotool is missing (apt-get install xdotool)"
)
def test_cli_interactive_keyboard_episode_with_real_keys(xvfb, tmp_path):
    """The command itself, as a person runs it: `crdagger collect --interactive --device
    keyboard` in its own process; Space, three keypad +x nudges, then Enter typed into the
    window. One episode is stored as a person's keyboard correction; the process exits 0."""
    import json
    import sys
    import threading

    out = tmp_path / "kb.zarr"
    env = {**os.environ, "DISPLAY": xvfb, "CRDAGGER_HOME": str(tmp_path / "home")}
    cmd = [sys.executable, "-m", "crdagger.cli.main"]
    cmd += ["collect", "--interactive", "--device", "keyboard", "--policy", "degraded-expert"]
    cmd += ["--episodes", "1", "--cases", "test", "--out", str(out), "--no-track", "--json"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def person():
        for _ in range(300):
            r = subprocess.run(
                ["xdotool", "search", "--name", "MuJoCo"], capture_output=True, text=True, env=env
            )
            if r.stdout.split():
                break
            time.sleep(0.1)
        else:
            return
        wid = r.stdout.split()[0]
        time.sleep(1.0)
        typed = ["key", "space", "KP_6", "KP_6", "KP_6"]
        subprocess.run(["xdotool", "windowfocus", "--sync", wid, *typed], env=env, timeout=20)
        time.sleep(1.0)
        subprocess.run(
            ["xdotool", "windowfocus", "--sync", wid, "key", "Return"], env=env, timeout=20
        )

    typist = threading.Thread(target=person, daemon=True)
    typist.start()
    stdout, stderr = proc.communicate(timeout=120)
    typist.join(timeout=10)
    assert proc.returncode == 0, stderr
    payload = json.loads(stdout)
    assert payload["episodes"] == 1 and payload["device"] == "keyboard"
    assert payload["correction_source"] == "person" and payload["discarded"] == 0
    assert payload["corrections_per_episode"] == [1]
    store = EpisodeStore.open(out)
    meta = store.meta(0)
    assert meta.extra["correction_source"] == "person" and meta.extra["input_device"] == "keyboard"
    assert meta.stage_results and store.duration_s(0) < 7.0  # Enter ended it before the 8 s timeout
    hw = store.read(0, "human_wrench")["wrench"]
    assert np.linalg.norm(hw[:, :3], axis=1).max() > 5.0  # the 9 N of nudges, less the damping
