"""The shared fit loop: determinism, resume, keep-best, curves, weighted sampling."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from crdagger.training.fit import (
    FitCallback,
    FitConfig,
    TensorBatches,
    _epoch_order,
    fit,
    load_fit_state,
)


class Tiny(nn.Module):
    """A noisy regression, so the loss uses the per-step generator as diffusion does."""

    def __init__(self):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(3, 16), nn.Tanh(), nn.Linear(16, 2))

    def compute_loss(self, batch, generator=None):
        noise = 0.01 * torch.randn(batch["y"].shape, generator=generator)
        loss = ((self.net(batch["x"]) - batch["y"] - noise) ** 2).mean()
        return loss, {"loss": float(loss.detach())}


def _data(n=100, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, 3, generator=g)
    return TensorBatches(x=x, y=torch.stack([x.sum(1), x[:, 0] * x[:, 1]], 1))


def _cfg(**kw):
    base = dict(epochs=4, batch_size=16, lr=1e-2, warmup_steps=3, num_threads=1, checkpoint_every=7)
    return FitConfig(**{**base, **kw})


def _run(tmp_path, name, cfg, callbacks=(), resume=False):
    torch.manual_seed(cfg.seed)
    m = Tiny()
    saved = {}

    def save(model, d, summary):
        saved["state"] = {k: v.clone() for k, v in model.state_dict().items()}
        saved["summary"] = summary

    r = fit(
        m,
        _data(),
        _data(30, seed=1),
        cfg,
        tmp_path / name,
        save_model=save,
        callbacks=callbacks,
        resume=resume,
    )
    return m, r, saved


def _same(a, b):
    return all(torch.equal(a[k], b[k]) for k in a)


def test_same_seed_gives_identical_weights(tmp_path):
    a, ra, _ = _run(tmp_path, "a", _cfg())
    b, _, _ = _run(tmp_path, "b", _cfg())
    c, _, _ = _run(tmp_path, "c", _cfg(seed=1))
    assert _same(a.state_dict(), b.state_dict())
    assert not _same(a.state_dict(), c.state_dict())
    assert ra.steps == 4 * 7 and ra.history[-1]["train_loss"] < ra.history[0]["train_loss"]


class _Crash(FitCallback):
    def __init__(self, at):
        self.at = at

    def on_step(self, step, metrics):
        if step == self.at:
            raise KeyboardInterrupt


def test_resume_continues_from_the_saved_step_and_ends_identical(tmp_path):
    full, _, full_saved = _run(tmp_path, "full", _cfg())
    with pytest.raises(KeyboardInterrupt):
        _run(tmp_path, "cut", _cfg(), callbacks=[_Crash(at=17)])
    assert load_fit_state(tmp_path / "cut")["step"] == 14  # checkpoint_every=7
    resumed, r, saved = _run(tmp_path, "cut", _cfg(), resume=True)
    assert r.start_step == 14 and r.steps == 28
    assert _same(full.state_dict(), resumed.state_dict())
    assert _same(full_saved["state"], saved["state"])  # the kept-best (EMA) model too
    with pytest.raises(ValueError, match="fit config differs"):
        _run(tmp_path, "cut", _cfg(lr=1e-3), resume=True)


def test_keeps_best_by_validation_writes_curves_and_early_stops(tmp_path):
    class Evals(FitCallback):
        rows = []

        def on_eval(self, step, metrics):
            self.rows.append(metrics)

    ev = Evals()
    _, r, saved = _run(
        tmp_path, "a", _cfg(epochs=30, lr=0.3, early_stop_patience=2), callbacks=[ev]
    )
    vals = [h["val_loss"] for h in r.history]
    assert r.best_val_loss == min(vals) and saved["summary"]["best_step"] == r.best_step
    assert (tmp_path / "a" / "loss.csv").read_text().startswith("step,epoch,train_loss,val_loss")
    assert (tmp_path / "a" / "loss.png").stat().st_size > 5_000
    if r.stopped_early:
        assert r.steps < r.total_steps
    assert len(ev.rows) == len(r.history)


def test_weighted_sampling_follows_the_weights():
    d = _data(100)
    d.sample_weights = np.r_[np.zeros(50), np.ones(40), 5 * np.ones(10)]
    counts = np.bincount(np.concatenate([_epoch_order(d, 0, e) for e in range(50)]), minlength=100)
    assert counts[:50].sum() == 0
    ratio = counts[90:].mean() / counts[50:90].mean()
    assert 4.0 < ratio < 6.0


def test_bad_config_is_refused():
    with pytest.raises(ValueError, match="val_fraction"):
        FitConfig(val_fraction=1.0)
    with pytest.raises(ValueError, match="batch_size"):
        FitConfig(batch_size=0)
