"""Where things live under ``data/``, and how commands find "the latest" of each.

Every command that reads defaults to the newest matching item here, so the user's examples
(`crdagger collect`, `crdagger train --sampler post-onset`, ...) work as typed once the earlier
steps have run; when an input is missing, :class:`MissingStepError` says which step to run.

Layout (all under the workspace root, the current directory unless ``CRDAGGER_HOME`` is set)::

    data/stores/<task>/<kind>-<UTC stamp>.zarr     kind: demos | corrections | rollouts | ...
    data/models/<task>/<method>-<UTC stamp>/       a checkpoint directory
    data/mlflow.db                                 the embedded MLflow store
    reports/                                       figures and tables

Only *complete* outputs are "the latest": a step that was killed, failed or is still running
must not become the next step's default input. Completion is marked explicitly, last:

- a model directory gets the file ``COMPLETE`` when its training run has returned
  (:func:`mark_model_complete`; ``crdagger train --resume DIR`` continues an unfinished one);
- a store gets the root attribute ``complete``: false while a command writes it, true once
  the command's write session has ended cleanly (:func:`store_session`); a session that fails
  before writing an episode removes the store it created.

Outputs made before these markers existed count as complete when they read so: a store with
episodes whose writer let go of it (its lock file holds no pid: not killed, not running); a
model directory holding a checkpoint whose ``loss.csv`` reached the run's last step (or its
early stop), or a checkpoint that is no training run (no ``train_request.json``).
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import re
import shutil
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

DEFAULT_TASK = "gear-insert"
STORE_KINDS = ("demos", "corrections", "rollouts", "evaluations")
_STAMP = "%Y%m%dT%H%M%S%fZ"
_NAME = re.compile(r"^(?P<kind>[a-z0-9-]+?)-(?P<stamp>\d{8}T\d{12}Z)(?:\.zarr)?$")


class MissingStepError(LookupError):
    """An input a command needs does not exist yet; the message names the step to run."""


def root() -> Path:
    return Path(os.environ.get("CRDAGGER_HOME", ".")).resolve()


def data_dir() -> Path:
    return root() / "data"


def reports_dir() -> Path:
    return root() / "reports"


def stamp() -> str:
    return datetime.now(UTC).strftime(_STAMP)


def new_store_path(task: str, kind: str) -> Path:
    """A fresh, unused store path ``data/stores/<task>/<kind>-<stamp>.zarr``."""
    d = data_dir() / "stores" / task
    d.mkdir(parents=True, exist_ok=True)
    return d / f"{kind}-{stamp()}.zarr"


def new_model_dir(task: str, method: str) -> Path:
    d = data_dir() / "models" / task
    d.mkdir(parents=True, exist_ok=True)
    return d / f"{method}-{stamp()}"


def _entries(sub: str, task: str | None, kind: str | None) -> list[tuple[str, str, Path]]:
    base = data_dir() / sub
    tasks = [task] if task else sorted(p.name for p in base.glob("*") if p.is_dir())
    out = []
    for t in tasks:
        for p in (base / t).glob("*"):
            m = _NAME.match(p.name)
            if m and (kind is None or m["kind"] == kind):
                out.append((m["stamp"], t, p))
    return sorted(out)


_HOW_TO_MAKE = {
    "demos": "crdagger collect --mode expert --task {task}",
    "corrections": "crdagger collect --mode delta --task {task}",
    "rollouts": "crdagger eval --task {task}",
    "evaluations": "crdagger eval --task {task}",
    "base": "crdagger train --method base --task {task}",
}


def how_to_make(kind: str, task: str) -> str:
    return _HOW_TO_MAKE.get(kind, f"crdagger train --method {kind} --task {task}").format(task=task)


def stores(task: str, kind: str) -> list[Path]:
    """Every complete store of ``kind`` for ``task``, oldest first."""
    return [p for _, _, p in _entries("stores", task, kind) if is_complete(p)]


def latest_store(task: str, kind: str) -> Path:
    """The newest complete store of ``kind`` for ``task``; :class:`MissingStepError` if none."""
    return _latest("stores", task, kind, f"no {kind} store for task {task!r}")


def latest_model(task: str, method: str) -> Path:
    """The newest complete checkpoint directory of ``method`` for ``task``."""
    return _latest("models", task, method, f"no {method} model for task {task!r}")


def complete_models(task: str, method: str) -> list[Path]:
    """Every complete checkpoint directory of ``method`` for ``task``, newest first."""
    return [p for _, _, p in reversed(_entries("models", task, method)) if is_complete(p)]


def default_task() -> str:
    """The task of the most recent complete store or model, else ``DEFAULT_TASK``."""
    found = _entries("stores", None, None) + _entries("models", None, None)
    for _, task, p in sorted(found, reverse=True):
        if is_complete(p):
            return task
    return DEFAULT_TASK


def _latest(sub: str, task: str, kind: str, what: str) -> Path:
    found = _entries(sub, task, kind)
    for _, _, p in reversed(found):
        if is_complete(p):
            return p
    where = data_dir() / sub / task
    make = f"run `{how_to_make(kind, task)}` first"
    if not found:
        raise MissingStepError(f"{what} under {where}: {make}")
    newest = found[-1][2]
    if sub == "models" and (newest / REQUEST_FILE).is_file():
        make = f"resume it with `crdagger train --resume {newest}`, or {make}"
    raise MissingStepError(
        f"{what} under {where} is complete (the newest, {newest}, is unfinished): {make}"
    )


# ---------------------------------------------------------------------------------------------
# completion markers

COMPLETE_FILE = "COMPLETE"
"""Written last into a model directory whose training run has returned."""
STORE_COMPLETE_ATTR = "complete"
"""Root attribute of a store: false while a command writes it, true when it ended cleanly."""
REQUEST_FILE = "train_request.json"  # a training run's directory (crdagger.training.methods)


def is_complete(path: Path) -> bool:
    """Whether ``path`` (a store or a model directory) may be resolved as a latest input."""
    path = Path(path)
    if (path / "zarr.json").is_file():
        return _store_complete(path)
    return _model_complete(path)


def mark_model_complete(directory: Path, complete: bool = True) -> None:
    """Write (or, ``complete=False``, remove) a model directory's ``COMPLETE`` marker."""
    f = Path(directory) / COMPLETE_FILE
    if complete:
        f.write_text(stamp() + "\n")
    else:
        f.unlink(missing_ok=True)


@contextlib.contextmanager
def store_session(path: str | os.PathLike[str], task: str) -> Iterator[Any]:
    """One command's write session on a store (created for ``task`` if it does not exist):
    yields its :class:`~crdagger.data.store.EpisodeWriter`. The store is marked incomplete
    while the session runs and complete when it ends without an error; if it fails, a store
    this session created and left without episodes is removed (nothing stays behind for a
    later default to pick up; stored episodes are never deleted)."""
    from crdagger.data.store import EpisodeStore

    path = Path(path)
    created = not path.exists()
    store = EpisodeStore.create(path, task, exist_ok=True)
    with store.writer() as writer:
        _set_store_complete(path, False)
        try:
            yield writer
        except BaseException:
            store.refresh()
            if created and len(store) == 0:  # removed while this session still holds the lock
                shutil.rmtree(path, ignore_errors=True)
            raise
        _set_store_complete(path, True)


def _set_store_complete(path: Path, complete: bool) -> None:
    import zarr

    # Under the writer's lock; zarr rewrites the root zarr.json through a temporary file.
    zarr.open_group(str(path), mode="r+").attrs[STORE_COMPLETE_ATTR] = complete


def _store_complete(path: Path) -> bool:
    try:
        doc = json.loads((path / "zarr.json").read_text())
        attrs = doc.get("attributes", {})
        episodes = path / "episodes"
        if not episodes.is_dir() or not any(e.is_dir() for e in os.scandir(episodes)):
            return False  # an empty store is nobody's input
        if STORE_COMPLETE_ATTR in attrs:
            return attrs[STORE_COMPLETE_ATTR] is True
        # Made before the marker: complete unless a writer holds it or died holding it (the
        # writer clears its pid from the lock file when it lets go).
        lock = path / "_staging" / "writer.lock"
        return not lock.is_file() or not lock.read_text().strip()
    except (OSError, ValueError, AttributeError):
        return False


def _model_complete(d: Path) -> bool:
    if not d.is_dir():
        return False
    if (d / COMPLETE_FILE).is_file():
        return True
    if not ((d / "config.json").is_file() and (d / "weights.pt").is_file()):
        return False
    if not (d / REQUEST_FILE).is_file():
        return True  # a checkpoint made outside a training run
    return _fit_reached_its_end(d)


def _fit_reached_its_end(d: Path) -> bool:
    """A run from before the marker: did its loss curve reach the fit's last step (or an early
    stop)? ``loss.csv`` is rewritten with every resumable state and at the end."""
    try:
        fit = json.loads((d / "config.json").read_text())["fit"]
        with open(d / "loss.csv", newline="") as f:
            rows = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]
        if not rows or rows[-1]["epoch"] <= 0:
            return False
        step = rows[-1]["step"]
        steps_per_epoch = round(step / rows[-1]["epoch"])
        total = fit["epochs"] * steps_per_epoch
        if fit.get("max_steps") is not None:
            total = min(total, fit["max_steps"])
        if step >= total:
            return True
        patience = fit.get("early_stop_patience")
        if patience is None:
            return False
        best, bad = math.inf, 0  # as the fit loop counts validations without improvement
        for r in rows:
            v = r["val_loss"]
            if math.isnan(v) or v < best:  # without validation data every one "improves"
                best, bad = (best if math.isnan(v) else v), 0
            else:
                bad += 1
        return bad >= patience
    except (OSError, ValueError, KeyError, TypeError, ZeroDivisionError):
        return False
