"""MJCF assembly: the simulated arm (a servo-driven flange with a wrist F/T sensor, a tool and a
handle) placed in a task's world.

Contact settings follow what was measured stable for these tasks at a 2 ms step (DESIGN.md §8):
implicitfast, elliptic cones, condim 4, solref time constant 2·dt, stiff solimp, zero margin.

Bodies and frames (names are the interface the robot code resolves once):
- ``servo_target`` (mocap): where the robot's position servo wants the flange;
- ``flange`` (free body, welded to ``servo_target``): the robot's last link; heavy and gravity
  compensated, so contact cannot back-drive it much (a UR under servoL is not back-drivable);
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

    geoms_xml: str = '<geom name="tool_shaft" type="capsule" fromto="0 0 0 0 0 -0.08" size="0.01" mass="0.1"/>'
    tcp_pos_m: tuple[float, float, float] = (0.0, 0.0, -0.09)
    tcp_quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    handle_pos_m: tuple[float, float, float] = (0.0, 0.0, -0.03)
    handle_mass_kg: float = 0.05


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
    servo_solref: tuple[float, float] = (0.004, 1.0)
    """Weld time constant and damping ratio: how stiffly the servo holds the flange."""
    start_pos_m: tuple[float, float, float] = (0.0, 0.0, 0.4)
    floor: bool = True
    offscreen_size: tuple[int, int] = (320, 240)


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
    <body name="servo_target" mocap="true" pos="{_fmt(spec.start_pos_m)}"/>
    <body name="flange" pos="{_fmt(spec.start_pos_m)}" gravcomp="1">
      <freejoint name="flange_free"/>
      <inertial pos="0 0 0" mass="{spec.flange_mass_kg}" diaginertia="0.01 0.01 0.01"/>
      <geom name="flange_geom" type="cylinder" size="0.035 0.01" rgba="0.3 0.3 0.35 1" contype="0" conaffinity="0"/>
      <body name="tool" pos="0 0 -0.012" gravcomp="1">
        <site name="wrist_ft" pos="0 0 0" size="0.005" rgba="1 0 0 1"/>
        {t.geoms_xml}
        <site name="tcp" pos="{_fmt(t.tcp_pos_m)}" quat="{_fmt(t.tcp_quat)}" size="0.004" rgba="0 1 0 1"/>
        <body name="handle" pos="{_fmt(t.handle_pos_m)}" gravcomp="1">
          <site name="handle_ft" pos="0 0 0" size="0.005" rgba="0 0 1 1"/>
          <geom name="handle_geom" type="box" size="0.05 0.012 0.012" mass="{t.handle_mass_kg}" rgba="0.2 0.4 0.8 1" contype="0" conaffinity="0"/>
        </body>
      </body>
    </body>
  </worldbody>
  <equality>
    <weld name="servo" body1="servo_target" body2="flange" solref="{_fmt(spec.servo_solref)}" solimp="0.99 0.999 0.0001"/>
  </equality>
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
