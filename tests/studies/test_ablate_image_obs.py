"""``crdagger ablate --obs image`` (issue 15): an image study collects with the wrist camera,
trains its from-scratch networks as image networks, refuses at plan time the inputs it cannot
use (a low-dim base, stores without frames) naming the fix, and is kept apart from the low-dim
study (its directory, ``--resume``, its report and its findings rows). Nothing trains here:
checkpoints are written with tiny stand-in weights (plan time reads only ``config.json``), the
stores are real but synthetic."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from textutil import plain
from typer.testing import CliRunner

from crdagger.data.episode import Episode
from crdagger.data.store import EpisodeStore
from crdagger.data.synthetic import synthetic_episode
from crdagger.policies.checkpoint import save_policy
from crdagger.studies import ablate
from crdagger.studies.ablate import StudyContext, plan_jobs
from crdagger.studies.ablate.plans import IMAGE_COLLECTING_KINDS
from crdagger.studies.specs import OBS_KINDS, AblationConfig, SpecError, parse_spec
from crdagger.tracking import get_tracker

SHAPE = [16, 16, 3]


def _ctx(image_shape=SHAPE, corrections: str | None = None) -> StudyContext:
    """No shared corrections store by default: the shared-store studies collect their own."""
    model = {"down_dims": [16, 32], "image_shape": image_shape}
    return StudyContext(
        task="gear-insert",
        directory="/tmp/x",
        base="/m/base",
        demos="/s/demos.zarr",
        corrections=corrections,
        base_model=model,
    )


def _checkpoint(path: Path, image_shape) -> Path:
    """A checkpoint whose config.json records ``image_shape`` (weights: a stand-in)."""
    return save_policy(
        path,
        torch.nn.Linear(1, 1),
        kind="diffusion",
        model_config={"obs_dim": 3, "image_shape": image_shape},
        task="gear-insert",
        obs_spec={},
        action_spec={},
        method="base",
        seed=0,
    )


def _store(path: Path, hw: tuple[int, int] | None) -> Path:
    """A real store of one synthetic episode, with ``hw`` frames (None: no image stream)."""
    ep = synthetic_episode(seed=0, task="synthetic", obs_width=3)
    if hw is not None:
        t = ep.streams["obs"]["t"][:4]
        rgb = np.random.default_rng(0).integers(0, 256, (len(t), *hw, 3), dtype=np.uint8)
        ep = Episode(meta=ep.meta, streams={**ep.streams, "image": {"t": t, "rgb": rgb}})
    store = EpisodeStore.create(path, task="synthetic")
    with store.writer() as w:
        w.append(ep)
    return path


# ------------------------------------------------------------------------- config and spec


def test_obs_defaults_to_lowdim_is_validated_and_is_part_of_the_identity():
    from crdagger.runtime.episode import OBS_KINDS as RUNTIME_OBS

    assert OBS_KINDS == RUNTIME_OBS  # the study's kinds are the runtime's
    assert AblationConfig(study="update-method").obs == "lowdim"
    with pytest.raises(SpecError, match="obs must be one of lowdim, image, got 'rgb'"):
        AblationConfig(study="update-method", obs="rgb")
    a = AblationConfig(study="update-method").identity()
    b = AblationConfig(study="update-method", obs="image").identity()
    assert a["obs"] == "lowdim" and b["obs"] == "image"  # --resume tells them apart
    kw = parse_spec({"study": "update-method", "obs": "image"})
    assert AblationConfig(**kw).obs == "image"
    with pytest.raises(SpecError, match="obs must be a str"):
        parse_spec({"study": "update-method", "obs": 1})


# ------------------------------------------------------------------------- plans


@pytest.mark.parametrize(
    "study", ["update-method", "base-quality", "correction-method", "multi-batch"]
)
def test_an_image_study_collects_with_the_camera_and_trains_image_networks(study):
    jobs = plan_jobs(AblationConfig(study=study, obs="image", episodes=4), _ctx())
    collecting = [j for j in jobs if j.kind in IMAGE_COLLECTING_KINDS]
    assert collecting, "every one of these studies collects"
    assert all(j.params["obs"] == "image" for j in collecting)
    for j in jobs:  # retrain and base-quality's bases: the base's image network
        if "model" in j.params:
            assert j.params["model"]["image_shape"] == SHAPE, j.name
    assert any("model" in j.params for j in jobs) == (study in ("update-method", "base-quality"))


def test_a_lowdim_plan_is_unchanged_by_obs():
    for study in ("update-method", "base-quality", "correction-method", "batch-size"):
        jobs = plan_jobs(AblationConfig(study=study, episodes=4), _ctx(image_shape=None))
        assert not any("obs" in j.params for j in jobs), study


def test_an_image_study_refuses_to_retrain_a_network_without_images():
    with pytest.raises(SpecError, match=r"retrain-s0 .*--obs image"):
        plan_jobs(AblationConfig(study="update-method", obs="image"), _ctx(image_shape=None))


def test_collect_and_dagger_jobs_pass_obs_to_the_runtime():
    from crdagger.studies.ablate.jobs import _runtime

    cfg = AblationConfig(study="tracking", episode_s=2.0)
    rt = _runtime(cfg, "eq1", "image")
    assert (rt.obs, rt.duration_s, rt.admittance.law) == ("image", 2.0, "eq1")
    assert _runtime(cfg, None).obs == "lowdim"


# ------------------------------------------------------------------------- plan-time refusals


@pytest.fixture
def workspace(tmp_path, monkeypatch):
    monkeypatch.setenv("CRDAGGER_HOME", str(tmp_path))
    monkeypatch.setenv("CRDAGGER_NO_TRACK", "1")
    return tmp_path


def _run(cfg):
    return ablate.run_ablation(cfg, get_tracker(no_track=True))


def test_an_image_study_refuses_a_lowdim_base_naming_the_fix_and_leaves_no_directory(workspace):
    base = _checkpoint(workspace / "lowdim-base", None)
    corr = _store(workspace / "corr.zarr", (16, 16))
    cfg = AblationConfig(
        study="sampling", task="gear-insert", obs="image", base=str(base), corrections=str(corr)
    )
    with pytest.raises(SpecError) as e:
        _run(cfg)
    msg = str(e.value)
    assert "is a low-dim policy" in msg and str(base) in msg
    assert "crdagger collect --mode expert --task gear-insert --episodes 150 --obs image" in msg
    assert "crdagger train --method base --task gear-insert --obs image" in msg
    assert not (workspace / "data" / "ablations").exists() or not any(
        (workspace / "data" / "ablations").iterdir()
    )


def test_a_lowdim_study_refuses_an_image_base(workspace):
    base = _checkpoint(workspace / "image-base", SHAPE)
    corr = _store(workspace / "corr.zarr", None)
    cfg = AblationConfig(
        study="sampling", task="gear-insert", base=str(base), corrections=str(corr)
    )
    with pytest.raises(SpecError, match="is an image policy.*--obs image"):
        _run(cfg)


def test_each_study_takes_the_newest_base_of_its_own_kind(workspace):
    """Training an image base does not hide the low-dim one from low-dim studies (and back)."""
    from crdagger import workspace as ws
    from crdagger.studies.ablate.plans import _latest_base

    lowdim = _checkpoint(ws.new_model_dir("gear-insert", "base"), None)
    assert _latest_base("gear-insert", "image") == lowdim  # none of its kind: the newest
    image = _checkpoint(ws.new_model_dir("gear-insert", "base"), SHAPE)
    assert ws.latest_model("gear-insert", "base") == image
    assert _latest_base("gear-insert", "lowdim") == lowdim
    assert _latest_base("gear-insert", "image") == image
    corr = _store(workspace / "corr.zarr", None)
    cfg = AblationConfig(study="sampling", task="gear-insert", corrections=str(corr))
    ctx = ablate.resolve_context(cfg, workspace / "study")
    assert ctx.base == str(lowdim.resolve())


def test_an_image_study_refuses_stores_without_frames_or_at_another_size(workspace):
    base = _checkpoint(workspace / "image-base", SHAPE)
    no_frames = _store(workspace / "corr.zarr", None)
    cfg = AblationConfig(
        study="sampling",
        task="gear-insert",
        obs="image",
        base=str(base),
        corrections=str(no_frames),
    )
    with pytest.raises(SpecError, match=r"corr\.zarr has no image stream.*--obs image"):
        _run(cfg)
    big = _store(workspace / "big.zarr", (32, 32))
    demos = _store(workspace / "demos.zarr", (16, 16))
    cfg = AblationConfig(
        study="update-method",
        task="gear-insert",
        obs="image",
        base=str(base),
        corrections=str(demos),
        demos=str(big),
    )
    with pytest.raises(
        SpecError, match=r"big\.zarr holds \(32, 32, 3\) frames, the base sees \(16, 16, 3\)"
    ):
        _run(cfg)


def test_image_inputs_resolve_and_the_base_architecture_carries_the_frames(workspace):
    base = _checkpoint(workspace / "image-base", SHAPE)
    store = _store(workspace / "s.zarr", (16, 16))
    cfg = AblationConfig(
        study="update-method",
        task="gear-insert",
        obs="image",
        base=str(base),
        corrections=str(store),
        demos=str(store),
    )
    ctx = ablate.resolve_context(cfg, workspace / "study")
    assert ctx.base_model["image_shape"] == SHAPE
    jobs = {j.name: j for j in plan_jobs(cfg, ctx)}
    assert jobs["retrain-s0"].params["model"]["image_shape"] == SHAPE


# ------------------------------------------------------------------------- kept apart


def test_image_studies_have_their_own_directory_resume_and_report(workspace):
    from crdagger.studies.ablate.driver import AblationState, latest_state, report_dir

    root = workspace / "data" / "ablations"
    for name, obs, task in (
        ("update-method-gear-insert-20260101T000000000000Z", "lowdim", "gear-insert"),
        ("update-method-gear-insert-image-20260102T000000000000Z", "image", "gear-insert"),
        ("update-method-gear-insert-nomesh-20260103T000000000000Z", "lowdim", "gear-insert-nomesh"),
    ):
        (root / name).mkdir(parents=True)
        AblationState(
            directory=root / name, config={"study": "update-method", "task": task, "obs": obs}
        ).save()
    assert latest_state("update-method", "gear-insert").directory.name.endswith(
        "20260101T000000000000Z"
    )
    assert "-image-" in latest_state("update-method", "gear-insert", "image").directory.name
    assert (
        latest_state("update-method", "gear-insert-nomesh").config["task"] == "gear-insert-nomesh"
    )
    assert report_dir("update-method", "gear-insert").name == "gear-insert"
    assert report_dir("update-method", "gear-insert", "image").name == "gear-insert-image"


def test_findings_rows_keep_image_studies_apart(tmp_path):
    from crdagger.reports.findings import StudyRun, findings_rows

    runs = [
        StudyRun(tmp_path / "a", "update-method", "gear-insert", None, ()),
        StudyRun(tmp_path / "b", "update-method", "gear-insert", None, (), obs="image"),
    ]
    rows = [
        r
        for r in findings_rows(runs)
        if r["study"] == "update-method" and r["task"] == "gear-insert"
    ]
    by_obs = {}
    for r in rows:
        by_obs.setdefault(r["obs"], []).append(r)
    assert set(by_obs) == {"lowdim", "image"}
    assert all(r["command"].endswith("--obs image") for r in by_obs["image"])
    assert not any("--obs" in r["command"] for r in by_obs["lowdim"])
    assert all(r["recorded"] is None for r in by_obs["image"])  # recorded numbers are low-dim


# ------------------------------------------------------------------------- CLI


def test_cli_parses_obs_and_refuses_a_bad_one(workspace):
    from crdagger.cli.main import app

    runner = CliRunner()
    res = runner.invoke(app, ["ablate", "update-method", "--obs", "rgb", "--no-track"])
    assert res.exit_code == 2
    assert "obs must be one of lowdim, image, got 'rgb'" in plain(res.output)
    base = _checkpoint(workspace / "lowdim-base", None)
    corr = _store(workspace / "corr.zarr", (16, 16))
    spec = workspace / "s.toml"
    spec.write_text(
        f'study = "sampling"\ntask = "gear-insert"\n[inputs]\nbase = "{base}"\ncorrections = "{corr}"\n'
    )
    try:
        from crdagger.sim.camera import get_renderer

        get_renderer()
    except RuntimeError as e:
        pytest.skip(f"no offscreen GL: the CLI refuses --obs image before planning ({e})")
    res = runner.invoke(app, ["ablate", "--spec", str(spec), "--obs", "image", "--no-track"])
    assert res.exit_code == 2
    assert "--obs image needs an image base" in plain(res.output)
