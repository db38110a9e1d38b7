"""Tracking error of a store: how far the measured TCP lags the reference, overall and in the
0.5 s before each correction, and which corrections the decomposition flagged as possibly
misread (the paper's *intention misinterpretation*: before an onset the robot is not pushed, so
any difference between measured and reference pose there is tracking error, and a label that
mixes it in can point the wrong way).

Error at each robot sample: ``|p_meas(t) − p_ref(t − Δt)|`` [mm], translation only, with
``Δt`` the look-ahead (0: the plain ``|pose_meas − pose_ref|``; the label run's look-ahead when
the store is decomposed, so the numbers match what the labels saw).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from crdagger.data.errors import MissingLabelsError
from crdagger.reports.common import InputError, Report, StoreLike, input_record, open_store, pyplot
from crdagger.reports.data_quality import correction_events

__all__ = ["position_error_mm", "tracking_error"]

_MATCH_S = 0.01  # a label check's onset is the first robot row at/after the button time


def position_error_mm(
    t: np.ndarray, pose_meas: np.ndarray, pose_ref: np.ndarray, lookahead_s: float = 0.0
) -> np.ndarray:
    """``|p_meas(t) − p_ref(t − lookahead_s)|`` [mm] per sample; the reference is linearly
    interpolated and held at its first value before the episode starts."""
    p_ref = pose_ref[:, :3]
    if lookahead_s:
        q = t - lookahead_s
        p_ref = np.stack([np.interp(q, t, p_ref[:, a]) for a in range(3)], axis=1)
    return np.linalg.norm(pose_meas[:, :3] - p_ref, axis=1) * 1000.0


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x**2))) if len(x) else float("nan")


def _max(x: np.ndarray) -> float:
    return float(np.max(x)) if len(x) else float("nan")


def tracking_error(
    store: StoreLike,
    *,
    pre_window_s: float = 0.5,
    lookahead_ms: float | None = None,
    bins: int = 40,
) -> Report:
    """Per-episode and per-correction tracking error of one store, plus the label run's verdict.

    Args:
        store: any episode store (all its episodes are used).
        pre_window_s: the window before each correction start (button down) [s].
        lookahead_ms: Δt [ms]; ``None``: the current label run's ``lookahead_ms`` if the store
            is decomposed, else 0.
        bins: histogram bins.

    Returns:
        A :class:`Report` with tables ``episodes`` (``max_mm``, ``rms_mm`` per episode),
        ``corrections`` (per correction start: ``pre_max_mm``, ``pre_rms_mm``; with labels also
        the decomposition's ``label_tracking_error_mm``, ``label_correction_mm`` and
        ``flagged`` = tracking error > correction, the rule of ``crdagger decompose``), and
        figure ``tracking-error`` (histograms; with labels a correction-vs-error scatter).
    """
    if not pre_window_s > 0:
        raise ValueError(f"pre_window_s must be > 0, got {pre_window_s}")
    s = open_store(store)
    if not len(s):
        raise InputError(f"store {s.path} has no episodes")
    labels = s.labels_info() if s.has_labels() else None
    if lookahead_ms is None:
        lookahead_ms = float(labels["config"]["lookahead_ms"]) if labels else 0.0
    la_s = lookahead_ms / 1000.0

    ep_rows, corr_rows = [], []
    all_err, pre_err = [], []
    for i in s.episode_ids:
        meta = s.meta(i)
        r = s.read(i, "robot", ["t", "pose_meas", "pose_ref"])
        b = s.read(i, "buttons")
        t = r["t"]
        err = position_error_mm(t, r["pose_meas"], r["pose_ref"], la_s)
        all_err.append(err)
        starts = correction_events(b["t"], b["state"])["start"]
        checks = []
        if labels is not None:
            try:
                checks = s.label_attrs(i).get("tracking_checks", [])
            except MissingLabelsError:
                checks = []  # appended after decomposition
        for te in starts:
            w = err[(t >= te - pre_window_s) & (t < te)]
            pre_err.append(w)
            row = {
                "episode": i,
                "correction_mode": meta.correction_mode,
                "onset_t_s": float(te),
                "pre_max_mm": _max(w),
                "pre_rms_mm": _rms(w),
            }
            if labels is not None:
                c = next((c for c in checks if abs(c["onset_t"] - te) <= _MATCH_S), None)
                row["label_tracking_error_mm"] = c["tracking_error_mm"] if c else float("nan")
                row["label_correction_mm"] = c["correction_mm"] if c else float("nan")
                row["flagged"] = bool(c and c["tracking_error_mm"] > c["correction_mm"])
            corr_rows.append(row)
        ep_rows.append(
            {
                "episode": i,
                "correction_mode": meta.correction_mode,
                "n_corrections": len(starts),
                "max_mm": _max(err),
                "rms_mm": _rms(err),
                "success": meta.success,
            }
        )
    episodes = pd.DataFrame(ep_rows)
    corr_cols = ["episode", "correction_mode", "onset_t_s", "pre_max_mm", "pre_rms_mm"]
    if labels is not None:
        corr_cols += ["label_tracking_error_mm", "label_correction_mm", "flagged"]
    corrections = pd.DataFrame(corr_rows, columns=corr_cols)
    all_e = np.concatenate(all_err)
    pre_e = np.concatenate(pre_err) if pre_err else np.zeros(0)
    summary: dict = {
        "store": str(s.path),
        "lookahead_ms": lookahead_ms,
        "pre_window_s": pre_window_s,
        "episodes": len(episodes),
        "corrections": len(corrections),
        "overall": {
            "max_mm": _max(all_e),
            "rms_mm": _rms(all_e),
            "p95_mm": float(np.percentile(all_e, 95)),
            "mean_episode_max_mm": float(episodes["max_mm"].mean()),
        },
        "pre_correction": {
            "max_mm": _max(pre_e),
            "rms_mm": _rms(pre_e),
            "p95_mm": float(np.percentile(pre_e, 95)) if len(pre_e) else float("nan"),
        },
        "labels": None,
    }
    if labels is not None:
        checked = corrections["label_correction_mm"].notna()
        summary["labels"] = {
            "created_utc": labels.get("created_utc"),
            "lookahead_ms": float(labels["config"]["lookahead_ms"]),
            "checked": int(checked.sum()),
            "flagged": int(corrections["flagged"].sum()),
            "flagged_corrections": [
                {"episode": int(r["episode"]), "onset_t_s": r["onset_t_s"]}
                for r in corrections[corrections["flagged"]].to_dict("records")
            ],
        }
    fig = _plot(all_e, pre_e, episodes, corrections, summary, bins)
    return Report(
        "tracking-error",
        summary,
        tables={"episodes": episodes, "corrections": corrections},
        figures={"tracking-error": fig},
        inputs=[input_record("store", s, s.episode_ids)],
    )


def _plot(all_e, pre_e, episodes, corrections, summary, bins):
    plt = pyplot()
    from matplotlib.ticker import MaxNLocator

    with_labels = summary["labels"] is not None
    fig, axes = plt.subplots(
        1,
        3 if with_labels else 2,
        figsize=(15 if with_labels else 11, 4.2),
        constrained_layout=True,
    )
    la = summary["lookahead_ms"]
    ax = axes[0]
    top = max(float(np.percentile(all_e, 99.5)), 1e-3)
    edges = np.linspace(0, top, bins + 1)
    ax.hist(
        np.clip(all_e, 0, top), edges, density=True, alpha=0.6, label=f"all samples ({len(all_e)})"
    )
    if len(pre_e):
        ax.hist(
            np.clip(pre_e, 0, top),
            edges,
            density=True,
            alpha=0.6,
            color="tab:orange",
            label=f"{summary['pre_window_s']:g} s before each correction ({len(pre_e)})",
        )
    ref = f"p_ref(t − {la:g} ms)" if la else "p_ref"
    ax.set(
        xlabel=f"tracking error |p_meas − {ref}| [mm]",
        ylabel="density",
        title=f"Per-sample tracking error (look-ahead {la:g} ms)",
    )
    ax.legend(fontsize=8)
    ax = axes[1]
    e_top = max(float(episodes["max_mm"].max()), 1e-3)
    e_edges = np.linspace(0, e_top * 1.02, min(bins, max(5, len(episodes))) + 1)
    ax.hist(episodes["max_mm"], e_edges, alpha=0.6, label="max per episode")
    ax.hist(episodes["rms_mm"], e_edges, alpha=0.6, label="RMS per episode")
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set(
        xlabel="tracking error [mm]",
        ylabel="episodes",
        title=f"Per-episode tracking error ({len(episodes)} episodes)",
    )
    ax.legend(fontsize=8)
    for a in axes[:2]:
        a.grid(alpha=0.3)
        a.title.set_fontsize(10)
    if with_labels:
        ax = axes[2]
        d = corrections[corrections["label_correction_mm"].notna()]
        flag = d["flagged"].astype(bool)
        ax.scatter(
            d.loc[~flag, "label_correction_mm"],
            d.loc[~flag, "label_tracking_error_mm"],
            s=18,
            label="ok",
        )
        ax.scatter(
            d.loc[flag, "label_correction_mm"],
            d.loc[flag, "label_tracking_error_mm"],
            s=24,
            color="tab:red",
            marker="x",
            label="possibly misread",
        )
        lim = (
            max(
                1e-3,
                float(np.nanmax(d[["label_correction_mm", "label_tracking_error_mm"]].to_numpy()))
                if len(d)
                else 1.0,
            )
            * 1.05
        )
        ax.plot([0, lim], [0, lim], "k--", lw=0.8, label="error = correction")
        ax.set(
            xlim=(0, lim),
            ylim=(0, lim),
            xlabel="correction magnitude (label shift) [mm]",
            ylabel="max tracking error before onset [mm]",
            title=f"{summary['labels']['flagged']} of {summary['labels']['checked']} corrections "
            "possibly misread (labels)",
        )
        ax.title.set_fontsize(10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"Tracking error: {summary['store']}", fontsize=10)
    return fig
