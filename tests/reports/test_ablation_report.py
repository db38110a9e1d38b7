"""Paired comparison of ablation arms on the same rollouts (reports/ablation.py)."""

from __future__ import annotations

import dataclasses

import pytest
from _report_data import eval_episode, write_store
from scipy.stats import binomtest

from crdagger.data.faults import HELD, fault_reason
from crdagger.reports.ablation import ArmEval, paired_comparison
from crdagger.reports.common import InputError


def _store(tmp_path, name, outcomes, seeds=None, failures=None, faults=None):
    eps = []
    for case, ok in enumerate(outcomes):
        ep = eval_episode(name, {"aligned": True, "seated": bool(ok)})
        extra = {"failure_mode": failures[case]} if failures and failures[case] else {}
        ep.meta = dataclasses.replace(
            ep.meta,
            case_index=case,
            seed=(seeds or list(range(100, 200)))[case],
            extra=ep.meta.extra | extra,
            fault=(faults or {}).get(case),
        )
        eps.append(ep)
    return write_store(tmp_path / f"{name}.zarr", eps)


def test_paired_difference_wins_losses_and_exact_mcnemar(tmp_path):
    base = _store(tmp_path, "base", [0, 0, 0, 0, 0, 0, 1, 1, 0, 0])
    arm = _store(tmp_path, "arm", [1, 1, 1, 1, 1, 0, 1, 0, 0, 0])
    rep = paired_comparison([ArmEval("base", 0, base), ArmEval("arm", 0, arm, "base")])
    (row,) = rep.tables["paired"].to_dict("records")
    assert (row["arm"], row["reference"], row["pairs"]) == ("arm", "base", 10)
    assert (row["wins"], row["losses"]) == (5, 1)
    assert row["difference"] == pytest.approx(0.6 - 0.2)
    assert row["mcnemar_p"] == pytest.approx(binomtest(5, 6).pvalue)  # 0.21875
    assert row["ci_low"] < row["difference"] < row["ci_high"]
    again = paired_comparison([ArmEval("base", 0, base), ArmEval("arm", 0, arm, "base")])
    assert again.tables["paired"].equals(rep.tables["paired"])  # seeded bootstrap
    files = rep.save(tmp_path / "out")
    assert {"paired.png", "paired.csv", "headline.csv", "pairs.csv", "summary.json"} <= set(files)
    rep.close()


def test_identical_arms_differ_by_exactly_zero(tmp_path):
    a = _store(tmp_path, "a", [1, 0, 1, 0, 1])
    b = _store(tmp_path, "b", [1, 0, 1, 0, 1])
    rep = paired_comparison([ArmEval("a", 0, a), ArmEval("b", 0, b, "a")])
    (row,) = rep.tables["paired"].to_dict("records")
    assert row["difference"] == row["ci_low"] == row["ci_high"] == 0.0
    assert (row["wins"], row["losses"], row["mcnemar_p"]) == (0, 0, 1.0)
    rep.close()


def test_repeats_pool_and_against_names_the_reference(tmp_path):
    arms = []
    for s in (0, 1):
        d = tmp_path / f"s{s}"
        d.mkdir()
        arms += [
            ArmEval("base", s, _store(d, "base", [0, 0, 0, 0])),
            ArmEval("force", s, _store(d, "force", [1, 1, 1, 0]), "base"),
            ArmEval("no-force", s, _store(d, "no-force", [1, 0, 0, 0]), "base"),
        ]
    rep = paired_comparison(arms, against="no-force")
    t = rep.tables["paired"].set_index("arm")
    assert set(t.index) == {"base", "force"}  # the reference itself is not compared
    assert t.loc["force", "pairs"] == 8 and t.loc["force", "seeds"] == 2
    assert t.loc["force", "difference"] == pytest.approx(0.5)
    assert (t.loc["force", "wins"], t.loc["force", "losses"]) == (4, 0)
    assert t.loc["base", "difference"] == pytest.approx(-0.25)
    rep.close()


def test_arms_that_did_not_meet_the_same_rollouts_are_refused(tmp_path):
    base = _store(tmp_path, "base", [0, 0, 0])
    other = _store(tmp_path, "other", [1, 1, 1], seeds=[7, 8, 9])
    short = _store(tmp_path, "short", [1, 1])
    with pytest.raises(InputError, match="not evaluated on the same episodes"):
        paired_comparison([ArmEval("base", 0, base), ArmEval("other", 0, other, "base")])
    with pytest.raises(InputError, match="not evaluated on the same episodes"):
        paired_comparison([ArmEval("base", 0, base), ArmEval("short", 0, short, "base")])
    with pytest.raises(InputError, match="no 'base' arm with that seed"):
        paired_comparison([ArmEval("base", 0, base), ArmEval("other", 1, other, "base")])
    with pytest.raises(InputError, match="no arm 'nope'"):
        paired_comparison([ArmEval("base", 0, base)], against="nope")
    with pytest.raises(InputError, match="every arm is a base arm"):
        paired_comparison([ArmEval("base", 0, base)])


def test_study_cost_splits_each_job_and_adds_up():
    from crdagger.reports.ablation_summary import study_cost

    outputs = {
        "collect": {"episodes": 4, "collect_s": 10.0, "collect_policy_s": 4.0, "wall_s": 11.0},
        "labels": {"store": "l", "labels_s": 2.0, "wall_s": 2.5},
        "arm": {"train_s": 30.0, "eval_s": 6.0, "eval_policy_s": 5.0, "wall_s": 37.0},
        # DAgger rounds (collect + train each) then the final evaluation, in one job
        "dagger": {
            "collect_s": 8.0,
            "collect_policy_s": 1.0,
            "train_s": 20.0,
            "eval_s": 4.0,
            "eval_policy_s": 2.0,
            "wall_s": 33.0,
        },
        "old": {"eval_store": "e2", "wall_s": 3.0},  # a job run before the split was recorded
    }
    cost = study_cost(outputs).set_index("part")
    s = cost["seconds"]
    assert s["training"] == 50.0
    assert s["evaluation: simulation"] == 3.0 and s["evaluation: policy inference"] == 7.0
    assert s["collection: simulation and human"] == 13.0
    assert s["collection: policy inference"] == 5.0
    assert s["labels (decomposition)"] == 2.0
    assert s["tracking and set-up"] == pytest.approx(1.0 + 0.5 + 1.0 + 1.0)
    assert s["unsplit (jobs run before the split was recorded)"] == 3.0
    assert s["total"] == 86.5 and s.drop("total").sum() == pytest.approx(86.5)
    assert cost.loc["total", "share"] == 1.0


def test_failure_modes_are_counted_per_arm_over_its_seeds(tmp_path):
    arms = []
    for s in (0, 1):
        d = tmp_path / f"s{s}"
        d.mkdir()
        slip, miss = "belt slippage", "missed slotting"
        arms += [
            ArmEval("base", s, _store(d, "base", [0, 0, 1], failures=[miss, slip, None])),
            ArmEval("arm", s, _store(d, "arm", [1, 0, 1], failures=[None, miss, None]), "base"),
        ]
    rep = paired_comparison(arms)
    assert rep.summary["failure_modes"] == {
        "base": {"belt slippage": 2, "missed slotting": 2},  # a tie: by name
        "arm": {"missed slotting": 2},
    }
    assert rep.tables["failures"]["episodes"].sum() == 6
    rep.close()
    # a task that names no failure modes: no table, no key
    base, arm = _store(tmp_path, "b", [0, 1]), _store(tmp_path, "a", [1, 1])
    rigid = paired_comparison([ArmEval("base", 0, base), ArmEval("arm", 0, arm, "base")])
    assert "failures" not in rigid.tables and "failure_modes" not in rigid.summary
    rigid.close()


def test_rollouts_the_controller_held_fail_by_the_fault_in_stores_of_any_age(tmp_path):
    """Stores written before held rollouts were named carry only the episode's fault line: the
    report names the failure from it, for a rigid task too; a sensor fault alone, or a
    success with a fault, names nothing."""
    held = fault_reason({}, "reference jumped 24.6 mm / 0.7 deg in one step")
    spikes = fault_reason({"spikes": {"wrench_wrist": 1}})
    arm = _store(tmp_path, "arm", [0, 0, 1, 0], faults={0: held, 1: spikes, 2: held})
    base = _store(tmp_path, "base", [0, 1, 1, 0])
    rep = paired_comparison([ArmEval("base", 0, base), ArmEval("arm", 0, arm, "base")])
    assert rep.summary["failure_modes"] == {"arm": {HELD: 1}}
    assert rep.tables["failures"].to_dict("records") == [
        {"arm": "arm", "failure_mode": HELD, "episodes": 1}
    ]
    rep.close()


def test_report_ablation_prints_how_each_arm_failed(tmp_path, monkeypatch):
    import json

    from textutil import plain
    from typer.testing import CliRunner

    from crdagger.cli.main import app

    monkeypatch.setenv("CRDAGGER_HOME", str(tmp_path / "ws"))
    miss = "missed slotting"
    base = _store(tmp_path, "base", [0, 0, 1], failures=[miss, miss, None])
    arm = _store(tmp_path, "force-base", [1, 0, 1], failures=[None, "belt slippage", None])
    study = tmp_path / "update-method-belt-assembly-x"
    study.mkdir()
    outputs = {
        "base-s0": {"arm": "base", "seed": 0, "eval_store": str(base)},
        "force-base-s0": {
            "arm": "force-base",
            "seed": 0,
            "eval_store": str(arm),
            "matched": "base",
        },
    }
    config = {"study": "update-method", "task": "belt-assembly"}
    (study / "state.json").write_text(json.dumps({"config": config, "outputs": outputs}))
    args = ["report", "ablation", "update-method", "--study-dir", str(study), "--no-track"]
    out = CliRunner().invoke(app, args)
    assert out.exit_code == 0, out.output
    text = plain(out.output)
    assert " base failed by: missed slotting 2 " in text
    assert " force-base failed by: belt slippage 1 " in text
    js = CliRunner().invoke(app, [*args, "--json"])
    assert json.loads(js.output)["failure_modes"]["base"] == {miss: 2}
