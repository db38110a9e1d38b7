"""An image study end to end in a tiny configuration (issue 15): two rendered gear demos, a
tiny image base, then ``update-method --obs image`` with the compliant residual and retrain:
the shared batch is collected with the camera, its labelled copy keeps the frames, the
residual trains through the base's frozen encoder, retrain builds an image network, and the
study's directory and report are the image study's own. Real MuJoCo rendering; skipped only
where no offscreen GL context can be created."""

from __future__ import annotations

import json

import pytest
from textutil import plain

from crdagger.studies.ablate import run_ablation
from crdagger.studies.specs import AblationConfig
from crdagger.tracking import get_tracker

pytestmark = pytest.mark.slow


@pytest.fixture
def image_home(tmp_path, monkeypatch, gl):
    from rollouts import tiny_base

    monkeypatch.setenv("CRDAGGER_HOME", str(tmp_path))
    monkeypatch.setenv("MLFLOW_DISABLE_TELEMETRY", "true")
    tiny_base(demos=2, batch_size=8, obs="image")
    return tmp_path


def test_an_image_update_method_study_runs_on_frames_and_is_kept_apart(image_home):
    from crdagger.data.store import EpisodeStore

    cfg = AblationConfig(
        study="update-method",
        task="gear-insert",
        obs="image",
        variants=["compliant-residual", "retrain"],
        episodes=1,
        eval_episodes=1,
        episode_s=2.0,
        residual_epochs=1,
        retrain_epochs=1,
        max_steps=2,
        batch_size=8,
        strategy="zero-label",
    )
    res = run_ablation(cfg, get_tracker(no_track=True))
    assert not res.failed, res.failed
    assert res.obs == "image" and "-image-" in res.directory.name
    stores = res.directory / "stores"
    for name in ("collect-shared", "labels-zero-label"):
        assert EpisodeStore.open(stores / f"{name}.zarr").image_shape == (96, 96, 3), name
    from crdagger.policies.checkpoint import read_checkpoint

    retrained = read_checkpoint(res.directory / "models" / "retrain-s0").model_config
    assert retrained["image_shape"] == [96, 96, 3]
    assert res.report_dir.name == "gear-insert-image"
    meta = json.loads((res.report_dir / "ablation.json").read_text())
    assert meta["obs"] == "image" and meta["config"]["obs"] == "image"
    arms = set(res.summary["arm"])
    assert {"base", "compliant-residual", "retrain"} <= arms
    from crdagger.studies.ablate import AblationState

    outputs = AblationState.load(res.directory).outputs
    for job in ("base-s0", "compliant-residual-s0", "retrain-s0"):  # evaluated on frames
        assert EpisodeStore.open(outputs[job]["eval_store"]).image_shape == (96, 96, 3), job

    # `report ablation` finds the image study with --obs image, and says how to make a low-dim one
    from typer.testing import CliRunner

    from crdagger.cli.main import app

    got = CliRunner().invoke(
        app, ["report", "ablation", "update-method", "--obs", "image", "--json", "--no-track"]
    )
    assert got.exit_code == 0, got.output
    assert json.loads(got.output)["out"] == str(res.report_dir / "paired")
    low = CliRunner().invoke(app, ["report", "ablation", "update-method", "--no-track"])
    assert low.exit_code == 2
    assert "run `crdagger ablate update-method --task gear-insert` first" in plain(low.output)
