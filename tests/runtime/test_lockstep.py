"""Episodes in lockstep (runtime.episode.run_lockstep): an episode run beside others records
what it records alone. Scripted policies (no network) must match bit for bit whatever shares
the batch; policy stacks batch their network calls, so their episodes match to float32
rounding of the batched products, and a batch of one is the plain episode bit for bit (the
determinism digests, tests/runtime/test_determinism.py, run through the same code)."""

from __future__ import annotations

import numpy as np
import pytest
from rollouts import digests, tiny_stack, tiny_stack_models

from crdagger.evaluation.evaluate import EvalConfig, evaluate
from crdagger.runtime.episode import Rollout, RuntimeConfig, run_episode, run_lockstep
from crdagger.runtime.policies import PolicySpec
from crdagger.sim.tasks import get_task


def _scripted(task, j: int, policy: str):
    case = task.test_case(j)
    rng = np.random.default_rng(100 + j)
    source = "privileged" if policy == "expert" else "observed"
    return Rollout(case, task.expert(case, rng, source=source, use_force=False), seed=7 + j)


def test_scripted_episodes_in_lockstep_match_their_solo_runs_bit_for_bit():
    task = get_task("gear-insert")
    cfg = RuntimeConfig(duration_s=1.5)
    # Different cases, seeds and policies side by side.
    make = [(0, "expert"), (1, "degraded-expert"), (2, "expert")]
    together = run_lockstep(task, [_scripted(task, j, p) for j, p in make], cfg)
    for (j, p), rec in zip(make, together, strict=True):
        r = _scripted(task, j, p)
        alone = run_episode(task, r.case, r.policy, r.seed, config=cfg)
        assert digests(rec) == digests(alone), (j, p)


def test_episodes_of_different_lengths_leave_the_batch_and_the_rest_go_on():
    task = get_task("gear-insert")
    long_cfg = RuntimeConfig(duration_s=task.config.duration_s)
    ro = [_scripted(task, 0, "expert"), _scripted(task, 1, "expert")]
    recs = run_lockstep(task, ro, long_cfg)
    lengths = [len(r.streams["robot"]["t"]) for r in recs]
    assert all(r.success for r in recs)  # the expert finishes and settles before the timeout
    assert lengths[0] != lengths[1]
    for j, rec in enumerate(recs):
        r = _scripted(task, j, "expert")
        assert digests(rec) == digests(run_episode(task, r.case, r.policy, r.seed, config=long_cfg))


TOLERANCES = [
    ("robot", "t", 0.0),
    ("robot", "pose_meas", 5e-5),
    ("robot", "pose_cmd", 5e-5),
    ("robot", "wrench_contact", 5e-3),
    ("base_commands", "t", 0.0),
    ("base_commands", "poses", 2e-4),
    ("residual", "t", 0.0),
    ("residual", "action", 1e-5),
]


def test_policy_stacks_in_lockstep_batch_their_calls_and_match_solo_to_rounding():
    task = get_task("gear-insert")
    base, residual = tiny_stack_models(task)
    cfg = RuntimeConfig(duration_s=1.5)

    def rollouts():
        return [
            Rollout(task.test_case(j), tiny_stack(base, residual, j, 10 + j, 20 + j), seed=30 + j)
            for j in range(3)
        ]

    together_ro = rollouts()
    together = run_lockstep(task, together_ro, cfg)
    for j, rec in enumerate(together):
        solo_ro = rollouts()[j]
        alone = run_episode(task, solo_ro.case, solo_ro.policy, solo_ro.seed, config=cfg)
        a, b = rec.streams, alone.streams
        assert together_ro[j].policy.n_base_calls == solo_ro.policy.n_base_calls > 1
        assert together_ro[j].policy.n_residual_calls == solo_ro.policy.n_residual_calls > 10
        # Measured: poses within ~4 um, plans within ~2e-5, wrenches within ~0.7 mN.
        for stream, field, tol in TOLERANCES:
            np.testing.assert_allclose(a[stream][field], b[stream][field], atol=tol, rtol=0)
            assert a[stream][field].shape == b[stream][field].shape
        # Each episode kept its own noise: the plans of different episodes differ.
    p0 = together[0].streams["base_commands"]["poses"]
    p1 = together[1].streams["base_commands"]["poses"]
    assert not np.allclose(p0, p1)
    # Each episode's share of the policy time: positive, and within the batch's wall time.
    shares = [rec.meta["policy_s"] for rec in together]
    assert all(s > 0 for s in shares)
    assert sum(shares) < max(rec.meta["wall_time_s"] for rec in together)


def test_a_batch_of_one_is_the_plain_episode_for_a_stack():
    task = get_task("gear-insert")
    base, residual = tiny_stack_models(task)
    cfg = RuntimeConfig(duration_s=1.0)
    a = run_lockstep(
        task, [Rollout(task.test_case(1), tiny_stack(base, residual, 1, 2, 3), 4)], cfg
    )
    b = run_episode(task, task.test_case(1), tiny_stack(base, residual, 1, 2, 3), 4, config=cfg)
    assert digests(a[0]) == digests(b)


@pytest.mark.parametrize("workers", [1, 2])
def test_evaluation_in_batches_gives_the_same_rollouts_for_scripted_policies(workers):
    task = get_task("gear-insert")
    spec = PolicySpec(base="degraded-expert")
    rt = RuntimeConfig(duration_s=1.0)
    one = evaluate(task, spec, EvalConfig(episodes=5, seed=3, runtime=rt, batch=1))
    got = []
    batched = evaluate(
        task,
        spec,
        EvalConfig(episodes=5, seed=3, runtime=rt, batch=2, workers=workers),
        on_episode=lambda j, rec: got.append((j, rec.meta["seed"])),
    )
    assert batched.results == one.results and batched.case_index == one.case_index
    assert [j for j, _ in got] == list(range(5))
    with pytest.raises(ValueError, match="batch"):
        EvalConfig(batch=0)


@pytest.mark.parametrize("mode", ["delta", "offline"])
def test_collection_in_batches_records_what_it_records_one_at_a_time(mode):
    """The simulated human is per episode: a delta batch stores the same corrections; offline
    observation stops at the same failures and re-demonstrates the same cases."""
    from crdagger.runtime.collect import CollectConfig, collect

    task = get_task("gear-insert")
    rt = RuntimeConfig(duration_s=2.0)

    def run(batch):
        recs, rollouts = [], []
        cfg = CollectConfig(mode=mode, episodes=3, seed=5, batch=batch, runtime=rt)
        cfg.max_rollouts = 5
        summary = collect(
            task,
            cfg,
            on_episode=lambda i, r: recs.append((i, digests(r))),
            on_rollout=lambda j, r: rollouts.append((j, digests(r))),
        )
        return recs, rollouts, summary.corrections, summary.rollouts_observed

    one, two = run(1), run(2)
    assert one == two
    assert [i for i, _ in one[0]] == [0, 1, 2]
    if mode == "delta":
        assert sum(one[2]) > 0  # the human did correct: the comparison is not of empty streams


def test_collection_batch_defaults_to_one_for_scripted_policies():
    from crdagger.runtime.collect import CollectConfig

    assert CollectConfig(mode="delta").batch == 1
    assert CollectConfig(mode="expert").batch == 1
    with pytest.raises(ValueError, match="batch"):
        CollectConfig(mode="delta", batch=0)


def test_collect_cli_batch(tmp_path, monkeypatch):
    import json

    from textutil import plain
    from typer.testing import CliRunner

    from crdagger.cli.main import app
    from crdagger.data.store import EpisodeStore

    monkeypatch.setenv("CRDAGGER_HOME", str(tmp_path))
    base = ["collect", "--task", "gear-insert", "--mode", "none", "--policy", "degraded-expert"]
    base += ["--episodes", "2", "--no-track"]
    r = CliRunner().invoke(
        app, [*base, "--batch", "2", "--out", str(tmp_path / "s.zarr"), "--json"]
    )
    assert r.exit_code == 0, r.output
    assert len(EpisodeStore.open(tmp_path / "s.zarr")) == 2 and json.loads(r.stdout)
    r = CliRunner().invoke(app, [*base, "--batch", "0"])
    assert r.exit_code == 2 and "batch must be >= 1" in plain(r.output)
    delta = [a if a != "none" else "delta" for a in base]
    r = CliRunner().invoke(app, [*delta, "--batch", "2", "--interactive"])
    assert r.exit_code == 2 and "drop --batch" in plain(r.output)
