"""The simulated corrector at the handle (paper §3.1, §5.3; DESIGN.md §4 "Simulated human").

It watches the running policy with privileged state and behaves like the paper's demonstrator:

1. a task-specific :class:`Cue` says, each tick, whether a failure is coming and what the human
   would want instead (an :class:`Intent`: a target TCP pose and an extra push);
2. the human presses the button after a reaction delay (150-300 ms by default) — the delay is
   real: the policy keeps going meanwhile;
3. while pressed, it pushes the handle with a spring toward the intended pose (capped, with
   noise and limited bandwidth) plus the intent's push (e.g. holding books against the wall);
   the push goes through the wrist sensor into the admittance controller, so the robot moves by
   it while the policy keeps running underneath (delta mode);
4. it releases once the cue has reported "fixed" for a hold time (or at a time cap).

The cue never knows which method is running; it sees the policy's *reference* (what the
policy asks for, as a human feels through the handle) and privileged state. In take-over mode
the same human drives a robot whose stiffness is zero (the runtime switches the controller),
so the spring toward the intent is the only thing moving it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np

from crdagger.control.so3 import log_so3

Mode = Literal["delta", "takeover", "whole-episode"]
MODES: tuple[str, ...] = ("delta", "takeover", "whole-episode")


@dataclass
class Intent:
    """What the human wants now: ``T_target`` (4, 4) TCP pose in world (None = only push),
    ``push_world`` (6,) [N, N·m] an extra wrench in world axes (e.g. pressing toward a wall),
    ``fixed``: the situation is resolved (start counting toward release), ``reason``: a label
    recorded with the correction (for reports)."""

    T_target: np.ndarray | None = None
    push_world: np.ndarray = field(default_factory=lambda: np.zeros(6))
    fixed: bool = False
    reason: str = ""


class Cue(Protocol):
    """Task knowledge of a demonstrator: from privileged state and the policy's current
    reference, return an :class:`Intent` when a correction is needed (None otherwise)."""

    def reset(self, physics) -> None: ...

    def __call__(self, t_s: float, physics, T_ref: np.ndarray) -> Intent | None: ...


@dataclass
class HumanConfig:
    """Every parameter of the simulated demonstrator (units in names)."""

    reaction_min_s: float = 0.15
    reaction_max_s: float = 0.30
    """Reaction delay ~ U(min, max) between noticing and pressing the button."""
    stiffness_n_per_m: float = 1500.0
    """Spring from the measured TCP to the intended pose (the arm of a person guiding a tool)."""
    stiffness_nm_per_rad: float = 15.0
    integral_gain_per_s: float = 4.0
    """People keep pushing harder while the tool has not gone where they want (integral
    action): the spring force grows by ``stiffness * gain * ∫error dt`` until the cap."""
    damping_n_s_per_m: float = 40.0
    """The hand's own damping on the handle (passive, not filtered): a person holding a tool
    resists fast motion. Without it a human steering a free-jogging robot (take-over, K = 0)
    through the 4 Hz force bandwidth was measured to oscillate by ±30 mm."""
    damping_nm_s_per_rad: float = 0.5
    max_force_n: float = 15.0
    """Cap on the human's push (DESIGN.md §8: ≤ 15 N worked on the peg)."""
    max_torque_nm: float = 1.5
    noise_force_n: float = 0.5
    """Std of the human's force tremor (white, before the bandwidth filter)."""
    bandwidth_hz: float = 4.0
    """First-order low-pass on the push: people do not modulate force faster than a few Hz."""
    release_hold_s: float = 0.3
    """The cue must report ``fixed`` this long before the human lets go."""
    max_correction_s: float = 4.0
    """A correction is abandoned after this long (the human gives up)."""

    def __post_init__(self):
        if not (0 <= self.reaction_min_s <= self.reaction_max_s):
            raise ValueError("need 0 <= reaction_min_s <= reaction_max_s")
        for k in (
            "stiffness_n_per_m",
            "stiffness_nm_per_rad",
            "max_force_n",
            "max_torque_nm",
            "bandwidth_hz",
            "max_correction_s",
        ):
            v = getattr(self, k)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{k} must be > 0, got {v}")
        for k in (
            "noise_force_n",
            "release_hold_s",
            "integral_gain_per_s",
            "damping_n_s_per_m",
            "damping_nm_s_per_rad",
        ):
            v = getattr(self, k)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{k} must be >= 0, got {v}")


class SimulatedHuman:
    """Implements the runtime's ``Human`` protocol: ``act(t, physics) -> (wrench_world, held)``.

    ``mode="whole-episode"`` holds the button from start to end (the paper's second
    decomposition strategy) and still corrects only where the cue asks for it.
    """

    def __init__(
        self, cue: Cue, config: HumanConfig | None = None, mode: Mode = "delta", seed: int = 0
    ):
        if mode not in MODES:
            raise ValueError(f"unknown human mode {mode!r}; choose one of {', '.join(MODES)}")
        self.cue = cue
        self.config = config or HumanConfig()
        self.mode = mode
        self._seed = seed
        self.reset(None)

    def reset(self, physics) -> None:
        self._rng = np.random.default_rng(self._seed)
        self._noticed_at: float | None = None
        self._pressed_at: float | None = None
        self._fixed_since: float | None = None
        self._push = np.zeros(6)
        self._push_zero = True  # _push is exactly +0.0 everywhere (the idle fast path)
        self._integral = np.zeros(6)
        self._T_ref = None
        self.corrections: list[dict] = []
        if physics is not None:
            self.cue.reset(physics)

    def observe_reference(self, T_ref: np.ndarray) -> None:
        """The policy's current reference pose (what the human feels the robot wants)."""
        self._T_ref = T_ref

    @property
    def pressed(self) -> bool:
        return self._pressed_at is not None

    def act(self, t_s: float, physics) -> tuple[np.ndarray, bool]:
        c = self.config
        robot = physics.robot
        T_ref = self._T_ref if self._T_ref is not None else robot.tcp_pose()
        intent = self.cue(t_s, physics, T_ref)
        if self._pressed_at is None and self._push_zero and (intent is None or intent.fixed):
            # Idle, and nothing left of an earlier push: what the general path below computes
            # (no draw, a zero push), without its per-tick arithmetic on zeros.
            self._noticed_at = None
            return np.zeros(6), self.mode == "whole-episode"
        T_meas = robot.tcp_pose()
        target = np.zeros(6)
        if self._pressed_at is None:
            if intent is not None and not intent.fixed:
                if self._noticed_at is None:
                    self._noticed_at = t_s
                    self._delay = self._rng.uniform(c.reaction_min_s, c.reaction_max_s)
                if t_s - self._noticed_at >= self._delay:
                    self._pressed_at = t_s
                    self._fixed_since = None
                    self._integral[:] = 0.0
                    self.corrections.append(
                        {"start_s": t_s, "reason": intent.reason, "end_s": None}
                    )
            else:
                self._noticed_at = None
        if self._pressed_at is not None:
            if intent is not None:
                target = self._spring(T_meas, intent, physics.robot.dt_s)
            done = intent is None or intent.fixed
            if done:
                self._fixed_since = t_s if self._fixed_since is None else self._fixed_since
            else:
                self._fixed_since = None
            if (
                done and t_s - self._fixed_since >= c.release_hold_s
            ) or t_s - self._pressed_at > c.max_correction_s:
                self.corrections[-1]["end_s"] = t_s
                self._pressed_at = None
                self._noticed_at = None
                target = np.zeros(6)
        # Limited bandwidth and tremor: a first-order filter on the commanded push, which stays
        # within the caps (the filter output is a convex combination of capped targets).
        if self._pressed_at is not None:
            target[:3] += self._rng.normal(0.0, c.noise_force_n, 3)
            target = self._cap(target)
        a = 1.0 - math.exp(-2 * math.pi * c.bandwidth_hz * physics.robot.dt_s)
        self._push += a * (target - self._push)
        self._push_zero = False
        if self._pressed_at is None and float(self._push @ self._push) < 1e-4:
            self._push[:] = 0.0
            self._push_zero = True
        out = self._push.copy()
        if self._pressed_at is not None:
            tw = physics.robot.tcp_twist()  # TCP frame -> world
            R = T_meas[:3, :3]
            out[:3] -= c.damping_n_s_per_m * (R @ tw[:3])
            out[3:] -= c.damping_nm_s_per_rad * (R @ tw[3:])
            out = self._cap(out)
        held = self._pressed_at is not None or self.mode == "whole-episode"
        return out, held

    def _spring(self, T_meas: np.ndarray, intent: Intent, dt: float) -> np.ndarray:
        c = self.config
        w = np.array(intent.push_world, dtype=float)
        if intent.T_target is not None:
            e = np.empty(6)
            e[:3] = c.stiffness_n_per_m * (intent.T_target[:3, 3] - T_meas[:3, 3])
            e[3:] = c.stiffness_nm_per_rad * (
                T_meas[:3, :3] @ log_so3(T_meas[:3, :3].T @ intent.T_target[:3, :3])
            )
            w += e + self._integral
            # Anti-windup: stop integrating once the push is at its cap.
            if float(np.linalg.norm(w[:3])) < c.max_force_n:
                self._integral[:3] += c.integral_gain_per_s * e[:3] * dt
            if float(np.linalg.norm(w[3:])) < c.max_torque_nm:
                self._integral[3:] += c.integral_gain_per_s * e[3:] * dt
        return self._cap(w)

    def _cap(self, w: np.ndarray) -> np.ndarray:
        c = self.config
        f = float(np.linalg.norm(w[:3]))
        if f > c.max_force_n:
            w[:3] *= c.max_force_n / f
        tq = float(np.linalg.norm(w[3:]))
        if tq > c.max_torque_nm:
            w[3:] *= c.max_torque_nm / tq
        return w
