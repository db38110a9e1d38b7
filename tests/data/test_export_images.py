"""Wrist-camera frames in the exports (issue 15 item 2): Diffusion Policy's ReplayBuffer gets
``data/camera_0`` (T, H, W, 3) uint8, one frame per chunk, the frame of each step; LeRobot v3 an
``observation.images.wrist`` image feature (PNG per frame in the parquet) with per-channel
statistics; a store where not every episode has frames exports without them, saying so."""

from __future__ import annotations

import io
import json

import numpy as np
import pyarrow.parquet as pq
import zarr
from PIL import Image

from crdagger.data.episode import Episode
from crdagger.data.export import export_diffusion_policy, export_lerobot
from crdagger.data.store import EpisodeStore
from crdagger.data.synthetic import synthetic_episode

HW = (24, 32)


def _episode(seed: int, images: bool = True) -> Episode:
    ep = synthetic_episode(seed=seed, task="synthetic", obs_width=3, duration_s=1.0)
    if not images:
        return ep
    t = ep.streams["obs"]["t"]
    rgb = np.random.default_rng(seed).integers(0, 256, (len(t), *HW, 3), dtype=np.uint8)
    return Episode(meta=ep.meta, streams={**ep.streams, "image": {"t": t, "rgb": rgb}})


def _store(path, *episodes) -> EpisodeStore:
    store = EpisodeStore.create(path, task="synthetic")
    with store.writer() as w:
        for ep in episodes:
            w.append(ep)
    store.refresh()
    return store


def _step_frames(store: EpisodeStore, i: int) -> np.ndarray:
    """The frame at or before each 10 Hz step of episode ``i`` (what the exports hold)."""
    t = store.read(i, "robot", ["t"])["t"]
    n = int(np.ceil((t[-1] - t[0]) * 10 - 1e-9)) + 1
    grid = t[0] + np.arange(n) / 10
    im = store.read(i, "image")
    rows = np.clip(np.searchsorted(im["t"], grid + 1e-9, side="right") - 1, 0, None)
    return im["rgb"][rows]


def test_diffusion_policy_export_has_camera_0_one_frame_per_chunk(tmp_path):
    store = _store(tmp_path / "s.zarr", _episode(0), _episode(1))
    report = export_diffusion_policy(store.path, tmp_path / "dp.zarr")
    root = zarr.open_group(tmp_path / "dp.zarr", mode="r")
    cam = root["data/camera_0"]
    want = np.concatenate([_step_frames(store, i) for i in (0, 1)])
    assert cam.shape == (len(want), *HW, 3) and cam.dtype == np.uint8
    assert cam.chunks == (1, *HW, 3)
    np.testing.assert_array_equal(cam[:], want)
    ends = root["meta/episode_ends"][:]
    assert ends[-1] == len(want) == root["data/timestamp"].shape[0]
    assert report.keys["camera_0"] == [len(want), *HW, 3]
    assert root.metadata.zarr_format == 2  # what Diffusion Policy's ReplayBuffer opens


def test_lerobot_export_has_an_image_feature_with_channel_stats(tmp_path):
    store = _store(tmp_path / "s.zarr", _episode(0), _episode(1))
    out = tmp_path / "lr"
    export_lerobot(store.path, out)
    info = json.loads((out / "meta" / "info.json").read_text())
    feat = info["features"]["observation.images.wrist"]
    assert feat == {"dtype": "image", "shape": [*HW, 3], "names": ["height", "width", "channels"]}
    table = pq.read_table(out / "data" / "chunk-000" / "file-000.parquet")
    col = table.column("observation.images.wrist").to_pylist()
    got = np.stack([np.asarray(Image.open(io.BytesIO(c["bytes"]))) for c in col])
    want = np.concatenate([_step_frames(store, i) for i in (0, 1)])
    np.testing.assert_array_equal(got, want)  # lossless
    stats = json.loads((out / "meta" / "stats.json").read_text())["observation.images.wrist"]
    assert np.asarray(stats["mean"]).shape == (3, 1, 1) and stats["count"] == [len(want)]
    np.testing.assert_allclose(
        np.asarray(stats["mean"]).ravel(), (want / 255.0).mean(axis=(0, 1, 2)), atol=1e-9
    )
    np.testing.assert_allclose(
        np.asarray(stats["std"]).ravel(), (want / 255.0).std(axis=(0, 1, 2)), atol=1e-9
    )
    assert np.asarray(stats["min"]).ravel().tolist() == (want.min(axis=(0, 1, 2)) / 255).tolist()
    q50 = np.asarray(stats["q50"]).ravel()
    assert np.all(np.abs(q50 - np.median(want / 255.0, axis=(0, 1, 2))) <= 1 / 255 + 1e-9)
    eps = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    assert "stats/observation.images.wrist/mean" in eps.column_names


def test_frames_only_in_some_episodes_are_left_out_with_a_note(tmp_path):
    store = _store(tmp_path / "s.zarr", _episode(0), _episode(1, images=False))
    report = export_diffusion_policy(store.path, tmp_path / "dp.zarr")
    assert "camera_0" not in report.keys
    assert any("camera_0" in n and "image stream" in n for n in report.notes)
