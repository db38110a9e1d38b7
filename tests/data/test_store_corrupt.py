"""Damaged stores: clear errors naming episode and stream, other episodes fine, nothing touched."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from crdagger.data.errors import (
    EpisodeCorruptError,
    MissingStreamError,
    NotAStoreError,
    SchemaVersionError,
)
from crdagger.data.store import EpisodeStore
from crdagger.data.validate import validate_store


def _check_others_and_untouched(store_path, bad_episode, digest, before):
    store = EpisodeStore.open(store_path)
    for i in store:
        if i != bad_episode:
            assert store.read(i, "robot")["pose_meas"].shape == (1001, 7)
    report = validate_store(store_path)
    assert digest(store_path) == before, "reading or validating modified the store"
    return report


def test_missing_chunk(make_store, digest):
    store = make_store(3)
    chunk = store.episode_dir(1) / "robot" / "pose_meas" / "c" / "0" / "0"
    chunk.unlink()
    before = digest(store.path)
    with pytest.raises(
        EpisodeCorruptError,
        match=r"episode 1 stream 'robot' field 'pose_meas': chunk c/0/0 .*missing",
    ) as e:
        EpisodeStore.open(store.path).read(1, "robot")
    assert (e.value.episode, e.value.stream, e.value.field) == (1, "robot", "pose_meas")
    report = _check_others_and_untouched(store.path, 1, digest, before)
    assert not report.ok and report.bad_episodes == [1]
    assert [(p.episode, p.stream, p.field) for p in report.problems] == [(1, "robot", "pose_meas")]
    # The quick (structural) check finds it too.
    assert validate_store(store.path, deep=False).bad_episodes == [1]


def test_truncated_chunk(make_store, digest):
    store = make_store(3)
    chunk = store.episode_dir(2) / "buttons" / "t" / "c" / "0"
    chunk.write_bytes(chunk.read_bytes()[:5])
    before = digest(store.path)
    with pytest.raises(
        EpisodeCorruptError,
        match="episode 2 stream 'buttons' field 't': chunk checksum mismatch: .*truncated",
    ):
        EpisodeStore.open(store.path).read(2, "buttons")
    report = _check_others_and_untouched(store.path, 2, digest, before)
    assert [(p.episode, p.stream, p.field) for p in report.problems] == [(2, "buttons", "t")]


def test_missing_array_metadata(make_store, digest):
    store = make_store(3)
    (store.episode_dir(0) / "human_wrench" / "wrench" / "zarr.json").unlink()
    before = digest(store.path)
    with pytest.raises(
        EpisodeCorruptError, match="episode 0 stream 'human_wrench' field 'wrench': array metadata"
    ):
        EpisodeStore.open(store.path).read(0, "human_wrench")
    report = _check_others_and_untouched(store.path, 0, digest, before)
    assert report.bad_episodes == [0]
    assert "human_wrench" in str(report.problems[0])


def test_missing_required_stream(make_store, digest):
    store = make_store(3)
    shutil.rmtree(store.episode_dir(1) / "buttons")
    before = digest(store.path)
    with pytest.raises(MissingStreamError, match="episode 1 stream 'buttons'"):
        EpisodeStore.open(store.path).read(1, "buttons")
    report = _check_others_and_untouched(store.path, 1, digest, before)
    assert [(p.episode, p.stream) for p in report.problems] == [(1, "buttons")]


def test_missing_episode_metadata(make_store, digest):
    store = make_store(3)
    (store.episode_dir(1) / "zarr.json").unlink()
    before = digest(store.path)
    with pytest.raises(EpisodeCorruptError, match="episode 1: episode metadata .* missing"):
        EpisodeStore.open(store.path).meta(1)
    report = _check_others_and_untouched(store.path, 1, digest, before)
    assert report.bad_episodes == [1]
    df = EpisodeStore.open(store.path).table(skip_corrupt=True)
    assert list(df.index) == [0, 2] and df.attrs["corrupt"] == [1]


def test_wrong_schema_version(make_store, digest):
    store = make_store(1)
    f = store.path / "zarr.json"
    doc = json.loads(f.read_text())
    doc["attributes"]["crdagger_schema_version"] = 99
    f.write_text(json.dumps(doc))
    before = digest(store.path)
    with pytest.raises(
        SchemaVersionError, match="schema version 99; this crdagger reads versions 1, 2"
    ):
        EpisodeStore.open(store.path)
    report = validate_store(store.path)
    assert not report.ok and "schema version 99" in str(report.problems[0])
    assert digest(store.path) == before


def test_not_a_store(tmp_path):
    with pytest.raises(NotAStoreError, match="does not exist"):
        EpisodeStore.open(tmp_path / "nope")
    (tmp_path / "plain").mkdir()
    with pytest.raises(NotAStoreError, match="no zarr.json"):
        EpisodeStore.open(tmp_path / "plain")
    import zarr

    zarr.create_group(str(tmp_path / "other.zarr"))
    with pytest.raises(NotAStoreError, match="not a crdagger episode store"):
        EpisodeStore.open(tmp_path / "other.zarr")


def test_nonfinite_and_non_monotonic_values_are_reported(make_store):
    store = make_store(2)
    # Overwrite one chunk through zarr, as a buggy external tool might.
    import zarr

    arr = zarr.open_array(str(store.episode_dir(1) / "robot" / "wrench_contact"), mode="r+")
    x = arr[:]
    x[10, 1] = np.inf
    arr[:] = x
    t = zarr.open_array(str(store.episode_dir(0) / "robot" / "t"), mode="r+")
    tt = t[:]
    tt[20] = tt[19]
    t[:] = tt
    report = validate_store(store.path)
    msgs = sorted(str(p) for p in report.problems)
    assert msgs == [
        "episode 0 stream 'robot' field 't': timestamps not increasing at row 20 (0.038 -> 0.038)",
        "episode 1 stream 'robot' field 'wrench_contact': non-finite value at row 10",
    ]
