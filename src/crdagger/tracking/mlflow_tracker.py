"""The MLflow implementation of :class:`~crdagger.tracking.base.Tracker` (the only mlflow user).

Design choices, and why:

* ``MlflowClient`` with explicit run ids, never the fluent ``mlflow.start_run`` stack: the stack
  is process-global state, and a study runs many runs (driver + workers, sometimes threads).
* Metrics are buffered and sent with ``log_batch`` (one sqlite ``log_metric`` costs 3.5–5 ms;
  a batch of 1000 costs about as much as 40 single ones). The buffer flushes at
  ``flush_every`` metrics, when ``flush_interval_s`` has passed at the next log call, and
  when the run closes.
* sqlite stores use SQLAlchemy's ``NullPool`` (``MLFLOW_SQLALCHEMYSTORE_POOLCLASS``, unless the
  user set it): no pooled connection survives a ``fork``, so forked workers never share one.
* Experiments in a sqlite store keep their artifacts beside it (``data/mlartifacts``).
* The store is checked once per tracker (:func:`~crdagger.tracking.store.preflight`). When it
  is unavailable — server down, file locked or unwritable — the default
  (``on_unavailable="pending"``) is automatic: warn once with the URI and the fix, write the
  run to ``data/pending-runs/<uuid>.json`` and let the command finish; ``crdagger runs sync``
  logs it later. A store that fails mid-run switches the open run to a pending record the same
  way (it keeps the run id, and sync completes that run). ``on_unavailable="raise"`` raises
  :class:`~crdagger.tracking.base.TrackingUnavailableError` instead (reading commands do).
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import os
import signal
import socket
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Literal

from crdagger.tracking import store as S
from crdagger.tracking import tags as T
from crdagger.tracking.base import (
    DatasetContext,
    ParentLike,
    RunHandle,
    RunNotFoundError,
    RunRef,
    Terminated,
    Tracker,
    TrackingError,
    TrackingUnavailableError,
    finite_metrics,
    flatten_params,
    stringify_tags,
    truncate,
    unavailable_message,
)
from crdagger.tracking.pending import PendingRecord, now_ms, pid_alive

log = logging.getLogger("crdagger.tracking")

MAX_DATASET_DIGEST_CHARS = 36  # MLflow's column width
_PARAMS_PER_BATCH = 100
_METRICS_PER_BATCH = 1000


def import_mlflow():
    """Import mlflow with crdagger's defaults (telemetry off) — the one place that does."""
    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    import mlflow

    if "MLFLOW_LOGGING_LEVEL" not in os.environ:
        # "Creating initial MLflow database tables..." and pool notices are not the user's news
        logging.getLogger("mlflow.store.db.utils").setLevel(logging.WARNING)
    return mlflow


def _default_warn(message: str) -> None:
    log.warning(message)


def setup_failure(exc: BaseException) -> str:
    """Why the store could not be set up, in one line (the type shows for unexpected errors)."""
    reason = S.describe(exc)
    return reason if S.is_unavailable(exc) else f"{type(exc).__name__}: {reason}"


def _error_text(exc: BaseException) -> str:
    text = str(exc).strip()
    return truncate(f"{type(exc).__name__}: {text}" if text else type(exc).__name__, 5000)


class MlflowTracker(Tracker):
    """Runs in an MLflow tracking store (``uri``: default :func:`default_tracking_uri`).

    Args:
        uri: tracking URI; None -> ``MLFLOW_TRACKING_URI`` or the workspace's sqlite store.
        pending_dir: where pending-run records go (default ``data/pending-runs``).
        on_unavailable: ``"pending"`` (warn, write a record, carry on) or ``"raise"``.
        preflight_timeout_s: how long the store check waits for a lock / a connection.
        flush_every: buffered metrics that trigger a ``log_batch`` (MLflow's cap is 1000).
        flush_interval_s: also flush at the next log call once this much time has passed.
        warn: called with the one-line warning when the store is unavailable.
    """

    def __init__(
        self,
        uri: str | None = None,
        *,
        pending_dir: str | Path | None = None,
        on_unavailable: Literal["pending", "raise"] = "pending",
        preflight_timeout_s: float = 5.0,
        flush_every: int = 1000,
        flush_interval_s: float = 10.0,
        warn: Callable[[str], None] | None = None,
    ):
        if on_unavailable not in ("pending", "raise"):
            raise ValueError(f"on_unavailable must be 'pending' or 'raise', not {on_unavailable!r}")
        if not 1 <= flush_every <= _METRICS_PER_BATCH:
            raise ValueError(f"flush_every must be in [1, {_METRICS_PER_BATCH}], got {flush_every}")
        self._uri = uri or S.default_tracking_uri()
        self.pending_dir = Path(pending_dir) if pending_dir else S.default_pending_dir()
        self.on_unavailable = on_unavailable
        self.preflight_timeout_s = float(preflight_timeout_s)
        self.flush_every = int(flush_every)
        self.flush_interval_s = float(flush_interval_s)
        self._warn = warn
        self._client_obj: Any = None
        self._unavailable: str | None = None
        self._checked = False
        self._warned = False
        self._experiments: dict[str, str] = {}

    # -- pickling: workers rebuild the client in their own process
    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state.update(_client_obj=None, _checked=False, _unavailable=None, _experiments={})
        state["_warn"] = None
        return state

    @property
    def uri(self) -> str:
        return self._uri

    @property
    def unavailable_reason(self) -> str | None:
        """Why the store could not be used (None while it works)."""
        return self._unavailable

    # ------------------------------------------------------------------ client and store

    def client(self, strict: bool = False) -> Any:
        """The ``MlflowClient``, or None when the store is unavailable (raises if ``strict``)."""
        if not self._checked:
            self._checked = True
            self._unavailable = S.preflight(self._uri, self.preflight_timeout_s)
            if self._unavailable is None:
                try:
                    self._client_obj = self._make_client()
                except Exception as e:
                    # Any failure to set the store up (a broken or half-migrated database
                    # included) becomes "unavailable": the run goes to a pending record rather
                    # than costing the command its work.
                    self._unavailable = setup_failure(e)
        if self._unavailable is not None and (strict or self.on_unavailable == "raise"):
            raise TrackingUnavailableError(self._uri, self._unavailable)
        return self._client_obj

    def _make_client(self) -> Any:
        db = S.sqlite_path(self._uri)
        if db is not None:
            os.environ.setdefault("MLFLOW_SQLALCHEMYSTORE_POOLCLASS", "NullPool")
        import_mlflow()
        from mlflow import MlflowClient

        if db is not None:  # imported before the lock: processes wait for setups, not imports
            import mlflow.store.tracking.sqlalchemy_store  # noqa: F401

        with S.setup_lock(db):
            client = MlflowClient(tracking_uri=self._uri)
            client.search_experiments(max_results=1)  # opens (and on first use creates) the store
        if self.on_unavailable == "pending":  # a command that logs: it tidies up first
            end_orphaned_runs(client)
        return client

    def _mark_unavailable(self, exc: BaseException) -> str:
        self._unavailable = setup_failure(exc)
        self._client_obj = None
        return self._unavailable

    def _notify(self, reason: str, record: PendingRecord) -> None:
        msg = (
            f"{unavailable_message(self._uri, reason)}. Nothing is lost: run "
            f"{record.data['name']!r} is kept in {record.path}; run `crdagger runs sync` once the "
            "store is back."
        )
        if self._warned:
            msg = f"tracking store still unavailable: run {record.data['name']!r} kept in {record.path}"
        self._warned = True
        (self._warn or _default_warn)(msg)

    def experiment_id(self, name: str) -> str:
        """Get or create the experiment (artifacts beside a sqlite store)."""
        if name in self._experiments:
            return self._experiments[name]
        client = self.client(strict=True)
        from mlflow.exceptions import MlflowException

        exp = client.get_experiment_by_name(name)
        if exp is None:
            try:
                eid = client.create_experiment(
                    name, artifact_location=S.artifact_root_for(self._uri)
                )
            except MlflowException as e:
                if getattr(e, "error_code", None) != "RESOURCE_ALREADY_EXISTS":
                    raise
                eid = client.get_experiment_by_name(name).experiment_id  # another process won
        else:
            eid = exp.experiment_id
            if exp.lifecycle_stage == "deleted":
                client.restore_experiment(eid)
                (self._warn or _default_warn)(f"experiment {name!r} was deleted; restored it")
        self._experiments[name] = eid
        return eid

    # ------------------------------------------------------------------ runs

    @staticmethod
    def _parent_ref(parent: ParentLike, experiment: str) -> RunRef | None:
        if parent is None:
            return None
        if isinstance(parent, RunHandle):
            parent = parent.ref
        if isinstance(parent, str):
            return RunRef(run_id=parent, experiment=experiment)
        if not isinstance(parent, RunRef):
            raise TypeError(
                f"parent must be a RunHandle, RunRef or run id, not {type(parent).__name__}"
            )
        return None if parent.null else parent

    @contextmanager
    def run(
        self,
        name: str,
        experiment: str,
        params: Mapping[str, Any] | None = None,
        tags: Mapping[str, Any] | None = None,
        parent: ParentLike = None,
    ) -> Iterator[RunHandle]:
        pref = self._parent_ref(parent, experiment)
        flat = flatten_params(params or {}) if params else {}
        all_tags = {T.PID: os.getpid(), T.HOST: socket.gethostname(), **(tags or {})}
        if pref is not None:
            if pref.run_id:
                all_tags[T.MLFLOW_PARENT_RUN_ID] = pref.run_id
            if pref.step and T.PARENT_STEP not in all_tags:
                all_tags[T.PARENT_STEP] = pref.step
        str_tags = stringify_tags(all_tags)
        handle = MlflowRunHandle(self, name, experiment, str_tags.get(T.STEP))
        handle._open(flat, str_tags, pref)
        with _sigterm_raises(), _closing(handle):
            yield handle

    @contextmanager
    def resume(self, ref: RunRef | str) -> Iterator[RunHandle]:
        run_id = ref.run_id if isinstance(ref, RunRef) else ref
        if not run_id:
            raise TrackingError("resume needs a run id (this run exists only as a pending record)")
        client = self.client()
        experiment = ref.experiment if isinstance(ref, RunRef) else ""
        step = ref.step if isinstance(ref, RunRef) else None
        handle = MlflowRunHandle(self, "", experiment, step)
        if client is not None:
            try:
                run = client.get_run(run_id)
            except Exception as e:
                if not S.is_unavailable(e):
                    raise RunNotFoundError(f"no run {run_id!r} in {self._uri}") from e
                self._mark_unavailable(e)
            else:
                handle.name = run.info.run_name
                handle._experiment_id = run.info.experiment_id
                handle._step = run.data.tags.get(T.STEP)
                if not handle.experiment:
                    handle.experiment = client.get_experiment(run.info.experiment_id).name
                handle._run_id = run_id
        if handle._run_id is None:
            handle.name = handle.name or run_id
            handle._go_pending(self._unavailable or "unavailable", run_id=run_id)
        with _sigterm_raises(), _closing(handle):
            yield handle

    def find_runs(
        self, experiment: str | None = None, filter_string: str = "", max_results: int = 1000
    ) -> list[Any]:
        """MLflow ``Run`` objects matching ``filter_string`` (all experiments if None)."""
        client = self.client(strict=True)
        if experiment is None:
            ids = [e.experiment_id for e in client.search_experiments()]
        else:
            exp = client.get_experiment_by_name(experiment)
            ids = [exp.experiment_id] if exp else []
        if not ids:
            return []
        return list(
            client.search_runs(
                ids,
                filter_string=filter_string,
                max_results=max_results,
                order_by=["attributes.start_time DESC"],
            )
        )

    def children(self, parent: RunRef | str, status: str | None = None) -> dict[str, str]:
        """``{run name: run id}`` of a parent's child runs (e.g. to skip finished ones on resume)."""
        pid = parent.run_id if isinstance(parent, RunRef) else parent
        if not pid:
            return {}
        flt = f"tags.`{T.MLFLOW_PARENT_RUN_ID}` = '{pid}'"
        if status:
            flt += f" and attributes.status = '{status}'"
        runs = self.find_runs(None, flt)  # newest first: the newest of a re-run name wins
        return {r.info.run_name: r.info.run_id for r in reversed(runs)}


def end_orphaned_runs(client: Any) -> list[str]:
    """Mark KILLED the RUNNING runs of this host whose process is gone; returns their ids.

    A process killed by SIGKILL (or the OOM killer, or a power cut) cannot close its run, which
    then says RUNNING forever. Every run records ``crdagger.pid`` and ``crdagger.host``, so the
    next command that opens the store can tell. Never fails the command that calls it.
    """
    host = socket.gethostname()
    ended = []
    try:
        ids = [e.experiment_id for e in client.search_experiments()]
        flt = f"attributes.status = 'RUNNING' and tags.`{T.HOST}` = '{host}'"
        for run in client.search_runs(ids, filter_string=flt, max_results=1000) if ids else []:
            pid = run.data.tags.get(T.PID)
            if pid is None or pid_alive(pid, host):
                continue
            client.set_tag(
                run.info.run_id,
                T.ERROR,
                f"the process (pid {pid} on {host}) ended without closing the run (killed?); "
                "marked KILLED when the store was next opened",
            )
            client.set_terminated(run.info.run_id, "KILLED")
            ended.append(run.info.run_id)
    except Exception as e:  # tidying up must not cost a command its run
        log.debug("could not check for orphaned runs: %s", e)
    return ended


@contextmanager
def _sigterm_raises() -> Iterator[None]:
    """While a run is open, SIGTERM raises :class:`Terminated` in the main thread, as Ctrl-C
    raises KeyboardInterrupt, so the run ends KILLED instead of RUNNING forever.

    Only where nobody else chose what SIGTERM does (the default handler) and only in a main
    process: a pool worker that caught it would carry on and hang the pool that terminates it.
    """
    if (
        threading.current_thread() is not threading.main_thread()
        or multiprocessing.parent_process() is not None
        or signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL
    ):
        yield
        return

    def on_sigterm(signum: int, frame: Any) -> None:
        raise Terminated("SIGTERM")

    signal.signal(signal.SIGTERM, on_sigterm)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


@contextmanager
def _closing(handle: MlflowRunHandle) -> Iterator[None]:
    try:
        yield
    except BaseException as e:
        status = "KILLED" if isinstance(e, KeyboardInterrupt) else "FAILED"
        try:
            handle._close(status, _error_text(e))
        except Exception as close_error:  # never hide the body's exception behind ours
            log.warning("could not end run %r as %s: %s", handle.name, status, close_error)
        raise
    handle._close("FINISHED", None)


class MlflowRunHandle(RunHandle):
    """A run in an MLflow store, or — once the store is unavailable — in a pending record."""

    def __init__(self, tracker: MlflowTracker, name: str, experiment: str, step: str | None):
        self.tracker = tracker
        self.name = name
        self.experiment = experiment
        self._step = step
        self._experiment_id: str | None = None
        self._run_id: str | None = None
        self._record: PendingRecord | None = None
        self._buffer: list[tuple[str, float, int, int]] = []
        self._last_flush = time.monotonic()
        self._closed = False

    # -- identity
    @property
    def run_id(self) -> str | None:
        return self._run_id

    @property
    def ref(self) -> RunRef:
        return RunRef(
            run_id=self._run_id,
            experiment=self.experiment,
            experiment_id=self._experiment_id,
            tracking_uri=self.tracker.uri,
            pending_id=self._record.id if self._record else None,
            pending_dir=str(self.tracker.pending_dir),
            step=self._step,
        )

    @property
    def pending_path(self) -> Path | None:
        return self._record.path if self._record else None

    @property
    def live(self) -> bool:
        return self._record is None and self._run_id is not None

    # -- lifecycle
    def _open(self, params: dict[str, str], tags: dict[str, str], parent: RunRef | None) -> None:
        self._start_ms = now_ms()
        client = self.tracker.client()
        parent_is_pending = parent is not None and not parent.run_id and parent.pending_id
        if client is not None and not parent_is_pending:
            try:
                self._experiment_id = self.tracker.experiment_id(self.experiment)
                run = client.create_run(self._experiment_id, run_name=self.name, tags=tags)
                self._run_id = run.info.run_id
                self._send_params(params)
                return
            except Exception as e:  # any setup failure: the command's work must not be lost
                if self.tracker.on_unavailable == "raise":
                    if not S.is_unavailable(e):
                        raise
                    raise TrackingUnavailableError(self.tracker.uri, S.describe(e)) from e
                reason = self.tracker._mark_unavailable(e)
        else:
            reason = self.tracker.unavailable_reason or "the parent run is a pending record"
        self._go_pending(
            reason,
            run_id=self._run_id,
            params=params,
            tags=tags,
            parent=parent,
        )

    def _go_pending(
        self,
        reason: str,
        run_id: str | None = None,
        params: dict[str, str] | None = None,
        tags: dict[str, str] | None = None,
        parent: RunRef | None = None,
    ) -> None:
        self._record = PendingRecord.create(
            self.tracker.pending_dir,
            tracking_uri=self.tracker.uri,
            reason=reason,
            experiment=self.experiment,
            name=self.name,
            run_id=run_id,
            parent_run_id=parent.run_id if parent else None,
            parent_pending_id=parent.pending_id if parent else None,
            start_time_ms=getattr(self, "_start_ms", None),
            params=params,
            tags=tags,
        )
        self.tracker._notify(reason, self._record)

    def _fail_over(self, exc: BaseException) -> None:
        """The store went away mid-run: keep logging into a record that completes this run."""
        if not S.is_unavailable(exc):
            raise exc
        reason = self.tracker._mark_unavailable(exc)
        if self.tracker.on_unavailable == "raise":
            raise TrackingUnavailableError(self.tracker.uri, reason) from exc
        self._go_pending(reason, run_id=self._run_id)

    def _close(self, status: str, error: str | None) -> None:
        if self._closed:
            return
        self.flush()
        if self.live:
            try:
                client = self.tracker.client()
                if error:
                    client.set_tag(self._run_id, T.ERROR, error)
                client.set_terminated(self._run_id, status)
                self._closed = True
                return
            except Exception as e:
                self._fail_over(e)
        self._record.finish(status, error)
        self._closed = True

    # -- logging
    def _send_params(self, params: dict[str, str]) -> None:
        from mlflow.entities import Param

        items = [Param(k, v) for k, v in params.items()]
        for i in range(0, len(items), _PARAMS_PER_BATCH):
            self.tracker.client().log_batch(self._run_id, params=items[i : i + _PARAMS_PER_BATCH])

    def log_params(self, params: Mapping[str, Any]) -> None:
        flat = flatten_params(params)
        if self.live:
            try:
                self._send_params(flat)
                return
            except Exception as e:
                self._fail_over(e)
        self._record.add_params(flat)

    def log_metrics(self, metrics: Mapping[str, float], step: int | None = None) -> None:
        ts = now_ms()
        s = int(step or 0)
        self._buffer.extend((k, v, ts, s) for k, v in finite_metrics(metrics))
        if (
            len(self._buffer) >= self.tracker.flush_every
            or time.monotonic() - self._last_flush >= self.tracker.flush_interval_s
        ):
            self.flush()

    def flush(self) -> None:
        self._last_flush = time.monotonic()
        if not self._buffer:
            return
        if self.live:
            from mlflow.entities import Metric

            client = self.tracker.client()
            try:
                while self._buffer:
                    chunk = self._buffer[: self.tracker.flush_every]
                    client.log_batch(
                        self._run_id, metrics=[Metric(k, v, ts, s) for k, v, ts, s in chunk]
                    )
                    del self._buffer[: len(chunk)]  # dropped only once logged
                return
            except Exception as e:
                self._fail_over(e)
        self._record.add_metrics(self._buffer)
        self._buffer = []
        self._record.save()

    def set_tags(self, tags: Mapping[str, Any]) -> None:
        str_tags = stringify_tags(tags)
        if T.STEP in str_tags:
            self._step = str_tags[T.STEP]
        if self.live:
            from mlflow.entities import RunTag

            try:
                items = [RunTag(k, v) for k, v in str_tags.items()]
                for i in range(0, len(items), _PARAMS_PER_BATCH):
                    self.tracker.client().log_batch(
                        self._run_id, tags=items[i : i + _PARAMS_PER_BATCH]
                    )
                return
            except Exception as e:
                self._fail_over(e)
        self._record.add_tags(str_tags)

    def log_artifact(self, path: str | Path, subdir: str | None = None) -> None:
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"cannot log artifact {path}: no such file or directory")
        if self.live:
            try:
                client = self.tracker.client()
                if path.is_dir():
                    dest = f"{subdir}/{path.name}" if subdir else path.name
                    client.log_artifacts(self._run_id, str(path), artifact_path=dest)
                else:
                    client.log_artifact(self._run_id, str(path), artifact_path=subdir)
                return
            except Exception as e:
                self._fail_over(e)
        self._record.add_artifact(path, subdir)

    def log_text(self, text: str, name: str) -> None:
        if self.live:
            try:
                self.tracker.client().log_text(self._run_id, text, name)
                return
            except Exception as e:
                self._fail_over(e)
        self._record.add_text(text, name)

    def log_figure(self, figure: Any, name: str) -> None:
        if not name.endswith((".png", ".svg", ".pdf")):
            name += ".png"
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / Path(name).name
            figure.savefig(path, dpi=120, bbox_inches="tight")
            parent = str(Path(name).parent)
            self.log_artifact(path, subdir=None if parent == "." else parent)

    def log_dataset(
        self,
        store_path: str | Path,
        digest: str,
        name: str,
        context: DatasetContext = "training",
    ) -> None:
        entry = {
            "name": name,
            "digest": str(digest),
            "source": str(Path(store_path).resolve()),
            "context": context,
        }
        if self.live:
            try:
                self.tracker.client().log_inputs(self._run_id, [dataset_input(**entry)])
                return
            except Exception as e:
                self._fail_over(e)
        self._record.add_dataset(entry)


def dataset_input(name: str, digest: str, source: str, context: str) -> Any:
    """An MLflow ``DatasetInput`` for a store on disk, built without reading the store.

    ``MetaDataset`` + the "local" dataset source is what ``mlflow.log_input`` would log; we
    pass it to ``MlflowClient.log_inputs`` with our run id instead of the fluent active run.
    """
    import_mlflow()
    from mlflow.data.dataset_source_registry import get_dataset_source_from_json
    from mlflow.data.meta_dataset import MetaDataset
    from mlflow.entities import Dataset, DatasetInput, InputTag

    src = get_dataset_source_from_json(json.dumps({"uri": source}), source_type="local")
    ds = MetaDataset(src, name=name, digest=digest[:MAX_DATASET_DIGEST_CHARS]).to_dict()
    tags = [InputTag(T.DATASET_CONTEXT, context)]
    if len(digest) > MAX_DATASET_DIGEST_CHARS:
        tags.append(InputTag(T.DATASET_FULL_DIGEST, digest[:500]))
    entity = Dataset(
        name=ds["name"], digest=ds["digest"], source_type=ds["source_type"], source=ds["source"]
    )
    return DatasetInput(dataset=entity, tags=tags)
