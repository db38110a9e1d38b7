"""The one fit loop every update method shares (base, retrain, finetune, finetune-kl and, next,
the residuals).

::

    result = fit(model, train_data, val_data, FitConfig(epochs=30, seed=0), out_dir,
                 save_model=lambda m, d, summary: ..., loss_fn=None, callbacks=[...])

What it does, top to bottom: AdamW on the parameters that require grad, linear warm-up then
cosine decay, gradient-norm clipping, an EMA copy of the weights (what is validated and saved,
as Diffusion Policy does), validation every epoch (or ``eval_every_steps``) with fixed noise so
values are comparable, keep-best by validation loss (``save_model`` writes the policy checkpoint
into ``out_dir``), optional early stop, the resumable state in ``out_dir/last/`` every
``checkpoint_every`` steps, and loss curves ``out_dir/loss.csv`` + ``loss.png``.

Determinism: the batch order of epoch ``e`` is drawn from ``np.random.default_rng([seed, e])``
and the loss's randomness (diffusion step and noise) from a ``torch.Generator`` seeded with
``(seed, step)``; dropout draws from torch's global generator, whose state is saved with the
resumable state. So the same seed gives identical weights on CPU, and a run resumed from
``last/`` ends bit-identical to one that was never interrupted.

Data (``BatchSource``): ``len(data)`` samples, ``data.batch(indices) -> dict[str, Tensor]``, and
optionally ``data.sample_weights`` ``(N,)`` — then each epoch draws N samples with replacement
in proportion to the weights (the residual's samplers plug in here).

Model: an ``nn.Module`` with ``compute_loss(batch, generator) -> (loss, {name: float})``, or any
module plus ``loss_fn(model, batch, generator)``.
"""

from __future__ import annotations

import copy
import csv
import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from torch import nn

from crdagger.policies.checkpoint import save_tensors

__all__ = [
    "BatchSource",
    "FitCallback",
    "FitConfig",
    "FitResult",
    "LossFn",
    "FitStateError",
    "TensorBatches",
    "fit",
    "load_fit_state",
]

LAST_DIR, STATE_FILE = "last", "state.pt"
CURVE_CSV, CURVE_PNG = "loss.csv", "loss.png"
_VAL_STREAM = 2**32 - 1  # the seed-sequence key of validation noise (no step reaches it)


@dataclass(frozen=True)
class FitConfig:
    """Optimisation settings (saved next to every checkpoint; validated on construction).

    Attributes:
        epochs: passes over the training samples.
        max_steps: stop after this many optimiser steps even if epochs remain (``None``: no
            cap). The learning-rate schedule spans ``min(epochs * steps_per_epoch, max_steps)``.
        batch_size: samples per step (the authors: 128).
        lr: peak AdamW learning rate (the authors: 3e-4).
        betas: AdamW betas (Diffusion Policy: 0.95, 0.999).
        weight_decay: AdamW decoupled weight decay.
        warmup_steps: linear warm-up steps before the cosine decay (capped at 10% of the run).
        grad_clip_norm: clip the global gradient norm to this (``None``: no clipping).
        ema: keep an exponential moving average of the weights; it is what is validated and
            saved. Decay ``1 - (1 + step) ** -0.75`` capped at ``ema_max_decay`` (a warm-up).
        ema_max_decay: upper bound of the EMA decay.
        seed: seeds batch order and loss noise (and, by the caller, initial weights).
        val_fraction: share of *episodes* held out for validation (the split is the caller's,
            see :func:`crdagger.training.datasets.split_episodes`).
        eval_every_steps: validate every this many steps (``None``: once per epoch).
        early_stop_patience: stop after this many validations without improvement (``None``:
            never).
        checkpoint_every: write the resumable state every this many steps (and at the end).
        num_threads: torch intra-op threads. 1 by default: the 2 cores here are shared, and
            measured with one other busy process, 2 OpenMP threads fell to ~1-2 steps/s
            (oversubscription) while 1 thread kept ~8 steps/s; alone, 2 threads gain ~30%.
    """

    epochs: int = 30
    max_steps: int | None = None
    batch_size: int = 128
    lr: float = 3e-4
    betas: tuple[float, float] = (0.95, 0.999)
    weight_decay: float = 1e-6
    warmup_steps: int = 100
    grad_clip_norm: float | None = 1.0
    ema: bool = True
    ema_max_decay: float = 0.9999
    seed: int = 0
    val_fraction: float = 0.1
    eval_every_steps: int | None = None
    early_stop_patience: int | None = None
    checkpoint_every: int = 500
    num_threads: int = 1

    def __post_init__(self) -> None:
        object.__setattr__(self, "betas", tuple(self.betas))
        positive = ["epochs", "batch_size", "checkpoint_every", "num_threads"]
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("max_steps", "eval_every_steps", "early_stop_patience"):
            v = getattr(self, name)
            if v is not None and v < 1:
                raise ValueError(f"{name} must be >= 1 or None, got {v}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if self.weight_decay < 0 or self.warmup_steps < 0:
            raise ValueError("weight_decay and warmup_steps must be >= 0")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.grad_clip_norm is not None and self.grad_clip_norm <= 0:
            raise ValueError("grad_clip_norm must be > 0 or None")
        if not 0.0 <= self.ema_max_decay < 1.0:
            raise ValueError("ema_max_decay must be in [0, 1)")

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["betas"] = list(self.betas)
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> FitConfig:
        return cls(**d)


@runtime_checkable
class BatchSource(Protocol):
    def __len__(self) -> int: ...

    def batch(self, indices: np.ndarray) -> dict[str, torch.Tensor]: ...


class TensorBatches:
    """A :class:`BatchSource` over in-memory tensors sharing their first dimension."""

    def __init__(self, sample_weights: np.ndarray | None = None, **tensors: torch.Tensor):
        lengths = {len(t) for t in tensors.values()}
        if len(lengths) != 1:
            raise ValueError(f"tensors must share their first dimension, got {lengths}")
        self.tensors = tensors
        self.sample_weights = sample_weights

    def __len__(self) -> int:
        return len(next(iter(self.tensors.values())))

    def batch(self, indices: np.ndarray) -> dict[str, torch.Tensor]:
        idx = torch.as_tensor(indices, dtype=torch.long)
        return {k: v[idx] for k, v in self.tensors.items()}


LossFn = Callable[
    [nn.Module, dict[str, torch.Tensor], torch.Generator], tuple[torch.Tensor, dict[str, float]]
]
SaveFn = Callable[[nn.Module, Path, dict[str, Any]], None]


class FitCallback:
    """Hooks for progress bars and trackers; override what you need (all no-ops here).

    ``on_start(info)``: ``total_steps``, ``start_step`` (> 0 when resumed), ``steps_per_epoch``,
    ``n_train``, ``n_val``, ``n_trainable``. ``on_step(step, metrics)``: after every optimiser
    step (``loss``, ``lr``, and the loss function's own terms). ``on_eval(step, metrics)``:
    ``train_loss`` (mean since the last validation), ``val_loss``, ``best_val_loss``, ``epoch``.
    ``on_checkpoint(step, path)``: the best model or the resumable state was written.
    ``on_end(result)``.
    """

    def on_start(self, info: dict[str, Any]) -> None: ...

    def on_step(self, step: int, metrics: dict[str, float]) -> None: ...

    def on_eval(self, step: int, metrics: dict[str, float]) -> None: ...

    def on_checkpoint(self, step: int, path: Path) -> None: ...

    def on_end(self, result: FitResult) -> None: ...


@dataclass
class FitResult:
    """What a fit did. ``history`` has one row per validation (see ``loss.csv``)."""

    out_dir: Path
    steps: int
    total_steps: int
    start_step: int
    best_val_loss: float | None
    best_step: int | None
    final_train_loss: float | None
    stopped_early: bool
    wall_s: float
    steps_per_s: float
    history: list[dict[str, float]] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["out_dir"] = str(self.out_dir)
        return d


def _default_loss(
    model: nn.Module, batch: dict[str, torch.Tensor], generator: torch.Generator
) -> tuple[torch.Tensor, dict[str, float]]:
    return model.compute_loss(batch, generator)  # type: ignore[operator]


def _step_seed(seed: int, step: int) -> int:
    # A fixed mix of (seed, step) into 63 bits: per-step noise independent of process history.
    return int(np.random.SeedSequence([seed, step]).generate_state(1, np.uint64)[0] >> 1)


def _lr_lambda(total: int, warmup: int) -> Callable[[int], float]:
    warmup = min(warmup, max(total // 10, 1))

    def f(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        progress = (step - warmup) / max(total - warmup, 1)
        return 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))

    return f


class _EMA:
    """EMA of parameters (buffers copied), decay warm-up as Diffusion Policy's ``EMAModel``."""

    def __init__(self, model: nn.Module, max_decay: float):
        self.model = copy.deepcopy(model).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.max_decay = max_decay

    @torch.no_grad()
    def update(self, model: nn.Module, step: int) -> None:
        decay = min(self.max_decay, max(0.0, 1.0 - (1.0 + step) ** -0.75))
        pairs = [
            (pe, p.detach())
            for pe, p in zip(self.model.parameters(), model.parameters(), strict=True)
            if p.requires_grad
        ]
        if pairs:  # one foreach call instead of a Python loop over the tensors
            ema, live = map(list, zip(*pairs, strict=True))
            torch._foreach_mul_(ema, decay)
            torch._foreach_add_(ema, live, alpha=1.0 - decay)
        for be, b in zip(self.model.buffers(), model.buffers(), strict=True):
            be.copy_(b)


def _epoch_order(data: BatchSource, seed: int, epoch: int) -> np.ndarray:
    rng = np.random.default_rng([seed, epoch])
    n = len(data)
    w = getattr(data, "sample_weights", None)
    if w is None:
        return rng.permutation(n)
    w = np.asarray(w, dtype=np.float64)
    if w.shape != (n,) or not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
        raise ValueError("sample_weights must be (N,), finite, >= 0 and not all zero")
    return rng.choice(n, size=n, replace=True, p=w / w.sum())


@torch.no_grad()
def _validate(model: nn.Module, data: BatchSource, loss_fn: LossFn, cfg: FitConfig) -> float:
    was_training = model.training
    model.eval()
    gen = torch.Generator().manual_seed(_step_seed(cfg.seed, _VAL_STREAM))  # same noise each time
    total, n = 0.0, 0
    for a in range(0, len(data), cfg.batch_size):
        idx = np.arange(a, min(a + cfg.batch_size, len(data)))
        loss, _ = loss_fn(model, data.batch(idx), gen)
        total += float(loss) * len(idx)
        n += len(idx)
    model.train(was_training)
    return total / max(n, 1)


class FitStateError(ValueError):
    """``last/state.pt`` is damaged, or holds something other than a fit state."""


_STATE_KEYS = ("fit_config", "model", "optimizer", "scheduler", "step", "history")


def load_fit_state(out_dir: str | Path) -> dict[str, Any] | None:
    """The resumable state in ``out_dir/last/state.pt`` (tensors and plain values only), or
    ``None`` when the run never wrote one. A damaged file, or one holding anything but plain
    values (a pickled object is never run), raises :class:`FitStateError` naming it."""
    f = Path(out_dir) / LAST_DIR / STATE_FILE
    if not f.is_file():
        return None
    try:
        state = torch.load(f, map_location="cpu", weights_only=True)
    except Exception as e:  # truncation, a foreign file, an object the safe loader refuses
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise FitStateError(
            f"{f} is not a resumable training state ({first}); remove {f.parent} to restart "
            "the run from step 0"
        ) from None
    if not isinstance(state, dict) or any(k not in state for k in _STATE_KEYS):
        raise FitStateError(f"{f} is not a resumable training state (keys missing)")
    return state


def _save_state(out_dir: Path, state: dict[str, Any]) -> Path:
    d = out_dir / LAST_DIR
    d.mkdir(parents=True, exist_ok=True)
    tmp = d / f".{STATE_FILE}.tmp"
    try:
        save_tensors(state, tmp)
    except BaseException:
        tmp.unlink(missing_ok=True)  # the previous state.pt stays as it was
        raise
    tmp.replace(d / STATE_FILE)
    return d / STATE_FILE


def write_curves(out_dir: Path, history: Sequence[dict[str, float]]) -> None:
    """``loss.csv`` (one row per validation) and ``loss.png`` (train and validation loss)."""
    if not history:
        return
    keys = list(history[0])
    with open(out_dir / CURVE_CSV, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(history)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    steps = [h["step"] for h in history]
    ax.plot(steps, [h["train_loss"] for h in history], label="train")
    val = [h["val_loss"] for h in history]
    if any(math.isfinite(v) for v in val):
        ax.plot(steps, val, label="validation")
    ax.set_xlabel("optimiser step")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out_dir / CURVE_PNG)
    plt.close(fig)


def fit(
    model: nn.Module,
    train_data: BatchSource,
    val_data: BatchSource | None,
    config: FitConfig,
    out_dir: str | Path,
    *,
    save_model: SaveFn,
    loss_fn: LossFn | None = None,
    callbacks: Sequence[FitCallback] = (),
    resume: bool = False,
) -> FitResult:
    """Train ``model`` in place; returns a :class:`FitResult` (see the module docstring).

    ``save_model(model, out_dir, summary)`` writes the policy checkpoint; it is called with the
    EMA model whenever validation improves (every validation when there is no validation
    data) and once at the end if it never ran. ``resume=True`` continues from
    ``out_dir/last/state.pt`` if present (it must have been written with the same config).
    """
    cfg = config
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.num_threads)
    loss_fn = loss_fn or _default_loss
    n_train = len(train_data)
    if n_train == 0:
        raise ValueError("no training samples")
    if val_data is not None and len(val_data) == 0:
        val_data = None
    params = [p for p in model.parameters() if p.requires_grad]
    if not params:
        raise ValueError("the model has no trainable parameters")
    steps_per_epoch = math.ceil(n_train / cfg.batch_size)
    total = cfg.epochs * steps_per_epoch
    if cfg.max_steps is not None:
        total = min(total, cfg.max_steps)
    eval_every = cfg.eval_every_steps or steps_per_epoch

    # fused: one kernel over all tensors; the per-tensor loop was ~15% of a residual step here
    opt = torch.optim.AdamW(
        params, lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay, fused=True
    )
    sched = torch.optim.lr_scheduler.LambdaLR(opt, _lr_lambda(total, cfg.warmup_steps))
    ema = _EMA(model, cfg.ema_max_decay) if cfg.ema else None
    step, best, best_step, bad_evals = 0, math.inf, None, 0
    history: list[dict[str, float]] = []
    saved_model = False
    resumed_running = None
    if resume and (state := load_fit_state(out)) is not None:
        if state["fit_config"] != cfg.to_json():
            diff = {
                k: (state["fit_config"].get(k), v)
                for k, v in cfg.to_json().items()
                if state["fit_config"].get(k) != v
            }
            raise ValueError(f"cannot resume {out}: the fit config differs (saved, now): {diff}")
        model.load_state_dict(state["model"])
        if ema is not None:
            ema.model.load_state_dict(state["ema"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        step, best_step, bad_evals = int(state["step"]), state["best_step"], int(state["bad_evals"])
        best = float(state["best_val_loss"])
        history = [dict(h) for h in state["history"]]
        saved_model = bool(state["saved_model"])
        # States written before these were saved resume without them.
        if "torch_rng" in state:
            torch.set_rng_state(state["torch_rng"])
        resumed_running = (float(state.get("running", 0.0)), int(state.get("running_n", 0)))
    start_step = step
    n_trainable = sum(p.numel() for p in params)
    for cb in callbacks:
        cb.on_start(
            {
                "total_steps": total,
                "start_step": start_step,
                "steps_per_epoch": steps_per_epoch,
                "n_train": n_train,
                "n_val": 0 if val_data is None else len(val_data),
                "n_trainable": n_trainable,
            }
        )

    def eval_model() -> nn.Module:
        return ema.model if ema is not None else model

    def summary() -> dict[str, Any]:
        return {
            "step": step,
            "best_val_loss": None if best == math.inf else best,
            "best_step": best_step,
        }

    def save_state() -> None:
        path = _save_state(
            out,
            {
                "fit_config": cfg.to_json(),
                "model": model.state_dict(),
                "ema": ema.model.state_dict() if ema is not None else {},
                "optimizer": opt.state_dict(),
                "scheduler": sched.state_dict(),
                "step": step,
                "best_val_loss": best,
                "best_step": best_step,
                "bad_evals": bad_evals,
                "saved_model": saved_model,
                "history": history,
                # Dropout draws from torch's global generator: save it so that a resumed
                # run draws the masks an uninterrupted one would.
                "torch_rng": torch.get_rng_state(),
                # The train loss since the last validation (its mean is the next row's).
                "running": running,
                "running_n": running_n,
            },
        )
        write_curves(out, history)
        for cb in callbacks:
            cb.on_checkpoint(step, path)

    t0 = time.perf_counter()
    model.train()
    order, order_epoch = None, -1
    running, running_n, last_loss = 0.0, 0, None
    if resumed_running is not None:
        running, running_n = resumed_running
    stopped_early = False
    while step < total:
        epoch, pos = divmod(step, steps_per_epoch)
        if epoch != order_epoch:
            order, order_epoch = _epoch_order(train_data, cfg.seed, epoch), epoch
        idx = order[pos * cfg.batch_size : (pos + 1) * cfg.batch_size]
        gen = torch.Generator().manual_seed(_step_seed(cfg.seed, step))
        loss, terms = loss_fn(model, train_data.batch(idx), gen)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"loss is {float(loss)} at step {step}")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.grad_clip_norm is not None:
            nn.utils.clip_grad_norm_(params, cfg.grad_clip_norm)
        opt.step()
        sched.step()
        if ema is not None:
            ema.update(model, step)
        step += 1
        last_loss = float(loss.detach())
        running, running_n = running + last_loss, running_n + 1
        metrics = {**terms, "loss": last_loss, "lr": opt.param_groups[0]["lr"]}
        for cb in callbacks:
            cb.on_step(step, metrics)

        if step % eval_every == 0 or step == total:
            val = (
                _validate(eval_model(), val_data, loss_fn, cfg)
                if val_data is not None
                else math.nan
            )
            improved = (val < best) if val_data is not None else True
            if improved:
                best, best_step, bad_evals = (val if val_data is not None else best), step, 0
                save_model(eval_model(), out, summary())
                saved_model = True
                for cb in callbacks:
                    cb.on_checkpoint(step, out)
            else:
                bad_evals += 1
            row = {
                "step": float(step),
                "epoch": step / steps_per_epoch,
                "train_loss": running / max(running_n, 1),
                "val_loss": val,
                "lr": metrics["lr"],
                "wall_s": time.perf_counter() - t0,
            }
            history.append(row)
            running, running_n = 0.0, 0
            for cb in callbacks:
                cb.on_eval(
                    step,
                    {**row, "best_val_loss": best if best != math.inf else math.nan},
                )
            if cfg.early_stop_patience is not None and bad_evals >= cfg.early_stop_patience:
                stopped_early = True
        if step % cfg.checkpoint_every == 0 or step == total or stopped_early:
            save_state()
        if stopped_early:
            break

    if not saved_model:  # resumed at the end, or total == 0
        save_model(eval_model(), out, summary())
    write_curves(out, history)
    wall = time.perf_counter() - t0
    result = FitResult(
        out_dir=out,
        steps=step,
        total_steps=total,
        start_step=start_step,
        best_val_loss=None if best == math.inf else best,
        best_step=best_step,
        final_train_loss=last_loss,
        stopped_early=stopped_early,
        wall_s=wall,
        steps_per_s=(step - start_step) / wall if wall > 0 else 0.0,
        history=history,
    )
    for cb in callbacks:
        cb.on_end(result)
    return result
