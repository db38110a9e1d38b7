"""What every report returns, and the few helpers the report modules share.

A report function is pure: stores (or paths) in, a :class:`Report` out — pandas tables, matplotlib
figures and a JSON-able numeric ``summary`` (what ``crdagger report NAME --json`` prints). Saving
is :meth:`Report.save` (``<figure>.png``, ``<table>.csv``, ``summary.json`` in one directory);
logging to MLflow is the command's job (``crdagger.cli.report``), so the library never imports
mlflow.
"""

from __future__ import annotations

import json
import math
import os
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from crdagger.data.store import EpisodeStore

if TYPE_CHECKING:
    import pandas as pd

__all__ = [
    "MODE_LABELS",
    "InputError",
    "Report",
    "StoreLike",
    "StoresArg",
    "episodes_of_mode",
    "open_store",
    "open_stores",
    "pyplot",
    "store_digest",
]

StoreLike = str | os.PathLike[str] | EpisodeStore
"""A store handle or the path of one."""
StoresArg = StoreLike | Sequence[StoreLike]
"""One store or several (their episodes are pooled)."""

MODE_LABELS = {
    "expert": "base demos",
    "delta": "on-policy delta",
    "takeover": "take-over",
    "offline": "observe-then-collect",
    "whole-episode": "whole-episode delta",
    "none": "policy rollout",
}
"""How each ``correction_mode`` is named in legends (the paper's names)."""


class InputError(ValueError):
    """A store given to a report lacks what the report needs; the message names it."""


def pyplot():
    """matplotlib's pyplot on the non-interactive Agg backend (reports only write files)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def open_store(store: StoreLike) -> EpisodeStore:
    return store if isinstance(store, EpisodeStore) else EpisodeStore.open(store)


def open_stores(stores: StoresArg | None) -> list[EpisodeStore]:
    if stores is None:
        return []
    if isinstance(stores, str | os.PathLike | EpisodeStore):
        stores = [stores]
    return [open_store(s) for s in stores]


def _holds(store: EpisodeStore) -> str:
    counts = Counter(store.meta(i).correction_mode for i in store.episode_ids)
    return ", ".join(f"{m} ×{n}" for m, n in sorted(counts.items())) or "no episodes"


def episodes_of_mode(
    stores: Iterable[EpisodeStore], modes: str | Sequence[str], role: str
) -> list[tuple[EpisodeStore, int]]:
    """``(store, episode)`` pairs whose ``correction_mode`` is in ``modes``.

    Raises :class:`InputError` naming the stores and what they hold when there is none, so a
    ``--takeover`` store of delta episodes is reported as such rather than as an empty plot.
    """
    modes = (modes,) if isinstance(modes, str) else tuple(modes)
    stores = list(stores)
    out = [(s, i) for s in stores for i in s.episode_ids if s.meta(i).correction_mode in modes]
    if not out:
        where = "; ".join(f"{s.path} holds {_holds(s)}" for s in stores) or "no store given"
        raise InputError(
            f"no episodes with correction_mode {' or '.join(repr(m) for m in modes)} for the "
            f"{role} ({where})"
        )
    return out


def store_digest(store: EpisodeStore, episodes: Iterable[int] | None = None) -> str:
    """The store's lineage digest (:meth:`EpisodeStore.digest`)."""
    return store.digest(None if episodes is None else list(episodes))


def jsonable(x: Any) -> Any:
    """Numbers as plain floats/ints, NaN as ``None`` (JSON has no NaN)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


@dataclass
class Report:
    """One report's results.

    Attributes:
        name: the report's name (``velocity-smoothness``, ...), also its default directory.
        summary: JSON-able numbers (NaN -> None), what ``--json`` prints.
        tables: name -> DataFrame, saved as ``<name>.csv``.
        figures: name -> matplotlib Figure, saved as ``<name>.png``.
        inputs: the stores read: ``{"role", "path", "digest", "episodes"}`` each (lineage).
    """

    name: str
    summary: dict[str, Any]
    tables: dict[str, pd.DataFrame] = field(default_factory=dict)
    figures: dict[str, Any] = field(default_factory=dict)
    inputs: list[dict[str, Any]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.summary = jsonable(self.summary)

    def save(self, out_dir: str | os.PathLike[str], dpi: int = 120) -> dict[str, Path]:
        """Write every figure (PNG), table (CSV) and ``summary.json`` into ``out_dir``;
        returns file name -> path."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        written: dict[str, Path] = {}
        for name, fig in self.figures.items():
            p = out / f"{name}.png"
            fig.savefig(p, dpi=dpi)
            written[p.name] = p
        for name, df in self.tables.items():
            p = out / f"{name}.csv"
            df.to_csv(p, index=False)
            written[p.name] = p
        p = out / "summary.json"
        p.write_text(
            json.dumps({"report": self.name, **self.summary, "inputs": self.inputs}, indent=2)
            + "\n"
        )
        written[p.name] = p
        return written

    def close(self) -> None:
        """Release the figures (pyplot keeps every open figure alive)."""
        plt = pyplot()
        for fig in self.figures.values():
            plt.close(fig)


def input_record(role: str, store: EpisodeStore, episodes: Sequence[int]) -> dict[str, Any]:
    return {
        "role": role,
        "path": str(store.path.resolve()),
        "digest": store_digest(store, episodes),
        "episodes": len(episodes),
    }


def inputs_of(role: str, pairs: Sequence[tuple[EpisodeStore, int]]) -> list[dict[str, Any]]:
    """One lineage record per store among ``pairs``."""
    by_store: dict[Path, tuple[EpisodeStore, list[int]]] = {}
    for s, i in pairs:
        by_store.setdefault(s.path, (s, []))[1].append(i)
    return [input_record(role, s, ids) for s, ids in by_store.values()]
