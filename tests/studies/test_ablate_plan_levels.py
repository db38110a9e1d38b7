"""Planning of the level studies (nothing runs; fast): correction-budget's nested subsets of
one store, base-quality's one base per demo count with its own base arm, collection and
residual; the variant names follow the spec's levels."""

from __future__ import annotations

from dataclasses import replace

import pytest
from test_ablate_plan import by_name, check_graph, ctx

from crdagger.studies.ablate import plan_jobs, study_variants
from crdagger.studies.specs import AblationConfig, SpecError, load_spec


def test_correction_budget_trains_every_budget_on_a_prefix_of_one_store():
    cfg = AblationConfig(study="correction-budget", seeds=2, budgets=[5, 10, 20])
    jobs = plan_jobs(cfg, ctx(corrections=None))
    check_graph(jobs)
    j = by_name(jobs)
    # one store of the largest budget, collected once with the gear's whole-episode share
    # (collection spreads them, so every prefix has its share), labelled once
    assert [x.name for x in jobs if x.kind == "collect"] == ["collect-shared"]
    assert j["collect-shared"].params["episodes"] == 20
    assert j["collect-shared"].params["whole_episode"] == 6
    [lab] = [x.name for x in jobs if x.kind == "labels"]
    assert j[lab].params["prefixes"] == [5, 10, 20]  # checked to hold the store's share
    assert study_variants("correction-budget", levels=[5, 10, 20]) == (
        "5-episodes",
        "10-episodes",
        "20-episodes",
    )
    for s in (0, 1):
        for k in (5, 10, 20):
            arm = j[f"{k}-episodes-s{s}"]
            # the same labelled store, its first k episodes: nested, so the points pair up
            assert arm.params["data"] == [f"@{lab}.store"] and arm.params["max_episodes"] == k
            assert arm.params["matched"] == "base" and arm.seed == s
            assert arm.params["method"] == "compliant-residual"
        assert j[f"base-s{s}"].params["base"] == "/m/base"
    # a store the spec names is used as it is (no collection)
    named = plan_jobs(
        AblationConfig(study="correction-budget", budgets=[5], corrections="/s/c.zarr"),
        ctx(corrections="/s/c.zarr"),
    )
    assert "collect-shared" not in by_name(named)
    assert by_name(named)["labels-whole-episode"].params["source"] == "/s/c.zarr"


def test_correction_budget_defaults_to_the_issues_budgets():
    arms = [
        j.variant for j in plan_jobs(AblationConfig(study="correction-budget"), ctx()) if j.is_arm
    ]
    assert arms == [
        "base",
        "10-episodes",
        "20-episodes",
        "30-episodes",
        "50-episodes",
        "100-episodes",
    ]


def test_base_quality_one_base_per_level_each_with_its_own_base_arm_and_corrections():
    cfg = AblationConfig(study="base-quality", seeds=2, base_demos=[3, 9], episodes=4)
    c = ctx(demos=None)
    c.base_model = {"down_dims": [16, 32]}
    jobs = plan_jobs(cfg, c)
    check_graph(jobs)
    j = by_name(jobs)
    # the largest count of expert demos collected once; the bases train on nested prefixes
    assert (
        j["collect-demos"].params["mode"] == "expert" and j["collect-demos"].params["episodes"] == 9
    )
    for d in (3, 9):
        tb = j[f"train-base-{d}"]
        assert tb.kind == "train-base" and tb.deps == ("collect-demos",)
        assert tb.params == {
            "data": ["@collect-demos.store"],
            "max_episodes": d,
            "model": {"down_dims": [16, 32]},
        }
    assert [x.name for x in jobs if x.kind == "train-base"] == ["train-base-3", "train-base-9"]
    for s in (0, 1):
        for d in (3, 9):
            base = f"@train-base-{d}.model"
            b = j[f"base-demos-{d}-s{s}"]
            assert b.kind == "eval" and b.params["base"] == base and b.seed == s
            col = j[f"collect-demos-{d}-s{s}"]
            # corrections collected on this level's base, the same number for every base
            assert col.params["policy"] == base and col.params["episodes"] == 4
            assert f"train-base-{d}" in col.deps
            arm = j[f"demos-{d}-s{s}"]
            assert arm.params["base"] == base and arm.params["matched"] == f"base-demos-{d}"
            assert arm.params["data"] == [f"@labels-demos-{d}-s{s}.store"]
            assert set(arm.deps) == {f"train-base-{d}", f"labels-demos-{d}-s{s}"}
            assert "max_episodes" not in arm.params  # the whole batch of its own base


def test_base_quality_subset_keeps_only_that_levels_base_and_a_named_demos_store():
    cfg = AblationConfig(study="base-quality", base_demos=[3, 9], variants=["demos-9"])
    names = {j.name for j in plan_jobs(cfg, ctx(demos=None))}
    assert names == {
        "collect-demos",
        "train-base-9",
        "base-demos-9-s0",
        "collect-demos-9-s0",
        "labels-demos-9-s0",
        "demos-9-s0",
    }
    named = plan_jobs(AblationConfig(study="base-quality", base_demos=[3]), ctx(demos="/s/d.zarr"))
    assert "collect-demos" not in by_name(named)
    assert by_name(named)["train-base-3"].params["data"] == ["/s/d.zarr"]


def test_base_quality_base_per_seed_trains_each_seeds_own_base_with_that_seed(tmp_path):
    cfg = AblationConfig(
        study="base-quality", seeds=2, seed=3, base_demos=[3, 9], episodes=4, base_per_seed=True
    )
    jobs = plan_jobs(cfg, ctx(demos=None))
    check_graph(jobs)
    j = by_name(jobs)
    bases = [x for x in jobs if x.kind == "train-base"]
    assert sorted(x.name for x in bases) == [
        "train-base-3-s3",
        "train-base-3-s4",
        "train-base-9-s3",
        "train-base-9-s4",
    ]
    for s in (3, 4):
        for d in (3, 9):
            tb = j[f"train-base-{d}-s{s}"]
            assert tb.seed == s and tb.params["max_episodes"] == d
            assert tb.params["data"] == ["@collect-demos.store"]  # one demos store for all
            base = f"@train-base-{d}-s{s}.model"  # every job of the seed uses its own base
            assert j[f"base-demos-{d}-s{s}"].params["base"] == base
            assert j[f"collect-demos-{d}-s{s}"].params["policy"] == base
            assert j[f"demos-{d}-s{s}"].params["base"] == base
            assert f"train-base-{d}-s{s}" in j[f"demos-{d}-s{s}"].deps
    # the default stays one base per level, trained with the study's seed
    shared = [
        x
        for x in plan_jobs(replace(cfg, base_per_seed=False), ctx(demos=None))
        if x.kind == "train-base"
    ]
    assert [(x.name, x.seed) for x in shared] == [("train-base-3", 3), ("train-base-9", 3)]


def test_base_per_seed_is_refused_outside_base_quality_and_typed_in_specs(tmp_path):
    with pytest.raises(SpecError, match="base_per_seed applies to the base-quality study only"):
        AblationConfig(study="correction-budget", base_per_seed=True)
    p = tmp_path / "s.toml"
    p.write_text('study = "base-quality"\n[train]\nbase_per_seed = "yes"\n')
    with pytest.raises(SpecError, match=r"train\.base_per_seed must be a bool"):
        load_spec(p)
    p.write_text('study = "base-quality"\n[train]\nbase_per_seed = true\n')
    assert load_spec(p).base_per_seed is True


def test_levels_are_validated_in_specs(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text('study = "correction-budget"\n[sizes]\nbudgets = [10, 5]\n')
    with pytest.raises(SpecError, match=r"budgets must be increasing numbers >= 1"):
        load_spec(p)
    p.write_text('study = "base-quality"\n[sizes]\nbase_demos = ["a"]\n')
    with pytest.raises(SpecError, match=r"sizes\.base_demos must be a list of integers"):
        load_spec(p)
    p.write_text('study = "correction-budget"\nvariants = ["7-episodes"]\n[sizes]\nbudgets = [7]\n')
    assert load_spec(p).variants == ["7-episodes"]
    with pytest.raises(SpecError, match=r"unknown variant.*'7-episodes'.*valid: 10-episodes"):
        AblationConfig(study="correction-budget", variants=["7-episodes"])


def test_base_quality_needs_no_base_in_the_workspace(tmp_path, monkeypatch):
    """It trains every base it measures: without one to copy the architecture of, they get the
    default one; the other studies still say which step to run first."""
    from crdagger import workspace
    from crdagger.studies.ablate import resolve_context

    monkeypatch.setenv("CRDAGGER_HOME", str(tmp_path))  # an empty workspace
    cfg = AblationConfig(study="base-quality", task="cable-routing", base_demos=[2, 4])
    c = resolve_context(cfg, tmp_path / "study")
    assert (c.base, c.base_model, c.demos) == (None, {}, None)  # the study collects its demos
    jobs = by_name(plan_jobs(cfg, c))
    assert [jobs[f"train-base-{d}"].params["model"] for d in (2, 4)] == [{}, {}]
    check_graph(list(jobs.values()))
    with pytest.raises(workspace.MissingStepError, match="crdagger train --method base"):
        resolve_context(replace(cfg, study="correction-budget", base_demos=None), tmp_path / "s")


def test_a_budget_prefix_must_hold_the_stores_whole_episode_share():
    from crdagger.runtime.collect import is_whole_episode
    from crdagger.studies.ablate.jobs import check_prefix_shares

    spread = [is_whole_episode(i, 30, 100) for i in range(100)]  # as collection marks them
    check_prefix_shares(spread, [10, 20, 30, 50, 100, 200], "s.zarr")  # 200: its arm fails
    first = [i < 30 for i in range(100)]  # a store collected before session 14
    with pytest.raises(
        ValueError, match=r"first 10 episodes of store s.zarr hold 10 whole-episode"
    ):
        check_prefix_shares(first, [10, 100], "s.zarr")
    with pytest.raises(ValueError, match="no whole-episode corrections"):
        check_prefix_shares([False] * 100, [10], "s.zarr")
