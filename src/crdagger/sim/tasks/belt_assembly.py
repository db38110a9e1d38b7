"""belt-assembly: thread a closed belt held by the gripper onto a small and a big pulley (paper
§5.1, Fig. "Belt Assembly Task", part of the NIST board assembly challenge; 32 rollouts over 4
board positions × 4 grasp locations). Issue 13, items 1-2: the scene, the cases, the stage
predicates, the physics checks and the privileged expert work, are tested and registered
(``crdagger tasks``, ``collect``); see "Not yet" for what is open.

Scene and why (each choice made from the paper's description and physics, before any policy ran):

- Board horizontal, pulley axes vertical, the gripper working from above (the NIST task board
  lies on the table). The big pulley's centre is 120 mm from the small one's along +x.
- Small pulley: groove radius 15 mm from the board surface up to 6 mm, one top flange (radius
  20 mm, 2 mm thick): the board is its lower flange, so a belt lying on the board slides into
  its groove when pulled (stage 1 needs no lifting).
- Big pulley: a solid base (radius 35 mm) up to 10 mm above the board whose top is the lower
  flange, groove radius 30 mm from 10 to 16 mm, top flange 16-18 mm (radius 35 mm). The groove
  is the paper's "slot": the belt (4 mm thick) has 1 mm of play in the 6 mm groove. The
  design meant a fingertip ~3 mm off to miss it (on the top flange, or against the base);
  MEASURED, this belt slots far outside that (see "Expert and stand-in"). (A first
  version stood the pulley on a thin post: the loop lying on the board slid under its lower
  flange and wrapped the post.)
- The grooves are at different heights (centres 3 mm and 13 mm above the board): a belt pulled
  upward at the small pulley is held by one 2 mm flange only, so pulling it the wrong way
  (too high) tilts it over that flange — the paper's "belt slippage" — while the right pull
  keeps it under the flange.
- Belt: a closed round-section belt, ``flexcomp dim=1 type=circle`` (MuJoCo 4.0), 4 mm thick,
  ``BELT_VERTICES`` vertices, rest length = the seated path on both grooves + 1.5 %
  (``BELT_SLACK``): nearly inextensible (``<edge equality="true">``, solref 2 ms), the slack
  lets the gripper hold it ~5 mm outside a groove. Bending: E = 4e7 Pa (a polyurethane
  round belt) with ``section="circle"``, damping 5 ms: EI = 5e-4 N·m². MEASURED on MuJoCo
  4.0.1 (session 5, /tmp/belt5/cant.py, circ.py): the bending acts in the grasp. Three
  ``connect`` equalities as stiff as the grasp's (solref 2 ms) clamp a rod as a ``<pin>``
  does: a 0.2 m cantilever of this section sags 85.6 mm held by them, 85.2 mm pinned (with
  MuJoCo's default 20 ms solref the clamp gives way, its three vertices 5-9 mm apart in height,
  and the rod hangs 224 mm: the "bends freely unless pinned" an earlier session recorded was
  that soft clamp). This belt held by the task's grasp keeps its round shape in the air (lowest
  point 72 mm below the fingers; 173 mm with E = 0). So the piece near the fingers is stiff, as
  the paper's belt is near the gripper; a circle flex gets no twist hinges.
- Integrator ``discrete`` (flex elasticity refuses implicit/implicitfast; Euler blew up,
  DESIGN.md §8), dt 1 ms (a belt dragged at 2 ms tunnelled), two physics steps per 2 ms
  control period. Belt contact solref 2 ms, solimp "0.999 0.9999 0.001" (did not tunnel).
- Grasp: three ``connect`` equalities from the three grasped belt vertices to the tool tip
  (the fin-ray fingers hold a ~2.5 cm piece); released by setting ``eq_active`` to 0. The
  fingers do not collide (the equalities carry the grasp force, so the wrist sensor reads the
  belt's pull). Release is physical: the fingers hold the belt by friction, so a pull along the
  finger axis (the belt pulling the tool down, the tool going up) above ``GRASP_HOLD_N``
  strips the belt from the fingers — any policy that pulls up releases it, none is told.
  Only that direction releases: a belt pushed up slides toward the palm, which stops it, and a
  pull along the belt would slide it through the fingers (not modelled: the grasped piece is
  fixed). Checked at the stage rate (50 Hz) in :meth:`BeltAssemblyTask.update_history`, the
  only per-tick hook a task has.
- Why ``GRASP_HOLD_N`` = 6 N (chosen from the grasp's physics and the forces measured with an
  unbreakable grasp, before any learned policy ran; was 4 N). The paper releases the belt by
  pulling up, without opening the gripper, so the hold must lie between the largest pull of a
  correct threading and the pull a seated belt resists. MEASURED (test cases 0, 11, 25, expert
  and stand-in, hold = ∞): before the pull-up the belt pulls the fingers down by 0.1-3.2 N
  (3.2 N: a belt snagging a flange rim on the way), during the 4 cm pull-up by 8.6-10.9 N
  (bounded by the arm's 1000 N/m compliance). 6 N is the middle of that window (geometric
  mean of 3.2 and 10.9) and a light pinch: two silicone pads on polyurethane (μ ≈ 0.5) at 6 N
  grip. 4 N sat 0.8 N above a snag's pull, so a brush against a rim stripped the belt.
- Orientation stiffness for this task: the authors' 25 N·m/rad (``ORIENTATION_STIFFNESS``).
  :meth:`BeltAssemblyTask.admittance` returns the runtime's gains with it on the three
  rotational axes, and every episode's controller is built through it (``Task.admittance``;
  the other tasks keep the runtime's 70 N·m/rad). Measured both ways below.

Test cases (32): 4 board positions × 4 grasp locations × 2 rollouts (each rollout its own seed:
perception bias, start pose). A grasp location is where on the loop the gripper holds the belt
(angle of the grasped point from the pulleys' line, ±8° and ±20°), which makes the two strands
unequal. Training cases: board anywhere in the same area, any grasp angle in ±20°.

Observation (``obs_fields``, 15 floats): ``tool_pose9`` (9; 0.1 mm / 1 mrad noise),
``small_groove`` (3) and ``big_groove`` (3): the groove centres estimated by a camera, per-episode
bias N(0, 1 mm) in x, y and N(0, 2.5 mm) in z (a thin belt over a pulley seen from a wrist camera
is "visually ambiguous" in height, paper §5.2), per-frame noise 0.5 mm.

The start: the loop lies on the board around the small pulley, as if dropped over it, grasped
at the point facing the big pulley. (A loop hanging from the fingers was the first plan, given
up on the belief that the grasped belt had no bending stiffness; measured since, it has, above.
The start on the board stays: the stages and the expert are built on it.)

Expert and stand-in, measured (all 32 test cases, case ``i`` run as
``run_episode(task, case, task.expert(case, default_rng(i), source, use_force), seed=i)``):

- Session 5, with this task's 25 N·m/rad (what every belt episode now runs with):
  privileged expert 31/32, position-only stand-in 32/32. The expert's failure (case 6) is
  ``not seated``: released and in both grooves (159°, 200°) but a strand still sliding at
  0.65 m/s when the episode ends, the failure the stand-in had at 70 N·m/rad below.
  Neither of the paper's two failure modes (:meth:`BeltAssemblyTask.failure_mode`) occurs.
- Sessions 3-4, at the runtime's 70 N·m/rad (the gains ``run_episode`` still uses): privileged
  expert 32/32; position-only stand-in (``source="observed"``,
  ``use_force=False``) 30/32. Both stand-in failures (cases 22, 29) reach ``tightened``, are
  released in the pull-up and lie in both grooves, but a strand is still sliding into place
  when the episode ends (0.26-0.89 m/s; at rest and seated 0.1 s later): at 6 N the release
  comes later in the pull-up. Neither is a failure mode of the paper. (With 4 N and the same
  plan: 32/32 and 32/32.)
- The first version's stand-in failed 8/32, all by the belt stripped from the fingers at
  stage 1 — an artefact of its plan, not of perception: (a) it added the *big* groove's
  estimate (height bias σ 2.5 mm) to the pull along the board, so the belt was dragged into
  the board or up under the small pulley's flange (fixing only this: 29/32); (b) its lift
  from the board ran straight to the slot at the slot's radius, inside the big pulley's
  flange, so the belt hanging below the fingertip caught the big pulley (the expert's one
  failure, case 25, and the other 3 stand-in failures, cases 11, 17, 25: the belt ~21° into
  the big groove and the small pulley wrapped only ~37° when the pull passed the hold at
  t ≈ 2.2-2.8 s; in the expert's case 25 the fingertip was then 40 mm from the big axis at
  the top flange's height). The plan now follows the
  perception it would really have (pull: the small pulley's estimate and the tool's own
  height; slot: the big groove's estimate) and enters the slot from the side (below).
- Neither failure mode of the paper shows at the task's bias, and the earlier explanation
  (a belt limp past the fingers) was wrong: the grasp does clamp it (above). MEASURED at
  25 N·m/rad (stand-in, the big groove's height estimate forced off by a fixed amount, cases 0
  and 6): -4..+5 mm succeed on both; +6 mm misses on case 0 (succeeds on 6) and +8 mm on
  case 0 (the belt held over the top flange, never in the groove over 30°: the paper's
  "missing the slot by going too high above the pulley", here ``missed slotting``); -6 mm
  fails on case 6 (the belt comes off both pulleys; case 0 succeeds, even at -8 mm). So
  failures begin about 6 mm off either way, 2.4 σ of the 2.5 mm bias (1.6 % of episodes).
- Why the window is that wide, traced (case 0, bias 0, belt vertex 0 = the fingertip): the
  fingertip rides 5-7 mm above the groove centre through the whole orbit, ON the top flange,
  at any estimate below about +6 mm. The expert's plan holds the grasped 24 mm piece across
  the groove (radially: the loop's held end is perpendicular to its strands), so its inner
  end, 12 mm inside the fingertip, lies on the top flange whatever the height, and lifts the
  compliant fingertip (3-7 N up): over -6..+5 mm of estimate the fingertip moved only
  ~0.3 mm per mm. The belt behind the fingers is pulled into the groove by the strand from
  the lower small pulley, and the held piece drops in when released. The height decides
  only once the fingertip clears the top flange (belt centre 7 mm over the groove centre:
  half the groove + the flange + the belt's radius).
- Tried and measured, not kept (expert, cases 0, 6, 11, 25 N·m/rad): the held piece turned
  along the groove at the slot (yaw 90°, and the orbit yawing with it), so that it, not the
  belt behind it, meets the slot: it then enters the slot at the right height (vertex 0
  0.5 mm under the groove centre), but the other half of the loop must turn back at the
  fingers and this 4 mm belt's bending (EI 5e-4 N·m²) drags the loop off the small pulley:
  expert 1/3 (yaw 60°: 0/3, 45°: 0/1, -90°: 0/3). With a thinner softer belt (3 mm, 10 MPa,
  5 mm grooves, 1.5 s settle): 0/3 (off the small pulley, or sliding at 0.4-0.6 m/s at the
  end). A 0.5 % slack (radial hold, cases 0, 6, 11, 25): 0/4, all tightened, none seated at
  the end. A height-critical slot needs a plan in which the held piece meets the slot
  lengthwise without that hairpin. Probed: holding the belt at its +y strand (grasp angle
  80-94°, the piece along the strand and so along the groove at the slot, no turn): 1 of 2
  expert episodes succeeded with this plan's pull (to 70, 30 mm), 0 of 8 with pulls to
  (90, 30) or (80, 0) mm, the loop slipping over the small pulley's one flange as the strand
  is lifted (the paper's slippage, made by the plan). Making that work means new grasp
  locations for the test cases and a new pull, so it is left open.

Speed (this machine, 2 cores shared with other jobs; MuJoCo 4.0.1, 32 vertices, nv 108; dt
1 ms, so an episode's physics steps are its simulated time / 1 ms): a whole expert episode
(7.7-9 s simulated) costs 3.2-4.1 s of CPU, 2.0-2.5 k physics steps per CPU second with the
500 Hz admittance loop, 2-2.5× real time per core (session 5, load average 8 on the 2 cores:
wall 10-14 s per episode then, 27 s on average over the 32-case runs beside another run; an
earlier session, quieter: ~3 s wall). (The earlier "15.3 k physics steps" for a 7.7 s episode
counted two per millisecond.) ``crdagger collect --mode expert --task belt-assembly
--episodes 10``: 10/10, 44 s for the 10 episodes (56 s with start-up and tracking), other jobs
running (session 4).

The simulated human's cue (:class:`crdagger.human.cues.BeltCue`): lifts or lowers a belt held
outside the slot's height and presses it toward the pulley. MEASURED: on case 8 with its
height estimate 12.7 mm too low (bias σ 6 mm) the stand-in alone stops at
``slotted_on_big_pulley``; corrected it reaches ``tightened``, but after the release the belt
slides off the big pulley, so the episode still fails. Cause, traced (session 5): while the
person holds the fingertip at the groove's height the belt's tension pulls it in to 26-27 mm
from the axis, inside the rim, and the belt ahead of the fingers (vertices 2-6) is lying ON
the top flange (centres 20 mm over the board: flange top + belt radius) while the held piece
is in the groove; at 7.46 s a vertex sits 0.1 mm inside the rim between the flange's faces
(the corrected :meth:`BeltAssemblyTask.tunnelled` flags it), and after the release that
part is not in the groove and draws the rest off (wrap 164° → 133° in 1 s). Pressing only
until the slot is found changed nothing (the press was already off: the belt was 43° in the
groove before the correction began). So the cue's height correction is not what the paper's
person does for a belt whose leading part is over the flange; at the task's 2.5 mm bias it
corrects nothing (cases 0, 5, 6, 10).

The learned base (session 7; physics and plan unchanged since session 5, so nothing here was
chosen with a learned policy's result in view): 405 expert demos (``crdagger collect --mode
expert --task belt-assembly --episodes 405``: 1,892 s, the expert seated 400), the diffusion
base at the gear's ~4.4 k fit steps (``crdagger train --method base --task belt-assembly --lr
1e-3 --epochs 18``: 16 min on one thread). On the 32 test cases (``crdagger eval --task
belt-assembly``, seed 0): on the small pulley 20/32, slotted 10/32, tightened 3/32, **seated
2/32 = 6% [2%, 20%]** (the paper's base: 15.6%). Its failures (``failure_mode``): not on the
small pulley 12, **missed slotting 10, slippage 7**, not seated 1 — the paper's two failure
modes are 17 of its 30 failures. They come from imitation error (the base's own heights and
pulls), not from the perception bias alone, which the stand-in (31/32, same estimates) shows
to be tolerated. The privileged expert and the stand-in on the same 32 cases: 31/32 each, the
one failure of each ``not seated``.

Not yet (issue 13): a height-critical slot for a position-only *scripted* policy (the measured
window is ±6 mm of estimate, above, and the plan change it needs is open); a cue for a belt whose
leading part lies on the flange, and for a belt never threaded over the small pulley (the
learned base's most frequent failure; the cue corrects heights at the big pulley only).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from crdagger import geometry
from crdagger.control import AdmittanceConfig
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

# Geometry [m], relative to the board's top surface (z) and the small pulley's axis (x, y).
BOARD_TOP = 0.02
BELT_RADIUS = 0.002
PULLEY_DISTANCE = 0.12
FLANGE_OVERHANG = 0.005
FLANGE_THICKNESS = 0.002
SMALL_RADIUS = 0.015
SMALL_GROOVE = (0.0, 0.006)  # groove z range above the board (the board is its lower flange)
BIG_RADIUS = 0.030
BIG_GROOVE = (0.010, 0.016)
BELT_SLACK = 0.015
BELT_VERTICES = 32
BELT_MASS_KG = 0.006
BELT_YOUNG_PA = 4.0e7
GRASP_HOLD_N = 6.0
"""Largest pull along the finger axis [N] the fin-ray fingers hold by friction (why 6 N: the
module docstring, "Grasp")."""
ORIENTATION_STIFFNESS = 25.0
"""The authors' orientation stiffness for this task [N·m/rad]."""
FAILURE_MODES = ("not on the small pulley", "missed slotting", "slippage", "not seated")
"""What :meth:`BeltAssemblyTask.failure_mode` names a failed episode by (the paper's two failure
modes, §5.2, and the two other ways an episode can end)."""
SEATED_WRAP_RAD = math.radians(120.0)
"""Arc of a groove the belt must lie in to count as seated on that pulley."""
SLOTTED_WRAP_RAD = math.radians(30.0)
MAX_STRETCH = 0.03
"""Stretch bound of the physics check (belt length / rest length - 1)."""

BOARD_POSITIONS = ((0.0, 0.0), (0.05, 0.03), (-0.04, 0.04), (0.03, -0.05))
"""Board positions of the test cases (x, y) [m] (the paper's four)."""
GRASP_ANGLES_DEG = (-20.0, -8.0, 8.0, 20.0)
"""Grasp locations of the test cases (the paper's four)."""


def seated_length(r1: float, r2: float, c: float) -> float:
    """Length of an open belt path around two circles of radii ``r1``, ``r2`` [m] whose centres
    are ``c`` apart (two tangent strands plus both arcs)."""
    a = math.asin((r2 - r1) / c)
    return 2.0 * math.sqrt(c * c - (r2 - r1) ** 2) + math.pi * (r1 + r2) + 2.0 * (r2 - r1) * a


def groove_centre_z(which: str) -> float:
    lo, hi = SMALL_GROOVE if which == "small" else BIG_GROOVE
    return BOARD_TOP + 0.5 * (lo + hi)


BELT_REST_LENGTH = seated_length(
    SMALL_RADIUS + BELT_RADIUS, BIG_RADIUS + BELT_RADIUS, PULLEY_DISTANCE
) * (1.0 + BELT_SLACK)


@dataclass(frozen=True)
class BeltCase(Case):
    """Attributes (beyond :class:`Case`): ``board_xy`` [m] (the small pulley's axis),
    ``grasp_angle_deg``: where on the loop the gripper holds the belt (angle of the grasped
    point around the loop's centre from the pulleys' line), ``start_offset_m``: TCP start
    jitter applied by the expert's first move [m]."""

    board_xy: tuple[float, float] = (0.0, 0.0)
    grasp_angle_deg: float = 0.0
    start_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass
class BeltNoise(PerceptionNoise):
    """The belt's perception model (std devs) [m, rad]: a larger height bias than the gear's."""

    bias_z_m: float = 0.0025


def _gripper_tool() -> ToolSpec:
    geoms = "\n".join(
        [
            '<geom name="stem" type="capsule" fromto="0 0 0 0 0 -0.04" size="0.008" mass="0.05" '
            'contype="0" conaffinity="0" rgba="0.5 0.5 0.55 1"/>',
            '<geom name="finger_l" type="box" pos="0 0.006 -0.05" size="0.008 0.002 0.012" mass="0.025" '
            'contype="0" conaffinity="0" rgba="0.9 0.5 0.1 1"/>',
            '<geom name="finger_r" type="box" pos="0 -0.006 -0.05" size="0.008 0.002 0.012" mass="0.025" '
            'contype="0" conaffinity="0" rgba="0.9 0.5 0.1 1"/>',
        ]
    )
    return ToolSpec(
        geoms_xml=geoms,
        tcp_pos_m=(0.0, 0.0, -0.06),
        handle_pos_m=(0.0, 0.0, -0.02),
        handle_mass_kg=0.05,
    )


def _pulley_xml(name: str, x: float, radius: float, groove: tuple[float, float], post: bool) -> str:
    lo, hi = groove
    t = FLANGE_THICKNESS
    rf = radius + FLANGE_OVERHANG
    parts = [
        f'<geom name="{name}_groove" type="cylinder" pos="0 0 {(lo + hi) / 2:.6f}" size="{radius:.6f} {(hi - lo) / 2:.6f}"/>',
        f'<geom name="{name}_flange_hi" type="cylinder" pos="0 0 {hi + t / 2:.6f}" size="{rf:.6f} {t / 2:.6f}"/>',
    ]
    if post:
        parts += [
            # A solid base up to the groove (its top is the lower flange): a belt lying on the
            # board cannot slip under it, and a belt brought too low presses against its side.
            f'<geom name="{name}_base" type="cylinder" pos="0 0 {lo / 2:.6f}" size="{rf:.6f} {lo / 2:.6f}"/>',
        ]
    body = "\n        ".join(parts)
    return f"""<body name="{name}" pos="{x:.6f} 0 {BOARD_TOP:.6f}">
        {body}
      </body>"""


def belt_loop_points(centre: np.ndarray, n: int, phase_rad: float) -> np.ndarray:
    """The belt's flexcomp circle ``(n, 3)``: vertex ``k`` at angle ``phase + 2πk/n``."""
    r = BELT_REST_LENGTH / (2 * math.pi)
    a = phase_rad + 2 * math.pi * np.arange(n) / n
    return np.stack(
        [centre[0] + r * np.cos(a), centre[1] + r * np.sin(a), np.full(n, centre[2])], 1
    )


class BeltAssemblyTask(Task):
    name: ClassVar[str] = "belt-assembly"
    description: ClassVar[str] = (
        "thread a held closed belt over a small pulley, slot it on a big one, wrap it 180° and release"
    )
    stages: ClassVar[tuple[str, ...]] = (
        "on_small_pulley",
        "slotted_on_big_pulley",
        "tightened",
        "released_seated",
    )
    measured_speed: ClassVar[str] = (
        "privileged expert: 2.0-2.5 k physics steps/s in the 500 Hz loop, 3.2-4.1 s of CPU per 7.7-9 s episode (session 5, loaded 2-core machine); 405 expert demos collected at 4.7 s wall per episode beside one other job (session 7)"
    )
    why_position_only_fails: ClassVar[str] = (
        "Two failure modes (paper §5.2). Missed slotting: the big pulley's groove height comes from a "
        "camera estimate biased by ~2.5 mm (σ) in height, while the belt has 1 mm of play in the 6 mm "
        "groove; a few mm off, the belt lands on the top flange or under the lower one. A finger that "
        "touches the flange feels it (an upward or downward force), which a force-aware policy reads "
        "as 'move along the pulley until the slot is found'. Belt slippage: the small pulley holds the "
        "belt under one 2 mm flange; pulled upward too far (the wrong way) the belt tilts over it and "
        "slips off, which the growing belt tension announces before it happens. "
        "MEASURED here: the scripted position-only stand-in shows neither at the 2.5 mm bias (the slot "
        "tolerates about ±6 mm of height estimate: the held piece rides on the top flange below "
        "that), while the learned diffusion base (405 demos, 2/32 seated) ends 10 of its 32 test "
        "episodes in missed slotting and 7 in slippage (the module docstring has both)."
    )
    obs_fields: ClassVar[tuple[tuple[str, int], ...]] = (
        ("tool_pose9", 9),
        ("small_groove", 3),
        ("big_groove", 3),
    )
    case_type: ClassVar[type[Case]] = BeltCase
    training: ClassVar[TrainingDefaults] = TrainingDefaults(
        demos=405, base_epochs=18, base_lr=1e-3, corrections=50, residual_epochs=40
    )
    """The paper's 405 demos (session 7: collected in 1,892 s, 4.7 s wall an episode beside
    another job; the expert seated 400 of them) and the gear's measured ~4.4 k base fit steps:
    18 epochs of 245 steps = 4,410 (4,400 ran, 4.5 steps/s on one thread, 16 min); the
    residual's 40 epochs as on the gear and book."""
    camera: ClassVar[dict[str, Any]] = {
        "lookat": (0.06, 0.0, 0.03),
        "distance": 0.35,
        "azimuth": 120.0,
        "elevation": -40.0,
    }

    def __init__(
        self,
        config: TaskConfig | None = None,
        noise: BeltNoise | None = None,
        n_vertices: int = BELT_VERTICES,
    ):
        super().__init__(config)
        self.noise = noise or BeltNoise()
        if n_vertices < 12:
            raise ValueError(f"n_vertices must be >= 12, got {n_vertices}")
        self.n_vertices = n_vertices

    @classmethod
    def default_config(cls) -> TaskConfig:
        return TaskConfig(duration_s=14.0, settle_s=0.5, n_test_cases=32, test_seed=5_000)

    # -- cases -------------------------------------------------------------------------------
    def _make_test_cases(self, rng: np.random.Generator) -> list[Case]:
        out: list[Case] = []
        n = self.config.n_test_cases
        for i in range(n):
            cond = i // 2  # two rollouts of each of the 16 conditions, side by side
            b, g = (cond // 4) % 4, cond % 4
            out.append(
                BeltCase(
                    index=i,
                    seed=int(rng.integers(2**31)),
                    split="test",
                    family=f"board-{b}",
                    board_xy=BOARD_POSITIONS[b],
                    grasp_angle_deg=GRASP_ANGLES_DEG[g],
                    start_offset_m=_start_offset(rng),
                )
            )
        return out

    def sample_training_case(self, rng: np.random.Generator) -> Case:
        return BeltCase(
            index=-1,
            seed=int(rng.integers(2**31)),
            split="train",
            family="train",
            board_xy=tuple(float(x) for x in rng.uniform(-0.05, 0.05, 2)),
            grasp_angle_deg=float(rng.uniform(-20.0, 20.0)),
            start_offset_m=_start_offset(rng),
        )

    # -- scene -------------------------------------------------------------------------------
    def _grasped(self) -> tuple[int, int, int]:
        n = self.n_vertices
        return (n - 1, 0, 1)

    def scene_spec(self, case: BeltCase) -> SceneSpec:
        n = self.n_vertices
        bx, by = case.board_xy
        # The loop lies on the board around the small pulley (as if dropped over it), its
        # grasped vertex 0 on the side facing the big pulley, at the case's grasp angle.
        phase = math.radians(case.grasp_angle_deg)
        z = BOARD_TOP + BELT_RADIUS + 0.0002
        belt_solimp = "0.999 0.9999 0.001"
        world = f"""
    <body name="board" pos="{bx:.6f} {by:.6f} 0">
      <geom name="board_geom" type="box" pos="0.06 0 {BOARD_TOP / 2:.6f}" size="0.16 0.11 {BOARD_TOP / 2:.6f}" rgba="0.3 0.35 0.4 1"/>
      {_pulley_xml("small", 0.0, SMALL_RADIUS, SMALL_GROOVE, post=False)}
      {_pulley_xml("big", PULLEY_DISTANCE, BIG_RADIUS, BIG_GROOVE, post=True)}
    </body>
    <flexcomp name="belt" type="circle" count="{n + 1} 1 1" spacing="{BELT_REST_LENGTH / n:.7f} 1 1" dim="1"
              radius="{BELT_RADIUS}" mass="{BELT_MASS_KG}" pos="{bx:.6f} {by:.6f} {z:.6f}"
              euler="0 0 {phase:.6f}" rgba="0.1 0.1 0.1 1">
      <edge equality="true" solref="0.002 1" solimp="{belt_solimp}"/>
      <elasticity young="{BELT_YOUNG_PA:.6g}" shear="{BELT_YOUNG_PA / 2.6:.6g}" damping="0.005" section="circle"/>
      <contact condim="3" solref="0.002 1" solimp="{belt_solimp}" friction="0.3" selfcollide="none"/>
    </flexcomp>"""
        grip = "".join(
            f'<connect name="grip{j}" body1="belt_{k}" body2="tip" anchor="0 0 0" solref="0.002 1"/>'
            for j, k in enumerate(self._grasped())
        )
        spec = SceneSpec(
            tool=_gripper_tool(),
            world_xml=world,
            extra_xml=f"<equality>{grip}</equality>",
            timestep_s=0.001,
            integrator="discrete",
        )
        return spec

    def make_physics(self, case: Case, servo=None) -> TaskPhysics:
        # The grasp's connect anchors are fixed at compile time from qpos0, so the tool must
        # start at the grasped vertex: compile once, move the tool there, recompute the anchors.
        physics = super().make_physics(case, servo)
        self._place_grasp(physics)
        return physics

    def _tcp_start(self, case: BeltCase) -> np.ndarray:
        r = BELT_REST_LENGTH / (2 * math.pi)
        phase = math.radians(case.grasp_angle_deg)
        bx, by = case.board_xy
        return np.array(
            [bx + r * math.cos(phase), by + r * math.sin(phase), BOARD_TOP + BELT_RADIUS + 0.0002]
        )

    def _place_grasp(self, physics: TaskPhysics) -> None:
        import mujoco

        m, d = physics.model, physics.data
        case: BeltCase = physics.case  # type: ignore[assignment]
        physics.robot.reset(
            _script.pose(self._tcp_start(case), _script.rot_z(math.radians(case.grasp_angle_deg)))
        )
        mujoco.mj_forward(m, d)
        tip = physics.ids["tip"]
        R = d.xmat[tip].reshape(3, 3)
        for j, k in enumerate(self._grasped()):
            e = physics.ids[f"grip{j}"]
            v = d.xpos[physics.ids["vert_body"][k]]
            m.eq_data[e, 0:3] = 0.0
            m.eq_data[e, 3:6] = R.T @ (v - d.xpos[tip])

    def _resolve_ids(self, physics: TaskPhysics) -> None:
        import mujoco

        m, ob = physics.model, mujoco.mjtObj
        name2id = mujoco.mj_name2id
        physics.ids["tcp"] = name2id(m, ob.mjOBJ_SITE, "tcp")
        physics.ids["tip"] = name2id(m, ob.mjOBJ_BODY, "tip")
        physics.ids["small"] = name2id(m, ob.mjOBJ_BODY, "small")
        physics.ids["big"] = name2id(m, ob.mjOBJ_BODY, "big")
        f = name2id(m, ob.mjOBJ_FLEX, "belt")
        adr, n = int(m.flex_vertadr[f]), int(m.flex_vertnum[f])
        physics.ids["belt_vert_adr"], physics.ids["belt_n"] = adr, n
        physics.ids["vert_body"] = [int(m.flex_vertbodyid[adr + k]) for k in range(n)]  # type: ignore[assignment]
        for j in range(3):
            physics.ids[f"grip{j}"] = name2id(m, ob.mjOBJ_EQUALITY, f"grip{j}")
        # Belt vertex dofs: every vertex body has three slides.
        physics.ids["belt_qpos"] = [
            int(m.jnt_qposadr[m.body_jntadr[b]]) for b in physics.ids["vert_body"]
        ]  # type: ignore[assignment,index]
        physics.ids["belt_qvel"] = [
            int(m.jnt_dofadr[m.body_jntadr[b]]) for b in physics.ids["vert_body"]
        ]  # type: ignore[assignment,index]

    def reset(self, physics: TaskPhysics, rng: np.random.Generator) -> None:
        import mujoco

        case: BeltCase = physics.case  # type: ignore[assignment]
        d = physics.data
        # The belt back to its compiled (rest) loop, at rest, grasped.
        mujoco.mj_resetData(physics.model, d)
        physics.robot.reset(
            _script.pose(self._tcp_start(case), _script.rot_z(math.radians(case.grasp_angle_deg)))
        )
        self.set_grasp(physics, True)
        mujoco.mj_forward(physics.model, d)
        crng = np.random.default_rng(case.seed)
        nz = self.noise
        physics.episode["groove_bias"] = {
            k: np.array(
                [
                    crng.normal(0, nz.bias_xy_m),
                    crng.normal(0, nz.bias_xy_m),
                    crng.normal(0, nz.bias_z_m),
                ]
            )
            for k in ("small", "big")
        }

    # -- grasp ---------------------------------------------------------------------------------
    def set_grasp(self, physics: TaskPhysics, on: bool) -> None:
        for j in range(3):
            physics.data.eq_active[physics.ids[f"grip{j}"]] = 1 if on else 0

    def grasped(self, physics: TaskPhysics) -> bool:
        return bool(physics.data.eq_active[physics.ids["grip0"]])

    def grasp_pull_n(self, physics: TaskPhysics) -> float:
        """How hard the belt pulls the fingers down along their axis [N] (world -z; the sum of the
        grasp equalities' forces on the tool)."""
        import mujoco

        d = physics.data
        grips = {physics.ids[f"grip{j}"] for j in range(3)}
        fz = 0.0
        # The rows of each connect are 3 consecutive efc rows (x, y, z in world); efc_force is
        # the force on body1 (the belt vertex) from the constraint, so the tool feels its negative.
        rows = [
            i
            for i in range(d.nefc)
            if d.efc_type[i] == mujoco.mjtConstraint.mjCNSTR_EQUALITY and int(d.efc_id[i]) in grips
        ]
        for b in range(0, len(rows), 3):
            fz += float(d.efc_force[rows[b + 2]])
        return fz

    # -- state ---------------------------------------------------------------------------------
    def belt_points(self, physics: TaskPhysics) -> np.ndarray:
        """Belt vertex positions ``(n, 3)`` [m] in world (a view of the flex state)."""
        a, n = physics.ids["belt_vert_adr"], physics.ids["belt_n"]
        return physics.data.flexvert_xpos[a : a + n]

    def set_belt_points(self, physics: TaskPhysics, points: np.ndarray) -> None:
        """Place the belt vertices at ``points`` ``(n, 3)`` at rest (hand-made states; call
        ``mj_forward`` after). Vertex slides are relative to each vertex body's compiled position."""
        m, d = physics.model, physics.data
        for k, b in enumerate(physics.ids["vert_body"]):  # type: ignore[arg-type]
            q = physics.ids["belt_qpos"][k]  # type: ignore[index]
            v = physics.ids["belt_qvel"][k]  # type: ignore[index]
            d.qpos[q : q + 3] = np.asarray(points[k]) - m.body_pos[b]
            d.qvel[v : v + 3] = 0.0

    def groove_centre(self, physics: TaskPhysics, which: str) -> np.ndarray:
        """True groove centre ``(3,)`` [m] in world of the ``"small"`` or ``"big"`` pulley."""
        p = physics.data.xpos[physics.ids[which]].copy()
        lo, hi = SMALL_GROOVE if which == "small" else BIG_GROOVE
        p[2] += 0.5 * (lo + hi)
        return p

    def wrap_rad(self, physics: TaskPhysics, which: str, points: np.ndarray | None = None) -> float:
        """Arc of the pulley's groove the belt lies in [rad]: the angular span of the belt
        vertices inside the groove (radially within the flanges, between them in height),
        2π minus the largest empty gap; 0 with fewer than two vertices there."""
        pts = self.belt_points(physics) if points is None else points
        c = physics.data.xpos[physics.ids[which]]
        r_groove = (SMALL_RADIUS if which == "small" else BIG_RADIUS) + BELT_RADIUS
        lo, hi = SMALL_GROOVE if which == "small" else BIG_GROOVE
        rel = pts - c
        rad = np.hypot(rel[:, 0], rel[:, 1])
        inside = (
            (rad <= r_groove + FLANGE_OVERHANG - 0.0005)
            & (rel[:, 2] >= lo - 0.0005)
            & (rel[:, 2] <= hi + 0.0005)
        )
        if inside.sum() < 2:
            return 0.0
        ang = np.sort(np.arctan2(rel[inside, 1], rel[inside, 0]))
        gaps = np.diff(np.concatenate((ang, ang[:1] + 2 * math.pi)))
        return float(2 * math.pi - gaps.max())

    def stretch(self, physics: TaskPhysics) -> float:
        """Belt length / rest length - 1 (a closed polyline through the vertices)."""
        p = self.belt_points(physics)
        seg = np.diff(np.vstack((p, p[:1])), axis=0)
        return float(np.linalg.norm(seg, axis=1).sum() / BELT_REST_LENGTH - 1.0)

    def tunnelled(self, physics: TaskPhysics) -> bool:
        """A belt vertex or edge midpoint inside a pulley's solid (groove core, a flange, the
        post): the belt passed through it rather than around it."""
        p = self.belt_points(physics)
        mid = 0.5 * (p + np.roll(p, -1, axis=0))
        q = np.vstack((p, mid))
        t = FLANGE_THICKNESS
        for which, r, (lo, hi), post in (
            ("small", SMALL_RADIUS, SMALL_GROOVE, False),
            ("big", BIG_RADIUS, BIG_GROOVE, True),
        ):
            rel = q - physics.data.xpos[physics.ids[which]]
            rad = np.hypot(rel[:, 0], rel[:, 1])
            z = rel[:, 2]
            solids = [(r, lo, hi), (r + FLANGE_OVERHANG, hi, hi + t)]
            if post:
                solids += [(r + FLANGE_OVERHANG, 0.0, lo)]
            for rs, z0, z1 in solids:
                # A centre inside the solid: deeper in it than the belt's own radius, which
                # contact never allows. (The first check, half a radius inside from every face,
                # left no room in a 2 mm flange: the flanges were never checked.)
                if np.any((rad < rs) & (z > z0) & (z < z1)):
                    return True
        return False

    def privileged(self, physics: TaskPhysics) -> dict[str, Any]:
        return {
            "tcp_pose": physics.robot.tcp_pose(),
            "belt_points": self.belt_points(physics).copy(),
            "small_groove": self.groove_centre(physics, "small"),
            "big_groove": self.groove_centre(physics, "big"),
            "wrap_small_rad": self.wrap_rad(physics, "small"),
            "wrap_big_rad": self.wrap_rad(physics, "big"),
            "grasped": self.grasped(physics),
            "stretch": self.stretch(physics),
            "contact_wrench_tcp": physics.robot.contact_wrench(),
        }

    # -- observations --------------------------------------------------------------------------
    def observe(self, physics: TaskPhysics, rng: np.random.Generator) -> np.ndarray:
        nz = self.noise
        T = physics.robot.tcp_pose()
        T[:3, 3] += rng.normal(0, nz.tool_pos_m, 3)
        T[:3, :3] = T[:3, :3] @ exp_so3(rng.normal(0, nz.tool_rot_rad, 3))
        out = [geometry.matrix_to_pose9(T)]
        for k in ("small", "big"):
            out.append(
                self.groove_centre(physics, k)
                + physics.episode["groove_bias"][k]
                + rng.normal(0, nz.frame_m, 3)
            )
        return np.concatenate(out)

    # -- stages --------------------------------------------------------------------------------
    def update_history(self, physics: TaskPhysics, history: StageHistory) -> None:
        # The grasp's friction limit (see the module docstring): the only physics event the task
        # owns, applied here because this is the task's per-tick hook.
        if self.grasped(physics) and self.grasp_pull_n(physics) > GRASP_HOLD_N:
            self.set_grasp(physics, False)
        ws, wb = self.wrap_rad(physics, "small"), self.wrap_rad(physics, "big")
        history.peak("wrap_big_peak_rad", wb)
        history.latch("on_small_pulley", ws >= math.radians(90.0))
        history.latch("slotted_on_big_pulley", ws >= math.radians(90.0) and wb >= SLOTTED_WRAP_RAD)
        history.latch("tightened", ws >= SEATED_WRAP_RAD and wb >= math.radians(150.0))

    def is_seated(self, physics: TaskPhysics) -> bool:
        """Released and seated: no grasp, the belt in both grooves over ≥ 120°, at rest."""
        if self.grasped(physics):
            return False
        vel = physics.data.qvel[np.asarray(physics.ids["belt_qvel"])[:, None] + np.arange(3)]  # type: ignore[index]
        return bool(
            self.wrap_rad(physics, "small") >= SEATED_WRAP_RAD
            and self.wrap_rad(physics, "big") >= SEATED_WRAP_RAD
            and float(np.abs(vel).max()) < 0.05
        )

    def final_stage_reached(self, physics: TaskPhysics) -> bool:
        return self.is_seated(physics)

    def failure_mode(self, physics: TaskPhysics, history: StageHistory) -> str | None:
        """Which failure an episode ended in (one of ``FAILURE_MODES``), judged on the end state
        and the stages latched while it ran; None when the belt is released and seated.

        - ``missed slotting`` (paper §5.2): on the small pulley but never in the big groove over
          ``SLOTTED_WRAP_RAD`` (the belt went over the top flange or stayed below the slot);
        - ``slippage`` (paper §5.2): slotted at some point, but at the end off a pulley again
          (under 90° of the small groove or under ``SLOTTED_WRAP_RAD`` of the big one);
        - ``not on the small pulley``: never threaded over the small pulley;
        - ``not seated``: in both grooves but not released, not at rest, or wrapped too little.
        """
        if self.is_seated(physics):
            return None
        if not history.reached["on_small_pulley"]:
            return FAILURE_MODES[0]
        if not history.reached["slotted_on_big_pulley"]:
            return FAILURE_MODES[1]
        if (
            self.wrap_rad(physics, "small") < math.radians(90.0)
            or self.wrap_rad(physics, "big") < SLOTTED_WRAP_RAD
        ):
            return FAILURE_MODES[2]
        return FAILURE_MODES[3]

    def admittance(self, config: AdmittanceConfig) -> AdmittanceConfig:
        """The runtime's admittance gains with this task's orientation stiffness
        (``ORIENTATION_STIFFNESS``, the authors' 25 N·m/rad for the belt) on the three rotational
        axes; everything else as given (the runtime builds every episode's controller through
        it)."""
        k = np.array(config.stiffness, dtype=float)
        k[3:] = ORIENTATION_STIFFNESS
        return dataclasses.replace(config, stiffness=k)

    # -- expert --------------------------------------------------------------------------------
    def expert(
        self,
        case: Case,
        rng: np.random.Generator,
        source: EstimateSource = "privileged",
        use_force: bool = True,
    ) -> Policy:
        return BeltExpert(self, rng, source=source, use_force=use_force)

    def seated_points(self, physics: TaskPhysics, lift_m: float = 0.0) -> np.ndarray:
        """A hand-made belt state ``(n, 3)``: the belt laid along the seated path in both grooves
        (arcs and the two tangent strands, heights interpolated), optionally lifted by
        ``lift_m`` at the big pulley (to make states above its top flange)."""
        n = physics.ids["belt_n"]
        s_c = self.groove_centre(physics, "small")
        b_c = self.groove_centre(physics, "big")
        b_c = b_c + np.array([0.0, 0.0, lift_m])
        r1, r2 = SMALL_RADIUS + BELT_RADIUS, BIG_RADIUS + BELT_RADIUS
        # Sample a dense path, then place vertices at equal arc length (the rest spacing).
        d = b_c[:2] - s_c[:2]
        c = float(np.linalg.norm(d))
        ex = d / c
        ey = np.array([-ex[1], ex[0]])
        a = math.asin((r2 - r1) / c)
        pts = []
        z1, z2 = s_c[2], b_c[2]
        # Big arc over the far side from the +y tangent to the -y tangent.
        for th in np.linspace(math.pi / 2 - a, -(math.pi / 2 - a), 200):
            pts.append(np.r_[b_c[:2] + r2 * (math.cos(th) * ex + math.sin(th) * ey), z2])
        for th in np.linspace(-(math.pi / 2 + a), -(3 * math.pi / 2 - a), 200):
            pts.append(np.r_[s_c[:2] + r1 * (math.cos(th) * ex + math.sin(th) * ey), z1])
        path = np.array(pts + pts[:1])
        seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
        s = np.concatenate(([0.0], np.cumsum(seg)))
        # Keep the belt's own spacing: the slack shows up as the vertices' spacing shrinking.
        targets = np.linspace(0.0, s[-1], n, endpoint=False)
        return np.stack([np.interp(targets, s, path[:, i]) for i in range(3)], 1)


def _start_offset(rng: np.random.Generator) -> tuple[float, float, float]:
    return tuple(float(x) for x in rng.uniform([-0.005, -0.005, 0.0], [0.005, 0.005, 0.005]))


class BeltExpert(Policy):
    """Scripted belt assembly, planned relative to the groove centres (privileged: true;
    ``source="observed"``: the running mean of the camera estimates, whose per-episode bias
    stays):

    1. pull the loop along the board toward the big pulley until it wraps the small pulley
       (planned on the small pulley's estimate, at the tool's own start height);
    2. lift 2 cm above the big groove and move beside the big pulley's +y side, outside its
       flanges (the plan's origin blends from the small pulley's estimate to the big one's);
    3. move down to the groove height, still outside the flanges, then radially in to 2 mm
       outside the groove bottom (the slot);
    4. orbit 180° around the big pulley (through its far side) at groove height, the tool
       yawing with the orbit, laying the belt into the groove;
    5. pull up 4 cm: the belt strips out of the fingers (``GRASP_HOLD_N``) and stays seated.

    ``use_force``: from step 3 on, the target wrench equals the vertical contact force the
    fingers feel (the belt lying on the top flange pushes them up), so the admittance
    controller does not let that push lift the fingertip out of the slot. Without it a
    position-only policy is lifted by F / K (about 7 mm at 1000 N/m).
    """

    def __init__(
        self,
        task: BeltAssemblyTask,
        rng: np.random.Generator,
        source: EstimateSource,
        use_force: bool,
    ):
        self.task, self.rng, self.source, self.use_force = task, rng, source, use_force
        self.done = False
        self._wref = np.zeros(6)
        self._T = np.eye(4)

    def reset(self, physics: TaskPhysics) -> None:
        rng = self.rng
        case: BeltCase = physics.case  # type: ignore[assignment]
        self._sum = np.zeros(6)
        self._n = 0
        self._last_obs = None
        self.done = False
        S = self.task.groove_centre(physics, "small")
        B = self.task.groove_centre(physics, "big")
        self._anchor = B.copy()  # planning frame origin: the (true) big groove centre
        self._small = S.copy()
        T0 = physics.robot.tcp_pose()
        speed = float(rng.uniform(0.85, 1.2))
        rel = lambda p: np.asarray(p, dtype=float) - B  # noqa: E731
        r = BIG_RADIUS + BELT_RADIUS + 0.002
        off = np.asarray(case.start_offset_m)
        traj = _script.PoseTrajectory(_script.pose(rel(T0[:3, 3]), T0[:3, :3]))
        pull = S + np.array([0.07, 0.03, 0.0]) + off
        pull[2] = T0[2, 3]
        traj.add(
            _script.pose(rel(pull), _script.rot_z(0.0)),
            1.5 / speed,
            _script.lateral_bump(rng, 0.004, pull - T0[:3, 3]),
        )
        self._t_pull = traj.end_time
        # Into the slot from the side, as a hand threads a belt into a groove: down beside the
        # pulley outside its flanges, then radially in at the (estimated) groove height. From
        # above at the slot's radius the belt would land on the top flange at any height
        # estimate, and the slot's height tolerance would never be tested.
        r_out = BIG_RADIUS + FLANGE_OVERHANG + BELT_RADIUS + 0.003
        traj.add(_script.pose([-0.01, r_out, 0.02]), 1.5 / speed)
        self._t_above = traj.end_time
        traj.add(_script.pose([0.0, r_out, 0.0]), 0.7 / speed)
        self._t_slot = traj.end_time
        traj.add(_script.pose([0.0, r, 0.0]), 0.6 / speed)
        n = 12
        t_orbit = float(rng.uniform(2.2, 2.8)) / speed
        for i in range(1, n + 1):
            th = math.pi / 2 - math.pi * i / n
            traj.add(
                _script.pose(
                    [r * math.cos(th), r * math.sin(th), 0.0], _script.rot_z(th - math.pi / 2)
                ),
                t_orbit / n,
            )
        self._t_up = traj.end_time
        up = traj.end_pose
        up[2, 3] += 0.04
        traj.add(up, 1.0 / speed)
        traj.hold(0.3)
        self._traj = traj
        self._t_end = traj.end_time

    def act(
        self, t_s: float, physics: TaskPhysics, obs: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        # The plan's origin is where the perception it relies on puts it: the pull along the
        # board follows the small pulley's estimate in x, y and the tool's own start height
        # (proprioception: the belt lies on the board in the fingers), everything from the
        # slot on follows the big groove's estimate; the lift in between (in the air) blends
        # the two, so a height bias acts where the real one does, at the big pulley's slot.
        B = self._anchor
        if self.source == "observed":
            if obs is not self._last_obs:
                self._last_obs = obs
                self._sum += obs[9:15]
                self._n += 1
            est = self._sum / self._n
            small = B + np.array([est[0] - self._small[0], est[1] - self._small[1], 0.0])
            big = est[3:6]
        else:
            small = big = self.task.groove_centre(physics, "big")
        w = min(1.0, max(0.0, (t_s - self._t_pull) / (self._t_above - self._t_pull)))
        origin = small + w * (big - small)
        T = self._traj.at(t_s)
        out = self._T
        out[:3, :3] = T[:3, :3]
        out[:3, 3] = T[:3, 3] + origin
        if self.use_force and self._t_slot <= t_s < self._t_up:
            # Hold the slot height against the belt's push: feel it as intended (tool z = world z).
            self._wref[2] = float(physics.robot.contact_wrench()[2])
        else:
            self._wref[2] = 0.0
        self.done = t_s >= self._t_end
        return out, self._wref
