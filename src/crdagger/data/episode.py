"""An episode in memory: stream name -> field name -> array, plus its metadata.

This is what collectors build (or stream row blocks of, see ``EpisodeRecorder``) and what
``EpisodeStore.read_episode`` gives back. Construction validates everything the store would
otherwise have to reject later: names, dtypes, row shapes, equal row counts, time order,
finite values.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from crdagger.data.schema import STREAMS, EpisodeMeta, StreamSpec

__all__ = ["Episode", "bad_quaternion_row", "check_block", "empty_block", "stream_spec"]

# How far from 1 a stored pose7 quaternion's norm may be. Quaternions written from rotation
# matrices are unit to ~1e-15; a real driver's float32 ones to ~1e-7. Anything further off was
# not written as a rotation (corruption, or a bug upstream).
QUATERNION_NORM_TOL = 1e-3


def bad_quaternion_row(pose7: np.ndarray) -> tuple[int, float] | None:
    """``(row, norm)`` of the first non-unit quaternion in ``pose7`` ``(n, ..., 7)``, or None."""
    if len(pose7) == 0:
        return None
    norm = np.linalg.norm(np.asarray(pose7)[..., 3:], axis=-1).reshape(len(pose7), -1)
    bad = ~(np.abs(norm - 1.0) <= QUATERNION_NORM_TOL).all(axis=1)
    if not bad.any():
        return None
    k = int(np.argmax(bad))
    return k, float(norm[k][np.argmax(~(np.abs(norm[k] - 1.0) <= QUATERNION_NORM_TOL))])


def stream_spec(name: str) -> StreamSpec:
    try:
        return STREAMS[name]
    except KeyError:
        raise KeyError(f"unknown stream {name!r}; streams: {', '.join(STREAMS)}") from None


def empty_block(spec: StreamSpec) -> dict[str, np.ndarray]:
    """Zero rows of every field of an event stream (no events happened)."""
    return {
        name: np.zeros((0, *f.row_shape), dtype=f.np_dtype)
        for name, f in (("t", spec.field_spec("t")), *spec.fields.items())
    }


def check_block(
    spec: StreamSpec,
    arrays: Mapping[str, np.ndarray],
    width: int | None = None,
    after_t: float | None = None,
) -> tuple[dict[str, np.ndarray], int | None]:
    """Validate and normalise a block of rows of one stream.

    Args:
        spec: the stream.
        arrays: every field of the stream, ``t`` ``(n,)`` [s] and each field ``(n, *row_shape)``.
        width: the store's task-dependent width (``obs``), or ``None`` to take it from the block.
        after_t: the last time already written for this stream (blocks must continue in order).

    Returns:
        ``(arrays cast to the schema dtypes, width)``.
    """
    missing = [f for f in spec.all_fields if f not in arrays]
    unknown = [f for f in arrays if f not in spec.all_fields]
    if missing or unknown:
        raise ValueError(
            f"stream {spec.name!r}: missing fields {missing}, unknown fields {unknown}; "
            f"expected {list(spec.all_fields)}"
        )
    t = np.asarray(arrays["t"], dtype=np.float64)
    if t.ndim != 1:
        raise ValueError(f"stream {spec.name!r}: t must be 1-D, got shape {t.shape}")
    n = len(t)
    out: dict[str, np.ndarray] = {"t": t}
    for name, fspec in spec.fields.items():
        x = np.asarray(arrays[name])
        if fspec.shape_attr is not None:
            # A per-store shape (image height and width): the store checks it across episodes.
            if not fspec.matches(x.shape[1:]):
                want = tuple("*" if d is None else d for d in fspec.row_shape)
                raise ValueError(
                    f"stream {spec.name!r} field {name!r}: expected rows of shape {want}, got "
                    f"shape {x.shape}"
                )
        elif None in fspec.row_shape:
            # A task-dependent width: the first block fixes it, later blocks must agree.
            if x.ndim != 1 + len(fspec.row_shape):
                raise ValueError(
                    f"stream {spec.name!r} field {name!r}: expected {1 + len(fspec.row_shape)}-D"
                    f" rows, got shape {x.shape}"
                )
            got = x.shape[1 + fspec.row_shape.index(None)]
            if width is None:
                width = int(got)
            elif got != width:
                raise ValueError(
                    f"stream {spec.name!r} field {name!r}: width {got} != store width {width}"
                )
        if fspec.shape_attr is not None:
            row = x.shape[1:]
        else:
            row = fspec.resolve(width) if None in fspec.row_shape else fspec.row_shape
        if x.shape != (n, *row):
            raise ValueError(
                f"stream {spec.name!r} field {name!r}: expected shape {(n, *row)}, got {x.shape}"
            )
        if x.dtype.kind == "f" and fspec.np_dtype.kind in "iub":
            raise ValueError(f"stream {spec.name!r} field {name!r}: floats given for {fspec.dtype}")
        if x.dtype.kind in "iu" and x.dtype != fspec.np_dtype and x.size:
            info = np.iinfo(fspec.np_dtype) if fspec.np_dtype.kind in "iu" else None
            if info is not None and (x.min() < info.min or x.max() > info.max):
                raise ValueError(
                    f"stream {spec.name!r} field {name!r}: values outside {fspec.dtype}'s range"
                )
        x = x.astype(fspec.np_dtype, copy=False)
        if x.dtype.kind == "f" and not np.all(np.isfinite(x)):
            bad = int(np.argmax(~np.isfinite(x).reshape(n, -1).all(axis=1)))
            raise ValueError(f"stream {spec.name!r} field {name!r}: non-finite value at row {bad}")
        out[name] = x
    if n:
        if not np.all(np.isfinite(t)):
            raise ValueError(f"stream {spec.name!r}: non-finite timestamps")
        d = np.diff(t)
        bad = d <= 0 if spec.strict_time else d < 0
        if np.any(bad):
            k = int(np.argmax(bad)) + 1
            raise ValueError(
                f"stream {spec.name!r}: timestamps must "
                f"{'strictly ' if spec.strict_time else ''}increase; t[{k}]={t[k]} after {t[k - 1]}"
            )
        if after_t is not None and (t[0] <= after_t if spec.strict_time else t[0] < after_t):
            raise ValueError(
                f"stream {spec.name!r}: block starts at t={t[0]} but {after_t} was already written"
            )
    return out, width


@dataclass
class Episode:
    """One episode: ``streams[name][field]`` arrays (see :data:`crdagger.data.schema.STREAMS`).

    Every present stream has all its fields; ``robot`` and ``buttons`` are required
    (``buttons`` may hold zero rows). Arrays are cast to the schema dtypes on construction.
    """

    meta: EpisodeMeta
    streams: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.meta, EpisodeMeta):
            raise TypeError("meta must be an EpisodeMeta")
        self.streams = dict(self.streams)
        for name, spec in STREAMS.items():
            # An event stream with no events is still "recorded": no button was pressed.
            if spec.required and spec.events and name not in self.streams:
                self.streams[name] = empty_block(spec)
        missing = [n for n, s in STREAMS.items() if s.required and n not in self.streams]
        if missing:
            raise ValueError(f"episode is missing required streams {missing}")
        width = None
        clean: dict[str, dict[str, np.ndarray]] = {}
        for name, arrays in self.streams.items():
            spec = stream_spec(name)
            clean[name], w = check_block(spec, arrays)
            if any(f.has_width for f in spec.fields.values()):
                width = w
        if len(clean["robot"]["t"]) == 0:
            raise ValueError("episode has no robot samples")
        self.streams = clean
        self._width = width

    @property
    def obs_width(self) -> int | None:
        """Width of the ``obs`` rows, ``None`` without an ``obs`` stream."""
        return self._width

    @property
    def duration_s(self) -> float:
        """Time of the last robot sample [s]."""
        t = self.streams["robot"]["t"]
        return float(t[-1]) if len(t) else 0.0

    def rows(self, stream: str) -> int:
        return len(self.streams[stream]["t"])
