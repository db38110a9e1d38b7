"""Silent corruption is caught: every chunk of a new store carries a CRC32C that reads verify;
validate names the episode and stream, merge refuses a damaged chunk, decompose names the episode.
Stores written before checksums (schema 1) still load."""

from __future__ import annotations

import json

import numpy as np
import pytest
import zarr
from typer.testing import CliRunner

from crdagger.cli import data as data_cli
from crdagger.data import store as store_mod
from crdagger.data.decompose import DecomposeConfig, decompose_store
from crdagger.data.errors import EpisodeCorruptError, StoreError
from crdagger.data.merge import merge_stores
from crdagger.data.store import EpisodeStore
from crdagger.data.synthetic import synthetic_episode
from crdagger.data.validate import validate_store

runner = CliRunner()


def _flip_bytes(path, n=64):
    # In the middle of the chunk: without a checksum zstd decodes this to wrong numbers.
    b = bytearray(path.read_bytes())
    offset = len(b) // 2
    for k in range(offset, offset + n):
        b[k] ^= 0xFF
    path.write_bytes(bytes(b))


def test_every_array_of_a_new_store_has_a_checksum(make_store):
    store = make_store(1)
    assert store.attrs["crdagger_schema_version"] == 2
    arr = zarr.open_array(store.episode_dir(0) / "robot" / "pose_ref", mode="r")
    assert "crc32c" in [c.to_dict()["name"] for c in arr.metadata.codecs]


def test_flipped_bytes_are_detected_and_named(make_store, digest):
    store = make_store(2)
    _flip_bytes(store.episode_dir(0) / "robot" / "pose_ref" / "c" / "0" / "0")
    before = digest(store.path)
    with pytest.raises(
        EpisodeCorruptError, match="episode 0 stream 'robot' field 'pose_ref'.*checksum"
    ):
        EpisodeStore.open(store.path).read(0, "robot")
    # The other episode is fine, and the quick check (no decoding) cannot see it.
    assert EpisodeStore.open(store.path).read(1, "robot")["pose_ref"].shape == (1001, 7)
    report = validate_store(store.path)
    assert [(p.episode, p.stream, p.field) for p in report.problems] == [(0, "robot", "pose_ref")]
    res = runner.invoke(data_cli.app, ["validate", str(store.path)])
    assert res.exit_code == 1, res.output
    flat = " ".join(res.output.split())
    assert "episode 0 stream 'robot' field 'pose_ref'" in flat and "checksum" in flat, res.output
    assert digest(store.path) == before


def test_merge_refuses_a_truncated_or_flipped_chunk(make_store, tmp_path):
    a = make_store(2, name="a.zarr")
    chunk = a.episode_dir(1) / "robot" / "wrench_wrist" / "c" / "0" / "0"
    chunk.write_bytes(chunk.read_bytes()[:-20])  # the file exists, so a structural check passes
    out = tmp_path / "m.zarr"
    with pytest.raises(StoreError, match="episode 1 stream 'robot' field 'wrench_wrist'"):
        merge_stores([a.path], out)
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
    res = runner.invoke(data_cli.app, ["merge", str(a.path), "--out", str(out)])
    assert res.exit_code == 2 and "Traceback" not in res.output, res.output
    assert "episode 1 stream 'robot'" in " ".join(res.output.split())
    assert not out.exists()


def test_decompose_names_the_episode_of_corrupt_quaternions(tmp_path):
    store = EpisodeStore.create(tmp_path / "q.zarr", task="synthetic")
    good, bad = synthetic_episode(seed=0), synthetic_episode(seed=1)
    bad.streams["robot"]["pose_meas"][100:110, 3:] = 0.0  # a zero quaternion decodes fine
    with store.writer() as w:
        w.append(good)
        w.append(bad)
    with pytest.raises(StoreError, match="episode 1 stream 'robot' field 'pose_meas'.*row 100"):
        decompose_store(store.path, DecomposeConfig(lookahead_ms=0.0))
    assert not EpisodeStore.open(store.path).has_labels()
    # A corrupt chunk is named too (by the checksum).
    _flip_bytes(store.episode_dir(0) / "robot" / "pose_meas" / "c" / "0" / "0")
    with pytest.raises(StoreError, match="episode 0 stream 'robot' field 'pose_meas'"):
        decompose_store(store.path, DecomposeConfig(lookahead_ms=0.0))


def test_schema_1_store_without_checksums_still_loads(tmp_path, monkeypatch):
    # A store as crdagger wrote it before checksums: no crc32c codec, schema version 1.
    monkeypatch.setattr(store_mod, "_CHUNK_CODECS", store_mod._LEGACY_CHUNK_CODECS)
    store = EpisodeStore.create(tmp_path / "old.zarr", task="synthetic")
    with store.writer() as w:
        w.append(synthetic_episode(seed=0))
    root = store.path / "zarr.json"
    doc = json.loads(root.read_text())
    doc["attributes"]["crdagger_schema_version"] = 1
    root.write_text(json.dumps(doc))
    monkeypatch.undo()
    old = EpisodeStore.open(store.path)
    arr = zarr.open_array(old.episode_dir(0) / "robot" / "pose_ref", mode="r")
    assert "crc32c" not in [c.to_dict()["name"] for c in arr.metadata.codecs]
    assert old.read(0, "robot")["pose_ref"].shape == (1001, 7)
    report = validate_store(store.path)
    assert report.ok, report.problems
    assert any("no checksums" in n for n in report.notes), report.notes
    # Appending with this crdagger adds checksummed episodes; the store stays version 1.
    with old.writer() as w:
        w.append(synthetic_episode(seed=1))
    arr = zarr.open_array(old.episode_dir(1) / "robot" / "pose_ref", mode="r")
    assert "crc32c" in [c.to_dict()["name"] for c in arr.metadata.codecs]
    assert EpisodeStore.open(store.path).attrs["crdagger_schema_version"] == 1
    np.testing.assert_array_equal(
        EpisodeStore.open(store.path).read(1, "robot")["t"],
        synthetic_episode(seed=1).streams["robot"]["t"],
    )
