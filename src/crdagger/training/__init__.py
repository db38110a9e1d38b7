"""Training: one fit loop shared by every update method, the datasets, the method registry.

::

    from crdagger.training import resolve_request, train
    request = resolve_request("base", task="gear-insert", fit=FitConfig(epochs=30, seed=0))
    result = train(request)                     # result.out_dir is a policy checkpoint

Names are imported lazily (torch is imported only when a training name is used).
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "FitCallback": "fit",
    "FitConfig": "fit",
    "FitResult": "fit",
    "TensorBatches": "fit",
    "fit": "fit",
    "load_fit_state": "fit",
    "BaseDataset": "datasets",
    "EpisodeItem": "datasets",
    "SampleConfig": "datasets",
    "split_episodes": "datasets",
    "store_identity": "datasets",
    "METHODS": "methods",
    "Method": "methods",
    "MethodNotImplementedError": "methods",
    "TrainRequest": "methods",
    "TrainResult": "methods",
    "get_method": "methods",
    "load_request": "methods",
    "register_method": "methods",
    "resolve_request": "methods",
    "train": "methods",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    try:
        module = _EXPORTS[name]
    except KeyError:
        raise AttributeError(f"module 'crdagger.training' has no attribute {name!r}") from None
    return getattr(importlib.import_module(f"crdagger.training.{module}"), name)


def __dir__() -> list[str]:
    return __all__
