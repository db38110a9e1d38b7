"""Where things live under ``data/``, and how commands find "the latest" of each.

Every command that reads defaults to the newest matching item here, so the user's examples
(`crdagger collect`, `crdagger train --sampler post-onset`, ...) work as typed once the earlier
steps have run; when an input is missing, :class:`MissingStepError` says which step to run.

Layout (all under the workspace root, the current directory unless ``CRDAGGER_HOME`` is set)::

    data/stores/<task>/<kind>-<UTC stamp>.zarr     kind: demos | corrections | rollouts | ...
    data/models/<task>/<method>-<UTC stamp>/       a checkpoint directory
    data/mlflow.db                                 the embedded MLflow store
    reports/                                       figures and tables
"""

from __future__ import annotations

import os
import re
from datetime import UTC, datetime
from pathlib import Path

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
    """Every store of ``kind`` for ``task``, oldest first."""
    return [p for _, _, p in _entries("stores", task, kind)]


def latest_store(task: str, kind: str) -> Path:
    """The newest store of ``kind`` for ``task``; :class:`MissingStepError` if none."""
    found = _entries("stores", task, kind)
    if not found:
        raise MissingStepError(
            f"no {kind} store for task {task!r} under {data_dir() / 'stores' / task}: "
            f"run `{how_to_make(kind, task)}` first"
        )
    return found[-1][2]


def latest_model(task: str, method: str) -> Path:
    """The newest checkpoint directory of ``method`` for ``task``."""
    found = _entries("models", task, method)
    if not found:
        raise MissingStepError(
            f"no {method} model for task {task!r} under {data_dir() / 'models' / task}: "
            f"run `{how_to_make(method, task)}` first"
        )
    return found[-1][2]


def default_task() -> str:
    """The task of the most recent store or model in the workspace, else ``DEFAULT_TASK``."""
    found = _entries("stores", None, None) + _entries("models", None, None)
    return max(found)[1] if found else DEFAULT_TASK
