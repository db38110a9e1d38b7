"""``TrainRequest.max_episodes``: train on the first k episodes of the data (deterministic,
so the subsets of k < k' are nested: what the correction-budget and base-quality studies
need to pair their points)."""

from __future__ import annotations

import pytest

from crdagger.training.fit import FitConfig
from crdagger.training.methods import TrainRequest, resolve_request, train


@pytest.fixture
def home(tmp_path, monkeypatch):
    monkeypatch.setenv("CRDAGGER_HOME", str(tmp_path))
    return tmp_path


def _episodes(result) -> list[list[int]]:
    return [list(d["episodes"]) for d in result.data]


def test_base_and_residual_train_on_the_first_k_episodes_only(home, make_store):
    d = home / "data" / "stores" / "synthetic"
    demos = make_store(d / "demos-20250101T000000000000Z.zarr", n=4)
    corr = make_store(
        d / "corrections-20250101T000000000000Z.zarr", n=4, mode="delta", offset_m=(0, 0, 0.01)
    )
    fit = FitConfig(max_steps=2, batch_size=16, val_fraction=0.0)
    base = resolve_request("base", task="synthetic", data=[demos], fit=fit, max_episodes=2)
    assert _episodes(train(base)) == [[0, 1]]
    res = TrainRequest(
        method="compliant-residual",
        task="synthetic",
        data=(corr,),
        out_dir=home / "res",
        base=base.out_dir,
        fit=fit,
        options={"lookahead_ms": 20.0},
        max_episodes=3,
    )
    assert _episodes(train(res)) == [[0, 1, 2]]
    # recorded in train_request.json, so a resumed run keeps the same subset
    assert TrainRequest.from_json(res.to_json()).max_episodes == 3


def test_max_episodes_below_one_is_refused(tmp_path):
    with pytest.raises(ValueError, match="max_episodes must be >= 1"):
        TrainRequest(method="base", task="t", data=(), out_dir=tmp_path, max_episodes=0)
