"""Stage-wise success: cumulative stages, Wilson intervals against scipy and the closed form."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from _report_data import eval_episode, write_store
from scipy.stats import binomtest

from crdagger.reports.common import InputError
from crdagger.reports.stagewise import stagewise_success, stagewise_table, wilson_ci

STAGES = ("aligned", "started", "seated")


def _eps(policy, rows, task="gear-insert"):
    return [eval_episode(policy, dict(zip(STAGES, map(bool, r), strict=True)), task) for r in rows]


@pytest.mark.parametrize(("k", "n"), [(0, 5), (3, 4), (7, 20), (20, 20), (1, 1)])
def test_wilson_ci_matches_scipy_and_the_closed_form(k, n):
    lo, hi = wilson_ci(k, n)
    ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    assert (lo, hi) == pytest.approx((ci.low, ci.high))
    z, p = 1.959963984540054, k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    assert (lo, hi) == pytest.approx((max(0.0, centre - half), min(1.0, centre + half)), abs=1e-12)
    assert wilson_ci(k, n, 0.8)[1] - wilson_ci(k, n, 0.8)[0] < hi - lo or k in (0, n)


def test_wilson_ci_of_nothing_is_nan():
    assert all(math.isnan(x) for x in wilson_ci(0, 0))


def test_stages_count_only_when_every_earlier_stage_was_reached():
    # The second episode "reached" seated without starting: not counted up to seated.
    eps = _eps("p", [(1, 1, 1), (1, 0, 1), (0, 0, 0), (1, 1, 0)])
    t = stagewise_table([("p", e.meta) for e in eps]).set_index("stage")
    assert list(t.index) == list(STAGES)
    assert list(t["successes"]) == [3, 2, 1]
    assert list(t["stage_index"]) == [1, 2, 3]
    assert (t["n"] == 4).all()
    np.testing.assert_allclose(t["rate"], [0.75, 0.5, 0.25])
    lo, hi = wilson_ci(2, 4)
    assert (t.loc["started", "ci_low"], t.loc["started", "ci_high"]) == pytest.approx((lo, hi))


def test_stagewise_report_labels_pooling_and_latest_per_method(tmp_path):
    old = write_store(tmp_path / "old.zarr", _eps("base", [(0, 0, 0)] * 4))
    new = write_store(
        tmp_path / "new.zarr",
        _eps("base", [(1, 1, 1), (1, 1, 0)]) + _eps("compliant-residual", [(1, 1, 1)] * 3),
    )
    rep = stagewise_success([old, new], latest_per_method=True)
    t = rep.tables["stagewise"]
    base = t[t["method"] == "base"].set_index("stage")
    assert base.loc["seated", "n"] == 2 and base.loc["seated", "successes"] == 1  # old superseded
    res = rep.summary["tasks"]["gear-insert"]["compliant-residual"]
    assert res["n"] == 3 and res["stages"]["seated"]["rate"] == 1.0
    assert res["stages"]["seated"]["ci"] == pytest.approx(list(wilson_ci(3, 3)))
    assert rep.summary["interval"] == "Wilson"
    assert len(rep.inputs) == 1  # nothing was read from the superseded store
    rep.close()

    pooled = stagewise_success([old, new]).tables["stagewise"]
    assert pooled[(pooled["method"] == "base")]["n"].iloc[0] == 6
    labelled = stagewise_success([old, new], ["before", None]).tables["stagewise"]
    assert list(dict.fromkeys(labelled["method"])) == ["before", "base", "compliant-residual"]
    with pytest.raises(ValueError, match="3 labels for 2 stores"):
        stagewise_success([old, new], ["a", "b", "c"])


def test_stagewise_one_figure_row_per_task(tmp_path):
    a = write_store(tmp_path / "a.zarr", _eps("base", [(1, 0, 0)]))
    b = write_store(tmp_path / "b.zarr", _eps("base", [(1, 1, 0)], task="book-flip"), "book-flip")
    rep = stagewise_success([a, b])
    assert list(rep.summary["tasks"]) == ["gear-insert", "book-flip"]
    fig = rep.figures["stagewise"]
    assert len(fig.axes) == 2
    assert "Wilson 95% CI" in fig.axes[0].get_title()
    rep.close()


def test_stagewise_bad_inputs(tmp_path):
    empty = write_store(tmp_path / "empty.zarr", [])
    with pytest.raises(InputError, match="no evaluation episodes"):
        stagewise_success(empty)
    ep = eval_episode("p", {"a": True})
    ep.meta = dataclasses.replace(ep.meta, stage_results={})
    nostage = write_store(tmp_path / "ns.zarr", [ep])
    with pytest.raises(InputError, match="no stage results"):
        stagewise_success(nostage)
