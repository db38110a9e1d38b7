"""Experiment tracking: every step is an MLflow run; the only package that imports mlflow.

Importing this package is cheap (mlflow is imported when the first run opens). Public API:

* :func:`get_tracker` — the tracker a command should use (``no_track=True`` -> null tracker;
  ``CRDAGGER_NO_TRACK=1`` does the same for a whole process, e.g. a test suite).
* :func:`tracker_for` — the tracker a worker process should use for a parent's :class:`RunRef`.
* :class:`Tracker` / :class:`RunHandle` — the interface (:mod:`crdagger.tracking.base`).
* :class:`MlflowTracker`, :class:`NullTracker` — the implementations.
* :mod:`crdagger.tracking.step` — the one way a step opens its run and what it logs (the metric
  vocabulary ``<phase>.<quantity>``: ``collect.success``, ``eval.<stage>``, ``train.val_loss``).
* :mod:`crdagger.tracking.tags` — the tag names (lineage, study structure, errors).
* :func:`default_tracking_uri` — ``MLFLOW_TRACKING_URI`` or ``sqlite:///<data>/mlflow.db``.

When the store is unavailable, or cannot be set up, the run is kept in ``data/pending-runs/``
(see :mod:`crdagger.tracking.mlflow_tracker`) and ``crdagger runs sync`` logs it later.
"""

from __future__ import annotations

import os
from pathlib import Path

from crdagger.tracking import tags
from crdagger.tracking.base import (
    RunHandle,
    RunNotFoundError,
    RunRef,
    Tracker,
    TrackingError,
    TrackingUnavailableError,
    flatten_params,
)
from crdagger.tracking.mlflow_tracker import MlflowTracker
from crdagger.tracking.null import NullTracker
from crdagger.tracking.store import default_pending_dir, default_tracking_uri

__all__ = [
    "MlflowTracker",
    "NullTracker",
    "RunHandle",
    "RunNotFoundError",
    "RunRef",
    "Tracker",
    "TrackingError",
    "TrackingUnavailableError",
    "default_pending_dir",
    "default_tracking_uri",
    "flatten_params",
    "get_tracker",
    "tags",
    "tracker_for",
]

NO_TRACK_ENV = "CRDAGGER_NO_TRACK"


def _env_no_track() -> bool:
    return os.environ.get(NO_TRACK_ENV, "").strip().lower() in ("1", "true", "yes", "on")


def get_tracker(
    no_track: bool = False, uri: str | None = None, pending_dir: str | Path | None = None
) -> Tracker:
    """The tracker for a command: MLflow at ``uri`` (default store), or null if ``no_track``."""
    if no_track or _env_no_track():
        return NullTracker()
    return MlflowTracker(uri, pending_dir=pending_dir)


def tracker_for(ref: RunRef | None) -> Tracker:
    """The tracker a worker process uses to log a child of ``ref`` (same store, same pending dir)."""
    if ref is None or ref.null or _env_no_track():
        return NullTracker()
    return MlflowTracker(ref.tracking_uri, pending_dir=ref.pending_dir)
