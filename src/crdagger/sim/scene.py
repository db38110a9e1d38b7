"""MJCF assembly: the simulated arm (a servo-driven flange with a wrist F/T sensor, a tool and a
handle) placed in a task's world.

Contact settings follow what was measured stable for these tasks at a 2 ms step (DESIGN.md §8):
implicitfast, elliptic cones, condim 4, solref time constant 2·dt, stiff solimp, zero margin.

Bodies and frames (names are the interface the robot code resolves once):
- ``flange``: the robot's last link on six position-servoed joints (``SERVO_JOINTS``); heavy,
  stiff and gravity compensated, so contact cannot back-drive it much (a UR under servoL is not
  back-drivable). A mocap body + weld was tried first and rejected: MuJoCo gives mocap bodies
  no velocity, so the weld's damper drags a moving flange and the wrist sensor read a spurious
  2.8 N at a constant 0.15 m/s;
- ``tool`` (child of flange): the task's tool geoms; site ``wrist_ft`` at its origin carries the
  wrist force/torque sensors, so they read tool-side contact + human + tool weight;
- ``handle`` (child of tool): where the human pushes (``xfrc_applied``); site ``handle_ft`` reads
  the human's wrench alone (plus the handle's weight);
- site ``tcp`` on the tool: the control frame (tool tip) the controller and policies use.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def _fmt(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.ravel(v))


@dataclass
class ToolSpec:
    """The task's tool: geoms (MJCF inside the ``tool`` body), the TCP offset from the wrist
    sensor site [m] in the tool frame, and the tool's mass properties.

    Keep the tool light (~0.1-0.2 kg below the sensor). The wrist sensor also reads the tool's
    inertial force, and with 0.5 kg below it against the 0.6 kg virtual mass the admittance
    loop was measured to oscillate (±11 mm under a 5 N push with no servo latency); at 0.15 kg
    the 5 N step settles at F/K with <10% overshoot at every latency tried (0-80 ms)."""

    geoms_xml: str = (
        '<geom name="tool_shaft" type="capsule" fromto="0 0 0 0 0 -0.08" size="0.01" mass="0.1"/>'
    )
    tcp_pos_m: tuple[float, float, float] = (0.0, 0.0, -0.09)
    tcp_quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    handle_pos_m: tuple[float, float, float] = (0.0, 0.0, -0.03)
    handle_mass_kg: float = 0.05
    compliance_n_per_m: float | None = 2000.0
    """Stiffness of the tool itself (fingers, fork, gripper grasp) between the wrist sensor and
    the tip, per axis; None = rigid. Why it exists: admittance control (M 0.6 kg, D 50 N·s/m,
    20-30 ms of servo delay) against a rigid tool on a rigid surface chatters — measured here
    on a table press: ±60 N limit cycles at every servo stiffness and latency tried — as a real
    stiff robot would. Real tools are compliant (the paper's fin-ray fingers, 3D-printed fork);
    at 1-2 kN/m the same press settles without oscillation. Under load the tip deflects by
    F / k: a 10 N contact moves it 5 mm relative to the flange, and the measured TCP shows it."""
    compliance_nm_per_rad: float = 20.0
    compliance_damping_ratio: float = 0.7
    tip_mass_kg: float = 0.1
    """Mass of the compliant tip (the geoms' masses should add up to it); sets its damping."""

    def __post_init__(self):
        if self.compliance_n_per_m is not None and not self.compliance_n_per_m > 0:
            raise ValueError(
                f"compliance_n_per_m must be > 0 or None, got {self.compliance_n_per_m}"
            )
        if not (
            self.compliance_nm_per_rad > 0
            and self.tip_mass_kg > 0
            and self.compliance_damping_ratio > 0
        ):
            raise ValueError("tool compliance, tip mass and damping ratio must be > 0")

    def tip_xml(self) -> str:
        """The tool's geoms and TCP, on a spring-damper tip body when the tool is compliant."""
        tcp = f'<site name="tcp" pos="{_fmt(self.tcp_pos_m)}" quat="{_fmt(self.tcp_quat)}" size="0.004" rgba="0 1 0 1"/>'
        if self.compliance_n_per_m is None:
            return f"{self.geoms_xml}\n{tcp}"
        k, kr, z, m = (
            self.compliance_n_per_m,
            self.compliance_nm_per_rad,
            self.compliance_damping_ratio,
            self.tip_mass_kg,
        )
        c = 2 * z * (k * m) ** 0.5
        r2 = sum(x * x for x in self.tcp_pos_m) or 1e-4
        cr = 2 * z * (kr * m * r2) ** 0.5
        joints = "".join(
            f'<joint name="tool_compliance_{a}" type="slide" axis="{ax}" stiffness="{k:.9g}" damping="{c:.9g}"/>'
            for a, ax in (("x", "1 0 0"), ("y", "0 1 0"), ("z", "0 0 1"))
        ) + "".join(
            f'<joint name="tool_compliance_r{a}" type="hinge" axis="{ax}" stiffness="{kr:.9g}" damping="{cr:.9g}"/>'
            for a, ax in (("x", "1 0 0"), ("y", "0 1 0"), ("z", "0 0 1"))
        )
        return f'<body name="tip">{joints}\n{self.geoms_xml}\n{tcp}</body>'


@dataclass
class SceneSpec:
    """Everything needed to build one MuJoCo model."""

    tool: ToolSpec = field(default_factory=ToolSpec)
    world_xml: str = ""
    """Task bodies/geoms placed in <worldbody> (tables, parts, walls)."""
    assets_xml: str = ""
    extra_xml: str = ""
    """Top-level MJCF sections the task needs (equality, contact pairs, sensors, ...)."""
    timestep_s: float = 0.002
    integrator: str = "implicitfast"
    flange_mass_kg: float = 4.0
    servo_kp_n_per_m: float = 2.0e5
    """Translational position-servo stiffness (a stiff industrial arm, not back-drivable)."""
    servo_kp_nm_per_rad: float = 2.0e3
    servo_armature: float = 0.02
    """Rotor inertia on the wrist hinges [kg·m²]: realistic, and it keeps the servo stable."""
    servo_max_force_n: float = 150.0
    """Per-axis force limit of the servos, like a cobot's protective force limit: contact
    forces past it cannot be produced by the arm (it yields instead of crushing)."""
    servo_max_torque_nm: float = 20.0
    floor: bool = True
    offscreen_size: tuple[int, int] = (320, 240)

    def servo_gains(self) -> list[tuple[str, float, float, float]]:
        """(joint, kp, kv, force limit) per servo; kv gives critical damping of the axis."""
        m_t = self.flange_mass_kg + 0.3
        i_r = 0.01 + self.servo_armature
        kv_t = 2.0 * (self.servo_kp_n_per_m * m_t) ** 0.5
        kv_r = 2.0 * (self.servo_kp_nm_per_rad * i_r) ** 0.5
        lin = [(j, self.servo_kp_n_per_m, kv_t, self.servo_max_force_n) for j in SERVO_JOINTS[:3]]
        rot = [
            (j, self.servo_kp_nm_per_rad, kv_r, self.servo_max_torque_nm) for j in SERVO_JOINTS[3:]
        ]
        return lin + rot


SERVO_JOINTS = ("robot_x", "robot_y", "robot_z", "robot_ry", "robot_rx", "robot_rz")
"""The arm as seen from its flange: three slides, then hinges y, x, z (outer to inner), so the
flange orientation is Ry·Rx·Rz. The large rotations of the tasks (pitching a fork up) use the
outer y hinge; the singularity is at ±90° on the middle x hinge, which no task approaches."""


def build_mjcf(spec: SceneSpec) -> str:
    t = spec.tool
    dt = spec.timestep_s
    solref_time = max(0.004, 2.0 * dt)
    floor = (
        '<geom name="floor" type="plane" size="2 2 0.1" rgba="0.85 0.85 0.85 1" condim="3"/>'
        if spec.floor
        else ""
    )
    w, h = spec.offscreen_size
    servos = "\n    ".join(
        f'<position name="{j}" joint="{j}" kp="{kp:.9g}" kv="{kv:.9g}" forcerange="{-lim:.9g} {lim:.9g}"/>'
        for j, kp, kv, lim in spec.servo_gains()
    )
    return f"""
<mujoco model="crdagger">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{dt}" integrator="{spec.integrator}" cone="elliptic" gravity="0 0 -9.81"/>
  <visual>
    <global offwidth="{w}" offheight="{h}"/>
    <quality shadowsize="0" offsamples="0"/>
  </visual>
  <default>
    <geom condim="4" solref="{solref_time} 1" solimp="0.95 0.99 0.0005" margin="0" friction="0.3 0.005 0.0001"/>
  </default>
  <asset>
    {spec.assets_xml}
  </asset>
  <worldbody>
    <light name="key" pos="0.3 -0.5 1.2" dir="-0.3 0.5 -1" castshadow="false"/>
    <camera name="overview" pos="0.55 -0.55 0.55" xyaxes="0.707 0.707 0 -0.35 0.35 0.87"/>
    {floor}
    {spec.world_xml}
    <body name="flange" pos="0 0 0" gravcomp="1">
      <joint name="robot_x" type="slide" axis="1 0 0" damping="0"/>
      <joint name="robot_y" type="slide" axis="0 1 0" damping="0"/>
      <joint name="robot_z" type="slide" axis="0 0 1" damping="0"/>
      <joint name="robot_ry" type="hinge" axis="0 1 0" armature="{spec.servo_armature}"/>
      <joint name="robot_rx" type="hinge" axis="1 0 0" armature="{spec.servo_armature}"/>
      <joint name="robot_rz" type="hinge" axis="0 0 1" armature="{spec.servo_armature}"/>
      <inertial pos="0 0 0" mass="{spec.flange_mass_kg}" diaginertia="0.01 0.01 0.01"/>
      <geom name="flange_geom" type="cylinder" size="0.035 0.01" rgba="0.3 0.3 0.35 1" contype="0" conaffinity="0"/>
      <body name="tool" pos="0 0 -0.012" gravcomp="1">
        <site name="wrist_ft" pos="0 0 0" size="0.005" rgba="1 0 0 1"/>
        {t.tip_xml()}
        <body name="handle" pos="{_fmt(t.handle_pos_m)}" gravcomp="1">
          <site name="handle_ft" pos="0 0 0" size="0.005" rgba="0 0 1 1"/>
          <geom name="handle_geom" type="box" size="0.05 0.012 0.012" mass="{t.handle_mass_kg}" rgba="0.2 0.4 0.8 1" contype="0" conaffinity="0"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    {servos}
  </actuator>
  <sensor>
    <force name="wrist_force" site="wrist_ft"/>
    <torque name="wrist_torque" site="wrist_ft"/>
    <force name="handle_force" site="handle_ft"/>
    <torque name="handle_torque" site="handle_ft"/>
  </sensor>
  {spec.extra_xml}
</mujoco>
"""


def build_model(spec: SceneSpec):
    """Compile the scene (imports mujoco lazily so the CLI's help stays fast)."""
    import mujoco

    return mujoco.MjModel.from_xml_string(build_mjcf(spec))
