"""Per-dimension min-max normalisation to ``[-1, 1]``, owned by each policy.

Why min-max and not mean/std: DDPM/DDIM sampling clips its clean-sample estimate to ``[-1, 1]``
(as Diffusion Policy does), so actions must live in that box; observations use the same map so
every network input has one scale. Statistics are buffers, so they are part of the
``state_dict`` and travel with the weights in every checkpoint.

A dimension whose range is below ``range_eps`` (e.g. a constant rotation entry, an always-absent
book flag) is not blown up: it is only centred (scale 1), as Diffusion Policy's ``range_eps``.
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["Normalizer"]


class Normalizer(nn.Module):
    """``x -> (x - center) / half_range`` per feature (last dimension).

    Args:
        dim: feature width ``D``.
        range_eps: ranges below this (raw units) are treated as constant features.

    Buffers (in the state_dict): ``center (D,)``, ``half_range (D,)``, ``fitted ()`` (0/1).
    """

    def __init__(self, dim: int, range_eps: float = 1e-4):
        super().__init__()
        if dim < 1:
            raise ValueError(f"dim must be >= 1, got {dim}")
        self.dim = dim
        self.range_eps = float(range_eps)
        self.register_buffer("center", torch.zeros(dim))
        self.register_buffer("half_range", torch.ones(dim))
        self.register_buffer("fitted", torch.zeros((), dtype=torch.uint8))

    @torch.no_grad()
    def fit(self, x: torch.Tensor, min_half_range: torch.Tensor | None = None) -> Normalizer:
        """Set statistics from data ``x: (..., D)`` (any leading shape). Returns self.

        ``min_half_range (D,)`` (raw units, 0 = none) floors the scale of a feature whose spread
        is only sensor noise (e.g. a tool rotation that never changes but reads 1 mrad noise),
        so it is not blown up to a full-scale input or target."""
        x = torch.as_tensor(x, dtype=torch.float32).reshape(-1, self.dim)
        if x.shape[0] == 0:
            raise ValueError("cannot fit a normaliser on zero samples")
        if not torch.isfinite(x).all():
            raise ValueError("cannot fit a normaliser on data with NaN or inf")
        lo, hi = x.min(dim=0).values, x.max(dim=0).values
        half = (hi - lo) / 2
        if min_half_range is not None:
            half = torch.maximum(half, torch.as_tensor(min_half_range, dtype=half.dtype))
        const = (hi - lo) < self.range_eps
        self.center.copy_((hi + lo) / 2)
        self.half_range.copy_(torch.where(const, torch.ones_like(half), half))
        self.fitted.fill_(1)
        return self

    def _check(self, x: torch.Tensor) -> None:
        if not bool(self.fitted):
            raise RuntimeError("normaliser used before fit() (or loaded without statistics)")
        if x.shape[-1] != self.dim:
            raise ValueError(f"expected last dimension {self.dim}, got shape {tuple(x.shape)}")

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., D)`` raw -> ``(..., D)`` normalised (about ``[-1, 1]`` on the fitted data)."""
        self._check(x)
        return (x - self.center) / self.half_range

    def unnormalize(self, y: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`normalize`."""
        self._check(y)
        return y * self.half_range + self.center

    def extra_repr(self) -> str:
        return f"dim={self.dim}, range_eps={self.range_eps}, fitted={bool(self.fitted)}"
