"""What a recorded task name means, so records stay readable when a task's physics changes.

A store (root attribute ``task_revision``) and a checkpoint (``config.json`` key
``task_revision``) record, beside the task's name, the revision of that name when they were
written; a record without one predates revisions (revision 1). When a name takes on a new
meaning, its revision goes up and its old meaning gets a name of its own, so an old record
reads as the task it was recorded on — and is refused, by name, where the new one is expected:

- ``gear-insert`` revision 2 (issue 14): the gear also meshes with a neighbouring gear
  (:mod:`crdagger.sim.tasks.gear_mesh`). Revision 1, the gear without a neighbour's teeth, is
  ``gear-insert-nomesh``.

Pure Python with no imports, so the store and the checkpoint code read it without loading
MuJoCo.
"""

from __future__ import annotations

CURRENT: dict[str, int] = {"gear-insert": 2}
"""Names whose meaning changed -> their revision now (every other name: 1)."""
RENAMED: dict[tuple[str, int], str] = {("gear-insert", 1): "gear-insert-nomesh"}
"""``(name, old revision)`` -> the name that meaning has now."""


def current_revision(task: str) -> int:
    """The revision a record of ``task`` written now carries."""
    return CURRENT.get(task, 1)


def recorded_task(task: str, revision: int | None) -> str:
    """The task a record of ``task`` written at ``revision`` (None: before revisions) is."""
    return RENAMED.get((task, 1 if revision is None else int(revision)), task)
