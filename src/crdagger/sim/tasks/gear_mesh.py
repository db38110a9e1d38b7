"""gear-insert with meshing: the gear goes onto its axis *and* mates with a neighbouring gear
(paper §5.1: the gear is inserted "while mating it to a nearby gear"; its base fails by
"misaligning the gear with the axis and failing to mate with the nearby gear").

Everything of :mod:`crdagger.sim.tasks.gear_insert` (axis, bore, clearance, chamfer, cases,
perception) holds; this module adds the teeth. The un-meshed task stays registered as
``gear-insert-nomesh``, bit for bit what ``gear-insert`` was before meshing existed.

Geometry and why:

- Both gears: module 1 mm, 32 teeth, pitch radius 16 mm (the visual gear of the un-meshed
  task), so their axes are 32 mm apart; the neighbour sits on its own axis 32 mm along +x of
  the insertion axis, fixed (it does not turn: the issue's "fixed on its own axis").
- Teeth: one convex prism each (MuJoCo collides convex shapes only), a trapezoid in section
  with straight 20° flanks (a standard pressure angle) from the root circle (r − 1.25 m) to the
  tip circle (r + m). Real involutes would need many vertices; a trapezoid on a 32-tooth gear
  meshes statically once its teeth are thinned for curvature, which the backlash below fixes.
- Backlash 0.2 mm circumferential at the pitch circle (the slide-in window: the gear slides
  down only while its teeth sit within ±0.1 mm of the neighbour's gaps, measured on the pitch
  circle). Why 0.2 mm: spur pairs in general use run 0.05-0.3 mm of linear backlash, and a
  plastic gear needs the upper part of that range — nylon (MC901) swells by ~0.5 % at 2 %
  moisture and by 0.045 % per 10 °C (KHK's catalogue figures for plastic racks), i.e. up to
  0.16 mm on a 32 mm gear, which the backlash must absorb or the pair binds. The tooth half
  width at the pitch circle (0.659 mm) was solved for that window by a 2-D separating-axis
  check of the two tooth rows; ``tests/sim/test_task_gear_mesh.py`` checks the window in
  MuJoCo's own collision on hand-made states.
- A 0.1 mm × 45° chamfer on the inserted gear's leading (bottom) tooth edges, as moulded
  gears have. It adds 0.1 mm of capture per side (the slide-in window for a pressing gear is
  ±0.2 mm) and gives the only wrist torque about z that says which way to turn, near a gap; a
  flat top elsewhere gives none. The neighbour's tops are flat.
- The neighbour's teeth are 6 mm tall (its face width), so the inserted gear meets them with
  its bore 6 mm down the 12 mm axis (past ``started_on_axis`` at 2 mm): the axis holds it
  centred (0.3 mm clearance) and upright, and only its rotation decides whether it slides on.
  The bore's 0.3 mm play lets the gear shift sideways: a tangential shift adds to the phase
  (the error that matters is the tooth offset on the pitch circle, ``tooth_offset_m``).
- Collision filtering, so the teeth cost only what they must: inserted teeth (contype 2,
  conaffinity 0) touch only neighbour teeth (contype 0, conaffinity 2); the bore ring and the
  axis keep the default bits and never test against teeth. Only the neighbour's 5 teeth
  facing the insertion axis collide (the others are more than 0.3 mm beyond the inserted
  gear's tip circle at any allowed shift); its other 27 are drawn only.

Why position-only fails here as well: nothing observed gives the tooth phase (a camera at the
board's scale does not resolve a 0.1 mm offset of a 3 mm tooth pitch), and the initial phase
varies per case over a whole pitch. A policy that gets the bore onto the axis still lands its
teeth on the neighbour's tops about 7 times in 8 (a 0.4 mm window of a 3.14 mm pitch; the
bore's 0.3 mm sideways play shifts it at random) and presses there; it must turn about the
tool z axis under a light press until the teeth drop into the gaps — which is what the expert
does (knowing the phase) and what the simulated human does (twisting the handle:
:class:`crdagger.human.cues.GearCue`). The chamfer's torque points toward the nearest gap once
the teeth are within ~0.25 mm of it; further off, on the flat tops, the wrist reads no torque
about z.

Measured (session 5, 2 cores shared, load average 5-7):

- expert (``crdagger eval --policy expert``): 20/20 on the fixed test cases, every stage;
- position-only stand-in (``--policy degraded-expert``): fixed cases 4/20 on the axis, 0/20
  meshed (the un-meshed gear: 4/20 seated, the same 4); over three fresh lists
  (``--case-seed 7, 8, 9``) 14/60 on the axis, 1/60 meshed. Every other failure is the
  un-meshed gear's, on the axis rim before the teeth;
- stand-in + simulated human, delta (``crdagger collect --mode delta --policy degraded-expert
  --episodes 20``): 20/20 (26 corrections; the un-meshed gear 20/20 with 20);
- cost: closed loop ~3.2 k vs ~4.1 k physics steps/s for the un-meshed gear (median of 6
  interleaved expert episodes each; ~0.7 vs ~0.46 s wall per episode, 4.25 vs 3.95 s
  simulated); raw ``mj_step`` 24 k steps/s with the teeth pressed on the tops (13 contacts),
  131 k in free air (185 k un-meshed: the 64 extra geoms cost the broadphase little).

Stages: ``aligned_over_axis`` → ``started_on_axis`` → ``meshed`` (the teeth 1.5 mm into the
neighbour's gaps, centred on the axis, on a gap: a physics predicate, ``is_meshed``) →
``fully_seated``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from crdagger.sim.scene import SceneSpec, ToolSpec
from crdagger.sim.tasks import _script
from crdagger.sim.tasks.base import Case, EstimateSource, StageHistory, TaskConfig, TaskPhysics
from crdagger.sim.tasks.gear_insert import (
    AXIS_HEIGHT,
    BOARD_TOP,
    CLEARANCE,
    GEAR_THICKNESS,
    TCP_DROP,
    GearCase,
    GearExpert,
    GearInsertTask,
    _gear_tool,
)

MODULE = 0.001
N_TEETH = 32
PITCH_RADIUS = MODULE * N_TEETH / 2  # 16 mm
CENTRE_DISTANCE = 2 * PITCH_RADIUS
ROOT_RADIUS = PITCH_RADIUS - 1.25 * MODULE
TIP_RADIUS = PITCH_RADIUS + MODULE
PITCH_ANGLE = 2 * math.pi / N_TEETH
CIRCULAR_PITCH = PITCH_ANGLE * PITCH_RADIUS  # 3.14 mm
BACKLASH = 0.0002
"""Circumferential backlash at the pitch circle [m] (module docstring: why 0.2 mm)."""
FLANK_ANGLE = math.radians(20.0)
TOOTH_HALF_WIDTH = 0.000659
"""Half the tooth's chord at the pitch circle [m]: solved so the slide-in window is ±BACKLASH/2."""
TOOTH_CHAMFER = 0.0001
"""Chamfer on the inserted gear's leading tooth edges [m]."""
NEIGHBOUR_FACE = 0.006
"""Height of the neighbour's teeth above the board [m]."""
MESH_DEPTH = 0.0015
"""How far the teeth must be into the neighbour's gaps to count as meshed [m]."""
NEIGHBOUR_COLLIDING = 2
"""The neighbour's teeth within this many pitches of the line of centres collide."""
TOUCH_DZ = NEIGHBOUR_FACE - AXIS_HEIGHT
"""TCP height relative to the axis tip where the teeth meet the neighbour's tops [m] (-6 mm)."""
MESHED_DZ = TOUCH_DZ - MESH_DEPTH


def _tooth_section() -> list[tuple[float, float]]:
    """The tooth's section ``[(radial, tangential)]`` at full size, tooth along +x."""
    pts = []
    for rho, sign in ((ROOT_RADIUS, -1), (TIP_RADIUS, -1), (TIP_RADIUS, 1), (ROOT_RADIUS, 1)):
        h = TOOTH_HALF_WIDTH - (rho - PITCH_RADIUS) * math.tan(FLANK_ANGLE)
        pts.append((math.sqrt(rho * rho - h * h), sign * h))
    return pts


def _tooth_vertices(angle: float, z0: float, z1: float, chamfer_bottom: float) -> str:
    """Vertices of one tooth prism (section rotated to ``angle``, from ``z0`` to ``z1``), with
    its bottom flank and tip edges set back by ``chamfer_bottom`` (45°)."""
    c, s = math.cos(angle), math.sin(angle)
    layers = [(z0 + chamfer_bottom, 0.0), (z1, 0.0)]
    if chamfer_bottom > 0:
        layers.insert(0, (z0, chamfer_bottom))
    out = []
    for z, inset in layers:
        for x, y in _tooth_section():
            y = y - math.copysign(inset, y)
            x = x - inset if x > PITCH_RADIUS else x
            out.append(f"{x * c - y * s:.7f} {x * s + y * c:.7f} {z:.7f}")
    return " ".join(out)


def tooth_offset_m(gear_yaw_rad: float, gear_xy_m: np.ndarray, neighbour_phase_rad: float) -> float:
    """Tangential offset [m] on the pitch circle, at the line of centres, between the inserted
    gear's gap and the neighbour's tooth (0 = in line; wrapped to ± half a pitch).

    ``gear_yaw_rad``: the inserted gear's rotation about world z (its gaps sit at
    ``yaw + k·pitch``); ``gear_xy_m``: its centre relative to the insertion axis [m] (the
    bore's play: a shift along y moves its teeth along the mesh); ``neighbour_phase_rad``: the
    neighbour's rotation (its teeth face the axis at ``π + phase + k·pitch``). A neighbour
    rotated by φ puts its tooth at −r·φ along y, the gear's gap sits at r·yaw + y.
    """
    a = gear_yaw_rad + neighbour_phase_rad
    a = (a + PITCH_ANGLE / 2) % PITCH_ANGLE - PITCH_ANGLE / 2
    return float(PITCH_RADIUS * a + gear_xy_m[1])


@dataclass(frozen=True)
class GearMeshCase(GearCase):
    """Attributes (beyond :class:`GearCase`): ``neighbour_phase_rad``, the neighbour's rotation
    on its axis (uniform over one tooth pitch per case; the gear starts at yaw 0)."""

    neighbour_phase_rad: float = 0.0


def _meshing_tool() -> ToolSpec:
    base = _gear_tool()
    z0 = -TCP_DROP
    z1 = z0 + GEAR_THICKNESS
    teeth = [
        f'<geom name="tooth{k}" type="mesh" mesh="tooth{k}" contype="2" conaffinity="0" '
        f'mass="0.0002" rgba="0.9 0.75 0.2 1"/>'
        for k in range(N_TEETH)
    ]
    # The disk becomes the gear's body inside the teeth (visual, lighter by the teeth's mass).
    disk = (
        f'<geom name="gear_disk" type="cylinder" pos="0 0 {(z0 + z1) / 2:.6f}" '
        f'size="{ROOT_RADIUS:.6f} {GEAR_THICKNESS / 2 - 0.0002:.6f}" mass="{0.03 - 0.0002 * N_TEETH:.6f}" '
        'contype="0" conaffinity="0" rgba="0.9 0.75 0.2 1"/>'
    )
    geoms = [g if 'name="gear_disk"' not in g else disk for g in base.geoms_xml.split("\n")]
    return dataclasses.replace(base, geoms_xml="\n".join(geoms + teeth))


def _meshing_assets(neighbour_phase_rad: float) -> str:
    z0 = -TCP_DROP
    out = []
    for k in range(N_TEETH):
        # The gear's teeth sit between its gaps: gaps at k·pitch, teeth at (k + 1/2)·pitch.
        v = _tooth_vertices((k + 0.5) * PITCH_ANGLE, z0, z0 + GEAR_THICKNESS, TOOTH_CHAMFER)
        out.append(f'<mesh name="tooth{k}" vertex="{v}"/>')
        a = math.pi + neighbour_phase_rad + k * PITCH_ANGLE
        out.append(
            f'<mesh name="ntooth{k}" vertex="{_tooth_vertices(a, 0.0, NEIGHBOUR_FACE, 0.0)}"/>'
        )
    return "\n".join(out)


class GearMeshTask(GearInsertTask):
    name: ClassVar[str] = "gear-insert"
    description: ClassVar[str] = (
        "insert a held gear onto a round axis (0.3 mm clearance, 0.5 mm chamfer) meshing it with a "
        "fixed neighbouring gear (0.2 mm backlash); board raised 3 cm at test"
    )
    stages: ClassVar[tuple[str, ...]] = (
        "aligned_over_axis",
        "started_on_axis",
        "meshed",
        "fully_seated",
    )
    measured_speed: ClassVar[str] = (
        "privileged expert: ~3.2 k physics steps/s in the 500 Hz loop, ~0.7 s wall per ~4.25 s episode (median of 6)"
    )
    why_position_only_fails: ClassVar[str] = (
        GearInsertTask.why_position_only_fails
        + " Once on the axis, the teeth meet the neighbour's: the tooth phase is not observed and "
        "varies per case, so a policy that only places the gear lands its teeth on the neighbour's "
        "tops (the slide-in window is ±0.2 mm of a 3.14 mm pitch) and presses there. It must turn "
        "about the tool z axis under a light press until the teeth drop into the gaps; near a gap "
        "the chamfered teeth give a wrist torque about z toward it."
    )
    case_type: ClassVar[type[Case]] = GearMeshCase

    @classmethod
    def default_config(cls) -> TaskConfig:
        # One second more than the un-meshed task: the expert's turn under a press.
        return TaskConfig(duration_s=9.0, settle_s=0.2, n_test_cases=20, test_seed=3_000)

    # -- cases -------------------------------------------------------------------------------
    def _with_phase(self, cases: list[Case], rng: np.random.Generator) -> list[Case]:
        phases = rng.uniform(0.0, PITCH_ANGLE, len(cases))
        return [
            GearMeshCase(**{**vars(c), "neighbour_phase_rad": float(p)})
            for c, p in zip(cases, phases, strict=True)
        ]

    def _make_test_cases(self, rng: np.random.Generator) -> list[Case]:
        # The un-meshed cases, drawn first from the same stream (the same boards, starts and
        # biases), then one phase each.
        return self._with_phase(super()._make_test_cases(rng), rng)

    def sample_training_case(self, rng: np.random.Generator) -> Case:
        return self._with_phase([super().sample_training_case(rng)], rng)[0]

    def case_from_json(self, d: dict[str, Any]) -> Case:
        if "neighbour_phase_rad" not in d:
            raise ValueError(
                f"this case has no neighbour_phase_rad: it was recorded on the un-meshed gear "
                f"(task gear-insert-nomesh), not {self.name}"
            )
        return super().case_from_json(d)

    # -- scene -------------------------------------------------------------------------------
    def scene_spec(self, case: GearMeshCase) -> SceneSpec:
        spec = super().scene_spec(case)
        top = BOARD_TOP + case.elevation_m
        teeth = []
        for k in range(N_TEETH):
            d = min(k, N_TEETH - k)
            bits = (
                'contype="0" conaffinity="2"'
                if d <= NEIGHBOUR_COLLIDING
                else 'contype="0" conaffinity="0"'
            )
            teeth.append(
                f'<geom name="ntooth{k}" type="mesh" mesh="ntooth{k}" {bits} rgba="0.6 0.6 0.65 1"/>'
            )
        neighbour = (
            f'<body name="neighbour" pos="{CENTRE_DISTANCE:.6f} 0 {top:.6f}">\n'
            f'        <geom name="neighbour_hub" type="cylinder" pos="0 0 {NEIGHBOUR_FACE / 2:.6f}" '
            f'size="{ROOT_RADIUS:.6f} {NEIGHBOUR_FACE / 2:.6f}" contype="0" conaffinity="0" rgba="0.6 0.6 0.65 1"/>\n'
            + "\n".join(teeth)
            + "\n      </body>"
        )
        # The un-meshed scene draws the neighbour as a plain disk; the toothed one replaces it.
        old = spec.world_xml
        i = old.index('      <geom name="neighbour_gear"')
        j = old.index("\n", i)
        world = old[:i] + neighbour + old[j:]
        return dataclasses.replace(
            spec,
            tool=_meshing_tool(),
            world_xml=world,
            assets_xml=spec.assets_xml + "\n" + _meshing_assets(case.neighbour_phase_rad),
        )

    # -- state ---------------------------------------------------------------------------------
    def tooth_offset_m(self, physics: TaskPhysics) -> float:
        """The gear's tooth offset from the neighbour's gaps on the pitch circle [m] (see
        :func:`tooth_offset_m`), from the TCP frame (the gear is rigid on the tool tip)."""
        tcp = physics.ids["tcp"]
        R = physics.data.site_xmat[tcp].reshape(3, 3)
        yaw = math.atan2(R[1, 0], R[0, 0])
        rel = physics.data.site_xpos[tcp][:2] - self.axis_tip(physics)[:2]
        return tooth_offset_m(yaw, rel, physics.case.neighbour_phase_rad)

    def privileged(self, physics: TaskPhysics) -> dict[str, Any]:
        out = super().privileged(physics)
        out["tooth_offset_m"] = self.tooth_offset_m(physics)
        return out

    # -- stages --------------------------------------------------------------------------------
    def is_meshed(self, physics: TaskPhysics) -> bool:
        """The teeth are ``MESH_DEPTH`` into the neighbour's gaps, centred on the axis, and on a
        gap (under a quarter pitch off it: a tooth that far down beside a tooth would be
        inside it)."""
        e_xy, dz = self._errors(physics)
        return bool(
            dz <= MESHED_DZ
            and e_xy <= CLEARANCE + 0.0002
            and abs(self.tooth_offset_m(physics)) < CIRCULAR_PITCH / 4
        )

    def update_history(self, physics: TaskPhysics, history: StageHistory) -> None:
        super().update_history(physics, history)
        history.latch("meshed", self.is_meshed(physics))

    def is_seated(self, physics: TaskPhysics) -> bool:
        return super().is_seated(physics) and self.is_meshed(physics)

    # -- expert --------------------------------------------------------------------------------
    def expert(
        self,
        case: Case,
        rng: np.random.Generator,
        source: EstimateSource = "privileged",
        use_force: bool = True,
    ):
        return GearMeshExpert(self, rng, source=source, use_force=use_force)


class GearMeshExpert(GearExpert):
    """:class:`GearExpert` with the turn into the mesh.

    Phases: approach → hover at 2 mm → descend to 0.5 mm above the neighbour's tooth tops →
    press lightly (the reference 2 mm below the tops: ~2 N at 1000 N/m, plus the 3 N target
    wrench) and, with privileged state, turn about the tool z axis by the measured tooth offset
    (min-jerk, 0.15-0.3 s plus 8-14°/s; the offset includes the gear's sideways shift in the
    bore's play, so it is measured when the turn starts, not planned at reset) → if the teeth
    have not dropped, measure and turn again (at most 3 turns) → descend to the seat → hold.
    ``source="observed"`` knows no phase: it does not turn (the position-only stand-in lands
    on the teeth and presses there).
    """

    MAX_TURNS: ClassVar[int] = 3

    def reset(self, physics: TaskPhysics) -> None:
        rng = self.rng
        self._sum = np.zeros(3)
        self._n = 0
        self._last_obs = None
        self._anchor = self.task.axis_tip(physics).copy()
        speed = float(rng.uniform(0.75, 1.3))
        T0 = physics.robot.tcp_pose()
        self._R = T0[:3, :3].copy()
        rel0 = T0[:3, 3] - self._anchor
        traj = _script.PoseTrajectory(_script.pose(rel0, self._R))
        above = np.array([0.0, 0.0, 0.015])
        d = float(np.linalg.norm(rel0 - above))
        traj.add(
            _script.pose(above, self._R),
            max(0.8, d / (0.06 * speed)),
            _script.lateral_bump(rng, 0.003, rel0 - above),
        )
        traj.add(_script.pose([0.0, 0.0, 0.002], self._R), 0.5 / speed)
        traj.hold(float(rng.uniform(0.05, 0.2)))
        self._t_press = traj.end_time
        self._v_ins = float(rng.uniform(0.006, 0.010))
        self._rate = math.radians(float(rng.uniform(8.0, 14.0)))
        self._touch = TOUCH_DZ + 0.0005
        traj.add(
            _script.pose([0.0, 0.0, self._touch], self._R), (0.002 - self._touch) / self._v_ins
        )
        self._traj = traj
        self._turns = 0
        if self.source == "privileged":
            self._press = TOUCH_DZ - 0.002
            traj.add(_script.pose([0.0, 0.0, self._press], self._R), 0.15)
            self._t_next = traj.end_time  # measure the offset then
            self._t_end = math.inf
        else:
            self._finish(self._touch)

    def _finish(self, z_from: float) -> None:
        seat = -AXIS_HEIGHT
        target = seat if self.use_force else seat - 0.003
        self._traj.add(_script.pose([0.0, 0.0, target], self._R), (z_from - target) / self._v_ins)
        # The stand-in keeps pressing where it stalls for longer, as a position-only base runs
        # its plan to the timeout (a human correcting it gets the time a base leaves).
        self._traj.hold(0.4 if self.source == "privileged" else 1.5)
        self._t_next = math.inf
        self._t_end = self._traj.end_time

    def act(
        self, t_s: float, physics: TaskPhysics, obs: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        if t_s >= self._t_next:
            _, dz = self.task._errors(physics)
            if dz < TOUCH_DZ - 0.001 or self._turns == self.MAX_TURNS:
                self._finish(self._press)
            else:
                # Turn by the measured offset, from the gear's yaw now (the reference may lag).
                self._turns += 1
                turn = -self.task.tooth_offset_m(physics) / PITCH_RADIUS
                R_now = physics.data.site_xmat[physics.ids["tcp"]].reshape(3, 3)
                yaw_err = math.atan2(R_now[1, 0], R_now[0, 0]) - math.atan2(
                    self._R[1, 0], self._R[0, 0]
                )
                self._R = self._R @ _script.rot_z(turn + yaw_err)
                self._t_next = self._traj.add(
                    _script.pose([0.0, 0.0, self._press], self._R),
                    float(self.rng.uniform(0.15, 0.3)) + abs(turn) / self._rate,
                )
        return super().act(t_s, physics, obs)
