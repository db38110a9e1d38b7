"""Writing and reading episodes: exact round trips, lazy windows, queries, scale."""

from __future__ import annotations

import pickle
import time

import numpy as np
import pytest
from zarr.storage import LocalStore

from crdagger.data.errors import MissingStreamError, StoreError
from crdagger.data.schema import EpisodeMeta
from crdagger.data.store import EpisodeStore, append_episode
from crdagger.data.synthetic import synthetic_episode


def _assert_same(a, b):
    assert set(a.streams) == set(b.streams)
    for s in a.streams:
        for f in a.streams[s]:
            np.testing.assert_array_equal(a.streams[s][f], b.streams[s][f], err_msg=f"{s}/{f}")
            assert a.streams[s][f].dtype == b.streams[s][f].dtype
    assert a.meta == b.meta


def test_roundtrip_all_streams(tmp_path):
    ep = synthetic_episode(seed=5, obs_width=11, with_residual=True, offset_m=(0.002, 0, 0))
    store = EpisodeStore.create(tmp_path / "s.zarr", task="synthetic")
    assert append_episode(store, ep) == 0
    assert append_episode(tmp_path / "s.zarr", ep) == 1
    store = EpisodeStore.open(tmp_path / "s.zarr")
    assert len(store) == 2 and list(store) == [0, 1]
    _assert_same(store.read_episode(1), ep)
    assert store.obs_width == 11
    assert store.rows(0, "robot") == 1001 and store.duration_s(0) == pytest.approx(2.0)


def test_streaming_recorder_matches_one_shot(tmp_path):
    ep = synthetic_episode(seed=1, obs_width=4)
    store = EpisodeStore.create(tmp_path / "s.zarr", task="synthetic")
    with store.writer() as w:
        with w.begin(flush_rows=64) as rec:
            r = ep.streams["robot"]
            for k in range(len(r["t"])):  # row by row, as a 500 Hz loop would
                rec.append("robot", r["t"][k], **{f: r[f][k] for f in r if f != "t"})
            for s in ("buttons", "base_commands", "obs", "human_wrench"):
                rec.append_block(s, ep.streams[s])
            i = rec.commit(ep.meta)
    _assert_same(store.read_episode(i), ep)
    # Streamed arrays keep the full chunk size so later appends stay aligned.
    assert store._array(i, "robot", "pose_meas")[0].chunks == (4096, 7)


def test_recorder_rejects_time_going_back_and_incomplete(tmp_path):
    store = EpisodeStore.create(tmp_path / "s.zarr", task="synthetic")
    ep = synthetic_episode(duration_s=0.1)
    with store.writer() as w:
        with w.begin() as rec:
            rec.append_block("robot", ep.streams["robot"])
            # Single rows are checked when stacked (at the flush or the commit), not per call.
            rec.append(
                "robot", 0.01, **{f: v[0] for f, v in ep.streams["robot"].items() if f != "t"}
            )
            with pytest.raises(ValueError, match="already written"):
                rec.commit(ep.meta)
            rec.abort()
        with w.begin() as rec:
            with pytest.raises(KeyError, match="unknown stream 'camera'"):
                rec.append("camera", 0.0, rgb=1)
            rec.append("robot", 0.0, pose_meas=np.zeros(7))
            with pytest.raises(ValueError, match="a row has no field 'twist_meas'"):
                rec.commit(ep.meta)
        with w.begin() as rec:
            rec.append_block("buttons", ep.streams["buttons"])
            with pytest.raises(ValueError, match="missing required streams \\['robot'\\]"):
                rec.commit(ep.meta)
        with pytest.raises(ValueError, match="task 'other'"):
            w.append(synthetic_episode(duration_s=0.1, task="other"))
    assert len(EpisodeStore.open(tmp_path / "s.zarr")) == 0


def test_obs_width_is_fixed_per_store(tmp_path):
    store = EpisodeStore.create(tmp_path / "s.zarr", task="synthetic")
    with store.writer() as w:
        w.append(synthetic_episode(duration_s=0.1, obs_width=3))
        with pytest.raises(ValueError, match="width 5 != store width 3"):
            w.append(synthetic_episode(duration_s=0.1, obs_width=5))
        w.append(synthetic_episode(duration_s=0.1))  # no obs at all is fine
    assert len(EpisodeStore.open(store.path)) == 2


def test_read_window_and_fields(make_store):
    store = make_store(2)
    w = store.read_window(1, "robot", 0.5, 0.6, fields=["pose_meas"])
    assert set(w) == {"pose_meas"} and w["pose_meas"].shape == (50, 7)
    rows = store.read(1, "robot", "t", slice(250, 300))["t"]
    np.testing.assert_allclose(rows, np.arange(250, 300) / 500.0)
    np.testing.assert_array_equal(
        store.read(1, "robot", "t", slice(0, 9, 4))["t"], [0, 0.008, 0.016]
    )
    with pytest.raises(ValueError, match="step >= 1"):
        store.read(1, "robot", "t", slice(None, None, -1))
    with pytest.raises(KeyError, match="no field 'pose'"):
        store.read(0, "robot", "pose")
    with pytest.raises(
        MissingStreamError, match="episode 0 stream 'residual': stream not recorded"
    ):
        store.read(0, "residual")
    with pytest.raises(IndexError, match="no episode 7"):
        store.meta(7)


def test_window_read_touches_only_its_chunk(tmp_path, monkeypatch):
    """Reading 10 rows of a 3-chunk array fetches that one chunk, not the episode or store."""
    ep = synthetic_episode(duration_s=20.0, correction_s=None)  # 10001 rows: chunks of 4096
    store = EpisodeStore.create(tmp_path / "s.zarr", task="synthetic")
    with store.writer() as w:
        for _ in range(3):
            w.append(ep)
    store = EpisodeStore.open(store.path)
    fetched: list[str] = []
    original = LocalStore.get

    async def spy(self, key, *args, **kwargs):
        fetched.append(key)
        return await original(self, key, *args, **kwargs)

    monkeypatch.setattr(LocalStore, "get", spy)
    x = store.read(1, "robot", "pose_meas", slice(5000, 5010))["pose_meas"]
    np.testing.assert_array_equal(x, ep.streams["robot"]["pose_meas"][5000:5010])
    chunks = [k for k in fetched if "/c/" in k]
    assert chunks == ["episodes/000001/robot/pose_meas/c/1/0"], fetched


def test_table_and_queries(tmp_path):
    store = EpisodeStore.create(tmp_path / "s.zarr", task="synthetic")
    with store.writer() as w:
        for k, (mode, ok) in enumerate([("delta", True), ("delta", False), ("none", False)]):
            w.append(synthetic_episode(duration_s=0.2, seed=k, correction_mode=mode, success=ok))
    df = store.table()
    assert list(df.index) == [0, 1, 2]
    assert list(df["correction_mode"]) == ["delta", "delta", "none"]
    assert df["rows.robot"].tolist() == [101] * 3 and "stage.finish" in df
    assert store.episodes_where(correction_mode="delta", success=False) == [1]
    assert store.episodes_where(lambda m: m.seed >= 1) == [1, 2]
    with pytest.raises(KeyError, match="unknown metadata"):
        store.episodes_where(colour="red")


def test_pickle_reopens(make_store):
    store = make_store(2)
    clone = pickle.loads(pickle.dumps(store))
    assert len(clone) == 2
    np.testing.assert_array_equal(
        clone.read(1, "robot", "t")["t"], store.read(1, "robot", "t")["t"]
    )


def test_create_refuses_existing_and_checks_task(tmp_path):
    EpisodeStore.create(tmp_path / "s.zarr", task="gear")
    with pytest.raises(StoreError, match="already exists"):
        EpisodeStore.create(tmp_path / "s.zarr", task="gear")
    assert EpisodeStore.create(tmp_path / "s.zarr", task="gear", exist_ok=True).task == "gear"
    with pytest.raises(StoreError, match="holds task 'gear'"):
        EpisodeStore.create(tmp_path / "s.zarr", task="book", exist_ok=True)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_hundreds_of_episodes(tmp_path):
    """Scale smoke test: 200 short episodes append, list, query and read back quickly."""
    store = EpisodeStore.create(tmp_path / "s.zarr", task="synthetic")
    t0 = time.perf_counter()
    with store.writer() as w:
        for k in range(200):
            w.append(
                synthetic_episode(
                    duration_s=0.1,
                    seed=k,
                    with_human_wrench=False,
                    with_base_commands=False,
                    success=bool(k % 3),
                )
            )
    write_s = time.perf_counter() - t0
    store = EpisodeStore.open(store.path)
    t0 = time.perf_counter()
    df = store.table()
    x = store.read(157, "robot", "pose_meas", slice(10, 20))["pose_meas"]
    read_s = time.perf_counter() - t0
    assert len(store) == 200 and len(df) == 200 and df["success"].sum() == 133
    assert x.shape == (10, 7)
    assert store.meta(157).seed == 157
    # Generous bounds for a loaded 2-core CI box; typical: ~8 s and ~0.1 s.
    assert write_s < 40 and read_s < 5, (write_s, read_s)


def test_meta_types(make_store):
    m = make_store(1).meta(0)
    assert isinstance(m, EpisodeMeta) and m.task == "synthetic" and m.seed == 0
