"""Sensor faults in a recorded episode: mask non-finite samples, find F/T spikes, say why.

A real F/T sensor drops packets, spikes and (through a driver) can hand up NaN. The store only
holds finite numbers (every reader relies on it), and one bad reading must not cost a whole
collection run. So a collector cleans an episode before storing it: non-finite rows are
replaced by the last finite row of the same field (what a driver holding its last good sample
gives), counted, and the episode is stored with :attr:`EpisodeMeta.fault` set. Stored rather
than rejected because the spike case needs the flag anyway (spikes are finite and look like
data), one mechanism covers both, and a faulted episode stays visible in ``data info`` and
``data validate`` instead of silently lowering the episode count; training skips it.

A *spike* is a wrist-wrench sample far from the median of its 5-sample (10 ms at 500 Hz)
neighbourhood. Contact forces in the simulated tasks change by under 10 N within 10 ms (the book
flip's hardest impact: see ``SpikeConfig``), so a 50 N outlier is a sensor fault, not contact.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "HELD",
    "SpikeConfig",
    "clean_streams",
    "failed_by",
    "failure_mode",
    "fault_reason",
    "find_spikes",
]

CONTROLLER_FAULT = "controller fault: "
HELD = "held by a controller fault"
"""The failure mode of a rollout the controller held (a refused reference froze the robot for
the rest of the episode, whatever the task would have called the failure)."""


@dataclass(frozen=True)
class SpikeConfig:
    """Attributes:
    window: samples of the running median a sample is compared with (odd).
    force_n: deviation of the force from that median that counts as a spike [N].
    torque_nm: the same for the torque [N·m].
    """

    window: int = 5
    force_n: float = 50.0
    torque_nm: float = 5.0

    def __post_init__(self) -> None:
        if self.window < 3 or self.window % 2 == 0:
            raise ValueError(f"window must be odd and >= 3, got {self.window}")
        if not (self.force_n > 0 and self.torque_nm > 0):
            raise ValueError("force_n and torque_nm must be > 0")


def find_spikes(wrench: np.ndarray, cfg: SpikeConfig | None = None) -> np.ndarray:
    """Rows of ``wrench`` ``(n, 6)`` [N, N·m] that are spikes (see the module docstring)."""
    from scipy.ndimage import median_filter

    cfg = cfg or SpikeConfig()
    w = np.asarray(wrench, dtype=float)
    if len(w) < cfg.window:
        return np.zeros(0, dtype=np.int64)
    d = w - median_filter(w, size=(cfg.window, 1), mode="nearest")
    bad = (np.linalg.norm(d[:, :3], axis=1) > cfg.force_n) | (
        np.linalg.norm(d[:, 3:], axis=1) > cfg.torque_nm
    )
    return np.flatnonzero(bad)


def _hold_last_finite(x: np.ndarray) -> int:
    """Replace non-finite rows of ``x`` in place by the last finite row (the first finite row
    before any; zeros if none); returns how many rows were replaced."""
    rows = ~np.isfinite(x.reshape(len(x), -1)).all(axis=1)
    n_bad = int(rows.sum())
    if n_bad == 0:
        return 0
    good = np.flatnonzero(~rows)
    if len(good) == 0:
        x[...] = 0.0
        return n_bad
    src = np.maximum.accumulate(np.where(rows, -1, np.arange(len(x))))
    src[src < 0] = good[0]
    x[rows] = x[src[rows]]
    return n_bad


def clean_streams(
    streams: Mapping[str, Mapping[str, np.ndarray]], spikes: SpikeConfig | None = None
) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, Any]]:
    """Copy of ``streams`` with non-finite samples masked, and what was found::

        {"nonfinite": {"robot.wrench_wrist": 3}, "spikes": {"robot.wrench_wrist": 2}}

    (empty dicts when clean). Timestamps are never masked: a non-finite time is a collector
    bug, and the store refuses it."""
    out: dict[str, dict[str, np.ndarray]] = {}
    nonfinite: dict[str, int] = {}
    for name, fields in streams.items():
        out[name] = {}
        for f, x in fields.items():
            x = np.asarray(x)
            if f != "t" and x.dtype.kind == "f" and len(x) and not np.isfinite(x).all():
                x = x.copy()
                nonfinite[f"{name}.{f}"] = _hold_last_finite(x)
            out[name][f] = x
    found: dict[str, Any] = {"nonfinite": nonfinite, "spikes": {}}
    robot = out.get("robot", {})
    if "wrench_wrist" in robot:
        k = len(find_spikes(robot["wrench_wrist"], spikes))
        if k:
            found["spikes"]["robot.wrench_wrist"] = k
    return out, found


def fault_reason(found: Mapping[str, Any], controller_fault: str | None = None) -> str | None:
    """One line saying why an episode is faulted (``None`` when it is clean)."""
    parts = []
    if found.get("nonfinite"):
        what = ", ".join(f"{k} {v}" for k, v in sorted(found["nonfinite"].items()))
        parts.append(f"non-finite sensor samples masked ({what})")
    if found.get("spikes"):
        what = ", ".join(f"{k} {v}" for k, v in sorted(found["spikes"].items()))
        parts.append(f"F/T spikes ({what})")
    if controller_fault:
        parts.append(CONTROLLER_FAULT + controller_fault)
    return "; ".join(parts) or None


def failure_mode(success: bool, fault: str | None, named: str | None) -> str | None:
    """How a rollout failed: :data:`HELD` when a controller fault held it (``fault`` as stored,
    :func:`fault_reason`'s line), else the task's own name for the failure (``named``, None
    where the task names none); None for a success. A sensor fault alone names nothing: the
    robot kept moving, so the task's reading stands."""
    if success:
        return None
    if fault is not None and CONTROLLER_FAULT in fault:
        return HELD
    return named


def failed_by(who: str, mix: Mapping[str, int]) -> str:
    """One line saying how ``who``'s failed rollouts failed (``mix``: failure mode -> episodes,
    as :func:`failure_mode` names them)."""
    return f"{who} failed by: " + ", ".join(f"{mode} {n}" for mode, n in mix.items())
