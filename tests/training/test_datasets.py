"""Base-policy samples: obs history, the next 32 poses at 10 Hz, padding, labels, splits."""

from __future__ import annotations

import numpy as np
import pytest

from crdagger.data.store import EpisodeStore
from crdagger.training.datasets import (
    BaseDataset,
    EpisodeItem,
    SampleConfig,
    label_column_for,
    split_episodes,
    store_identity,
)


def test_samples_are_obs_history_and_next_32_reference_poses(make_store):
    s = EpisodeStore.open(make_store(n=2, velocity_m_s=(0.05, 0.02, 0.0)))
    ds = BaseDataset([EpisodeItem(s, i, "pose_ref") for i in s.episode_ids])
    n_obs = s.rows(0, "obs")
    assert len(ds) == 2 * n_obs
    b = ds.batch(np.arange(n_obs))
    obs = s.read(0, "obs", ["t", "obs"])
    assert b["obs"].shape == (n_obs, 2, 5) and b["action"].shape == (n_obs, 32, 9)
    np.testing.assert_array_equal(b["obs"][0, 0], b["obs"][0, 1])  # start padded
    np.testing.assert_array_equal(b["obs"][5].numpy(), obs["obs"][4:6])
    # frame j of sample k is the reference at t_k + (j + 1) * 0.1 s (closed form in synthetic)
    t_end = s.read(0, "robot", ["t"])["t"][-1]
    tq = np.minimum(obs["t"][:, None] + 0.1 * np.arange(1, 33), t_end)  # padded past the end
    want = np.array([0.4, 0.0, 0.3]) + tq[..., None] * np.array([0.05, 0.02, 0.0])
    np.testing.assert_allclose(b["action"][..., :3].numpy(), want, atol=1e-5)
    # rotation rows: the synthetic reference holds R = rotx(pi)
    np.testing.assert_allclose(b["action"][0, 0, 3:].numpy(), [1, 0, 0, 0, -1, 0], atol=1e-6)
    assert ds.nbytes() < 40_000  # compact: no 500 Hz stream kept


def test_correction_episodes_are_labelled_with_the_corrected_robot_pose(make_store):
    s = EpisodeStore.open(
        make_store(n=1, mode="delta", correction_s=(0.5, 1.5), offset_m=(0.0, 0.0, 0.02))
    )
    ref = BaseDataset([EpisodeItem(s, 0, "pose_ref")]).batch(np.arange(3))["action"]
    meas = BaseDataset([EpisodeItem(s, 0, label_column_for("delta"))]).batch(np.arange(3))["action"]
    # sample 0 (t = 0) frames 5..14 (0.6..1.5 s) fall inside the press: 2 cm along tool z
    # (tool z points down for R = rotx(pi))
    np.testing.assert_allclose((meas - ref)[0, 6:13, 2].numpy(), -0.02, atol=1e-5)
    np.testing.assert_allclose((meas - ref)[0, :4, :3].numpy(), 0.0, atol=1e-6)
    assert label_column_for("expert") == "pose_ref" and label_column_for("none") is None


def test_episode_split_has_no_overlap_and_is_seeded():
    keys = list(range(20))
    tr, va = split_episodes(keys, 0.2, seed=3)
    assert len(va) == 4 and not set(tr) & set(va) and sorted(tr + va) == keys
    assert split_episodes(keys, 0.2, seed=3) == (tr, va)
    assert split_episodes(keys[:2], 0.1, seed=0)[1]  # at least one validation episode
    assert split_episodes(keys[:1], 0.5, seed=0) == ([0], [])


def test_store_identity_changes_when_data_changes(make_store, tmp_path):
    p = make_store(n=2)
    a = store_identity(EpisodeStore.open(p))
    assert a == store_identity(EpisodeStore.open(p)) and a["digest"].startswith("sha256:")
    from crdagger.data.synthetic import synthetic_episode

    s = EpisodeStore.open(p)
    with s.writer() as w:
        w.append(synthetic_episode(seed=9, task="synthetic", obs_width=5, correction_mode="expert"))
    assert store_identity(EpisodeStore.open(p))["digest"] != a["digest"]


def test_missing_obs_stream_is_a_clear_error(make_store):
    s = EpisodeStore.open(make_store(n=1, obs_width=None))
    with pytest.raises(ValueError, match="no readable `obs` stream"):
        BaseDataset([EpisodeItem(s, 0, "pose_ref")], SampleConfig())
