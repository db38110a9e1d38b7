"""A residual started from an earlier residual (``init_residual``, a finetune): it starts from
that checkpoint's weights and normalisers, records it in its lineage and train_request.json,
refuses a checkpoint that does not fit by naming the mismatch; and the DAgger rounds'
``finetune`` trains round 1 from round 0's residual on the newest store only."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from textutil import plain
from typer.testing import CliRunner

from crdagger.data.store import EpisodeStore
from crdagger.data.synthetic import synthetic_episode
from crdagger.policies.checkpoint import CheckpointError, read_checkpoint
from crdagger.training.fit import FitConfig
from crdagger.training.methods import TrainRequest, load_request, resolve_request, train

NORMALISERS = ("pose_mean", "pose_std", "wrench_std", "action_mean", "action_std")


@pytest.fixture
def home(tmp_path, monkeypatch):
    monkeypatch.setenv("CRDAGGER_HOME", str(tmp_path))
    return tmp_path


def _store(path: Path, mode: str = "expert", **kw) -> Path:
    """3 synthetic episodes (as tests/training/conftest.py's make_store)."""
    store = EpisodeStore.create(path, task="synthetic")
    if mode == "expert":
        kw["correction_s"] = None
    with store.writer() as w:
        for k in range(3):
            w.append(
                synthetic_episode(
                    seed=k,
                    task="synthetic",
                    correction_mode=mode,
                    obs_width=5,
                    duration_s=2.0,
                    **kw,
                )
            )
    return path


def _base(home: Path, name: str, seed: int = 0) -> Path:
    demos = _store(home / f"demos-{name}.zarr")
    req = resolve_request(
        "base",
        task="synthetic",
        data=[demos],
        out_dir=home / name,
        fit=FitConfig(max_steps=2, batch_size=16, seed=seed),
    )
    train(req)
    return req.out_dir


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """A tiny base, two correction batches (different offsets: different label statistics)
    and a residual trained on the first; built once for the module (the tests only read them
    and write their runs elsewhere)."""
    d = tmp_path_factory.mktemp("warm-start")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        base = _base(d, "base")
        first = _store(d / "c0.zarr", mode="delta", offset_m=(0, 0, 0.01))
        second = _store(d / "c1.zarr", mode="delta", offset_m=(0.02, 0, 0.03))
        r0 = train(_request(first, base, d / "r0", seed=1)).out_dir  # other initial weights
        other_base = _base(d, "other-base", seed=1)
    finally:
        torch.set_num_threads(threads)
    return base, first, second, r0, other_base


def _request(store, base, out, init=None, lr=3e-4, seed=0, method="compliant-residual", **options):
    fit = FitConfig(epochs=1, batch_size=16, warmup_steps=1, ema=False, lr=lr, seed=seed)
    return TrainRequest(
        method=method,
        task="synthetic",
        data=(store,),
        out_dir=out,
        base=base,
        fit=fit,
        options={"lookahead_ms": 20.0, **options},
        init_residual=init,
    )


def _weights(d: Path) -> dict[str, torch.Tensor]:
    return torch.load(d / "weights.pt", weights_only=True)


def test_a_warm_started_residual_starts_from_the_checkpoints_weights_and_normalisers(home, inputs):
    base, _, second, r0, _ = inputs
    # lr 1e-12: an Adam step moves each weight by ~lr, so what is saved is the start itself.
    warm = train(_request(second, base, home / "warm", init=r0, lr=1e-12)).out_dir
    cold = train(_request(second, base, home / "cold", lr=1e-12)).out_dir
    w0, ww, wc = _weights(r0), _weights(warm), _weights(cold)
    trained = [k for k in w0 if k not in NORMALISERS]
    assert all(torch.allclose(ww[k], w0[k], rtol=0, atol=1e-9) for k in trained)
    assert not all(torch.allclose(wc[k], w0[k], atol=1e-3) for k in trained)  # not by chance
    # The normalisers are the initial checkpoint's, not refit on the new batch (which has
    # other statistics: the from-scratch run's).
    assert all(torch.equal(ww[k], w0[k]) for k in NORMALISERS)
    assert not torch.allclose(wc["action_mean"], w0["action_mean"])


def test_a_finetune_trains_from_there_and_records_the_chain_in_its_lineage(home, inputs):
    base, first, second, r0, _ = inputs
    # lookahead 'auto' with an initial residual: its look-ahead (20 ms), not an estimate.
    r1 = train(_request(second, base, home / "r1", init=r0, lookahead_ms="auto")).out_dir
    assert not all(torch.allclose(_weights(r1)[k], _weights(r0)[k]) for k in _weights(r0))
    info = read_checkpoint(r1)
    assert info.raw["residual_timing"]["lookahead_s"] == pytest.approx(0.02)
    assert [Path(d["path"]) for d in info.data] == [second.resolve()]  # this run's data only
    lineage = info.raw["init_residual"]
    assert Path(lineage["path"]) == r0.resolve() and lineage["method"] == "compliant-residual"
    assert [Path(d["path"]) for d in lineage["data"]] == [first.resolve()]
    assert lineage["init_residual"] is None  # r0 was trained from scratch
    assert read_checkpoint(r0).raw["init_residual"] is None
    request = json.loads((r1 / "train_request.json").read_text())
    assert request["init_residual"] == str(r0)
    assert load_request(r1).init_residual == r0
    r2 = train(_request(first, base, home / "r2", init=r1)).out_dir
    chain = read_checkpoint(r2).raw["init_residual"]
    assert Path(chain["path"]) == r1.resolve()
    assert Path(chain["init_residual"]["path"]) == r0.resolve()


def test_train_requests_saved_before_init_residual_still_load(home, inputs):
    base, first, _, r0, _ = inputs
    saved = json.loads((r0 / "train_request.json").read_text())
    assert saved["init_residual"] is None
    del saved["init_residual"]  # as written before the field existed
    old = TrainRequest.from_json(saved)
    assert old.init_residual is None and old.data == (first,)
    again = _request(first, base, home / "x", init=str(r0))
    assert TrainRequest.from_json(again.to_json()) == again and again.init_residual == r0


def test_an_initial_residual_that_does_not_fit_is_refused_by_name(home, inputs):
    base, _, second, r0, other_base = inputs
    wrong_task = home / "wrong-task"
    shutil.copytree(r0, wrong_task)
    cfg = json.loads((wrong_task / "config.json").read_text())
    (wrong_task / "config.json").write_text(json.dumps({**cfg, "task": "book-flip"}))
    cases = [
        (home / "nothing", base, {}, "initial residual: .*nothing is not a checkpoint directory"),
        (base, base, {}, "holds a 'diffusion' model \\(base\\), not a residual"),
        (wrong_task, base, {}, "was trained for task 'book-flip', not 'synthetic'"),
        (r0, other_base, {}, "was trained over base .*base, not .*other-base"),
        (r0, base, {"method": "residual"}, "--method compliant-residual, not residual"),
        (
            r0,
            base,
            {"head": "gaussian"},
            "another model config .*head 'mlp' \\(this run: 'gaussian'",
        ),
        (r0, base, {"lookahead_ms": 30.0}, "look-ahead of 20 ms, not 30 ms"),
    ]
    for k, (init, on, kw, message) in enumerate(cases):
        out = home / f"bad{k}"
        with pytest.raises(CheckpointError, match=message):
            train(_request(second, on, out, init=init, **kw))
        assert not out.exists()  # nothing to resume, nothing left behind
    with pytest.raises(ValueError, match="--method base trains no residual"):
        TrainRequest("base", "synthetic", (second,), home / "b", init_residual=r0)


def test_crdagger_train_init_residual(home, inputs):
    from crdagger.cli.main import app

    base, _, second, r0, _ = inputs
    runner = CliRunner()
    common = ["train", "--method", "compliant-residual", "--task", "synthetic", "--data"]
    common += [str(second), "--base", str(base), "--lookahead-ms", "20", "--no-track"]
    common += ["--max-steps", "1", "--batch-size", "16", "--threads", "1"]
    r = runner.invoke(app, [*common, "--init-residual", str(r0), "--out", str(home / "c1")])
    assert r.exit_code == 0, r.output
    assert Path(read_checkpoint(home / "c1").raw["init_residual"]["path"]) == r0.resolve()
    r = runner.invoke(app, [*common, "--init-residual", str(base), "--out", str(home / "c2")])
    assert r.exit_code == 2
    assert "not a residual" in " ".join(plain(r.output).split())


def test_dagger_finetune_trains_round_1_from_round_0_on_the_newest_store_only(home):
    from crdagger import workspace as ws
    from crdagger.runtime.collect import CollectConfig, collect_to_store
    from crdagger.runtime.episode import RuntimeConfig
    from crdagger.sim.tasks import get_task
    from crdagger.studies.dagger import DaggerConfig, run_dagger

    with pytest.raises(ValueError, match="set cumulative=False"):
        DaggerConfig(task="gear-insert-nomesh", finetune=True)
    # The gear without meshing: its simulated human corrects an untrained tiny base reliably.
    task = get_task("gear-insert-nomesh")
    demos = ws.new_store_path(task.name, "demos")
    collect_to_store(task, CollectConfig(mode="expert", episodes=2), demos)
    base = ws.new_model_dir(task.name, "base")
    tiny_fit = FitConfig(epochs=1, max_steps=2, batch_size=32, warmup_steps=1)
    tiny = {"down_dims": (16, 32), "encoder_hidden": (32,), "embed_dim": 16}
    train(TrainRequest("base", task.name, (demos,), base, model=tiny, fit=tiny_fit))
    cfg = DaggerConfig(
        task=task.name,
        rounds=2,
        batch_size=1,
        cumulative=False,
        finetune=True,
        fit=FitConfig(epochs=1, max_steps=2, batch_size=32, warmup_steps=1, ema=False),
        options={"strategy": "zero-label"},
        runtime=RuntimeConfig(duration_s=2.0),
    )
    r0, r1 = run_dagger(cfg, Path(base))
    assert r0.store != r1.store and r0.model != r1.model and r0.model.is_dir()
    first = load_request(r0.model)
    assert first.init_residual is None and first.data == (r0.store,)
    second = load_request(r1.model)
    assert second.init_residual == r0.model and second.data == (r1.store,)
    info = read_checkpoint(r1.model)
    assert [Path(d["path"]) for d in info.data] == [r1.store.resolve()]
    lineage = info.raw["init_residual"]
    assert Path(lineage["path"]) == r0.model.resolve()
    assert [Path(d["path"]) for d in lineage["data"]] == [r0.store.resolve()]
    # the same look-ahead both rounds (round 1 takes round 0's), as a finetune needs
    timing = [read_checkpoint(r.model).raw["residual_timing"] for r in (r0, r1)]
    assert timing[0] == timing[1]


def test_dagger_cli_finetune_needs_latest_only(tmp_path, monkeypatch):
    from crdagger.cli.main import app

    monkeypatch.setenv("CRDAGGER_HOME", str(tmp_path))
    args = ["dagger", "--task", "gear-insert", "--base", str(tmp_path / "b"), "--no-track"]
    r = CliRunner().invoke(app, [*args, "--finetune"])
    assert r.exit_code == 2 and "--latest-only" in plain(r.output)
