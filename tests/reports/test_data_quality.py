"""velocity_smoothness and distribution_shift on episodes with known speeds and trajectories."""

from __future__ import annotations

import numpy as np
import pytest
from _report_data import (
    BASE_SPEED,
    SPIKE_SPEED,
    UP,
    correction_episode,
    demo_episodes,
    write_store,
)

from crdagger.reports.common import InputError
from crdagger.reports.data_quality import (
    correction_events,
    distribution_shift,
    normalised_trajectory,
    speed_windows,
    velocity_smoothness,
    wasserstein_per_time,
)


def _row(rep, mode, event):
    s = rep.tables["summary"]
    return s[(s["mode"] == mode) & (s["event"] == event)].iloc[0]


def test_correction_events_ignore_repeated_states():
    ev = correction_events(np.array([1.0, 1.5, 2.0, 3.0, 4.0, 4.5]), np.array([1, 1, 0, 1, 0, 0]))
    np.testing.assert_array_equal(ev["start"], [1.0, 3.0])
    np.testing.assert_array_equal(ev["end"], [2.0, 4.0])
    held = correction_events(np.array([0.5]), np.array([1]))  # released after the episode
    assert list(held["start"]) == [0.5] and len(held["end"]) == 0


def test_speed_windows_are_nan_outside_the_episode():
    t = np.arange(0, 1.001, 0.01)
    w = speed_windows(t, 2 * t, np.array([0.2]), np.array([-0.5, 0.0, 0.1]))
    assert np.isnan(w[0, 0])
    np.testing.assert_allclose(w[0, 1:], [0.4, 0.6])


def test_takeover_spike_after_button_up_shows_larger_post_switch_speed(delta_store, takeover_store):
    rep = velocity_smoothness(delta_store, takeover_store)
    # Post window [0, 0.5] s on the 2 ms grid: 251 samples, the first 150 inside the spike.
    expected = (150 * SPIKE_SPEED + 101 * BASE_SPEED) / 251
    end_t, end_d = _row(rep, "takeover", "end"), _row(rep, "delta", "end")
    assert end_t["mean_post_m_s"] == pytest.approx(expected, abs=1e-9)
    assert end_t["p95_post_m_s"] == pytest.approx(SPIKE_SPEED)
    assert end_t["peak_m_s"] == pytest.approx(SPIKE_SPEED)
    assert end_t["mean_pre_m_s"] == pytest.approx(BASE_SPEED)  # the spike is after the switch
    assert end_d["mean_post_m_s"] == pytest.approx(BASE_SPEED)
    assert end_d["peak_m_s"] == pytest.approx(BASE_SPEED)
    assert end_t["std_post_m_s"] > 0.1 > end_d["std_post_m_s"]
    for mode in ("delta", "takeover"):
        for event, n in (("start", 2), ("end", 2), ("all", 4)):
            r = _row(rep, mode, event)
            assert (r["n_events"], r["n_episodes"]) == (n, 2)
    # Starts are identical in both modes: same speed, ratio 1.
    assert _row(rep, "takeover", "start")["mean_post_m_s"] == pytest.approx(BASE_SPEED)
    ratio = rep.summary["ratio_mean_post_takeover_to_delta"]
    assert ratio["start"] == pytest.approx(1.0)
    assert ratio["end"] == pytest.approx(expected / BASE_SPEED)
    assert rep.summary["modes"]["takeover"]["end"]["mean_post_m_s"] == pytest.approx(expected)
    ev = rep.tables["events"]
    assert len(ev) == 8 and set(ev["t_s"]) == {1.6, UP}
    tr = rep.tables["traces"]
    peak = tr[(tr["mode"] == "takeover") & (tr["event"] == "end")]["mean_m_s"].max()
    assert peak == pytest.approx(SPIKE_SPEED)
    assert set(rep.figures) == {"velocity-smoothness"}
    assert [i["role"] for i in rep.inputs] == ["delta", "takeover"]
    assert all(i["digest"].startswith("sha256:") and i["episodes"] == 2 for i in rep.inputs)
    rep.close()


def test_velocity_smoothness_post_window_option(delta_store, takeover_store):
    rep = velocity_smoothness(delta_store, takeover_store, window_s=1.0, post_s=0.2)
    # [0, 0.2] s: 101 samples, all inside the 0.3 s spike.
    assert _row(rep, "takeover", "end")["mean_post_m_s"] == pytest.approx(SPIKE_SPEED)
    assert len(rep.tables["traces"]) == 4 * 1001
    rep.close()


def test_velocity_smoothness_wrong_mode_and_no_presses(tmp_path, delta_store, takeover_store):
    with pytest.raises(InputError, match=r"correction_mode 'delta'.*takeover ×2"):
        velocity_smoothness(takeover_store, None)
    quiet = write_store(tmp_path / "q.zarr", [correction_episode("delta", correction_s=None)])
    with pytest.raises(InputError, match="no button press"):
        velocity_smoothness(quiet, None)
    with pytest.raises(ValueError, match="post_s"):
        velocity_smoothness(delta_store, None, post_s=2.0)
    with pytest.raises(ValueError, match="give delta"):
        velocity_smoothness(None, None)


def test_normalised_trajectory_stretches_time():
    t1, t2 = np.linspace(0, 2, 1001), np.linspace(0, 4, 2001)
    p1 = np.stack([0.05 * t1, 0 * t1, 0 * t1], axis=1)
    p2 = np.stack([0.025 * t2, 0 * t2, 0 * t2], axis=1)  # same path, twice as slow
    np.testing.assert_allclose(normalised_trajectory(t1, p1, 11), normalised_trajectory(t2, p2, 11))
    np.testing.assert_allclose(normalised_trajectory(t1, p1, 3)[:, 0], [0.0, 0.05, 0.1])
    with pytest.raises(ValueError, match="two samples"):
        normalised_trajectory(t1[:1], p1[:1], 5)


def test_wasserstein_per_time_matches_sorted_differences():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(7, 5, 3)), rng.normal(1.0, 2.0, size=(7, 5, 3))
    w = wasserstein_per_time(a, b)
    # Equal-size 1-D samples: W1 is the mean absolute difference of the sorted values.
    ref = np.abs(np.sort(a, axis=0) - np.sort(b, axis=0)).mean(axis=0)
    np.testing.assert_allclose(w, ref)
    np.testing.assert_allclose(wasserstein_per_time(a, a), 0.0)


def test_distribution_shift_zero_for_identical_sets_and_exact_for_a_shift(tmp_path):
    demos = write_store(tmp_path / "demos.zarr", demo_episodes())
    same = write_store(tmp_path / "same.zarr", demo_episodes(mode="delta"))
    shifted = write_store(tmp_path / "shift.zarr", demo_episodes(dz=0.010, mode="takeover"))
    rep = distribution_shift(demos, same, shifted, n_points=51)
    d = rep.tables["distance"].set_index(["mode", "axis"])["w1_mean_mm"]
    for ax in ("x", "y", "z", "all"):
        assert d[("delta", ax)] == pytest.approx(0.0, abs=1e-9)
    # Every take-over position is 10 mm above a demo's: W1 is the shift, on z only.
    assert d[("takeover", "z")] == pytest.approx(10.0, abs=1e-6)
    assert d[("takeover", "x")] == pytest.approx(0.0, abs=1e-9)
    assert d[("takeover", "all")] == pytest.approx(10.0 / 3, abs=1e-6)
    assert rep.summary["modes"]["takeover"]["w1_z_mm"] == pytest.approx(10.0, abs=1e-6)
    assert rep.summary["n_demo_episodes"] == 3
    assert "Wasserstein" in rep.summary["distance"]
    assert len(rep.tables["w1_per_time"]) == 2 * 3 * 51
    bands = rep.tables["trajectories"]
    assert set(bands["source"]) == {"expert", "delta", "takeover"}
    z0 = bands[(bands["source"] == "expert") & (bands["axis"] == "z") & (bands["s"] == 0)]
    assert z0["mean_m"].iloc[0] == pytest.approx(0.31)
    rep.close()


def test_distribution_shift_needs_demo_episodes(tmp_path, delta_store):
    not_demos = write_store(tmp_path / "nd.zarr", demo_episodes(mode="none"))
    with pytest.raises(InputError, match=r"base demos.*none ×3"):
        distribution_shift(not_demos, delta_store, None)
    rep = distribution_shift(not_demos, delta_store, None, demo_modes=("none",), n_points=5)
    assert set(rep.tables["distance"]["mode"]) == {"delta"}
    rep.close()
