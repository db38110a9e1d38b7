"""Fixtures of the report tests (helpers in _report_data.py)."""

from __future__ import annotations

from pathlib import Path

import pytest
from _report_data import TASK, correction_episode, write_store


def pytest_configure(config):
    # mlflow 3.18's own sqlalchemy mapping, not ours
    config.addinivalue_line(
        "filterwarnings", "ignore:The ``noload`` loader strategy:DeprecationWarning"
    )


@pytest.fixture
def delta_store(tmp_path) -> Path:
    return write_store(tmp_path / "delta.zarr", [correction_episode("delta", s) for s in (0, 1)])


@pytest.fixture
def takeover_store(tmp_path) -> Path:
    return write_store(
        tmp_path / "takeover.zarr", [correction_episode("takeover", s, spike=True) for s in (0, 1)]
    )


@pytest.fixture
def workspace(tmp_path, monkeypatch) -> Path:
    """An empty workspace (CRDAGGER_HOME) with tracking off unless a test turns it on."""
    home = tmp_path / "ws"
    (home / "data" / "stores" / TASK).mkdir(parents=True)
    monkeypatch.setenv("CRDAGGER_HOME", str(home))
    monkeypatch.setenv("CRDAGGER_NO_TRACK", "1")
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    return home
