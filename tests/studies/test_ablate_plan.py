"""Spec parsing and variant planning of every ablation (nothing runs; fast)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest
from textutil import plain
from typer.testing import CliRunner

from crdagger.studies.ablate import StudyContext, plan_jobs, study_variants
from crdagger.studies.specs import STUDIES, AblationConfig, SpecError, load_spec

EXPERIMENTS = Path(__file__).resolve().parents[2] / "experiments"


def ctx(task="gear-insert", corrections="/s/corr.zarr", demos="/s/demos.zarr"):
    return StudyContext(
        task=task, directory="/tmp/x", base="/m/base", demos=demos, corrections=corrections
    )


def by_name(jobs):
    return {j.name: j for j in jobs}


def check_graph(jobs):
    names = [j.name for j in jobs]
    assert len(names) == len(set(names)), "child run names must be unique"
    seen = set()
    for j in jobs:  # plans are topologically ordered and every dependency exists
        assert set(j.deps) <= seen, (j.name, j.deps)
        seen.add(j.name)


def test_every_study_has_a_spec_and_a_quick_spec_that_parse():
    for study in STUDIES:
        for p in (EXPERIMENTS / f"{study}.toml", EXPERIMENTS / "quick" / f"{study}.toml"):
            cfg = load_spec(p)
            assert cfg.study == study, p
            check_graph(plan_jobs(cfg, ctx(task=cfg.task, corrections=None)))


def test_every_study_spec_under_experiments_parses_plans_and_is_listed():
    listed = (EXPERIMENTS / "README.md").read_text()
    specs = [p for p in sorted(EXPERIMENTS.glob("*.toml")) if not p.name.startswith("pipeline")]
    assert len(specs) > len(STUDIES)  # the variants beside one spec per study
    for p in specs:
        cfg = load_spec(p)
        c = ctx(task=cfg.task, corrections=None)
        if cfg.obs == "image":  # the image base's architecture, as resolve_context reads it
            c = replace(c, base_model={"image_shape": [96, 96, 3]})
        check_graph(plan_jobs(cfg, c))
        assert f"`{p.name}`" in listed, f"{p.name} is not in experiments/README.md"


@pytest.mark.parametrize("study", STUDIES)
def test_each_variant_has_one_arm_per_seed_and_a_matched_base(study):
    cfg = AblationConfig(study=study, seeds=2, rounds=3)
    jobs = plan_jobs(cfg, ctx())
    check_graph(jobs)
    arms = [j for j in jobs if j.is_arm]
    for v in study_variants(study, 3):
        assert sorted(j.seed for j in arms if j.variant == v) == [0, 1], v
    bases = {j.variant for j in arms if j.variant.startswith("base")}
    for j in arms:
        if not j.variant.startswith("base"):
            assert j.params["matched"] in bases
    # every arm of a repeat is evaluated with that repeat's seed (same cases for all arms)
    assert all(j.seed in (0, 1) for j in arms)


def test_shared_store_studies_share_one_labelled_store():
    jobs = plan_jobs(AblationConfig(study="sampling"), ctx())
    j = by_name(jobs)
    assert [x.kind for x in jobs].count("labels") == 1
    assert j["labels-whole-episode"].params["source"] == "/s/corr.zarr"
    samplers = {
        j[f"{v}-s0"].params["options"]["sampler"] for v in ("uniform", "around-onset", "post-onset")
    }
    assert samplers == {"uniform", "around-onset", "post-onset"}
    # --episodes collects a fresh shared batch instead
    jobs = plan_jobs(AblationConfig(study="sampling", episodes=8), ctx(corrections=None))
    assert by_name(jobs)["collect-shared"].params["episodes"] == 8


def test_a_fixed_lookahead_reaches_every_labels_job_that_does_not_vary_it():
    assert (
        by_name(plan_jobs(AblationConfig(study="sampling"), ctx()))["labels-whole-episode"].params[
            "lookahead_ms"
        ]
        == "auto"
    )
    for study in ("sampling", "update-method", "correction-method"):
        jobs = plan_jobs(AblationConfig(study=study, lookahead_ms=100), ctx())
        labels = [j for j in jobs if j.kind == "labels"]
        assert labels and all(j.params["lookahead_ms"] == 100.0 for j in labels), study
    # the tracking study varies it itself: its look-ahead arms stay estimated, the others 0
    jobs = plan_jobs(AblationConfig(study="tracking", lookahead_ms=100), ctx())
    assert {j.params["lookahead_ms"] for j in jobs if j.kind == "labels"} == {"auto", 0.0}
    with pytest.raises(SpecError, match="lookahead_ms must be in"):
        AblationConfig(study="sampling", lookahead_ms=-5)


def test_resume_accepts_a_study_started_before_a_setting_existed(tmp_path, monkeypatch):
    """A state written before ``lookahead_ms`` existed resumes when it is left at its default."""
    from crdagger.studies import ablate
    from crdagger.tracking import get_tracker
    from crdagger.workspace import MissingStepError

    monkeypatch.setenv("CRDAGGER_HOME", str(tmp_path))
    from crdagger.studies.ablate.driver import resolve_task_sizes

    cfg = AblationConfig(study="sampling", task="gear-insert")
    # a study's state holds its settings as resolved (the task's epochs filled in)
    old = {k: v for k, v in resolve_task_sizes(cfg).identity().items() if k != "lookahead_ms"}
    d = tmp_path / "data" / "ablations" / "sampling-gear-insert-20260101T000000000000Z"
    d.mkdir(parents=True)
    ablate.AblationState(directory=d, config=old).save()
    # nothing to resolve in this empty workspace: resuming gets past the settings check and
    # stops at the first missing input (the base policy), naming the step to run
    with pytest.raises(MissingStepError, match="crdagger train --method base"):
        ablate.run_ablation(cfg, get_tracker(no_track=True), resume=True)
    with pytest.raises(SpecError, match="lookahead_ms: None -> 100"):
        ablate.run_ablation(
            AblationConfig(study="sampling", task="gear-insert", lookahead_ms=100),
            get_tracker(no_track=True),
            resume=True,
        )


def test_decomposition_labels_one_store_both_ways_and_needs_whole_episodes():
    jobs = by_name(
        plan_jobs(AblationConfig(study="decomposition", episodes=10), ctx(corrections=None))
    )
    assert jobs["collect-shared"].params["whole_episode"] == 3
    assert jobs["labels-whole-episode"].params["require_whole_episode"]
    assert jobs["zero-label-s0"].deps == ("labels-zero-label",)
    assert jobs["whole-episode-s0"].params["options"]["strategy"] == "whole-episode"


def test_update_method_retrain_reads_demos_and_the_base_architecture():
    c = ctx()
    c.base_model = {"down_dims": [16, 32]}
    jobs = by_name(plan_jobs(AblationConfig(study="update-method"), c))
    assert jobs["retrain-s0"].params["data"][0] == "/s/demos.zarr"
    assert jobs["retrain-s0"].params["model"] == {"down_dims": [16, 32]}
    assert "options" not in jobs["finetune-kl-s0"].params
    assert jobs["residual-s0"].params["method"] == "residual"


def test_correction_method_collects_per_method_and_offline_is_zero_labelled():
    jobs = by_name(plan_jobs(AblationConfig(study="correction-method", seeds=1, episodes=4), ctx()))
    assert {jobs[f"collect-{m}-s0"].params["mode"] for m in ("delta", "takeover", "offline")} == {
        "delta",
        "takeover",
        "offline",
    }
    assert jobs["labels-offline-s0"].params["strategy"] == "zero-label"
    assert "offline" in jobs["labels-takeover-s0"].params["modes"]
    assert jobs["collect-takeover-s0"].params["whole_episode"] == 0


def test_tracking_collects_per_law_and_decomposes_with_both_lookaheads():
    jobs = by_name(plan_jobs(AblationConfig(study="tracking", episodes=4), ctx()))
    assert jobs["collect-eq1-s0"].params["law"] == "eq1"
    assert jobs["labels-eq1-la0-s0"].params["lookahead_ms"] == 0.0
    assert jobs["labels-eq2-la-est-s0"].params["lookahead_ms"] == "auto"
    assert jobs["eq1-lookahead-s0"].deps == ("labels-eq1-la-est-s0",)
    assert jobs["eq1-s0"].params["law"] == "eq1" and jobs["eq1-s0"].params["matched"] == "base-eq1"
    assert jobs["base-eq2-s0"].params["law"] == "eq2"


def test_batch_and_multi_batch_plans():
    jobs = by_name(
        plan_jobs(AblationConfig(study="batch-size", episodes=50, cumulative=False), ctx())
    )
    small, one = jobs["small-batches-s0"].params, jobs["one-batch-s0"].params
    assert (small["warmup"], small["batch_size"], small["rounds"]) == (20, 10, 4)
    assert (one["batch_size"], one["rounds"]) == (50, 1) and small["cumulative"] is False


def test_batch_size_has_the_papers_newest_batch_only_arm_whatever_cumulative_says():
    """The paper's small-batch arm (§5.5): each update on the newest batch only; the
    cumulative arm beside it, and the same rounds and collection seeds in both."""
    for cumulative in (True, False):
        cfg = AblationConfig(study="batch-size", episodes=50, cumulative=cumulative)
        jobs = by_name(plan_jobs(cfg, ctx()))
        assert {j.variant for j in jobs.values()} == {
            "base",
            "one-batch",
            "small-batches",
            "small-batches-newest",
        }
        newest, small = jobs["small-batches-newest-s0"], jobs["small-batches-s0"]
        assert newest.kind == "dagger-eval" and newest.params["cumulative"] is False
        assert newest.params["finetune"] is True and "finetune" not in small.params
        assert small.params["cumulative"] is cumulative
        same = ("rounds", "batch_size", "warmup", "collect_seed", "whole_episode", "matched")
        assert {k: newest.params[k] for k in same} == {k: small.params[k] for k in same}
    pruned = plan_jobs(AblationConfig(study="batch-size", variants=["small-batches-newest"]), ctx())
    assert {j.name for j in pruned} == {"base-s0", "small-batches-newest-s0"}
    jobs = by_name(plan_jobs(AblationConfig(study="multi-batch", rounds=3), ctx()))
    assert jobs["dagger-s0"].params["rounds"] == 3
    assert [jobs[f"{v}-s0"].params["residual"] for v in ("1-batch", "2-batches", "3-batches")] == [
        f"@dagger-s0.models.{r}" for r in range(3)
    ]


def test_variant_subset_prunes_unneeded_preparation():
    cfg = AblationConfig(study="main-comparison", variants=["takeover/retrain"])
    jobs = plan_jobs(cfg, ctx())
    assert {j.name for j in jobs} == {
        "base-s0",
        "collect-takeover-s0",
        "labels-takeover-s0",
        "takeover-retrain-s0",
    }


def test_bad_specs_name_the_key_and_the_valid_ones(tmp_path):
    def spec(text):
        p = tmp_path / "s.toml"
        p.write_text(text)
        return p

    with pytest.raises(SpecError, match=r"unknown key 'epochs'.*valid: study.*\[train\]"):
        load_spec(spec('study = "sampling"\nepochs = 3\n'))
    with pytest.raises(SpecError, match=r"belongs in the \[sizes\] section"):
        load_spec(spec('study = "sampling"\neval_episodes = 3\n'))
    with pytest.raises(
        SpecError, match=r"unknown key train\.lr; valid keys in \[train\]: residual_epochs"
    ):
        load_spec(spec('study = "sampling"\n[train]\nlr = 0.1\n'))
    with pytest.raises(SpecError, match=r"sizes\.episodes must be a int"):
        load_spec(spec('study = "sampling"\n[sizes]\nepisodes = "ten"\n'))
    with pytest.raises(SpecError, match=r"unknown ablation 'sample'; valid: sampling"):
        load_spec(spec('study = "sample"\n'))
    with pytest.raises(SpecError, match=r"missing key 'study'"):
        load_spec(spec("seeds = 2\n"))
    with pytest.raises(
        SpecError, match=r"unknown variant\(s\) 'fast'.*valid: uniform, around-onset, post-onset"
    ):
        load_spec(spec('study = "sampling"\nvariants = ["fast"]\n'))
    with pytest.raises(SpecError, match="not valid TOML"):
        load_spec(spec("study = \n"))


def test_cli_reports_a_bad_spec_and_a_missing_ray_clearly(tmp_path, monkeypatch):
    import sys

    from crdagger.cli.main import app

    def out(r):  # rich wraps long lines
        return plain(r.output)

    p = tmp_path / "bad.toml"
    p.write_text('study = "sampling"\n[sizes]\nepisodez = 3\n')
    r = CliRunner().invoke(app, ["ablate", "--spec", str(p)])
    assert r.exit_code == 2 and "unknown key sizes.episodez" in out(r) and "eval_episodes" in out(r)
    r = CliRunner().invoke(
        app, ["ablate", "policy-head", "--spec", str(EXPERIMENTS / "sampling.toml")]
    )
    assert r.exit_code == 2 and "'sampling' spec, not 'policy-head'" in out(r)
    monkeypatch.setitem(sys.modules, "ray", None)  # as if Ray were not installed
    r = CliRunner().invoke(app, ["ablate", "sampling", "--executor", "ray", "--no-track"])
    assert r.exit_code == 2 and "pip install ray" in out(r)


def test_retrain_trains_from_scratch_at_the_base_learning_rate():
    from crdagger.studies.ablate.jobs import _fit
    from crdagger.studies.pipeline import PipelineConfig
    from crdagger.training.fit import FitConfig

    cfg = AblationConfig(
        study="update-method",
        task="book-flip",
        retrain_epochs=7,
        finetune_epochs=3,
        residual_epochs=5,
    )
    retrain, finetune = _fit(cfg, "retrain", 2), _fit(cfg, "finetune", 2)
    base_lr = PipelineConfig(task="book-flip").base_lr  # the task's measured base lr, 1e-3
    assert (retrain.lr, retrain.epochs, retrain.seed) == (base_lr, 7, 2) and base_lr == 1e-3
    assert (finetune.lr, finetune.epochs) == (FitConfig.lr, 3)  # small steps from the base
    residual = _fit(cfg, "compliant-residual", 2)
    assert (residual.epochs, residual.warmup_steps, residual.ema) == (5, 50, False)


def test_a_study_trains_each_method_with_the_one_recipe():
    """The studies' fit configs are :func:`default_fit`'s at the study's sizes, so a residual
    from ``crdagger train``, ``crdagger dagger`` or the pipeline is trained as in a study."""
    from crdagger.studies.ablate.jobs import _fit
    from crdagger.training.methods import default_fit

    cfg = AblationConfig(
        study="update-method",
        task="gear-insert",
        batch_size=64,
        residual_epochs=5,
        retrain_epochs=7,
    )
    for method, epochs in (
        ("compliant-residual", 5),
        ("residual", 5),
        ("retrain", 7),
        ("base", 7),  # the force base, from scratch
        ("finetune-kl", cfg.finetune_epochs),
    ):
        want = default_fit("gear-insert", method, epochs=epochs, seed=1, batch_size=64)
        assert _fit(cfg, method, 1) == want, method


def test_cli_names_a_spec_file_that_is_not_utf8(tmp_path):
    from crdagger.cli.main import app

    p = tmp_path / "bad.toml"
    p.write_bytes('description = "Übung"\nstudy = "sampling"\n'.encode("latin-1"))
    r = CliRunner().invoke(app, ["ablate", "sampling", "--spec", str(p), "--no-track"])
    out = " ".join(r.output.split())
    assert r.exit_code == 2, r.output
    assert r.exception is None or isinstance(r.exception, SystemExit)
    assert f"{p}: not valid TOML: byte 15 is not UTF-8 (0xdc)" in out


def test_epochs_left_open_come_from_the_task():
    from crdagger.studies.ablate.driver import resolve_task_sizes

    book = resolve_task_sizes(AblationConfig(study="update-method", task="book-flip"))
    assert (book.residual_epochs, book.retrain_epochs) == (40, 30)  # the book's measured sizes
    gear = resolve_task_sizes(AblationConfig(study="update-method", task="gear-insert"))
    assert (gear.residual_epochs, gear.retrain_epochs) == (40, 90)
    mine = resolve_task_sizes(
        AblationConfig(study="update-method", task="book-flip", retrain_epochs=7)
    )
    assert (mine.residual_epochs, mine.retrain_epochs) == (40, 7)  # a spec or flag wins


def test_cli_runs_two_child_runs_at_once_unless_the_option_or_the_spec_says(tmp_path, monkeypatch):
    """The CLI's default (2, one per core: each child trains on one thread); the library's
    AblationConfig stays 1 (inline)."""
    import crdagger.studies.ablate as ablate_mod
    from crdagger.cli.main import app
    from crdagger.studies.specs import SpecError

    seen = []

    def capture(cfg, *a, **k):  # only the CLI's resolution is under test here
        seen.append(cfg.workers)
        raise SpecError("stop here")

    monkeypatch.setattr(ablate_mod, "run_ablation", capture)
    spec = tmp_path / "one.toml"
    spec.write_text('study = "sampling"\nworkers = 1\n')
    plain_spec = tmp_path / "plain.toml"
    plain_spec.write_text('study = "sampling"\n')
    for args in (
        ["ablate", "sampling", "--no-track"],
        ["ablate", "sampling", "--workers", "3", "--no-track"],
        ["ablate", "--spec", str(spec), "--no-track"],
        ["ablate", "--spec", str(plain_spec), "--no-track"],
    ):
        r = CliRunner().invoke(app, args)
        assert r.exit_code == 2 and "stop here" in plain(r.output), r.output
    assert seen == [2, 3, 1, 2]
    assert AblationConfig(study="sampling").workers == 1
