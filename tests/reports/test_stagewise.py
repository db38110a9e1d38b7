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


def test_wilson_ci_always_holds_the_rate():
    # k = 0 of 10 gave a lower bound of 2.8e-17 > 0 = p: a negative error bar, and the
    # README's `crdagger pipeline --quick` died in its report step.
    for n in range(1, 60):
        for k in range(n + 1):
            lo, hi = wilson_ci(k, n)
            assert lo <= k / n <= hi, (k, n, lo, hi)
        assert wilson_ci(0, n)[0] == 0.0 and wilson_ci(n, n)[1] == 1.0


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


BASE = "base-20261214T230743435820Z"
RESIDUAL = f"{BASE}+compliant-residual-20261214T231502123456Z"
NO_FORCE = f"{BASE}+residual-20261214T232000000000Z"
GEAR = ("aligned_over_axis", "started_on_axis", "fully_seated")


def _gear(policy, rows):
    return [eval_episode(policy, dict(zip(GEAR, map(bool, r), strict=True))) for r in rows]


def test_arms_are_named_by_method_and_the_models_are_in_the_csv(tmp_path):
    store = write_store(
        tmp_path / "e.zarr",
        _gear(BASE, [(1, 0, 0)]) + _gear(RESIDUAL, [(1, 1, 1)]) + _gear(NO_FORCE, [(1, 1, 0)]),
    )
    rep = stagewise_success(store)
    t = rep.tables["stagewise"]
    methods = ["base", "base + compliant residual", "base + residual (no force)"]
    assert list(dict.fromkeys(t["method"])) == methods
    assert dict(zip(t["method"], t["policy"], strict=True)) == dict(
        zip(methods, [BASE, RESIDUAL, NO_FORCE], strict=True)
    )
    csv = rep.save(tmp_path / "out")["stagewise.csv"].read_text()
    assert RESIDUAL in csv and "base + compliant residual" in csv
    legend = [x.get_text() for x in rep.figures["stagewise"].axes[0].get_legend().get_texts()]
    assert legend == [f"{m} (n=1)" for m in methods]
    assert set(rep.summary["tasks"]["gear-insert"]) == set(methods)
    assert rep.summary["tasks"]["gear-insert"]["base"]["policy"] == BASE
    rep.close()


def test_two_models_of_one_method_keep_their_own_names(tmp_path):
    # pooled from two stores: two different bases are two arms, not one "base"
    other = "base-20261215T000000000000Z"
    a = write_store(tmp_path / "a.zarr", _gear(BASE, [(1, 0, 0)]))
    b = write_store(tmp_path / "b.zarr", _gear(other, [(1, 1, 0)]) + _gear("expert", [(1, 1, 1)]))
    t = stagewise_success([a, b]).tables["stagewise"]
    assert list(dict.fromkeys(t["method"])) == [BASE, other, "expert"]


def test_stage_tick_labels_do_not_overlap(tmp_path):
    store = write_store(
        tmp_path / "e.zarr", _gear(BASE, [(1, 0, 0)] * 2) + _gear(RESIDUAL, [(1, 1, 1)])
    )
    rep = stagewise_success(store)
    fig = rep.figures["stagewise"]
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    ax = fig.axes[0]
    boxes = [t.get_window_extent(renderer) for t in ax.get_xticklabels() if t.get_text()]
    assert len(boxes) == 3
    for i, b in enumerate(boxes):
        for c in boxes[i + 1 :]:
            assert not b.overlaps(c), (b, c)
    # every stage name is shown whole (wrapped, not cut)
    shown = ["_".join(t.get_text().split()) for t in ax.get_xticklabels()]
    assert all(s in shown[k] for k, s in enumerate(GEAR)), shown
    rep.save(tmp_path / "out")
    rep.close()


def test_the_report_does_not_import_scipy_stats(tmp_path):
    # scipy.stats cost ~1 s of `crdagger report stagewise`'s start (measured, 2 cores); the
    # Wilson interval is its closed form (checked against scipy above)
    import subprocess
    import sys

    store = write_store(tmp_path / "e.zarr", _gear(RESIDUAL, [(1, 1, 0)]))
    code = (
        "import sys; from crdagger.reports.stagewise import stagewise_success; "
        f"stagewise_success({str(store)!r}).close(); "
        "print('scipy.stats' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False"]
