import numpy as np
import pytest

from crdagger.data.samplers import SamplerConfig, draw, sample_weights

DT = 0.02  # residual query rate, 50 Hz


def _frames():
    """Two 4 s episodes; episode 0 has onsets at 1.0 s and 3.0 s, episode 1 at 2.0 s."""
    t = np.tile(np.arange(200) * DT, 2)
    ep = np.repeat([0, 1], 200)
    return t, ep, {0: np.array([1.0, 3.0]), 1: np.array([2.0])}


@pytest.mark.parametrize(
    "kind, window, weight",
    [
        ("post-onset", 0.3, 4.0),
        ("around-onset", 0.2, 4.0),
        ("post-onset", 0.4, 2.5),
        ("uniform", 0.3, 4.0),
    ],
)
def test_realised_frequencies_match_weights_and_windows(kind, window, weight):
    t, ep, onsets = _frames()
    cfg = SamplerConfig(kind=kind, weight=weight, window_s=window)
    w = sample_weights(t, ep, onsets, cfg)
    n_win = int(round(window / DT))
    dense = np.zeros(len(t), bool)
    if kind != "uniform":
        for e, ons in onsets.items():
            for t0 in ons:
                lo = t0 - (window if kind == "around-onset" else 0.0)
                dense |= (ep == e) & (t >= lo - 1e-9) & (t < t0 + window - 1e-9)
        per_onset = n_win * (2 if kind == "around-onset" else 1)
        assert dense.sum() == 3 * per_onset
    np.testing.assert_array_equal(w, np.where(dense, weight, 1.0))
    idx = draw(w, 400_000, np.random.default_rng(0))
    freq = np.bincount(idx, minlength=len(t)) / len(idx)
    expected = w / w.sum()
    # Aggregate over the dense and sparse sets: the realised share matches to < 2% relative.
    for sel in (dense, ~dense):
        if sel.any():
            assert freq[sel].sum() == pytest.approx(expected[sel].sum(), rel=0.02)
    if kind != "uniform":
        ratio = freq[dense].mean() / freq[~dense].mean()
        assert ratio == pytest.approx(weight, rel=0.05)


def test_post_onset_has_nothing_before_the_onset():
    t, ep, onsets = _frames()
    w = sample_weights(t, ep, onsets, SamplerConfig("post-onset"))
    assert np.all(w[(ep == 0) & (t < 1.0)] == 1.0)
    assert w[(ep == 0) & np.isclose(t, 1.0)][0] == 4.0


def test_same_seed_same_draws():
    w = np.array([1.0, 4.0, 1.0])
    np.testing.assert_array_equal(
        draw(w, 50, np.random.default_rng(3)), draw(w, 50, np.random.default_rng(3))
    )


@pytest.mark.parametrize(
    "kw", [{"kind": "dense"}, {"weight": 0.5}, {"window_s": 0.0}, {"weight": float("nan")}]
)
def test_bad_config(kw):
    with pytest.raises(ValueError):
        SamplerConfig(**kw)


def test_bad_weights():
    with pytest.raises(ValueError):
        draw(np.array([0.0, 0.0]), 3, np.random.default_rng(0))
    with pytest.raises(ValueError):
        sample_weights(np.zeros(3), np.zeros(2), {}, SamplerConfig())
