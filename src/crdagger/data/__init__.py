"""The episode store (zarr v3), its schema, decomposition into labels, and the tools around it.

Collection code::

    store = EpisodeStore.create("data/gear.zarr", task="gear-insert")   # or .open(path)
    with store.writer() as w:                       # exclusive lock for this process
        with w.begin() as rec:                      # one episode, invisible until commit
            rec.append("robot", t, pose_meas=..., twist_meas=..., pose_cmd=..., pose_ref=...,
                       wrench_wrist=..., wrench_contact=...)
            rec.append("buttons", t, state=1)
            rec.commit(EpisodeMeta(task="gear-insert", correction_mode="delta", success=True))

Training code::

    store = EpisodeStore.open(path)
    store.read(i, "labels", ["delta_pose9", "wrench"], slice(a, b))   # lazy window

Names are imported lazily so that ``crdagger.data.schema`` stays cheap to import.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "SCHEMA_VERSION": "schema",
    "STREAMS": "schema",
    "CorrectionMode": "schema",
    "EpisodeMeta": "schema",
    "Episode": "episode",
    "EpisodeStore": "store",
    "EpisodeWriter": "store",
    "EpisodeRecorder": "store",
    "append_episode": "store",
    "StoreError": "errors",
    "NotAStoreError": "errors",
    "SchemaVersionError": "errors",
    "StoreLockedError": "errors",
    "EpisodeCorruptError": "errors",
    "MissingStreamError": "errors",
    "MissingLabelsError": "errors",
    "validate_store": "validate",
    "ValidationReport": "validate",
    "DecomposeConfig": "decompose",
    "decompose_store": "decompose",
    "decompose_episode": "decompose",
    "merge_stores": "merge",
    "ExportConfig": "export",
    "export_diffusion_policy": "export",
    "store_info": "info",
    "plot_episode": "plots",
    "SyntheticEpisodeConfig": "synthetic",
    "synthetic_episode": "synthetic",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    try:
        module = _EXPORTS[name]
    except KeyError:
        raise AttributeError(f"module 'crdagger.data' has no attribute {name!r}") from None
    return getattr(importlib.import_module(f"crdagger.data.{module}"), name)


def __dir__() -> list[str]:
    return __all__
