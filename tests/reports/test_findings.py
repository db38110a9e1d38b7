"""`crdagger report findings` (reports/findings.py): the paper's findings against a workspace's
studies. Hand-built evaluation stores with known outcomes check each kind of row; a tiny real
study (the ablate tests' workspace) checks every row's numbers against its own rollouts."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
from scipy.stats import binomtest
from test_ablation_report import _store
from textutil import plain
from typer.testing import CliRunner

from crdagger.reports.ablation import ArmEval
from crdagger.reports.common import InputError
from crdagger.reports.findings import (
    FINDINGS,
    README_END,
    RECORDED,
    StudyRun,
    findings_markdown,
    findings_report,
    readme_block,
    replace_readme_block,
    verdict,
)

REPO = Path(__file__).parents[2]


def _run(tmp_path, study, outcomes, task="gear-insert-nomesh", levels=None, matched=None):
    """A study directory's arms: ``outcomes`` arm -> per seed the successes per case."""
    arms, ids = [], {}
    for arm, per_seed in outcomes.items():
        for seed, ok in enumerate(per_seed):
            d = tmp_path / study / f"s{seed}"
            d.mkdir(parents=True, exist_ok=True)
            store = _store(d, arm, ok, seeds=[1000 * seed + c for c in range(len(ok))])
            ref = (matched or {}).get(arm, None if arm.startswith("base") else "base")
            arms.append(ArmEval(arm, seed, store, ref))
            ids[str(store)] = f"run-{arm}-{seed}"
    return StudyRun(tmp_path / study, study, task, "parent-1", tuple(arms), ids, levels, seeds=2)


def _rows(report, key):
    return [r for r in report.summary["rows"].values() if r["finding"] == key]


@pytest.mark.parametrize(
    ("direction", "low", "high", "expected"),
    [
        ("+", 0.05, 0.3, "yes"),
        ("+", -0.3, -0.05, "no"),
        ("+", -0.1, 0.2, "tie within CI"),
        ("+", 0.0, 0.0, "tie within CI"),  # identical arms do not reproduce a gain
        ("-", -0.3, -0.05, "yes"),
        ("-", 0.05, 0.3, "no"),
        ("-", -0.2, 0.1, "tie within CI"),
        ("0", -0.1, 0.2, "yes"),
        ("0", 0.05, 0.3, "no"),
        ("0", -0.3, -0.05, "no"),
    ],
)
def test_verdict_reads_the_interval_against_the_papers_direction(direction, low, high, expected):
    assert verdict(direction, low, high) == expected


def test_rows_of_an_update_method_study_hold_its_pooled_paired_numbers(tmp_path):
    run = _run(
        tmp_path,
        "update-method",
        {
            "base": [[0, 0, 0, 1], [0, 0, 1, 0]],
            "compliant-residual": [[1, 1, 1, 1], [1, 1, 1, 0]],
            "residual": [[1, 0, 1, 1], [0, 1, 1, 0]],
        },
    )
    rep = findings_report([run])
    (gear,) = [r for r in _rows(rep, "1") if r["task"] == "gear-insert-nomesh"]
    assert (gear["arm"], gear["reference"], gear["seeds"], gear["pairs"]) == (
        "compliant-residual",
        "base",
        [0, 1],
        8,
    )
    a, b = gear["arm_rate"], gear["reference_rate"]
    assert (a["successes"], a["n"], b["successes"], b["n"]) == (7, 8, 2, 8)
    ci = binomtest(7, 8).proportion_ci(method="wilson")
    assert (a["ci_low"], a["ci_high"]) == pytest.approx((ci.low, ci.high))
    assert gear["difference"] == pytest.approx(5 / 8)
    assert (gear["wins"], gear["losses"]) == (5, 0)  # pairs only the arm / only the base solved
    assert gear["diff_ci_low"] > 0 and gear["reproduces"] == "yes"
    assert gear["runs"]["study_dir"] == str(tmp_path / "update-method")
    assert gear["runs"]["parent_run_id"] == "parent-1"
    assert gear["runs"]["child_run_ids"] == {
        "compliant-residual-s0": "run-compliant-residual-0",
        "compliant-residual-s1": "run-compliant-residual-1",
        "base-s0": "run-base-0",
        "base-s1": "run-base-1",
    }
    assert "crdagger ablate update-method --task gear-insert-nomesh --seeds 2" in gear["command"]
    assert f"--study-dir {tmp_path / 'update-method'}" in gear["command"]
    # the recorded number stays beside ours, with its source
    assert gear["recorded"]["text"] == RECORDED["1"]["gear-insert-nomesh"].text()
    assert "not regenerated" in gear["recorded"]["source"]

    (force,) = [r for r in _rows(rep, "2") if r["task"] == "gear-insert-nomesh"]
    assert (force["arm"], force["reference"]) == ("compliant-residual", "residual")
    assert force["difference"] == pytest.approx((7 - 5) / 8)
    assert "--against residual" in force["command"]

    # the book has no study here: its rows say so and name the command that makes them
    (book,) = [r for r in _rows(rep, "1") if r["task"] == "book-flip"]
    assert book["reproduces"] == "not run"
    assert book["command"] == "crdagger ablate update-method --task book-flip --seeds 3"
    # an arm the study did not run (finetune) is not run either, on both tasks
    assert {r["reproduces"] for r in _rows(rep, "5")} == {"not run"}
    assert rep.summary["counts"]["yes"] >= 1
    # lineage: every evaluation store it read, once, with its digest
    assert sorted(i["path"] for i in rep.inputs) == sorted(
        str(Path(a.store).resolve()) for a in run.arms
    )
    assert all(i["digest"] and i["role"].startswith("update-method/") for i in rep.inputs)


def test_every_finding_of_the_paper_and_both_new_studies_have_a_row(tmp_path):
    rep = findings_report([])
    rows = list(rep.summary["rows"].values())
    assert list(rep.summary["rows"]) == [f"{r['finding']}:{r['task']}" for r in rows]
    keys = list(dict.fromkeys(r["finding"] for r in rows))
    assert keys == [f.key for f in FINDINGS] + ["correction-budget", "base-quality"]
    assert {"1", "2", "3", "4", "5", "batch-size", "multi-batch", "sampling"} <= set(keys)
    assert {"decomposition", "tracking", "heads"} <= set(keys)
    assert {r["reproduces"] for r in rows} == {"not run"}
    md = findings_markdown(rep)
    for r in rows:
        assert f"make it with `{r['command']}`" in md


def test_multi_batch_compares_the_most_batches_with_one_fewer(tmp_path):
    run = _run(
        tmp_path,
        "multi-batch",
        {
            "base": [[0, 0, 0, 0]],
            "1-batch": [[1, 0, 0, 0]],
            "2-batches": [[1, 1, 1, 0]],
            "3-batches": [[1, 1, 0, 0]],
        },
    )
    (row,) = [
        r for r in _rows(findings_report([run]), "multi-batch") if r["task"] == "gear-insert-nomesh"
    ]
    assert (row["arm"], row["reference"]) == ("3-batches", "2-batches")
    assert row["difference"] == pytest.approx(-0.25)
    assert row["reproduces"] == "tie within CI"


def test_batch_size_prefers_the_newest_batch_arm_and_says_when_it_is_missing(tmp_path):
    old = _run(
        tmp_path / "a",
        "batch-size",
        {"base": [[0, 0]], "one-batch": [[1, 1]], "small-batches": [[1, 0]]},
        task="book-flip",
    )
    (row,) = _rows(findings_report([old]), "batch-size")
    assert row["reference"] == "small-batches" and "cumulative" in row["note"]
    new = _run(
        tmp_path / "b",
        "batch-size",
        {
            "base": [[0, 0]],
            "one-batch": [[1, 1]],
            "small-batches": [[1, 0]],
            "small-batches-newest": [[0, 0]],
        },
        task="book-flip",
    )
    (row,) = _rows(findings_report([old, new]), "batch-size")  # the latest run wins
    assert row["reference"] == "small-batches-newest" and row["note"] == ""
    assert row["runs"]["study_dir"] == str(tmp_path / "b" / "batch-size")


def test_a_study_whose_store_is_gone_is_said_on_its_rows_and_hides_no_other(tmp_path):
    import shutil

    broken = _run(
        tmp_path / "a",
        "update-method",
        {"base": [[0, 1]], "compliant-residual": [[1, 1]], "finetune": [[0, 0]]},
    )
    shutil.rmtree(next(a.store for a in broken.arms if a.arm == "compliant-residual"))
    rep = findings_report([broken])
    (gear,) = [r for r in _rows(rep, "1") if r["task"] == "gear-insert-nomesh"]
    assert gear["reproduces"] == "not run" and "could not be read" in gear["note"]
    assert str(broken.directory) in gear["note"]
    (finetune,) = [r for r in _rows(rep, "5") if r["task"] == "gear-insert-nomesh"]
    assert finetune["difference"] == pytest.approx(-0.5)  # read from the stores still there


def test_correction_budget_row_reads_the_paired_curve(tmp_path):
    run = _run(
        tmp_path,
        "correction-budget",
        {
            "base": [[0, 0, 0, 0, 0]],
            "1-episodes": [[1, 1, 1, 0, 0]],
            "2-episodes": [[1, 1, 1, 1, 0]],
        },
        levels={1: "1-episodes", 2: "2-episodes"},
    )
    rows = _rows(findings_report([run]), "correction-budget")
    (row,) = [r for r in rows if r["task"] == run.task]  # the others: recorded numbers only
    assert all(r["recorded"] and r["reproduces"] == "not run" for r in rows if r is not row)
    assert (row["arm"], row["reference"]) == ("2-episodes", "base")  # the largest budget
    assert row["difference"] == pytest.approx(0.8)
    assert [p["gain"] for p in row["curve"]] == pytest.approx([0.6, 0.8])
    # 80% of the largest gain (0.64) is first reached at 2 episodes
    assert row["level_findings"]["budget_at_80pct_of_max_gain"] == 2
    assert "at 2 episodes" in row["note"] and row["reproduces"] == "yes"


def test_base_quality_row_tests_the_10_to_20_percent_rule(tmp_path):
    fail10 = [0] * 9 + [1]  # 10% base
    run = _run(
        tmp_path,
        "base-quality",
        {
            "base-demos-1": [[0] * 10],  # a 0% base: the residual does not help
            "base-demos-2": [fail10],
            "demos-1": [[0] * 10],
            "demos-2": [[1] * 10],  # from the 10% base it gains +90
        },
        levels={1: "demos-1", 2: "demos-2"},
        matched={"demos-1": "base-demos-1", "demos-2": "base-demos-2"},
    )
    (row,) = [r for r in _rows(findings_report([run]), "base-quality") if r["task"] == run.task]
    assert (row["arm"], row["reference"]) == ("demos-1", "base-demos-1")  # the weakest base
    assert row["level_findings"]["shown_to_help_from_base_success"] == pytest.approx(0.1)
    assert row["reproduces"] == "yes"


def test_the_readme_results_block_is_the_generators_output():
    text = (REPO / "README.md").read_text()
    begin = text.index("<!-- findings:begin")
    block = text[begin : text.index(README_END) + len(README_END)]
    assert block == readme_block(), (
        "README.md's results block differs from the generator: run "
        "`crdagger report findings --readme README.md`"
    )
    # every recorded number is in it, with its source
    for task_rows in RECORDED.values():
        for rec in task_rows.values():
            assert rec.text() in block


def test_numbers_recorded_before_the_force_window_fix_are_marked_where_a_residual_ran():
    """A compliant residual deployed before session 13 saw a force window it was not trained
    on: its recorded rows say so; rows of bases, retrains and finetunes do not."""
    from crdagger.reports.findings import FORCE_WINDOW_FIX, findings_rows

    rows = {(r["finding"], r["task"]): r["recorded"] for r in findings_rows([]) if r["recorded"]}
    assert rows[("1", "belt-assembly")]["before_window_fix"]  # compliant residual vs base
    assert rows[("2", "belt-assembly")]["before_window_fix"]  # force vs no force
    assert not rows[("2", "gear-insert")]["before_window_fix"]  # rerun in session 14
    assert not rows[("2", "gear-insert-nomesh")]["before_window_fix"]  # rerun in session 14
    assert not rows[("2", "cable-routing")]["before_window_fix"]  # rerun in session 13
    assert not rows[("1", "book-flip")]["before_window_fix"]
    assert rows[("base-quality", "gear-insert")]["before_window_fix"]
    assert not rows[("correction-budget", "cable-routing")]["before_window_fix"]  # session 14
    assert not rows[("correction-budget", "gear-insert")]["before_window_fix"]
    assert not rows[("force-base", "belt-assembly")]["before_window_fix"]  # no residual
    assert not rows[("5", "book-flip")]["before_window_fix"]  # finetune vs base
    block = readme_block()
    marked = [
        line for line in block.splitlines() if "Finding 2" in line and "| belt-assembly |" in line
    ]
    assert marked and all("†" in line for line in marked)
    assert "† Measured before session 13" in block
    # a number recorded from the fix on is not marked
    from crdagger.reports.findings import Recorded, _recorded_cell

    later = Recorded((1, 2), (1, 2), 1, f"docs/training.md, session {FORCE_WINDOW_FIX}")
    assert not _recorded_cell(later, "+", force_residual=True)["before_window_fix"]


def test_replace_readme_block_keeps_the_rest_and_refuses_a_file_without_markers():
    text = "intro\n<!-- findings:begin -->\nold table\n<!-- findings:end -->\noutro\n"
    new = replace_readme_block(text, "NEW")
    assert new == "intro\nNEW\noutro\n"
    assert replace_readme_block(new.replace("NEW", readme_block())) == new.replace(
        "NEW", readme_block()
    )
    with pytest.raises(InputError, match="no findings block"):
        replace_readme_block("no markers here")


def test_cli_writes_findings_md_and_refuses_what_is_not_a_study(tmp_path, workspace):
    from crdagger.cli.main import app

    runner = CliRunner()
    out = runner.invoke(app, ["report", "findings", "--json", "--no-track"])
    assert out.exit_code == 0, out.output
    doc = json.loads(out.output)
    assert doc["report"] == "findings" and doc["counts"] == {"not run": len(doc["rows"])}
    md = Path(doc["files"]["FINDINGS.md"])
    assert md == workspace / "reports" / "FINDINGS.md"
    assert md.read_text().startswith("# Findings: the paper against this workspace")

    out = runner.invoke(app, ["report", "findings", "--study-dir", str(tmp_path)])
    assert out.exit_code == 2
    assert f"{tmp_path} is not an ablation run directory (no state.json)" in plain(out.output)
    missing = tmp_path / "NOPE.md"
    out = runner.invoke(app, ["report", "findings", "--readme", str(missing), "--no-track"])
    assert out.exit_code == 2 and f"{missing} does not exist" in plain(out.output)
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "state.json").write_text("{not json")
    out = runner.invoke(app, ["report", "findings", "--study-dir", str(bad)])
    assert out.exit_code == 2 and "is not a readable ablation run directory" in plain(out.output)


# ------------------------------------------------------------------ a tiny real study


def _load(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# the ablate tests' tiny workspace (3 demos, a base trained a few steps, 3 corrections)
tiny_home = _load(REPO / "tests" / "studies" / "conftest.py", "ablate_conftest").tiny_home


@pytest.fixture(scope="module")
def studied(tiny_home):
    """update-method (five arms) and correction-budget, tiny, in that workspace."""
    from crdagger.studies.ablate import run_ablation
    from crdagger.studies.specs import AblationConfig
    from crdagger.tracking import get_tracker

    tiny = _load(REPO / "tests" / "studies" / "test_ablate_runs.py", "ablate_runs").TINY
    mp = pytest.MonkeyPatch()
    mp.setenv("CRDAGGER_HOME", str(tiny_home))
    try:
        variants = ["compliant-residual", "residual", "retrain", "finetune", "finetune-kl"]
        for cfg in (
            AblationConfig(
                study="update-method", variants=variants, **{**tiny, "eval_episodes": 2}
            ),
            AblationConfig(study="correction-budget", budgets=[1, 2], **tiny),
        ):
            res = run_ablation(cfg, get_tracker())  # tracked: the rows name real run ids
            assert not res.failed, res.failed
    finally:
        mp.undo()
    return tiny_home


def _rollouts(path: str) -> dict[tuple[int, int], bool]:
    """(case, episode seed) -> success, read from the store itself."""
    from crdagger.data.store import EpisodeStore

    s = EpisodeStore.open(path)
    return {(s.meta(i).case_index, s.meta(i).seed): bool(s.meta(i).success) for i in s.episode_ids}


@pytest.mark.slow
def test_every_row_matches_the_studys_own_rollouts(studied, monkeypatch):
    from crdagger.cli.main import app

    monkeypatch.setenv("CRDAGGER_HOME", str(studied))
    out = CliRunner().invoke(app, ["report", "findings", "--json"])  # tracked, as a user's
    assert out.exit_code == 0, out.output
    doc = json.loads(out.output)
    assert doc["run_id"]  # logged to the workspace's MLflow store
    measured = [r for r in doc["rows"].values() if r["reproduces"] != "not run"]
    assert {r["finding"] for r in measured} == {"1", "2", "4", "5", "5-kl", "correction-budget"}
    md = Path(doc["files"]["FINDINGS.md"]).read_text()
    for r in measured:
        d = Path(r["runs"]["study_dir"])
        state = json.loads((d / "state.json").read_text())
        outputs = state["outputs"]
        assert r["runs"]["parent_run_id"] == state["parent_run_id"]
        # the arm's and the reference's rollouts, straight from their evaluation stores
        a = _rollouts(outputs[f"{r['arm']}-s0"]["eval_store"])
        b = _rollouts(outputs[f"{r['reference']}-s0"]["eval_store"])
        assert a.keys() == b.keys()  # the same cases and episode seeds
        k, k0, n = sum(a.values()), sum(b.values()), len(a)
        assert (r["arm_rate"]["successes"], r["arm_rate"]["n"]) == (k, n), r["finding"]
        assert (r["reference_rate"]["successes"], r["reference_rate"]["n"]) == (k0, n)
        for side, kk in (("arm_rate", k), ("reference_rate", k0)):
            ci = binomtest(kk, n).proportion_ci(method="wilson")
            assert (r[side]["ci_low"], r[side]["ci_high"]) == pytest.approx((ci.low, ci.high))
        assert r["difference"] == pytest.approx((k - k0) / n)
        wins = sum(a[c] and not b[c] for c in a)
        losses = sum(b[c] and not a[c] for c in a)
        assert (r["wins"], r["losses"], r["pairs"], r["seeds"]) == (wins, losses, n, [0])
        assert r["diff_ci_low"] <= r["difference"] <= r["diff_ci_high"]
        assert r["reproduces"] == verdict(r["direction"], r["diff_ci_low"], r["diff_ci_high"])
        # the runs it read are the study's own child runs
        for arm in (r["arm"], r["reference"]):
            assert r["runs"]["child_run_ids"][f"{arm}-s0"] == outputs[f"{arm}-s0"]["run_id"]
        assert f"--study-dir {d}" in r["command"]
        assert f"{r['finding']} on {r['task']}" in md
    budget = next(r for r in measured if r["finding"] == "correction-budget")
    assert budget["arm"] == "2-episodes" and [p["budget"] for p in budget["curve"]] == [1, 2]
