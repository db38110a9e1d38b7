"""What the demonstrator knows about each task: when a failure is coming and what to do.

Each cue reads privileged state (true poses) and the policy's current reference (what the
human feels the robot trying to do through the handle). It never knows which method is
running. The situations are the paper's failure modes (§5.2) as a person would see them.
"""

from __future__ import annotations

import math

import numpy as np

from crdagger.human.corrector import HumanConfig, Intent


class GearCue:
    """gear-insert: the gear is about to land (or already sits) off the axis, or (on the
    meshing gear) its teeth sit on the neighbour's.

    Notices when the bore is within 12 mm above the axis tip and more than 0.25 mm off it
    laterally. Intent: move over the axis — lifted 1 mm clear of the tip while still off by
    more than the clearance (sliding on the rim against friction does not work), then down
    onto it with a light push. Fixed once the gear is 2 mm down the axis, centred.
    Corrections here are small (the paper's remark), so misread labels are easy to get.

    On the meshing gear (a task with ``tooth_offset_m``), once the gear is on the axis and its
    teeth are within 2 mm of the neighbour's tops (or on them) more than 0.2 mm off a gap (the
    slide-in window: half the backlash plus the chamfer), the human turns the handle about
    the tool z axis toward the nearest gap while pressing lightly down (3 N): the target is the
    measured orientation turned by ``-offset / r``; once the teeth are 0.5 mm into the gaps it
    keeps them centred in the gaps (so the teeth's flanks are not pressed together: 8 N·m is
    500 N on a flank at 16 mm, and friction would hold the gear up) and brings it down to the
    seat. Fixed once the gear is seated: let go earlier and, in delta mode, the robot
    turns back to the policy's reference and presses the flanks together itself. Turning the
    gear by up to half a pitch (5.6°) against the controller's 70 N·m/rad takes up to ~7 N·m,
    so this human's torque cap is 8 N·m (a firm twist of a handle; also the controller's
    torque-spring cap); the un-meshed gear keeps the default cap, which it never reaches.
    """

    human = HumanConfig(max_force_n=12.0)

    def __init__(self, task):
        from crdagger.sim.tasks.gear_insert import CLEARANCE

        self.task = task
        self._clearance = CLEARANCE
        self._meshing = hasattr(task, "tooth_offset_m")
        if self._meshing:
            from crdagger.sim.tasks import gear_mesh

            self._gm = gear_mesh
            self.human = HumanConfig(
                max_force_n=12.0,
                max_torque_nm=8.0,
                stiffness_nm_per_rad=50.0,
                damping_nm_s_per_rad=3.0,
            )

    def reset(self, physics) -> None:
        pass

    def __call__(self, t_s: float, physics, T_ref: np.ndarray) -> Intent | None:
        tip = self.task.axis_tip(physics)
        T = physics.robot.tcp_pose()
        e = tip[:2] - T[:2, 3]
        e_xy = float(np.hypot(*e))
        dz = float(T[2, 3] - tip[2])
        if dz < -0.002 and e_xy <= self._clearance + 0.0002:
            if not self._meshing or self.task.is_seated(physics):
                return Intent(fixed=True, reason="gear-misaligned")
            return self._mesh(physics, T, T_ref, dz)
        if not (-0.003 <= dz <= 0.012) or (e_xy <= 0.00025 and dz > 0.0):
            return None
        target = T.copy()
        target[:2, 3] = tip[:2]
        if e_xy > self._clearance:
            target[2, 3] = max(tip[2] + 0.001, min(T_ref[2, 3], T[2, 3]))
            push = np.zeros(6)
        else:
            target[2, 3] = min(T_ref[2, 3], T[2, 3] - 0.002)
            push = np.array([0.0, 0.0, -3.0, 0.0, 0.0, 0.0])
        target[:3, :3] = T_ref[:3, :3]
        return Intent(T_target=target, push_world=push, reason="gear-misaligned")

    def _mesh(self, physics, T: np.ndarray, T_ref: np.ndarray, dz: float) -> Intent | None:
        gm = self._gm
        offset = self.task.tooth_offset_m(physics)
        if dz > gm.TOUCH_DZ + 0.002 or (
            dz > gm.TOUCH_DZ and abs(offset) <= gm.BACKLASH / 2 + gm.TOOTH_CHAMFER
        ):
            return None  # still above the teeth, or in line with a gap: it slides on
        target = T.copy()
        target[:3, :3] = T[:3, :3] @ _rot_z(-offset / gm.PITCH_RADIUS)
        if dz <= gm.TOUCH_DZ - 0.0005 and abs(offset) < gm.CIRCULAR_PITCH / 4:
            target[2, 3] = T[2, 3] - dz - gm.AXIS_HEIGHT  # teeth in the gaps: to the seat
        # else: hold the height; the 3 N push is the light press while turning
        push = np.array([0.0, 0.0, -3.0, 0.0, 0.0, 0.0])
        return Intent(T_target=target, push_world=push, reason="gear-unmeshed")


def _rot_z(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class BookCue:
    """book-flip: the paper's two failure modes.

    1. *Inserting too high*: while the fork tip approaches the bottom book's near edge (within
       4 cm, not yet under it) and is more than 1.5 mm above the height that slides it under
       the bevel, the human lowers it (and draws it back a little if it already hit the side).
       Fixed once the tip is 1 cm under the book.
    2. *Retracting too early*: once the fork is up (pitched past 75°) and a book is still below
       its tipping angle, the human pushes the books toward the wall (harder: up to 20 N) and
       holds the fork there until every book is past tipping, then lets the policy retract.
    """

    human = HumanConfig(max_force_n=20.0)

    def __init__(self, task):
        from crdagger.sim.tasks import book_flip as bf

        self.task = task
        self._bf = bf

    def reset(self, physics) -> None:
        pass

    def __call__(self, t_s: float, physics, T_ref: np.ndarray) -> Intent | None:
        bf = self._bf
        task = self.task
        T = physics.robot.tcp_pose()
        tip = T[:3, 3]
        specs = physics.case.specs
        pitch_up = -math.atan2(T[0, 2], T[0, 0])
        if pitch_up < math.radians(30.0):
            E = task.edge_pose(physics, 0)
            x_e, z_e = E[0, 3], E[2, 3]
            h2 = bf.FORK_THICKNESS / 2
            z_ok = z_e + h2 * math.cos(bf.NOSE_DOWN) + 0.0005
            if tip[0] > x_e + 0.01 and tip[2] < z_e + 0.003:
                return Intent(fixed=True, reason="insert-too-high")
            if not (x_e - 0.04 <= tip[0] <= x_e + 0.01) or abs(tip[1] - E[1, 3]) > 0.05:
                return None
            if tip[2] - z_ok <= 0.0015:
                return None
            target = T.copy()
            target[2, 3] = z_ok - 0.0005
            target[0, 3] = min(T_ref[0, 3], x_e - 0.004) if tip[0] > x_e - 0.002 else T_ref[0, 3]
            target[:3, :3] = T_ref[:3, :3]
            return Intent(T_target=target, reason="insert-too-high")
        if pitch_up < math.radians(75.0):
            return None
        margins = [
            task.book_angle(task.book_pose(physics, k)) - b.tipping_angle_rad
            for k, b in enumerate(specs)
        ]
        if min(margins) > math.radians(1.5):
            return Intent(fixed=True, reason="retract-too-early")
        target = T.copy()
        target[0, 3] = T[0, 3] + 0.01
        return Intent(
            T_target=target, push_world=np.array([12.0, 0, 0, 0, 0, 0]), reason="retract-too-early"
        )


class BeltCue:
    """belt-assembly: the belt is at the wrong height for the big pulley's slot (the paper's
    missed slotting).

    Notices when the belt is on the small pulley (over 90° of its groove: lifting a belt that
    is not there yet pulls it off) and the fingers hold it beside the big pulley (the
    fingertip within 12 mm outside the flanges' rim and 2 cm of the groove's height) with the
    belt at the fingertip wholly below the slot (more than 5 mm under the groove centre: half
    the 6 mm groove plus the belt's 2 mm radius) or wholly above the top flange (more than
    9 mm over the centre). The band is not symmetric because the slot is not: measured (the
    task's docstring), a belt held up to 12 mm too high is still pulled into the groove by the
    strand from the lower small pulley, while one ~8 mm too low is caught by the base.
    Intent: move the fingertip to the groove's height and press it toward the pulley's axis
    (3 N) — along the pulley until the slot is found; in the plane the policy keeps steering.
    Fixed once the belt lies over 150° of the groove (as tightened) and the robot starts to
    pull up (its reference 1 cm over the groove: the release); until then a started
    correction goes on while the fingertip stays beside the pulley (a person who lifted the
    belt to the slot keeps it there through the wrap, or the robot drags it back out).
    """

    human = HumanConfig(max_force_n=15.0)

    def __init__(self, task):
        from crdagger.sim.tasks import belt_assembly as ba

        self.task = task
        self._ba = ba

    def reset(self, physics) -> None:
        self._correcting = False

    def __call__(self, t_s: float, physics, T_ref: np.ndarray) -> Intent | None:
        ba, task = self._ba, self.task
        if not task.grasped(physics):
            self._correcting = False
            return None
        T = physics.robot.tcp_pose()
        B = task.groove_centre(physics, "big")
        rel = T[:3, 3] - B
        rad = float(np.hypot(rel[0], rel[1]))
        dz = float(rel[2])
        r_rim = ba.BIG_RADIUS + ba.FLANGE_OVERHANG + ba.BELT_RADIUS
        if not (rad <= r_rim + 0.012 and abs(dz) <= 0.02):
            self._correcting = False
            return None
        if T_ref[2, 3] > B[2] + 0.01 and task.wrap_rad(physics, "big") >= math.radians(150.0):
            self._correcting = False
            return Intent(fixed=True, reason="belt-off-slot")
        if not self._correcting and (
            -0.005 <= dz <= 0.009 or task.wrap_rad(physics, "small") < math.radians(90.0)
        ):
            return None
        self._correcting = True
        target = T.copy()  # in the plane, where the policy takes it (the push adds the press)
        target[2, 3] = B[2]
        target[:3, :3] = T_ref[:3, :3]
        push = np.zeros(6)
        push[:2] = -3.0 * rel[:2] / rad
        return Intent(T_target=target, push_world=push, reason="belt-off-slot")


class CableCue:
    """cable-routing: the cable is at the wrong height for the next clip's slot (the paper's
    "too high and miss a clip, or too low and get stuck by a clip").

    The next clip is the first one the cable is not in yet (the earlier ones hold it). Notices
    while the fingers are in that clip's sweep zone (past the clip by 1.5-10 cm along the
    route) and the span crosses the clip's line still on its mouth's side (not yet swept past
    the back wall) more than 2.5 mm above or below the slot's centre: half the slot's 5.5 mm
    gap, where a cable starts to ride over the upper lip or meet the lower jaw. Intent: raise
    or lower the hand by that error (the height a person reads off the cable at the clip), in
    the plane where the policy takes it. Fixed once the cable is in that clip's slot.
    """

    human = HumanConfig(max_force_n=10.0)
    LOOK_PERIOD_S = 0.02
    """How often the human re-reads the cable [s] (50 Hz; the ticks between reuse the last
    look with the current hand pose: finding the next clip and the span's crossing costs
    ~0.1 ms, too much for every 2 ms tick, and a person does not see faster)."""

    def __init__(self, task):
        from crdagger.sim.tasks import cable_routing as cr

        self.task = task
        self._cr = cr

    def reset(self, physics) -> None:
        self._correcting = False
        self._clip = -1
        self._next_look = -math.inf
        self._seen: float | bool | None = None

    def __call__(self, t_s: float, physics, T_ref: np.ndarray) -> Intent | None:
        if t_s >= self._next_look:
            self._next_look = t_s + self.LOOK_PERIOD_S
            self._seen = self._look(physics)
        if self._seen is None:
            return None
        if self._seen is True:
            return Intent(fixed=True, reason="cable-off-slot")
        T = physics.robot.tcp_pose()
        target = T.copy()
        target[2, 3] = T[2, 3] - self._seen
        target[:3, :3] = T_ref[:3, :3]
        return Intent(T_target=target, reason="cable-off-slot")

    def _look(self, physics) -> float | bool | None:
        """The span's height error at the next clip [m] to correct, True once the clip being
        corrected holds the cable, None when there is nothing to do."""
        cr, task = self._cr, self.task
        p = task.cable_points(physics)
        k = next((j for j in range(3) if not task.in_clip(physics, j, p)), None)
        if self._correcting and k != self._clip:
            self._correcting = False
            return True
        if k is None:
            return None
        ahead = float(physics.robot.tcp_pose()[0, 3] - task.slot_centre(physics, k)[0])
        q = task.span_at_clip(physics, k, p)
        if not (0.015 <= ahead <= 0.10) or q is None or q[0] < -cr.SLOT_DEPTH / 2:
            self._correcting = False
            return None
        if not self._correcting and abs(q[1]) <= 0.0025:
            return None
        self._correcting, self._clip = True, k
        return float(q[1])


CUES = {
    "gear-insert": GearCue,
    "book-flip": BookCue,
    "belt-assembly": BeltCue,
    "gear-insert-nomesh": GearCue,
    "cable-routing": CableCue,
}


def cue_for(task):
    """The cue for a task instance (``KeyError`` listing the known ones)."""
    try:
        return CUES[task.name](task)
    except KeyError:
        raise KeyError(
            f"no simulated-human cue for task {task.name!r}; known: {', '.join(CUES)}"
        ) from None
