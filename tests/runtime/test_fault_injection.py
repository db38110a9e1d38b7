"""Fault injection in rollouts (--inject-faults): a NaN or spiky F/T reading gives a stored,
flagged episode and the collection goes on; appends draw new cases; a lost store-creation race
gets the lock message."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from crdagger.cli.main import app
from crdagger.data.store import EpisodeStore
from crdagger.runtime.collect import CollectConfig, collect_to_store
from crdagger.runtime.episode import RuntimeConfig, run_episode
from crdagger.sim.robot import FaultInjection
from crdagger.sim.tasks import get_task


def _flat(s: str) -> str:
    return " ".join(s.split())


def test_spec_parses_validates_and_round_trips():
    f = FaultInjection.parse("nan:0.01,spike:0.02,dropout:0.01,jitter-ms:4,seed:3")
    assert (f.nan_rate, f.spike_rate, f.dropout_rate, f.jitter_ms, f.seed) == (
        0.01,
        0.02,
        0.01,
        4.0,
        3,
    )
    assert FaultInjection.parse(f.to_spec()) == f
    for bad, msg in [
        ("nan", "KEY:VALUE"),
        ("nan:2", "nan must be in [0, 1]"),
        ("blip:0.1", "unknown fault 'blip'"),
        ("spike:x", "not a number"),
        ("nan:0.1,nan:0.2", "given twice"),
        ("jitter-ms:-1", "jitter-ms must be"),
        ("", "empty"),
    ]:
        with pytest.raises(ValueError, match=msg.replace("[", r"\[").replace("]", r"\]")):
            FaultInjection.parse(bad)


def test_a_nan_wrench_gives_a_flagged_storable_episode(tmp_path):
    task = get_task("gear-insert")
    case = task.sample_training_case(np.random.default_rng(0))
    cfg = RuntimeConfig(duration_s=1.0, faults=FaultInjection(nan_rate=0.002, seed=1))
    rec = run_episode(task, case, task.expert(case, np.random.default_rng(1)), seed=1, config=cfg)
    assert not np.isfinite(rec.streams["robot"]["wrench_wrist"]).all()
    assert rec.meta["injected_faults"]["nan"] >= 1
    ep = rec.to_episode()  # used to raise "non-finite value at row 499" with no episode
    assert ep.meta.fault is not None and "non-finite sensor samples masked" in ep.meta.fault
    assert "controller fault: non-finite external wrench" in ep.meta.fault
    assert ep.meta.extra["sensor_faults"]["nonfinite"]["robot.wrench_wrist"] >= 1
    # Without faults the same episode is clean, and the robot behaves as before.
    clean = run_episode(
        task,
        case,
        task.expert(case, np.random.default_rng(1)),
        seed=1,
        config=RuntimeConfig(duration_s=1.0),
    )
    assert clean.to_episode().meta.fault is None


def test_collect_cli_with_injected_faults_stores_flagged_episodes(tmp_path):
    out = tmp_path / "f.zarr"
    args = [
        "collect",
        "--mode",
        "expert",
        "--task",
        "gear-insert",
        "--episodes",
        "2",
        "--out",
        str(out),
        "--no-track",
    ]
    r = CliRunner().invoke(
        app,
        [
            *args,
            "--inject-faults",
            "nan:0.0005,spike:0.002,dropout:0.01,jitter-ms:4,seed:2",
            "--json",
        ],
    )
    assert r.exit_code == 0, r.output
    payload = json.loads(r.stdout)
    assert payload["episodes"] == 2 and payload["faulted"] == 2
    store = EpisodeStore.open(out)
    assert len(store) == 2 and all(store.meta(i).fault for i in store)
    assert (
        store.meta(0).extra["inject_faults"]
        == "nan:0.0005,spike:0.002,dropout:0.01,jitter-ms:4,seed:2"
    )
    info = _flat(CliRunner().invoke(app, ["data", "info", str(out)]).output)
    assert "2 faulted episode(s)" in info and "episode 0:" in info, info
    val = CliRunner().invoke(app, ["data", "validate", str(out)])
    assert val.exit_code == 0 and "faulted: episode 1" in _flat(val.output), val.output
    bad = CliRunner().invoke(app, [*args, "--inject-faults", "nan:5"])
    assert (
        bad.exit_code == 2
        and "--inject-faults" in _flat(bad.output)
        and "nan must be in" in _flat(bad.output)
    )


def test_appending_with_the_same_seed_draws_new_cases(tmp_path):
    task = get_task("gear-insert")
    cfg = CollectConfig(mode="expert", episodes=1, seed=0, runtime=RuntimeConfig(duration_s=0.2))
    path = tmp_path / "a.zarr"
    collect_to_store(task, cfg, path)
    collect_to_store(task, cfg, path)
    store = EpisodeStore.open(path)
    cases = [store.meta(i).extra["case"] for i in store]
    seeds = [store.meta(i).seed for i in store]
    assert cases[0] != cases[1] and seeds[0] != seeds[1]
    # A new store with the same seed still reproduces the first draw exactly.
    collect_to_store(task, cfg, tmp_path / "b.zarr")
    assert EpisodeStore.open(tmp_path / "b.zarr").meta(0).extra["case"] == cases[0]


def test_losing_the_store_creation_race_gives_the_lock_message(tmp_path, monkeypatch):
    from crdagger.data import store as store_mod

    path = tmp_path / "race.zarr"
    real_rename = store_mod.os.rename
    held = []

    def rename(src, dst):
        # The other collect creates the same store and starts writing just before our rename.
        if ".creating-" in str(src) and not held:
            monkeypatch.setattr(store_mod.os, "rename", real_rename)
            held.append(EpisodeStore.create(path, task="gear-insert").writer())
        return real_rename(src, dst)

    monkeypatch.setattr(store_mod.os, "rename", rename)
    task = get_task("gear-insert")
    cfg = CollectConfig(mode="expert", episodes=1, runtime=RuntimeConfig(duration_s=0.2))
    try:
        with pytest.raises(store_mod.StoreLockedError, match="is locked by pid"):
            collect_to_store(task, cfg, path)
    finally:
        held[0].close()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
