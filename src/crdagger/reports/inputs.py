"""Default inputs of the reports: which stores of the workspace ``crdagger report`` reads when
the user names none (see :mod:`crdagger.workspace` for the layout).

* corrections of a mode: the newest ``corrections`` store of the task holding episodes of that
  mode (delta and take-over are usually collected into separate stores);
* demos and evaluations: the newest ``demos`` / ``evaluations`` store
  (:func:`crdagger.workspace.latest_store`; an evaluation store holds the evaluated policy and
  its matched base arm).

A missing input raises :class:`~crdagger.workspace.MissingStepError` naming the command to run.
"""

from __future__ import annotations

from pathlib import Path

from crdagger import workspace
from crdagger.workspace import MissingStepError

__all__ = ["collect_command", "corrections_store", "stores_of_kind"]

_MODE_NAMES = {"delta": "on-policy delta", "takeover": "take-over", "expert": "expert demo"}


def stores_of_kind(task: str, kind: str) -> list[Path]:
    """The task's stores of ``kind``, oldest first (:func:`crdagger.workspace.stores`)."""
    return workspace.stores(task, kind)


def collect_command(mode: str, task: str) -> str:
    return f"crdagger collect --mode {mode} --task {task}"


def _modes_in(path: Path) -> set[str] | None:
    from crdagger.data.errors import StoreError
    from crdagger.data.store import EpisodeStore

    try:
        s = EpisodeStore.open(path)
        return {s.meta(i).correction_mode for i in s.episode_ids}
    except StoreError:
        return None  # unreadable or foreign: not a candidate (crdagger data validate says why)


def corrections_store(task: str, mode: str) -> Path:
    """The newest ``corrections`` store of ``task`` that holds ``mode`` episodes."""
    found = stores_of_kind(task, "corrections")
    for p in reversed(found):
        modes = _modes_in(p)
        if modes and mode in modes:
            return p
    name = _MODE_NAMES.get(mode, mode)
    where = workspace.data_dir() / "stores" / task
    if not found:
        raise MissingStepError(
            f"no corrections store for task {task!r} under {where}: run "
            f"`{collect_command(mode, task)}` first"
        )
    raise MissingStepError(
        f"no corrections store for task {task!r} holds {name} episodes (correction_mode "
        f"{mode!r}; looked at {len(found)} under {where}): run `{collect_command(mode, task)}` "
        "first, or name a store explicitly"
    )
