"""cable-routing: route a USB cable with one fixed end through three clips (paper §5, Fig.
"Cable Routing Task"; 20 rollouts over 5 cables × 4 fixed-end locations; the base trained on
200 demos). Issue 14, item 1.

Scene and why (each choice made from the paper's description and the physics, before any
policy ran; MEASURED facts are marked):

- Three clips in a line along +x, 11 cm apart, each on its own narrow post 40 cm above the
  floor (``POST_TOP``), nothing between them: the cable beyond the fingers hangs in the air
  and swings through the gaps. (A first version on a continuous board: the loose end lay on
  the board, was dragged across the next clip, snagged, and tore the routed cable out of the
  earlier clips.)
- A clip is a side-entry slot (``_clip_xml``): a lower jaw from the post up to the slot, a
  thin upper jaw, a back wall, and rounded lips (capsules, r 1.5 mm) at the mouth. The slot is
  5.5 mm high for the 4 mm cable (1.5 mm of play), 7 mm deep, 16 mm long. The mouths
  alternate (+y, -y, +y, ``CLIP_MOUTH``): a slalom, so the cable bent around each clip on the
  way to the next presses it against the clip's back wall; nothing else holds it in (a snap
  latch needs a push the sliding groove cannot give: the span carries almost no tension).
  The clip geometry makes both of the paper's failures physical: a cable that reaches the
  mouth above the upper lip's centre is deflected up over the thin upper jaw and *misses* the
  clip; one below the lower lip's centre is deflected down against the lower jaw's face and
  *gets stuck* there (the jaw reaches down to the post, so it cannot pass under). Between the
  lips' centres (±4.25 mm about the slot's centre) it is funnelled in (measured on the swept
  span, below: the band sits a few mm lower).
- Cable: ``flexcomp dim=1`` (MuJoCo 4.0), 50 cm, 4 mm thick, 0.03 kg/m (a USB cable), 53
  vertices, nearly inextensible (``<edge equality="true">``, solref 2 ms). The fixed end is
  two ``<pin>``-ned vertices at the clamp, compiled straight along +x: the rest shape is a
  straight cable. MEASURED (MuJoCo 4.0.1, ``tests/sim/test_cable_routing.py``): with the fixed
  end pinned the rod has real bending stiffness — a cantilever of this section sags
  w L⁴ / (8 E I) within 5 % (L counted from the middle of the first edge). The belt task found
  the opposite for a rod held by ``connect`` equalities (it hangs straight down): that grasp
  clamps nothing; here the clamp is a pin and the hand holds the cable by contact only, so
  the stiffness acts everywhere. E is set from the case's E·I (``young_for``).
- MEASURED: in MuJoCo 4.0.1 a 1-D flex collides with geoms through its *vertices* only (a
  two-vertex cable laid across a thin box falls through it between the vertices). So the
  cable is a chain of 4 mm spheres 9.6 mm apart, and everything it must not pass is longer
  than that along the cable: the clips (16 mm) and the groove (18 mm) always hold at least one
  vertex, the jaws and back wall are long walls. (More vertices cost speed: raw ``mj_step``
  fell from ~2.1 k to ~1.0 k steps/s going from 36 to 57 vertices on the loaded machine.)
- Integrator ``discrete`` (flex elasticity refuses implicit/implicitfast), dt 1 ms, two
  physics steps per 2 ms control tick; the cable's contacts and everything it touches use
  solref 2 ms, solimp "0.999 0.9999 0.001" (``CABLE_CONTACT``; DESIGN.md §8: did not tunnel).
  MEASURED: the groove's own contact parameters (it has the higher ``priority``, for its low
  friction) first replaced the cable's with the scene default, the light vertices sank 2 mm
  into a 3 mm wall and the cable passed through it.
- The finger's groove: a closed square tube of four plates (3 mm thick, 5.2 mm inside: 0.6 mm
  of play), friction 0.05 with ``priority`` (MuJoCo would take the larger coefficient of a
  pair), so the cable slides through it as the hand moves — a slot, not a weld. (Four rods
  left diagonal gaps a pulled cable squeezed out of.) Its axis follows the span (the expert
  yaws the hand along it) and is pitched 35° down toward the loose end, so the cable beyond
  the fingers leaves downward, hangs below the hand and does not reach the next clip. The
  pitch makes the span leave the fingers rising: the expert holds the hand from 18 mm below
  to (the softest cable) 18 mm above the slot's height (measured lifts below).
- Why stiffness decides the cable's height at a clip: the hand sweeps 5.5 cm past clip k, so
  clip k sits at two thirds of the 16.5 cm span from clip k-1; the span sags under its weight
  by ~w x²(L-x)² / (24 E I) there (clamped at both ends: 7.6 mm for the demo median), and the
  pitched groove's rise adds a bending shape that also scales with E I. MEASURED, the height
  the privileged expert ends up holding the hand at, relative to the slot centre, over the
  three clips: demo cables (E·I 4-9 × 10⁻⁵ N·m²) -4.6 to -10 mm; the test cables (20 cases):
  E·I 2e-5 (white) -3.4 to +19 mm, 3e-5 (red) -0.1 to -5.6, 1.2e-4 (blue) -10 to -14,
  1.8e-4 (yellow) -13 to -16, 3e-4 (green) -16 to -18. A policy that holds the demos' height
  (-8 mm) puts the stiff test cables 2-10 mm too high (over the upper jaw: missed) and the
  soft ones 2-26 mm too low (stuck); measured at clip 1 (below), hand offsets of -5 and 0 mm
  route the cable, +5 and -8 mm do not.

Test cases (20, the paper's): 5 test cables × 4 fixed-end locations (``TEST_CABLES`` ×
``FIXED_ENDS``; each case its own seed: perception bias, expert speed). Test cables are softer
(E·I × 1/3, 1/2) or stiffer (× 2, 3, 5) than the demo median and outside the demo range
(× 1/1.5 .. 1.5), and coloured (white, red, blue, yellow, green) where the demo cables are
black or dark grey: the colour is in the case (``rgba``) and in the scene, so the wrist camera
(``--obs image``) sees it. The fixed ends differ in distance to clip 1 (12-16 cm) and in height
(-3..+6 mm about the slots). Training cases: a demo cable (log-uniform
E·I in the demo range, black or grey) at a fixed end drawn from the same box.

Observation (``obs_fields``, 21 floats): ``tool_pose9`` (9; 0.1 mm / 1 mrad noise),
``fixed_end`` (3) and ``clip1..3`` (3 each): the clamp and the slot centres as a camera
estimates them, per-episode bias N(0, 1 mm) in x, y, z, per-frame noise 0.5 mm. Nothing in it
gives the cable's stiffness (the colour in an image does not either: the test colours are
unseen).

The start: the hand holds the cable beside clip 1 on its mouth's side, 1 cm before it; the
cable runs straight out of the clamp and curves (a cubic) to the fingers, through the groove
along its axis, and hangs down beyond (``start_points``; a sharper bend there stored enough
energy in the stiff cables to fling them out of the groove).

Expert and stand-in (:class:`CableExpert`), measured (all 20 test cases, case ``i`` run as
``run_episode(task, case, task.expert(case, default_rng(i), source, use_force), seed=i)``):

- Privileged expert 19/20 (95%; deepest penetration 1.0 mm, no MuJoCo warning). Its failure
  (case 2: the softest cable, the farthest fixed end) routes clips 1 and 2 and is stuck at
  clip 3's lower lip (the span 6.7 mm out on the mouth's side, 2.3 mm below the slot's centre,
  the hand lifted to +19 mm): the servo was still raising it when the sweep ended. A 2.5x
  faster servo lifted it over the clip instead (missed), so the gain stayed.
- Position-only stand-in (``source="observed"``, ``use_force=False``: the clip estimates and
  the demos' hand height ``NOMINAL_LIFT_M``) 4/20 (20%): white (softest) 0/4, red 3/4, blue
  1/4, yellow 0/4, green 0/4. The stiff cables mostly fail at clip 1 (9 of 12 never route
  it), the soft ones mostly at clips 2-3. Classified from the end state (the span at the
  first clip not routed): 9 of the 16 failures passed over the clip (too high: the span
  9-20 mm beyond the back wall; all stiff cables), 2 are stuck at the lower lip (too low:
  9 mm out on the mouth's side, 10-17 mm below the slot; soft cables, clip 3), and in 5
  (3 soft, 2 stiff) the cable's loose end was finally pulled out of the fingers: a cable
  that missed or stuck on a clip takes a longer path and the 50 cm cable, just long enough
  for the right route plus ~2-7 cm, runs out.
- MEASURED tolerance (the demo median cable at clip 1, the stand-in's hand forced off by a
  fixed amount, ``height_offset_m``; 3.6 s runs): -5 and 0 mm route it; +5, +8, +12 mm
  miss it (the span passes over the upper jaw and ends 16 mm beyond the back wall, sagging
  behind the clip); -8 and -12 mm get stuck (the span stops at the lower lip, 6.6 mm out on
  the mouth's side, 13-15 mm below the slot's centre). The band is not symmetric: the span
  sags a few mm more while it is swept.
- Force does NOT tell the failure here. MEASURED in the same runs: the largest lateral contact
  force at the wrist during the sweep is 0.14-0.18 N whether the cable goes in, passes over
  or is stuck — the stuck cable just slides through the low-friction groove as the hand goes
  on, so the clip's reaction never reaches the fingers. A force-aware policy has nothing to
  read at the clips; what tells a person is seeing the cable at the clip (the cue below
  reads the cable's height there). With a 6x grippier groove (friction 0.3, the same three
  offsets) it stays so: 0.26-0.35 N in every case, the cable still slides. Only a cable that
  cannot slide (a clamping grasp) would load the wrist, and the paper's groove lets it slide.

Speed (this machine, 2 cores shared with other jobs; MuJoCo 4.0.1, 53 vertices, nv 216; one
process, ``run_episode`` of the expert on test cases 8 and 0): at load ~2, 4.8-5.3 s wall for
an 8.7-9.5 s episode (1.6-2.0x real time, 1.6-2.0 k physics steps/s inside the 500 Hz loop;
raw ``mj_step`` 5.1 k steps/s on the settled start state, fewer contacts); at load 5-7,
6.5-7.3 s (1.3 k steps/s; raw 3.6 k). Contacts in the groove and the clips make the steps in
the loop dearer than the raw rate; the task's own per-tick Python (the expert's hand-height
servo, the cue's look) runs at 50 Hz. The 20 test cases on 2 worker processes: 182 s (load
~2) to 516 s (load ~10). ``crdagger collect --mode expert --task cable-routing --episodes 4``:
4/4, 33 s for the 4 episodes (49 s with start-up, load ~6).

The simulated human's cue (:class:`crdagger.human.cues.CableCue`): raises or lowers the hand
when the span meets the next clip more than 2.5 mm off the slot's centre. MEASURED (delta mode,
``SimulatedHuman(cue, cue.human, mode="delta", seed=i)`` on the stand-in, all 20 test cases):
19/20 (stand-in alone 4/20), 59 corrections (3 per episode but one: one per clip, ~1-1.7 s
each; it also corrects 4 cases the stand-in routes alone, whose error exceeds 2.5 mm); the one
failure is case 2, the expert's own (clip 3). ``crdagger collect --task cable-routing --policy
degraded-expert --episodes 2 --no-track``: 1/2, 6 corrections, 20 s.

Not yet (issue 14 item 1): the base policy on 200 demos and the studies; a reason for force
to matter at the clips (above); the expert's case 2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from crdagger import geometry
from crdagger.control.so3 import exp_so3
from crdagger.sim.scene import SceneSpec, ToolSpec
from crdagger.sim.tasks import _script
from crdagger.sim.tasks.base import (
    Case,
    EstimateSource,
    PerceptionNoise,
    Policy,
    StageHistory,
    Task,
    TaskConfig,
    TaskPhysics,
    TrainingDefaults,
)

# Geometry [m], in world: x along the route, y across it, z up from the floor.
POST_TOP = 0.40
"""Height of the clips' bases [m]: each clip (and the clamp) stands on its own narrow post, 40 cm
(more than the cable beyond the fingers is long) above the floor, nothing between them (the
module docstring says why)."""
CABLE_RADIUS = 0.002
"""A 4 mm USB cable."""
CABLE_LENGTH = 0.50
CABLE_VERTICES = 53
CABLE_MASS_PER_M = 0.03
"""kg/m: a USB 2.0 cable with copper cores."""
NOMINAL_EI = 6.0e-5
"""Bending stiffness [N·m²] of the demo cables' median (E·I with I = π d⁴ / 64)."""
CLIP_X = (0.10, 0.21, 0.32)
"""Clip centres along x [m]."""
CLIP_MOUTH = (1, -1, 1)
"""Which side (+y / -y) each clip's mouth opens to: a slalom, so the cable bent around each
clip presses it against the clip's back wall."""
CLIP_LENGTH = 0.016
SLOT_Z = 0.03
"""Slot centre height above the clip's base [m]."""
SLOT_GAP = 0.0055
"""Slot height: the 4 mm cable has 1.5 mm of play."""
SLOT_DEPTH = 0.007
LIP_RADIUS = 0.0015
JAW_BACK = 0.003
GROOVE_HALF_GAP = 0.0026
"""Inner half-width of the finger's groove (0.6 mm play around the cable)."""
GROOVE_WALL = 0.003
GROOVE_HALF_LENGTH = 0.009
GROOVE_PITCH_RAD = math.radians(35.0)
GROOVE_FRICTION = 0.05
CABLE_CONTACT = 'solref="0.002 1" solimp="0.999 0.9999 0.001"'
"""Contact settings of everything the cable touches, as on the cable itself (DESIGN.md §8: did
not tunnel). The groove's own (higher priority, for its low friction) would otherwise replace
the cable's with the scene default, which let the light vertices sink 2 mm into a 3 mm wall and
pass through it."""
SWEEP_AHEAD = 0.055
"""How far past clip k (in x) the hand sweeps across the clips' line [m]."""
SWEEP_SIDE = 0.045
"""Hand's distance from the clip line (y) before and after a sweep."""

FIXED_ENDS = (
    (-0.04, 0.0, 0.0),
    (-0.02, -0.002, 0.004),
    (-0.06, -0.002, -0.003),
    (-0.03, 0.0, 0.006),
)
"""Fixed-end (clamp) locations of the test cases (x, y, z) [m], z relative to the slot centre
height (the paper's four). The clamp points along +x, in line with the clips."""
GRASP_START = (-0.01, 0.045, 0.004)
"""Where the fingers hold the cable at the start, relative to clip 1's slot centre [m]:
beside the clips' line on clip 1's mouth side, just before it."""


def slot_band(which: str = "centre") -> float:
    """Slot heights above the clip's base [m]: ``lo``/``hi`` faces, ``centre``."""
    return {"lo": SLOT_Z - SLOT_GAP / 2, "hi": SLOT_Z + SLOT_GAP / 2, "centre": SLOT_Z}[which]


@dataclass(frozen=True)
class CableSpec:
    """One cable: bending stiffness ``ei_nm2`` [N·m²] and its colour ``rgba`` (what the wrist
    camera sees)."""

    name: str
    ei_nm2: float
    rgba: tuple[float, float, float, float]


TEST_CABLES = (
    CableSpec("white-soft", NOMINAL_EI / 3.0, (0.92, 0.92, 0.9, 1.0)),
    CableSpec("red-soft", NOMINAL_EI / 2.0, (0.8, 0.15, 0.1, 1.0)),
    CableSpec("blue-stiff", NOMINAL_EI * 2.0, (0.15, 0.3, 0.85, 1.0)),
    CableSpec("yellow-stiff", NOMINAL_EI * 3.0, (0.9, 0.8, 0.15, 1.0)),
    CableSpec("green-stiff", NOMINAL_EI * 5.0, (0.15, 0.65, 0.25, 1.0)),
)
"""The five test cables (paper: different stiffness and appearance than the demo cables)."""
TRAIN_EI_RANGE = (NOMINAL_EI / 1.5, NOMINAL_EI * 1.5)
"""Demo cables: stiffness log-uniform in this range, black or dark grey."""
TRAIN_RGBA = ((0.08, 0.08, 0.08, 1.0), (0.25, 0.25, 0.27, 1.0))


@dataclass(frozen=True)
class CableCase(Case):
    """Attributes (beyond :class:`Case`): ``fixed_end_xyz`` [m] (the clamp: x, y and height relative to the slot centres), ``ei_nm2`` the
    cable's bending stiffness [N·m²], ``rgba`` its colour, ``cable`` its name."""

    fixed_end_xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    ei_nm2: float = NOMINAL_EI
    rgba: tuple[float, float, float, float] = TRAIN_RGBA[0]
    cable: str = "demo"


@dataclass
class CableNoise(PerceptionNoise):
    """The cable task's perception model (std devs) [m, rad]: the clips' estimated positions."""

    bias_xy_m: float = 0.001
    bias_z_m: float = 0.001


def _cross_section_inertia() -> float:
    return math.pi * (2 * CABLE_RADIUS) ** 4 / 64.0


def young_for(ei_nm2: float) -> float:
    """Young's modulus [Pa] giving bending stiffness ``ei_nm2`` to the 4 mm round section."""
    return ei_nm2 / _cross_section_inertia()


def _gripper_tool() -> ToolSpec:
    """A stem, two fingers and the groove: four low-friction rods around the cable's path,
    along the tool's x axis pitched down 30° (so the cable beyond the fingers leaves downward)."""
    b = GROOVE_PITCH_RAD
    g, t, h = GROOVE_HALF_GAP, GROOVE_WALL, GROOVE_HALF_LENGTH
    # A closed square tube (four plates): rods left diagonal gaps a pulled cable squeezed out of.
    plates = (
        ("top", (0.0, 0.0, g + t / 2), (h, g + t, t / 2)),
        ("bottom", (0.0, 0.0, -g - t / 2), (h, g + t, t / 2)),
        ("left", (0.0, g + t / 2, 0.0), (h, t / 2, g)),
        ("right", (0.0, -g - t / 2, 0.0), (h, t / 2, g)),
    )
    rods = []
    for name, (px, py, pz), (sx, sy, sz) in plates:
        # Plate offsets are in the groove's frame (x along the cable), pitched about tool y.
        x = px * math.cos(b) + pz * math.sin(b)
        z = -0.06 - px * math.sin(b) + pz * math.cos(b)
        rods.append(
            f'<geom name="groove_{name}" type="box" pos="{x:.6f} {py:.6f} {z:.6f}" size="{sx:.6f} {sy:.6f} {sz:.6f}" '
            f'euler="0 {b:.6f} 0" mass="0.005" friction="{GROOVE_FRICTION} 0.005 0.0001" priority="2" {CABLE_CONTACT} '
            'rgba="0.9 0.5 0.1 1"/>'
        )
    geoms = [
        '<geom name="stem" type="capsule" fromto="0 0 0 0 0 -0.045" size="0.008" mass="0.05" '
        'contype="0" conaffinity="0" rgba="0.5 0.5 0.55 1"/>',
        '<geom name="finger_l" type="box" pos="0 0.006 -0.05" size="0.006 0.0015 0.006" mass="0.025" '
        'contype="0" conaffinity="0" rgba="0.9 0.5 0.1 1"/>',
        '<geom name="finger_r" type="box" pos="0 -0.006 -0.05" size="0.006 0.0015 0.006" mass="0.025" '
        'contype="0" conaffinity="0" rgba="0.9 0.5 0.1 1"/>',
        *rods,
    ]
    return ToolSpec(
        geoms_xml="\n".join(geoms),
        tcp_pos_m=(0.0, 0.0, -0.06),
        handle_pos_m=(0.0, 0.0, -0.02),
        handle_mass_kg=0.05,
    )


def _clip_xml(k: int) -> str:
    """Clip ``k`` on its post: a lower jaw from the post up to the slot, a thin upper jaw, a
    back wall, and rounded lips (capsules) at the mouth. Built with the mouth toward +y and
    turned 180° about z when it opens toward -y."""
    lo, hi = slot_band("lo"), slot_band("hi")
    ym = SLOT_DEPTH / 2  # mouth plane
    yb = -SLOT_DEPTH / 2  # back wall's face
    hx = CLIP_LENGTH / 2
    rho = LIP_RADIUS
    top = hi + 2 * rho
    yaw = 0.0 if CLIP_MOUTH[k] > 0 else math.pi
    parts = [
        # lower jaw and post: from the floor to the slot floor (a cable held too low hits it)
        (
            f"{(yb - JAW_BACK + ym) / 2:.6f}",
            (lo - POST_TOP) / 2,
            (ym - yb + JAW_BACK) / 2,
            (lo + POST_TOP) / 2,
        ),
        # upper jaw: thin, so a cable held too high passes over the clip
        (f"{(yb - JAW_BACK + ym) / 2:.6f}", (hi + top) / 2, (ym - yb + JAW_BACK) / 2, rho),
        # back wall
        (f"{yb - JAW_BACK / 2:.6f}", SLOT_Z, JAW_BACK / 2, SLOT_GAP / 2),
    ]
    g = [
        f'<geom name="clip{k}_{n}" type="box" pos="0 {y} {z:.6f}" size="{hx:.6f} {sy:.6f} {sz:.6f}" {CABLE_CONTACT} rgba="0.85 0.85 0.8 1"/>'
        for n, (y, z, sy, sz) in zip(("lower", "upper", "back"), parts, strict=True)
    ]
    g += [
        f'<geom name="clip{k}_lip_{n}" type="capsule" fromto="{-hx:.6f} {ym:.6f} {z:.6f} {hx:.6f} {ym:.6f} {z:.6f}" size="{rho}" {CABLE_CONTACT} rgba="0.85 0.85 0.8 1"/>'
        for n, z in (("lo", lo - rho), ("hi", hi + rho))
    ]
    body = "\n        ".join(g)
    return f"""<body name="clip{k}" pos="{CLIP_X[k]:.6f} 0 {POST_TOP:.6f}" euler="0 0 {yaw:.6f}">
        {body}
      </body>"""


class CableRoutingTask(Task):
    name: ClassVar[str] = "cable-routing"
    description: ClassVar[str] = (
        "route a USB cable (one end fixed, sliding through a finger groove) through three side clips"
    )
    stages: ClassVar[tuple[str, ...]] = ("clip1_routed", "clip2_routed", "clip3_routed")
    measured_speed: ClassVar[str] = (
        "privileged expert: 1.6-2.0 k physics steps/s in the 500 Hz loop, 4.8-5.3 s wall per 8.7-9.5 s episode at load ~2 (6.5-7.3 s at load 5-7)"
    )
    why_position_only_fails: ClassVar[str] = (
        "The paper's two failure modes, from the clip geometry and the cable's stiffness. The height "
        "a cable reaches a clip at depends on how much its span sags and bends, which scales with "
        "1 / (E I); the test cables are 2-5x stiffer or 2-3x softer than any demo cable and coloured "
        "differently, and nothing observed gives their stiffness. A policy that holds the hand where "
        "the demos did brings a stiff cable over the clip's thin upper jaw (too high: the clip is "
        "missed) and a soft one against its lower jaw (too low: stuck on it). A stuck cable pushes "
        "the fingers by no more than ~0.2 N (measured: the cable slides on through the groove), so "
        "force does not tell the failure; seeing the cable at the clip does, and a person raises or "
        "lowers it there until it goes in."
    )
    obs_fields: ClassVar[tuple[tuple[str, int], ...]] = (
        ("tool_pose9", 9),
        ("fixed_end", 3),
        ("clip1", 3),
        ("clip2", 3),
        ("clip3", 3),
    )
    case_type: ClassVar[type[Case]] = CableCase
    training: ClassVar[TrainingDefaults] = TrainingDefaults(
        demos=200, base_epochs=55, base_lr=1e-3, corrections=50, residual_epochs=40
    )
    """The paper's 200 demos and the gear's residual epochs. Measured in session 8: the 200
    demos took 2,107 s on a machine loaded ~4 (the expert routed all three clips in 200/200);
    55 epochs are 7,095 fit steps (129 an epoch; the ~4k of the gear's base was the aim when
    55 was chosen) at 2.3 steps/s loaded, best validation loss 0.0067 at the end; that base
    routes 2/20 test cases (10% [3, 30]; clip 1 5/20, clip 2 4/20)."""
    camera: ClassVar[dict[str, Any]] = {
        "lookat": (0.15, 0.0, 0.41),
        "distance": 0.5,
        "azimuth": 115.0,
        "elevation": -35.0,
    }

    def __init__(
        self,
        config: TaskConfig | None = None,
        noise: CableNoise | None = None,
        n_vertices: int = CABLE_VERTICES,
    ):
        super().__init__(config)
        self.noise = noise or CableNoise()
        if n_vertices < 12:
            raise ValueError(f"n_vertices must be >= 12, got {n_vertices}")
        self.n_vertices = n_vertices

    @classmethod
    def default_config(cls) -> TaskConfig:
        return TaskConfig(duration_s=12.0, settle_s=0.5, n_test_cases=20, test_seed=7_000)

    # -- cases -------------------------------------------------------------------------------
    def _make_test_cases(self, rng: np.random.Generator) -> list[Case]:
        out: list[Case] = []
        for i in range(self.config.n_test_cases):
            c, f = (i // 4) % len(TEST_CABLES), i % len(FIXED_ENDS)
            cab = TEST_CABLES[c]
            out.append(
                CableCase(
                    index=i,
                    seed=int(rng.integers(2**31)),
                    split="test",
                    family=f"cable-{cab.name}",
                    fixed_end_xyz=FIXED_ENDS[f],
                    ei_nm2=cab.ei_nm2,
                    rgba=cab.rgba,
                    cable=cab.name,
                )
            )
        return out

    def sample_training_case(self, rng: np.random.Generator) -> Case:
        lo, hi = TRAIN_EI_RANGE
        return CableCase(
            index=-1,
            seed=int(rng.integers(2**31)),
            split="train",
            family="train",
            fixed_end_xyz=tuple(
                float(x) for x in rng.uniform([-0.06, -0.002, -0.003], [-0.02, 0.0, 0.006])
            ),
            ei_nm2=float(math.exp(rng.uniform(math.log(lo), math.log(hi)))),
            rgba=TRAIN_RGBA[int(rng.integers(len(TRAIN_RGBA)))],
            cable="demo",
        )

    # -- scene -------------------------------------------------------------------------------
    def fixed_end(self, case: CableCase) -> np.ndarray:
        """The clamp (the cable's first vertex) ``(3,)`` [m] in world."""
        x, y, z = case.fixed_end_xyz
        return np.array([x, y, POST_TOP + SLOT_Z + z])

    def grasp_start(self) -> np.ndarray:
        """The TCP at the start ``(3,)`` [m] in world (``GRASP_START``)."""
        return np.array([CLIP_X[0], 0.0, POST_TOP + SLOT_Z]) + np.asarray(GRASP_START)

    def start_points(self, case: CableCase) -> np.ndarray:
        """The cable at the start ``(n, 3)``: straight out of the clamp, curving (a cubic
        Hermite) to the fingers beside clip 1 and through the groove along its axis, then the
        rest curving down from the groove's direction to hanging straight down (and along the
        floor, +y, should it reach it). Vertices at the rest spacing."""
        n = self.n_vertices
        ds = CABLE_LENGTH / (n - 1)
        p0 = self.fixed_end(case)
        p1 = p0 + np.array([ds, 0.0, 0.0])
        g = self.grasp_start()
        b = GROOVE_PITCH_RAD
        tg = np.array([math.cos(b), 0.0, -math.sin(b)])
        span = float(np.linalg.norm(g - p1))
        u = np.linspace(0.0, 1.0, 400)[:, None]
        h00, h10 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u
        h01, h11 = -2 * u**3 + 3 * u**2, u**3 - u**2
        curve = h00 * p1 + h10 * span * np.array([1.0, 0.0, 0.0]) + h01 * g + h11 * span * tg
        # Beyond the fingers: on along the groove, curving down (radius 8 cm: a sharper bend
        # stored enough energy in the stiff test cables to fling them out of the groove).
        step = 0.001
        phi = np.arange(b, math.pi / 2, step / 0.08)
        arc = g + np.cumsum(step * np.stack([np.cos(phi), 0 * phi, -np.sin(phi)], 1), axis=0)
        floor = np.array([arc[-1, 0], arc[-1, 1], CABLE_RADIUS + 0.001])
        down = np.linspace(arc[-1], floor, 200)
        level = floor + np.array([0.0, 1.0, 0.0]) * np.linspace(0.0, CABLE_LENGTH, 200)[:, None]
        path = np.vstack((p0, curve, arc, down[1:], level[1:]))
        s = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))))
        targets = np.arange(n) * ds
        return np.stack([np.interp(targets, s, path[:, i]) for i in range(3)], 1)

    def set_cable_points(self, physics: TaskPhysics, points: np.ndarray) -> None:
        """Place the free cable vertices at ``points`` ``(n, 3)`` at rest (the pinned ones stay
        at the clamp; call ``mj_forward`` after). Slides are relative to each vertex body's
        compiled position."""
        m, d = physics.model, physics.data
        for j, k in enumerate(physics.ids["free_vert"]):  # type: ignore[arg-type]
            b = physics.ids["vert_body"][k]  # type: ignore[index]
            q, v = physics.ids["cable_qpos"][j], physics.ids["cable_qvel"][j]  # type: ignore[index]
            d.qpos[q : q + 3] = np.asarray(points[k]) - m.body_pos[b]
            d.qvel[v : v + 3] = 0.0

    def scene_spec(self, case: CableCase) -> SceneSpec:
        n = self.n_vertices
        p0 = self.fixed_end(case)
        # Compiled straight along +x from the clamp: the rest shape (a straight cable); reset
        # bends it into the start shape.
        centre = p0 + np.array([0.5 * CABLE_LENGTH, 0.0, 0.0])
        solimp = "0.999 0.9999 0.001"
        rgba = " ".join(f"{x:.3f}" for x in case.rgba)
        young = young_for(case.ei_nm2)
        mass = CABLE_MASS_PER_M * CABLE_LENGTH
        clips = "\n      ".join(_clip_xml(k) for k in range(3))
        world = f"""
    <body name="posts" pos="0 0 0">
      <geom name="clamp" type="box" pos="{p0[0] - 0.008:.6f} {p0[1]:.6f} {p0[2] / 2:.6f}" size="0.008 0.008 {p0[2] / 2:.6f}" contype="0" conaffinity="0" rgba="0.2 0.2 0.2 1"/>
      {clips}
    </body>
    <flexcomp name="cable" type="grid" count="{n} 1 1" spacing="{CABLE_LENGTH / (n - 1):.7f} 1 1" dim="1"
              radius="{CABLE_RADIUS}" mass="{mass:.6f}" pos="{centre[0]:.6f} {centre[1]:.6f} {centre[2]:.6f}"
              rgba="{rgba}">
      <edge equality="true" solref="0.002 1" solimp="{solimp}"/>
      <elasticity young="{young:.6g}" shear="{young / 2.6:.6g}" damping="0.01" section="circle"/>
      <contact condim="3" solref="0.002 1" solimp="{solimp}" friction="0.3" selfcollide="none"/>
      <pin id="0 1"/>
    </flexcomp>"""
        return SceneSpec(
            tool=_gripper_tool(),
            world_xml=world,
            timestep_s=0.001,
            integrator="discrete",
            offscreen_size=(480, 320),
        )

    def _resolve_ids(self, physics: TaskPhysics) -> None:
        import mujoco

        m, ob = physics.model, mujoco.mjtObj
        name2id = mujoco.mj_name2id
        physics.ids["tcp"] = name2id(m, ob.mjOBJ_SITE, "tcp")
        physics.ids["tip"] = name2id(m, ob.mjOBJ_BODY, "tip")
        for k in range(3):
            physics.ids[f"clip{k}"] = name2id(m, ob.mjOBJ_BODY, f"clip{k}")
        f = name2id(m, ob.mjOBJ_FLEX, "cable")
        adr, n = int(m.flex_vertadr[f]), int(m.flex_vertnum[f])
        physics.ids["cable_vert_adr"], physics.ids["cable_n"] = adr, n
        bodies = [int(m.flex_vertbodyid[adr + k]) for k in range(n)]
        # Pinned vertices have no joint (body_jntnum 0): only the free ones carry slides.
        physics.ids["free_vert"] = [k for k, b in enumerate(bodies) if m.body_jntnum[b] > 0]  # type: ignore[assignment]
        physics.ids["vert_body"] = bodies  # type: ignore[assignment]
        physics.ids["cable_qpos"] = [
            int(m.jnt_qposadr[m.body_jntadr[bodies[k]]]) for k in physics.ids["free_vert"]
        ]  # type: ignore[assignment,index]
        physics.ids["cable_qvel"] = [
            int(m.jnt_dofadr[m.body_jntadr[bodies[k]]]) for k in physics.ids["free_vert"]
        ]  # type: ignore[assignment,index]

    def reset(self, physics: TaskPhysics, rng: np.random.Generator) -> None:
        import mujoco

        case: CableCase = physics.case  # type: ignore[assignment]
        d = physics.data
        mujoco.mj_resetData(physics.model, d)
        physics.robot.reset(_script.pose(self.grasp_start()))
        self.set_cable_points(physics, self.start_points(case))
        mujoco.mj_forward(physics.model, d)
        crng = np.random.default_rng(case.seed)
        nz = self.noise
        physics.episode["bias"] = {
            k: np.array(
                [
                    crng.normal(0, nz.bias_xy_m),
                    crng.normal(0, nz.bias_xy_m),
                    crng.normal(0, nz.bias_z_m),
                ]
            )
            for k in ("fixed_end", "clip0", "clip1", "clip2")
        }

    # -- state ---------------------------------------------------------------------------------
    def cable_points(self, physics: TaskPhysics) -> np.ndarray:
        """Cable vertex positions ``(n, 3)`` [m] in world, from the fixed end (a view)."""
        a, n = physics.ids["cable_vert_adr"], physics.ids["cable_n"]
        return physics.data.flexvert_xpos[a : a + n]

    def slot_centre(self, physics: TaskPhysics, k: int) -> np.ndarray:
        """True centre ``(3,)`` [m] in world of clip ``k``'s slot (0-based)."""
        p = physics.data.xpos[physics.ids[f"clip{k}"]].copy()
        p[2] += SLOT_Z
        return p

    def span_at_clip(self, physics: TaskPhysics, k: int, points=None) -> np.ndarray | None:
        """Where the cable's span (from the fixed end to the fingers) crosses clip ``k``'s x:
        ``(2,)`` [m] = (across the clips' line toward the clip's mouth, height) relative to the slot
        centre (the last crossing before the fingers); None if the span does not reach it."""
        p = self.cable_points(physics) if points is None else points
        tcp = physics.data.site_xpos[physics.ids["tcp"]]
        g = int(np.argmin(np.sum((p - tcp) ** 2, axis=1)))
        c = self.slot_centre(physics, k)
        xs = p[: g + 1, 0] - c[0]
        idx = np.nonzero(xs[:-1] * xs[1:] <= 0.0)[0]
        if idx.size == 0:
            return None
        i = int(idx[-1])
        t = -xs[i] / (xs[i + 1] - xs[i]) if xs[i + 1] != xs[i] else 0.0
        q = p[i] + t * (p[i + 1] - p[i]) - c
        return np.array([q[1] * CLIP_MOUTH[k], q[2]])

    def cable_height_at_clip(self, physics: TaskPhysics, k: int, points=None) -> float | None:
        """Height [m] of the span where it crosses clip ``k``'s x, relative to the slot centre
        (see :meth:`span_at_clip`); None if the span does not reach it."""
        q = self.span_at_clip(physics, k, points)
        return None if q is None else float(q[1])

    def _samples(self, points: np.ndarray, per_edge: int = 4) -> np.ndarray:
        a, b = points[:-1], points[1:]
        t = (np.arange(per_edge) / per_edge)[None, :, None]
        return np.concatenate(
            ((a[:, None, :] + t * (b - a)[:, None, :]).reshape(-1, 3), points[-1:])
        )

    def in_clip(self, physics: TaskPhysics, k: int, points=None) -> bool:
        """The cable passes through clip ``k``'s slot: a point of it (vertices and edges) lies
        inside the slot (along the clip, between mouth and back wall, between the jaws)."""
        p = self._samples(self.cable_points(physics) if points is None else points)
        c = self.slot_centre(physics, k)
        rel = p - c
        s = CLIP_MOUTH[k]
        y = rel[:, 1] * s  # toward the mouth
        inside = (
            (np.abs(rel[:, 0]) <= CLIP_LENGTH / 2 + 0.001)
            & (y >= -SLOT_DEPTH / 2)
            & (y <= SLOT_DEPTH / 2)
            & (np.abs(rel[:, 2]) <= SLOT_GAP / 2)
        )
        return bool(inside.any())

    def tunnelled(self, physics: TaskPhysics) -> bool:
        """A cable point deeper than half the cable's radius inside a clip's jaws, back wall or
        post: it passed through rather than around."""
        p = self._samples(self.cable_points(physics))
        r2 = CABLE_RADIUS / 2
        lo, hi = slot_band("lo"), slot_band("hi")
        for k in range(3):
            rel = p - self.slot_centre(physics, k)
            y = rel[:, 1] * CLIP_MOUTH[k]
            z = rel[:, 2] + SLOT_Z  # above the clip's base
            ym, yb = SLOT_DEPTH / 2, -SLOT_DEPTH / 2
            along = np.abs(rel[:, 0]) < CLIP_LENGTH / 2 - r2
            solids = [
                (yb - JAW_BACK, ym, -POST_TOP, lo),
                (yb - JAW_BACK, ym, hi, hi + 2 * LIP_RADIUS),
                (yb - JAW_BACK, yb, lo, hi),
            ]
            for y0, y1, z0, z1 in solids:
                if np.any(along & (y > y0 + r2) & (y < y1 - r2) & (z > z0 + r2) & (z < z1 - r2)):
                    return True
        return False

    def privileged(self, physics: TaskPhysics) -> dict[str, Any]:
        return {
            "tcp_pose": physics.robot.tcp_pose(),
            "cable_points": self.cable_points(physics).copy(),
            "slots": np.stack([self.slot_centre(physics, k) for k in range(3)]),
            "in_clip": [self.in_clip(physics, k) for k in range(3)],
            "height_at_clip": [self.cable_height_at_clip(physics, k) for k in range(3)],
            "contact_wrench_tcp": physics.robot.contact_wrench(),
        }

    # -- observations --------------------------------------------------------------------------
    def observe(self, physics: TaskPhysics, rng: np.random.Generator) -> np.ndarray:
        nz = self.noise
        T = physics.robot.tcp_pose()
        T[:3, 3] += rng.normal(0, nz.tool_pos_m, 3)
        T[:3, :3] = T[:3, :3] @ exp_so3(rng.normal(0, nz.tool_rot_rad, 3))
        bias = physics.episode["bias"]
        out = [
            geometry.matrix_to_pose9(T),
            self.fixed_end(physics.case) + bias["fixed_end"] + rng.normal(0, nz.frame_m, 3),  # type: ignore[arg-type]
        ]
        for k in range(3):
            out.append(
                self.slot_centre(physics, k) + bias[f"clip{k}"] + rng.normal(0, nz.frame_m, 3)
            )
        return np.concatenate(out)

    # -- stages --------------------------------------------------------------------------------
    def update_history(self, physics: TaskPhysics, history: StageHistory) -> None:
        p = self.cable_points(physics)
        for k in range(3):
            history.latch(self.stages[k], self.in_clip(physics, k, p))

    def final_stage_reached(self, physics: TaskPhysics) -> bool:
        p = self.cable_points(physics)
        return all(self.in_clip(physics, k, p) for k in range(3))

    # -- expert --------------------------------------------------------------------------------
    def expert(
        self,
        case: Case,
        rng: np.random.Generator,
        source: EstimateSource = "privileged",
        use_force: bool = True,
    ) -> Policy:
        return CableExpert(self, rng, source=source, use_force=use_force)


NOMINAL_LIFT_M = (-0.0076, -0.0086, -0.0084)
"""Hand height over the slot centre [m] at each clip's sweep for the demo cables: the mean of
where the privileged expert ended up on 6 training cases (``sample_training_case`` with
``default_rng(1000 + i)``, i < 6; per case -5.0..-10.4 mm): what a position-only policy
trained on those demos reproduces."""


MAX_LIFT_M = 0.03
"""Bound of the expert's hand-height servo [m] (the hand must not reach the clips' posts)."""
SERVO_PERIOD_S = 0.02
SERVO_GAIN_PER_S = 2.0
"""The hand-height servo: lift rate per metre of height error [1/s] (the span settles within
~0.1 s of the hand, so the loop is slow enough to be stable on every cable)."""


class CableExpert(Policy):
    """Scripted routing in world. Per clip k: move beside the clips' line past the clip
    (``SWEEP_AHEAD`` beyond it, ``SWEEP_SIDE`` on its mouth's side), then sweep across the
    line to the other side, so the span from the previous clip is swept into clip k's mouth and
    bent around its back wall. The groove keeps yaw along the span (planned at the waypoints).

    Hand height: privileged, it is servoed (at 50 Hz) so the span crosses clip k at the
    slot's centre (the true cable height there), starting each clip at the height that routed
    the previous one; ``source="observed"`` plans on the running
    mean of the clip estimates with the lift that suits the demo cables (``NOMINAL_LIFT_M``): a
    position-only policy reproduces its demos' hand heights and cannot see a cable's stiffness.
    ``height_offset_m`` raises (lowers) that height by a fixed amount, to measure the clips'
    height tolerance. No force rule: the privileged height servo needs none (``use_force`` is
    accepted for the interface and unused).
    """

    def __init__(
        self,
        task: CableRoutingTask,
        rng: np.random.Generator,
        source: EstimateSource,
        use_force: bool,
        height_offset_m: float = 0.0,
    ):
        self.task, self.rng, self.source, self.use_force = task, rng, source, use_force
        self.height_offset_m = float(height_offset_m)
        self.done = False
        self._wref = np.zeros(6)
        self._T = np.eye(4)

    def reset(self, physics: TaskPhysics) -> None:
        rng = self.rng
        task = self.task
        case: CableCase = physics.case  # type: ignore[assignment]
        self._sum = np.zeros(12)
        self._n = 0
        self._last_obs = None
        self.done = False
        speed = float(rng.uniform(0.85, 1.2))
        T0 = physics.robot.tcp_pose()
        slots = np.stack([task.slot_centre(physics, k) for k in range(3)])
        fixed = task.fixed_end(case)
        self._lift = np.array(NOMINAL_LIFT_M, dtype=float) + self.height_offset_m
        self._t_servo = 0.0
        self._k = 0
        traj = _script.PoseTrajectory(T0.copy())
        traj.hold(0.3)
        self._t_clip = []
        anchor = fixed[:2]
        for k in range(3):
            s = CLIP_MOUTH[k]
            x = slots[k, 0] + SWEEP_AHEAD
            pre = np.array([x, s * SWEEP_SIDE])
            post = np.array([x, -s * SWEEP_SIDE])
            yaw_pre = math.atan2(pre[1] - anchor[1], pre[0] - anchor[0])
            yaw_post = math.atan2(post[1] - slots[k, 1], post[0] - slots[k, 0])
            t0 = traj.end_time
            traj.add(
                _script.pose(np.r_[pre, 0.0], _script.rot_z(yaw_pre)),
                (1.4 if k == 0 else 1.2) / speed,
                _script.lateral_bump(rng, 0.003),
            )
            traj.add(_script.pose(np.r_[post, 0.0], _script.rot_z(yaw_post)), 1.4 / speed)
            self._t_clip.append((t0, traj.end_time))
            anchor = slots[k, :2]
        traj.hold(0.4)
        self._traj = traj
        self._t_end = traj.end_time
        self._slots = slots
        self._z0 = T0[2, 3]

    def _clip_now(self, t_s: float) -> int:
        for k, (_, t1) in enumerate(self._t_clip):
            if t_s < t1:
                return k
        return 2

    def act(
        self, t_s: float, physics: TaskPhysics, obs: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        if self.source == "observed":
            if obs is not self._last_obs:
                self._last_obs = obs
                self._sum += obs[9:21]
                self._n += 1
            est = (self._sum / self._n)[3:].reshape(3, 3)
        else:
            est = self._slots
        k = self._clip_now(t_s)
        if k != self._k:
            if self.source == "privileged":
                # Start the next clip at the height that routed this one (the same cable sags
                # alike at the next clip): the hand's reference stays continuous.
                self._lift[k] = self._lift[self._k]
            self._k = k
        if self.source == "privileged" and t_s >= self._t_servo:
            # At 50 Hz (a cable state read costs ~50 µs; the 500 Hz tick has no time for it).
            self._t_servo = t_s + SERVO_PERIOD_S
            h = self.task.cable_height_at_clip(physics, k)
            if h is not None and abs(h) < 0.03:
                # Servo the hand so the span crosses the clip at the slot's centre (a cable
                # more than 3 cm off is not near the clip: nothing to servo on).
                lift = self._lift[k] - SERVO_GAIN_PER_S * SERVO_PERIOD_S * h
                self._lift[k] = min(max(lift, -MAX_LIFT_M), MAX_LIFT_M)
        T = self._traj.at(t_s)
        out = self._T
        out[:3, :3] = T[:3, :3]
        out[:2, 3] = T[:2, 3] + (est[k, :2] - self._slots[k, :2])
        out[2, 3] = est[k, 2] + self._lift[k]
        self.done = t_s >= self._t_end
        return out, self._wref
