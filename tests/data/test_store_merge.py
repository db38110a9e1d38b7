"""Merging stores: inputs untouched, output all-or-nothing, tasks not mixed by accident."""

from __future__ import annotations

import numpy as np
import pytest

from crdagger.data.errors import StoreError
from crdagger.data.merge import merge_stores
from crdagger.data.store import EpisodeStore
from crdagger.data.synthetic import synthetic_episode


def test_merge_copies_and_renumbers(make_store, tmp_path, digest):
    a = make_store(2, name="a.zarr")
    b = make_store(3, name="b.zarr", duration_s=0.5)
    before = (digest(a.path), digest(b.path))
    c = merge_stores([a.path, b.path], tmp_path / "c.zarr")
    assert (digest(a.path), digest(b.path)) == before
    assert list(c) == [0, 1, 2, 3, 4] and c.task == "synthetic"
    assert c.meta(3).extra["merged_from"] == {"store": str(b.path), "episode": 1}
    np.testing.assert_array_equal(c.read(3, "robot")["pose_meas"], b.read(1, "robot")["pose_meas"])
    assert c.attrs["merged_from"][1]["episodes"] == 3
    with pytest.raises(StoreError, match="already exists"):
        merge_stores([a.path], tmp_path / "c.zarr")
    with pytest.raises(StoreError, match="given twice"):
        merge_stores([a.path, a.path], tmp_path / "d.zarr")


def test_merge_refuses_mixed_tasks_unless_allowed(make_store, tmp_path):
    a = make_store(1, name="a.zarr", task="gear")
    b = make_store(1, name="b.zarr", task="book")
    with pytest.raises(
        StoreError, match="different tasks \\['book', 'gear'\\]; pass --allow-mixed-tasks"
    ):
        merge_stores([a.path, b.path], tmp_path / "c.zarr")
    assert not (tmp_path / "c.zarr").exists()
    c = merge_stores([a.path, b.path], tmp_path / "c.zarr", allow_mixed_tasks=True)
    assert c.task == "mixed" and c.attrs["tasks"] == ["book", "gear"]
    assert [c.meta(i).task for i in c] == ["gear", "book"]
    with c.writer() as w:  # a mixed store accepts any task
        w.append(synthetic_episode(task="belt", duration_s=0.1))


def test_merge_refuses_damaged_input(make_store, tmp_path):
    a = make_store(2, name="a.zarr")
    (a.episode_dir(1) / "robot" / "t" / "c" / "0").unlink()
    with pytest.raises(StoreError, match="episode 1 stream 'robot' field 't'"):
        merge_stores([a.path], tmp_path / "c.zarr")
    assert not (tmp_path / "c.zarr").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_merge_refuses_different_obs_widths(make_store, tmp_path):
    a = make_store(1, name="a.zarr", obs_width=2)
    b = make_store(1, name="b.zarr", obs_width=3)
    with pytest.raises(StoreError, match="different obs widths"):
        merge_stores([a.path, b.path], tmp_path / "c.zarr")
    assert EpisodeStore.open(a.path).obs_width == 2
