"""Bad paths, a full disk and damaged files are clear errors naming the file (exit 2, no
traceback) for ``crdagger train`` and ``crdagger eval``."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from typer.testing import CliRunner

from crdagger.cli.main import app

runner = CliRunner()
FAST = ["--max-steps", "2", "--batch-size", "16", "--threads", "1", "--no-track"]


def _flat(text: str) -> str:
    return " ".join(text.split())


@pytest.fixture
def home(tmp_path, monkeypatch, make_store):
    monkeypatch.setenv("CRDAGGER_HOME", str(tmp_path))
    make_store(tmp_path / "data/stores/synthetic/demos-20250101T000000000000Z.zarr", n=3)
    return tmp_path


def _refused(args, *needles):
    r = runner.invoke(app, args)
    out = _flat(r.output)
    assert r.exit_code == 2, r.output
    assert "Traceback" not in out and (r.exception is None or isinstance(r.exception, SystemExit))
    for n in needles:
        assert n in out, r.output
    return out


def test_an_unwritable_out_or_workspace_is_a_clear_error(home, monkeypatch):
    # A path under a regular file cannot be created, even by root (chmod does not stop root).
    (home / "somefile").write_text("x")
    bad = home / "somefile" / "sub"
    _refused(
        ["train", "--method", "base", "--task", "synthetic", "--out", str(bad), *FAST],
        "cannot use",
        str(bad),
    )
    _refused(
        [
            "eval",
            "--task",
            "gear-insert",
            "--policy",
            "degraded-expert",
            "--episodes",
            "1",
            "--workers",
            "1",
            "--out",
            str(bad / "e.zarr"),
            "--no-track",
        ],
        "cannot use",
        str(bad),
    )
    monkeypatch.setenv("CRDAGGER_HOME", str(bad))
    _refused(
        [
            "eval",
            "--task",
            "gear-insert",
            "--policy",
            "degraded-expert",
            "--episodes",
            "1",
            "--workers",
            "1",
            "--no-track",
        ],
        "cannot use",
        str(bad),
    )


def _killed_run(home) -> Path:
    from crdagger.training.fit import FitCallback, FitConfig
    from crdagger.training.methods import resolve_request, train

    class Kill(FitCallback):
        def on_step(self, step, metrics):
            if step == 4:  # after the first checkpoint (step 3) and resumable state (step 2)
                raise KeyboardInterrupt

    out = home / "run"
    fit = FitConfig(epochs=3, batch_size=16, checkpoint_every=2)
    with pytest.raises(KeyboardInterrupt):
        train(resolve_request("base", task="synthetic", out_dir=out, fit=fit), [Kill()])
    return out


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full to fill a disk")
def test_a_full_disk_while_saving_the_checkpoint_is_a_clear_error(home):
    from crdagger.training.fit import load_fit_state

    out = _killed_run(home)
    before = load_fit_state(out)["step"]
    # The resumable state is written to last/.state.pt.tmp first: make that a full disk.
    (out / "last" / ".state.pt.tmp").symlink_to("/dev/full")
    _refused(
        ["train", "--resume", str(out), "--no-track"], "No space left on device", str(out / "last")
    )
    assert load_fit_state(out)["step"] == before  # the previous state is intact


def test_a_corrupt_or_malicious_resume_state_is_refused_naming_it(home):
    import pickle

    out = _killed_run(home)
    state = out / "last" / "state.pt"
    state.write_bytes(b"not a torch file")
    _refused(["train", "--resume", str(out), "--no-track"], str(state), "not a resumable")

    marker = home / "pwned"

    class Payload:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    import torch

    torch.save({"step": Payload()}, state, pickle_module=pickle)
    _refused(["train", "--resume", str(out), "--no-track"], str(state), "not a resumable")
    assert not marker.exists()


def _list_model_config(ckpt: Path) -> Path:
    cfg = ckpt / "config.json"
    doc = json.loads(cfg.read_text())
    doc["model_config"] = [1, 2, 3]
    cfg.write_text(json.dumps(doc))
    return cfg


def test_a_config_json_with_a_list_model_config_is_refused_naming_it(home, make_store):
    import torch

    from crdagger.policies.checkpoint import save_policy
    from crdagger.policies.diffusion import DiffusionConfig, DiffusionPolicy
    from crdagger.sim.tasks import get_task

    gear = get_task("gear-insert")
    mcfg = DiffusionConfig(
        obs_dim=gear.obs_dim, down_dims=(8, 16), encoder_hidden=(16,), embed_dim=8
    )
    torch.manual_seed(0)
    ckpt = home / "gear-base"
    save_policy(
        ckpt,
        DiffusionPolicy(mcfg),
        kind="diffusion",
        model_config=mcfg,
        task="gear-insert",
        obs_spec={"width": gear.obs_dim},
        action_spec={},
        method="base",
        seed=0,
    )
    cfg = _list_model_config(ckpt)
    _refused(
        [
            "eval",
            "--task",
            "gear-insert",
            "--policy",
            str(ckpt),
            "--episodes",
            "1",
            "--workers",
            "1",
            "--no-track",
        ],
        str(cfg),
        "model_config must be a JSON object",
    )
    cfg = _list_model_config(_killed_run(home))  # a synthetic base, as --base of a finetune
    _refused(
        [
            "train",
            "--method",
            "finetune",
            "--task",
            "synthetic",
            "--base",
            str(cfg.parent),
            "--data",
            str(make_store(home / "c.zarr", n=2, mode="delta")),
            *FAST,
        ],
        str(cfg),
        "model_config must be a JSON object",
    )
