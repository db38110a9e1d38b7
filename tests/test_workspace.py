"""``data/`` layout and "latest" resolution: only complete outputs are anybody's default."""

import json
import os
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from crdagger import workspace as ws
from crdagger.cli.main import app
from crdagger.data.store import EpisodeStore
from crdagger.data.synthetic import synthetic_episode


@pytest.fixture
def home(tmp_path, monkeypatch):
    monkeypatch.setenv("CRDAGGER_HOME", str(tmp_path))
    return tmp_path


def _store(path: Path, task: str, n: int = 1, mode: str = "expert") -> Path:
    """A store written by a command's session (so marked complete)."""
    with ws.store_session(path, task) as w:
        for k in range(n):
            kw = {"correction_s": None} if mode == "expert" else {"offset_m": (0, 0, 0.01)}
            w.append(synthetic_episode(seed=k, task=task, correction_mode=mode, obs_width=5, **kw))
    return path


def _model(path: Path) -> Path:
    """A checkpoint directory as a finished training run leaves it."""
    path.mkdir(parents=True)
    for f in ("config.json", "weights.pt", ws.COMPLETE_FILE):
        (path / f).write_text("{}")
    return path


def _flat(text: str) -> str:
    return " ".join(text.split())


def test_latest_and_default_task(home):
    assert ws.default_task() == ws.DEFAULT_TASK
    with pytest.raises(
        ws.MissingStepError, match="crdagger collect --mode expert --task book-flip"
    ):
        ws.latest_store("book-flip", "demos")
    a = _store(ws.new_store_path("book-flip", "demos"), "book-flip")
    time.sleep(0.002)
    b = _store(ws.new_store_path("book-flip", "demos"), "book-flip")
    _store(ws.new_store_path("book-flip", "corrections"), "book-flip", mode="delta")
    assert ws.latest_store("book-flip", "demos") == b and ws.stores("book-flip", "demos") == [a, b]
    assert ws.default_task() == "book-flip"
    with pytest.raises(ws.MissingStepError, match="crdagger train --method base --task book-flip"):
        ws.latest_model("book-flip", "base")
    m = _model(ws.new_model_dir("gear-insert", "compliant-residual"))
    assert ws.latest_model("gear-insert", "compliant-residual") == m
    assert ws.default_task() == "gear-insert"


def _train_base(data, out, **fit):
    from crdagger.training.fit import FitConfig
    from crdagger.training.methods import resolve_request, train

    cfg = FitConfig(**{"epochs": 4, "batch_size": 16, "checkpoint_every": 2, **fit})
    return train(resolve_request("base", task="synthetic", data=[data], out_dir=out, fit=cfg))


class _Kill:
    """Stands in for a SIGKILL between two optimiser steps."""

    def __init__(self, at):
        self.at = at

    def on_start(self, info): ...
    def on_eval(self, step, metrics): ...
    def on_checkpoint(self, step, path): ...
    def on_end(self, result): ...

    def on_step(self, step, metrics):
        if step == self.at:
            raise KeyboardInterrupt


def test_a_killed_base_train_is_not_the_latest_base_and_stays_resumable(home):
    from crdagger.training.fit import FitConfig
    from crdagger.training.methods import load_request, resolve_request, train

    demos = _store(home / "data/stores/synthetic/demos-20250101T000000000000Z.zarr", "synthetic", 3)
    done = ws.new_model_dir("synthetic", "base")
    _train_base(demos, done)
    assert ws.latest_model("synthetic", "base") == done
    cut = ws.new_model_dir("synthetic", "base")
    fit = FitConfig(epochs=4, batch_size=16, checkpoint_every=2)
    req = resolve_request("base", task="synthetic", data=[demos], out_dir=cut, fit=fit)
    with pytest.raises(KeyboardInterrupt):
        train(req, [_Kill(at=5)])
    assert (cut / "weights.pt").is_file()  # a checkpoint, but not a finished one
    assert ws.latest_model("synthetic", "base") == done
    os.rename(done, done.with_name("moved-away"))
    with pytest.raises(ws.MissingStepError) as e:
        ws.latest_model("synthetic", "base")
    assert f"crdagger train --resume {cut}" in str(e.value)
    train(load_request(cut), resume=True)
    assert ws.latest_model("synthetic", "base") == cut


def test_a_failed_train_leaves_nothing_that_eval_picks_up(home):
    from crdagger.training.fit import FitConfig
    from crdagger.training.methods import resolve_request, train

    corr = _store(home / "corr.zarr", "synthetic", 2, mode="delta")
    out = ws.new_model_dir("synthetic", "base")
    with pytest.raises(ValueError, match="no training episodes"):
        train(resolve_request("base", task="synthetic", data=[corr], out_dir=out, fit=FitConfig()))
    assert not out.exists()
    # What a failed train of an older version left: only train_request.json.
    left = ws.new_model_dir("gear-insert", "base")
    left.mkdir()
    (left / ws.REQUEST_FILE).write_text("{}")
    r = CliRunner().invoke(app, ["eval", "--task", "gear-insert", "--no-track"])
    assert r.exit_code == 2
    assert "not a checkpoint" not in r.output
    assert f"crdagger train --resume {left}" in _flat(r.output)
    assert "crdagger train --method base --task gear-insert" in _flat(r.output)


def test_a_failed_eval_leaves_no_store_and_the_default_task_stays(home):
    """`eval --task book-flip --policy <a gear checkpoint>` fails; it must not leave an empty
    book-flip store that makes book-flip the workspace's task."""
    import torch

    from crdagger.policies.checkpoint import save_policy
    from crdagger.policies.diffusion import DiffusionConfig, DiffusionPolicy
    from crdagger.sim.tasks import get_task

    gear = get_task("gear-insert")
    cfg = DiffusionConfig(
        obs_dim=gear.obs_dim, down_dims=(8, 16), encoder_hidden=(16,), embed_dim=8
    )
    torch.manual_seed(0)
    ckpt = ws.new_model_dir("gear-insert", "base")
    save_policy(
        ckpt,
        DiffusionPolicy(cfg),
        kind="diffusion",
        model_config=cfg,
        task="gear-insert",
        obs_spec={"width": gear.obs_dim},
        action_spec={},
        method="base",
        seed=0,
    )
    _store(ws.new_store_path("gear-insert", "demos"), "gear-insert")
    r = CliRunner().invoke(
        app, ["eval", "--task", "book-flip", "--policy", str(ckpt), "--workers", "1", "--no-track"]
    )
    assert r.exit_code == 2 and "trained for task 'gear-insert'" in _flat(r.output), r.output
    assert list((home / "data" / "stores" / "book-flip").glob("*")) == []
    assert ws.default_task() == "gear-insert"


def test_a_store_is_complete_only_once_its_session_ended_cleanly(home):
    p = ws.new_store_path("synthetic", "corrections")
    with pytest.raises(RuntimeError):
        with ws.store_session(p, "synthetic") as w:
            w.append(synthetic_episode(seed=0, task="synthetic", correction_mode="delta"))
            assert not ws.is_complete(p)  # being written
            raise RuntimeError("the collection failed after one episode")
    assert len(EpisodeStore.open(p)) == 1  # the episode is kept ...
    assert not ws.is_complete(p)  # ... but the store is nobody's default
    with pytest.raises(ws.MissingStepError, match="is unfinished"):
        ws.latest_store("synthetic", "corrections")
    with ws.store_session(p, "synthetic") as w:  # an append that ends cleanly completes it
        w.append(synthetic_episode(seed=1, task="synthetic", correction_mode="delta"))
    assert ws.latest_store("synthetic", "corrections") == p


def test_outputs_from_before_the_markers_keep_working(home, tmp_path):
    """A store with episodes whose writer let go, and a model directory whose run reached its
    last step, resolve as before; a killed writer's store and a killed run do not."""
    from crdagger.data.store import LOCK_FILE, STAGING_DIR

    def legacy_store(name: str, pid: str = "") -> Path:
        p = home / "data" / "stores" / "synthetic" / name
        s = EpisodeStore.create(p, "synthetic")  # the pre-marker way: no `complete` attr
        with s.writer() as w:
            w.append(synthetic_episode(seed=0, task="synthetic", correction_mode="expert"))
        (p / STAGING_DIR / LOCK_FILE).write_text(pid)
        assert "complete" not in EpisodeStore.open(p).attrs
        return p

    clean = legacy_store("demos-20250101T000000000000Z.zarr")
    legacy_store("demos-20250102T000000000000Z.zarr", pid="4242\n")  # killed while writing
    assert ws.latest_store("synthetic", "demos") == clean

    demos = _store(tmp_path / "demos.zarr", "synthetic", 3)
    finished = home / "data" / "models" / "synthetic" / "base-20250101T000000000000Z"
    _train_base(demos, finished)
    (finished / ws.COMPLETE_FILE).unlink()  # as a run of the older version left it
    killed = home / "data" / "models" / "synthetic" / "base-20250102T000000000000Z"
    with pytest.raises(KeyboardInterrupt):
        from crdagger.training.fit import FitConfig
        from crdagger.training.methods import resolve_request, train

        fit = FitConfig(epochs=4, batch_size=16, checkpoint_every=2)
        req = resolve_request("base", task="synthetic", data=[demos], out_dir=killed, fit=fit)
        train(req, [_Kill(at=5)])
    assert json.loads((killed / "config.json").read_text())["summary"]["step"] >= 1
    assert ws.latest_model("synthetic", "base") == finished
    early = home / "data" / "models" / "synthetic" / "base-20250103T000000000000Z"
    _train_base(demos, early, epochs=50, lr=0.5, early_stop_patience=1)
    (early / ws.COMPLETE_FILE).unlink()
    assert ws.is_complete(early) == (len((early / "loss.csv").read_text().splitlines()) - 1 < 50)
