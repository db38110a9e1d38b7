"""`crdagger pipeline` end to end in a tiny configuration (real code, tiny sizes), resumable,
with every step a child run of one MLflow parent run."""

import json
import re
from pathlib import Path

from typer.testing import CliRunner

from crdagger.cli.main import app
from crdagger.studies.pipeline import STEPS, PipelineConfig, PipelineState, new_state, run_pipeline
from crdagger.tracking import get_tracker


def test_pipeline_end_to_end_with_tracking_and_resume(tmp_path, monkeypatch):
    monkeypatch.setenv("CRDAGGER_HOME", str(tmp_path))
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/mlflow.db")
    cfg = PipelineConfig(
        task="gear-insert",
        demos=3,
        base_epochs=1,
        # two whole-episode corrections among four: a one-epoch base can make one hit hard
        # enough to be stored flagged (F/T spikes) and skipped, and the delta ones leave
        # correction-free samples for the latency estimate
        corrections=4,
        whole_episode=2,
        residual_epochs=1,
        eval_episodes=2,
        workers=1,
        fit_threads=2,
    )
    state = new_state(cfg)
    tracker = get_tracker()

    class Stop(Exception):
        pass

    def stop_after_corrections(step, msg):
        if step == "residual" and msg == "running":
            raise Stop

    try:
        run_pipeline(cfg, state, tracker, on_step=stop_after_corrections)
    except Stop:
        pass
    saved = PipelineState.load(state.directory)
    assert list(saved.outputs) == ["demos", "base", "eval-base", "corrections"]
    first = dict(saved.outputs)
    # Resume through the CLI: finished steps are not redone, the rest completes.
    r = CliRunner().invoke(
        app, ["pipeline", "--task", "gear-insert", "--resume", str(state.directory), "--json"]
    )
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert set(d["outputs"]) == set(STEPS)
    for k in first:
        assert d["outputs"][k]["path"] == first[k]["path"]
    for model in ("base", "residual"):  # both trainings ran with the pipeline's threads
        req = json.loads((Path(d["outputs"][model]["path"]) / "train_request.json").read_text())
        assert req["fit"]["num_threads"] == 2
    final = d["outputs"]["eval"]["summary"]
    assert set(final) == {"base + compliant residual", "base"}
    children = get_tracker().children(d["parent_run_id"])
    assert {f"{s}-gear-insert" for s in STEPS} <= set(children)
    # a resumed pipeline keeps (and says) the sizes it started with
    assert d["sizes"]["base_epochs"] == {"value": 1, "from": f"resumed {state.directory}"}
    r = CliRunner().invoke(app, ["pipeline", "--resume", str(state.directory)])
    assert r.exit_code == 0, r.output
    out = " ".join(r.output.split())
    assert "sizes for gear-insert: demos 3 (resumed" in out and "base_epochs 1 (resumed" in out
    # the final table gives each rate as successes/n with its Wilson interval
    assert "Wilson 95% CI" in out and re.search(r"\b[0-2]/2 (0|50|100)% \[\d+%, \d+%\]", out)


def test_pipeline_spec_is_validated(tmp_path):
    from crdagger.studies.pipeline import load_pipeline_spec

    good = tmp_path / "p.toml"
    good.write_text('task = "book-flip"\nquick = true\ndemos = 7\n')
    cfg = load_pipeline_spec(good)
    assert (cfg.task, cfg.demos, cfg.corrections) == ("book-flip", 7, 12)
    assert cfg.whole_episode == 0  # book-flip decomposes with zero-label
    bad = tmp_path / "b.toml"
    bad.write_text('task = "gear-insert"\ndemo = 3\n')
    r = CliRunner().invoke(app, ["pipeline", "--spec", str(bad), "--no-track"])
    assert r.exit_code == 2 and "unknown keys ['demo']" in " ".join(r.output.split())


def test_repo_pipeline_specs_parse():
    from pathlib import Path

    from crdagger.studies.pipeline import load_pipeline_spec

    root = Path(__file__).resolve().parents[2] / "experiments"
    assert load_pipeline_spec(root / "pipeline.toml").demos == 150
    assert load_pipeline_spec(root / "quick" / "pipeline.toml").demos == 40
    small = load_pipeline_spec(root / "pipeline-book-small.toml")
    assert (small.task, small.demos, small.corrections, small.whole_episode) == (
        "book-flip",
        60,
        30,
        0,  # the book decomposes with zero-label: no whole-episode corrections
    )
    assert small.fit_threads == 2 and load_pipeline_spec(root / "pipeline.toml").fit_threads == 1


def test_pipeline_sizes_are_the_tasks_measured_ones_unless_a_spec_or_flag_says_otherwise(tmp_path):
    """Planning only: which sizes a pipeline trains with, and where each one came from."""
    from pathlib import Path

    from crdagger.studies.pipeline import resolve_pipeline_config

    sizes = ("demos", "base_epochs", "base_lr", "corrections", "residual_epochs")

    def of(cfg):
        return tuple(getattr(cfg, k) for k in sizes)

    # measured: book 30 base epochs, gear 90 (docs/training.md); residuals 40 on both
    book, src = resolve_pipeline_config("book-flip")
    assert of(book) == (150, 30, 1e-3, 50, 40) and book.whole_episode == 0
    assert set(src.values()) == {"book-flip default"}
    gear, _ = resolve_pipeline_config("gear-insert")
    assert of(gear) == (150, 90, 1e-3, 50, 40) and gear.whole_episode == 15
    # the repo's spec is the gear's, but holds no task-measured sizes: --task book-flip trains 30
    repo = Path(__file__).resolve().parents[2] / "experiments" / "pipeline.toml"
    cfg, src = resolve_pipeline_config("book-flip", spec=repo)
    assert (cfg.task, cfg.base_epochs) == ("book-flip", 30)
    assert resolve_pipeline_config(None, spec=repo)[0].base_epochs == 90
    # a spec's size beats the task's, a flag beats the spec's; --quick beats the task's only
    spec = tmp_path / "p.toml"
    spec.write_text('task = "book-flip"\nbase_epochs = 12\ndemos = 9\n')
    cfg, src = resolve_pipeline_config(None, spec=spec, demos=4)
    assert (cfg.task, cfg.base_epochs, cfg.demos, cfg.residual_epochs) == ("book-flip", 12, 4, 40)
    assert (src["base_epochs"], src["demos"], src["residual_epochs"]) == (
        f"spec {spec}",
        "flag",
        "book-flip default",
    )
    cfg, src = resolve_pipeline_config("book-flip", quick=True, base_epochs=5)
    assert (cfg.demos, cfg.base_epochs, cfg.base_lr) == (40, 5, 1e-3)
    assert (src["demos"], src["base_epochs"], src["base_lr"]) == (
        "quick",
        "flag",
        "book-flip default",
    )


def test_pipeline_spec_that_is_not_utf8_is_a_clear_error(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_bytes('description = "Übung"\ntask = "gear-insert"\n'.encode("latin-1"))
    r = CliRunner().invoke(app, ["pipeline", "--spec", str(p), "--no-track"])
    assert r.exit_code == 2, r.output
    assert f"{p}: not valid TOML: byte 15 is not UTF-8" in " ".join(r.output.split())
