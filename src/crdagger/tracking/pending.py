"""Pending-run records: what a run would have logged, kept on disk while the store is down.

One JSON file per run, ``data/pending-runs/<uuid>.json``, rewritten atomically (temp file +
``os.replace``) whenever it changes, so a crash leaves the last complete version. Files and
directories logged as artifacts are copied beside it (``<uuid>.files/``) up to
:data:`COPY_LIMIT_BYTES` per artifact; bigger ones (checkpoints, stores) are referenced by
absolute path — they are the step's own outputs and stay where the step wrote them.

Record layout (schema 1)::

    {"schema": 1, "id": "<uuid>", "created": "<iso>", "pid": 123, "host": "...",
     "tracking_uri": "<uri that was unavailable>", "reason": "...",
     "experiment": "gear-insert", "name": "train-...", "run_id": null | "<id of a live run
     that lost its store mid-way>", "parent_run_id": null | "...", "parent_pending_id": null,
     "status": "RUNNING" | "FINISHED" | "FAILED" | "KILLED",
     "start_time_ms": 0, "end_time_ms": null,
     "params": {"a.b": "1"}, "tags": {"crdagger.step": "train"},
     "metrics": [["loss", 0.5, <timestamp ms>, <step>], ...],
     "artifacts": [{"path": "...", "subdir": null, "copied": true, "source": "..."}],
     "datasets": [{"name": ..., "digest": ..., "source": ..., "context": "training"}]}

``crdagger runs sync`` (:func:`crdagger.tracking.sync.sync_pending`) replays each record into
the now reachable store and deletes it only after its run is terminated there; a file that is
not a record is named (:func:`scan_records`) and kept.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import time
import uuid
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

SCHEMA = 1
COPY_LIMIT_BYTES = 64 * 1024 * 1024
_REQUIRED = (
    "id", "experiment", "name", "status", "start_time_ms", "params", "tags", "metrics",
    "artifacts", "datasets",
)  # fmt: skip


def now_ms() -> int:
    return int(time.time() * 1000)


def _size(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


class PendingRecord:
    """A run being written to disk instead of the store."""

    def __init__(self, path: Path, data: dict[str, Any]):
        self.path = path
        self.data = data

    @property
    def id(self) -> str:
        return self.data["id"]

    @property
    def files_dir(self) -> Path:
        return self.path.with_suffix(".files")

    @classmethod
    def create(
        cls,
        pending_dir: Path,
        *,
        tracking_uri: str,
        reason: str,
        experiment: str,
        name: str,
        run_id: str | None = None,
        parent_run_id: str | None = None,
        parent_pending_id: str | None = None,
        start_time_ms: int | None = None,
        params: dict[str, str] | None = None,
        tags: dict[str, str] | None = None,
    ) -> PendingRecord:
        pending_dir.mkdir(parents=True, exist_ok=True)
        rid = uuid.uuid4().hex
        data = {
            "schema": SCHEMA,
            "id": rid,
            "created": datetime.now(UTC).isoformat(),
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "tracking_uri": tracking_uri,
            "reason": reason,
            "experiment": experiment,
            "name": name,
            "run_id": run_id,
            "parent_run_id": parent_run_id,
            "parent_pending_id": parent_pending_id,
            "status": "RUNNING",
            "start_time_ms": start_time_ms or now_ms(),
            "end_time_ms": None,
            "params": dict(params or {}),
            "tags": dict(tags or {}),
            "metrics": [],
            "artifacts": [],
            "datasets": [],
        }
        rec = cls(pending_dir / f"{rid}.json", data)
        rec.save()
        return rec

    @classmethod
    def load(cls, path: Path) -> PendingRecord:
        """Read a record; :class:`ValueError` says what is wrong with a file that is not one."""
        try:
            data = json.loads(path.read_text())
        except UnicodeDecodeError as e:
            raise ValueError(f"not valid JSON (not UTF-8 text: {e.reason})") from None
        except json.JSONDecodeError as e:
            raise ValueError(
                f"not valid JSON ({e.msg} at line {e.lineno} column {e.colno})"
            ) from None
        if not isinstance(data, dict):
            raise ValueError(f"not a pending-run record (a JSON {type(data).__name__})")
        if data.get("schema") != SCHEMA:
            raise ValueError(f"unknown pending-record schema {data.get('schema')!r}")
        missing = [k for k in _REQUIRED if k not in data]
        if missing:
            raise ValueError(f"not a complete pending-run record (missing {', '.join(missing)})")
        return cls(path, data)

    def save(self) -> None:
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(self.data, indent=1))
        os.replace(tmp, self.path)

    # -- what a run handle writes (each call saves, except metrics: the handle saves on flush)

    def add_params(self, params: dict[str, str]) -> None:
        self.data["params"].update(params)
        self.save()

    def add_tags(self, tags: dict[str, str]) -> None:
        self.data["tags"].update(tags)
        self.save()

    def add_metrics(self, rows: list[tuple[str, float, int, int]]) -> None:
        self.data["metrics"].extend([list(r) for r in rows])

    def add_artifact(self, path: Path, subdir: str | None) -> None:
        path = path.resolve()
        entry: dict[str, Any] = {
            "path": str(path),
            "subdir": subdir,
            "copied": False,
            "source": str(path),
        }
        if _size(path) <= COPY_LIMIT_BYTES:
            # a copy survives a command that logs a temp file and deletes it afterwards
            dest = self.files_dir / f"{len(self.data['artifacts']):04d}" / path.name
            dest.parent.mkdir(parents=True, exist_ok=True)
            if path.is_dir():
                shutil.copytree(path, dest)
            else:
                shutil.copy2(path, dest)
            entry.update(path=str(dest), copied=True)
        self.data["artifacts"].append(entry)
        self.save()

    def add_text(self, text: str, name: str) -> None:
        dest = self.files_dir / f"{len(self.data['artifacts']):04d}" / Path(name).name
        dest.parent.mkdir(parents=True, exist_ok=True)
        dest.write_text(text)
        subdir = str(Path(name).parent) if Path(name).parent != Path(".") else None
        self.data["artifacts"].append(
            {"path": str(dest), "subdir": subdir, "copied": True, "source": None}
        )
        self.save()

    def add_dataset(self, entry: dict[str, Any]) -> None:
        self.data["datasets"].append(entry)
        self.save()

    def finish(self, status: str, error: str | None = None) -> None:
        from crdagger.tracking import tags as T

        self.data["status"] = status
        self.data["end_time_ms"] = now_ms()
        if error:
            self.data["tags"][T.ERROR] = error
        self.save()

    def delete(self) -> None:
        shutil.rmtree(self.files_dir, ignore_errors=True)
        self.path.unlink(missing_ok=True)


def scan_records(pending_dir: Path) -> tuple[list[PendingRecord], list[tuple[Path, str]]]:
    """The readable records, oldest first, and ``(path, what is wrong)`` for each file that is
    not one (a record cut off by a full disk, a file edited by hand). Unreadable files are
    reported, never deleted: they may be the only copy of a run."""
    records, unreadable = [], []
    for p in sorted(pending_dir.glob("*.json")) if pending_dir.is_dir() else []:
        try:
            records.append(PendingRecord.load(p))
        except OSError as e:
            unreadable.append((p, f"cannot read it ({e.strerror or e})"))
        except ValueError as e:
            unreadable.append((p, str(e)))
    return sorted(records, key=lambda r: (r.data["start_time_ms"], r.id)), unreadable


def pid_alive(pid: Any, host: Any) -> bool:
    """Whether process ``pid`` on ``host`` may still be running.

    A process on another machine cannot be checked: False (its record or run was copied here,
    or the machine is gone). A pid that was reused by an unrelated process reads as alive, so
    the answer errs on the side of leaving a run alone.
    """
    if host != socket.gethostname():
        return False
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except (OSError, TypeError, ValueError):
        return True
    return True


def process_alive(rec: PendingRecord) -> bool:
    """Whether the process that writes ``rec`` may still be running (then sync leaves it)."""
    return pid_alive(rec.data.get("pid"), rec.data.get("host"))


def summarize_unreadable(path: Path, problem: str) -> dict[str, Any]:
    """A :func:`summarize` row for a file in the pending directory that is not a record."""
    return {
        "id": None,
        "path": str(path),
        "experiment": None,
        "name": None,
        "status": "unreadable",
        "created": None,
        "reason": f"{problem}; kept: fix or delete it",
        "tracking_uri": None,
        "metrics": 0,
        "params": 0,
        "artifacts": 0,
    }


def summarize(rec: PendingRecord) -> dict[str, Any]:
    d = rec.data
    return {
        "id": d["id"],
        "path": str(rec.path),
        "experiment": d["experiment"],
        "name": d["name"],
        "status": d["status"],
        "created": d["created"],
        "reason": d["reason"],
        "tracking_uri": d["tracking_uri"],
        "metrics": len(d["metrics"]),
        "params": len(d["params"]),
        "artifacts": len(d["artifacts"]),
    }
