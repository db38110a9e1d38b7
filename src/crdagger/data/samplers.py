"""Sample weighting for residual training (paper §3.2 "Training strategy", §5.5 "Sampling").

Three strategies over the frames of correction episodes:

- ``uniform``: every frame equally likely;
- ``around-onset``: frames within ``window_s`` *before or after* a correction onset are
  ``weight`` times as likely (the paper found the frames just before an onset are mostly
  "negative" data — the moment the human saw the failure coming);
- ``post-onset``: only the ``window_s`` after each onset is denser (the paper's best).

The authors' code duplicates the onset sample and the next 10-20 query steps 4x; at the 50 Hz
residual rate the default 0.3 s window is 15 steps. Weights are returned per frame and turned
into draws with replacement, so the realised frequency of a frame is its weight / total.

Under the whole-episode decomposition only corrected frames are trained on, so there is nothing
before an onset to weight (a whole-episode correction starts at the episode's start):
``around-onset`` then draws exactly what ``post-onset`` draws (measured: identical models and
rollouts on the gear). The two differ only on zero-label data, where uncorrected frames before
an onset are training frames.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

SamplerKind = Literal["uniform", "around-onset", "post-onset"]
SAMPLER_KINDS: tuple[str, ...] = ("uniform", "around-onset", "post-onset")


@dataclass(frozen=True)
class SamplerConfig:
    kind: SamplerKind = "post-onset"
    weight: float = 4.0
    """How many times more likely a frame inside the window is."""
    window_s: float = 0.3
    """Length of the dense window after an onset (and before it, for around-onset) [s]."""

    def __post_init__(self):
        if self.kind not in SAMPLER_KINDS:
            raise ValueError(
                f"unknown sampler {self.kind!r}; choose one of {', '.join(SAMPLER_KINDS)}"
            )
        if not (np.isfinite(self.weight) and self.weight >= 1.0):
            raise ValueError(f"sampler weight must be >= 1, got {self.weight}")
        if not (np.isfinite(self.window_s) and self.window_s > 0):
            raise ValueError(f"sampler window_s must be > 0, got {self.window_s}")


def sample_weights(
    times_s: np.ndarray, episode: np.ndarray, onsets_s: dict[int, np.ndarray], config: SamplerConfig
) -> np.ndarray:
    """Per-frame weights ``(N,)``.

    times_s: ``(N,)`` frame times within their episode [s]; episode: ``(N,)`` episode index of
    each frame; onsets_s: episode index -> correction onset times [s] (button-down events).
    """
    times_s = np.asarray(times_s, dtype=float)
    episode = np.asarray(episode)
    if times_s.shape != episode.shape or times_s.ndim != 1:
        raise ValueError(
            f"times and episode must be matching 1-D arrays, got {times_s.shape} and {episode.shape}"
        )
    w = np.ones(len(times_s))
    if config.kind == "uniform":
        return w
    before = config.window_s if config.kind == "around-onset" else 0.0
    for ep, onsets in onsets_s.items():
        mask = episode == ep
        if not mask.any():
            continue
        t = times_s[mask]
        dense = np.zeros(len(t), dtype=bool)
        for t0 in np.asarray(onsets, dtype=float):
            dense |= (t >= t0 - before) & (t < t0 + config.window_s)
        w[np.nonzero(mask)[0][dense]] = config.weight
    return w


def draw(weights: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` frame indices drawn with replacement in proportion to ``weights``."""
    weights = np.asarray(weights, dtype=float)
    if weights.ndim != 1 or len(weights) == 0:
        raise ValueError("weights must be a non-empty 1-D array")
    if np.any(~np.isfinite(weights)) or np.any(weights < 0) or weights.sum() <= 0:
        raise ValueError("weights must be finite, non-negative and not all zero")
    return rng.choice(len(weights), size=n, replace=True, p=weights / weights.sum())
