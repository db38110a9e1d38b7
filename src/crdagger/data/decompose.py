"""Correction decomposition: episodes -> training labels for the compliant residual policy.

At every robot sample ``t`` (paper eq. 3, as the authors' code computes it)::

    delta_pose9[t] = pose9( inv(T_ref[t - Δt]) @ T_meas[t] )       Δt = look-ahead (latency)
    wrench[t]      = centred moving average of the contact wrench over ``wrench_window_s``
    correction[t]  = the button is held at t (the whole episode for whole-episode episodes)

``T_ref`` is the policy's reference pose (``robot/pose_ref``, default) or the base policy's
re-planned chunks (``base_commands``, for data collected with a residual already running, where
the label must be relative to the base alone). The contact wrench (wrist minus human) is the
label, not the wrist wrench: at deployment there is no human, so a label containing the human's
push would teach the residual to expect a force that never comes (DESIGN.md §8).

Strategies (paper Appendix "Correction Data Decomposition"), over the episodes whose
``correction_mode`` is in ``DecomposeConfig.modes``:

- ``zero-label``: every frame is a training frame; frames outside a correction get the zero
  residual (identity delta pose, zero wrench) and ``zero_label = 1``. Teaches the residual
  when *not* to act; the paper uses it when the base policy is already fairly stable.
- ``whole-episode``: only frames inside corrections train. Episodes marked
  ``whole_episode_correction`` (the demonstrator held the handle throughout, the paper's 15 of
  50) count as one correction from start to end, so their small or zero deltas supply the
  "do nothing here" coverage with *measured* labels instead of synthetic zeros; the other
  episodes contribute only their button-held segments.

Intention misinterpretation check: before each correction onset the robot is not being pushed,
so the label there is pure tracking error. If the largest such error over ``pre_window_s`` is
larger than the human's correction (the shift of the mean translational label from the
pre-window to the segment, medians), the label direction cannot be trusted: a warning with the numbers.
"""

from __future__ import annotations

import datetime as _dt
import os
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from scipy.ndimage import uniform_filter1d
from scipy.spatial.transform import Rotation, Slerp

from crdagger import __version__, geometry
from crdagger.data.episode import bad_quaternion_row
from crdagger.data.errors import EpisodeCorruptError

__all__ = [
    "DecomposeConfig",
    "DecomposeReport",
    "EpisodeLabels",
    "TrackingWarning",
    "base_reference",
    "correction_mask",
    "decompose_episode",
    "decompose_store",
    "estimate_lookahead_s",
    "estimate_store_lookahead_s",
    "interpolate_poses",
]

Strategy = Literal["zero-label", "whole-episode"]
Reference = Literal["pose_ref", "base_commands"]
IDENTITY_POSE9 = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0])


@dataclass(frozen=True)
class DecomposeConfig:
    """How labels are computed (stored with every label run).

    Attributes:
        lookahead_ms: Δt of eq. 3 [ms], the command-to-motion latency estimate (>= 0).
        strategy: ``"zero-label"`` or ``"whole-episode"`` (module docstring).
        wrench_window_s: width of the centred moving average on the contact wrench [s].
        reference: ``"pose_ref"`` (robot stream) or ``"base_commands"`` (base re-plans).
        pre_window_s: window before each onset used for the tracking-error check [s].
        modes: correction modes whose episodes provide training frames.
    """

    lookahead_ms: float
    strategy: Strategy = "zero-label"
    wrench_window_s: float = 1.0
    reference: Reference = "pose_ref"
    pre_window_s: float = 0.5
    modes: tuple[str, ...] = ("delta", "whole-episode")

    def __post_init__(self) -> None:
        from crdagger.data.schema import CorrectionMode

        if not np.isfinite(self.lookahead_ms) or self.lookahead_ms < 0:
            raise ValueError(f"lookahead_ms must be finite and >= 0, got {self.lookahead_ms}")
        if self.strategy not in ("zero-label", "whole-episode"):
            raise ValueError(f"strategy must be zero-label or whole-episode, got {self.strategy!r}")
        if self.reference not in ("pose_ref", "base_commands"):
            raise ValueError(f"reference must be pose_ref or base_commands, got {self.reference!r}")
        if not self.wrench_window_s > 0 or not self.pre_window_s > 0:
            raise ValueError("wrench_window_s and pre_window_s must be > 0")
        object.__setattr__(self, "modes", tuple(CorrectionMode(m).value for m in self.modes))

    @property
    def lookahead_s(self) -> float:
        return self.lookahead_ms / 1000.0


@dataclass(frozen=True)
class TrackingWarning:
    """Tracking error before a correction larger than the correction itself."""

    episode: int
    onset_t: float
    tracking_error_mm: float
    correction_mm: float

    def __str__(self) -> str:
        return (
            f"episode {self.episode}: tracking error {self.tracking_error_mm:.1f} mm before the "
            f"correction at {self.onset_t:.2f} s exceeds the correction magnitude "
            f"{self.correction_mm:.1f} mm (the label may point the wrong way; check "
            "--lookahead-ms)"
        )


@dataclass
class EpisodeLabels:
    """Labels of one episode: ``arrays`` has every field of ``schema.LABEL_SPEC`` at the robot
    rows; ``attrs`` the onset information; ``warnings`` the tracking-error findings."""

    arrays: dict[str, np.ndarray]
    attrs: dict[str, Any]
    warnings: list[TrackingWarning] = field(default_factory=list)


def interpolate_poses(t_src: np.ndarray, pose7_src: np.ndarray, t_query: np.ndarray) -> np.ndarray:
    """Poses at ``t_query`` ``(m,)`` from samples ``(n,)``, ``(n, 7)`` -> ``(m, 4, 4)``.

    Linear in position, slerp in rotation, held constant outside ``[t_src[0], t_src[-1]]``
    (before the first command the robot holds its start pose).
    """
    t_src = np.asarray(t_src, dtype=float)
    t_q = np.clip(np.asarray(t_query, dtype=float), t_src[0], t_src[-1])
    T_src = geometry.pose7_to_matrix(pose7_src)
    pos = np.stack([np.interp(t_q, t_src, T_src[:, k, 3]) for k in range(3)], axis=-1)
    if len(t_src) == 1:
        R = np.broadcast_to(T_src[0, :3, :3], (len(t_q), 3, 3))
    else:
        R = Slerp(t_src, Rotation.from_matrix(T_src[:, :3, :3]))(t_q).as_matrix()
    return geometry.make_pose(pos, R)


def base_reference(
    t_query: np.ndarray, plan_t: np.ndarray, poses: np.ndarray, pose_t: np.ndarray
) -> np.ndarray:
    """The base policy's pose at each query time: the latest re-plan issued at or before the
    time (the first plan before it), interpolated within that plan's 32 poses."""
    if len(plan_t) == 0:
        raise ValueError("reference='base_commands' but the episode has no base commands")
    k = np.clip(np.searchsorted(plan_t, t_query, side="right") - 1, 0, len(plan_t) - 1)
    out = np.empty((len(t_query), 4, 4))
    for p in np.unique(k):
        sel = k == p
        out[sel] = interpolate_poses(pose_t[p], poses[p], t_query[sel])
    return out


def correction_mask(t: np.ndarray, button_t: np.ndarray, button_state: np.ndarray) -> np.ndarray:
    """``(n,)`` bool: the button is down at each ``t`` (the state of the last event at or before
    ``t``; up before any event)."""
    if len(button_t) == 0:
        return np.zeros(len(t), dtype=bool)
    k = np.searchsorted(button_t, t, side="right") - 1
    state = np.where(k >= 0, np.asarray(button_state)[np.maximum(k, 0)], 0)
    return state.astype(bool)


def _segments(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start and end (exclusive) rows of the runs of ``True``."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return np.flatnonzero(d == 1), np.flatnonzero(d == -1)


def _rate_hz(t: np.ndarray) -> float:
    if len(t) < 2:
        return 1.0
    return float(1.0 / np.median(np.diff(t)))


def decompose_episode(
    episode: int,
    robot: dict[str, np.ndarray],
    buttons: dict[str, np.ndarray],
    cfg: DecomposeConfig,
    *,
    correction_mode: str,
    whole_episode_correction: bool,
    base_commands: dict[str, np.ndarray] | None = None,
) -> EpisodeLabels:
    """Labels of one episode (pure function of its arrays).

    Args:
        episode: index, for messages.
        robot: ``t`` ``(n,)`` [s], ``pose_meas``/``pose_ref`` ``(n, 7)``, ``wrench_contact``
            ``(n, 6)`` [N, N·m] tool frame.
        buttons: ``t`` ``(k,)`` [s], ``state`` ``(k,)`` int8.
        cfg: the decomposition config.
        correction_mode, whole_episode_correction: from the episode's metadata.
        base_commands: ``t``, ``poses`` ``(p, 32, 7)``, ``pose_t`` ``(p, 32)`` if
            ``cfg.reference == "base_commands"``.
    """
    t = robot["t"]
    n = len(t)
    t_la = t - cfg.lookahead_s
    if cfg.reference == "pose_ref":
        T_ref = interpolate_poses(t, robot["pose_ref"], t_la)
    else:
        if base_commands is None:
            raise ValueError(f"episode {episode}: reference='base_commands' needs that stream")
        T_ref = base_reference(
            t_la, base_commands["t"], base_commands["poses"], base_commands["pose_t"]
        )
    T_meas = geometry.pose7_to_matrix(robot["pose_meas"])
    delta = geometry.matrix_to_pose9(geometry.relative(T_ref, T_meas))
    # An odd number of samples, so the average is exactly centred on each sample.
    size = int(round(cfg.wrench_window_s * _rate_hz(t))) // 2 * 2 + 1
    wrench = uniform_filter1d(robot["wrench_contact"], size=size, axis=0, mode="nearest")

    mask = (
        np.ones(n, dtype=bool)
        if whole_episode_correction
        else correction_mask(t, buttons["t"], buttons["state"])
    )
    starts, ends = _segments(mask)
    segment = np.full(n, -1, dtype=np.int32)
    for s_id, (a, b) in enumerate(zip(starts, ends, strict=True)):
        segment[a:b] = s_id
    # Onset neighbours per row, so samplers can weight "around / after the onset" by rows.
    rows = np.arange(n)
    k = np.searchsorted(starts, rows, side="right")
    with_starts = np.concatenate([starts, [-1]]).astype(np.int32)
    last_onset = np.where(k > 0, with_starts[k - 1], -1).astype(np.int32)
    next_onset = with_starts[np.minimum(k, len(starts))]

    warnings: list[TrackingWarning] = []
    checks = []
    pos_mm = delta[:, :3] * 1000.0
    for a, b in zip(starts, ends, strict=True):
        pre = (t >= t[a] - cfg.pre_window_s) & (t < t[a])
        if not np.any(pre):
            continue  # correction from the first sample: nothing to compare against
        err = float(np.max(np.linalg.norm(pos_mm[pre], axis=1)))
        # Median over the segment: the first Δt-ish of it still shows the pre-correction label
        # (the robot has not moved yet), and a mean would be diluted by it.
        corr = float(
            np.linalg.norm(np.median(pos_mm[a:b], axis=0) - np.median(pos_mm[pre], axis=0))
        )
        checks.append({"onset_t": float(t[a]), "tracking_error_mm": err, "correction_mm": corr})
        if err > corr:
            warnings.append(TrackingWarning(episode, float(t[a]), err, corr))

    contributes = correction_mode in cfg.modes
    if cfg.strategy == "zero-label":
        train = np.full(n, contributes)
        zero = train & ~mask
        delta[zero] = IDENTITY_POSE9
        wrench[zero] = 0.0
    else:
        train = mask & contributes
        zero = np.zeros(n, dtype=bool)
    arrays = {
        "t": t.copy(),
        "delta_pose9": delta,
        "wrench": wrench,
        "correction": mask.astype(np.int8),
        "segment": segment,
        "last_onset_row": last_onset,
        "next_onset_row": next_onset,
        "train": train.astype(np.int8),
        "zero_label": zero.astype(np.int8),
    }
    attrs = {
        "onset_rows": starts.tolist(),
        "onset_t": [float(t[a]) for a in starts],
        "end_rows": ends.tolist(),
        "tracking_checks": checks,
        "contributes": bool(contributes),
        "whole_episode_correction": bool(whole_episode_correction),
    }
    return EpisodeLabels(arrays, attrs, warnings)


def _lag_errors(
    t: np.ndarray, pose_ref: np.ndarray, pose_meas: np.ndarray, mask: np.ndarray, lags: np.ndarray
) -> tuple[np.ndarray, int]:
    """Summed position error ``|p_meas(t) - p_ref(t - lag)|`` [m] per lag over correction-free
    samples late enough for every lag, and the number of samples summed."""
    # A push shows in the measured pose up to one latency after the button is released, so
    # skip max-lag worth of samples after every correction too.
    after = np.convolve(mask.astype(float), np.ones(len(lags)))[: len(t)] > 0
    keep = ~after & (t - t[0] >= lags[-1])
    if not np.any(keep):
        return np.zeros(len(lags)), 0
    errs = np.empty(len(lags))
    for k, lag in enumerate(lags):
        p = np.stack([np.interp(t[keep] - lag, t, pose_ref[:, j]) for j in range(3)], axis=-1)
        errs[k] = float(np.sum(np.linalg.norm(pose_meas[keep, :3] - p, axis=1)))
    return errs, int(keep.sum())


def _lags(dt: float, max_s: float) -> np.ndarray:
    return np.arange(0.0, max_s + 0.5 * dt, dt)


def estimate_lookahead_s(
    t: np.ndarray,
    pose_ref: np.ndarray,
    pose_meas: np.ndarray,
    mask: np.ndarray,
    max_s: float = 0.3,
) -> tuple[float, float]:
    """The delay that best explains measured vs reference positions outside corrections.

    Scans lags ``0..max_s`` in steps of the sample period and returns ``(lag_s, mean error m)``
    minimising the mean position error ``|p_meas(t) - p_ref(t - lag)|`` over frames without a
    correction (a human push would otherwise count as tracking error).
    """
    lags = _lags(1.0 / _rate_hz(t), max_s)
    errs, count = _lag_errors(t, pose_ref, pose_meas, mask, lags)
    if count == 0:
        raise ValueError("no correction-free samples after max_s to estimate the latency from")
    best = int(np.argmin(errs))
    return float(lags[best]), float(errs[best] / count)


def estimate_store_lookahead_s(
    path: str | os.PathLike[str], max_s: float = 0.3, max_episodes: int = 50
) -> dict[str, Any]:
    """:func:`estimate_lookahead_s` pooled over (up to ``max_episodes``, evenly spread)
    episodes of a store. Returns ``{"lookahead_s", "error_mm", "episodes"}``."""
    from crdagger.data.store import EpisodeStore

    store = EpisodeStore.open(path)
    ids = store.episode_ids
    if not ids:
        raise ValueError(f"store {store.path} has no episodes to estimate the latency from")
    if len(ids) > max_episodes:
        ids = [ids[k] for k in np.linspace(0, len(ids) - 1, max_episodes).astype(int)]
    first = store.read(ids[0], "robot", "t")["t"]
    lags = _lags(1.0 / _rate_hz(first), max_s)
    total, count = np.zeros(len(lags)), 0
    for i in ids:
        r = store.read(i, "robot", ["t", "pose_meas", "pose_ref"])
        b = store.read(i, "buttons")
        _check_quaternions(i, r, None)
        mask = correction_mask(r["t"], b["t"], b["state"]) | bool(
            store.meta(i).whole_episode_correction
        )
        e, c = _lag_errors(r["t"], r["pose_ref"], r["pose_meas"], mask, lags)
        total += e
        count += c
    if count == 0:
        raise ValueError("no correction-free samples to estimate the latency from")
    best = int(np.argmin(total))
    return {
        "lookahead_s": float(lags[best]),
        "error_mm": float(total[best] / count * 1000.0),
        "episodes": len(ids),
    }


@dataclass
class DecomposeReport:
    """What a decomposition did (also stored in the label run's attributes)."""

    store: str
    run_id: str
    config: dict[str, Any]
    episodes: int = 0
    frames: int = 0
    train_frames: int = 0
    correction_frames: int = 0
    zero_label_frames: int = 0
    segments: int = 0
    whole_episode_episodes: int = 0
    warnings: list[TrackingWarning] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["warnings"] = [{**asdict(w), "message": str(w)} for w in self.warnings]
        return d


def _check_quaternions(
    i: int, robot: dict[str, np.ndarray], base: dict[str, np.ndarray] | None
) -> None:
    # A zero or garbled quaternion decodes fine but is no rotation: name where it is rather
    # than fail inside scipy with no episode.
    fields = [("robot", f, robot[f]) for f in ("pose_meas", "pose_ref")]
    if base is not None:
        fields.append(("base_commands", "poses", base["poses"]))
    for stream, f, x in fields:
        bad = bad_quaternion_row(x)
        if bad is not None:
            row, norm = bad
            raise EpisodeCorruptError(
                f"quaternion at row {row} has norm {norm:.3g}, not 1 (corrupt pose data); run "
                "`crdagger data validate` and drop or re-collect this episode",
                i,
                stream,
                f,
            )


def decompose_store(
    path: str | os.PathLike[str],
    cfg: DecomposeConfig,
    out: str | os.PathLike[str] | None = None,
    on_warning: Callable[[TrackingWarning], None] | None = None,
) -> DecomposeReport:
    """Compute labels for every episode of the store at ``path`` and publish them as one run.

    With ``out``, the episodes are first copied into a new derived store there and the labels go
    into it; the input is never modified. Otherwise the labels replace the store's current ones
    atomically (readers see the old run or the new run, never a mixture). Raises ``StoreError``
    (naming the episode) if an episode cannot be read; no labels are published then.
    """
    from crdagger.data.merge import merge_stores
    from crdagger.data.store import EpisodeStore

    if out is not None:
        store = merge_stores([path], out)
    else:
        store = EpisodeStore.open(path)
    report = DecomposeReport(store=str(store.path), run_id="", config=asdict(cfg))
    attrs = {
        "config": asdict(cfg),
        "crdagger_version": __version__,
        "created_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "source": str(Path(path)),
    }
    with store.writer() as w:
        run = w.begin_labels(attrs)
        try:
            for i in store:
                meta = store.meta(i)
                robot = store.read(i, "robot", ["t", "pose_meas", "pose_ref", "wrench_contact"])
                buttons = store.read(i, "buttons")
                base = store.read(i, "base_commands") if cfg.reference == "base_commands" else None
                _check_quaternions(i, robot, base)
                try:
                    labels = decompose_episode(
                        i,
                        robot,
                        buttons,
                        cfg,
                        correction_mode=meta.correction_mode,
                        whole_episode_correction=bool(meta.whole_episode_correction),
                        base_commands=base,
                    )
                except ValueError as e:
                    msg = str(e)
                    raise EpisodeCorruptError(msg.removeprefix(f"episode {i}: "), i) from None
                run.write(i, labels.arrays, labels.attrs)
                a = labels.arrays
                report.episodes += 1
                report.frames += len(a["t"])
                report.train_frames += int(a["train"].sum())
                report.correction_frames += int(a["correction"].sum())
                report.zero_label_frames += int(a["zero_label"].sum())
                report.segments += len(labels.attrs["onset_rows"])
                # Counted only where they train: the note below is about training coverage.
                report.whole_episode_episodes += int(
                    bool(meta.whole_episode_correction) and labels.attrs["contributes"]
                )
                for warning in labels.warnings:
                    report.warnings.append(warning)
                    if on_warning is not None:
                        on_warning(warning)
        except BaseException:
            run.discard()
            raise
        if cfg.strategy == "whole-episode" and report.whole_episode_episodes == 0:
            report.notes.append(
                "strategy whole-episode but no episode is marked whole_episode_correction: only "
                "button-held segments will train (nothing teaches the residual when not to act)"
            )
        summary = report.to_json()
        summary.pop("run_id")
        summary.pop("config")
        report.run_id = run.publish({"summary": summary})
    return report
