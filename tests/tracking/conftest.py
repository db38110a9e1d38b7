"""Fixtures: a real MLflow sqlite store per test (a copy of one initialised once per session)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest


def pytest_configure(config):
    # mlflow 3.18's own sqlalchemy mapping, not ours
    config.addinivalue_line(
        "filterwarnings", "ignore:The ``noload`` loader strategy:DeprecationWarning"
    )


@pytest.fixture(scope="session")
def template_db(tmp_path_factory) -> Path:
    """An initialised, empty MLflow database (creating one costs ~1.5 s; copying it ~0 s)."""
    from crdagger.tracking import MlflowTracker

    path = tmp_path_factory.mktemp("mlflow-template") / "mlflow.db"
    MlflowTracker(f"sqlite:///{path}", on_unavailable="raise").client()
    return path


@pytest.fixture
def workspace(tmp_path: Path, template_db: Path, monkeypatch) -> Path:
    """A workspace (``CRDAGGER_HOME``) whose default store ``data/mlflow.db`` exists and is empty."""
    monkeypatch.setenv("CRDAGGER_HOME", str(tmp_path))
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.delenv("CRDAGGER_NO_TRACK", raising=False)
    (tmp_path / "data").mkdir()
    shutil.copy(template_db, tmp_path / "data" / "mlflow.db")
    return tmp_path


@pytest.fixture
def store_uri(workspace: Path) -> str:
    return f"sqlite:///{workspace / 'data' / 'mlflow.db'}"


@pytest.fixture
def tracker(store_uri: str):
    from crdagger.tracking import MlflowTracker

    return MlflowTracker(store_uri, on_unavailable="raise")


@pytest.fixture
def client(tracker):
    return tracker.client()
