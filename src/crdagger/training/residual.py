"""Training the residual methods: ``compliant-residual`` (force in, wrench out — the paper's
method) and ``residual`` (the paper's "Residual Policy" ablation: no force in or out).

Both train only on correction data, on top of a frozen base policy, with the shared fit loop
(:func:`crdagger.training.fit.fit`) and the onset samplers (:mod:`crdagger.data.samplers`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from crdagger.policies.checkpoint import save_policy
from crdagger.policies.residual import CompliantResidualPolicy, ResidualConfig, ResidualGeometry
from crdagger.policies.residual_runner import ResidualTiming
from crdagger.training.datasets import split_episodes
from crdagger.training.fit import FitConfig, FitResult, TensorBatches, fit
from crdagger.training.request import ResidualOptions, TrainRequest, TrainResult
from crdagger.training.residual_data import (
    ResidualDataConfig,
    ResidualDataError,
    build_residual_data,
)

RESIDUAL_METHODS = ("compliant-residual", "residual")


@dataclass
class ResidualTrainConfig:
    method: str = "compliant-residual"
    options: ResidualOptions = field(default_factory=ResidualOptions)
    fit: FitConfig = field(default_factory=lambda: FitConfig(epochs=60, warmup_steps=50, ema=False))
    geometry: ResidualGeometry = field(default_factory=ResidualGeometry)
    """The sample geometry (stored in the checkpoint; the runtime reads it from there)."""
    max_episodes: int | None = None
    """Train on the first k episodes of the stores (:attr:`TrainRequest.max_episodes`)."""

    def __post_init__(self):
        if self.method not in RESIDUAL_METHODS:
            raise ValueError(
                f"residual method must be one of {RESIDUAL_METHODS}, got {self.method!r}"
            )


def train_residual(
    stores,
    base_dir: Path,
    out_dir: Path,
    config: ResidualTrainConfig,
    task: str,
    callbacks=(),
    *,
    resume: bool = False,
) -> FitResult:
    """Fit a residual on decomposed correction stores over the frozen base at ``base_dir``;
    ``resume=True`` continues the run in ``out_dir`` from its last saved step."""
    from crdagger.policies.base import BasePolicy

    base = BasePolicy.load(base_dir, expect_task=task)
    use_force = config.method == "compliant-residual"
    lookahead = None
    for s in stores:
        info = s.labels_info() or {}
        la = (info.get("config") or {}).get("lookahead_ms")
        if la is not None:
            if lookahead is not None and abs(lookahead - float(la)) > 1e-6:
                raise ResidualDataError(
                    f"stores were decomposed with different look-aheads ({lookahead} vs {la} ms)"
                )
            lookahead = float(la)
    opts = config.options
    data_cfg = ResidualDataConfig(
        use_force=use_force,
        base_action=opts.base_action,
        geometry=config.geometry,
        sampler=opts.sampler,
        max_episodes=config.max_episodes,
    )
    data = build_residual_data(stores, base, data_cfg, task)
    episodes = sorted(set(data.episode.tolist()))
    train_eps, val_eps = split_episodes(episodes, config.fit.val_fraction, config.fit.seed)
    tr = np.flatnonzero(np.isin(data.episode, train_eps))
    va = np.flatnonzero(np.isin(data.episode, val_eps))
    train, val = data.subset(tr), data.subset(va)
    torch.manual_seed(config.fit.seed)
    model = CompliantResidualPolicy(
        ResidualConfig(
            embed_dim=int(data.embedding.shape[1]),
            use_force=use_force,
            base_action=opts.base_action,
            head=opts.head,
            geometry=data_cfg.geometry,
        )
    )
    model.fit_normalizer(train.poses, train.actions, train.wrench)
    timing = ResidualTiming(lookahead_s=(lookahead or 0.0) / 1000.0)

    def save(m, directory: Path, summary: dict) -> None:
        save_policy(
            directory,
            m,
            kind="residual",
            model_config=m.config,
            task=task,
            obs_spec=base.info.obs_spec if base.info else {},
            method=config.method,
            seed=config.fit.seed,
            action_spec={
                "horizon": data_cfg.geometry.horizon,
                "dt_s": data_cfg.geometry.frame_dt_s,
                "width": m.config.action_dim,
                "fields": [["delta_pose9", 9]] + ([["target_wrench", 6]] if use_force else []),
            },
            data=data.sources,
            extra={
                "residual_timing": timing.to_json(),
                "base_checkpoint": str(Path(base_dir).resolve()),
                "sampler": {
                    "kind": opts.sampler.kind,
                    "weight": opts.sampler.weight,
                    "window_s": opts.sampler.window_s,
                },
                "head": opts.head,
                "fit": config.fit.to_json(),
                "summary": summary,
                "n_samples": {
                    "train": len(train),
                    "val": len(val),
                    "nan_masked": data.n_nan_masked,
                },
                "n_episodes": {"train": len(train_eps), "val": len(val_eps)},
            },
        )

    return fit(
        model,
        TensorBatches(sample_weights=train.weights, **train.tensors()),
        TensorBatches(**val.tensors()) if len(val) else None,
        config.fit,
        out_dir,
        save_model=save,
        callbacks=callbacks,
        resume=resume,
    )


# Decomposition strategy per task, as the paper's Appendix: zero-label where the base policy is
# fairly stable (book flipping), whole-episode corrections elsewhere.
DEFAULT_STRATEGY = {"book-flip": "zero-label"}


def ensure_labels(
    store_path: Path,
    strategy: str,
    lookahead_ms: float | str = "auto",
    reference: str | None = None,
):
    """Decompose a store unless its current labels already match ``strategy`` (and the given
    look-ahead); returns the open store. ``reference`` defaults to ``base_commands`` when the
    episodes were collected with a residual running (labels must be relative to the base)."""
    from crdagger.data.decompose import DecomposeConfig, decompose_store, estimate_store_lookahead_s
    from crdagger.data.store import EpisodeStore

    store = EpisodeStore.open(store_path)
    if reference is None:
        with_residual = any("residual" in store.streams(i) for i in store.episode_ids[:5])
        reference = "base_commands" if with_residual else "pose_ref"
    cfg = (store.labels_info() or {}).get("config") or {}
    la_ok = (
        lookahead_ms == "auto"
        or abs(float(cfg.get("lookahead_ms", -1)) - float(lookahead_ms)) < 1e-6
    )
    if (
        store.has_labels()
        and cfg.get("strategy") == strategy
        and cfg.get("reference") == reference
        and la_ok
    ):
        return store
    if lookahead_ms == "auto":
        lookahead_ms = 1000.0 * estimate_store_lookahead_s(store_path)["lookahead_s"]
    decompose_store(
        store_path,
        DecomposeConfig(lookahead_ms=float(lookahead_ms), strategy=strategy, reference=reference),
    )
    return EpisodeStore.open(store_path)


def _existing_lookahead(paths) -> float | None:
    from crdagger.data.store import EpisodeStore

    for p in paths:
        cfg = (EpisodeStore.open(p).labels_info() or {}).get("config") or {}
        if "lookahead_ms" in cfg:
            return float(cfg["lookahead_ms"])
    return None


def run_residual_method(request: TrainRequest, callbacks, resume: bool = False) -> TrainResult:
    """The registry's ``run`` for ``compliant-residual`` and ``residual`` (see methods.py)."""
    o = request.residual_options
    strategy = o.strategy or DEFAULT_STRATEGY.get(request.task, "whole-episode")
    lookahead = o.lookahead_ms
    if lookahead == "auto":
        # One look-ahead for all stores (labels from different Δt cannot be mixed): the one the
        # first labelled store already uses, else the latency estimated on the first store.
        lookahead = _existing_lookahead(request.data)
        if lookahead is None:
            from crdagger.data.decompose import estimate_store_lookahead_s

            lookahead = 1000.0 * estimate_store_lookahead_s(request.data[0])["lookahead_s"]
    stores = [ensure_labels(p, strategy, lookahead) for p in request.data]
    cfg = ResidualTrainConfig(
        method=request.method, options=o, fit=request.fit, max_episodes=request.max_episodes
    )
    fit_result = train_residual(
        stores, request.base, request.out_dir, cfg, request.task, callbacks=callbacks, resume=resume
    )
    from crdagger.policies.checkpoint import read_checkpoint

    info = read_checkpoint(request.out_dir)
    n, ne = info.raw.get("n_samples", {}), info.raw.get("n_episodes", {})
    model = CompliantResidualPolicy(ResidualConfig.from_json(info.model_config))
    return TrainResult(
        method=request.method,
        task=request.task,
        out_dir=request.out_dir,
        fit=fit_result,
        n_train_samples=int(n.get("train", 0)),
        n_val_samples=int(n.get("val", 0)),
        n_train_episodes=int(ne.get("train", 0)),
        n_val_episodes=int(ne.get("val", 0)),
        n_parameters=sum(p.numel() for p in model.parameters()),
        n_trainable=sum(p.numel() for p in model.parameters()),
        data=info.data,
    )
