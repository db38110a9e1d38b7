"""gear-insert-nomesh (``gear-insert`` before meshing, issue 14): put a gear held by the tool
onto a metal axis on a board (paper §5.1, the NIST board gear; board elevated 3 cm at test; 20
rollouts over 5 base locations). The neighbouring gear is drawn only: ``gear-insert``
(:mod:`crdagger.sim.tasks.gear_mesh`) adds the teeth and the mating.

Geometry and why (DESIGN.md §8 prototype numbers, measured on this machine):

- Axis: round, radius 4.0 mm, 12 mm above the board, a 0.5 mm × 45° chamfer on its tip (a
  32-sided convex mesh). Round, not square: a square peg off in x and y balances on the rim
  with almost no torque, so force would carry no direction information.
- Gear bore: radius 4.3 mm (0.3 mm clearance per side, within the paper's "sub-millimetre"),
  8 mm long, built from 24 boxes around the bore (MuJoCo collides convex shapes only). The
  gear is rigid on the tool (held by the gripper), only its bore ring collides.
- Lead-in: only the 0.5 mm chamfer, so the capture radius is ~0.8 mm. The prototype measured
  that a 3 mm chamfer lets the admittance controller self-align from 2.5 mm: a long lead-in
  would hide the failure. With 0.3 mm clearance + 0.5 mm chamfer and a perception bias of
  σ = 1 mm per axis, position-only control succeeded 30 % in the prototype.
- Friction 0.3 (the scene default), contact settings from :mod:`crdagger.sim.scene`.

Test cases: 5 base locations × 4 cases (each its own seed: perception bias, start pose),
the board elevated 3 cm (the paper's shift). Training cases: board anywhere in the same area,
not elevated.

Observation (``obs_fields``, 12 floats): ``tool_pose9`` (9; measured TCP pose, 0.1 mm / 1 mrad
noise — robot proprioception is good) and ``axis_pos`` (3; the axis tip estimate [m] in world:
per-episode bias N(0, 1 mm) in x, y and N(0, 0.5 mm) in z, plus per-frame noise N(0, 0.5 mm)).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from crdagger import geometry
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

# Geometry [m]. Module constants so that tests and docs share them.
AXIS_RADIUS = 0.004
AXIS_HEIGHT = 0.012
CHAMFER = 0.0005
CLEARANCE = 0.0003
BORE_RADIUS = AXIS_RADIUS + CLEARANCE
GEAR_THICKNESS = 0.008
RING_WALL = 0.003
N_RING = 24
BOARD_TOP = 0.02  # board surface height when not elevated
TCP_DROP = 0.06  # wrist sensor -> gear bottom face

BASE_LOCATIONS = ((0.0, 0.0), (0.06, 0.04), (-0.05, 0.05), (0.04, -0.06), (-0.06, -0.04))
"""Board positions of the test cases (x, y) [m] (the paper's five base locations)."""


@dataclass(frozen=True)
class GearCase(Case):
    """Attributes (beyond :class:`Case`): ``board_xy`` [m], ``elevation_m`` (board raised by),
    ``start_offset_m``: TCP start relative to a point 6 cm above the axis tip [m]."""

    board_xy: tuple[float, float] = (0.0, 0.0)
    elevation_m: float = 0.0
    start_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass
class GearNoise(PerceptionNoise):
    """The gear's perception model: :class:`PerceptionNoise`'s defaults."""


def _axis_mesh_xml(n: int = 32) -> str:
    verts = []
    for z, r in (
        (0.0, AXIS_RADIUS),
        (AXIS_HEIGHT - CHAMFER, AXIS_RADIUS),
        (AXIS_HEIGHT, AXIS_RADIUS - CHAMFER),
    ):
        for k in range(n):
            a = 2 * math.pi * k / n
            verts.append(f"{r * math.cos(a):.7f} {r * math.sin(a):.7f} {z:.7f}")
    return f'<mesh name="axis_mesh" vertex="{" ".join(verts)}"/>'


def _gear_tool() -> ToolSpec:
    half_w = BORE_RADIUS * math.tan(math.pi / N_RING)
    r_mid = BORE_RADIUS + RING_WALL / 2
    z_mid = -TCP_DROP + GEAR_THICKNESS / 2
    geoms = [
        # Visual-only parts (no collisions): stem, gripper fingers, the gear's toothed disk.
        '<geom name="stem" type="capsule" fromto="0 0 0 0 0 -0.035" size="0.008" mass="0.05" '
        'contype="0" conaffinity="0" rgba="0.5 0.5 0.55 1"/>',
        f'<geom name="gear_disk" type="cylinder" pos="0 0 {z_mid:.6f}" size="0.016 {GEAR_THICKNESS / 2 - 0.0002:.6f}" '
        'mass="0.03" contype="0" conaffinity="0" rgba="0.9 0.75 0.2 1"/>',
        '<geom name="finger_l" type="box" pos="0.018 0 -0.046" size="0.003 0.008 0.012" mass="0.01" contype="0" conaffinity="0" rgba="0.3 0.3 0.3 1"/>',
        '<geom name="finger_r" type="box" pos="-0.018 0 -0.046" size="0.003 0.008 0.012" mass="0.01" contype="0" conaffinity="0" rgba="0.3 0.3 0.3 1"/>',
    ]
    for k in range(N_RING):
        a = 2 * math.pi * k / N_RING
        c, s = math.cos(a), math.sin(a)
        geoms.append(
            f'<geom name="bore{k}" type="box" pos="{r_mid * c:.7f} {r_mid * s:.7f} {z_mid:.7f}" '
            f'size="{RING_WALL / 2:.7f} {half_w:.7f} {GEAR_THICKNESS / 2:.7f}" '
            f'euler="0 0 {a:.7f}" mass="0.0015" rgba="0.8 0.65 0.15 1"/>'
        )
    return ToolSpec(
        geoms_xml="\n".join(geoms),
        tcp_pos_m=(0.0, 0.0, -TCP_DROP),
        handle_pos_m=(0.0, 0.0, -0.02),
        handle_mass_kg=0.05,
    )


class GearInsertTask(Task):
    """The gear without meshing: ``gear-insert`` before issue 14 (revision 1 of that name,
    :mod:`crdagger.sim.task_revisions`), kept bit for bit; ``gear-insert`` now also meshes
    (:mod:`crdagger.sim.tasks.gear_mesh`)."""

    name: ClassVar[str] = "gear-insert-nomesh"
    description: ClassVar[str] = (
        "insert a held gear onto a round axis (0.3 mm clearance, 0.5 mm chamfer), no meshing; board raised 3 cm at test"
    )
    stages: ClassVar[tuple[str, ...]] = ("aligned_over_axis", "started_on_axis", "fully_seated")
    measured_speed: ClassVar[str] = (
        "privileged expert: ~4.1 k physics steps/s in the 500 Hz loop, ~0.46 s wall per ~3.95 s episode (median of 6)"
    )
    why_position_only_fails: ClassVar[str] = (
        "The capture radius is clearance + chamfer = 0.8 mm, while the camera's axis estimate is off by "
        "~1 mm per axis for a whole episode. A position-only policy lands the bore on the axis rim and "
        "presses there (the spring force saturates at 20 N) without ever moving sideways: nothing it "
        "observes says which way the axis is. The wrist torque does — the contact sits on the rim on the "
        "axis side, so the centre of pressure points toward the axis — and a force-aware correction "
        "(press lightly, move along that direction) seats the gear."
    )
    obs_fields: ClassVar[tuple[tuple[str, int], ...]] = (("tool_pose9", 9), ("axis_pos", 3))

    case_type: ClassVar[type[Case]] = GearCase
    training: ClassVar[TrainingDefaults] = TrainingDefaults(
        demos=150, base_epochs=90, base_lr=1e-3, corrections=50, residual_epochs=40
    )
    """Measured: 90 epochs = 3,960 steps on 150 demos (docs/training.md, "Measured"); the
    residual studies trained 40 epochs."""
    camera: ClassVar[dict[str, Any]] = {
        "lookat": (0.0, 0.0, 0.06),
        "distance": 0.22,
        "azimuth": 135.0,
        "elevation": -20.0,
    }

    def __init__(self, config: TaskConfig | None = None, noise: GearNoise | None = None):
        super().__init__(config)
        self.noise = noise or GearNoise()

    @classmethod
    def default_config(cls) -> TaskConfig:
        return TaskConfig(duration_s=8.0, settle_s=0.2, n_test_cases=20, test_seed=3_000)

    # -- cases -------------------------------------------------------------------------------
    def _make_test_cases(self, rng: np.random.Generator) -> list[Case]:
        n = self.config.n_test_cases
        out: list[Case] = []
        for i in range(n):
            loc = BASE_LOCATIONS[i % len(BASE_LOCATIONS)]
            out.append(
                GearCase(
                    index=i,
                    seed=int(rng.integers(2**31)),
                    split="test",
                    family=f"base-{i % len(BASE_LOCATIONS)}",
                    board_xy=loc,
                    elevation_m=0.03,
                    start_offset_m=tuple(
                        float(x) for x in rng.uniform([-0.03, -0.03, 0.0], [0.03, 0.03, 0.03])
                    ),
                )
            )
        return out

    def sample_training_case(self, rng: np.random.Generator) -> Case:
        return GearCase(
            index=-1,
            seed=int(rng.integers(2**31)),
            split="train",
            family="train",
            board_xy=tuple(float(x) for x in rng.uniform(-0.07, 0.07, 2)),
            elevation_m=0.0,
            start_offset_m=tuple(
                float(x) for x in rng.uniform([-0.03, -0.03, 0.0], [0.03, 0.03, 0.03])
            ),
        )

    # -- scene -------------------------------------------------------------------------------
    def scene_spec(self, case: GearCase) -> SceneSpec:
        top = BOARD_TOP + case.elevation_m
        bx, by = case.board_xy
        world = f"""
    <body name="board" pos="{bx:.6f} {by:.6f} 0">
      <geom name="board_geom" type="box" pos="0 0 {top / 2:.6f}" size="0.1 0.08 {top / 2:.6f}" rgba="0.25 0.45 0.3 1"/>
      <body name="axis" pos="0 0 {top:.6f}">
        <geom name="axis_geom" type="mesh" mesh="axis_mesh" rgba="0.75 0.75 0.8 1"/>
      </body>
      <geom name="neighbour_gear" type="cylinder" pos="0.032 0 {top + 0.004:.6f}" size="0.016 0.004" contype="0" conaffinity="0" rgba="0.6 0.6 0.65 1"/>
    </body>"""
        return SceneSpec(
            tool=_gear_tool(),
            world_xml=world,
            assets_xml=_axis_mesh_xml(),
        )

    def _resolve_ids(self, physics: TaskPhysics) -> None:
        import mujoco

        m = physics.model
        physics.ids["axis"] = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "axis")
        physics.ids["tool"] = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "tool")
        physics.ids["tcp"] = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tcp")
        axis_geom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "axis_geom")
        board_geom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "board_geom")
        physics.ids["axis_geom"], physics.ids["board_geom"] = axis_geom, board_geom
        physics.episode["tool_geoms"] = {
            g for g in range(m.ngeom) if int(m.geom_bodyid[g]) == physics.ids["tool"]
        }

    def camera_spec(self, physics: TaskPhysics) -> dict[str, Any]:
        return {
            **self.camera,
            "lookat": tuple(float(x) for x in self.axis_tip(physics) + [0.0, 0.0, 0.02]),
        }

    def axis_tip(self, physics: TaskPhysics) -> np.ndarray:
        """True axis tip centre ``(3,)`` [m] in world."""
        return physics.data.xpos[physics.ids["axis"]] + np.array([0.0, 0.0, AXIS_HEIGHT])

    def reset(self, physics: TaskPhysics, rng: np.random.Generator) -> None:
        case: GearCase = physics.case  # type: ignore[assignment]
        import mujoco

        mujoco.mj_forward(physics.model, physics.data)
        tip = self.axis_tip(physics)
        start = tip + np.array([0.0, 0.0, 0.06]) + np.asarray(case.start_offset_m)
        physics.robot.reset(_script.pose(start))
        # The per-episode perception bias belongs to the case (same for every method).
        crng = np.random.default_rng(case.seed)
        nz = self.noise
        physics.episode["axis_bias"] = np.array(
            [
                crng.normal(0, nz.bias_xy_m),
                crng.normal(0, nz.bias_xy_m),
                crng.normal(0, nz.bias_z_m),
            ]
        )

    # -- observations --------------------------------------------------------------------------
    def observe(self, physics: TaskPhysics, rng: np.random.Generator) -> np.ndarray:
        nz = self.noise
        T = physics.robot.tcp_pose()
        T[:3, 3] += rng.normal(0, nz.tool_pos_m, 3)
        from crdagger.control.so3 import exp_so3

        T[:3, :3] = T[:3, :3] @ exp_so3(rng.normal(0, nz.tool_rot_rad, 3))
        axis = self.axis_tip(physics) + physics.episode["axis_bias"] + rng.normal(0, nz.frame_m, 3)
        return np.concatenate((geometry.matrix_to_pose9(T), axis))

    def privileged(self, physics: TaskPhysics) -> dict[str, Any]:
        T = physics.robot.tcp_pose()
        tip = self.axis_tip(physics)
        tool_geoms = physics.episode["tool_geoms"]
        d = physics.data
        n_axis = n_board = 0
        for i in range(d.ncon):
            c = d.contact[i]
            g = {int(c.geom1), int(c.geom2)}
            if g & tool_geoms:
                n_axis += physics.ids["axis_geom"] in g
                n_board += physics.ids["board_geom"] in g
        return {
            "tcp_pose": T,
            "axis_tip": tip,
            "board_top_z": float(tip[2] - AXIS_HEIGHT),
            "xy_error_m": float(np.linalg.norm(T[:2, 3] - tip[:2])),
            "height_above_tip_m": float(T[2, 3] - tip[2]),
            "contacts_axis": n_axis,
            "contacts_board": n_board,
            "contact_wrench_tcp": physics.robot.contact_wrench(),
        }

    # -- stages --------------------------------------------------------------------------------
    def _errors(self, physics: TaskPhysics) -> tuple[float, float]:
        p = physics.data.site_xpos[physics.ids["tcp"]]
        tip = self.axis_tip(physics)
        return float(math.hypot(p[0] - tip[0], p[1] - tip[1])), float(p[2] - tip[2])

    def update_history(self, physics: TaskPhysics, history: StageHistory) -> None:
        e_xy, dz = self._errors(physics)
        # Aligned: the bore is within the capture radius (clearance + chamfer) right above the tip.
        history.latch("aligned_over_axis", e_xy <= CLEARANCE + CHAMFER and -0.0005 <= dz <= 0.005)
        # Started: the bore's bottom is 2 mm down the axis and centred on it (engaged, not beside).
        history.latch("started_on_axis", dz <= -0.002 and e_xy <= CLEARANCE + 0.0002)

    def is_seated(self, physics: TaskPhysics) -> bool:
        e_xy, dz = self._errors(physics)
        return bool(dz <= -(AXIS_HEIGHT - 0.001) and e_xy <= CLEARANCE + 0.0002)

    def final_stage_reached(self, physics: TaskPhysics) -> bool:
        return self.is_seated(physics)

    # -- expert --------------------------------------------------------------------------------
    def expert(
        self,
        case: Case,
        rng: np.random.Generator,
        source: EstimateSource = "privileged",
        use_force: bool = True,
    ):
        return GearExpert(self, rng, source=source, use_force=use_force)


class GearExpert(Policy):
    """Scripted insertion, planned in the axis frame so an updating estimate moves it rigidly.

    Phases: approach to 15 mm above the tip (random speed, a lateral bump of ~3 mm) → hover at
    2 mm (exactly over the axis estimate) → descend at 6-10 mm/s to the seat → hold. With
    ``use_force`` the final press is a 3 N target wrench (the tool should feel 3 N upward) on a
    reference at the seat; without it the reference goes 3 mm below the seat (the same ~3 N at
    1000 N/m on a seated gear, but up to the 20 N spring cap on the rim). ``source="observed"``
    plans on the running mean of the observed axis estimate (averaging removes the per-frame
    noise, the per-episode bias stays — what a position-only policy can at best do).
    """

    def __init__(
        self,
        task: GearInsertTask,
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
        self._sum = np.zeros(3)
        self._n = 0
        self._last_obs = None
        self._anchor = self.task.axis_tip(physics).copy()  # planning frame origin (true tip)
        speed = float(rng.uniform(0.75, 1.3))
        T0 = physics.robot.tcp_pose()
        rel0 = T0[:3, 3] - self._anchor
        traj = _script.PoseTrajectory(_script.pose(rel0))
        above = np.array([0.0, 0.0, 0.015])
        d = float(np.linalg.norm(rel0 - above))
        traj.add(
            _script.pose(above),
            max(0.8, d / (0.06 * speed)),
            _script.lateral_bump(rng, 0.003, rel0 - above),
        )
        traj.add(_script.pose([0.0, 0.0, 0.002]), 0.5 / speed)
        traj.hold(float(rng.uniform(0.05, 0.2)))
        seat = -AXIS_HEIGHT
        target = seat if self.use_force else seat - 0.003
        self._t_press = traj.end_time
        v_ins = float(rng.uniform(0.006, 0.010))
        traj.add(_script.pose([0.0, 0.0, target]), (0.002 - target) / v_ins)
        traj.hold(0.4)
        self._traj = traj
        self._t_end = traj.end_time

    def act(
        self, t_s: float, physics: TaskPhysics, obs: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        if self.source == "observed":
            if obs is not self._last_obs:  # a new observation frame arrived
                self._last_obs = obs
                self._sum += obs[9:12]
                self._n += 1
            origin = self._sum / self._n
        else:
            origin = self.task.axis_tip(physics)
        T = self._traj.at(t_s)
        out = self._T
        out[:3, :3] = T[:3, :3]
        out[:3, 3] = T[:3, 3] + origin
        self._wref[2] = 3.0 if (self.use_force and t_s >= self._t_press + 0.3) else 0.0
        self.done = t_s >= self._t_end
        return out, self._wref
