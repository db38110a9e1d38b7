"""Small synthetic episode stores (helper data: ``crdagger.data.synthetic``) for training tests."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest
import torch

from crdagger.data.store import EpisodeStore
from crdagger.data.synthetic import synthetic_episode


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture
def make_store(tmp_path: Path) -> Callable[..., Path]:
    """``make_store(path, n=4, task="synthetic", mode="expert", **synthetic_overrides)`` -> path
    of a store of ``n`` synthetic episodes with a 10 Hz ``obs`` stream (width 5)."""

    def make(
        path: Path | str | None = None,
        n: int = 4,
        task: str = "synthetic",
        mode: str = "expert",
        **kw,
    ) -> Path:
        p = Path(path) if path else tmp_path / f"{mode}.zarr"
        store = EpisodeStore.create(p, task=task)
        kw.setdefault("obs_width", 5)
        kw.setdefault("duration_s", 2.0)
        if mode == "expert":
            kw.setdefault("correction_s", None)
        with store.writer() as w:
            for k in range(n):
                w.append(synthetic_episode(seed=k, task=task, correction_mode=mode, **kw))
        return p

    return make
