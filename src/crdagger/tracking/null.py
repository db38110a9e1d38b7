"""A tracker that records nothing: for tests and ``--no-track``. Importing it imports no mlflow."""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from crdagger.tracking.base import DatasetContext, ParentLike, RunHandle, RunRef, Tracker


class NullRunHandle(RunHandle):
    """Accepts every call and does nothing (no buffering, no I/O)."""

    __slots__ = ("_ref",)

    def __init__(self, experiment: str = ""):
        self._ref = RunRef(run_id=None, experiment=experiment, null=True)

    @property
    def run_id(self) -> None:
        return None

    @property
    def ref(self) -> RunRef:
        return self._ref

    def log_params(self, params: Mapping[str, Any]) -> None:
        pass

    def log_metrics(self, metrics: Mapping[str, float], step: int | None = None) -> None:
        pass

    def log_metric(self, key: str, value: float, step: int | None = None) -> None:
        pass

    def set_tags(self, tags: Mapping[str, Any]) -> None:
        pass

    def log_artifact(self, path: str | Path, subdir: str | None = None) -> None:
        pass

    def log_text(self, text: str, name: str) -> None:
        pass

    def log_dict(self, obj: Any, name: str) -> None:
        pass

    def log_table(self, df: Any, name: str) -> None:
        pass

    def log_figure(self, figure: Any, name: str) -> None:
        pass

    def log_dataset(
        self, store_path: str | Path, digest: str, name: str, context: DatasetContext = "training"
    ) -> None:
        pass

    def log_output(self, kind: str, path: str | Path, digest: str | None = None) -> None:
        pass

    def use_model(self, path: str | Path, producer_run_id: str | None = None) -> None:
        pass

    def flush(self) -> None:
        pass


class NullTracker(Tracker):
    """Opens runs that record nothing; exceptions in the body propagate unchanged."""

    @property
    def uri(self) -> None:
        return None

    @contextmanager
    def run(
        self,
        name: str,
        experiment: str,
        params: Mapping[str, Any] | None = None,
        tags: Mapping[str, Any] | None = None,
        parent: ParentLike = None,
    ) -> Iterator[RunHandle]:
        yield NullRunHandle(experiment)

    @contextmanager
    def resume(self, ref: RunRef | str) -> Iterator[RunHandle]:
        yield NullRunHandle(ref.experiment if isinstance(ref, RunRef) else "")
