"""The ``image`` stream of the episode store (issue 15 item 2): uint8 frames round-trip bit for
bit, a few frames per chunk, zstd + CRC32C like every other array; a damaged frame chunk is named
by read and validate; one frame size per store; stores without images load as before; and the
CLI: ``collect --obs image`` then ``data info`` shows the stream's bytes."""

from __future__ import annotations

import json

import numpy as np
import pytest
import zarr
from textutil import plain
from typer.testing import CliRunner

from crdagger.cli import data as data_cli
from crdagger.data.episode import Episode
from crdagger.data.errors import EpisodeCorruptError
from crdagger.data.info import store_info
from crdagger.data.merge import merge_stores
from crdagger.data.store import EpisodeStore, has_checksums
from crdagger.data.synthetic import synthetic_episode
from crdagger.data.validate import validate_store

runner = CliRunner()


def _with_images(seed: int, n: int = 7, hw: tuple[int, int] = (96, 96)) -> Episode:
    ep = synthetic_episode(seed=seed, task="synthetic", obs_width=3)
    t = ep.streams["obs"]["t"][:n]
    rgb = np.random.default_rng(seed).integers(0, 256, (len(t), *hw, 3), dtype=np.uint8)
    return Episode(meta=ep.meta, streams={**ep.streams, "image": {"t": t, "rgb": rgb}})


def _store(tmp_path, *episodes, name="s.zarr") -> EpisodeStore:
    store = EpisodeStore.create(tmp_path / name, task="synthetic")
    with store.writer() as w:
        for ep in episodes:
            w.append(ep)
    store.refresh()
    return store


def test_images_round_trip_checksummed_a_few_frames_per_chunk(tmp_path):
    ep = _with_images(0)
    store = _store(tmp_path, ep)
    got = store.read(0, "image")
    assert (
        got["rgb"].dtype == np.uint8
        and got["rgb"].tobytes() == ep.streams["image"]["rgb"].tobytes()
    )
    np.testing.assert_array_equal(got["t"], ep.streams["image"]["t"])
    assert store.image_shape == (96, 96, 3) and store.rows(0, "image") == 7
    arr = zarr.open_array(store.episode_dir(0) / "image" / "rgb", mode="r")
    assert has_checksums(arr) and arr.chunks == (2, 96, 96, 3)  # 64 KiB: 2 frames of 27 KiB
    assert "zstd" in [c.to_dict()["name"] for c in arr.metadata.codecs]
    # A window of frames decodes only the chunks under it.
    np.testing.assert_array_equal(
        store.read(0, "image", "rgb", slice(3, 5))["rgb"], ep.streams["image"]["rgb"][3:5]
    )
    assert validate_store(store.path).ok


def test_a_damaged_image_chunk_is_named(tmp_path):
    store = _store(tmp_path, _with_images(0), _with_images(1))
    chunk = store.episode_dir(1) / "image" / "rgb" / "c" / "1" / "0" / "0" / "0"
    b = bytearray(chunk.read_bytes())
    for k in range(len(b) // 2, len(b) // 2 + 32):
        b[k] ^= 0xFF
    chunk.write_bytes(bytes(b))
    with pytest.raises(EpisodeCorruptError, match="episode 1 stream 'image' field 'rgb'.*checksum"):
        EpisodeStore.open(store.path).read(1, "image")
    report = validate_store(store.path)
    assert [(p.episode, p.stream, p.field) for p in report.problems] == [(1, "image", "rgb")]
    res = runner.invoke(data_cli.app, ["validate", str(store.path)])
    assert res.exit_code == 1, res.output
    assert "episode 1 stream 'image' field 'rgb'" in plain(res.output)
    # A missing chunk file is named too.
    chunk.unlink()
    with pytest.raises(EpisodeCorruptError, match="stream 'image' field 'rgb'.*missing"):
        EpisodeStore.open(store.path).read(1, "image")


def test_one_frame_size_per_store(tmp_path):
    store = _store(tmp_path, _with_images(0))
    with store.writer() as w, pytest.raises(ValueError, match="image_shape"):
        w.append(_with_images(1, hw=(64, 64)))
    assert len(EpisodeStore.open(store.path)) == 1
    other = _store(tmp_path, _with_images(2, hw=(64, 64)), name="o.zarr")
    with pytest.raises(Exception, match="image shapes"):
        merge_stores([store.path, other.path], tmp_path / "m.zarr")
    merged = merge_stores(
        [store.path, _store(tmp_path, _with_images(3), name="p.zarr").path], tmp_path / "m2.zarr"
    )
    assert merged.image_shape == (96, 96, 3) and validate_store(merged.path).ok


def test_bad_frames_are_refused(tmp_path):
    ep = synthetic_episode(seed=0, task="synthetic", obs_width=3)
    t = ep.streams["obs"]["t"][:2]
    for rgb, msg in (
        (np.zeros((2, 8, 8), np.uint8), "expected rows of shape"),
        (np.zeros((2, 8, 8, 4), np.uint8), "expected rows of shape"),
        (np.zeros((2, 8, 8, 3), np.float32), "floats given for uint8"),
        (np.full((2, 8, 8, 3), 300), "outside uint8"),
    ):
        with pytest.raises(ValueError, match=msg):
            Episode(meta=ep.meta, streams={**ep.streams, "image": {"t": t, "rgb": rgb}})


def test_a_store_without_images_reads_as_before(tmp_path):
    store = _store(tmp_path, synthetic_episode(seed=0, task="synthetic", obs_width=3))
    assert store.image_shape is None and "image" not in store.streams(0)
    assert "image_shape" not in store.attrs
    info = store_info(store.path)
    assert info["streams"]["image"]["episodes"] == 0 and info["image_shape"] is None
    assert info["bytes_per_episode"] > 0 and validate_store(store.path).ok


def test_cli_collect_image_then_info_shows_its_bytes(tmp_path, monkeypatch):
    from crdagger.cli.main import app
    from crdagger.sim.camera import get_renderer

    try:
        get_renderer()
    except RuntimeError as e:
        pytest.skip(f"no offscreen GL context on this machine (MUJOCO_GL): {e}")
    monkeypatch.setenv("CRDAGGER_HOME", str(tmp_path))
    out = tmp_path / "img.zarr"
    args = ["collect", "--mode", "expert", "--task", "gear-insert", "--episodes", "1"]
    r = runner.invoke(app, [*args, "--obs", "image", "--out", str(out), "--no-track", "--json"])
    assert r.exit_code == 0, r.output
    store = EpisodeStore.open(out)
    rows = store.rows(0, "image")
    # One frame per 100 ms of the episode (ticks 0, 50, ... of the 2 ms loop).
    assert rows == store.rows(0, "obs") == int(np.ceil(store.rows(0, "robot") / 50))
    info = json.loads(runner.invoke(app, ["data", "info", str(out), "--json"]).output)
    img = info["streams"]["image"]
    assert img["episodes"] == 1 and img["rows"] == rows and img["bytes"] > 0
    assert img["bytes_per_episode"] == img["bytes"] and abs(img["rate_hz"] - 10.0) < 1e-6
    assert info["image_shape"] == [96, 96, 3] and info["bytes_per_episode"] > img["bytes"]
    shown = plain(runner.invoke(app, ["data", "info", str(out)]).output)
    assert "image" in shown and "per episode" in shown
    bad = runner.invoke(app, [*args, "--obs", "pixels", "--no-track"])
    assert bad.exit_code == 2 and "unknown --obs 'pixels'" in plain(bad.output)
