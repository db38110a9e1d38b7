"""The curves of the studies that vary one level: success against the number of correction
episodes (``correction-budget``) and the residual's gain against the base's success
(``base-quality``), with their findings as pure functions.

Built from an ablation's summary table (:func:`crdagger.reports.ablation_summary.summary_table`:
one row per arm pooled over seeds, with ``successes``, ``n`` and ``matched_base``), so a curve
can be redrawn from ``state.json`` without reopening a store. Rates carry Wilson 95% intervals;
a gain (arm minus its matched base) carries Newcombe's hybrid-score 95% interval, which treats
the two arms as independent samples: wider than the paired bootstrap of
``crdagger report ablation`` (the arms meet the same episodes), so a curve never claims more
than the pairing would.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

from crdagger.reports.common import pyplot
from crdagger.reports.stagewise import wilson_ci

__all__ = [
    "LEVEL_STUDIES",
    "budget_at_fraction",
    "gain_ci",
    "help_threshold",
    "level_curve",
    "paired_curve",
]

LEVEL_STUDIES = ("correction-budget", "base-quality")


def gain_ci(k1: int, n1: int, k0: int, n0: int) -> tuple[float, float]:
    """Newcombe's hybrid-score 95% interval of ``k1/n1 - k0/n0`` (from the two Wilson
    intervals; it stays inside [-1, 1] and behaves at 0% and 100%, where the normal
    approximation does not)."""
    p1, p0 = k1 / n1, k0 / n0
    l1, u1 = wilson_ci(k1, n1)
    l0, u0 = wilson_ci(k0, n0)
    d = p1 - p0
    return d - math.hypot(p1 - l1, u0 - p0), d + math.hypot(u1 - p1, p0 - l0)


def budget_at_fraction(
    budgets: Sequence[int], gains: Sequence[float], fraction: float = 0.8
) -> int | None:
    """The smallest budget whose gain reaches ``fraction`` of the largest gain on the curve
    (the point of diminishing returns: more corrections buy less than the rest of the gain).
    None when no budget gains anything (the largest gain is <= 0)."""
    if len(budgets) != len(gains):
        raise ValueError(f"one gain per budget: {len(budgets)} budgets, {len(gains)} gains")
    if not 0 < fraction <= 1:
        raise ValueError(f"fraction must be in (0, 1], got {fraction}")
    top = max(gains, default=0.0)
    if top <= 0:
        return None
    # a tiny tolerance: 0.8 * 0.3 is 0.24000000000000002, and a gain of 0.24 reaches it
    return min(b for b, g in zip(budgets, gains, strict=True) if g >= fraction * top - 1e-12)


def help_threshold(
    base_success: Sequence[float], gains: Sequence[float], min_gain: float = 0.0
) -> float | None:
    """The base success below which the residual stops helping: the success of the weakest
    base from which on the residual gains more than ``min_gain`` at every stronger base.

    Pass point gains (``min_gain=0``: any gain) or the gains' lower CI bounds (a gain shown to
    be real). It equals the weakest base's success when the residual helps at every base
    measured (then the true threshold is at most that), and is None when it does not help
    even at the strongest base."""
    if len(base_success) != len(gains):
        raise ValueError(f"one gain per base: {len(base_success)} bases, {len(gains)} gains")
    threshold = None
    for b, g in sorted(zip(base_success, gains, strict=True), reverse=True):
        if g <= min_gain:
            break
        threshold = b
    return threshold


def _row(summary: pd.DataFrame, arm: str) -> dict[str, Any] | None:
    rows = summary[summary["arm"] == arm].to_dict("records")
    return rows[0] if rows else None


def _level_key(study: str) -> str:
    """The column a study's levels go in: ``budget`` (correction episodes) or ``demos``."""
    if study not in LEVEL_STUDIES:
        raise ValueError(
            f"{study} has no level curve; studies with one: {', '.join(LEVEL_STUDIES)}"
        )
    return "budget" if study == "correction-budget" else "demos"


def level_curve(study: str, summary: pd.DataFrame, arms: dict[int, str], title: str = ""):
    """``(curve, findings, figure)`` of a correction-budget or base-quality summary;
    ``arms``: level (budget or demo count) -> the arm's name, in curve order.

    ``curve``: one row per level whose arm and matched base both finished: the level
    (``budget`` or ``demos``), ``successes``, ``n``, ``rate``, ``ci_low``, ``ci_high``,
    ``base_rate``, ``base_ci_low``, ``base_ci_high``, ``gain``, ``gain_ci_low``,
    ``gain_ci_high``. ``findings``: correction-budget: ``max_gain`` and
    ``budget_at_80pct_of_max_gain``; base-quality: ``helps_from_base_success`` (point gains)
    and ``shown_to_help_from_base_success`` (gains whose 95% interval excludes 0)."""
    key = _level_key(study)
    rows = []
    for level, name in arms.items():
        arm = _row(summary, name)
        base = _row(summary, arm["matched_base"]) if arm and arm["matched_base"] else None
        if arm is None or base is None:
            continue
        k, n, k0, n0 = int(arm["successes"]), int(arm["n"]), int(base["successes"]), int(base["n"])
        lo, hi = wilson_ci(k, n)
        blo, bhi = wilson_ci(k0, n0)
        glo, ghi = gain_ci(k, n, k0, n0)
        rows.append(
            {
                key: level,
                "successes": k,
                "n": n,
                "rate": k / n,
                "ci_low": lo,
                "ci_high": hi,
                "base_arm": arm["matched_base"],
                "base_successes": k0,
                "base_n": n0,
                "base_rate": k0 / n0,
                "base_ci_low": blo,
                "base_ci_high": bhi,
                "gain": k / n - k0 / n0,
                "gain_ci_low": glo,
                "gain_ci_high": ghi,
            }
        )
    curve = pd.DataFrame(rows, columns=None if rows else _EMPTY[key])
    fig = (_plot_budget if key == "budget" else _plot_base_quality)(curve, title)
    return curve, _findings(key, curve), fig


_EMPTY = {k: [k, "rate", "base_rate", "gain", "gain_ci_low"] for k in ("budget", "demos")}


def _findings(key: str, curve: pd.DataFrame) -> dict[str, Any]:
    if key == "budget":
        gains = list(curve["gain"])
        return {
            "max_gain": max(gains) if gains else None,
            "budget_at_80pct_of_max_gain": budget_at_fraction(list(curve[key]), gains),
        }
    b = list(curve["base_rate"])
    return {
        "helps_from_base_success": help_threshold(b, list(curve["gain"])),
        "shown_to_help_from_base_success": help_threshold(b, list(curve["gain_ci_low"])),
    }


def paired_curve(
    study: str, paired: pd.DataFrame, arms: dict[int, str]
) -> tuple[pd.DataFrame, dict[str, Any]]:
    """``(curve, findings)`` as :func:`level_curve`'s, from the ``paired`` table of
    :func:`crdagger.reports.ablation.paired_comparison`: each gain is the paired difference
    on the same rollouts with its bootstrap 95% interval (narrower than Newcombe's)."""
    key = _level_key(study)
    rows = []
    for level, name in arms.items():
        r = _row(paired, name)
        if r is None:
            continue
        rows.append(
            {
                key: level,
                "arm": name,
                "reference": r["reference"],
                "pairs": r["pairs"],
                "rate": r["rate"],
                "base_rate": r["reference_rate"],
                "gain": r["difference"],
                "gain_ci_low": r["ci_low"],
                "gain_ci_high": r["ci_high"],
            }
        )
    curve = pd.DataFrame(rows, columns=None if rows else _EMPTY[key])
    return curve, _findings(key, curve)


def _band(ax, x, lo, hi, **kw) -> None:
    ax.fill_between(x, lo, hi, alpha=0.2, lw=0, **kw)


def _plot_budget(curve: pd.DataFrame, title: str):
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4))
    if len(curve):
        x = curve["budget"].to_numpy()
        ax.plot(x, 100 * curve["rate"], "o-", color="tab:blue", label="compliant residual")
        _band(ax, x, 100 * curve["ci_low"], 100 * curve["ci_high"], color="tab:blue")
        ax.plot(x, 100 * curve["base_rate"], "s--", color="0.4", label="matched base")
        _band(ax, x, 100 * curve["base_ci_low"], 100 * curve["base_ci_high"], color="0.4")
        ax.set_xticks(x)
    ax.set_xlabel("correction episodes (first k of one store)")
    ax.set_ylabel("success [%] (Wilson 95% band)")
    ax.set_ylim(0, 100)
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title(title or "success against the correction budget", fontsize=10)
    fig.tight_layout()
    return fig


def _plot_base_quality(curve: pd.DataFrame, title: str):
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4))
    if len(curve):
        x, y = 100 * curve["base_rate"].to_numpy(), 100 * curve["gain"].to_numpy()
        xerr = [x - 100 * curve["base_ci_low"], 100 * curve["base_ci_high"] - x]
        yerr = [y - 100 * curve["gain_ci_low"], 100 * curve["gain_ci_high"] - y]
        ax.errorbar(x, y, xerr=np.abs(xerr), yerr=np.abs(yerr), fmt="o", capsize=3)
        for xi, yi, d in zip(x, y, curve["demos"], strict=True):
            ax.annotate(
                f"{d} demos", (xi, yi), xytext=(5, 5), textcoords="offset points", fontsize=8
            )
    ax.axhline(0, color="0.4", lw=1, ls="--")
    ax.axvspan(10, 20, color="tab:orange", alpha=0.1, label="paper's rule: start at 10-20%")
    ax.set_xlabel("base success [%] (Wilson 95%)")
    ax.set_ylabel("residual's gain [points] (Newcombe 95%)")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(title or "the residual's gain against the base's success", fontsize=10)
    fig.tight_layout()
    return fig
