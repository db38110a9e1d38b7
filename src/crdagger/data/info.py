"""A summary of a store: episodes, streams with their rates and sizes (in all and per episode),
modes, success, faults."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from crdagger.data.errors import StoreError
from crdagger.data.schema import STREAMS
from crdagger.data.store import LABELS_DIR, EpisodeStore

__all__ = ["dir_size_bytes", "store_info"]

# Rates are estimated from this many episodes spread over the store: reading every episode's
# timestamps of a large store would make `info` as slow as `validate`.
_RATE_SAMPLE = 32


def dir_size_bytes(path: str | os.PathLike[str]) -> int:
    """Bytes of all files below ``path`` (apparent size)."""
    total = 0
    for root, _dirs, files in os.walk(path):
        for f in files:
            try:
                total += os.lstat(os.path.join(root, f)).st_size
            except OSError:
                pass
    return total


def _rate(t: np.ndarray) -> float | None:
    if len(t) < 2:
        return None
    dt = float(np.median(np.diff(t)))
    return 1.0 / dt if dt > 0 else None


def store_info(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Summary of the store at ``path`` as JSON-able dict (raises ``StoreError`` if it is not a
    readable store; corrupt episodes are counted, not fatal)."""
    store = EpisodeStore.open(path)
    table = store.table(skip_corrupt=True)
    ids = [i for i in store if i not in table.attrs["corrupt"]]
    sample = (
        ids
        if len(ids) <= _RATE_SAMPLE
        else [ids[k] for k in np.linspace(0, len(ids) - 1, _RATE_SAMPLE).astype(int)]
    )
    streams: dict[str, Any] = {}
    for name in STREAMS:
        present = [i for i in ids if name in store.streams(i)]
        rows = int(sum(store.rows(i, name) for i in present))
        rates = []
        for i in sample:
            if i in present:
                try:
                    r = _rate(store.read(i, name, "t")["t"])
                except StoreError:
                    continue
                if r is not None:
                    rates.append(r)
        size = sum(dir_size_bytes(store.episode_dir(i) / name) for i in present)
        streams[name] = {
            "episodes": len(present),
            "rows": rows,
            "rate_hz": float(np.median(rates)) if rates and not STREAMS[name].events else None,
            "events_per_episode": rows / len(present) if present and STREAMS[name].events else None,
            "bytes": int(size),
            "bytes_per_episode": size / len(present) if present else None,
        }
    n = len(table)
    modes = table["correction_mode"].value_counts().to_dict() if n else {}
    success = int(table["success"].sum()) if n else 0
    labels = None
    if store.has_labels():
        try:
            li = store.labels_info() or {}
            labels = {
                "run": store._labels_run,
                "config": li.get("config"),
                "episodes": len(li.get("episodes", [])),
                "warnings": len(li.get("summary", {}).get("warnings", [])),
            }
        except StoreError as e:
            labels = {"run": store._labels_run, "error": str(e)}
    return {
        "path": str(store.path),
        "task": store.task,
        "schema_version": store.attrs["crdagger_schema_version"],
        "episodes": len(store),
        "corrupt_episodes": list(table.attrs["corrupt"]),
        # episode (as a string: JSON keys) -> why it is faulted; training skips these.
        "faulted_episodes": {
            str(i): store.meta(i).fault for i in ids if store.meta(i).fault is not None
        },
        "obs_width": store.obs_width,
        "image_shape": list(store.image_shape) if store.image_shape else None,
        "duration_s_total": float(table["duration_s"].sum()) if n else 0.0,
        "modes": {str(k): int(v) for k, v in modes.items()},
        "success": success,
        "success_rate": success / n if n else None,
        "whole_episode_corrections": int(table["whole_episode_correction"].sum()) if n else 0,
        "streams": streams,
        "labels": labels,
        "labels_bytes": dir_size_bytes(Path(store.path) / LABELS_DIR),
        "bytes": dir_size_bytes(store.path),
        # The episodes' own bytes (labels and store metadata apart), per readable episode.
        "bytes_per_episode": (
            sum(dir_size_bytes(store.episode_dir(i)) for i in ids) / len(ids) if ids else None
        ),
    }
