"""Where runs go, and whether that store can be used right now (no mlflow import here).

* :func:`default_tracking_uri`: ``MLFLOW_TRACKING_URI`` if set, else the embedded sqlite store
  ``sqlite:///<workspace>/data/mlflow.db``.
* :func:`preflight`: a fast check (sqlite: take and drop the write lock; http: GET ``/health``)
  so an unreachable server or a locked store is reported in about a second, not after MLflow's
  own retries (up to minutes for HTTP, 20 s per call for a locked sqlite file).
* :func:`is_unavailable`: tells "the store is not there / not writable" (-> pending record)
  from "the call was wrong" (-> raise).
* :func:`setup_lock`: serialises opening (and so creating) a sqlite store across processes.
"""

from __future__ import annotations

import fcntl
import os
import re
import sqlite3
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from crdagger import workspace

ENV_URI = "MLFLOW_TRACKING_URI"
PENDING_DIRNAME = "pending-runs"
ARTIFACTS_DIRNAME = "mlartifacts"


def default_tracking_uri() -> str:
    """``MLFLOW_TRACKING_URI`` if set, else ``sqlite:///<data dir>/mlflow.db`` (absolute)."""
    env = os.environ.get(ENV_URI, "").strip()
    if env:
        return env
    return "sqlite:///" + str(workspace.data_dir() / "mlflow.db")


def default_pending_dir() -> Path:
    return workspace.data_dir() / PENDING_DIRNAME


def is_http(uri: str) -> bool:
    return uri.startswith(("http://", "https://"))


def sqlite_path(uri: str) -> Path | None:
    """The database file of a ``sqlite:///`` URI (None for other schemes and in-memory)."""
    if not uri.startswith("sqlite://"):
        return None
    rest = uri[len("sqlite://") :].split("?", 1)[0]
    if rest in ("", "/", "/:memory:"):
        return None
    # sqlite:///rel/path.db -> "/rel/path.db" (relative); sqlite:////abs/path.db -> "//abs/..."
    rest = rest[1:] if rest.startswith("/") else rest
    return Path(rest).resolve() if not rest.startswith("/") else Path(rest)


def artifact_root_for(uri: str) -> str | None:
    """Experiments in a sqlite store keep artifacts beside it (``data/mlartifacts``), not in cwd."""
    path = sqlite_path(uri)
    return (path.parent / ARTIFACTS_DIRNAME).as_uri() if path is not None else None


def store_exists(uri: str) -> bool:
    """False only for a sqlite store whose file does not exist yet (nothing logged)."""
    path = sqlite_path(uri)
    return path is None or (path.exists() and path.stat().st_size > 0)


@contextmanager
def setup_lock(db: Path | None) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``<db>.lock`` (no-op for stores that are not sqlite files).

    MLflow creates a fresh sqlite database's tables and runs its migrations without a lock, so
    two commands opening a new workspace at once both migrate, and one crashes (``Online
    migration expected to match one row``, ``table experiments already exists``). The lock is
    the kernel's: released when the holder exits, even by SIGKILL, so it never goes stale.
    """
    if db is None:
        yield
        return
    db.parent.mkdir(parents=True, exist_ok=True)
    with open(db.with_name(db.name + ".lock"), "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def preflight(uri: str, timeout_s: float = 5.0, write: bool = True) -> str | None:
    """None if ``uri`` looks usable, else a short reason (``database is locked``, ...)."""
    path = sqlite_path(uri)
    if path is not None:
        return _preflight_sqlite(path, timeout_s, write)
    if is_http(uri):
        return _preflight_http(uri, timeout_s)
    return None  # other stores (postgresql, databricks, ...): MLflow's own errors decide


def _preflight_sqlite(path: Path, timeout_s: float, write: bool) -> str | None:
    try:
        if write:
            path.parent.mkdir(parents=True, exist_ok=True)
        elif not path.exists():
            return None
        con = sqlite3.connect(str(path), timeout=timeout_s, isolation_level=None)
        try:
            if write:
                con.execute("BEGIN IMMEDIATE")  # the lock every MLflow write takes
                con.execute("ROLLBACK")
            else:
                con.execute("SELECT name FROM sqlite_master LIMIT 1").fetchall()
        finally:
            con.close()
    except (OSError, sqlite3.Error) as e:
        return describe(e)
    return None


def _preflight_http(uri: str, timeout_s: float) -> str | None:
    import requests

    try:
        requests.get(uri.rstrip("/") + "/health", timeout=timeout_s)
    except requests.RequestException as e:
        return describe(e)
    return None  # any HTTP answer means something is listening; MLflow reports the rest


# MlflowException error codes that mean "the request was wrong", not "the store is gone".
_CALLER_ERRORS = {
    "INVALID_PARAMETER_VALUE",
    "RESOURCE_ALREADY_EXISTS",
    "RESOURCE_DOES_NOT_EXIST",
    "INVALID_STATE",
    "BAD_REQUEST",
    "NOT_FOUND",
}


def is_unavailable(exc: BaseException) -> bool:
    """True for errors that mean the store cannot be reached or written right now."""
    seen = 0
    e: BaseException | None = exc
    while e is not None and seen < 8:
        if isinstance(e, OSError | sqlite3.Error):
            return True
        mod = type(e).__module__
        if mod.startswith("sqlalchemy") and type(e).__name__ in (
            "OperationalError",
            "DatabaseError",
            "InterfaceError",
            "TimeoutError",
        ):
            return True
        if type(e).__name__ == "MlflowException":
            return getattr(e, "error_code", None) not in _CALLER_ERRORS
        e = e.__cause__ or e.__context__
        seen += 1
    return False


_REASONS = [
    (
        re.compile(r"database is locked", re.I),
        "database is locked: another process holds a write lock",
    ),
    (re.compile(r"readonly database", re.I), "the database file is read-only"),
    (re.compile(r"unable to open database file", re.I), "cannot open the database file"),
    (re.compile(r"file is not a database", re.I), "the file is not an sqlite database"),
    (re.compile(r"connection refused", re.I), "connection refused"),
    (
        re.compile(r"name or service not known|nodename nor servname|failed to resolve", re.I),
        "host name not found",
    ),
    (re.compile(r"timed out|timeout", re.I), "connection timed out"),
    (
        re.compile(r"out-of-date database schema|mlflow db upgrade", re.I),
        "the database schema is out of date: run `mlflow db upgrade <uri>`",
    ),
]


def describe(exc: BaseException) -> str:
    """A one-line reason for an unavailable store."""
    text = f"{exc}"
    for pattern, reason in _REASONS:
        if pattern.search(text):
            return reason
    if isinstance(exc, OSError) and exc.strerror:
        return f"{exc.strerror}: {exc.filename}" if exc.filename else exc.strerror
    first = text.strip().splitlines()[0] if text.strip() else type(exc).__name__
    return first[:200]
