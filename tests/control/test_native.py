"""The compiled 500 Hz kernels (crdagger._native) give the same bits as their Python references.

Every path of each kernel is driven with both and compared bit for bit after every call: the
admittance law (eq. 1 and eq. 2, springs and speeds saturated, the workspace clamp, jogging,
every fault, the 500-step re-orthonormalisation, rotations near pi), the servo's period, the
F/T readout and the TCP pose, and then whole episodes (rigid contact, a simulated human, injected faults) run
once on each. Where the extension was not built the comparisons skip, saying so; CI sets
``CRDAGGER_REQUIRE_NATIVE=1`` so that there a missing build fails instead.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from crdagger import native
from crdagger.control import admittance as adm
from crdagger.control.so3 import exp_so3
from crdagger.sim import robot as rb

if not native.available():
    if os.environ.get("CRDAGGER_REQUIRE_NATIVE") == "1":
        raise RuntimeError("CRDAGGER_REQUIRE_NATIVE=1 but crdagger._native was not built")
    pytest.skip(
        "crdagger._native was not built (no C compiler at install): nothing to compare",
        allow_module_level=True,
    )

from crdagger import _native  # noqa: E402


def _pose(rng, scale_p=0.3, scale_r=1.0, base=None):
    T = np.eye(4) if base is None else base.copy()
    T[:3, :3] = T[:3, :3] @ exp_so3(rng.normal(0, scale_r, 3))
    T[:3, 3] += rng.normal(0, scale_p, 3)
    return T


def _pair(config):
    """Two controllers on one config, one per implementation."""
    a, b = adm.AdmittanceController(config), adm.AdmittanceController(config)
    a._step, b._step = _native.adm_step, adm._step_python
    return a, b


def _drive(a, b, refs, wrenches, wrench_refs):
    for i, (T, w, wr) in enumerate(zip(refs, wrenches, wrench_refs, strict=True)):
        out_a, out_b = a.step(T, w, wr).copy(), b.step(T, w, wr).copy()
        assert out_a.tobytes() == out_b.tobytes(), f"command differs at step {i}"
        assert a._st.tobytes() == b._st.tobytes(), f"state differs at step {i}"
        assert a.fault == b.fault
    return a


@pytest.mark.parametrize("law", ["eq1", "eq2"])
def test_admittance_step_is_bit_identical_on_a_long_random_walk(law, monkeypatch):
    """1,200 steps of a wandering reference and wrench: springs and speeds saturate, the
    finite-difference v_ref is exercised, and R is re-orthonormalised twice."""
    svd_calls = []
    svd = np.linalg.svd
    monkeypatch.setattr(np.linalg, "svd", lambda *a, **k: svd_calls.append(1) or svd(*a, **k))
    rng = np.random.default_rng(3)
    cfg = adm.AdmittanceConfig(law=law)
    a, b = _pair(cfg)
    T0 = _pose(rng, 0.1)
    T0[:3, 3] += [0.0, 0.0, 0.5]
    a.reset(T0), b.reset(T0)
    refs, T = [], T0.copy()
    for _ in range(1200):
        T = T.copy()
        T[:3, 3] += rng.normal(0, 0.004, 3)
        T[:3, :3] = T[:3, :3] @ exp_so3(rng.normal(0, 0.04, 3))
        refs.append(T)
    wrenches = rng.normal(0, [15, 15, 15, 1, 1, 1], (1200, 6))
    wrench_refs = [None if i % 3 else rng.normal(0, 3, 6) for i in range(1200)]
    _drive(a, b, refs, wrenches, wrench_refs)
    assert a.fault is None
    assert a._st[adm.ST_STEPS] == 1200
    assert len(svd_calls) == 4  # at steps 500 and 1000, on each controller


def test_admittance_clamps_jogging_and_large_rotations_are_bit_identical():
    """The workspace clamp (a reference far outside), jogging on and off, and a reference
    rotated by almost pi (log's symmetric-part branch)."""
    rng = np.random.default_rng(4)
    cfg = adm.AdmittanceConfig(workspace_max_m=[1.0, 1.0, 0.52], max_reference_jump_rad=4.0)
    a, b = _pair(cfg)
    T0 = np.eye(4)
    T0[:3, 3] = [0.0, 0.0, 0.5]
    a.reset(T0), b.reset(T0)
    up = T0.copy()
    up[2, 3] = 0.9  # beyond the workspace: the clamp acts
    _drive(a, b, [up] * 100, np.zeros((100, 6)), [None] * 100)
    for c in (a, b):
        c.set_jogging(True)
    _drive(a, b, [up] * 50, rng.normal(0, [10, 10, 10, 1, 1, 1], (50, 6)), [None] * 50)
    for c in (a, b):
        c.set_jogging(False)
    for axis in [(0.0, 0.0, 1.0), *rng.normal(size=(8, 3))]:
        # Almost pi about various axes: each branch of the axis choice, and its sign flip.
        flip = a.pose
        axis = np.asarray(axis) / np.linalg.norm(axis)
        flip[:3, :3] = flip[:3, :3] @ exp_so3((np.pi - 2e-5) * axis)
        _drive(a, b, [flip] * 5, np.zeros((5, 6)), [None] * 5)
    assert a.fault is None


@pytest.mark.parametrize(
    "bad, expect",
    [
        ("wrench_nan", "non-finite external wrench"),
        ("wrench_big", "external wrench out of range (|f| 400.0 N"),
        ("wrench_ref_inf", "non-finite reference wrench"),
        ("pose_nan", "non-finite reference pose"),
        ("jump", "reference jumped 50.0 mm"),
    ],
)
def test_admittance_faults_are_the_same_on_both(bad, expect):
    a, b = _pair(adm.AdmittanceConfig())
    T0 = np.eye(4)
    T0[2, 3] = 0.4
    a.reset(T0), b.reset(T0)
    _drive(a, b, [T0] * 5, np.ones((5, 6)), [None] * 5)
    T, w, wr = T0.copy(), np.ones(6), np.zeros(6)
    if bad == "wrench_nan":
        w[4] = np.nan
    elif bad == "wrench_big":
        w[:3] = [400.0, 0.0, 0.0]
    elif bad == "wrench_ref_inf":
        wr[0] = np.inf
    elif bad == "pose_nan":
        T[1, 3] = np.nan
    else:
        T[0, 3] += 0.05
    _drive(a, b, [T, T0], [w, np.ones(6)], [wr, None])
    assert a.fault is not None and a.fault.startswith(expect), a.fault


def test_admittance_takes_non_contiguous_and_list_inputs():
    """Views and lists are converted, not refused (the policy may hand either)."""
    a, b = _pair(adm.AdmittanceConfig())
    T0 = np.eye(4)
    T0[2, 3] = 0.4
    a.reset(T0), b.reset(T0)
    big = np.zeros((4, 8))
    big[:, ::2] = T0
    w = np.arange(12.0)[::2] * 0.1
    out = a.step(big[:, ::2], w, [0.0] * 6).copy()
    assert out.tobytes() == b.step(T0, w.copy(), np.zeros(6)).tobytes()


def test_servo_period_is_bit_identical():
    rng = np.random.default_rng(5)
    from crdagger.sim.scene import SceneSpec, build_model

    robot = rb.SimRobot(build_model(SceneSpec(world_xml="")))
    sv_a, sv_b = robot._sv.copy(), robot._sv.copy()
    ctrl_a, ctrl_b = np.zeros(robot.model.nu), np.zeros(robot.model.nu)
    target = robot.tcp_pose()
    for i in range(2000):
        # Large turns now and then: the unwrap of each angle to the previous branch.
        target = _pose(rng, 0.003, 0.6 if i % 97 == 0 else 0.02, target)
        _native.servo_step(sv_a, target, ctrl_a)
        rb._servo_python(sv_b, target, ctrl_b)
        assert sv_a.tobytes() == sv_b.tobytes(), f"servo state differs at period {i}"
        assert ctrl_a.tobytes() == ctrl_b.tobytes(), f"ctrl differs at period {i}"


def test_sensor_readout_is_bit_identical():
    rng = np.random.default_rng(6)
    P = np.zeros(rb.SN_SIZE)
    P[[rb.SN_FADR, rb.SN_TADR, rb.SN_SITE, rb.SN_BODY, rb.SN_MASS]] = 3, 9, 2, 1, 0.73
    P[rb.SN_G : rb.SN_G + 3] = [0.0, 0.0, -9.81]
    for _ in range(500):
        P[rb.SN_W :] = rng.normal(size=36)
        sd, xm = rng.normal(0, 20, 14), rng.normal(size=(3, 9))
        xp, com = rng.normal(size=(3, 3)), rng.normal(size=(2, 3))
        out_a, out_b = np.empty(6), np.empty(6)
        _native.sensor_wrench(P, sd, xm, xp, com, out_a)
        rb._wrench_python(P, sd, xm, xp, com, out_b)
        assert out_a.tobytes() == out_b.tobytes()


def test_frame_pose_is_the_same_on_both():
    rng = np.random.default_rng(7)
    xm, xp = rng.normal(size=(4, 9)), rng.normal(size=(4, 3))
    for i in range(4):
        a, b = np.full((4, 4), np.nan), np.full((4, 4), np.nan)
        _native.frame_pose(xm, xp, i, a)
        rb._pose_python(xm, xp, i, b)
        assert a.tobytes() == b.tobytes()
        assert a[3].tolist() == [0.0, 0.0, 0.0, 1.0] and a[1, 3] == xp[i, 1]


def test_segment_pose_and_compose_are_bit_identical():
    """The policy stack's per-tick interpolation (the buffered plan, the residual's frames)."""
    from crdagger.control import buffer

    rng = np.random.default_rng(8)
    for k in range(300):
        T0, T1 = _pose(rng), _pose(rng, 0.05, 0.3 if k % 10 else 3.1)
        seg = buffer.pose_segment(T0, T1)
        for s in (0.0, rng.uniform(), 1.0):
            a, b = np.empty((4, 4)), np.empty((4, 4))
            _native.segment_pose(seg, s, a)
            buffer.segment_pose_python(seg, s, b)
            assert a.tobytes() == b.tobytes()
        a, b = np.empty((4, 4)), np.empty((4, 4))
        _native.compose(T0, T1, a)
        buffer.compose_python(T0, T1, b)
        assert a.tobytes() == b.tobytes()
        np.testing.assert_allclose(a, T0 @ T1, atol=1e-12)
    np.testing.assert_allclose(buffer.pose_on_segment(seg, 1.0), T1, atol=1e-9)


def test_kernels_refuse_short_buffers_with_a_clear_error():
    with pytest.raises(ValueError, match="state: need 69 float64 values"):
        _native.adm_step(np.zeros(10), np.eye(4), np.zeros(6), np.zeros(6), np.eye(4))
    with pytest.raises(ValueError, match="state: need 52"):
        _native.servo_step(np.zeros(10), np.eye(4), np.zeros(6))
    with pytest.raises(ValueError, match="xmat: need 27"):
        _native.frame_pose(np.zeros((2, 9)), np.zeros((3, 3)), 2, np.empty((4, 4)))
    # Huge indices or sizes cannot wrap around the size checks.
    with pytest.raises(ValueError, match="xmat: need"):
        _native.frame_pose(np.zeros((4, 9)), np.zeros((4, 3)), 2**30, np.empty((4, 4)))
    with pytest.raises(ValueError, match="index must be in"):
        _native.frame_pose(np.zeros((4, 9)), np.zeros((4, 3)), 389999999999999999, np.empty((4, 4)))
    P = np.zeros(rb.SN_SIZE)
    for bad in (1e18, -1.0, 2.5, np.nan):
        P[rb.SN_SITE] = bad
        with pytest.raises(ValueError, match="site index must be a whole number"):
            _native.sensor_wrench(
                P, np.zeros(9), np.zeros(9), np.zeros(3), np.zeros(3), np.empty(6)
            )
    # A transform must be (4, 4), not merely 16 values.
    with pytest.raises(ValueError, match="A must be a \\(4, 4\\) transform"):
        _native.compose(np.zeros(16), np.eye(4), np.empty((4, 4)))
    with pytest.raises(ValueError, match="T_ref must be a"):
        _native.adm_step(
            np.zeros(adm.ST_SIZE), np.zeros((4, 5)), np.zeros(6), np.zeros(6), np.eye(4)
        )
    # Another dtype, or a view that is not contiguous, is refused rather than misread.
    with pytest.raises(TypeError, match="B must be float64"):
        _native.compose(np.eye(4), np.eye(4, dtype=np.float32), np.empty((4, 4)))
    with pytest.raises((BufferError, ValueError)):
        _native.compose(np.eye(8)[::2, ::2], np.eye(4), np.empty((4, 4)))


def _on_both(run, monkeypatch):
    """``run()`` on the compiled kernels, then on the Python references: every stream of the
    two recordings must have the same bytes. Returns the compiled run's recording."""
    monkeypatch.delenv("CRDAGGER_PURE_PYTHON", raising=False)
    assert native.active()
    compiled = run()
    monkeypatch.setenv("CRDAGGER_PURE_PYTHON", "1")
    assert not native.active()
    reference = run()
    assert set(compiled.streams) == set(reference.streams)
    for s, fields in compiled.streams.items():
        for f, v in fields.items():
            assert v.tobytes() == reference.streams[s][f].tobytes(), f"{s}/{f} differs"
    return compiled


@pytest.mark.parametrize(
    "task_name, mode, faults",
    [
        ("gear-insert", "expert", None),
        ("book-flip", "delta", None),  # the simulated human correcting
        ("gear-insert", "delta", "spike:0.01,dropout:0.02,jitter-ms:4,seed:2"),
    ],
)
def test_whole_episodes_are_bit_identical(task_name, mode, faults, monkeypatch):
    """A collected episode (contact; the simulated human's corrections; injected F/T faults
    and latency jitter), once on each implementation: every stream, bit for bit."""
    from crdagger.runtime.collect import CollectConfig, collect
    from crdagger.runtime.episode import RuntimeConfig
    from crdagger.sim.robot import FaultInjection
    from crdagger.sim.tasks import get_task

    runtime = RuntimeConfig(duration_s=5.0, faults=FaultInjection.parse(faults) if faults else None)
    cfg = CollectConfig(mode=mode, policy="degraded-expert", episodes=1, seed=11, runtime=runtime)

    def run():
        recs = []
        collect(get_task(task_name), cfg, on_episode=lambda i, rec: recs.append(rec))
        return recs[0]

    compiled = _on_both(run, monkeypatch)
    if mode == "delta" and faults is None:
        assert compiled.streams["buttons"]["t"].size > 0  # the human did correct


def test_a_policy_stack_episode_is_bit_identical(monkeypatch):
    """The path evaluation spends its time in: a seeded base + residual stack on the gear
    (the buffered plan's and the residual frames' interpolation, composed every tick)."""
    from rollouts import tiny_stack, tiny_stack_models

    from crdagger.runtime.episode import RuntimeConfig, run_episode
    from crdagger.sim.tasks import get_task

    task = get_task("gear-insert-nomesh")
    base, residual = tiny_stack_models(task)

    def run():
        stack = tiny_stack(base, residual, base_seed=1, residual_seed=4, seed=3)
        return run_episode(
            task, task.test_case(0), stack, seed=3, config=RuntimeConfig(duration_s=2.0)
        )

    compiled = _on_both(run, monkeypatch)
    assert set(compiled.streams) >= {"residual", "base_commands"}
