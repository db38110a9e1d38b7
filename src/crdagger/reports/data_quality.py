"""Correction data quality: the paper's §5.4 Finding 3 figures, delta vs take-over corrections.

* :func:`velocity_smoothness` — TCP speed ``|v|`` within ±1.5 s of every correction start
  (button down) and end (button up), per correction mode (Fig. "On-Policy Delta enables smoother
  trajectories": take-over has larger speed right after control authority switches).
* :func:`distribution_shift` — time-normalised TCP trajectories per axis for the base demos and
  each correction mode, and the distance of each mode's trajectories to the demos' (Fig.
  "On-Policy Delta introduces less distribution shift").

Speeds are the translational part of ``robot/twist_meas`` (its norm does not depend on the frame);
positions are the translation of ``robot/pose_meas`` in the world frame.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import numpy as np
import pandas as pd
from scipy.stats import wasserstein_distance

from crdagger.data.store import EpisodeStore
from crdagger.reports.common import (
    MODE_LABELS,
    InputError,
    Report,
    StoresArg,
    episodes_of_mode,
    inputs_of,
    open_stores,
    pyplot,
)

__all__ = [
    "MODE_COLORS",
    "correction_events",
    "distribution_shift",
    "normalised_trajectory",
    "speed_windows",
    "velocity_smoothness",
    "wasserstein_per_time",
]

MODE_COLORS = {"expert": "0.35", "delta": "tab:blue", "takeover": "tab:red"}
AXES = ("x", "y", "z")
EVENTS = ("start", "end")
_EVENT_TITLES = {
    "start": "relative to correction start (button down: human takes control)",
    "end": "relative to correction end (button up: policy takes control back)",
}


# ---------------------------------------------------------------------------------- helpers


def correction_events(button_t: np.ndarray, button_state: np.ndarray) -> dict[str, np.ndarray]:
    """Times [s] of correction starts (0 -> 1) and ends (1 -> 0) from the ``buttons`` stream.

    The button starts up; repeated states (a second "down" while held) are not new events.
    """
    state = np.asarray(button_state).astype(int) != 0
    prev = np.concatenate([[False], state[:-1]])
    t = np.asarray(button_t, dtype=float)
    return {"start": t[state & ~prev], "end": t[~state & prev]}


def speed_windows(
    t: np.ndarray, speed: np.ndarray, event_t: np.ndarray, rel_t: np.ndarray
) -> np.ndarray:
    """``speed`` sampled at ``event + rel_t`` for every event: ``(len(event_t), len(rel_t))``,
    linearly interpolated, NaN where the episode has no samples (windows cut by its ends)."""
    out = np.empty((len(event_t), len(rel_t)))
    for k, te in enumerate(event_t):
        out[k] = np.interp(te + rel_t, t, speed, left=np.nan, right=np.nan)
    return out


def _stats(traces: np.ndarray, rel_t: np.ndarray, post_s: float) -> dict[str, float]:
    post = (rel_t >= 0) & (rel_t <= post_s)
    pre = (rel_t < 0) & (rel_t >= -post_s)
    p, q = traces[:, post], traces[:, pre]
    nan = float("nan")
    any_post, any_pre, any_all = (np.isfinite(a).any() for a in (p, q, traces))
    return {
        "mean_post_m_s": float(np.nanmean(p)) if any_post else nan,
        "p95_post_m_s": float(np.nanpercentile(p, 95)) if any_post else nan,
        "std_post_m_s": float(np.nanstd(p)) if any_post else nan,
        "mean_pre_m_s": float(np.nanmean(q)) if any_pre else nan,
        "peak_m_s": float(np.nanmax(traces)) if any_all else nan,
    }


def _label(mode: str) -> str:
    return MODE_LABELS.get(mode, mode)


# ---------------------------------------------------------------------- velocity smoothness


def velocity_smoothness(
    delta: StoresArg | None,
    takeover: StoresArg | None,
    *,
    window_s: float = 1.5,
    post_s: float = 0.5,
    dt_s: float = 0.002,
) -> Report:
    """TCP speed around correction starts and ends, on-policy delta vs take-over.

    Args:
        delta: store(s) whose ``correction_mode == "delta"`` episodes are used (``None``: skip).
        takeover: store(s) whose ``"takeover"`` episodes are used (``None``: skip).
        window_s: half-width of the window around each event [s] (the paper's 1.5 s).
        post_s: the "right after the switch" window ``[0, post_s]`` of the summary [s]; the
            ``mean_pre`` column uses ``[-post_s, 0)``.
        dt_s: step of the common relative-time grid traces are interpolated onto [s].

    Returns:
        A :class:`Report` with tables ``summary`` (per mode × event ``start``/``end``/``all``:
        ``n_events``, ``n_episodes``, ``mean_post_m_s``, ``p95_post_m_s``, ``std_post_m_s``,
        ``mean_pre_m_s``, ``peak_m_s``; speeds pooled over the events' samples in the window),
        ``events`` (one row per event), ``traces`` (mean/std per relative time) and figure
        ``velocity-smoothness``.
    """
    if not window_s > 0 or not 0 < post_s <= window_s or not 0 < dt_s < window_s:
        raise ValueError(
            f"need window_s > 0, 0 < post_s <= window_s and 0 < dt_s < window_s; got "
            f"window_s={window_s}, post_s={post_s}, dt_s={dt_s}"
        )
    sources = {m: s for m, s in (("delta", delta), ("takeover", takeover)) if s is not None}
    if not sources:
        raise ValueError("give delta and/or take-over correction stores")
    n_half = int(round(window_s / dt_s))
    rel_t = np.arange(-n_half, n_half + 1) * dt_s

    traces: dict[str, dict[str, np.ndarray]] = {}
    event_rows, summary_rows, inputs = [], [], []
    for mode, stores in sources.items():
        pairs = episodes_of_mode(open_stores(stores), mode, f"{_label(mode)} corrections")
        inputs += inputs_of(mode, pairs)
        per_event: dict[str, list[np.ndarray]] = {e: [] for e in EVENTS}
        episodes_with: dict[str, set] = {e: set() for e in EVENTS}
        for store, i in pairs:
            robot = store.read(i, "robot", ["t", "twist_meas"])
            buttons = store.read(i, "buttons")
            speed = np.linalg.norm(robot["twist_meas"][:, :3], axis=1)
            for kind, times in correction_events(buttons["t"], buttons["state"]).items():
                if not len(times):
                    continue
                w = speed_windows(robot["t"], speed, times, rel_t)
                per_event[kind].append(w)
                episodes_with[kind].add((str(store.path), i))
                for te, row in zip(times, w, strict=True):
                    event_rows.append(
                        {
                            "mode": mode,
                            "store": str(store.path),
                            "episode": i,
                            "event": kind,
                            "t_s": float(te),
                            **_stats(row[None], rel_t, post_s),
                        }
                    )
        if not any(per_event.values()):
            raise InputError(
                f"the {_label(mode)} episodes ({len(pairs)}) hold no correction (no button "
                "press in their buttons stream)"
            )
        traces[mode] = {
            k: np.concatenate(v) if v else np.empty((0, len(rel_t))) for k, v in per_event.items()
        }
        traces[mode]["all"] = np.concatenate([traces[mode][e] for e in EVENTS])
        for kind in (*EVENTS, "all"):
            tr = traces[mode][kind]
            eps = (
                episodes_with["start"] | episodes_with["end"]
                if kind == "all"
                else episodes_with[kind]
            )
            summary_rows.append(
                {
                    "mode": mode,
                    "event": kind,
                    "n_events": len(tr),
                    "n_episodes": len(eps),
                    **_stats(tr, rel_t, post_s),
                }
            )

    summary = pd.DataFrame(summary_rows)
    trace_rows = []
    for mode, by_kind in traces.items():
        for kind in EVENTS:
            tr = by_kind[kind]
            if not len(tr):
                continue
            with warnings.catch_warnings():  # relative times no event reaches: NaN, not noise
                warnings.simplefilter("ignore", RuntimeWarning)
                mean, std = np.nanmean(tr, axis=0), np.nanstd(tr, axis=0)
            n = np.isfinite(tr).sum(axis=0)
            trace_rows.append(
                pd.DataFrame(
                    {
                        "mode": mode,
                        "event": kind,
                        "rel_t_s": rel_t,
                        "mean_m_s": mean,
                        "std_m_s": std,
                        "n_events": n,
                    }
                )
            )
    trace_df = pd.concat(trace_rows, ignore_index=True)
    fig = _plot_velocity(trace_df, summary, window_s, post_s)

    modes_json = {
        m: {
            r["event"]: {k: v for k, v in r.items() if k not in ("mode", "event")}
            for r in summary[summary["mode"] == m].to_dict("records")
        }
        for m in traces
    }
    out = {"window_s": window_s, "post_s": post_s, "modes": modes_json}
    if len(traces) == 2:
        # The paper's finding in one number per event: > 1 means take-over moves faster
        # right after the switch than on-policy delta does.
        out["ratio_mean_post_takeover_to_delta"] = {
            e: modes_json["takeover"][e]["mean_post_m_s"] / modes_json["delta"][e]["mean_post_m_s"]
            if modes_json["delta"][e]["mean_post_m_s"]
            else float("nan")
            for e in (*EVENTS, "all")
        }
    return Report(
        name="velocity-smoothness",
        summary=out,
        tables={"summary": summary, "events": pd.DataFrame(event_rows), "traces": trace_df},
        figures={"velocity-smoothness": fig},
        inputs=inputs,
    )


def _plot_velocity(trace_df: pd.DataFrame, summary: pd.DataFrame, window_s: float, post_s: float):
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.4), sharey=True, constrained_layout=True)
    for ax, kind in zip(axes, EVENTS, strict=True):
        ax.axvspan(0, post_s, color="0.92", zorder=0, label=f"0–{post_s:g} s after the switch")
        ax.axvline(0, color="k", lw=0.8, ls="--")
        for mode in trace_df["mode"].unique():
            d = trace_df[(trace_df["mode"] == mode) & (trace_df["event"] == kind)]
            if d.empty:
                continue
            s = summary[(summary["mode"] == mode) & (summary["event"] == kind)].iloc[0]
            c = MODE_COLORS.get(mode)
            x, m, sd = d["rel_t_s"].to_numpy(), d["mean_m_s"].to_numpy(), d["std_m_s"].to_numpy()
            ax.fill_between(x, np.maximum(m - sd, 0), m + sd, color=c, alpha=0.2, lw=0)
            ax.plot(
                x,
                m,
                color=c,
                lw=1.8,
                label=f"{_label(mode)}: mean ± std, {s['n_events']} events / "
                f"{s['n_episodes']} episodes (post mean {s['mean_post_m_s']:.3f} m/s)",
            )
        ax.set(
            xlim=(-window_s, window_s),
            xlabel=f"time {'since correction start' if kind == 'start' else 'since correction end'} [s]",
            title=_EVENT_TITLES[kind],
        )
        ax.title.set_fontsize(10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7.5, loc="upper left")
    axes[0].set_ylabel("TCP speed |v| [m/s]")
    axes[0].set_ylim(bottom=0)
    fig.suptitle(
        f"Robot TCP speed within ±{window_s:g} s of correction starts/ends: on-policy delta vs "
        "take-over (lower and steadier = smoother)",
        fontsize=11,
    )
    return fig


# ---------------------------------------------------------------------- distribution shift


def normalised_trajectory(t: np.ndarray, pos: np.ndarray, n_points: int) -> np.ndarray:
    """Positions ``(n, 3)`` at times ``t`` stretched onto ``n_points`` equally spaced times of
    ``[0, 1]`` (0 = first sample, 1 = last): ``(n_points, 3)``, linear interpolation."""
    t = np.asarray(t, dtype=float)
    if len(t) < 2 or t[-1] <= t[0]:
        raise ValueError("a trajectory needs at least two samples spanning a positive duration")
    s = (t - t[0]) / (t[-1] - t[0])
    grid = np.linspace(0.0, 1.0, n_points)
    return np.stack([np.interp(grid, s, pos[:, a]) for a in range(pos.shape[1])], axis=1)


def wasserstein_per_time(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-time, per-axis 1-D Wasserstein-1 distance between two sets of normalised trajectories
    ``a (Na, T, D)`` and ``b (Nb, T, D)``: ``(T, D)``, in their units (``scipy.stats.
    wasserstein_distance`` between the Na and Nb positions at each time and axis)."""
    _, n_t, n_d = a.shape
    out = np.empty((n_t, n_d))
    for k in range(n_t):
        for d in range(n_d):
            out[k, d] = wasserstein_distance(a[:, k, d], b[:, k, d])
    return out


def _trajectories(pairs: Sequence[tuple[EpisodeStore, int]], n_points: int) -> np.ndarray:
    trajs = []
    for store, i in pairs:
        r = store.read(i, "robot", ["t", "pose_meas"])
        trajs.append(normalised_trajectory(r["t"], r["pose_meas"][:, :3], n_points))
    return np.stack(trajs)


def distribution_shift(
    demos: StoresArg,
    delta: StoresArg | None,
    takeover: StoresArg | None,
    *,
    n_points: int = 101,
    demo_modes: Sequence[str] = ("expert",),
) -> Report:
    """Time-normalised TCP trajectories of base demos vs correction episodes, and their distance.

    Every episode's whole trajectory is stretched to normalised time ``s ∈ [0, 1]`` (the paper's
    figure). The distance of a mode to the demos, per axis, is the mean over ``s`` of the 1-D
    Wasserstein-1 distance between the mode's episodes' positions at ``s`` and the demos'
    (:func:`wasserstein_per_time`, ``scipy.stats.wasserstein_distance``), in mm; ``all`` is the
    mean over x, y, z. It is 0 when the sets are identical and grows with the shift.

    Args:
        demos: store(s) of the base policy's training demos (episodes of ``demo_modes``).
        delta, takeover: correction stores (their ``delta`` / ``takeover`` episodes; ``None``:
            skip that mode; at least one is needed).
        n_points: samples of normalised time.

    Returns:
        A :class:`Report` with tables ``distance`` (mode, axis, ``w1_mean_mm``, ``w1_max_mm``,
        episode counts), ``w1_per_time`` and ``trajectories`` (mean/percentile bands per source,
        axis and ``s``) and figure ``distribution-shift``.
    """
    if n_points < 2:
        raise ValueError(f"n_points must be >= 2, got {n_points}")
    corr = {m: s for m, s in (("delta", delta), ("takeover", takeover)) if s is not None}
    if not corr:
        raise ValueError("give delta and/or take-over correction stores")
    demo_pairs = episodes_of_mode(open_stores(demos), tuple(demo_modes), "base demos")
    trajs = {"expert": _trajectories(demo_pairs, n_points)}
    inputs = inputs_of("demos", demo_pairs)
    for mode, stores in corr.items():
        pairs = episodes_of_mode(open_stores(stores), mode, f"{_label(mode)} corrections")
        inputs += inputs_of(mode, pairs)
        trajs[mode] = _trajectories(pairs, n_points)

    s = np.linspace(0.0, 1.0, n_points)
    dist_rows, per_time_rows = [], []
    for mode in corr:
        w = wasserstein_per_time(trajs[mode], trajs["expert"]) * 1000.0
        for a, ax in enumerate(AXES):
            dist_rows.append(
                {
                    "mode": mode,
                    "axis": ax,
                    "w1_mean_mm": float(w[:, a].mean()),
                    "w1_max_mm": float(w[:, a].max()),
                    "n_episodes": len(trajs[mode]),
                    "n_demo_episodes": len(trajs["expert"]),
                }
            )
            per_time_rows.append(pd.DataFrame({"mode": mode, "axis": ax, "s": s, "w1_mm": w[:, a]}))
        dist_rows.append(
            {
                "mode": mode,
                "axis": "all",
                "w1_mean_mm": float(w.mean()),
                "w1_max_mm": float(w.max()),
                "n_episodes": len(trajs[mode]),
                "n_demo_episodes": len(trajs["expert"]),
            }
        )
    distance = pd.DataFrame(dist_rows)

    band_rows = []
    for src, tr in trajs.items():
        for a, ax in enumerate(AXES):
            x = tr[:, :, a]
            band_rows.append(
                pd.DataFrame(
                    {
                        "source": src,
                        "axis": ax,
                        "s": s,
                        "mean_m": x.mean(0),
                        "std_m": x.std(0),
                        "p10_m": np.percentile(x, 10, axis=0),
                        "p90_m": np.percentile(x, 90, axis=0),
                        "n_episodes": len(tr),
                    }
                )
            )
    fig = _plot_shift(trajs, distance, s)
    summary = {
        "distance": "mean over normalised time of the per-time 1-D Wasserstein-1 distance to the "
        "demos' positions (scipy.stats.wasserstein_distance), per axis, mm",
        "n_points": n_points,
        "n_demo_episodes": len(trajs["expert"]),
        "modes": {
            m: {
                "n_episodes": len(trajs[m]),
                **{
                    f"w1_{r['axis']}_mm": r["w1_mean_mm"]
                    for r in distance[distance["mode"] == m].to_dict("records")
                },
            }
            for m in corr
        },
    }
    return Report(
        name="distribution-shift",
        summary=summary,
        tables={
            "distance": distance,
            "w1_per_time": pd.concat(per_time_rows, ignore_index=True),
            "trajectories": pd.concat(band_rows, ignore_index=True),
        },
        figures={"distribution-shift": fig},
        inputs=inputs,
    )


def _plot_shift(trajs: dict[str, np.ndarray], distance: pd.DataFrame, s: np.ndarray):
    plt = pyplot()
    sources = list(trajs)
    fig, axes = plt.subplots(
        len(sources),
        3,
        figsize=(13, 2.9 * len(sources) + 0.6),
        sharex=True,
        squeeze=False,
        constrained_layout=True,
    )
    allp = np.concatenate(list(trajs.values()))  # (N, T, 3)
    lo, hi = allp.min(axis=(0, 1)), allp.max(axis=(0, 1))
    # One vertical span for all three axes (as in the paper), so motion sizes compare.
    span = max(float((hi - lo).max()) * 1.1, 1e-3)
    mid = (lo + hi) / 2
    demo = trajs["expert"]
    for r, src in enumerate(sources):
        tr = trajs[src]
        c = MODE_COLORS.get(src, "tab:green")
        alpha = float(np.clip(8.0 / len(tr), 0.08, 0.6))
        for a, name in enumerate(AXES):
            ax = axes[r, a]
            if src != "expert":
                ax.fill_between(
                    s,
                    np.percentile(demo[:, :, a], 10, 0),
                    np.percentile(demo[:, :, a], 90, 0),
                    color="0.6",
                    alpha=0.35,
                    lw=0,
                    label="base demos 10–90%",
                )
            ax.plot(s, tr[:, :, a].T, color=c, lw=0.8, alpha=alpha)
            ax.plot(s, np.median(tr[:, :, a], 0), color=c, lw=2, label=f"{_label(src)} median")
            ax.set_ylim(mid[a] - span / 2, mid[a] + span / 2)
            title = f"{_label(src)} ({len(tr)} episodes): {name}"
            if src != "expert":
                w = distance[(distance["mode"] == src) & (distance["axis"] == name)]
                title += f" — W1 to demos {w['w1_mean_mm'].iloc[0]:.1f} mm"
            ax.set_title(title, fontsize=9)
            ax.grid(alpha=0.3)
            if a == 0:
                ax.set_ylabel("TCP position [m] (world)")
            if r == len(sources) - 1:
                ax.set_xlabel(f"normalised time (0 = start, 1 = end); {name} axis")
            if a == 2:
                ax.legend(fontsize=7, loc="best")
    fig.suptitle(
        "Time-normalised TCP trajectories: base demos vs correction episodes\n"
        f"(same vertical range {span:.2f} m on every axis; W1 = mean over normalised time of the "
        "per-time Wasserstein-1 distance to the demos' positions)",
        fontsize=10,
    )
    return fig
