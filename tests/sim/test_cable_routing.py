import dataclasses
import math
import re

import mujoco
import numpy as np
import pytest

from crdagger.runtime import RuntimeConfig, run_episode
from crdagger.sim.tasks import _script
from crdagger.sim.tasks.cable_routing import (
    CABLE_LENGTH,
    CABLE_MASS_PER_M,
    CABLE_RADIUS,
    CLIP_MOUTH,
    FIXED_ENDS,
    NOMINAL_EI,
    SLOT_DEPTH,
    SLOT_GAP,
    TEST_CABLES,
    TRAIN_EI_RANGE,
    TRAIN_RGBA,
    CableExpert,
    CableRoutingTask,
    young_for,
)


@pytest.fixture(scope="module")
def task():
    return CableRoutingTask()


def _line(task, ph, dy=0.0, dz=0.0, bump=None):
    """A hand-made cable ``(n, 3)``: straight out of the clamp along the clip line at the slot
    height, ``dy``/``dz`` off it (past the pinned vertices); ``bump(x) -> dz`` adds a height
    profile."""
    n = task.n_vertices
    ds = CABLE_LENGTH / (n - 1)
    p0 = task.fixed_end(ph.case)
    pts = p0 + np.arange(n)[:, None] * np.array([ds, 0.0, 0.0])
    pts[2:, 1] += dy
    pts[2:, 2] += dz
    if bump is not None:
        pts[2:, 2] += bump(pts[2:, 0])
    return pts


def _state(task, case, points=None, tcp=None):
    """Physics of ``case`` with the cable at ``points`` (hand-made) and the TCP at ``tcp``."""
    ph = task.make_physics(case)
    task.reset(ph, np.random.default_rng(0))
    if tcp is not None:
        ph.robot.reset(_script.pose(tcp))
    if points is not None:
        task.set_cable_points(ph, points(ph) if callable(points) else points)
    mujoco.mj_forward(ph.model, ph.data)
    return ph


def test_20_cases_are_5_unseen_cables_at_4_fixed_ends(task):
    cases = task.test_cases()
    assert len(cases) == 20 and [c.index for c in cases] == list(range(20))
    pairs = [(c.cable, c.fixed_end_xyz) for c in cases]
    assert set(pairs) == {(k.name, e) for k in TEST_CABLES for e in FIXED_ENDS}
    # Unseen stiffness: every test cable outside the demo cables' range, both sides of it.
    lo, hi = TRAIN_EI_RANGE
    assert all(c.ei_nm2 < lo or c.ei_nm2 > hi for c in cases)
    assert {c.ei_nm2 < lo for c in cases} == {True, False}
    # Unseen appearance: a colour per test cable, none a demo cable's.
    assert len({c.rgba for c in cases}) == 5 and not {c.rgba for c in cases} & set(TRAIN_RGBA)
    for seed in range(5):
        tr = task.sample_training_case(np.random.default_rng(seed))
        assert lo <= tr.ei_nm2 <= hi and tr.rgba in TRAIN_RGBA and tr.split == "train"
    with pytest.raises(IndexError, match="valid: 0..19"):
        task.test_case(20)
    with pytest.raises(ValueError, match="unknown case fields"):
        task.case_from_json({**cases[0].to_json(), "clip": 4})
    assert task.case_from_json(cases[7].to_json()) == cases[7]


def test_the_scene_carries_the_cases_stiffness_and_colour(task):
    # E·I of the 4 mm round section is the case's stiffness; the model carries E and the colour.
    assert young_for(NOMINAL_EI) * math.pi * (2 * CABLE_RADIUS) ** 4 / 64 == pytest.approx(
        NOMINAL_EI
    )
    for case in (task.test_case(0), task.test_case(19)):
        young = re.search(r'young="([^"]+)"', task.scene_spec(case).world_xml).group(1)
        assert float(young) == pytest.approx(young_for(case.ei_nm2), rel=1e-5)
        m = task.make_physics(case).model
        f = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_FLEX, "cable")
        np.testing.assert_allclose(m.flex_rgba[f], case.rgba, atol=1e-3)


@pytest.mark.parametrize("ei", [2e-4, 6e-4])
def test_a_pinned_flex_cantilever_sags_as_beam_theory_says(ei):
    """The knob is real (DESIGN.md §8): the cable's flexcomp settings, clamped by ``<pin>`` at
    one end as the task's fixed end is, sag w L⁴ / (8 E I) at the free end (small deflection).
    Held by ``connect`` equalities instead, MuJoCo 4.0.1 gives a rod no bending stiffness at
    the held end (belt_assembly's docstring); the pin is why this cable keeps its shape."""
    L, n = 0.08, 17
    w = CABLE_MASS_PER_M * 9.81
    ds = L / (n - 1)
    # Clamped by the two pinned vertices: the discrete rod bends from the middle of its first
    # edge on (measured: with L the sag is 10 % under theory, with L - ds 16 % over).
    free = L - ds / 2
    xml = f"""<mujoco><option timestep="0.001" integrator="discrete"/><worldbody>
      <flexcomp name="c" type="grid" count="{n} 1 1" spacing="{L / (n - 1)} 1 1" dim="1"
                radius="{CABLE_RADIUS}" mass="{CABLE_MASS_PER_M * L}" pos="{L / 2} 0 0.5">
        <edge equality="true" solref="0.002 1"/>
        <elasticity young="{young_for(ei)}" shear="{young_for(ei) / 2.6}" damping="0.01" section="circle"/>
        <contact contype="0" conaffinity="0"/><pin id="0 1"/>
      </flexcomp></worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    for _ in range(3000):
        mujoco.mj_step(m, d)
    sag = 0.5 - float(d.flexvert_xpos[-1, 2])
    assert sag == pytest.approx(w * free**4 / (8 * ei), rel=0.05)


def test_stage_predicates_on_hand_made_states(task):
    case = task.test_case(0)  # the fixed end level with the slots
    assert case.fixed_end_xyz[2] == 0.0
    # The start: beside the first clip, in no clip.
    ph = _state(task, case)
    h = task.new_history()
    task.update_history(ph, h)
    assert not any(task.stage_results(ph, h).values()) and not task.tunnelled(ph)
    # Straight along the clip line at the slot height: through all three slots.
    ph = _state(task, case, lambda p: _line(task, p))
    h = task.new_history()
    task.update_history(ph, h)
    assert all(task.stage_results(ph, h).values()) and not task.tunnelled(ph)
    # 2 mm up or down inside the 5.5 mm slot still counts; above or below it does not.
    for dz, inside in ((0.002, True), (-0.002, True), (0.006, False), (-0.006, False)):
        ph = _state(task, case, lambda p, dz=dz: _line(task, p, dz=dz))
        assert [task.in_clip(ph, k) for k in range(3)] == [inside] * 3, dz
    # Beside the clips on the first clip's mouth side: in none.
    ph = _state(task, case, lambda p: _line(task, p, dy=0.012))
    assert not any(task.in_clip(ph, k) for k in range(3))
    # In clips 2 and 3 but lifted over clip 1 (missed it): no stage, stages are ordered.
    x1 = task.slot_centre(ph, 0)[0]
    ph = _state(task, case, lambda p: _line(task, p, bump=lambda x: 0.01 * (abs(x - x1) < 0.03)))
    assert [task.in_clip(ph, k) for k in range(3)] == [False, True, True]
    h = task.new_history()
    task.update_history(ph, h)
    assert not any(task.stage_results(ph, h).values())
    # A cable 6 mm low runs through the lower jaws: that is tunnelling, and the check sees it.
    ph = _state(task, case, lambda p: _line(task, p, dz=-0.006))
    assert task.tunnelled(ph)


def test_stages_latch_while_running_and_the_last_needs_the_end_state(task):
    case = task.test_case(0)
    ph = _state(task, case, lambda p: _line(task, p))
    h = task.new_history()
    task.update_history(ph, h)
    # Pulled out of every clip by the end: the earlier stages stay latched, the last does not.
    task.set_cable_points(ph, _line(task, ph, dy=0.012))
    mujoco.mj_forward(ph.model, ph.data)
    task.update_history(ph, h)
    assert task.stage_results(ph, h) == {
        "clip1_routed": True,
        "clip2_routed": True,
        "clip3_routed": False,
    }


def test_span_at_clip_reads_the_spans_crossing(task):
    case = task.test_case(0)
    # A straight span 3 mm above the slots and 2 mm toward clip 1's mouth, fingers at vertex 45.
    pts = None

    def points(p):
        nonlocal pts
        pts = _line(task, p, dy=0.002, dz=0.003)
        return pts

    ph = _state(task, case, points)
    ph.robot.reset(_script.pose(pts[45]))
    mujoco.mj_forward(ph.model, ph.data)
    for k in range(3):
        np.testing.assert_allclose(
            task.span_at_clip(ph, k), [0.002 * CLIP_MOUTH[k], 0.003], atol=1e-9
        )
    # Fingers before clip 2: the span reaches only clip 1.
    ph.robot.reset(_script.pose(pts[20]))
    mujoco.mj_forward(ph.model, ph.data)
    assert task.span_at_clip(ph, 0) is not None and task.span_at_clip(ph, 1) is None


def test_the_cue_raises_or_lowers_the_hand_by_the_spans_height_error_at_the_next_clip(task):
    from crdagger.human.cues import CableCue, cue_for

    case = task.test_case(0)
    cue = cue_for(task)
    assert isinstance(cue, CableCue)
    for dz in (0.006, -0.006, 0.001):
        pts = None

        def points(p, dz=dz):
            nonlocal pts
            pts = _line(task, p, dz=dz)
            return pts

        ph = _state(task, case, points)
        ph.robot.reset(_script.pose(pts[20]))  # 5 cm past clip 1: its sweep zone
        mujoco.mj_forward(ph.model, ph.data)
        cue.reset(ph)
        T = ph.robot.tcp_pose()
        intent = cue(0.0, ph, T)
        if abs(dz) < 0.0025:
            assert intent is None  # inside the slot's band: nothing to correct
            continue
        assert intent is not None and not intent.fixed
        assert intent.T_target[2, 3] == pytest.approx(T[2, 3] - dz, abs=1e-9)
        np.testing.assert_allclose(intent.T_target[:2, 3], T[:2, 3])  # in the plane: the policy's
        # Once the cable is in clip 1 the correction is done.
        task.set_cable_points(ph, _line(task, ph, bump=lambda x: 0.01 * (x > 0.13)))
        mujoco.mj_forward(ph.model, ph.data)
        assert task.in_clip(ph, 0) and cue(0.1, ph, T).fixed


def _clip1(task, case, offset_m):
    """The stand-in (planned on the demo cables' hand height) on ``case`` until clip 1's sweep
    has ended, its hand ``offset_m`` above that height."""
    pol = CableExpert(task, np.random.default_rng(0), "observed", False, height_offset_m=offset_m)
    ph = task.make_physics(case)
    rec = run_episode(task, case, pol, seed=0, physics=ph, config=RuntimeConfig(duration_s=3.6))
    return rec, ph


@pytest.mark.slow
def test_too_high_misses_the_clip_too_low_is_stuck_on_it(task):
    """The clip geometry makes both failures physical (the demo median cable at clip 1; the
    module docstring has the measured tolerance): with the hand 8 mm too high the span passes
    over the clip's upper jaw and ends beyond its back wall; 8 mm too low it is stopped by the
    lower jaw, below the slot on the mouth's side; at the demo cables' height it goes in."""
    base = task.sample_training_case(np.random.default_rng(0))
    case = dataclasses.replace(base, ei_nm2=NOMINAL_EI, fixed_end_xyz=FIXED_ENDS[0])
    rec, ph = _clip1(task, case, 0.0)
    assert rec.stage_results["clip1_routed"] and not task.tunnelled(ph)
    rec, ph = _clip1(task, case, 0.008)
    y, z = task.span_at_clip(ph, 0)
    assert not rec.stage_results["clip1_routed"] and not task.tunnelled(ph)
    assert y < -SLOT_DEPTH / 2  # swept past the back wall: over the clip
    rec, ph = _clip1(task, case, -0.008)
    y, z = task.span_at_clip(ph, 0)
    assert not rec.stage_results["clip1_routed"] and not task.tunnelled(ph)
    assert z < -SLOT_GAP / 2 and y > SLOT_DEPTH / 2  # below the slot, held at its mouth
    assert rec.meta["health"]["finite"] and not rec.meta["health"]["warnings"]


@pytest.mark.slow
def test_a_stiff_unseen_cable_defeats_the_stand_in_and_the_cue_fixes_it(task):
    """Case 16 (the stiffest test cable): the position-only stand-in holds the demos' hand
    height and misses clip 1; the simulated human raising/lowering the cable at each clip
    (delta mode) gets it through all three."""
    from crdagger.human.corrector import SimulatedHuman
    from crdagger.human.cues import cue_for

    case = task.test_case(16)
    alone = run_episode(
        task, case, task.expert(case, np.random.default_rng(16), "observed", False), seed=16
    )
    assert not alone.stage_results["clip1_routed"]
    cue = cue_for(task)
    human = SimulatedHuman(cue, cue.human, mode="delta", seed=16)
    pol = task.expert(case, np.random.default_rng(16), "observed", False)
    rec = run_episode(task, case, pol, seed=16, human=human, mode="delta")
    assert rec.success and len(rec.meta["corrections"]) >= 1
    assert rec.meta["health"]["max_penetration_m"] < CABLE_RADIUS / 2


def test_cli_lists_and_renders_the_task_and_refuses_an_unknown_case(tmp_path):
    import json

    from textutil import plain
    from typer.testing import CliRunner

    from crdagger.cli.main import app

    runner = CliRunner()
    r = runner.invoke(app, ["tasks", "list", "--json"])
    assert r.exit_code == 0, r.output
    row = {d["name"]: d for d in json.loads(r.stdout)}["cable-routing"]
    assert row["test_cases"] == 20 and row["obs_dim"] == 21
    assert row["stages"] == ["clip1_routed", "clip2_routed", "clip3_routed"]
    r = runner.invoke(
        app, ["tasks", "show", "cable-routing", "--case", "20", "--out", str(tmp_path / "a.png")]
    )
    assert r.exit_code == 2 and "valid: 0..19" in plain(r.output)
    png = tmp_path / "cable.png"
    r = runner.invoke(app, ["tasks", "show", "cable-routing", "--case", "19", "--out", str(png)])
    if r.exit_code != 0 and "rendering failed" in r.output:
        pytest.skip("no offscreen GL here")
    assert r.exit_code == 0, r.output
    assert png.stat().st_size > 1000 and "cable-green-stiff" in plain(r.output)


@pytest.mark.slow
def test_cli_collects_an_expert_demo(tmp_path):
    import json

    from typer.testing import CliRunner

    from crdagger.cli.main import app
    from crdagger.data.store import EpisodeStore

    store = tmp_path / "demos"
    r = CliRunner().invoke(
        app,
        ["collect", "--mode", "expert", "--task", "cable-routing", "--episodes", "1"]
        + ["--out", str(store), "--json", "--no-track"],
    )
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["stages"]["clip3_routed"]["success"] == 1
    ep = EpisodeStore.open(store).read_episode(0)
    assert ep.meta.task == "cable-routing" and ep.meta.extra["case"]["cable"] == "demo"
