"""Merge stores into a new one (inputs are only read; the output appears all at once).

Episodes are copied chunk-for-chunk (no decoding) and renumbered in input order; each records
where it came from in ``meta.extra["merged_from"]``. Labels are derived data and are not
carried over: run ``crdagger decompose`` on the merged store.
"""

from __future__ import annotations

import os
import shutil
import uuid
from collections.abc import Sequence
from pathlib import Path

import zarr
from zarr.storage import LocalStore

from crdagger.data.errors import StoreError
from crdagger.data.store import EpisodeStore

__all__ = ["MIXED_TASK", "merge_stores"]

MIXED_TASK = "mixed"


def merge_stores(
    inputs: Sequence[str | os.PathLike[str]],
    out: str | os.PathLike[str],
    allow_mixed_tasks: bool = False,
) -> EpisodeStore:
    """Write every episode of ``inputs`` into a new store at ``out`` and return it.

    Refuses: an existing ``out``; an input given twice; a damaged input (full validation:
    metadata, row counts, every chunk decoded and its checksum verified); inputs of different tasks unless ``allow_mixed_tasks``
    (the merged store's task is then ``"mixed"``, with the list in root attr ``tasks``);
    different ``obs`` widths.
    """
    from crdagger.data.validate import validate_store

    out = Path(out)
    if not inputs:
        raise StoreError("merge needs at least one input store")
    if out.exists():
        raise StoreError(f"output {out} already exists; refusing to overwrite it")
    resolved = [Path(p).resolve() for p in inputs]
    if len(set(resolved)) != len(resolved):
        raise StoreError("an input store is given twice")
    stores = [EpisodeStore.open(p) for p in inputs]
    for s in stores:
        # Deep: decode every chunk (verifying its checksum), since a truncated or altered chunk
        # file exists and would otherwise be copied byte for byte into the merged store.
        report = validate_store(s.path, deep=True)
        if not report.ok:
            listed = "; ".join(str(p) for p in report.problems[:5])
            raise StoreError(
                f"input {s.path} has {len(report.problems)} problem(s) ({listed}); run "
                "`crdagger data validate` and repair or drop it before merging"
            )
    tasks = sorted({s.task for s in stores})
    if len(tasks) > 1 and not allow_mixed_tasks:
        raise StoreError(
            f"inputs hold different tasks {tasks}; pass --allow-mixed-tasks to merge anyway"
        )
    widths = {s.obs_width for s in stores} - {None}
    if len(widths) > 1:
        raise StoreError(f"inputs have different obs widths {sorted(widths)}; cannot merge")
    shapes = {s.image_shape for s in stores} - {None}
    if len(shapes) > 1:
        raise StoreError(f"inputs have different image shapes {sorted(shapes)}; cannot merge")
    task = tasks[0] if len(tasks) == 1 else MIXED_TASK
    tmp = out.parent / f".{out.name}.merging-{uuid.uuid4().hex}"
    try:
        merged = EpisodeStore.create(tmp, task=task)
        root = zarr.open_group(LocalStore(tmp), mode="r+")
        root.attrs.update(
            {
                "tasks": tasks,
                "obs_width": next(iter(widths)) if widths else None,
                **({"image_shape": list(next(iter(shapes)))} if shapes else {}),
                "merged_from": [
                    {"path": str(s.path), "task": s.task, "episodes": len(s)} for s in stores
                ],
            }
        )
        merged.refresh()
        with merged.writer() as w:
            for s in stores:
                for i in s:
                    lineage = {"merged_from": {"store": str(s.path), "episode": i}}
                    w.import_episode_dir(s.episode_dir(i), extra=lineage)
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return EpisodeStore.open(out)
