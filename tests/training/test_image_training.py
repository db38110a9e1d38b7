"""Training on wrist-camera images (issue 15 item 3): base samples carry the image stream's
frames of the observation ticks, ``crdagger train --method base --obs image`` trains the image
base (and refuses a store without images, naming ``crdagger collect --obs image``), and a
residual over an image base embeds through its frozen image encoder, leaving it unchanged.

Synthetic stores with tiny (32 x 32) random frames for the mechanics; one test collects two real
gear-insert demos with ``--obs image`` (real MuJoCo rendering; skipped only where no offscreen GL
context can be created) and trains on them."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from textutil import plain
from typer.testing import CliRunner

from crdagger.cli.main import app
from crdagger.data.episode import Episode
from crdagger.data.store import EpisodeStore
from crdagger.data.synthetic import synthetic_episode
from crdagger.policies.base import BasePolicy, ObsFrames
from crdagger.policies.checkpoint import read_checkpoint
from crdagger.training.datasets import BaseDataset, EpisodeItem, SampleConfig, image_shape_of

HW = (32, 32)
FAST = ["--max-steps", "2", "--batch-size", "8", "--threads", "1", "--no-track", "--json"]


@pytest.fixture
def home(tmp_path, monkeypatch):
    monkeypatch.setenv("CRDAGGER_HOME", str(tmp_path))
    return tmp_path


def _image_store(path: Path, n: int = 2, mode: str = "expert", **kw) -> Path:
    """A synthetic store (obs width 5, 2 s at 10 Hz) whose episodes also have an ``image``
    stream of random 32 x 32 frames at the observation ticks."""
    store = EpisodeStore.create(path, task="synthetic")
    if mode == "expert":
        kw.setdefault("correction_s", None)
    with store.writer() as w:
        for k in range(n):
            ep = synthetic_episode(
                seed=k, task="synthetic", correction_mode=mode, obs_width=5, duration_s=2.0, **kw
            )
            t = ep.streams["obs"]["t"]
            rgb = np.random.default_rng(100 + k).integers(0, 256, (len(t), *HW, 3), np.uint8)
            w.append(Episode(meta=ep.meta, streams={**ep.streams, "image": {"t": t, "rgb": rgb}}))
    return path


class _Altered:
    """A real store whose camera frames read inverted (or at shifted times): everything else
    as stored."""

    def __init__(self, store, dt: float = 0.0):
        self._store, self._dt = store, dt

    def __getattr__(self, name):
        return getattr(self._store, name)

    def read(self, i, stream, fields=None):
        out = self._store.read(i, stream, fields) if fields else self._store.read(i, stream)
        if stream == "image":
            out = dict(out)
            out["rgb"] = 255 - np.asarray(out["rgb"])
            out["t"] = np.asarray(out["t"]) + self._dt
        return out


def test_base_samples_carry_the_frames_of_their_observation_ticks(tmp_path):
    store = EpisodeStore.open(_image_store(tmp_path / "img.zarr"))
    items = [EpisodeItem(store, i, "pose_ref") for i in store.episode_ids]
    ds = BaseDataset(items, SampleConfig(image=True))
    assert ds.image_shape == (*HW, 3)
    b = ds.batch(np.arange(len(ds)))
    assert b["image"].shape == (len(ds), 2, *HW, 3) and b["image"].dtype == torch.uint8
    frames = np.concatenate([store.read(i, "image")["rgb"] for i in store.episode_ids])
    n0 = store.rows(0, "obs")
    # Sample k of an episode: frames k-1, k (the first repeated at the start), as the obs rows.
    np.testing.assert_array_equal(b["image"][0].numpy(), frames[[0, 0]])
    np.testing.assert_array_equal(b["image"][5].numpy(), frames[[4, 5]])
    np.testing.assert_array_equal(b["image"][n0 + 3].numpy(), frames[[n0 + 2, n0 + 3]])
    assert "image" not in ds.batch(np.arange(3), images=False)
    assert "image" not in BaseDataset(items).batch(np.arange(3))  # a low-dim base ignores them
    assert ds.nbytes() >= frames.nbytes
    with pytest.raises(ValueError, match="its 20 image frames are not at its 20 observation ticks"):
        BaseDataset(
            [EpisodeItem(_Altered(store, dt=0.05), 0, "pose_ref")], SampleConfig(image=True)
        )
    assert image_shape_of([store]) == (*HW, 3)


def test_a_store_without_images_is_refused_naming_collect_obs_image(tmp_path, make_store):
    low = EpisodeStore.open(make_store(tmp_path / "low.zarr", n=2))
    with pytest.raises(ValueError, match=r"crdagger collect --obs image"):
        image_shape_of([low])
    with pytest.raises(ValueError, match=r"episode 0 .* no image stream.*collect --obs image"):
        BaseDataset([EpisodeItem(low, 0, "pose_ref")], SampleConfig(image=True))


def test_cli_trains_an_image_base_and_refuses_a_lowdim_store(home, make_store):
    img = _image_store(home / "img.zarr", n=3)
    r = CliRunner().invoke(
        app,
        [
            "train",
            "--method",
            "base",
            "--obs",
            "image",
            "--task",
            "synthetic",
            "--data",
            str(img),
            *FAST,
        ],
    )
    assert r.exit_code == 0, r.output
    ckpt = json.loads(r.stdout)["checkpoint"]
    info = read_checkpoint(ckpt)
    assert info.model_config["image_shape"] == [*HW, 3]
    assert info.obs_spec["image"] == {"source": "image/rgb", "shape": [*HW, 3], "dtype": "uint8"}
    policy = BasePolicy.load(ckpt, expect_task="synthetic")
    assert policy.image_shape == (*HW, 3)
    store = EpisodeStore.open(img)
    o, im = store.read(0, "obs")["obs"], store.read(0, "image")["rgb"]
    policy.reset()
    policy.observe(o[0], image=im[0])
    poses = policy.act(policy.observe(o[1], image=im[1]))
    assert poses.shape == (32, 4, 4) and np.isfinite(poses).all()

    low = make_store(home / "low.zarr", n=2)
    args = [
        "train",
        "--method",
        "base",
        "--obs",
        "image",
        "--task",
        "synthetic",
        "--data",
        str(low),
    ]
    r = CliRunner().invoke(app, [*args, *FAST])
    out = plain(r.output)
    assert r.exit_code == 2 and "no image stream" in out and "crdagger collect --obs image" in out
    assert "Traceback" not in out
    r = CliRunner().invoke(app, ["train", "--method", "residual", "--obs", "image", *FAST])
    assert r.exit_code == 2 and "--obs image builds a new base network" in plain(r.output)
    r = CliRunner().invoke(app, ["train", "--method", "base", "--obs", "rgb", *FAST])
    assert r.exit_code == 2 and "--obs must be one of lowdim, image" in plain(r.output)


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_the_residual_embeds_through_the_frozen_image_encoder(home):
    from crdagger.training.residual import ensure_labels
    from crdagger.training.residual_data import ResidualDataConfig, build_residual_data

    demos = _image_store(home / "demos.zarr", n=3)
    corr = _image_store(home / "corr.zarr", n=2, mode="delta", offset_m=(0, 0, 0.01))
    args = ["train", "--method", "base", "--obs", "image", "--task", "synthetic"]
    r = CliRunner().invoke(app, [*args, "--data", str(demos), *FAST])
    assert r.exit_code == 0, r.output
    base_dir = Path(json.loads(r.stdout)["checkpoint"])
    before = _digest(base_dir / "weights.pt")
    base = BasePolicy.load(base_dir)
    state = {k: v.clone() for k, v in base.model.state_dict().items()}

    # The embeddings are base.encode of each query's history, frames included.
    store = ensure_labels(corr, "whole-episode", 20.0)
    cfg = ResidualDataConfig(use_force=True)
    data = build_residual_data([store], base, cfg, "synthetic")
    obs, rgb = store.read(0, "obs"), store.read(0, "image")["rgb"]
    t0 = data.times_s[data.episode == 0][0]
    j = int(np.searchsorted(obs["t"], t0, side="right") - 1)
    h = np.clip([j - 1, j], 0, None)
    want = base.encode(ObsFrames(obs["obs"][h].astype(np.float32), rgb[h]))
    np.testing.assert_allclose(data.embedding[0].numpy(), want, rtol=1e-5, atol=1e-6)
    inverted = build_residual_data([_Altered(store)], base, cfg, "synthetic")
    assert (inverted.embedding - data.embedding).abs().max() > 1e-3  # the pixels are an input
    assert torch.equal(inverted.actions, data.actions)

    # Residual training leaves the base's weights (the image encoder among them) as they were.
    r = CliRunner().invoke(
        app,
        ["train", "--method", "compliant-residual", "--task", "synthetic", "--base", str(base_dir)]
        + ["--data", str(corr), "--lookahead-ms", "20", *FAST],
    )
    assert r.exit_code == 0, r.output
    assert _digest(base_dir / "weights.pt") == before
    after = BasePolicy.load(base_dir).model.state_dict()
    assert all(torch.equal(state[k], after[k]) for k in state)
    assert any(k.startswith("image_encoder.") for k in state)


def test_two_rendered_gear_demos_train_an_image_base(gl, tmp_path, monkeypatch):
    """``collect --obs image`` then ``train --obs image`` on real frames; the trained policy
    plans from the frames the runtime renders (fed as the stack will, from
    ``physics.episode["image"]``)."""
    monkeypatch.setenv("CRDAGGER_HOME", str(tmp_path))
    store = tmp_path / "demos.zarr"
    collect = ["collect", "--mode", "expert", "--task", "gear-insert", "--episodes", "2"]
    r = CliRunner().invoke(app, [*collect, "--obs", "image", "--out", str(store), "--no-track"])
    assert r.exit_code == 0, r.output
    assert EpisodeStore.open(store).image_shape == (96, 96, 3)
    args = ["train", "--method", "base", "--obs", "image", "--task", "gear-insert"]
    r = CliRunner().invoke(app, [*args, "--data", str(store), "--val-fraction", "0", *FAST])
    assert r.exit_code == 0, r.output
    policy = BasePolicy.load(json.loads(r.stdout)["checkpoint"], expect_task="gear-insert")
    assert policy.image_shape == (96, 96, 3)

    from crdagger.runtime.episode import RuntimeConfig, run_episode
    from crdagger.runtime.stack import PolicyStack
    from crdagger.sim.tasks import get_task

    task = get_task("gear-insert")
    stack = PolicyStack(policy, seed=0)
    cfg = RuntimeConfig(obs="image", duration_s=1.5, check_health=False)
    rec = run_episode(task, task.test_case(0), stack, seed=0, config=cfg)
    assert stack.n_base_calls == 2  # at 0 and 1.2 s, each from a history with frames
    assert isinstance(stack._hist, ObsFrames)
    np.testing.assert_array_equal(stack._hist.image[-1], rec.streams["image"]["rgb"][-1])
    # Evaluation renders the camera for an image base without being told, in lockstep too.
    from crdagger.evaluation.evaluate import EvalConfig, evaluate
    from crdagger.runtime.policies import PolicySpec

    ckpt = json.loads(r.stdout)["checkpoint"]
    rt = RuntimeConfig(duration_s=1.0, check_health=False)
    res = evaluate(task, PolicySpec(ckpt), EvalConfig(episodes=2, batch=2, runtime=rt))
    assert len(res.results) == 2
    assert np.isfinite(rec.streams["base_commands"]["poses"]).all()
