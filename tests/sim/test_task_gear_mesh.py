"""The meshing gear (``gear-insert``): the teeth's slide-in window in MuJoCo's own collision,
the ``meshed`` stage on hand-made states, the expert's turn, the position-only stall on the
teeth, the human's turn of the handle about tool z, and the un-meshed variant's records."""

from __future__ import annotations

import json
import math

import mujoco
import numpy as np
import pytest
from textutil import plain
from typer.testing import CliRunner

from crdagger.cli.main import app
from crdagger.human.corrector import SimulatedHuman
from crdagger.human.cues import cue_for
from crdagger.runtime import run_episode
from crdagger.sim.tasks import _script, get_task
from crdagger.sim.tasks.gear_insert import AXIS_HEIGHT, GearInsertTask
from crdagger.sim.tasks.gear_mesh import (
    BACKLASH,
    CIRCULAR_PITCH,
    MESHED_DZ,
    PITCH_ANGLE,
    PITCH_RADIUS,
    TOUCH_DZ,
    GearMeshTask,
    tooth_offset_m,
)


@pytest.fixture(scope="module")
def task():
    return GearMeshTask()


def _place(task, ph, offset_m: float, dz: float, xy=(0.0, 0.0)):
    """Put the gear (TCP) at ``dz`` from the axis tip, its centre at ``xy`` from the axis, turned
    so its tooth offset from the neighbour's gaps is ``offset_m`` on the pitch circle."""
    phase = ph.case.neighbour_phase_rad
    yaw = -phase + (offset_m - xy[1]) / PITCH_RADIUS
    tip = task.axis_tip(ph)
    ph.robot.reset(_script.pose(tip + np.array([xy[0], xy[1], dz]), _script.rot_z(yaw)))
    mujoco.mj_forward(ph.model, ph.data)


def _tooth_contacts(ph):
    """``(deepest penetration [m], torque about world z at the axis [N·m])`` of the
    tooth-on-tooth contacts (the force on the inserted gear)."""
    m, d = ph.model, ph.data
    name = lambda g: mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or ""  # noqa: E731
    axis = d.xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "axis")]
    pen, tz, f6 = 0.0, 0.0, np.zeros(6)
    for i in range(d.ncon):
        c = d.contact[i]
        n1, n2 = name(c.geom1), name(c.geom2)
        if not (n1.startswith(("tooth", "ntooth")) and n2.startswith(("tooth", "ntooth"))):
            continue
        pen = max(pen, -float(c.dist))
        mujoco.mj_contactForce(m, d, i, f6)
        f = c.frame.reshape(3, 3).T @ f6[:3]  # world force on geom2
        if n1.startswith("tooth"):
            f = -f
        r = c.pos - axis
        tz += r[0] * f[1] - r[1] * f[0]
    return pen, tz


DOWN = MESHED_DZ - 0.0002


@pytest.fixture(scope="module")
def physics(task):
    ph = task.make_physics(task.test_case(0))
    task.reset(ph, np.random.default_rng(0))
    return ph


def test_tooth_offset_is_periodic_in_the_pitch_and_counts_the_sideways_shift():
    assert tooth_offset_m(-0.03, np.zeros(2), 0.03) == pytest.approx(0.0, abs=1e-12)
    assert tooth_offset_m(-0.03 + PITCH_ANGLE, np.zeros(2), 0.03) == pytest.approx(0.0, abs=1e-12)
    assert tooth_offset_m(0.01, np.zeros(2), 0.0) == pytest.approx(0.01 * PITCH_RADIUS)
    assert tooth_offset_m(0.0, np.array([0.0, 2e-4]), 0.0) == pytest.approx(2e-4)
    # Wrapped to half a pitch either way.
    o = tooth_offset_m(0.6 * PITCH_ANGLE, np.zeros(2), 0.0)
    assert o == pytest.approx(-0.4 * CIRCULAR_PITCH)


def test_teeth_fit_the_gaps_only_within_the_backlash(task, physics):
    # Down among the neighbour's teeth, MuJoCo's own collision: no tooth overlaps while the
    # offset is within ±BACKLASH/2; past it the teeth would have to interpenetrate.
    for off in (0.0, 0.5 * BACKLASH / 2, 0.9 * BACKLASH / 2, -0.9 * BACKLASH / 2):
        _place(task, physics, off, MESHED_DZ)
        assert _tooth_contacts(physics)[0] == 0.0, off
    for off in (0.00015, 0.0003, 0.001, -0.0003):
        _place(task, physics, off, MESHED_DZ)
        assert _tooth_contacts(physics)[0] > 3e-5, off
    # Above the neighbour's tops the gear turns freely.
    for off in (0.0, 0.001, -0.0015):
        _place(task, physics, off, TOUCH_DZ + 0.0003)
        assert _tooth_contacts(physics)[0] == 0.0


def test_on_the_tops_only_the_chamfer_gives_a_torque_and_it_turns_toward_the_gap(task, physics):
    # 50 µm into the 0.1 mm chamfer: 0.2 mm off a gap the contact turns the gear back
    # (offset > 0 is undone by a negative turn); 1 mm off, on the flat top, the press gives no
    # torque about z at all (the wrist cannot tell which way to turn).
    _place(task, physics, 0.0002, TOUCH_DZ - 0.00005)
    pen, tz = _tooth_contacts(physics)
    assert pen > 0 and tz < -1e-4
    _place(task, physics, -0.0002, TOUCH_DZ - 0.00005)
    assert _tooth_contacts(physics)[1] > 1e-4
    _place(task, physics, 0.001, TOUCH_DZ - 0.00002)
    pen, tz = _tooth_contacts(physics)
    assert pen > 0 and abs(tz) < 1e-5


def test_meshed_stage_on_hand_made_states(task, physics):
    # Teeth 1.7 mm into the gaps (0.2 mm past the predicate's 1.5 mm), centred: meshed, not
    # seated.
    _place(task, physics, 0.0, DOWN)
    assert task.is_meshed(physics) and not task.is_seated(physics)
    # The stages latch in order over an episode's states: over the tip, down the axis, meshed.
    h = task.new_history()
    for off, dz in ((0.0, 0.002), (0.0, -0.003), (0.0, DOWN)):
        _place(task, physics, off, dz)
        task.update_history(physics, h)
    assert task.stage_results(physics, h) == {
        "aligned_over_axis": True,
        "started_on_axis": True,
        "meshed": True,
        "fully_seated": False,
    }
    # Seated (on the board) with the teeth in the gaps: all four.
    _place(task, physics, 0.0, -AXIS_HEIGHT)
    task.update_history(physics, h)
    assert task.stage_results(physics, h)["fully_seated"] and task.is_seated(physics)
    # On the neighbour's tops: on the axis, not meshed.
    _place(task, physics, 0.001, TOUCH_DZ)
    assert not task.is_meshed(physics)
    # Down at the depth but a tooth on a tooth (an impossible, tunnelled state): not meshed,
    # not seated.
    for dz in (DOWN, -AXIS_HEIGHT):
        _place(task, physics, CIRCULAR_PITCH / 2, dz)
        assert not task.is_meshed(physics) and not task.is_seated(physics)
    # Beside the axis at that depth: not meshed.
    _place(task, physics, 0.0, DOWN, xy=(0.002, 0.0))
    assert not task.is_meshed(physics)


def test_expert_turns_into_the_mesh_and_seats_with_sane_physics(task):
    # Case 3: the phase is 1.5 mm off on the pitch circle (half a pitch is 1.57 mm).
    for i in (3, 12):
        case = task.test_case(i)
        ph = task.make_physics(case)
        rec = run_episode(
            task, case, task.expert(case, np.random.default_rng(i)), seed=i, physics=ph
        )
        m = rec.meta
        assert m["success"], m["stage_results"]
        assert m["health"]["finite"] and m["health"]["warnings"] == {}
        assert m["health"]["max_penetration_m"] < 5e-4
        # It turned about the tool z axis: the gear ends within the window of a gap.
        assert abs(task.tooth_offset_m(ph)) < BACKLASH
        q = rec.streams["robot"]["pose_meas"][-1, 3:]
        assert abs(2 * math.atan2(q[3], q[0])) > 0.2 * abs(case.neighbour_phase_rad) or (
            abs(tooth_offset_m(0.0, np.zeros(2), case.neighbour_phase_rad)) < BACKLASH
        )


def _stand_in(task, case, seed=0):
    return task.expert(case, np.random.default_rng(seed), source="observed", use_force=False)


def test_position_only_stand_in_stalls_on_the_teeth(task):
    # Case 1: the stand-in gets the bore onto the axis (its bias is small), 0.08 mm off a gap
    # in phase but 0.3 mm off sideways in the bore's play: it lands on the teeth and presses.
    case = task.test_case(1)
    ph = task.make_physics(case)
    rec = run_episode(task, case, _stand_in(task, case), seed=0, physics=ph)
    s = rec.meta["stage_results"]
    assert s["started_on_axis"] and not s["meshed"] and not rec.meta["success"]
    _, dz = task._errors(ph)
    assert abs(dz - TOUCH_DZ) < 5e-4  # on the neighbour's tops
    w = rec.streams["robot"]["wrench_contact"][-200:]
    assert w[:, 2].mean() > 3.0  # pressing there
    assert rec.meta["health"]["max_penetration_m"] < 5e-4  # not tunnelling through the teeth


def test_a_human_torque_about_tool_z_turns_the_tool_through_the_admittance(task):
    # The robot holds still; a handle torque of 2 N·m about z turns it to tau / K_rot (the
    # controller's 70 N·m/rad): the tool-z rotation is free to the human.
    class Twist:  # the runtime's Human protocol, a constant torque after 0.1 s
        mode = "delta"

        def reset(self, physics):
            self.corrections = []

        def observe_reference(self, T_ref):
            pass

        def act(self, t_s, physics):
            return np.array([0.0, 0.0, 0.0, 0.0, 0.0, 2.0 if t_s > 0.1 else 0.0]), True

    class Hold:
        done = False

        def reset(self, physics):
            self.T = physics.robot.tcp_pose().copy()

        def act(self, t_s, physics, obs):
            self.done = t_s > 1.5
            return self.T, np.zeros(6)

        def clear_commands(self):
            pass

        def resume(self, t_s):
            pass

        def streams(self):
            return {}

    case = task.test_case(0)
    rec = run_episode(task, case, Hold(), seed=0, human=Twist(), mode="delta")
    q = rec.streams["robot"]["pose_meas"][-1, 3:]
    assert 2 * math.atan2(q[3], q[0]) == pytest.approx(2.0 / 70.0, rel=0.1)


def test_the_simulated_human_turns_a_stalled_gear_into_the_mesh(task):
    case = task.test_case(1)
    cue = cue_for(task)
    human = SimulatedHuman(cue, cue.human, mode="delta", seed=1)
    rec = run_episode(task, case, _stand_in(task, case), seed=0, human=human, mode="delta")
    assert rec.meta["success"], rec.meta["stage_results"]
    hw = rec.streams["human_wrench"]["wrench"]
    assert np.abs(hw[:, 5]).max() > 0.5  # it twisted the handle about z
    assert rec.meta["health"]["max_penetration_m"] < 5e-4


def test_cases_vary_the_phase_and_keep_the_un_meshed_placements(task):
    mesh, old = task.test_cases(), GearInsertTask().test_cases()
    phases = [c.neighbour_phase_rad for c in mesh]
    assert min(phases) >= 0.0 and max(phases) < PITCH_ANGLE and len(set(phases)) == len(phases)
    for a, b in zip(mesh, old, strict=True):
        assert (a.seed, a.board_xy, a.start_offset_m) == (b.seed, b.board_xy, b.start_offset_m)
    with pytest.raises(ValueError, match="gear-insert-nomesh"):
        task.case_from_json(old[0].to_json())


# -- the two variants' records -------------------------------------------------------------


def _strip_revision(path, key_path):
    """Make a record look written before task revisions existed."""
    doc = json.loads(path.read_text())
    d = doc
    for k in key_path:
        d = d[k]
    del d["task_revision"]
    path.write_text(json.dumps(doc))


def test_an_old_gear_store_reads_as_the_un_meshed_variant(tmp_path):
    import dataclasses

    from crdagger.data.store import EpisodeStore
    from crdagger.runtime.collect import CollectConfig, collect

    # A store as written before meshing: task "gear-insert", no revision, episodes of the
    # un-meshed physics whose metadata say "gear-insert".
    nomesh = get_task("gear-insert-nomesh")
    recs = []
    collect(
        nomesh,
        CollectConfig(mode="expert", episodes=1, seed=0),
        on_episode=lambda i, r: recs.append(r),
    )
    old = EpisodeStore.create(tmp_path / "old.zarr", task="gear-insert")
    ep = recs[0].to_episode()
    ep = dataclasses.replace(ep, meta=dataclasses.replace(ep.meta, task="gear-insert"))
    with old.writer() as w:
        w.append(ep)
    _strip_revision(tmp_path / "old.zarr" / "zarr.json", ["attributes"])
    s = EpisodeStore.open(tmp_path / "old.zarr")
    assert s.task == "gear-insert-nomesh" and s.meta(s.episode_ids[0]).task == "gear-insert-nomesh"
    # Training the meshing gear on it is refused, naming the variant it holds.
    r = CliRunner().invoke(
        app,
        ["train", "--method", "base", "--task", "gear-insert", "--data", str(tmp_path / "old.zarr")]
        + ["--max-steps", "2", "--out", str(tmp_path / "m"), "--no-track"],
    )
    assert r.exit_code == 2, r.output
    assert "gear-insert-nomesh" in " ".join(plain(r.output).split())
    # A store written now says which variant it holds.
    assert EpisodeStore.create(tmp_path / "new.zarr", task="gear-insert").task == "gear-insert"
    assert EpisodeStore.create(tmp_path / "n2.zarr", task="gear-insert-nomesh").task == (
        "gear-insert-nomesh"
    )


def _old_checkpoint(tmp_path):
    from rollouts import tiny_stack_models

    from crdagger.policies.checkpoint import save_policy

    nomesh = get_task("gear-insert-nomesh")
    base, _ = tiny_stack_models(nomesh)
    d = save_policy(
        tmp_path / "old-base",
        base,
        kind="diffusion",
        model_config=base.config,
        task="gear-insert",
        obs_spec={
            "fields": [list(f) for f in nomesh.obs_fields],
            "width": nomesh.obs_dim,
            "n_steps": 2,
            "rate_hz": 10.0,
        },
        action_spec={"fields": [["tcp_pose9", 9]], "width": 9, "horizon": 32, "dt_s": 0.1},
        method="base",
        seed=0,
    )
    _strip_revision(d / "config.json", [])
    return d


@pytest.mark.slow
def test_an_old_gear_checkpoint_evaluates_on_the_un_meshed_variant_and_is_refused_on_the_meshing_one(
    tmp_path,
):
    from crdagger.policies.checkpoint import read_checkpoint

    d = _old_checkpoint(tmp_path)
    assert read_checkpoint(d).task == "gear-insert-nomesh"
    runner = CliRunner()
    args = ["eval", "--policy", str(d), "--episodes", "1", "--workers", "1", "--no-track"]
    r = runner.invoke(
        app, [*args, "--task", "gear-insert-nomesh", "--out", str(tmp_path / "ev.zarr")]
    )
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, [*args, "--task", "gear-insert", "--out", str(tmp_path / "ev2.zarr")])
    assert r.exit_code == 2, r.output
    out = " ".join(plain(r.output).split())
    assert "gear-insert-nomesh" in out and "Traceback" not in out


def test_the_teeth_hold_the_controllers_full_press_without_tunnelling(task):
    # A reference 4 cm below the tip saturates the admittance spring (20 N) on the teeth's tops
    # (case 0 lands 1.2 mm off a gap): the gear stays on them, no deep contact, no warning.
    class Press:
        done = False

        def reset(self, physics):
            tip = task.axis_tip(physics).copy()
            self.traj = _script.PoseTrajectory(physics.robot.tcp_pose().copy())
            self.traj.add(_script.pose(tip + [0.0, 0.0, 0.002]), 1.5)
            self.traj.add(_script.pose(tip + [0.0, 0.0, -0.04]), 1.0)
            self.traj.hold(1.5)

        def act(self, t_s, physics, obs):
            self.done = t_s > self.traj.end_time
            return self.traj.at(t_s), np.zeros(6)

        def clear_commands(self):
            pass

        def resume(self, t_s):
            pass

        def streams(self):
            return {}

    case = task.test_case(0)
    ph = task.make_physics(case)
    rec = run_episode(task, case, Press(), seed=0, physics=ph)
    assert rec.meta["stage_results"]["started_on_axis"] and not rec.meta["stage_results"]["meshed"]
    assert rec.streams["robot"]["wrench_contact"][-300:, 2].mean() > 19.0
    _, dz = task._errors(ph)
    assert abs(dz - TOUCH_DZ) < 5e-4
    assert rec.meta["health"]["max_penetration_m"] < 2e-4 and rec.meta["health"]["warnings"] == {}
