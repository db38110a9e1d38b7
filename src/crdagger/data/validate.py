"""Check a store end to end without changing it: schema version, required streams, array
shapes and dtypes against the schema, chunk files present, chunk checksums (schema 2),
timestamps monotonic, values finite, quaternions unit, labels consistent with their episodes.
Every problem names its episode, stream and field."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from crdagger.data.episode import bad_quaternion_row, stream_spec
from crdagger.data.errors import EpisodeCorruptError, StoreError
from crdagger.data.faults import find_spikes
from crdagger.data.schema import LABEL_SPEC, LABEL_STREAM, STREAMS, StreamSpec
from crdagger.data.store import (
    EPISODES_DIR,
    LABELS_DIR,
    LOCK_FILE,
    STAGING_DIR,
    EpisodeStore,
    episode_name,
    has_checksums,
)

__all__ = ["Problem", "ValidationReport", "validate_store"]


@dataclass(frozen=True)
class Problem:
    """One thing wrong; ``episode``/``stream``/``field`` are ``None`` when not applicable."""

    message: str
    episode: int | None = None
    stream: str | None = None
    field: str | None = None

    def __str__(self) -> str:
        where = []
        if self.episode is not None:
            where.append(f"episode {self.episode}")
        if self.stream is not None:
            where.append(f"stream {self.stream!r}")
        if self.field is not None:
            where.append(f"field {self.field!r}")
        return f"{' '.join(where)}: {self.message}" if where else self.message

    def to_json(self) -> dict[str, Any]:
        return {
            "episode": self.episode,
            "stream": self.stream,
            "field": self.field,
            "message": self.message,
        }


@dataclass
class ValidationReport:
    path: str
    episodes: int = 0
    problems: list[Problem] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    faulted: dict[int, str] = field(default_factory=dict)
    """Episodes collected under a sensor or controller fault -> why (sound data, but training
    skips them by default); not problems."""

    @property
    def ok(self) -> bool:
        return not self.problems

    @property
    def bad_episodes(self) -> list[int]:
        return sorted({p.episode for p in self.problems if p.episode is not None})

    def to_json(self) -> dict[str, Any]:
        return {
            "path": self.path,
            "ok": self.ok,
            "episodes": self.episodes,
            "bad_episodes": self.bad_episodes,
            "problems": [p.to_json() for p in self.problems],
            "notes": self.notes,
            "faulted": {str(i): r for i, r in self.faulted.items()},
        }


def _problem_from(e: EpisodeCorruptError) -> Problem:
    # The exception message already starts with "episode N stream ...:"; keep only the reason.
    msg = str(e).split(": ", 1)[-1]
    return Problem(msg, e.episode, e.stream, e.field)


def _check_stream(
    store: EpisodeStore, i: int, spec: StreamSpec, deep: bool, out: list[Problem]
) -> dict[str, np.ndarray] | None:
    name = spec.name
    width = store.obs_width
    for f in spec.all_fields:
        fspec = spec.field_spec(f)
        try:
            arr, _ = store._array(i, name, f)
        except EpisodeCorruptError as e:
            out.append(_problem_from(e))
            continue
        if fspec.shape_attr is not None:
            shape = store.row_shape_of(fspec.shape_attr)
            if shape is None:
                out.append(
                    Problem(f"per-store shape but the store has no {fspec.shape_attr}", i, name, f)
                )
                continue
            row = fspec.resolve(width, shape)
        elif None in fspec.row_shape and width is None:
            out.append(Problem("task-dependent width but the store has no obs_width", i, name, f))
            continue
        else:
            row = fspec.resolve(width)
        if tuple(arr.shape[1:]) != row:
            out.append(Problem(f"row shape {arr.shape[1:]} != schema {row}", i, name, f))
        if np.dtype(arr.dtype) != fspec.np_dtype:
            out.append(Problem(f"dtype {arr.dtype} != schema {fspec.dtype}", i, name, f))
    try:
        # read() checks row counts and that every chunk file exists before decoding.
        data = store.read(i, name) if deep else None
        if not deep:
            n = store.rows(i, name)
            for f in spec.all_fields:
                arr, arr_dir = store._array(i, name, f)
                if arr.shape[0] != n:
                    out.append(
                        Problem(f"holds {arr.shape[0]} rows, episode records {n}", i, name, f)
                    )
                else:
                    store._check_chunks(arr, arr_dir, 0, n, 1, i, name, f)
    except EpisodeCorruptError as e:
        out.append(_problem_from(e))
        return None
    if data is None:
        return None
    t = data["t"]
    if len(t):
        d = np.diff(t)
        bad = (d <= 0) if spec.strict_time else (d < 0)
        if not np.all(np.isfinite(t)):
            out.append(Problem("non-finite timestamps", i, name, "t"))
        elif np.any(bad):
            k = int(np.argmax(bad)) + 1
            out.append(
                Problem(
                    f"timestamps not increasing at row {k} ({t[k - 1]} -> {t[k]})", i, name, "t"
                )
            )
        if name != LABEL_STREAM and t[0] < 0:
            out.append(
                Problem(f"negative time {t[0]} (times are from episode start)", i, name, "t")
            )
    for f, x in data.items():
        if x.dtype.kind == "f" and not np.all(np.isfinite(x)):
            k = int(np.argmax(~np.isfinite(x).reshape(len(x), -1).all(axis=1)))
            out.append(Problem(f"non-finite value at row {k}", i, name, f))
        elif name != LABEL_STREAM and x.shape[-1:] == (7,) and f.startswith("pose"):
            bad = bad_quaternion_row(x)
            if bad is not None:
                out.append(Problem(f"quaternion at row {bad[0]} has norm {bad[1]:.3g}", i, name, f))
    return data


def _check_spikes(
    store: EpisodeStore, i: int, robot: dict[str, np.ndarray], report: ValidationReport
) -> None:
    # Collectors flag the spikes they find; an older collector did not, so look again.
    rows = find_spikes(robot["wrench_wrist"])
    if len(rows) and store.meta(i).fault is None:
        report.notes.append(
            f"episode {i}: {len(rows)} F/T spike(s) in robot.wrench_wrist (first at row "
            f"{int(rows[0])}) but the episode is not flagged as faulted; training will use it"
        )


def _some(ids: list[int], k: int = 10) -> str:
    return f"{ids[:k]}{' ...' if len(ids) > k else ''}"


def validate_store(path: str | os.PathLike[str], deep: bool = True) -> ValidationReport:
    """Validate the store at ``path``; never raises for a bad store, never writes.

    ``deep`` decodes every chunk (timestamps, finite values); without it only metadata, row
    counts and chunk files are checked (fast, but blind to a chunk whose bytes changed).
    """
    report = ValidationReport(path=str(path))
    try:
        store = EpisodeStore.open(path)
    except StoreError as e:
        report.problems.append(Problem(str(e)))
        return report
    report.episodes = len(store)
    staging = Path(path) / STAGING_DIR
    if staging.is_dir():
        left = [e.name for e in os.scandir(staging) if e.name not in (LOCK_FILE, "zarr.json")]
        if left:
            report.notes.append(
                f"{len(left)} unfinished episode(s) in {STAGING_DIR}/ (a writer was interrupted; "
                "readers ignore them and the next writer deletes them)"
            )
    for entry in os.scandir(Path(path) / EPISODES_DIR):
        if entry.name != "zarr.json" and not entry.name.isdigit():
            report.notes.append(f"unexpected entry {EPISODES_DIR}/{entry.name} (ignored)")
    unchecked: list[int] = []
    for i in store:
        try:
            recorded = store.streams(i)
        except EpisodeCorruptError as e:
            report.problems.append(_problem_from(e))
            continue
        try:
            if not has_checksums(store._array(i, "robot", "t")[0]):
                unchecked.append(i)
        except StoreError:
            pass  # reported below with its stream and field
        ep_dir = store.episode_dir(i)
        for name, spec in STREAMS.items():
            if spec.required and name not in recorded:
                report.problems.append(Problem("required stream is missing", i, name))
        for name in recorded:
            if name not in STREAMS:
                report.problems.append(Problem("unknown stream recorded", i, name))
                continue
            if not (ep_dir / name).is_dir():
                report.problems.append(
                    Problem("stream is recorded but its group is missing", i, name)
                )
                continue
            data = _check_stream(store, i, stream_spec(name), deep, report.problems)
            if name == "robot" and data is not None:
                _check_spikes(store, i, data, report)
        try:
            fault = store.meta(i).fault
        except StoreError:
            fault = None  # unreadable metadata is already a problem
        if fault is not None:
            report.faulted[i] = fault
        on_disk = {e.name for e in os.scandir(ep_dir) if e.is_dir()}
        for extra in sorted(on_disk - set(recorded)):
            report.notes.append(f"episode {i}: directory {extra!r} is not a recorded stream")
    if unchecked:
        report.notes.append(
            f"{len(unchecked)} episode(s) have no checksums (written before schema 2), so a "
            f"changed chunk there can go unnoticed: {_some(unchecked)}"
        )
    pointer = Path(path) / LABELS_DIR / "zarr.json"
    if pointer.is_file() and not store._read_labels_pointer():
        report.problems.append(
            Problem("labels/zarr.json is unreadable (labels are ignored)", stream=LABEL_STREAM)
        )
    if store.has_labels():
        try:
            info = store.labels_info() or {}
        except StoreError as e:
            report.problems.append(Problem(str(e), stream=LABEL_STREAM))
            info = {}
        labelled = info.get("episodes", [])
        missing = [i for i in store if i not in labelled]
        if missing:
            report.notes.append(
                f"{len(missing)} episode(s) have no labels (added after decomposition): "
                f"{_some(missing)}"
            )
        for i in labelled:
            if i not in store:
                report.problems.append(
                    Problem("labels exist for an episode that does not", i, LABEL_STREAM)
                )
                continue
            if not (Path(path) / LABELS_DIR / str(store._labels_run) / episode_name(i)).is_dir():
                report.problems.append(Problem("labels group is missing", i, LABEL_STREAM))
                continue
            _check_stream(store, i, LABEL_SPEC, deep, report.problems)
    return report
