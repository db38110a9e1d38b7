"""What one ``crdagger train`` run is asked to do and what it reports: :class:`TrainRequest`
(saved as ``train_request.json``), :class:`TrainResult`, and the residual methods' typed
options :class:`ResidualOptions`.

Its own module so that the method registry (:mod:`crdagger.training.methods`) and the
residual methods (:mod:`crdagger.training.residual`) both import it and neither imports the
other back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from crdagger.data.samplers import SamplerConfig
from crdagger.policies.residual import HEADS, ResidualConfig
from crdagger.training.fit import FitConfig, FitResult

__all__ = ["RESIDUAL_METHODS", "STRATEGIES", "ResidualOptions", "TrainRequest", "TrainResult"]

STRATEGIES = ("zero-label", "whole-episode")
RESIDUAL_METHODS = ("compliant-residual", "residual")
"""The methods that train a residual over a frozen base (:mod:`crdagger.training.residual`)."""


@dataclass(frozen=True)
class ResidualOptions:
    """How a residual method (``compliant-residual``, ``residual``) trains, beyond the fit
    settings. The one place these defaults live: the CLI, the DAgger rounds and the studies
    leave out what they do not set. Validated on construction.

    Attributes:
        sampler: the onset sampler (kind, weight, window; defaults: :class:`SamplerConfig`).
        strategy: decomposition ``zero-label`` | ``whole-episode``; ``None``: the task's
            default (``training.residual.DEFAULT_STRATEGY``, as the paper's appendix).
        head: the action head (``mlp``, the paper's; ``gaussian``; ``flow``).
        lookahead_ms: the labels' look-ahead Δt of eq. 3 [ms], or ``"auto"``: the one the
            store is already labelled with, else the latency estimated on it.
        base_action: the residual's pose input is relative to the base's pose command (True,
            the paper's). False (``--no-base-action``, the authors'
            ``..._no_base_action_no_force`` variant): relative to the newest measured pose, so
            the residual sees neither the base's command nor the robot's lag behind it (see
            :class:`~crdagger.policies.residual.ResidualConfig`).
    """

    sampler: SamplerConfig = field(default_factory=SamplerConfig)
    strategy: str | None = None
    head: str = ResidualConfig.head
    lookahead_ms: float | Literal["auto"] = "auto"
    base_action: bool = True

    # The flat keys of to_dict / from_dict (the vocabulary of train_request.json and the specs).
    _KEYS = (
        "sampler",
        "sampler_weight",
        "sampler_window_s",
        "strategy",
        "head",
        "lookahead_ms",
        "base_action",
    )

    def __post_init__(self) -> None:
        if not isinstance(self.sampler, SamplerConfig):
            raise ValueError(f"sampler must be a SamplerConfig, got {type(self.sampler).__name__}")
        if self.strategy not in (None, *STRATEGIES):
            raise ValueError(
                f"unknown strategy {self.strategy!r}; choose {' or '.join(STRATEGIES)}"
            )
        if self.head not in HEADS:
            raise ValueError(f"unknown head {self.head!r}; choose one of {', '.join(HEADS)}")
        if self.lookahead_ms != "auto":
            try:
                la = float(self.lookahead_ms)
            except (TypeError, ValueError):
                raise ValueError(
                    f"lookahead_ms must be a number of ms or 'auto', got {self.lookahead_ms!r}"
                ) from None
            if not (math.isfinite(la) and la >= 0):
                raise ValueError(f"lookahead_ms must be >= 0, got {la}")
            object.__setattr__(self, "lookahead_ms", la)
        if not isinstance(self.base_action, bool):
            raise ValueError(f"base_action must be true or false, got {self.base_action!r}")

    def to_dict(self) -> dict[str, Any]:
        return {
            "sampler": self.sampler.kind,
            "sampler_weight": self.sampler.weight,
            "sampler_window_s": self.sampler.window_s,
            "strategy": self.strategy,
            "head": self.head,
            "lookahead_ms": self.lookahead_ms,
            "base_action": self.base_action,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ResidualOptions:
        """From the flat keys of :meth:`to_dict`; a missing key (or ``None`` for a sampler
        setting) takes the default, an unknown one is refused."""
        unknown = sorted(set(d) - set(cls._KEYS))
        if unknown:
            raise ValueError(
                f"unknown residual option(s) {', '.join(unknown)}; known: {', '.join(cls._KEYS)}"
            )
        default = SamplerConfig()
        sampler = SamplerConfig(
            kind=d.get("sampler") or default.kind,
            weight=float(_given(d, "sampler_weight", default.weight)),
            window_s=float(_given(d, "sampler_window_s", default.window_s)),
        )
        given = ("strategy", "head", "lookahead_ms", "base_action")
        kw = {k: d[k] for k in given if d.get(k) is not None}
        return cls(sampler=sampler, **kw)


def _given(d: dict[str, Any], key: str, default: Any) -> Any:
    return default if d.get(key) is None else d[key]


@dataclass(frozen=True)
class TrainRequest:
    """Everything one ``crdagger train`` run needs (saved as ``train_request.json``).

    Attributes:
        method: a registered method name.
        task: the task every store and the base checkpoint must be for.
        data: episode stores to train on.
        out_dir: the run / checkpoint directory.
        base: base checkpoint directory (finetune, finetune-kl, the residuals).
        fit: optimisation settings.
        model: overrides of :class:`~crdagger.policies.diffusion.DiffusionConfig` fields for
            methods that build a new network (``down_dims``, ``embed_dim``, ...).
        kl_weight: weight of the finetune-kl regulariser.
        correction_label: robot column labelling correction episodes (``pose_meas``: the
            corrected robot pose; or ``pose_cmd``).
        options: the residual methods' options (``None``: the defaults). A dict of the flat
            keys of :meth:`ResidualOptions.to_dict` is accepted and validated (the studies and
            older ``train_request.json`` files pass one).
        max_episodes: train on the first k episodes the data holds (stores in the order given,
            each in episode order, after faulted ones are dropped; the base methods count only
            the episodes of their correction modes); ``None``: all. Deterministic, so the
            subsets of k < k' are nested (the correction-budget and base-quality studies).
        init_residual: the residual methods only: a residual checkpoint to start from (a
            finetune; ``None``: from scratch). It must be over the same base and task, with the
            same model config (head, inputs, geometry) and look-ahead as this run builds;
            :func:`crdagger.training.residual.train_residual` checks that and keeps its
            normalisers (see there). Requests saved before this field load with ``None``.
    """

    method: str
    task: str
    data: tuple[Path, ...]
    out_dir: Path
    base: Path | None = None
    fit: FitConfig = field(default_factory=FitConfig)
    model: dict[str, Any] = field(default_factory=dict)
    kl_weight: float = 1.0
    correction_label: str = "pose_meas"
    options: ResidualOptions | None = None
    max_episodes: int | None = None
    init_residual: Path | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "data", tuple(Path(p) for p in self.data))
        object.__setattr__(self, "out_dir", Path(self.out_dir))
        if self.base is not None:
            object.__setattr__(self, "base", Path(self.base))
        if isinstance(self.options, dict):
            opts = ResidualOptions.from_dict(self.options) if self.options else None
            object.__setattr__(self, "options", opts)
        elif self.options is not None and not isinstance(self.options, ResidualOptions):
            raise ValueError(f"options must be ResidualOptions, got {type(self.options).__name__}")
        if not (math.isfinite(self.kl_weight) and self.kl_weight >= 0):
            raise ValueError(f"kl_weight must be >= 0, got {self.kl_weight}")
        if self.correction_label not in ("pose_meas", "pose_cmd"):
            raise ValueError("correction_label must be pose_meas or pose_cmd")
        if self.max_episodes is not None and self.max_episodes < 1:
            raise ValueError(f"max_episodes must be >= 1, got {self.max_episodes}")
        if self.init_residual is not None:
            if self.method not in RESIDUAL_METHODS:
                raise ValueError(
                    f"init_residual starts a residual method from a residual checkpoint; "
                    f"--method {self.method} trains no residual"
                )
            object.__setattr__(self, "init_residual", Path(self.init_residual))

    @property
    def residual_options(self) -> ResidualOptions:
        return self.options or ResidualOptions()

    def to_json(self) -> dict[str, Any]:
        return {
            "method": self.method,
            "task": self.task,
            "data": [str(p) for p in self.data],
            "out_dir": str(self.out_dir),
            "base": None if self.base is None else str(self.base),
            "fit": self.fit.to_json(),
            "model": dict(self.model),
            "kl_weight": self.kl_weight,
            "correction_label": self.correction_label,
            "options": None if self.options is None else self.options.to_dict(),
            "max_episodes": self.max_episodes,
            "init_residual": None if self.init_residual is None else str(self.init_residual),
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> TrainRequest:
        d = dict(d)
        d["fit"] = FitConfig.from_json(d["fit"])
        return cls(**d)


@dataclass
class TrainResult:
    """What a method produced: the checkpoint directory and the numbers worth reporting."""

    method: str
    task: str
    out_dir: Path
    fit: FitResult
    n_train_samples: int
    n_val_samples: int
    n_train_episodes: int
    n_val_episodes: int
    n_parameters: int
    n_trainable: int
    data: list[dict[str, Any]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    """What the user should know about the trained policy (e.g. a force input with nothing
    to learn from); printed by ``crdagger train`` and kept in its ``--json``."""

    def to_json(self) -> dict[str, Any]:
        fit = self.fit.to_json()
        fit.pop("history", None)
        return {
            "method": self.method,
            "task": self.task,
            "checkpoint": str(self.out_dir),
            "n_train_samples": self.n_train_samples,
            "n_val_samples": self.n_val_samples,
            "n_train_episodes": self.n_train_episodes,
            "n_val_episodes": self.n_val_episodes,
            "n_parameters": self.n_parameters,
            "n_trainable": self.n_trainable,
            "fit": fit,
            "data": [{k: v for k, v in d.items() if k != "episodes"} for d in self.data],
            "warnings": list(self.warnings),
        }
