"""Fixtures for the episode-store tests: small synthetic stores built in tmp_path."""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable
from pathlib import Path

import pytest

from crdagger.data.store import EpisodeStore
from crdagger.data.synthetic import synthetic_episode


@pytest.fixture
def make_store(tmp_path: Path) -> Callable[..., EpisodeStore]:
    """``make_store(n=3, name="s.zarr", task="synthetic", **synthetic_overrides)``: a store of
    ``n`` synthetic episodes with seeds 0..n-1."""

    def make(n: int = 3, name: str = "s.zarr", task: str = "synthetic", **kw) -> EpisodeStore:
        store = EpisodeStore.create(tmp_path / name, task=task)
        with store.writer() as w:
            for k in range(n):
                w.append(synthetic_episode(seed=k, task=task, **kw))
        store.refresh()
        return store

    return make


def tree_digest(path: Path) -> dict[str, str]:
    """relative path -> sha1 of every file below ``path`` (to show nothing was touched)."""
    out = {}
    for root, _dirs, files in os.walk(path):
        for f in files:
            p = Path(root) / f
            out[str(p.relative_to(path))] = hashlib.sha1(p.read_bytes()).hexdigest()
    return out


@pytest.fixture
def digest() -> Callable[[Path], dict[str, str]]:
    return tree_digest
