"""The three-rate policy stack (paper Appendix "Controller Architecture"):

- the **base policy** re-plans at ~1 Hz: 32 poses 100 ms apart from the latest observation
  history, of which the first ``n_action_steps`` (12) are executed before the next plan; a
  :class:`~crdagger.control.TimedPoseBuffer` interpolates them into a reference every tick;
- the **residual** runs at 50 Hz: it predicts 5 frames 20 ms apart of (delta pose, target
  wrench), applied on top of the base pose at the matching time;
- the **admittance controller** (in :func:`crdagger.runtime.episode.run_episode`) runs at
  500 Hz on the combined pose and target wrench.

Timing of the residual. Its labels are ``Δ(t) = inv(T_ref[t - L]) @ T_meas[t]`` (paper eq. 3,
L the look-ahead the data was decomposed with): the pose the robot *reached* at t relative to
what was commanded L earlier. So to make the robot reach ``T_base · Δ`` at time t + L, the
stack commands, at tick t, the residual frame for time t + L. The stack also records each base
plan (``base_commands``) and residual output (``residual``) for the episode store, so the next
DAgger round can label corrections against the base policy alone.

Policies see only what a real robot has: observations, the measured TCP pose and the contact
wrench from the two force sensors — never privileged state.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from crdagger import geometry, native
from crdagger.control import TimedPoseBuffer
from crdagger.control.buffer import compose_python, pose_segment, segment_pose_python
from crdagger.sim.tasks.base import Policy


@dataclass
class StackRates:
    """The control period the stack is called at. The residual's own timing (query period,
    force-window stride, pose-history stride) comes from its sample geometry
    (:class:`~crdagger.policies.residual.ResidualGeometry`), as it was trained."""

    control_dt_s: float = 0.002

    def __post_init__(self):
        if not self.control_dt_s > 0:
            raise ValueError(f"control_dt_s must be > 0, got {self.control_dt_s}")


class ResidualModel(Protocol):
    """What the stack needs from a residual: numpy in, numpy out (see
    :class:`crdagger.policies.residual_runner.ResidualRunner`)."""

    geometry: Any
    """A :class:`~crdagger.policies.residual.ResidualGeometry`."""
    lookahead_s: float
    use_force: bool
    base_action: bool
    """False: the pose input is relative to the newest measured pose, not the base command."""

    def predict(
        self, embedding: np.ndarray, poses9: np.ndarray, wrench: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray]:
        """-> (deltas (H, 4, 4), wrenches (H, 6))."""
        ...

    @staticmethod
    def predict_episodes(runners: list, inputs: list[tuple]) -> list[tuple[np.ndarray, np.ndarray]]:
        """:meth:`predict` for several episodes (runners sharing one model) in one call."""
        ...


class PolicyStack(Policy):
    """A :class:`~crdagger.sim.tasks.base.Policy` made of a base policy (and a residual).

    ``base`` is a :class:`~crdagger.policies.base.BasePolicy`; ``residual`` optional.
    Counters ``n_base_calls`` / ``n_residual_calls`` let tests check the realised rates.
    """

    def __init__(
        self,
        base,
        residual: ResidualModel | None = None,
        rates: StackRates | None = None,
        seed: int = 0,
    ):
        self.base = base
        self.residual = residual
        self.rates = rates or StackRates()
        if residual is not None:  # validated once: a period the control loop cannot hit
            self._query_every = residual.geometry.query_ticks(self.rates.control_dt_s)
        self.seed = seed
        self.base_sees_images = getattr(base, "image_shape", None) is not None
        """The base needs wrist-camera frames: run it with ``RuntimeConfig(obs="image")``."""
        self.done = False
        self.paused = False
        self._tick = 0

    # -- Policy protocol -------------------------------------------------------------------
    def reset(self, physics) -> None:
        self.base.reset(self.seed)
        self.done = False
        self.paused = False
        self._tick = 0
        self._buffer = TimedPoseBuffer(capacity=4096)
        self._next_plan_t = 0.0
        self._hist: np.ndarray | None = None
        self._t_obs = -1.0
        self._obs_seen: np.ndarray | None = None
        self.n_base_calls = 0
        self.n_residual_calls = 0
        self.base_log: list[tuple[float, np.ndarray, np.ndarray]] = []
        self.residual_log: list[tuple[float, np.ndarray]] = []
        r = self.residual
        if r is not None:
            g = r.geometry
            self._emb = None
            # The force window as training samples it (training.residual_data): force_window
            # contact wrenches wrench_stride ticks apart, the newest at the latest tick that
            # is a multiple of the stride, the episode's first reading repeated before it.
            self._wrench_ring = np.empty((g.force_window, 6))
            self._wrench_ring[:] = physics.robot.contact_wrench()
            self._pose_ring = np.zeros(((g.pose_history - 1) * g.pose_history_stride + 1, 4, 4))
            self._pose_ring[:] = physics.robot.tcp_pose()
            self._res_t = -np.inf
            self._res_delta = np.broadcast_to(np.eye(4), (g.horizon, 4, 4)).copy()
            self._res_wrench = np.zeros((g.horizon, 6))
            self._res_segs: list = [None] * (g.horizon - 1)  # the frames' segments, as used
            self._segment_pose = native.pick("segment_pose", segment_pose_python)
            self._compose = native.pick("compose", compose_python)
        self._w_ref = np.zeros(6)
        # A base with force input: its wrench window, filled with the wrench at the start (as
        # the training samples repeat the episode's first row).
        W = getattr(self.base, "force_window", 0)
        self._base_wrench = None
        if W:
            self._base_wrench = np.zeros((W, 6))
            self._base_wrench[:] = physics.robot.contact_wrench()

    def clear_commands(self) -> None:
        """Take-over: drop the buffered plan; the base re-plans when the human lets go."""
        self._buffer.clear()
        self.paused = True

    def resume(self, t_s: float) -> None:
        self.paused = False
        self._next_plan_t = t_s

    def act(self, t_s: float, physics, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        return step_stacks([self], t_s, [physics], [obs])[0]

    # -- the phases of one tick (see step_stacks) ---------------------------------------------
    def _observe(self, physics, t_s: float, obs: np.ndarray) -> bool:
        """Take a new observation (the runtime passes the same array between 10 Hz frames) and,
        for a base on images, the wrist-camera frame rendered with it
        (``physics.episode["image"]``); True when the residual needs its embedding of the new
        history."""
        robot = physics.robot
        bw = self._base_wrench
        if bw is not None and self._tick % self.base.force_stride == 0:
            bw[:-1] = bw[1:]
            bw[-1] = robot.contact_wrench()
        if self._obs_seen is not None and obs is self._obs_seen:
            return False
        self._obs_seen = obs
        kw = {"image": physics.episode.get("image")} if self.base_sees_images else {}
        self._hist = (
            self.base.observe(obs, **kw) if bw is None else self.base.observe(obs, bw, **kw)
        )
        self._t_obs = t_s
        return self.residual is not None

    def _wants_plan(self, t_s: float) -> bool:
        return not self.paused and (t_s >= self._next_plan_t - 1e-9 or len(self._buffer) == 0)

    def _take_plan(self, robot, t_s: float, poses: np.ndarray) -> None:
        times = self._t_obs + self.base.action_offsets_s
        if len(self._buffer) == 0:  # first plan (or after take-over): start from here
            self._buffer.append(
                t_s - 1e-6, robot.tcp_pose() if self.n_base_calls == 0 else poses[0]
            )
        self._buffer.replace_from(times, poses)
        self._next_plan_t = self._t_obs + self.base.n_action_steps * self.base.action_dt_s
        self.n_base_calls += 1
        self.base_log.append((t_s, times, poses))

    def _residual_input(self, robot, T_base: np.ndarray) -> tuple | None:
        """Advance the residual's wrench and pose rings; at a query tick, its network input
        ``(embedding, poses9, wrench window)``."""
        r = self.residual
        g = r.geometry
        k = self._tick
        if k % g.wrench_stride == 0:
            self._wrench_ring[:-1] = self._wrench_ring[1:]
            self._wrench_ring[-1] = robot.contact_wrench()
        if k % self._query_every:
            return None
        self._pose_ring[:-1] = self._pose_ring[1:]
        self._pose_ring[-1] = robot.tcp_pose()
        # The pose input's reference: the base command, or (the contact-blind arm) the
        # newest measured pose, so the base command reaches no input.
        T_ref = T_base if getattr(r, "base_action", True) else self._pose_ring[-1]
        T_inv = geometry.invert(T_ref)
        idx = np.arange(g.pose_history) * g.pose_history_stride
        poses9 = geometry.matrix_to_pose9(T_inv @ self._pose_ring[idx])
        wrench = self._wrench_ring if r.use_force else None
        return self._emb, poses9, wrench

    def _take_residual(self, t_s: float, deltas: np.ndarray, wrenches: np.ndarray) -> None:
        self._res_delta, self._res_wrench = deltas, wrenches
        self._res_segs = [None] * (len(deltas) - 1)
        self._res_t = t_s
        self.n_residual_calls += 1
        self.residual_log.append(
            (t_s, np.concatenate([geometry.matrix_to_pose9(deltas), wrenches], axis=1))
        )

    def _output(self, t_s: float, T_base: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        self._tick += 1
        r = self.residual
        if r is None:
            return T_base, None
        g = r.geometry
        # The frame for t + L (see the module docstring), linearly between frames.
        j = (t_s + r.lookahead_s - self._res_t) / g.frame_dt_s - 1.0
        j = min(max(j, 0.0), g.horizon - 1.0)
        i0 = int(j)
        i1 = min(i0 + 1, g.horizon - 1)
        a = j - i0
        if a == 0.0 or i0 == i1:
            D = self._res_delta[i0]
        else:  # ten ticks share a pair of frames: its segment is computed once
            seg = self._res_segs[i0]
            if seg is None:
                seg = self._res_segs[i0] = pose_segment(self._res_delta[i0], self._res_delta[i1])
            D = np.empty((4, 4))
            self._segment_pose(seg, a, D)
        w0, w1, b = self._res_wrench[i0].tolist(), self._res_wrench[i1].tolist(), 1 - a
        self._w_ref[:] = [b * w0[i] + a * w1[i] for i in range(6)]  # 6 floats: no numpy
        out = np.empty((4, 4))
        self._compose(T_base, D, out)
        return out, self._w_ref

    def streams(self) -> dict[str, dict[str, np.ndarray]]:
        """``base_commands`` and ``residual`` streams for the episode store."""
        out: dict[str, Any] = {}
        if self.base_log:
            out["base_commands"] = {
                "t": np.array([b[0] for b in self.base_log]),
                "pose_t": np.stack([b[1] for b in self.base_log]),
                "poses": np.stack([geometry.matrix_to_pose7(b[2]) for b in self.base_log]),
            }
        if self.residual_log:
            out["residual"] = {
                "t": np.array([r[0] for r in self.residual_log]),
                "action": np.stack([r[1] for r in self.residual_log]).astype(np.float32),
            }
        return out


def step_stacks(
    stacks: list[PolicyStack], t_s: float, physics: list, obs: list[np.ndarray]
) -> list[tuple[np.ndarray, np.ndarray | None]]:
    """One control tick of several episodes' stacks in lockstep (all at time ``t_s``), each
    network call batched over the episodes that need it this tick: the residual's embedding
    of a new observation, the base's re-plans, then the residual queries (which read the new
    plan). Per episode the operations are those of :meth:`PolicyStack.act` in its order, so
    a lockstep batch of one is a plain episode bit for bit; in a larger batch an episode's
    actions differ only by float32 rounding of the batched matrix products."""
    from crdagger.policies.base import BasePolicy

    n = len(stacks)
    robots = [p.robot for p in physics]
    todo = [i for i in range(n) if stacks[i]._observe(physics[i], t_s, obs[i])]
    for group in _by_model(todo, stacks, lambda s: s.base):
        embs = BasePolicy.encode_episodes(
            [stacks[i].base for i in group], [stacks[i]._hist for i in group]
        )
        for i, e in zip(group, embs, strict=True):
            stacks[i]._emb = e
    todo = [i for i in range(n) if stacks[i]._wants_plan(t_s)]
    for group in _by_model(todo, stacks, lambda s: s.base):
        plans = BasePolicy.act_episodes(
            [stacks[i].base for i in group], [stacks[i]._hist for i in group]
        )
        for i, poses in zip(group, plans, strict=True):
            stacks[i]._take_plan(robots[i], t_s, poses)
    T_base = [
        s._buffer.at(t_s) if len(s._buffer) else robots[i].tcp_pose() for i, s in enumerate(stacks)
    ]
    queries = {}
    for i, s in enumerate(stacks):
        if s.residual is not None:
            q = s._residual_input(robots[i], T_base[i])
            if q is not None:
                queries[i] = q
    for group in _by_model(list(queries), stacks, lambda s: s.residual):
        runner = type(stacks[group[0]].residual)
        outs = runner.predict_episodes(
            [stacks[i].residual for i in group], [queries[i] for i in group]
        )
        for i, (deltas, wrenches) in zip(group, outs, strict=True):
            stacks[i]._take_residual(t_s, deltas, wrenches)
    return [s._output(t_s, T_base[i]) for i, s in enumerate(stacks)]


def _by_model(indices: list[int], stacks: list[PolicyStack], part) -> list[list[int]]:
    """``indices`` grouped by the network object behind ``part(stack)``, in order: one batched
    call per shared model."""
    groups: dict[int, list[int]] = {}
    for i in indices:
        groups.setdefault(id(part(stacks[i]).model), []).append(i)
    return list(groups.values())
