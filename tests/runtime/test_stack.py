"""The three-rate stack: realised rates, and a zero residual leaving the base bit-identical."""

import numpy as np
import pytest
import torch

from crdagger import geometry
from crdagger.policies.base import BasePolicy
from crdagger.policies.diffusion import DiffusionConfig, DiffusionPolicy
from crdagger.policies.residual import CompliantResidualPolicy, ResidualConfig
from crdagger.policies.residual_runner import ResidualRunner, ResidualTiming
from crdagger.runtime.episode import RuntimeConfig, run_episode
from crdagger.runtime.stack import PolicyStack, StackRates
from crdagger.sim.tasks import get_task


@pytest.fixture(scope="module")
def setup():
    torch.manual_seed(0)
    task = get_task("gear-insert")
    case = task.test_case(0)
    model = DiffusionPolicy(
        DiffusionConfig(
            obs_dim=task.obs_dim, down_dims=(16, 32), encoder_hidden=(32,), embed_dim=16
        )
    )
    # Normalisers from plausible data: observations and poses around the case's start.
    physics = task.make_physics(case)
    task.reset(physics, np.random.default_rng(0))
    obs = torch.tensor(
        np.stack([task.observe(physics, np.random.default_rng(k)) for k in range(8)]),
        dtype=torch.float32,
    )
    p9 = torch.tensor(geometry.matrix_to_pose9(physics.robot.tcp_pose()), dtype=torch.float32)
    act = p9 + 0.002 * torch.randn(64, 32, 9)
    model.fit_normalizers(obs[:, None].repeat(1, 2, 1), act)
    return task, case, BasePolicy(model.eval(), seed=1)


def _zero_residual(embed_dim):
    m = CompliantResidualPolicy(ResidualConfig(embed_dim=embed_dim))
    with torch.no_grad():
        last = m.head[-1]
        last.weight.zero_()
        last.bias.zero_()
        m.action_mean.copy_(torch.tensor([0, 0, 0, 1, 0, 0, 0, 1, 0] + [0.0] * 6))
    return ResidualRunner(m.eval(), ResidualTiming(lookahead_s=0.028))


def test_rates_are_1hz_50hz_500hz(setup):
    task, case, base = setup
    residual = _zero_residual(16)
    stack = PolicyStack(base, residual, seed=3)
    rec = run_episode(
        task, case, stack, seed=3, config=RuntimeConfig(duration_s=3.0, check_health=False)
    )
    assert len(rec.streams["robot"]["t"]) == 1500  # 500 Hz
    assert stack.n_residual_calls == 150  # 50 Hz over 3 s
    assert stack.n_base_calls == 3  # a re-plan every 12 x 100 ms = 1.2 s: at 0, 1.2, 2.4 s
    assert rec.streams["base_commands"]["poses"].shape == (3, 32, 7)
    assert rec.streams["residual"]["action"].shape == (150, 5, 15)


def test_zero_residual_leaves_the_base_bit_identical(setup):
    task, case, base = setup
    cfg = RuntimeConfig(duration_s=2.0, check_health=False)
    a = run_episode(task, case, PolicyStack(base, None, seed=5), seed=5, config=cfg)
    b = run_episode(task, case, PolicyStack(base, _zero_residual(16), seed=5), seed=5, config=cfg)
    for k in ("pose_meas", "pose_cmd", "pose_ref", "wrench_wrist"):
        np.testing.assert_array_equal(a.streams["robot"][k], b.streams["robot"][k])


def test_rates_are_validated(setup):
    import dataclasses

    _, _, base = setup
    r = _zero_residual(16)
    r.geometry = dataclasses.replace(r.geometry, frame_dt_s=1 / 37)  # not whole 2 ms ticks
    with pytest.raises(ValueError, match="whole number"):
        PolicyStack(base, r)
    with pytest.raises(ValueError):
        StackRates(control_dt_s=0.0)


def test_nan_force_samples_are_held_not_propagated():
    r = _zero_residual(4)
    w = np.ones((32, 6))
    w[10:12] = np.nan
    D, F = r.predict(np.zeros(4), np.tile([0, 0, 0, 1, 0, 0, 0, 1, 0.0], (3, 1)), w)
    assert np.all(np.isfinite(D)) and np.all(np.isfinite(F))


def test_the_residual_sees_the_force_window_training_cuts(setup):
    """At every query the stack hands the residual the contact wrenches that the dataset
    builder cuts from the recorded episode at that row (training.residual_data): the same
    rows, spaced, aligned and padded alike. Until session 13 the stack strided its already
    strided ring again, so a deployed residual saw 1 s at 32 ms spacing instead of the
    256 ms at 8 ms it was trained on."""
    from crdagger.human.corrector import SimulatedHuman
    from crdagger.human.cues import cue_for
    from crdagger.training.residual_data import force_window_rows

    task, case, base = setup
    residual = _zero_residual(16)
    seen = []
    predict = residual.predict_episodes

    def spy(runners, inputs):
        seen.extend(np.array(w, dtype=np.float32) for _, _, w in inputs)
        return predict(runners, inputs)

    # the stack calls it through the runner's type (one batched call per shared model)
    residual.__class__ = type("Spy", (type(residual),), {"predict_episodes": staticmethod(spy)})
    cue = cue_for(task)  # someone on the handle: the contact wrench is wrist minus handle
    rec = run_episode(
        task,
        case,
        PolicyStack(base, residual, seed=2),
        seed=2,
        human=SimulatedHuman(cue, cue.human, mode="delta", seed=0),
        config=RuntimeConfig(duration_s=1.5, check_health=False),
        mode="delta",
    )
    wc = rec.streams["robot"]["wrench_contact"]
    q = np.arange(len(seen)) * 10  # a query every 10 ticks from the first
    assert len(seen) == 75 and q[-1] < len(wc)
    want = wc[force_window_rows(q, residual.geometry, len(wc))].astype(np.float32)
    np.testing.assert_array_equal(np.stack(seen), want)
    assert np.ptp(want[:, :, :3]) > 0.5  # the forces move: the window's alignment is tested
