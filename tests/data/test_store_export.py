"""Export to the Diffusion Policy ReplayBuffer layout."""

from __future__ import annotations

import numpy as np
import pytest
import zarr

from crdagger import geometry
from crdagger.data.errors import StoreError
from crdagger.data.export import ExportConfig, export_diffusion_policy, step_grid
from crdagger.data.synthetic import synthetic_episode


def test_replay_buffer_layout(make_store, tmp_path, digest):
    store = make_store(3, obs_width=4)
    before = digest(store.path)
    out = tmp_path / "dp.zarr"
    report = export_diffusion_policy(store.path, out)
    assert digest(store.path) == before
    root = zarr.open_group(str(out), mode="r", zarr_format=2)  # what zarr-2 codebases open
    ends = root["meta/episode_ends"][:]
    assert ends.dtype == np.int64 and ends.tolist() == [21, 42, 63]  # 2 s at 10 Hz, both ends
    data = root["data"]
    expected_keys = {
        "timestamp",
        "robot_eef_pose",
        "robot_eef_twist",
        "action",
        "robot_cmd_pose",
        "wrench",
        "wrench_wrist",
        "correction",
        "obs",
    }
    assert set(data.array_keys()) == expected_keys
    for k in expected_keys:
        assert data[k].shape[0] == ends[-1], k
    assert data["robot_eef_pose"].shape == (63, 9) and data["obs"].shape == (63, 4)
    # Step 5 of episode 1 is robot row 250 (t = 0.5 s).
    ep = synthetic_episode(seed=1, obs_width=4)
    row = ep.streams["robot"]["pose_meas"][250]
    np.testing.assert_allclose(
        data["robot_eef_pose"][21 + 5], geometry.matrix_to_pose9(geometry.pose7_to_matrix(row))
    )
    np.testing.assert_allclose(data["timestamp"][21 + 5], 0.5)
    np.testing.assert_array_equal(data["obs"][21 + 5], ep.streams["obs"]["obs"][5])
    # Button held 0.8-1.6 s: steps 8..15.
    assert np.flatnonzero(data["correction"][:21]).tolist() == list(range(8, 16))
    assert report.steps == 63 and report.keys["action"] == [63, 9]


def test_export_options_and_refusals(make_store, tmp_path):
    store = make_store(2)
    out = tmp_path / "dp7.zarr"
    export_diffusion_policy(
        store.path, out, ExportConfig(pose_repr="pose7", zarr_format=3, rate_hz=5)
    )
    root = zarr.open_group(str(out), mode="r")
    assert root["data/action"].shape == (22, 7) and "obs" not in root["data"]
    with pytest.raises(StoreError, match="already exists"):
        export_diffusion_policy(store.path, out)
    with pytest.raises(StoreError, match="no episodes"):
        export_diffusion_policy(store.path, tmp_path / "none.zarr", ExportConfig(modes=("expert",)))
    with pytest.raises(ValueError, match="rate_hz"):
        ExportConfig(rate_hz=0)
    assert not list(tmp_path.glob(".*exporting*"))


def test_step_grid_sample_and_hold_and_windows():
    t = np.array([0.0, 0.04, 0.09, 0.1, 0.25])
    grid, last, first = step_grid(t, 10.0)
    # 0.25 s is past the last whole step: a final partial step at 0.3 s holds it.
    np.testing.assert_allclose(grid, [0.0, 0.1, 0.2, 0.3])
    assert last.tolist() == [0, 3, 3, 4]
    assert first.tolist() == [0, 1, 4, 4]  # window (0.1, 0.2] is empty
