"""`crdagger pipeline` end to end in a tiny configuration (real code, tiny sizes), resumable,
with every step a child run of one MLflow parent run."""

import json

from typer.testing import CliRunner

from crdagger.cli.main import app
from crdagger.studies.pipeline import STEPS, PipelineConfig, PipelineState, new_state, run_pipeline
from crdagger.tracking import get_tracker


def test_pipeline_end_to_end_with_tracking_and_resume(tmp_path, monkeypatch):
    monkeypatch.setenv("CRDAGGER_HOME", str(tmp_path))
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/mlflow.db")
    cfg = PipelineConfig(task="gear-insert", demos=3, base_epochs=1, corrections=2, residual_epochs=1, eval_episodes=2, workers=1)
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
    r = CliRunner().invoke(app, ["pipeline", "--task", "gear-insert", "--resume", str(state.directory), "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert set(d["outputs"]) == set(STEPS)
    for k in first:
        assert d["outputs"][k]["path"] == first[k]["path"]
    final = d["outputs"]["eval"]["summary"]
    assert set(final) == {"base + compliant residual", "base"}
    children = get_tracker().children(d["parent_run_id"])
    assert {f"{s}-gear-insert" for s in STEPS} <= set(children)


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
