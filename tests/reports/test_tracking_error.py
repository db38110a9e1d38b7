"""Tracking error on synthetic episodes with a pure command-to-motion delay (closed form:
|p_meas(t) - p_ref(t)| = v·L once the robot moves, 0 with a look-ahead of L)."""

from __future__ import annotations

import numpy as np
import pytest
from _report_data import TASK, write_store

from crdagger.data.decompose import DecomposeConfig, decompose_store
from crdagger.data.synthetic import synthetic_episode
from crdagger.reports.common import InputError
from crdagger.reports.tracking_error import position_error_mm, tracking_error

V, L = 0.05, 0.1  # m/s, s: steady tracking error 5 mm


def _lagged(mode="delta", offset_mm=1.0, seed=0):
    return synthetic_episode(
        task=TASK,
        correction_mode=mode,
        latency_s=L,
        velocity_m_s=(V, 0.0, 0.0),
        correction_s=(0.8, 1.6),
        offset_m=(offset_mm / 1000, 0.0, 0.0),
        duration_s=2.0,
        seed=seed,
    )


@pytest.fixture
def lagged_store(tmp_path):
    return write_store(tmp_path / "lag.zarr", [_lagged(seed=0), _lagged(seed=1)])


def test_position_error_closed_form():
    t = np.linspace(0, 1, 501)
    ref = np.zeros((501, 7))
    ref[:, 0] = V * t
    meas = ref.copy()
    meas[:, 0] = V * np.maximum(t - L, 0)
    err = position_error_mm(t, meas, ref)
    np.testing.assert_allclose(err[t >= L], V * L * 1000)
    np.testing.assert_allclose(position_error_mm(t, meas, ref, lookahead_s=L), 0.0, atol=1e-9)


def test_tracking_error_per_episode_and_before_corrections(lagged_store):
    rep = tracking_error(lagged_store, lookahead_ms=0.0)
    ep = rep.tables["episodes"]
    assert list(ep["n_corrections"]) == [1, 1]
    # The 1 mm push along tool x (= world x: the tool is flipped about x) is in the direction
    # of motion, so it shrinks the 5 mm lag to 4 mm while the button is held.
    assert ep["max_mm"].to_numpy() == pytest.approx([V * L * 1000] * 2, abs=1e-6)
    assert ep["rms_mm"].iloc[0] < V * L * 1000
    c = rep.tables["corrections"]
    assert list(c["onset_t_s"]) == [0.8, 0.8]
    assert c["pre_max_mm"].to_numpy() == pytest.approx([5.0, 5.0], abs=1e-6)
    assert c["pre_rms_mm"].to_numpy() == pytest.approx([5.0, 5.0], abs=1e-6)
    assert "flagged" not in c.columns and rep.summary["labels"] is None
    assert rep.summary["pre_correction"]["max_mm"] == pytest.approx(5.0, abs=1e-6)
    assert rep.summary["overall"]["max_mm"] == pytest.approx(5.0, abs=1e-6)
    assert len(rep.figures["tracking-error"].axes) == 2
    rep.close()
    aligned = tracking_error(lagged_store, lookahead_ms=L * 1000)
    # Compared with the reference L earlier, only the push itself remains.
    assert aligned.summary["pre_correction"]["max_mm"] == pytest.approx(0.0, abs=1e-6)
    assert aligned.summary["overall"]["max_mm"] == pytest.approx(1.0, abs=1e-6)
    aligned.close()


def test_flags_corrections_smaller_than_the_tracking_error(lagged_store):
    decompose_store(lagged_store, DecomposeConfig(lookahead_ms=0.0))
    rep = tracking_error(lagged_store)  # look-ahead from the labels: 0
    lab = rep.summary["labels"]
    assert (lab["checked"], lab["flagged"]) == (2, 2)  # 5 mm lag > the 1 mm push: misread
    assert lab["lookahead_ms"] == 0.0
    assert [f["episode"] for f in lab["flagged_corrections"]] == [0, 1]
    c = rep.tables["corrections"]
    assert c["flagged"].all()
    assert (c["label_tracking_error_mm"] > c["label_correction_mm"]).all()
    assert len(rep.figures["tracking-error"].axes) == 3
    rep.close()

    decompose_store(lagged_store, DecomposeConfig(lookahead_ms=L * 1000))
    rep = tracking_error(lagged_store)
    assert rep.summary["lookahead_ms"] == pytest.approx(100.0)
    assert (rep.summary["labels"]["checked"], rep.summary["labels"]["flagged"]) == (2, 0)
    rep.close()


def test_tracking_error_bad_inputs(tmp_path, lagged_store):
    with pytest.raises(InputError, match="no episodes"):
        tracking_error(write_store(tmp_path / "e.zarr", []))
    with pytest.raises(ValueError, match="pre_window_s"):
        tracking_error(lagged_store, pre_window_s=0)
