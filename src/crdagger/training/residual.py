"""Training the residual methods: ``compliant-residual`` (force in, wrench out — the paper's
method) and ``residual`` (the paper's "Residual Policy" ablation: no force in or out).

Both train only on correction data, on top of a frozen base policy, with the shared fit loop
(:func:`crdagger.training.fit.fit`) and the onset samplers (:mod:`crdagger.data.samplers`).

A run either starts from fresh weights or, with ``init_residual`` (``TrainRequest`` /
``crdagger train --init-residual DIR``; the DAgger rounds' ``finetune``), from an earlier
residual's: a finetune, the paper's small-batch DAgger (§5.5), where each update trains the
last residual further on the newest batch. What a finetune keeps and what it does not:

- the initial checkpoint must be a residual of the same method over the same base and task,
  with the same model config (head, inputs, geometry) and look-ahead as this run would build
  (``"auto"`` look-ahead takes the initial residual's); anything else is refused by name;
- its weights *and its normalisers*: the weights were learned on inputs and labels scaled by
  those statistics, so refitting them on the new batch would change the function before the
  first step (a finetune that silently starts from another model), and on a small batch the
  refit statistics are noisier too. The normalisers are therefore those of the first round's
  data for a whole chain of finetunes (labels far outside them still train: they are only a
  scale);
- not its optimiser state or schedule: the fit config is used as given, a fresh AdamW with its
  own warm-up and cosine decay over this run's steps (the weights checkpoint holds no optimiser
  state, and "the same training epochs" per update is what the paper compares);
- the checkpoint records ``init_residual`` (its path, method, data, and its own
  ``init_residual``): every batch a finetuned residual has seen is in its lineage.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from crdagger.policies.checkpoint import (
    CheckpointError,
    CheckpointInfo,
    read_checkpoint,
    save_policy,
)
from crdagger.policies.residual import (
    WRENCH_STD_FLOOR,
    CompliantResidualPolicy,
    ResidualConfig,
    ResidualGeometry,
)
from crdagger.policies.residual_runner import ResidualTiming
from crdagger.training.datasets import split_episodes
from crdagger.training.fit import FitConfig, FitResult, TensorBatches, fit
from crdagger.training.request import (
    RESIDUAL_METHODS,
    ResidualOptions,
    TrainRequest,
    TrainResult,
)
from crdagger.training.residual_data import (
    ResidualDataConfig,
    ResidualDataError,
    build_residual_data,
)

__all__ = [
    "DEFAULT_STRATEGY",
    "RESIDUAL_FIT",
    "RESIDUAL_METHODS",
    "ResidualTrainConfig",
    "ensure_labels",
    "read_initial_residual",
    "run_residual_method",
    "train_residual",
]


RESIDUAL_FIT = {"warmup_steps": 50, "ema": False}
"""How a residual's fit differs from the fit loop's defaults, wherever it is trained: a short
warm-up and no weight average. Its runs are short (a few hundred to a few thousand steps) on a
frozen base, and every study measured so far trained it this way."""


@dataclass
class ResidualTrainConfig:
    method: str = "compliant-residual"
    options: ResidualOptions = field(default_factory=ResidualOptions)
    fit: FitConfig = field(default_factory=lambda: FitConfig(epochs=60, **RESIDUAL_FIT))
    geometry: ResidualGeometry = field(default_factory=ResidualGeometry)
    """The sample geometry (stored in the checkpoint; the runtime reads it from there)."""
    max_episodes: int | None = None
    """Train on the first k episodes of the stores (:attr:`TrainRequest.max_episodes`)."""
    init_residual: Path | None = None
    """Start from this residual checkpoint's weights and normalisers (module docstring)."""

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
    ``resume=True`` continues the run in ``out_dir`` from its last saved step;
    ``config.init_residual`` starts from that residual (module docstring)."""
    from crdagger.policies.base import BasePolicy
    from crdagger.policies.checkpoint import load_policy

    base = BasePolicy.load(base_dir, expect_task=task)
    init = None
    if config.init_residual is not None:  # checked before the (slower) data is built
        init = read_initial_residual(config.init_residual, base_dir, task, config.method)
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
    if init is not None:
        _check_lookahead(init, lookahead or 0.0)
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
    model_cfg = ResidualConfig(
        embed_dim=int(data.embedding.shape[1]),
        use_force=use_force,
        base_action=opts.base_action,
        head=opts.head,
        geometry=data_cfg.geometry,
    )
    model = CompliantResidualPolicy(model_cfg)
    if init is None:
        model.fit_normalizer(train.poses, train.actions, train.wrench)
    else:
        _check_same_model(init, model_cfg)
        # Weights and normaliser buffers both (they are in the state dict): a finetune starts
        # from exactly the function the initial residual computes.
        start = load_policy(init.path, expect_task=task, expect_kind="residual")
        model.load_state_dict(start.state_dict())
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
                "init_residual": None if init is None else _lineage(init),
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
                # the spread the force input was trained on, for run_residual_method's warning
                "wrench_train_std": train.wrench.reshape(-1, 6).std(0).tolist()
                if use_force
                else None,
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


def read_initial_residual(path: Path, base_dir: Path, task: str, method: str) -> CheckpointInfo:
    """The checkpoint a finetune starts from, after checking (no weights read) that it is a
    residual of ``method`` for ``task`` over the base at ``base_dir``; CheckpointError naming
    the mismatch otherwise. The model config is checked once the new one is known
    (:func:`train_residual`)."""
    try:
        info = read_checkpoint(path)
    except CheckpointError as e:
        raise CheckpointError(f"initial residual: {e}") from None
    if info.kind != "residual" or not isinstance(info.raw.get("residual_timing"), dict):
        raise CheckpointError(
            f"initial residual {info.path} holds a {info.kind!r} model ({info.method}), not a "
            "residual: start from a checkpoint of `crdagger train --method compliant-residual` "
            "or `--method residual`"
        )
    if info.task != task:
        raise CheckpointError(
            f"initial residual {info.path} was trained for task {info.task!r}, not {task!r}"
        )
    if info.method != method:
        raise CheckpointError(
            f"initial residual {info.path} was trained with --method {info.method}, not {method}"
        )
    trained_on = info.raw.get("base_checkpoint")
    if trained_on is None or Path(trained_on).resolve() != Path(base_dir).resolve():
        raise CheckpointError(
            f"initial residual {info.path} was trained over base {trained_on}, not "
            f"{Path(base_dir).resolve()}: a residual only fits the base it was trained on"
        )
    return info


def _lookahead_ms(info: CheckpointInfo) -> float:
    return 1000.0 * float(info.raw["residual_timing"]["lookahead_s"])


def _check_lookahead(info: CheckpointInfo, lookahead_ms: float) -> float:
    """``lookahead_ms`` if it is the initial residual's, else CheckpointError."""
    init_ms = _lookahead_ms(info)
    if abs(init_ms - float(lookahead_ms)) > 1e-6:
        raise CheckpointError(
            f"initial residual {info.path} was trained on labels with a look-ahead of "
            f"{init_ms:g} ms, not {float(lookahead_ms):g} ms: a finetune keeps its labels' "
            f"look-ahead (leave it 'auto' or give {init_ms:g})"
        )
    return float(lookahead_ms)


def _check_same_model(info: CheckpointInfo, cfg: ResidualConfig) -> None:
    """The initial residual's network must be the one this run builds (else its weights would
    not load, or would load into inputs that mean something else)."""
    have = ResidualConfig.from_json(info.model_config).to_json()
    want = cfg.to_json()
    diff = [f"{k} {have.get(k)!r} (this run: {v!r})" for k, v in want.items() if have.get(k) != v]
    if diff:
        raise CheckpointError(
            f"initial residual {info.path} has another model config than this run builds: "
            + "; ".join(diff)
        )


def _lineage(info: CheckpointInfo) -> dict:
    """What a finetuned checkpoint records of the one it started from (and, through its own
    ``init_residual``, of every earlier one)."""
    return {
        "path": str(info.path.resolve()),
        "method": info.method,
        "data": [{k: v for k, v in d.items() if k != "episodes"} for d in info.data],
        "init_residual": info.raw.get("init_residual"),
    }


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


def force_input_warnings(train_std: list[float] | None) -> list[str]:
    """A warning when every contact-force axis the residual was trained on spreads less than
    the normaliser's floor (:data:`~crdagger.policies.residual.WRENCH_STD_FLOOR`): the input
    then carries almost nothing to learn, and on the cable such residuals reacted to a newton
    their own motion made with 12-24 mm, an unstable loop the controller held (docs/training.md,
    sessions 9 and 12). None for a residual without force input (``train_std`` None)."""
    if not train_std or max(train_std[:3]) >= WRENCH_STD_FLOOR:
        return []
    spread = ", ".join(f"{v:.3f}" for v in train_std[:3])
    return [
        f"the contact force this residual was trained on spreads only {spread} N (x, y, z std), "
        f"below the force input's {WRENCH_STD_FLOOR} N floor: the input has little to learn "
        "from, and the network may react steeply to larger forces in deployment (on the cable "
        "this closed an unstable loop: docs/training.md, session 9). Check it with "
        "experiments/analysis/force_sensitivity.py, or compare against --method residual."
    ]


def run_residual_method(request: TrainRequest, callbacks, resume: bool = False) -> TrainResult:
    """The registry's ``run`` for ``compliant-residual`` and ``residual`` (see methods.py)."""
    o = request.residual_options
    strategy = o.strategy or DEFAULT_STRATEGY.get(request.task, "whole-episode")
    lookahead = o.lookahead_ms
    if request.init_residual is not None:
        # A finetune keeps the labels' meaning: the initial residual's look-ahead ('auto'), and
        # another one is refused before any store is relabelled with it.
        init = read_initial_residual(
            request.init_residual, request.base, request.task, request.method
        )
        lookahead = _check_lookahead(
            init, _lookahead_ms(init) if lookahead == "auto" else lookahead
        )
    if lookahead == "auto":
        # One look-ahead for all stores (labels from different Δt cannot be mixed): the one the
        # first labelled store already uses, else the latency estimated on the first store.
        lookahead = _existing_lookahead(request.data)
        if lookahead is None:
            from crdagger.data.decompose import estimate_store_lookahead_s

            lookahead = 1000.0 * estimate_store_lookahead_s(request.data[0])["lookahead_s"]
    stores = [ensure_labels(p, strategy, lookahead) for p in request.data]
    cfg = ResidualTrainConfig(
        method=request.method,
        options=o,
        fit=request.fit,
        max_episodes=request.max_episodes,
        init_residual=request.init_residual,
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
        warnings=force_input_warnings(info.raw.get("wrench_train_std")),
    )
