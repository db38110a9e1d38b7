"""Exports completed (issue 17): the wrench mean per step, the final partial step, the labels,
the LeRobotDataset v3 layout read back, and the export's MLflow lineage."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import zarr
from typer.testing import CliRunner

from crdagger.cli import data as data_cli
from crdagger.data.decompose import DecomposeConfig, decompose_store
from crdagger.data.errors import MissingLabelsError
from crdagger.data.export import (
    ExportConfig,
    export_diffusion_policy,
    export_digest,
    export_lerobot,
)
from crdagger.data.store import EpisodeStore
from crdagger.data.synthetic import synthetic_episode

runner = CliRunner()
A, B = 2.0, 5.0  # contact fx = A + B t [N]: a ramp whose window means have a closed form


def _ramp_store(tmp_path, n=1, **kw):
    """Synthetic episodes whose contact and human fx are ramps (the wrist their sum)."""
    store = EpisodeStore.create(tmp_path / "ramp.zarr", task="synthetic")
    with store.writer() as w:
        for k in range(n):
            ep = synthetic_episode(seed=k, **kw)
            t = ep.streams["robot"]["t"]
            ep.streams["robot"]["wrench_contact"][:, 0] = A + B * t
            ep.streams["human_wrench"]["wrench"][:, 0] = 3.0 * t
            ep.streams["robot"]["wrench_wrist"][:, 0] = A + B * t + 3.0 * t
            w.append(ep)
    store.refresh()
    return store


def _dp(out):
    root = zarr.open_group(str(out), mode="r", zarr_format=2)
    return {k: root["data"][k][:] for k in root["data"].array_keys()}, root["meta/episode_ends"][:]


def test_wrench_is_the_mean_over_each_step_by_default(tmp_path):
    store = _ramp_store(tmp_path)
    data, ends = _dp(export_diffusion_policy(store.path, tmp_path / "mean.zarr").out)
    grid = np.arange(21) / 10.0
    # Step k > 0 averages the 50 samples of (t_k - 0.1, t_k], whose mean time is t_k - 0.049.
    expected = A + B * np.concatenate([[0.0], grid[1:] - 0.049])
    np.testing.assert_allclose(data["wrench"][:, 0], expected, rtol=0, atol=1e-9)
    np.testing.assert_allclose(data["wrench_wrist"][:, 0], expected + 3.0 * (expected - A) / B)
    last = export_diffusion_policy(
        store.path, tmp_path / "last.zarr", ExportConfig(wrench_agg="last")
    )
    data_last, _ = _dp(last.out)
    np.testing.assert_allclose(data_last["wrench"][:, 0], A + B * grid, atol=1e-9)
    # The point sample is B * 0.049 s = 0.245 N off the mean on this ramp.
    assert np.abs(data_last["wrench"][1:, 0] - data["wrench"][1:, 0]).max() == pytest.approx(
        0.245, abs=1e-9
    )
    with pytest.raises(ValueError, match="wrench_agg"):
        ExportConfig(wrench_agg="median")


def test_final_partial_step_is_kept(tmp_path):
    store = _ramp_store(tmp_path, duration_s=2.05)
    report = export_diffusion_policy(store.path, tmp_path / "dp.zarr")
    data, ends = _dp(report.out)
    assert ends.tolist() == [22] and report.steps == 22  # 0.0 .. 2.0 and the partial 2.1
    np.testing.assert_allclose(data["timestamp"][-2:], [2.0, 2.1])
    ep = synthetic_episode(seed=0, duration_s=2.05)
    np.testing.assert_allclose(data["action"][-1, :3], ep.streams["robot"]["pose_ref"][-1, :3])
    # Its window holds the 25 samples of (2.0, 2.05]: mean time 2.026 s.
    assert data["wrench"][-1, 0] == pytest.approx(A + B * 2.026, abs=1e-9)


def _labelled_store(make_store, n=2, person=False):
    store = make_store(
        n,
        with_residual=True,
        offset_m=(0.004, 0.0, 0.0),
        orientation_rotvec=(0.0, 0.0, 0.0),
        human_force_n=(0.0, 6.0, 0.0),
        contact_force_n=(0.0, 0.0, -4.0),
    )
    if person:  # a third episode corrected by a person in the viewer, not by the model
        with store.writer() as w:
            w.append(_person_episode())
        store.refresh()
    decompose_store(store.path, DecomposeConfig(lookahead_ms=0.0))
    store.refresh()
    return store


def test_include_labels(make_store, tmp_path):
    store = _labelled_store(make_store)
    out = tmp_path / "dp.zarr"
    report = export_diffusion_policy(store.path, out, ExportConfig(include=("labels",)))
    data, ends = _dp(out)
    new = {"delta_pose9", "label_wrench", "label_correction", "label_onset", "label_train",
           "label_zero", "human_wrench", "residual_action"}  # fmt: skip
    assert new <= set(data) and set(report.keys) == set(data)
    assert data["delta_pose9"].shape == (42, 9) and data["residual_action"].shape == (42, 5, 15)
    lab = store.read(1, "labels")
    rows = np.arange(21) * 50  # step k of a 500 Hz episode is robot row 50 k
    np.testing.assert_array_equal(data["delta_pose9"][21:], lab["delta_pose9"][rows])
    np.testing.assert_array_equal(data["label_wrench"][21:], lab["wrench"][rows])
    np.testing.assert_array_equal(data["label_correction"][21:], lab["correction"][rows])
    # Button held 0.8-1.6 s: one onset, on step 8; the correction covers steps 8..15.
    assert np.flatnonzero(data["label_onset"][:21]).tolist() == [8]
    assert np.flatnonzero(data["label_correction"][:21]).tolist() == list(range(8, 16))
    # The human pushes 6 N along y while the button is held; step 8's window has 1 sample of 50.
    np.testing.assert_allclose(data["human_wrench"][8, 1], 6.0 / 50)
    np.testing.assert_allclose(data["human_wrench"][9:16, 1], 6.0)
    attrs = zarr.open_group(str(out), mode="r", zarr_format=2).attrs
    assert attrs["labels"]["run"] and attrs["config"]["include"] == ["labels"]


def test_include_labels_without_labels_names_decompose(make_store, tmp_path):
    store = make_store(1)
    with pytest.raises(MissingLabelsError, match="crdagger decompose"):
        export_lerobot(store.path, tmp_path / "x", ExportConfig(include=("labels",)))
    res = runner.invoke(
        data_cli.app,
        ["export", str(store.path), "--out", str(tmp_path / "y.zarr"), "--include", "labels",
         "--no-track"],
    )  # fmt: skip
    assert res.exit_code == 2
    flat = " ".join(res.output.split())
    assert f"has no labels; run `crdagger decompose {store.path}`" in flat
    assert not (tmp_path / "y.zarr").exists() and not list(tmp_path.glob(".*exporting*"))


def _person_episode(**kw):
    ep = synthetic_episode(seed=7, success=False, **kw)
    ep.meta.extra["correction_source"] = "person"
    return ep


def test_lerobot_v3_layout_read_back_with_pyarrow(make_store, tmp_path):
    store = make_store(2, obs_width=3)
    with store.writer() as w:
        w.append(_person_episode(obs_width=3))
    store.refresh()
    out = tmp_path / "lr"
    report = export_lerobot(store.path, out)
    dp, ends = _dp(export_diffusion_policy(store.path, tmp_path / "dp.zarr").out)
    assert not (out / "videos").exists()
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 10
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, 63, 1)
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    feats = info["features"]
    assert feats["observation.state"] == {
        "dtype": "float32",
        "shape": [9],
        "names": ["x", "y", "z", "r11", "r21", "r31", "r12", "r22", "r32"],
    }
    assert feats["observation.wrench"]["shape"] == [6] and feats["action"]["shape"] == [9]
    assert feats["intervention"] == {"dtype": "bool", "shape": [1], "names": None}
    assert feats["correction_source"]["dtype"] == "string"
    assert feats["observation.environment_state"]["shape"] == [3]
    frames = pd.read_parquet(out / "data" / "chunk-000" / "file-000.parquet")
    assert list(frames.columns) == list(feats) and len(frames) == 63 == report.steps
    np.testing.assert_allclose(
        np.stack(frames["observation.state"]), dp["robot_eef_pose"], rtol=1e-6
    )
    np.testing.assert_allclose(np.stack(frames["observation.wrench"]), dp["wrench"], rtol=1e-6)
    np.testing.assert_allclose(np.stack(frames["action"]), dp["action"], rtol=1e-6)
    np.testing.assert_array_equal(frames["intervention"].to_numpy(), dp["correction"] == 1)
    np.testing.assert_allclose(frames["timestamp"], np.tile(np.arange(21) / 10, 3), atol=1e-6)
    assert frames["index"].tolist() == list(range(63))
    assert frames["episode_index"].tolist() == [0] * 21 + [1] * 21 + [2] * 21
    src = frames["correction_source"].to_numpy()
    on = frames["intervention"].to_numpy()
    assert set(src[on][:16]) == {"simulated-human"} and set(src[~on]) == {"none"}
    assert set(src[42:][on[42:]]) == {"person"}
    eps = pd.read_parquet(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    assert eps["episode_index"].tolist() == [0, 1, 2] and eps["length"].tolist() == [21] * 3
    assert eps["dataset_from_index"].tolist() == [0, 21, 42]
    assert eps["dataset_to_index"].tolist() == [21, 42, 63]
    assert eps["success"].tolist() == [True, True, False]
    assert eps["correction_source"].tolist() == ["simulated-human"] * 2 + ["person"]
    assert [list(t) for t in eps["tasks"]] == [["synthetic"]] * 3
    assert eps["data/chunk_index"].tolist() == [0] * 3 and eps["source_episode"].tolist() == [
        0,
        1,
        2,
    ]
    np.testing.assert_allclose(
        np.stack(eps["stats/observation.wrench/mean"])[2], dp["wrench"][42:].mean(axis=0)
    )
    tasks = pd.read_parquet(out / "meta" / "tasks.parquet")
    assert tasks.index.tolist() == ["synthetic"] and tasks["task_index"].tolist() == [0]
    stats = json.loads((out / "meta" / "stats.json").read_text())
    np.testing.assert_allclose(stats["observation.wrench"]["mean"], dp["wrench"].mean(axis=0))
    np.testing.assert_allclose(stats["action"]["max"], dp["action"].max(axis=0), rtol=1e-6)
    assert stats["intervention"]["count"] == [63] and "correction_source" not in stats
    assert set(stats["action"]) == {"min", "max", "mean", "std", "count", "q01", "q10", "q50",
                                    "q90", "q99"}  # fmt: skip
    with pytest.raises(ValueError, match="whole number"):
        export_lerobot(store.path, tmp_path / "lr2", ExportConfig(rate_hz=7.5))


def test_lerobot_opens_in_lerobot_dataset(make_store, tmp_path, monkeypatch):
    lerobot_dataset = pytest.importorskip(
        "lerobot.datasets.lerobot_dataset",
        reason="the lerobot package is not installed (its v3 releases need torch < 2.11; "
        "this project pins torch 2.13.0)",
    )
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    store = _labelled_store(make_store, person=True)
    out = tmp_path / "lr"
    export_lerobot(store.path, out, ExportConfig(include=("labels",)))
    dp, ends = _dp(
        export_diffusion_policy(
            store.path, tmp_path / "dp.zarr", ExportConfig(include=("labels",))
        ).out
    )
    ds = lerobot_dataset.LeRobotDataset("local/crdagger-export", root=out)
    assert (len(ds), ds.num_episodes, ds.fps) == (63, 3, 10)
    for k in range(len(ds)):
        f = ds[k]
        np.testing.assert_allclose(
            f["observation.state"].numpy(), dp["robot_eef_pose"][k], rtol=1e-6
        )
        np.testing.assert_allclose(f["observation.wrench"].numpy(), dp["wrench"][k], atol=1e-6)
        np.testing.assert_allclose(f["action"].numpy(), dp["action"][k], rtol=1e-6)
        np.testing.assert_allclose(f["delta_pose9"].numpy(), dp["delta_pose9"][k], atol=1e-6)
        assert bool(f["intervention"]) == bool(dp["correction"][k])
        assert f["task"] == "synthetic" and int(f["episode_index"]) == k // 21


def test_export_run_records_the_store_as_input_and_the_export_as_output(
    make_store, tmp_path, monkeypatch
):
    from crdagger.tracking import MlflowTracker
    from crdagger.tracking import tags as T
    from crdagger.tracking.step import store_digest

    monkeypatch.setenv("CRDAGGER_HOME", str(tmp_path / "home"))
    monkeypatch.delenv("CRDAGGER_NO_TRACK", raising=False)
    (tmp_path / "home" / "data").mkdir(parents=True)
    store = make_store(2)
    out = tmp_path / "lr"
    res = runner.invoke(data_cli.app, ["export", str(store.path), "--format", "lerobot",
                                       "--out", str(out)])  # fmt: skip
    assert res.exit_code == 0, res.output
    (run,) = MlflowTracker().find_runs("synthetic", f"tags.`{T.STEP}` = 'export'")
    inputs = {
        {t.key: t.value for t in di.tags}[T.DATASET_CONTEXT]: (di.dataset.name, di.dataset.digest)
        for di in run.inputs.dataset_inputs
    }
    digest = export_digest(out)
    assert inputs == {
        "training": ("s.zarr", store_digest(store.path)[:36]),
        "output": ("lr", digest[:36]),
    }
    assert run.data.tags[T.OUTPUT_DATASET] == str(out.resolve())
    assert run.data.tags[T.OUTPUT_DATASET_DIGEST] == digest
    assert run.data.params["format"] == "lerobot"
