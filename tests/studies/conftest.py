"""One tiny workspace per module: 3 expert demos, a base trained for a few steps, 3 short
correction episodes (one whole-episode). Real code throughout; sizes only make it fast."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="module")
def tiny_home(tmp_path_factory) -> Path:
    import torch

    from crdagger import workspace
    from crdagger.runtime.collect import CollectConfig, collect_to_store
    from crdagger.runtime.episode import RuntimeConfig

    home = tmp_path_factory.mktemp("ablate-home")
    mp = pytest.MonkeyPatch()
    mp.setenv("CRDAGGER_HOME", str(home))
    mp.setenv("MLFLOW_DISABLE_TELEMETRY", "true")
    threads = torch.get_num_threads()
    try:
        from rollouts import tiny_base

        task, base = tiny_base(demos=3, batch_size=32)
        torch.set_num_threads(1)
        corr = workspace.new_store_path(task.name, "corrections")
        collect_to_store(
            task,
            CollectConfig(
                mode="delta",
                policy=str(base),
                episodes=3,
                whole_episode=1,
                seed=1,
                runtime=RuntimeConfig(duration_s=2.0),
            ),
            corr,
        )
    finally:
        torch.set_num_threads(threads)
        mp.undo()
    return home


@pytest.fixture
def home(tiny_home, monkeypatch) -> Path:
    monkeypatch.setenv("CRDAGGER_HOME", str(tiny_home))
    monkeypatch.delenv("CRDAGGER_NO_TRACK", raising=False)
    return tiny_home
