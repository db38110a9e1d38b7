"""The tracking interface every command logs through (no mlflow import here).

A :class:`Tracker` opens runs; a :class:`RunHandle` is what a command logs into while its run is
open. Two implementations: :class:`~crdagger.tracking.mlflow_tracker.MlflowTracker` (the product)
and :class:`~crdagger.tracking.null.NullTracker` (tests, ``--no-track``).

Usage (one step)::

    tracker = get_tracker()                       # or get_tracker(no_track=True)
    with tracker.run("train-gear-insert-residual-s0", experiment="gear-insert",
                     params=config, tags={tags.STEP: "train", tags.TASK: "gear-insert"}) as run:
        run.log_dataset(store, digest, "corrections", context="training")
        for i, loss in enumerate(fit()):
            run.log_metrics({"loss": loss}, step=i)   # buffered, flushed with log_batch
        run.log_output("model", checkpoint_dir)
        run.log_artifact(checkpoint_dir / "config.json")

Studies (parent in the driver, children in worker processes)::

    with tracker.parent("ablate-sampling", experiment="ablate-sampling",
                        params=spec, tags={tags.STEP: "ablate"}) as parent:
        pool.map(work, [(parent.ref, variant, seed) for ...])   # RunRef is picklable

    def work(ref, variant, seed):                                 # in the worker
        with tracker_for(ref).run(f"{variant}-s{seed}", experiment=ref.experiment,
                                  params=..., parent=ref) as run:
            ...

A run whose body raises ends FAILED (KILLED for KeyboardInterrupt, and for SIGTERM, which an open
run turns into :class:`Terminated`) with the exception as the ``crdagger.error`` tag, and the
exception propagates. A run whose process died without closing it (SIGKILL, power loss) is
marked KILLED the next time a command opens the store.
"""

from __future__ import annotations

import dataclasses
import enum
import json
from abc import ABC, abstractmethod
from collections.abc import Iterator, Mapping
from contextlib import AbstractContextManager
from pathlib import Path, PurePath
from typing import Any, Literal

# MLflow's limits (mlflow.utils.validation), repeated so the flattening needs no mlflow import.
MAX_PARAM_VALUE_CHARS = 6000
MAX_TAG_VALUE_CHARS = 8000
MAX_KEY_CHARS = 250

DatasetContext = Literal["training", "evaluation", "output"]
OutputKind = Literal["dataset", "model", "report"]


class TrackingError(RuntimeError):
    """Base class of tracking errors."""


class TrackingUnavailableError(TrackingError):
    """The tracking store cannot be reached or written; the message names the URI and the fix."""

    def __init__(self, uri: str, reason: str):
        self.uri = uri
        self.reason = reason
        super().__init__(unavailable_message(uri, reason))


class Terminated(KeyboardInterrupt):
    """SIGTERM arrived while a run was open (raised in the main thread, like Ctrl-C's
    KeyboardInterrupt, so every cleanup that handles Ctrl-C handles it; the run ends KILLED)."""


class RunNotFoundError(TrackingError, LookupError):
    """No run with that id (or name) in the store."""


def unavailable_message(uri: str, reason: str) -> str:
    if uri.startswith(("http://", "https://")):
        hint = "start the server, or set MLFLOW_TRACKING_URI to a reachable one"
    elif "locked" in reason:
        hint = (
            "another process (a running study, `crdagger ui`, an sqlite shell) holds its write "
            "lock: wait for it or stop it, or set MLFLOW_TRACKING_URI to another store"
        )
    else:
        hint = "check the path and its permissions, or set MLFLOW_TRACKING_URI to another store"
    return f"tracking store {uri} is unavailable ({reason}); {hint}"


@dataclasses.dataclass(frozen=True)
class RunRef:
    """A picklable pointer to an open or finished run: what a driver hands its workers.

    ``run_id`` is None while the run exists only as a pending record (``pending_id`` set) and for
    the null tracker (``null`` True). ``tracking_uri`` and ``pending_dir`` let a worker process
    build the same tracker (:func:`crdagger.tracking.tracker_for`).
    """

    run_id: str | None
    experiment: str
    experiment_id: str | None = None
    tracking_uri: str | None = None
    pending_id: str | None = None
    pending_dir: str | None = None
    step: str | None = None
    null: bool = False


class RunHandle(ABC):
    """What a command logs into while its run is open (use from one thread)."""

    @property
    @abstractmethod
    def run_id(self) -> str | None:
        """The MLflow run id (None for a null run or a run that is only a pending record)."""

    @property
    @abstractmethod
    def ref(self) -> RunRef:
        """A picklable reference, e.g. to pass as ``parent=`` to a worker's child run."""

    @property
    def pending_path(self) -> Path | None:
        """The pending-run record this run is being written to, if the store was unavailable."""
        return None

    @abstractmethod
    def log_params(self, params: Mapping[str, Any]) -> None:
        """Log (more) params; nested mappings/dataclasses are flattened to dotted keys."""

    @abstractmethod
    def log_metrics(self, metrics: Mapping[str, float], step: int | None = None) -> None:
        """Buffer metrics (timestamped now, at ``step`` or 0); flushed in batches."""

    def log_metric(self, key: str, value: float, step: int | None = None) -> None:
        self.log_metrics({key: value}, step=step)

    @abstractmethod
    def set_tags(self, tags: Mapping[str, Any]) -> None:
        """Set tags (values become strings)."""

    @abstractmethod
    def log_artifact(self, path: str | Path, subdir: str | None = None) -> None:
        """Copy a file or a directory (recursively) into the run's artifacts, under ``subdir``."""

    @abstractmethod
    def log_text(self, text: str, name: str) -> None:
        """Write ``text`` as artifact ``name`` (a relative path such as ``tables/x.md``)."""

    def log_dict(self, obj: Any, name: str) -> None:
        """Write ``obj`` as JSON artifact ``name`` (``.json`` appended if missing)."""
        if not name.endswith(".json"):
            name += ".json"
        self.log_text(json.dumps(to_jsonable(obj), indent=2, sort_keys=True) + "\n", name)

    def log_table(self, df: Any, name: str) -> None:
        """Write a pandas DataFrame as CSV artifact ``name`` (``.csv`` appended if missing)."""
        if not name.endswith(".csv"):
            name += ".csv"
        self.log_text(df.to_csv(index=df.index.name is not None), name)

    @abstractmethod
    def log_figure(self, figure: Any, name: str) -> None:
        """Save a matplotlib figure (anything with ``savefig``) as artifact ``name`` (.png)."""

    @abstractmethod
    def log_dataset(
        self,
        store_path: str | Path,
        digest: str,
        name: str,
        context: DatasetContext = "training",
    ) -> None:
        """Record a dataset input (MLflow lineage) without reading it: path, digest, name."""

    def log_output(self, kind: OutputKind, path: str | Path, digest: str | None = None) -> None:
        """Tag what this run produced (``crdagger.output.<kind>`` = absolute path)."""
        from crdagger.tracking import tags as T

        if kind not in T.OUTPUT_KINDS:
            raise ValueError(f"unknown output kind {kind!r}; valid: {', '.join(T.OUTPUT_KINDS)}")
        out = {T.OUTPUT_KINDS[kind]: str(Path(path).resolve())}
        if digest is not None and kind == "dataset":
            out[T.OUTPUT_DATASET_DIGEST] = digest
        self.set_tags(out)

    def use_model(self, path: str | Path, producer_run_id: str | None = None) -> None:
        """Tag the checkpoint this run evaluates/starts from (``crdagger.input.model``)."""
        from crdagger.tracking import tags as T

        out = {T.INPUT_MODEL: str(Path(path).resolve())}
        if producer_run_id:
            out[T.INPUT_MODEL_RUN] = producer_run_id
        self.set_tags(out)

    @abstractmethod
    def flush(self) -> None:
        """Send buffered metrics now (also done when the run closes)."""


ParentLike = RunHandle | RunRef | str | None


class Tracker(ABC):
    """Opens runs. Implementations are cheap to construct and picklable."""

    @property
    @abstractmethod
    def uri(self) -> str | None:
        """The tracking URI runs go to (None for the null tracker)."""

    @abstractmethod
    def run(
        self,
        name: str,
        experiment: str,
        params: Mapping[str, Any] | None = None,
        tags: Mapping[str, Any] | None = None,
        parent: ParentLike = None,
    ) -> AbstractContextManager[RunHandle]:
        """Open a run (a child of ``parent`` if given); it ends FINISHED, or FAILED on error."""

    def parent(
        self,
        name: str,
        experiment: str,
        params: Mapping[str, Any] | None = None,
        tags: Mapping[str, Any] | None = None,
    ) -> AbstractContextManager[RunHandle]:
        """Open a study's parent run in the driver, before any worker starts.

        Creating the experiment (and, on a fresh sqlite store, the database) here means workers
        only insert rows into an existing store: concurrent first-time creation races on SQLite.
        """
        from crdagger.tracking import tags as T

        return self.run(name, experiment, params=params, tags={T.ROLE: "parent", **(tags or {})})

    @abstractmethod
    def resume(self, ref: RunRef | str) -> AbstractContextManager[RunHandle]:
        """Reopen an existing run by id (e.g. one the driver created) and log more into it."""


# ---------------------------------------------------------------------------- flattening


def to_jsonable(x: Any) -> Any:
    """Configs (dataclasses, enums, paths, numpy scalars/arrays) -> plain JSON types."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {f.name: to_jsonable(getattr(x, f.name)) for f in dataclasses.fields(x)}
    if isinstance(x, Mapping):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple | set | frozenset):
        return [to_jsonable(v) for v in x]
    if isinstance(x, enum.Enum):
        return to_jsonable(x.value)
    if isinstance(x, PurePath):
        return str(x)
    if hasattr(x, "tolist") and callable(x.tolist):  # numpy arrays and scalars
        return x.tolist()
    if x is None or isinstance(x, bool | int | float | str):
        return x
    return str(x)


def flatten_params(params: Mapping[str, Any] | Any, prefix: str = "") -> dict[str, str]:
    """Nested config -> ``{"a.b.c": "value"}`` with string values, as MLflow stores params.

    Mappings and dataclasses nest with dots; lists stay one param (JSON); values longer than
    MLflow's 6000-character limit are truncated with a visible marker.
    """
    out: dict[str, str] = {}
    _flatten(to_jsonable(params), prefix, out)
    return out


def _flatten(x: Any, prefix: str, out: dict[str, str]) -> None:
    if isinstance(x, dict):
        if not x and prefix:
            out[prefix] = "{}"
        for k, v in x.items():
            _flatten(v, f"{prefix}.{k}" if prefix else str(k), out)
        return
    if not prefix:
        raise TypeError(f"params must be a mapping or a dataclass, not {type(x).__name__}")
    value = json.dumps(x) if isinstance(x, list) else str(x)
    out[prefix[:MAX_KEY_CHARS]] = truncate(value, MAX_PARAM_VALUE_CHARS)


def truncate(value: str, limit: int) -> str:
    if len(value) <= limit:
        return value
    marker = "...[truncated]"
    return value[: limit - len(marker)] + marker


def stringify_tags(tags: Mapping[str, Any] | None) -> dict[str, str]:
    return {
        str(k)[:MAX_KEY_CHARS]: truncate(str(v), MAX_TAG_VALUE_CHARS)
        for k, v in (tags or {}).items()
    }


def finite_metrics(metrics: Mapping[str, Any]) -> Iterator[tuple[str, float]]:
    """(key, float) pairs; raises a clear TypeError for a non-numeric value."""
    for k, v in metrics.items():
        try:
            yield str(k), float(v)
        except (TypeError, ValueError):
            raise TypeError(f"metric {k!r} must be a number, got {v!r}") from None
