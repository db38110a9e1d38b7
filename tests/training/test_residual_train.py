"""Residual training through the method registry on tiny synthetic stores: resume, typed
options, the sample geometry stored in the checkpoint."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from crdagger.training.fit import FitCallback, FitConfig, load_fit_state
from crdagger.training.methods import TrainRequest, resolve_request, train


@pytest.fixture
def home(tmp_path, monkeypatch):
    monkeypatch.setenv("CRDAGGER_HOME", str(tmp_path))
    return tmp_path


@pytest.fixture
def residual_inputs(home, make_store):
    """A tiny corrections store and a base trained for 2 steps on tiny demos."""
    d = home / "data" / "stores" / "synthetic"
    demos = make_store(d / "demos-20250101T000000000000Z.zarr", n=3)
    corr = make_store(
        d / "corrections-20250101T000000000000Z.zarr", n=3, mode="delta", offset_m=(0, 0, 0.01)
    )
    base = resolve_request(
        "base", task="synthetic", data=[demos], fit=FitConfig(max_steps=2, batch_size=16)
    )
    train(base)
    return corr, base.out_dir


class _Kill(FitCallback):
    """Stands in for a SIGKILL: the run stops between two optimiser steps."""

    def __init__(self, at: int):
        self.at = at

    def on_step(self, step, metrics):
        if step == self.at:
            raise KeyboardInterrupt


def _request(corr, base, out, **options):
    fit = FitConfig(epochs=3, batch_size=16, checkpoint_every=4, warmup_steps=2, ema=False)
    return TrainRequest(
        method="compliant-residual",
        task="synthetic",
        data=(corr,),
        out_dir=out,
        base=base,
        fit=fit,
        options={"lookahead_ms": 20.0, **options},
    )


def _weights(d: Path) -> dict[str, torch.Tensor]:
    return torch.load(d / "weights.pt", weights_only=True)


def test_an_interrupted_residual_resumes_and_ends_identical_to_an_uninterrupted_one(
    home, residual_inputs
):
    corr, base = residual_inputs
    full = train(_request(corr, base, home / "full"))
    assert full.fit.total_steps == 15  # 80 samples / 16 a batch x 3 epochs
    with pytest.raises(KeyboardInterrupt):
        train(_request(corr, base, home / "cut"), [_Kill(at=10)])
    assert load_fit_state(home / "cut")["step"] == 8
    resumed = train(_request(corr, base, home / "cut"), resume=True)
    assert resumed.fit.start_step == 8 and resumed.fit.steps == 15
    a, b = _weights(home / "full"), _weights(home / "cut")
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert resumed.fit.final_train_loss == full.fit.final_train_loss
    assert _curve(home / "cut") == _curve(home / "full")


def _curve(d: Path) -> list[tuple[str, ...]]:
    """loss.csv without its wall-clock column."""
    rows = [r.split(",") for r in (d / "loss.csv").read_text().splitlines()]
    keep = [i for i, name in enumerate(rows[0]) if name != "wall_s"]
    return [tuple(r[i] for i in keep) for r in rows]


def test_residual_options_are_typed_validated_and_read_old_requests(tmp_path):
    from crdagger.data.samplers import SamplerConfig
    from crdagger.training.request import ResidualOptions

    o = ResidualOptions()
    assert (o.sampler, o.strategy, o.head, o.lookahead_ms) == (SamplerConfig(), None, "mlp", "auto")
    assert ResidualOptions.from_dict(o.to_dict()) == o
    assert ResidualOptions.from_dict({"lookahead_ms": "28"}).lookahead_ms == 28.0
    for bad, message in [
        ({"smapler": "uniform"}, "unknown residual option"),
        ({"head": "tree"}, "unknown head 'tree'"),
        ({"sampler_weight": 0.5}, "sampler weight must be >= 1"),
        ({"strategy": "all"}, "unknown strategy 'all'"),
        ({"lookahead_ms": "soon"}, "lookahead_ms must be a number"),
    ]:
        with pytest.raises(ValueError, match=message):
            ResidualOptions.from_dict(bad)
    # train_request.json as written before the options were typed (and as the studies pass them)
    old = {
        "method": "compliant-residual",
        "task": "synthetic",
        "data": ["c.zarr"],
        "out_dir": str(tmp_path / "r"),
        "base": None,
        "fit": FitConfig().to_json(),
        "model": {},
        "kl_weight": 1.0,
        "correction_label": "pose_meas",
        "options": {
            "sampler": "uniform",
            "sampler_weight": 4.0,
            "sampler_window_s": 0.3,
            "strategy": None,
            "head": "flow",
            "lookahead_ms": 100.0,
        },
    }
    r = TrainRequest.from_json(old)
    assert r.options.sampler.kind == "uniform" and r.options.head == "flow"
    assert TrainRequest.from_json(r.to_json()) == r
    assert TrainRequest.from_json({**old, "options": {}}).options is None


def test_the_sample_geometry_is_stored_in_the_checkpoint_and_used_at_deployment(
    home, residual_inputs
):
    """A non-default geometry reaches the dataset builder, the checkpoint, the runner and the
    stack; a checkpoint from before the geometry loads with the old defaults."""
    from crdagger.policies.checkpoint import read_checkpoint
    from crdagger.policies.residual import ResidualConfig, ResidualGeometry
    from crdagger.policies.residual_runner import ResidualRunner
    from crdagger.training.residual import ResidualTrainConfig, ensure_labels, train_residual

    corr, base = residual_inputs
    g = ResidualGeometry(horizon=3, pose_history=2, pose_history_stride=2, wrench_stride=2)
    store = ensure_labels(corr, "whole-episode", 20.0)
    fit = FitConfig(max_steps=2, batch_size=16)
    cfg = ResidualTrainConfig(fit=fit, geometry=g)
    train_residual([store], base, home / "g", cfg, "synthetic")
    info = read_checkpoint(home / "g")
    assert ResidualConfig.from_json(info.model_config).geometry == g
    assert info.action_spec["horizon"] == 3
    runner = ResidualRunner.load(home / "g")
    assert runner.geometry == g
    deltas, wrenches = runner.predict(
        np.zeros(runner.model.config.embed_dim), np.tile(IDENTITY, (2, 1)), np.zeros((32, 6))
    )
    assert deltas.shape == (3, 4, 4) and wrenches.shape == (3, 6)

    old = {k: v for k, v in info.model_config.items() if k != "geometry"}
    old.update(horizon=5, pose_history=3, force_window=32)  # the flat keys of old configs
    assert ResidualConfig.from_json(old).geometry == ResidualGeometry()


IDENTITY = [0, 0, 0, 1, 0, 0, 0, 1, 0.0]
