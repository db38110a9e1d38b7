"""The level studies end to end in a tiny configuration (real collection, training,
evaluation, the sizes of test_ablate_runs.py): correction-budget trains each budget on the
first k episodes of one store, base-quality trains a base per demo count and a residual over
each; both write their curve and findings, and `crdagger report ablation` pairs their arms."""

from __future__ import annotations

import json
from pathlib import Path

from test_ablate_runs import tiny
from typer.testing import CliRunner

from crdagger.data.store import EpisodeStore
from crdagger.policies.checkpoint import read_checkpoint
from crdagger.studies.ablate import run_ablation
from crdagger.tracking import get_tracker


def _episodes(model: str) -> list[list[int]]:
    return [list(d["episodes"]) for d in read_checkpoint(model).data]


def _paired(study: str, findings: set[str]) -> dict:
    """The paired report's arms; it also gives the curve on the paired differences."""
    from crdagger.cli.main import app

    out = CliRunner().invoke(app, ["report", "ablation", study, "--json", "--no-track"])
    assert out.exit_code == 0, out.output
    doc = json.loads(out.output)
    assert set(doc["findings"]) == findings and "curve.csv" in doc["files"]
    return doc["arms"]


def test_correction_budget_trains_each_budget_on_a_prefix_of_one_store(home):
    res = run_ablation(tiny("correction-budget", budgets=[1, 2]), get_tracker(no_track=True))
    assert not res.failed, res.failed
    assert list(res.summary["arm"]) == ["base", "1-episodes", "2-episodes"]
    out = json.loads((res.directory / "state.json").read_text())["outputs"]
    assert out["collect-shared"]["episodes"] == 2
    # nested subsets of the one labelled store (the residual records the episodes it read)
    assert _episodes(out["1-episodes-s0"]["model"]) == [[0]]
    assert _episodes(out["2-episodes-s0"]["model"]) == [[0, 1]]
    meta = json.loads((res.report_dir / "ablation.json").read_text())
    assert set(meta["findings"]) == {"max_gain", "budget_at_80pct_of_max_gain"}
    curve = (res.report_dir / "curve.csv").read_text().splitlines()
    assert curve[0].startswith("budget,") and len(curve) == 3
    assert (res.report_dir / "curve.png").stat().st_size > 0
    arms = _paired("correction-budget", {"max_gain", "budget_at_80pct_of_max_gain"})
    assert set(arms) == {"1-episodes", "2-episodes"}
    assert all(a["reference"] == "base" and a["pairs"] == 1 for a in arms.values())


def test_base_quality_trains_a_base_per_level_and_a_residual_over_each(home):
    res = run_ablation(
        tiny("base-quality", base_demos=[1, 2], episodes=1, whole_episode=0),
        get_tracker(no_track=True),
    )
    assert not res.failed, res.failed
    assert list(res.summary["arm"]) == ["base-demos-1", "base-demos-2", "demos-1", "demos-2"]
    out = json.loads((res.directory / "state.json").read_text())["outputs"]
    assert out["collect-demos"]["episodes"] == 2
    b1, b2 = out["train-base-1"]["model"], out["train-base-2"]["model"]
    assert _episodes(b1) == [[0]] and _episodes(b2) == [[0, 1]]  # nested demo prefixes
    # each level's corrections were collected on, and its residual trained over, its own base
    for d, b in ((1, b1), (2, b2)):
        collected = EpisodeStore.open(out[f"collect-demos-{d}-s0"]["store"])
        assert collected.meta(0).policy == f"train-base-{d}"  # its checkpoint's name
        residual = read_checkpoint(out[f"demos-{d}-s0"]["model"])
        assert residual.raw["base_checkpoint"] == str(Path(b).resolve())
    assert dict(zip(res.summary["arm"], res.summary["matched_base"], strict=True))["demos-2"] == (
        "base-demos-2"
    )
    meta = json.loads((res.report_dir / "ablation.json").read_text())
    assert set(meta["findings"]) == {
        "helps_from_base_success",
        "shown_to_help_from_base_success",
    }
    assert (res.report_dir / "curve.png").stat().st_size > 0
    arms = _paired("base-quality", set(meta["findings"]))
    assert {a: v["reference"] for a, v in arms.items()} == {
        "demos-1": "base-demos-1",
        "demos-2": "base-demos-2",
    }


def test_base_quality_base_per_seed_gives_each_seed_its_own_base(home):
    res = run_ablation(
        tiny(
            "base-quality", base_demos=[1], episodes=1, whole_episode=0, seeds=2, base_per_seed=True
        ),
        get_tracker(no_track=True),
    )
    assert not res.failed, res.failed
    out = json.loads((res.directory / "state.json").read_text())["outputs"]
    assert "train-base-1" not in out
    for s in (0, 1):
        base = out[f"train-base-1-s{s}"]["model"]
        assert read_checkpoint(base).raw["seed"] == s  # trained with its seed
        assert _episodes(base) == [[0]]  # on the same demos
        collected = EpisodeStore.open(out[f"collect-demos-1-s{s}"]["store"])
        assert collected.meta(0).policy == f"train-base-1-s{s}"
        residual = read_checkpoint(out[f"demos-1-s{s}"]["model"])
        assert residual.raw["base_checkpoint"] == str(Path(base).resolve())


def test_a_store_smaller_than_the_largest_budget_fails_that_arm_by_name(home):
    from crdagger import workspace

    store = workspace.latest_store("gear-insert", "corrections")  # the fixture's 3 episodes
    res = run_ablation(
        tiny("correction-budget", budgets=[2, 5], corrections=str(store)),
        get_tracker(no_track=True),
    )
    assert set(res.failed) == {"5-episodes-s0"}  # the budgets it holds still ran
    msg = " ".join(res.failed["5-episodes-s0"].split())
    assert "hold 3 episode(s), fewer than the 5 this arm trains on" in msg
    assert list(res.summary["arm"]) == ["base", "2-episodes"]
