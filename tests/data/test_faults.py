"""Faulted episodes: non-finite samples masked and counted, F/T spikes found, the flag shown by
info and validate, and skipped by training unless asked for."""

from __future__ import annotations

import json

import numpy as np
from typer.testing import CliRunner

from crdagger.cli import data as data_cli
from crdagger.data.episode import Episode
from crdagger.data.faults import clean_streams, fault_reason, find_spikes
from crdagger.data.info import store_info
from crdagger.data.schema import EpisodeMeta
from crdagger.data.store import EpisodeStore
from crdagger.data.synthetic import synthetic_episode
from crdagger.data.validate import validate_store
from crdagger.training.datasets import training_episodes

runner = CliRunner()


def _faulted(seed: int, reason: str) -> Episode:
    ep = synthetic_episode(seed=seed)
    m = ep.meta.to_json()
    m["fault"] = reason
    return Episode(meta=EpisodeMeta.from_json(m), streams=ep.streams)


def test_nonfinite_samples_are_masked_and_counted_and_spikes_found():
    streams = synthetic_episode(seed=0).streams
    w = streams["robot"]["wrench_wrist"].copy()
    w[499] = np.nan
    w[500, 2] = np.inf
    w[700, 0] += 150.0  # a one-sample spike
    streams = {**streams, "robot": {**streams["robot"], "wrench_wrist": w}}
    clean, found = clean_streams(streams)
    x = clean["robot"]["wrench_wrist"]
    assert (
        np.isfinite(x).all() and np.array_equal(x[499], w[498]) and np.array_equal(x[500], w[498])
    )
    assert found == {"nonfinite": {"robot.wrench_wrist": 2}, "spikes": {"robot.wrench_wrist": 1}}
    assert np.isnan(w[499]).all(), "the input is not modified"
    reason = fault_reason(found, "non-finite external wrench")
    assert "robot.wrench_wrist 2" in reason and "spikes" in reason and "controller fault" in reason
    assert fault_reason(clean_streams(synthetic_episode(seed=1).streams)[1]) is None
    assert len(find_spikes(synthetic_episode(seed=1).streams["robot"]["wrench_wrist"])) == 0


def test_meta_fault_roundtrip_and_schema_1_controller_fault():
    m = EpisodeMeta(task="t", correction_mode="delta", success=False, fault="F/T spikes")
    assert EpisodeMeta.from_json(m.to_json()).fault == "F/T spikes" and m.faulted
    old = m.to_json()
    del old["fault"]
    assert EpisodeMeta.from_json(old).fault is None
    old["extra"] = {"fault": "non-finite external wrench"}
    assert EpisodeMeta.from_json(old).fault == "controller fault: non-finite external wrench"


def test_info_and_validate_show_faulted_episodes_and_training_skips_them(tmp_path):
    store = EpisodeStore.create(tmp_path / "f.zarr", task="synthetic")
    spiky = synthetic_episode(seed=2)
    spiky.streams["robot"]["wrench_wrist"][300, 1] -= 200.0  # stored by an old collector: unflagged
    with store.writer() as w:
        w.append(synthetic_episode(seed=0))
        w.append(_faulted(1, "non-finite sensor samples masked (robot.wrench_wrist 3)"))
        w.append(spiky)
    store.refresh()
    info = store_info(store.path)
    assert info["faulted_episodes"] == {
        "1": "non-finite sensor samples masked (robot.wrench_wrist 3)"
    }
    text = " ".join(runner.invoke(data_cli.app, ["info", str(store.path)]).output.split())
    assert "1 faulted episode" in text and "episode 1: non-finite sensor samples" in text, text
    report = validate_store(store.path)
    assert report.ok, report.problems  # faulted is not corrupt
    assert report.faulted == {1: "non-finite sensor samples masked (robot.wrench_wrist 3)"}
    assert any("episode 2" in n and "spike" in n for n in report.notes), report.notes
    res = runner.invoke(data_cli.app, ["validate", str(store.path), "--json"])
    assert res.exit_code == 0 and json.loads(res.stdout)["faulted"] == {
        "1": info["faulted_episodes"]["1"]
    }
    text = " ".join(runner.invoke(data_cli.app, ["validate", str(store.path)]).output.split())
    assert "faulted: episode 1" in text, text
    # Training reads only clean episodes unless asked.
    assert training_episodes(store) == [0, 2]
    assert training_episodes(store, include_faulted=True) == [0, 1, 2]
    from crdagger.training.methods import _select

    items = [it.episode for g in _select([store], frozenset({"delta"}), "pose_meas") for it in g]
    assert items == [0, 2]
