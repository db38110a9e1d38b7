"""The paper's tasks, registered by name (``get_task("gear-insert")``)."""

from __future__ import annotations

from crdagger.sim.tasks.base import (
    Case,
    Policy,
    StageHistory,
    Task,
    TaskConfig,
    TaskPhysics,
    TrainingDefaults,
)

__all__ = [
    "Case",
    "Policy",
    "StageHistory",
    "Task",
    "TaskConfig",
    "TaskPhysics",
    "TrainingDefaults",
    "get_task",
    "task_names",
    "training_defaults",
    "TASKS",
]


def _registry() -> dict[str, type[Task]]:
    from crdagger.sim.tasks.belt_assembly import BeltAssemblyTask
    from crdagger.sim.tasks.book_flip import BookFlipTask
    from crdagger.sim.tasks.cable_routing import CableRoutingTask
    from crdagger.sim.tasks.gear_insert import GearInsertTask
    from crdagger.sim.tasks.gear_mesh import GearMeshTask

    return {
        t.name: t
        for t in (GearMeshTask, BookFlipTask, BeltAssemblyTask, GearInsertTask, CableRoutingTask)
    }


TASKS: dict[str, type[Task]] = _registry()


def task_names() -> list[str]:
    return list(TASKS)


def get_task(name: str, **kwargs) -> Task:
    """Instantiate a registered task; an unknown name raises ``KeyError`` listing valid ones."""
    try:
        cls = TASKS[name]
    except KeyError:
        raise KeyError(f"unknown task {name!r}; valid tasks: {', '.join(TASKS)}") from None
    return cls(**kwargs)


def training_defaults(name: str) -> TrainingDefaults:
    """A registered task's measured training sizes (no task is built); an unknown name raises
    ``KeyError`` listing valid ones."""
    try:
        return TASKS[name].training
    except KeyError:
        raise KeyError(f"unknown task {name!r}; valid tasks: {', '.join(TASKS)}") from None
