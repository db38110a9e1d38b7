"""Labels against hand-built episodes whose true correction is known in closed form."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import crdagger.data.decompose as dec
from crdagger import geometry
from crdagger.data.decompose import DecomposeConfig, decompose_store, estimate_store_lookahead_s
from crdagger.data.errors import EpisodeCorruptError, MissingLabelsError
from crdagger.data.store import EpisodeStore
from crdagger.data.synthetic import synthetic_episode
from crdagger.data.validate import validate_store

RATE = 500.0
ON, OFF = 0.8, 1.6  # button down/up of the synthetic episodes [s]
ROW_ON, ROW_OFF = int(ON * RATE), int(OFF * RATE)


def _labels(store, i=0):
    store.refresh()
    return store.read(i, "labels")


def test_constant_offset_during_button_is_recovered(make_store):
    offset, rot = (0.002, -0.001, 0.003), (0.0, 0.0, 0.05)
    store = make_store(1, offset_m=offset, offset_rotvec=rot, contact_force_n=(0.0, 0.0, 5.0))
    report = decompose_store(store.path, DecomposeConfig(lookahead_ms=0.0))
    lab = _labels(store)
    inside = slice(ROW_ON, ROW_OFF)
    R = Rotation.from_rotvec(rot).as_matrix()
    expected = np.concatenate([offset, R[0], R[1]])
    np.testing.assert_allclose(
        lab["delta_pose9"][inside], np.broadcast_to(expected, (400, 9)), atol=1e-12
    )
    outside = np.r_[0:ROW_ON, ROW_OFF : len(lab["t"])]
    np.testing.assert_allclose(
        lab["delta_pose9"][outside], np.broadcast_to(dec.IDENTITY_POSE9, (len(outside), 9))
    )
    np.testing.assert_array_equal(lab["correction"], (lab["t"] >= ON) & (lab["t"] < OFF))
    np.testing.assert_array_equal(lab["zero_label"], 1 - lab["correction"])
    assert lab["train"].all()
    assert set(np.unique(lab["segment"])) == {-1, 0}
    # Wrench label: 1 s centred moving average (501 samples) of the 5 N contact force. At row
    # 600 the window spans rows 350..850, 400 of which are inside the press.
    np.testing.assert_allclose(lab["wrench"][600], [0, 0, 5.0 * 400 / 501, 0, 0, 0], atol=1e-9)
    assert np.all(lab["wrench"][outside] == 0.0)
    last, nxt = lab["last_onset_row"], lab["next_onset_row"]
    assert (last[:ROW_ON] == -1).all() and (last[ROW_ON:] == ROW_ON).all()
    assert (nxt[:ROW_ON] == ROW_ON).all() and (nxt[ROW_ON:] == -1).all()
    attrs = store.label_attrs(0)
    assert attrs["onset_rows"] == [ROW_ON] and attrs["onset_t"] == [pytest.approx(ON)]
    assert report.segments == 1 and report.zero_label_frames == 1001 - 400 and not report.warnings


def test_latency_lookahead_recovers_true_delta_and_zero_lookahead_misreads(make_store):
    """Robot = command delayed by L = 100 ms while moving 50 mm/s: 5 mm of tracking error. The
    human pushes 3 mm *along* the motion; without look-ahead the label points backwards."""
    L, v, c = 0.1, 0.05, 0.003
    store = make_store(
        1, latency_s=L, velocity_m_s=(v, 0, 0), offset_m=(c, 0, 0), orientation_rotvec=(0, 0, 0)
    )
    true_dir = np.array([1.0, 0.0, 0.0])

    matched = decompose_store(store.path, DecomposeConfig(lookahead_ms=L * 1000))
    lab = _labels(store)
    t = lab["t"]
    settled = (t >= ON + L + 0.01) & (t < OFF)
    np.testing.assert_allclose(
        lab["delta_pose9"][settled, :3], np.broadcast_to([c, 0, 0], (settled.sum(), 3)), atol=1e-12
    )
    assert not matched.warnings

    warned = []
    naive = decompose_store(store.path, DecomposeConfig(lookahead_ms=0.0), on_warning=warned.append)
    lab0 = _labels(store)
    np.testing.assert_allclose(lab0["delta_pose9"][settled, 0], c - v * L, atol=1e-12)
    assert np.all(lab0["delta_pose9"][settled, :3] @ true_dir < 0), (
        "naive label should point the wrong way"
    )
    assert len(naive.warnings) == 1 and warned == naive.warnings
    w = naive.warnings[0]
    assert w.tracking_error_mm == pytest.approx(5.0, abs=1e-6)
    assert w.correction_mm == pytest.approx(3.0, abs=1e-6)
    assert str(w).startswith(
        "episode 0: tracking error 5.0 mm before the correction at 0.80 s exceeds the correction magnitude 3.0 mm"
    )
    est = estimate_store_lookahead_s(store.path)
    assert est["lookahead_s"] == pytest.approx(L) and est["error_mm"] < 1e-6


def test_base_commands_reference_matches_pose_ref(make_store):
    store = make_store(1, latency_s=0.05, offset_m=(0.001, 0.002, 0))
    decompose_store(store.path, DecomposeConfig(lookahead_ms=50.0))
    a = _labels(store)["delta_pose9"]
    decompose_store(store.path, DecomposeConfig(lookahead_ms=50.0, reference="base_commands"))
    b = _labels(store)["delta_pose9"]
    np.testing.assert_allclose(a, b, atol=1e-9)


def _strategy_store(tmp_path):
    store = EpisodeStore.create(tmp_path / "s.zarr", task="synthetic")
    with store.writer() as w:
        w.append(synthetic_episode(seed=0, offset_m=(0.002, 0, 0), noise_m=1e-4))
        w.append(
            synthetic_episode(
                seed=1, correction_mode="whole-episode", correction_s=None, noise_m=1e-4
            )
        )
        w.append(synthetic_episode(seed=2, correction_mode="none", correction_s=None, noise_m=1e-4))
    return store


def test_zero_label_strategy(tmp_path):
    store = _strategy_store(tmp_path)
    r = decompose_store(store.path, DecomposeConfig(lookahead_ms=0.0, strategy="zero-label"))
    d, w, n = (_labels(store, i) for i in range(3))
    assert d["train"].all() and np.array_equal(d["zero_label"], 1 - d["correction"])
    assert w["train"].all() and w["correction"].all() and not w["zero_label"].any()
    assert not np.allclose(w["delta_pose9"][:, :3], 0.0)  # measured (noisy) labels, not zeros
    assert not n["train"].any()  # mode 'none' is not in the default modes
    assert r.train_frames == 2 * 1001 and r.whole_episode_episodes == 1


def test_whole_episode_strategy(tmp_path):
    store = _strategy_store(tmp_path)
    decompose_store(store.path, DecomposeConfig(lookahead_ms=0.0, strategy="whole-episode"))
    d, w, n = (_labels(store, i) for i in range(3))
    np.testing.assert_array_equal(d["train"], d["correction"])  # only the button-held segment
    assert not d["zero_label"].any()
    assert w["train"].all() and store.label_attrs(1)["onset_rows"] == [0]
    assert not n["train"].any()
    r = decompose_store(
        store.path,
        DecomposeConfig(lookahead_ms=0.0, strategy="whole-episode", modes=("delta", "none")),
    )
    assert any("no episode is marked" in s for s in r.notes)


def test_relabel_is_atomic_and_keeps_previous_for_open_readers(make_store, monkeypatch):
    store = make_store(2, latency_s=0.1, offset_m=(0.003, 0, 0))
    decompose_store(store.path, DecomposeConfig(lookahead_ms=0.0))
    reader = EpisodeStore.open(store.path)
    first = reader.read(0, "labels", "delta_pose9")["delta_pose9"]
    run2 = decompose_store(store.path, DecomposeConfig(lookahead_ms=100.0))
    # An open reader keeps reading the run it opened; refresh switches to the new one.
    np.testing.assert_array_equal(reader.read(0, "labels", "delta_pose9")["delta_pose9"], first)
    reader.refresh()
    assert reader.labels_info()["config"]["lookahead_ms"] == 100.0
    assert not np.allclose(reader.read(0, "labels", "delta_pose9")["delta_pose9"], first)

    # A failure half-way publishes nothing: the current run stays, no debris is left.
    original = dec.decompose_episode

    def flaky(i, *a, **k):
        if i == 1:
            raise RuntimeError("boom")
        return original(i, *a, **k)

    monkeypatch.setattr(dec, "decompose_episode", flaky)
    with pytest.raises(RuntimeError, match="boom"):
        decompose_store(store.path, DecomposeConfig(lookahead_ms=50.0))
    reader.refresh()
    assert reader._labels_run == run2.run_id
    runs = sorted(p.name for p in (store.path / "labels").iterdir() if p.is_dir())
    assert len(runs) == 2 and run2.run_id in runs  # current + previous only
    assert validate_store(store.path).ok


def test_derived_store_leaves_input_untouched(make_store, digest, tmp_path):
    store = make_store(2, offset_m=(0.001, 0, 0))
    before = digest(store.path)
    r = decompose_store(
        store.path, DecomposeConfig(lookahead_ms=0.0), out=tmp_path / "derived.zarr"
    )
    assert digest(store.path) == before
    derived = EpisodeStore.open(tmp_path / "derived.zarr")
    assert len(derived) == 2 and derived.has_labels() and r.store == str(derived.path)
    assert not EpisodeStore.open(store.path).has_labels()


def test_episode_added_after_decomposition_has_no_labels(make_store):
    store = make_store(1)
    decompose_store(store.path, DecomposeConfig(lookahead_ms=0.0))
    with store.writer() as w:
        w.append(synthetic_episode(seed=9))
    with pytest.raises(MissingLabelsError, match="episode 1 has no labels"):
        store.read(1, "labels")
    report = validate_store(store.path)
    assert report.ok and any("have no labels" in n for n in report.notes)


def test_config_validation():
    with pytest.raises(ValueError, match="lookahead_ms"):
        DecomposeConfig(lookahead_ms=-1)
    with pytest.raises(ValueError, match="strategy"):
        DecomposeConfig(lookahead_ms=0, strategy="ours")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="correction_mode|is not a valid"):
        DecomposeConfig(lookahead_ms=0, modes=("pushy",))


def test_relative_convention_matches_geometry():
    """The label is inv(T_ref) @ T_meas (pose b in frame a), the authors' convention."""
    T_ref = geometry.make_pose(
        np.array([0.1, 0.2, 0.3]), Rotation.from_rotvec([0, 0, np.pi / 2]).as_matrix()
    )
    T_meas = T_ref @ geometry.make_pose(np.array([0.01, 0, 0]), np.eye(3))
    robot = {
        "t": np.array([0.0, 0.002]),
        "pose_meas": geometry.matrix_to_pose7(np.stack([T_meas, T_meas])),
        "pose_ref": geometry.matrix_to_pose7(np.stack([T_ref, T_ref])),
        "wrench_contact": np.zeros((2, 6)),
    }
    buttons = {"t": np.array([0.0]), "state": np.array([1], dtype=np.int8)}
    lab = dec.decompose_episode(
        0,
        robot,
        buttons,
        DecomposeConfig(lookahead_ms=0),
        correction_mode="delta",
        whole_episode_correction=False,
    )
    np.testing.assert_allclose(lab.arrays["delta_pose9"][:, :3], [[0.01, 0, 0]] * 2, atol=1e-12)


def test_corrupt_episode_stops_decomposition_and_keeps_labels(make_store):
    store = make_store(3)
    first = decompose_store(store.path, DecomposeConfig(lookahead_ms=0.0))
    (store.episode_dir(2) / "robot" / "pose_meas" / "c" / "0" / "0").unlink()
    with pytest.raises(EpisodeCorruptError, match="episode 2 stream 'robot' field 'pose_meas'"):
        decompose_store(store.path, DecomposeConfig(lookahead_ms=10.0))
    store.refresh()
    assert store._labels_run == first.run_id
    assert store.labels_info()["config"]["lookahead_ms"] == 0.0
