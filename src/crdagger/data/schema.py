"""What an episode store holds: stream names, per-field dtypes and row shapes, episode metadata.

Pure Python + numpy (no zarr), so samplers and collectors can import it cheaply.

Every stream is a table of rows sharing one timestamp column ``t`` (float64 seconds from the
episode's start, strictly increasing; ``buttons`` may repeat a time). Streams run at different
rates; nothing is resampled on write. Frames (DESIGN.md §4):

- poses are ``T_world_tool`` as pose7 ``[x, y, z, qw, qx, qy, qz]`` [m, unit quaternion];
- twists are ``[vx, vy, vz, wx, wy, wz]`` [m/s, rad/s] in the tool frame;
- wrenches are ``[fx, fy, fz, tx, ty, tz]`` [N, N·m] in the tool frame, about the tool origin.

Bump :data:`SCHEMA_VERSION` whenever a stored name, dtype or meaning changes; readers refuse a
store whose version they do not know rather than misread it.

Versions:

- 1: the first layout.
- 2: every array is written with a CRC32C codec after compression (zarr v3 ``crc32c``), so a
  reader detects a changed or truncated chunk instead of decoding it to wrong numbers; episodes
  carry ``EpisodeMeta.fault`` (a sensor or controller fault during collection; training skips
  them by default). Version-1 stores are read as before (no checksums to verify, faults taken
  from the controller fault recorded in ``extra["fault"]``); episodes appended to one by this
  code are checksummed, and the root keeps version 1 (its older episodes still have none).
  Later in version 2, an optional stream: ``image`` (wrist-camera frames, uint8, root attribute
  ``image_shape``). Nothing else changed, so every store without images reads exactly as before;
  a reader older than the stream refuses one with images by the stream's name.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np

__all__ = [
    "EPISODE_META_KEY",
    "LABEL_SPEC",
    "LABEL_STREAM",
    "READABLE_SCHEMA_VERSIONS",
    "SCHEMA_VERSION",
    "STREAMS",
    "CorrectionMode",
    "EpisodeMeta",
    "FieldSpec",
    "StreamSpec",
    "chunk_rows_for",
    "schema_description",
]

SCHEMA_VERSION = 2
"""On-disk layout version of new stores, stored as root attribute ``crdagger_schema_version``."""

READABLE_SCHEMA_VERSIONS = (1, 2)
"""Versions this code reads (and appends to)."""

EPISODE_META_KEY = "meta"
"""Attribute of an episode group holding its :class:`EpisodeMeta` as JSON."""

LABEL_STREAM = "labels"
"""Pseudo-stream name under which decomposition labels are read (see ``decompose``)."""

# One chunk of one field holds about this many bytes uncompressed: big enough that a 10 s
# episode is a handful of files, small enough that a 1 s window touches one or two chunks.
_TARGET_CHUNK_BYTES = 256 * 1024
_MIN_CHUNK_ROWS, _MAX_CHUNK_ROWS = 16, 8192


@dataclass(frozen=True)
class FieldSpec:
    """One column of a stream.

    ``row_shape`` is the shape of one row; ``None`` entries are task-dependent widths fixed per
    store (``obs``). With ``shape_attr`` the ``None`` entries are instead fixed per store by the
    root attribute of that name, which holds the whole row shape (``image``: height and width).
    ``chunk_bytes``: target uncompressed bytes per chunk instead of the default (images: one
    frame or a few per chunk, so a read of a few frames decodes no more than it needs).
    """

    dtype: str
    row_shape: tuple[int | None, ...]
    doc: str
    shape_attr: str | None = None
    chunk_bytes: int | None = None

    def __post_init__(self) -> None:
        np.dtype(self.dtype)  # raises on an unknown dtype name
        if any(d is not None and d < 1 for d in self.row_shape):
            raise ValueError(f"row_shape entries must be >= 1 or None, got {self.row_shape}")

    @property
    def np_dtype(self) -> np.dtype:
        return np.dtype(self.dtype)

    @property
    def has_width(self) -> bool:
        """Whether the row holds the store's task-dependent ``obs`` width."""
        return None in self.row_shape and self.shape_attr is None

    def resolve(self, width: int | None, shape: Sequence[int] | None = None) -> tuple[int, ...]:
        """Row shape with the task-dependent width (or, for a ``shape_attr`` field, the store's
        ``shape``) substituted."""
        if self.shape_attr is not None:
            if shape is None:
                raise ValueError(f"this field's shape is per store ({self.shape_attr}); pass it")
            return tuple(int(d) for d in shape)
        if None in self.row_shape and width is None:
            raise ValueError("this field has a task-dependent width; pass it")
        return tuple(width if d is None else d for d in self.row_shape)  # type: ignore[misc]

    def matches(self, row: Sequence[int]) -> bool:
        """Whether ``row`` fits the row shape (``None`` entries match any size)."""
        return len(row) == len(self.row_shape) and all(
            d is None or d == r for d, r in zip(self.row_shape, row, strict=True)
        )


@dataclass(frozen=True)
class StreamSpec:
    """A named table of rows with its own timestamps.

    ``nominal_rate_hz`` is what the collector is expected to produce (``None`` for events);
    ``strict_time`` says timestamps must strictly increase (events may share a time).
    """

    name: str
    fields: dict[str, FieldSpec]
    required: bool
    nominal_rate_hz: float | None
    strict_time: bool
    doc: str

    def __post_init__(self) -> None:
        if "t" in self.fields:
            raise ValueError("'t' is implicit in every stream; do not list it")

    @property
    def events(self) -> bool:
        """An event stream (rows only when something happens; may be empty)."""
        return not self.strict_time

    @property
    def all_fields(self) -> tuple[str, ...]:
        return ("t", *self.fields)

    def field_spec(self, name: str) -> FieldSpec:
        if name == "t":
            return _TIME
        try:
            return self.fields[name]
        except KeyError:
            raise KeyError(
                f"stream {self.name!r} has no field {name!r}; fields: {', '.join(self.all_fields)}"
            ) from None


_TIME = FieldSpec("float64", (), "time since episode start [s]")
_POSE7 = (7,)

STREAMS: dict[str, StreamSpec] = {
    s.name: s
    for s in (
        StreamSpec(
            name="robot",
            required=True,
            nominal_rate_hz=500.0,
            strict_time=True,
            doc="the 500 Hz controller loop: one row per admittance step",
            fields={
                "pose_meas": FieldSpec("float64", _POSE7, "measured tool pose T_world_tool, pose7"),
                "twist_meas": FieldSpec(
                    "float64", (6,), "measured tool twist [m/s, rad/s], tool frame"
                ),
                "pose_cmd": FieldSpec(
                    "float64", _POSE7, "pose command sent to the robot (admittance output), pose7"
                ),
                "pose_ref": FieldSpec(
                    "float64",
                    _POSE7,
                    "reference pose the policy asked for (admittance input), pose7",
                ),
                "wrench_wrist": FieldSpec(
                    "float64", (6,), "wrist F/T sensor (contact + human) [N, N·m], tool frame"
                ),
                "wrench_contact": FieldSpec(
                    "float64",
                    (6,),
                    "contact wrench = wrist minus human handle wrench [N, N·m], tool frame",
                ),
            },
        ),
        StreamSpec(
            name="base_commands",
            required=False,
            nominal_rate_hz=None,
            strict_time=True,
            doc="one row per base-policy re-plan (about 1 Hz)",
            fields={
                "poses": FieldSpec("float64", (32, 7), "planned tool poses, pose7"),
                "pose_t": FieldSpec("float64", (32,), "episode time each planned pose is for [s]"),
            },
        ),
        StreamSpec(
            name="residual",
            required=False,
            nominal_rate_hz=50.0,
            strict_time=True,
            doc="one row per residual-policy inference (about 50 Hz)",
            fields={
                "action": FieldSpec(
                    "float32",
                    (5, 15),
                    "5 frames 20 ms apart of [delta pose9 (9), target wrench (6) N, N·m]",
                ),
            },
        ),
        StreamSpec(
            name="obs",
            required=False,
            nominal_rate_hz=None,
            strict_time=True,
            doc="policy observations at the policy rate; width per store (root attr obs_width)",
            fields={"obs": FieldSpec("float32", (None,), "task observation vector")},
        ),
        StreamSpec(
            name="buttons",
            required=True,
            nominal_rate_hz=None,
            strict_time=False,
            doc="correction-button events (may be empty)",
            fields={"state": FieldSpec("int8", (), "1 = pressed (down), 0 = released (up)")},
        ),
        StreamSpec(
            name="human_wrench",
            required=False,
            nominal_rate_hz=500.0,
            strict_time=True,
            doc="ground truth of the (simulated) human's wrench on the handle; never a policy input",
            fields={"wrench": FieldSpec("float64", (6,), "human wrench [N, N·m], tool frame")},
        ),
        StreamSpec(
            name="image",
            required=False,
            nominal_rate_hz=None,
            strict_time=True,
            doc="wrist-camera frames at the observation rate (the base's 10 Hz), `--obs image`",
            fields={
                "rgb": FieldSpec(
                    "uint8",
                    (None, None, 3),
                    "RGB frame (height, width, 3), rows top to bottom; size per store "
                    "(root attr image_shape)",
                    shape_attr="image_shape",
                    chunk_bytes=64 * 1024,
                )
            },
        ),
    )
}

# The labels written by decomposition: one row per robot sample (see crdagger.data.decompose).
LABEL_SPEC = StreamSpec(
    name=LABEL_STREAM,
    required=False,
    nominal_rate_hz=500.0,
    strict_time=True,
    doc="training labels at the robot rate, written by `crdagger decompose`",
    fields={
        "delta_pose9": FieldSpec(
            "float64",
            (9,),
            "inv(T_ref[t - Δt]) @ T_meas[t] as pose9 (identity where zero-labelled)",
        ),
        "wrench": FieldSpec("float64", (6,), "smoothed contact wrench label [N, N·m], tool frame"),
        "correction": FieldSpec("int8", (), "1 while a correction is in progress"),
        "segment": FieldSpec("int32", (), "index of the correction segment, -1 outside"),
        "last_onset_row": FieldSpec(
            "int32", (), "row of the latest correction onset at or before this row, -1 if none"
        ),
        "next_onset_row": FieldSpec(
            "int32", (), "row of the first correction onset after this row, -1 if none"
        ),
        "train": FieldSpec("int8", (), "1 where the strategy uses this frame for training"),
        "zero_label": FieldSpec("int8", (), "1 where the label was set to the zero residual"),
    },
)


def chunk_rows_for(
    spec: FieldSpec, width: int | None = None, shape: Sequence[int] | None = None
) -> int:
    """Rows per chunk for a field: a power of two near the target chunk size (a field with its
    own ``chunk_bytes`` may go down to one row per chunk)."""
    row_bytes = spec.np_dtype.itemsize * math.prod(spec.resolve(width, shape))
    target = spec.chunk_bytes or _TARGET_CHUNK_BYTES
    rows = max(1, target // max(row_bytes, 1))
    rows = 1 << (rows.bit_length() - 1)
    low = 1 if spec.chunk_bytes else _MIN_CHUNK_ROWS
    return int(min(max(rows, low), _MAX_CHUNK_ROWS))


class CorrectionMode(StrEnum):
    """How an episode was collected (DESIGN.md §4 "Simulated human")."""

    EXPERT = "expert"  # scripted/privileged expert demonstration for the base policy
    NONE = "none"  # policy rollout without any human
    DELTA = "delta"  # on-policy delta correction through the compliant interface (the paper's)
    TAKEOVER = "takeover"  # HG-DAgger style: buffer cleared, stiffness zero while pressed
    OFFLINE = "offline"  # observe-then-collect: fresh expert demo from a failure-like state
    WHOLE_EPISODE = "whole-episode"  # the human held the handle throughout (Appendix strategy 2)


def _check_json(value: Any, what: str) -> None:
    try:
        json.dumps(value, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{what} must be JSON-serialisable (finite numbers): {e}") from None


@dataclass(frozen=True)
class EpisodeMeta:
    """Per-episode metadata, stored as JSON in the episode group's attributes.

    Attributes:
        task: task name (a store holds one task unless merged with ``--allow-mixed-tasks``).
        correction_mode: a :class:`CorrectionMode` value.
        success: whole-task success.
        case_index: index of the fixed seeded test case (evaluation), or ``None``.
        seed: training-collection seed, or ``None``.
        policy: identity of the policy that ran (e.g. a checkpoint digest or run id).
        stage_results: ordered stage name -> reached.
        wall_time_s: wall-clock time the episode took to collect [s].
        whole_episode_correction: the whole episode counts as correction (Appendix strategy 2).
        fault: why the episode is not clean data, or ``None``: a sensor fault during collection
            (non-finite samples masked, F/T spikes; counts in ``extra["sensor_faults"]``) or a
            controller fault (it held the robot). Faulted episodes are stored so they can be
            seen and counted; training skips them unless asked to include them.
        extra: free-form JSON (collector versions, human-model parameters, lineage).
    """

    task: str
    correction_mode: str
    success: bool
    case_index: int | None = None
    seed: int | None = None
    policy: str = ""
    stage_results: dict[str, bool] = field(default_factory=dict)
    wall_time_s: float | None = None
    whole_episode_correction: bool | None = None
    fault: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.task, str) or not self.task:
            raise ValueError("task must be a non-empty string")
        try:
            mode = CorrectionMode(self.correction_mode)
        except ValueError:
            allowed = ", ".join(m.value for m in CorrectionMode)
            raise ValueError(
                f"correction_mode {self.correction_mode!r} is not one of: {allowed}"
            ) from None
        object.__setattr__(self, "correction_mode", mode.value)
        # None means "follow the mode", so a whole-episode collector need not set both.
        whole = self.whole_episode_correction
        if whole is None:
            whole = mode is CorrectionMode.WHOLE_EPISODE
        if mode is CorrectionMode.WHOLE_EPISODE and not whole:
            raise ValueError("correction_mode 'whole-episode' implies whole_episode_correction")
        object.__setattr__(self, "whole_episode_correction", bool(whole))
        if not isinstance(self.success, bool | np.bool_):
            raise ValueError(f"success must be a bool, got {type(self.success).__name__}")
        object.__setattr__(self, "success", bool(self.success))
        for name in ("case_index", "seed"):
            v = getattr(self, name)
            if v is not None:
                if isinstance(v, bool) or not isinstance(v, int | np.integer):
                    raise ValueError(f"{name} must be an int or None, got {v!r}")
                object.__setattr__(self, name, int(v))
        if not isinstance(self.policy, str):
            raise ValueError("policy must be a string")
        stages = dict(self.stage_results)
        for k, v in stages.items():
            if not isinstance(k, str) or not isinstance(v, bool | np.bool_):
                raise ValueError(f"stage_results must map str -> bool, got {k!r}: {v!r}")
        object.__setattr__(self, "stage_results", {k: bool(v) for k, v in stages.items()})
        if self.wall_time_s is not None:
            w = float(self.wall_time_s)
            if not math.isfinite(w) or w < 0:
                raise ValueError(f"wall_time_s must be finite and >= 0, got {self.wall_time_s}")
            object.__setattr__(self, "wall_time_s", w)
        if self.fault is not None and (not isinstance(self.fault, str) or not self.fault):
            raise ValueError(f"fault must be a non-empty string or None, got {self.fault!r}")
        _check_json(self.extra, "extra")

    @property
    def faulted(self) -> bool:
        return self.fault is not None

    def to_json(self) -> dict[str, Any]:
        return {
            "task": self.task,
            "correction_mode": self.correction_mode,
            "success": self.success,
            "case_index": self.case_index,
            "seed": self.seed,
            "policy": self.policy,
            "stage_results": dict(self.stage_results),
            "wall_time_s": self.wall_time_s,
            "whole_episode_correction": self.whole_episode_correction,
            "fault": self.fault,
            "extra": self.extra,
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> EpisodeMeta:
        known = {k: d[k] for k in cls.__dataclass_fields__ if k in d}
        if "fault" not in d:
            # Written before schema 2: the only fault recorded then was the controller's.
            controller = (d.get("extra") or {}).get("fault")
            known["fault"] = f"controller fault: {controller}" if controller else None
        return cls(**known)


def _described_shape(f: FieldSpec) -> list[Any]:
    if f.shape_attr is not None:  # image: ["height", "width", 3]
        names = iter(("height", "width"))
        return [next(names, "size") if d is None else d for d in f.row_shape]
    return ["width" if d is None else d for d in f.row_shape]


def schema_description() -> dict[str, Any]:
    """The stream table as JSON, written into every store's root attributes for plain readers."""
    out: dict[str, Any] = {}
    for s in (*STREAMS.values(), LABEL_SPEC):
        out[s.name] = {
            "required": s.required,
            "nominal_rate_hz": s.nominal_rate_hz,
            "doc": s.doc,
            "fields": {
                name: {
                    "dtype": f.dtype,
                    "row_shape": _described_shape(f),
                    "doc": f.doc,
                }
                for name, f in (("t", _TIME), *s.fields.items())
            },
        }
    return out
