"""The level studies' findings as pure functions on hand-made curves: the correction budget
at which the gain reaches 80% of its maximum, and the base success below which the residual
stops helping; the curve tables from an ablation summary."""

from __future__ import annotations

import math

import pandas as pd
import pytest

from crdagger.reports.ablation_curves import (
    budget_at_fraction,
    help_threshold,
    level_curve,
)


def test_budget_at_80_percent_of_the_largest_gain():
    budgets = [10, 20, 30, 50, 100]
    gains = [0.05, 0.15, 0.25, 0.30, 0.28]  # max 0.30 at 50; 80% of it = 0.24, first at 30
    assert budget_at_fraction(budgets, gains) == 30
    assert budget_at_fraction(budgets, gains, fraction=1.0) == 50
    assert budget_at_fraction(budgets, gains, fraction=0.1) == 10
    # the budgets need not come sorted; exactly at the fraction counts as reached
    assert budget_at_fraction([50, 10, 20], [0.4, 0.2, 0.32]) == 20
    # nothing to reach when no budget gains
    assert budget_at_fraction(budgets, [0.0, -0.1, 0.0, -0.05, 0.0]) is None
    with pytest.raises(ValueError, match="one gain per budget"):
        budget_at_fraction([10, 20], [0.1])
    with pytest.raises(ValueError, match="fraction"):
        budget_at_fraction([10], [0.1], fraction=0.0)


def test_base_success_below_which_the_residual_stops_helping():
    base = [0.05, 0.15, 0.35, 0.65]
    # helps from 15% on: below 15% it stops helping
    assert help_threshold(base, [-0.02, 0.10, 0.20, 0.15]) == 0.15
    # a dip at a stronger base moves the threshold above it
    assert help_threshold(base, [0.05, 0.10, -0.01, 0.15]) == 0.65
    # helps at every base measured: the weakest base's success (the threshold is at most that)
    assert help_threshold(base, [0.01, 0.10, 0.20, 0.15]) == 0.05
    # helps nowhere, not even at the strongest
    assert help_threshold(base, [0.1, 0.1, 0.1, 0.0]) is None
    # order-free, and a minimum gain (e.g. a CI's lower bound against 0, or 5 points)
    assert help_threshold([0.65, 0.05, 0.35], [0.15, 0.02, 0.04], min_gain=0.05) == 0.65


def _summary(rows):
    return pd.DataFrame(rows)


def test_budget_curve_pairs_each_budget_with_its_base_and_gives_wilson_bands():
    s = _summary(
        [
            {"arm": "base", "successes": 2, "n": 10, "matched_base": None},
            {"arm": "1-episodes", "successes": 3, "n": 10, "matched_base": "base"},
            {"arm": "2-episodes", "successes": 6, "n": 10, "matched_base": "base"},
        ]
    )
    curve, findings, fig = level_curve("correction-budget", s, {1: "1-episodes", 2: "2-episodes"})
    assert list(curve["budget"]) == [1, 2]
    assert list(curve["rate"]) == [0.3, 0.6] and list(curve["base_rate"]) == [0.2, 0.2]
    assert curve["gain"].round(9).tolist() == [0.1, 0.4]
    for _, r in curve.iterrows():
        assert r["ci_low"] <= r["rate"] <= r["ci_high"]
        assert r["gain_ci_low"] <= r["gain"] <= r["gain_ci_high"]
    assert findings["budget_at_80pct_of_max_gain"] == 2
    assert findings["max_gain"] == pytest.approx(0.4)
    assert fig is not None


ARMS = {1: "demos-1", 2: "demos-2"}


def test_base_quality_curve_reads_each_levels_own_base():
    s = _summary(
        [
            {"arm": "base-demos-1", "successes": 0, "n": 10, "matched_base": None},
            {"arm": "base-demos-2", "successes": 4, "n": 10, "matched_base": None},
            {"arm": "demos-1", "successes": 0, "n": 10, "matched_base": "base-demos-1"},
            {"arm": "demos-2", "successes": 7, "n": 10, "matched_base": "base-demos-2"},
        ]
    )
    curve, findings, _ = level_curve("base-quality", s, ARMS)
    assert list(curve["demos"]) == [1, 2]
    assert list(curve["base_rate"]) == [0.0, 0.4] and list(curve["rate"]) == [0.0, 0.7]
    assert findings["helps_from_base_success"] == 0.4
    # a level not finished yet is left out, not an error
    curve, findings, _ = level_curve("base-quality", s[s["arm"] != "demos-2"], ARMS)
    assert list(curve["demos"]) == [1] and findings["helps_from_base_success"] is None
    assert math.isnan(curve["gain"].iloc[0]) is False


def test_the_paired_curve_reads_the_paired_differences_and_their_bootstrap_intervals():
    from crdagger.reports.ablation_curves import paired_curve

    paired = pd.DataFrame(
        [
            {
                "arm": "demos-1",
                "reference": "base-demos-1",
                "pairs": 10,
                "rate": 0.1,
                "reference_rate": 0.1,
                "difference": 0.0,
                "ci_low": -0.1,
                "ci_high": 0.1,
            },
            {
                "arm": "demos-2",
                "reference": "base-demos-2",
                "pairs": 10,
                "rate": 0.7,
                "reference_rate": 0.3,
                "difference": 0.4,
                "ci_low": 0.1,
                "ci_high": 0.6,
            },
        ]
    )
    curve, findings = paired_curve(
        "base-quality", paired, {1: "demos-1", 2: "demos-2", 3: "demos-3"}
    )
    assert list(curve["demos"]) == [1, 2]  # a level without a row is left out
    assert list(curve["gain_ci_low"]) == [-0.1, 0.1] and list(curve["base_rate"]) == [0.1, 0.3]
    assert findings == {"helps_from_base_success": 0.3, "shown_to_help_from_base_success": 0.3}
    paired["arm"] = ["1-episodes", "2-episodes"]
    curve, findings = paired_curve("correction-budget", paired, {1: "1-episodes", 2: "2-episodes"})
    assert findings == {"max_gain": 0.4, "budget_at_80pct_of_max_gain": 2}
