"""The episode store: one zarr v3 directory per dataset, append-only, crash-safe, lazily read.

Layout (docs/episode-store.md has the full table)::

    STORE/zarr.json                 root group; attrs: format, crdagger_schema_version, task,
                                    obs_width, created_utc, streams (the schema as JSON)
    STORE/episodes/NNNNNN/          one group per *committed* episode; attrs: meta, rows
    STORE/episodes/NNNNNN/<stream>/<field>   arrays, time along axis 0, chunked along time only
    STORE/labels/                   attrs: current (label run id or null), previous
    STORE/labels/<run>/NNNNNN/<field>        labels written by ``crdagger decompose``
    STORE/_staging/                 writer lock file and episodes being written (never read)

Why this is crash-safe: an episode is written completely under ``_staging/<uuid>/`` and made
visible by one ``rename(2)`` into ``episodes/``, which is atomic on a POSIX file system. The set of
committed episodes *is* the listing of ``episodes/``, so there is no separate index that could
disagree with the data. A killed writer leaves only a directory in ``_staging/``, which readers
never look at and the next writer deletes. Label runs are switched by rewriting one small
``zarr.json`` (zarr's LocalStore writes it to a temporary file and renames it over the old one).

Why corruption is detected: every array (schema 2) is written with a CRC32C codec after the
compressor, so each chunk file ends in a checksum of its bytes that zarr verifies on decode. A
flipped bit or a truncated file fails the read (``EpisodeCorruptError`` naming the episode,
stream and field) instead of decompressing to plausible wrong numbers, which zstd alone does.

One writer at a time is enforced with ``fcntl.flock`` on ``_staging/writer.lock``; the kernel
drops the lock when the writer dies, so a SIGKILL never leaves a store locked.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import errno
import fcntl
import json
import os
import re
import shutil
import uuid
from collections import OrderedDict
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import zarr
from zarr.codecs import Crc32cCodec, ZstdCodec
from zarr.storage import LocalStore

from crdagger.data.episode import Episode, check_block, stream_spec
from crdagger.data.errors import (
    EpisodeCorruptError,
    MissingLabelsError,
    MissingStreamError,
    NotAStoreError,
    SchemaVersionError,
    StoreError,
    StoreLockedError,
)
from crdagger.data.schema import (
    EPISODE_META_KEY,
    LABEL_SPEC,
    LABEL_STREAM,
    READABLE_SCHEMA_VERSIONS,
    SCHEMA_VERSION,
    STREAMS,
    EpisodeMeta,
    StreamSpec,
    chunk_rows_for,
    schema_description,
)
from crdagger.sim.task_revisions import current_revision, recorded_task

if TYPE_CHECKING:
    import pandas as pd

__all__ = [
    "FORMAT_NAME",
    "EpisodeRecorder",
    "EpisodeStore",
    "EpisodeWriter",
    "append_episode",
    "episode_name",
    "has_checksums",
]

FORMAT_NAME = "crdagger-episode-store"
EPISODES_DIR, LABELS_DIR, STAGING_DIR = "episodes", "labels", "_staging"
LOCK_FILE = "writer.lock"
_EPISODE_RE = re.compile(r"^\d{6,}$")
_ARRAY_CACHE_SIZE = 512
# Bytes-to-bytes codecs of every array written: zarr's default zstd, then a CRC32C of the
# compressed bytes (verified on every read). Schema-1 stores were written with zarr's default.
_CHUNK_CODECS: Any = (ZstdCodec(level=0), Crc32cCodec())
_LEGACY_CHUNK_CODECS: Any = "auto"


def episode_name(i: int) -> str:
    """Directory name of episode ``i`` under ``episodes/`` (zero-padded, sorts by index)."""
    return f"{int(i):06d}"


def _now_utc() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


def _spec_for(stream: str) -> StreamSpec:
    return LABEL_SPEC if stream == LABEL_STREAM else stream_spec(stream)


def _fill_value(dtype: np.dtype) -> Any:
    # NaN for floats: a chunk that went missing reads as NaN, which the finite-value check
    # catches even if someone reads the store without this package.
    return float("nan") if dtype.kind == "f" else 0


def _write_array(
    zstore: LocalStore, path: str, data: np.ndarray, chunk_rows: int, final: bool = True
) -> zarr.Array:
    """Create ``path`` holding ``data`` (time along axis 0), every chunk written.

    ``final``: no rows will be appended, so a short array gets one chunk of its own length
    (thousands of short episodes should not each carry mostly-empty 8192-row chunks).
    """
    rows = max(1, min(chunk_rows, len(data))) if final else chunk_rows
    return zarr.create_array(
        zstore,
        name=path,
        data=data,
        chunks=(rows, *data.shape[1:]),
        fill_value=_fill_value(data.dtype),
        compressors=_CHUNK_CODECS,
        # Write all-fill chunks too, so "chunk file missing" always means "data lost".
        config={"write_empty_chunks": True},
    )


class _WriterLock:
    """An exclusive ``flock`` on ``_staging/writer.lock`` holding the owner's pid."""

    def __init__(self, store_path: Path):
        self.path = store_path / STAGING_DIR / LOCK_FILE
        self.store_path = store_path
        self._fd: int | None = None

    def acquire(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            if e.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                os.close(fd)
                raise
            try:
                pid = os.pread(fd, 32, 0).decode().strip() or "unknown"
            finally:
                os.close(fd)
            raise StoreLockedError(
                f"store {self.store_path} is locked by pid {pid} (another writer is appending); "
                "wait for it to finish"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._fd = fd

    def release(self) -> None:
        if self._fd is not None:
            # Clear the pid first so a reader of the file never names a finished writer.
            os.ftruncate(self._fd, 0)
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


class EpisodeStore:
    """A read handle on an episode store; :meth:`writer` gives the (single) write handle.

    Episodes are addressed by their index ``i`` (the number in ``episodes/NNNNNN``). The list
    of episodes is a snapshot taken at open; :meth:`refresh` picks up episodes committed since.
    Reads are lazy: ``read`` opens only the arrays asked for and decodes only the chunks that
    cover the requested rows. A handle is picklable (caches are dropped), so DataLoader
    workers can share one.
    """

    def __init__(self, path: str | os.PathLike[str]):
        self.path = Path(path)
        self._zstore = LocalStore(self.path, read_only=True)
        self._attrs: dict[str, Any] = {}
        self._arrays: OrderedDict[tuple[str, ...], zarr.Array] = OrderedDict()
        self._episode_attrs: dict[int, dict[str, Any]] = {}
        self._ids: list[int] = []
        self._id_set: set[int] = set()
        self._labels_run: str | None = None
        self.refresh()

    # ---------------------------------------------------------------- opening and creating

    @classmethod
    def open(cls, path: str | os.PathLike[str]) -> EpisodeStore:
        """Open an existing store for reading (raises :class:`NotAStoreError`,
        :class:`SchemaVersionError`)."""
        return cls(path)

    @classmethod
    def create(
        cls, path: str | os.PathLike[str], task: str, *, exist_ok: bool = False
    ) -> EpisodeStore:
        """Create an empty store for ``task``.

        The directory is built next to ``path`` and renamed into place, so a half-created store
        never exists. With ``exist_ok`` an existing store of the same task is opened instead.
        """
        path = Path(path)
        if not task:
            raise ValueError("task must be a non-empty string")
        if path.exists():
            if exist_ok:
                store = cls.open(path)
                if store.task != task:
                    raise StoreError(f"store {path} holds task {store.task!r}, not {task!r}")
                return store
            raise StoreError(f"{path} already exists; refusing to overwrite it")
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.parent / f".{path.name}.creating-{uuid.uuid4().hex}"
        try:
            zs = LocalStore(tmp)
            attrs = {
                "format": FORMAT_NAME,
                "crdagger_schema_version": SCHEMA_VERSION,
                "task": task,
                "task_revision": current_revision(task),
                "obs_width": None,
                "created_utc": _now_utc(),
                "streams": schema_description(),
            }
            root = zarr.create_group(zs, zarr_format=3, attributes=attrs)
            root.create_group(EPISODES_DIR)
            root.create_group(LABELS_DIR, attributes={"current": None, "previous": None})
            root.create_group(
                STAGING_DIR, attributes={"note": "episodes being written; never read this"}
            )
            try:
                os.rename(tmp, path)
            except OSError as e:
                if e.errno not in (errno.ENOTEMPTY, errno.EEXIST):
                    raise
                # Another process created the store between our check and our rename: use
                # theirs, as if it had existed (its writer lock then says who is writing).
                shutil.rmtree(tmp, ignore_errors=True)
                if not exist_ok:
                    raise StoreError(f"{path} already exists; refusing to overwrite it") from None
                return cls.create(path, task, exist_ok=True)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return cls(path)

    def _check_root(self) -> dict[str, Any]:
        meta_file = self.path / "zarr.json"
        if not self.path.exists():
            raise NotAStoreError(f"{self.path} does not exist")
        if not self.path.is_dir() or not meta_file.is_file():
            raise NotAStoreError(f"{self.path} is not an episode store (no zarr.json)")
        try:
            doc = json.loads(meta_file.read_text())
        except (OSError, ValueError) as e:
            raise NotAStoreError(f"{self.path}: unreadable root zarr.json ({e})") from None
        attrs = doc.get("attributes", {})
        if doc.get("zarr_format") != 3 or attrs.get("format") != FORMAT_NAME:
            raise NotAStoreError(
                f"{self.path} is a zarr store but not a crdagger episode store "
                f"(root attribute format={attrs.get('format')!r})"
            )
        version = attrs.get("crdagger_schema_version")
        if version not in READABLE_SCHEMA_VERSIONS:
            readable = ", ".join(str(v) for v in READABLE_SCHEMA_VERSIONS)
            raise SchemaVersionError(
                f"store {self.path} has schema version {version!r}; this crdagger reads versions "
                f"{readable} (convert the store or use a matching crdagger)"
            )
        if not (self.path / EPISODES_DIR).is_dir():
            raise NotAStoreError(f"{self.path} has no episodes/ group")
        return attrs

    def refresh(self) -> None:
        """Re-list committed episodes and the current label run."""
        self._attrs = self._check_root()
        ep_dir = self.path / EPISODES_DIR
        self._ids = sorted(
            int(e.name) for e in os.scandir(ep_dir) if e.is_dir() and _EPISODE_RE.match(e.name)
        )
        self._id_set = set(self._ids)
        self._labels_run = self._read_labels_pointer().get("current")
        # A label run may have been replaced: drop cached label arrays.
        for key in [k for k in self._arrays if k[0] == LABELS_DIR]:
            del self._arrays[key]

    def _read_labels_pointer(self) -> dict[str, Any]:
        f = self.path / LABELS_DIR / "zarr.json"
        if not f.is_file():
            return {}
        try:
            return json.loads(f.read_text()).get("attributes", {})
        except (OSError, ValueError):
            return {}

    def __getstate__(self) -> dict[str, Any]:
        return {"path": self.path}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["path"])  # type: ignore[misc]

    def __repr__(self) -> str:
        return f"EpisodeStore({str(self.path)!r}, task={self.task!r}, episodes={len(self)})"

    # ---------------------------------------------------------------- store-level facts

    @property
    def task(self) -> str:
        """The task the store was recorded on (a renamed task's old records read by their new
        name: :mod:`crdagger.sim.task_revisions`)."""
        return recorded_task(str(self._attrs["task"]), self._attrs.get("task_revision"))

    @property
    def obs_width(self) -> int | None:
        """Width of ``obs`` rows in this store (``None`` until an episode with obs is written)."""
        w = self._attrs.get("obs_width")
        return None if w is None else int(w)

    @property
    def image_shape(self) -> tuple[int, int, int] | None:
        """``(height, width, 3)`` of this store's ``image`` frames (``None`` until one is written)."""
        return self.row_shape_of("image_shape")  # type: ignore[return-value]

    def row_shape_of(self, attr: str) -> tuple[int, ...] | None:
        """The per-store row shape a ``FieldSpec.shape_attr`` names (``None`` if not set yet)."""
        v = self._attrs.get(attr)
        return None if v is None else tuple(int(d) for d in v)

    @property
    def attrs(self) -> dict[str, Any]:
        """Root attributes (a copy)."""
        return json.loads(json.dumps(self._attrs))

    @property
    def episode_ids(self) -> list[int]:
        return list(self._ids)

    def __len__(self) -> int:
        return len(self._ids)

    def __iter__(self) -> Iterator[int]:
        return iter(list(self._ids))

    def __contains__(self, i: object) -> bool:
        return i in self._id_set

    def episode_dir(self, i: int) -> Path:
        return self.path / EPISODES_DIR / episode_name(i)

    def digest(self, episodes: Sequence[int] | None = None) -> str:
        """``"sha256:..."`` over the store's identity and each episode's metadata document
        (meta + row counts): it changes when an episode is added, removed or rewritten, and
        reads no array data. The one identity lineage uses (MLflow datasets, checkpoints)."""
        import hashlib

        h = hashlib.sha256()
        h.update(
            json.dumps(
                {k: self._attrs.get(k) for k in ("task", "created_utc", "obs_width")},
                sort_keys=True,
            ).encode()
        )
        for i in self.episode_ids if episodes is None else episodes:
            h.update(str(i).encode())
            f = self.episode_dir(i) / "zarr.json"
            h.update(f.read_bytes() if f.is_file() else b"")
        return "sha256:" + h.hexdigest()

    # ---------------------------------------------------------------- per-episode metadata

    def _episode_attrs_of(self, i: int) -> dict[str, Any]:
        if i in self._episode_attrs:
            return self._episode_attrs[i]
        if i not in self._id_set:
            self.refresh()
            if i not in self._id_set:
                raise IndexError(f"store {self.path} has no episode {i} ({len(self)} episodes)")
        f = self.episode_dir(i) / "zarr.json"
        try:
            doc = json.loads(f.read_text())
            attrs = doc["attributes"]
            EpisodeMeta.from_json(attrs[EPISODE_META_KEY])
            rows = {str(k): int(v) for k, v in attrs["rows"].items()}
        except FileNotFoundError:
            raise EpisodeCorruptError("episode metadata (zarr.json) is missing", i) from None
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise EpisodeCorruptError(f"episode metadata is unreadable ({e})", i) from None
        attrs["rows"] = rows
        self._episode_attrs[i] = attrs
        return attrs

    def meta(self, i: int) -> EpisodeMeta:
        """The :class:`EpisodeMeta` of episode ``i``."""
        meta = EpisodeMeta.from_json(self._episode_attrs_of(i)[EPISODE_META_KEY])
        if meta.task == self._attrs["task"] != self.task:  # an episode of a renamed task
            meta = dataclasses.replace(meta, task=self.task)
        return meta

    def streams(self, i: int) -> list[str]:
        """Names of the streams recorded in episode ``i``."""
        return list(self._episode_attrs_of(i)["rows"])

    def rows(self, i: int, stream: str) -> int:
        """Number of rows of ``stream`` in episode ``i``."""
        if stream == LABEL_STREAM:
            return self.rows(i, "robot")
        rows = self._episode_attrs_of(i)["rows"]
        if stream not in rows:
            self._missing_stream(i, stream)
        return rows[stream]

    def duration_s(self, i: int) -> float:
        return float(self._episode_attrs_of(i).get("duration_s", 0.0))

    def _missing_stream(self, i: int, stream: str, recorded: bool = False) -> None:
        spec = _spec_for(stream)
        if recorded:
            why = "stream was recorded but its group is missing (deleted?)"
        elif spec.required:
            why = "a required stream is missing"
        else:
            why = "stream not recorded"
        raise MissingStreamError(why, i, stream)

    # ---------------------------------------------------------------- reading data

    def _array(self, i: int, stream: str, field: str) -> tuple[zarr.Array, Path]:
        if stream == LABEL_STREAM:
            run = self._labels_run
            if run is None:
                raise MissingLabelsError(
                    f"store {self.path} has no labels; run `crdagger decompose {self.path}`"
                )
            parts: tuple[str, ...] = (LABELS_DIR, run, episode_name(i), field)
        else:
            parts = (EPISODES_DIR, episode_name(i), stream, field)
        key = parts
        arr_dir = self.path.joinpath(*parts)
        if key in self._arrays:
            self._arrays.move_to_end(key)
            return self._arrays[key], arr_dir
        if stream == LABEL_STREAM:
            if not arr_dir.parent.parent.is_dir():
                raise MissingLabelsError(
                    f"label run {self._labels_run!r} has been replaced since this handle read it; "
                    "call refresh()"
                )
            if not arr_dir.parent.is_dir():
                raise MissingLabelsError(
                    f"episode {i} has no labels in run {self._labels_run!r} (it was added after "
                    f"decomposition?); re-run `crdagger decompose {self.path}`"
                )
        elif not arr_dir.parent.is_dir():
            self._missing_stream(i, stream, recorded=stream in self.streams(i))
        if not (arr_dir / "zarr.json").is_file():
            raise EpisodeCorruptError(
                "array metadata (zarr.json) is missing" if arr_dir.is_dir() else "array is missing",
                i,
                stream,
                field,
            )
        try:
            arr = zarr.open_array(self._zstore, path="/".join(parts), mode="r")
        except Exception as e:  # zarr raises several types for a damaged zarr.json
            raise EpisodeCorruptError(
                f"array metadata is unreadable ({e})", i, stream, field
            ) from None
        self._arrays[key] = arr
        if len(self._arrays) > _ARRAY_CACHE_SIZE:
            self._arrays.popitem(last=False)
        return arr, arr_dir

    def read(
        self,
        i: int,
        stream: str,
        fields: str | Sequence[str] | None = None,
        rows: slice | None = None,
    ) -> dict[str, np.ndarray]:
        """Read rows of one stream of episode ``i``.

        Args:
            i: episode index.
            stream: a stream of :data:`~crdagger.data.schema.STREAMS`, or ``"labels"``.
            fields: field names (default: all, including ``t``).
            rows: a slice along time (default: all rows); positive steps are allowed.

        Returns:
            ``{field: (n, *row_shape) array}``; only the chunks covering ``rows`` are read.

        Raises:
            MissingStreamError, MissingLabelsError, EpisodeCorruptError (naming episode,
            stream and field) for missing or damaged data.
        """
        spec = _spec_for(stream)
        if fields is None:
            names: Sequence[str] = spec.all_fields
        elif isinstance(fields, str):
            names = (fields,)
        else:
            names = tuple(fields)
        for f in names:
            spec.field_spec(f)  # KeyError naming the stream's fields
        n_expected = self.rows(i, stream)
        sl = rows if rows is not None else slice(None)
        if not isinstance(sl, slice) or (sl.step is not None and sl.step < 1):
            raise ValueError(f"rows must be a slice with step >= 1, got {rows!r}")
        start, stop, step = sl.indices(n_expected)
        out: dict[str, np.ndarray] = {}
        for f in names:
            arr, arr_dir = self._array(i, stream, f)
            if arr.shape[0] != n_expected:
                raise EpisodeCorruptError(
                    f"holds {arr.shape[0]} rows but the episode records {n_expected} "
                    "(truncated or inconsistent)",
                    i,
                    stream,
                    f,
                )
            self._check_chunks(arr, arr_dir, start, stop, step, i, stream, f)
            try:
                out[f] = np.asarray(arr[sl])
            except Exception as e:  # a truncated/garbled chunk fails to decode
                raise EpisodeCorruptError(_decode_failure(e), i, stream, f) from None
        return out

    @staticmethod
    def _check_chunks(
        arr: zarr.Array,
        arr_dir: Path,
        start: int,
        stop: int,
        step: int,
        i: int,
        stream: str,
        field: str,
    ) -> None:
        # zarr returns the fill value for an absent chunk; we always write every chunk, so an
        # absent one means lost data and must not be silently read as NaN/zeros.
        if stop <= start:
            return
        c = arr.chunks[0]
        tail = (0,) * (arr.ndim - 1)
        for ci in range(start // c, (stop - 1) // c + 1):
            key = arr.metadata.encode_chunk_key((ci, *tail))
            if not (arr_dir / key).is_file():
                raise EpisodeCorruptError(
                    f"chunk {key} (rows {ci * c}..{min((ci + 1) * c, arr.shape[0]) - 1}) is missing",
                    i,
                    stream,
                    field,
                )

    def read_window(
        self,
        i: int,
        stream: str,
        t_start: float,
        t_end: float,
        fields: str | Sequence[str] | None = None,
    ) -> dict[str, np.ndarray]:
        """Rows with ``t_start <= t < t_end`` [s] (reads the stream's ``t`` once, then the
        window)."""
        t = self.read(i, stream, "t")["t"]
        a, b = np.searchsorted(t, [t_start, t_end], side="left")
        return self.read(i, stream, fields, slice(int(a), int(b)))

    def read_episode(self, i: int, streams: Sequence[str] | None = None) -> Episode:
        """Episode ``i`` in memory (all of its streams, or those named)."""
        names = self.streams(i) if streams is None else list(streams)
        return Episode(meta=self.meta(i), streams={s: self.read(i, s) for s in names})

    def has_labels(self) -> bool:
        return self._labels_run is not None

    def labels_info(self) -> dict[str, Any] | None:
        """Attributes of the current label run (decomposition config, warnings), or ``None``."""
        if self._labels_run is None:
            return None
        f = self.path / LABELS_DIR / self._labels_run / "zarr.json"
        try:
            return json.loads(f.read_text())["attributes"]
        except (OSError, ValueError, KeyError) as e:
            raise StoreError(
                f"label run {self._labels_run!r} metadata is unreadable ({e})"
            ) from None

    def label_attrs(self, i: int) -> dict[str, Any]:
        """Per-episode label attributes (onset rows/times of correction segments)."""
        if self._labels_run is None:
            raise MissingLabelsError(f"store {self.path} has no labels")
        f = self.path / LABELS_DIR / self._labels_run / episode_name(i) / "zarr.json"
        try:
            return json.loads(f.read_text())["attributes"]
        except FileNotFoundError:
            raise MissingLabelsError(f"episode {i} has no labels") from None

    # ---------------------------------------------------------------- tables and queries

    def table(self, skip_corrupt: bool = False) -> pd.DataFrame:
        """One row per episode: the metadata fields, ``duration_s``, row counts per stream and
        one ``stage.<name>`` column per stage. ``skip_corrupt`` drops unreadable episodes
        (listed in ``df.attrs["corrupt"]``) instead of raising."""
        import pandas as pd

        records, corrupt = [], []
        for i in self._ids:
            try:
                attrs = self._episode_attrs_of(i)
            except EpisodeCorruptError:
                if not skip_corrupt:
                    raise
                corrupt.append(i)
                continue
            meta = attrs[EPISODE_META_KEY]
            rec: dict[str, Any] = {"episode": i, **{k: v for k, v in meta.items() if k != "extra"}}
            rec["duration_s"] = attrs.get("duration_s")
            for s, n in attrs["rows"].items():
                rec[f"rows.{s}"] = n
            for stage, ok in meta.get("stage_results", {}).items():
                rec[f"stage.{stage}"] = ok
            records.append(rec)
        df = pd.DataFrame.from_records(records)
        if len(df):
            df = df.set_index("episode")
        df.attrs["corrupt"] = corrupt
        return df

    def episodes_where(
        self, predicate: Callable[[EpisodeMeta], bool] | None = None, **equals: Any
    ) -> list[int]:
        """Indices of episodes whose metadata matches, e.g.
        ``episodes_where(correction_mode="delta", success=False)`` or a ``predicate``."""
        unknown = [k for k in equals if k not in EpisodeMeta.__dataclass_fields__]
        if unknown:
            raise KeyError(f"unknown metadata fields {unknown}")
        out = []
        for i in self._ids:
            m = self.meta(i)
            if all(getattr(m, k) == v for k, v in equals.items()) and (
                predicate is None or predicate(m)
            ):
                out.append(i)
        return out

    # ---------------------------------------------------------------- writing

    def writer(self) -> EpisodeWriter:
        """The store's single writer (takes the lock; use as a context manager)."""
        return EpisodeWriter(self)


class EpisodeWriter:
    """Appends episodes to a store; holds the store's exclusive lock while open.

    ``append(episode)`` writes a whole in-memory :class:`Episode`; ``begin()`` starts an
    :class:`EpisodeRecorder` for collectors that stream rows during the episode. On opening, the
    writer deletes whatever a crashed writer left in ``_staging/`` and in unreferenced label runs.
    """

    def __init__(self, store: EpisodeStore):
        self.store = store
        self.path = store.path
        self._zstore = LocalStore(self.path)
        self._lock = _WriterLock(self.path)
        self._lock.acquire()
        try:
            self._cleanup()
            store.refresh()
            self._next_id = (max(store.episode_ids) + 1) if len(store) else 0
            self._active: EpisodeRecorder | None = None
        except BaseException:
            self._lock.release()
            raise

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._active is not None:
            self._active.abort()
        self._lock.release()

    def _cleanup(self) -> None:
        staging = self.path / STAGING_DIR
        for e in os.scandir(staging):
            if e.name in (LOCK_FILE, "zarr.json"):
                continue
            if e.is_dir(follow_symlinks=False):
                shutil.rmtree(e.path, ignore_errors=True)
            else:
                os.unlink(e.path)
        pointer = self.store._read_labels_pointer()
        keep = {pointer.get("current"), pointer.get("previous")}
        labels = self.path / LABELS_DIR
        if labels.is_dir():
            for e in os.scandir(labels):
                if e.is_dir() and e.name not in keep:
                    shutil.rmtree(e.path, ignore_errors=True)
        # zarr's atomic metadata writes go through "zarr.<uuid>.partial" files; a kill during
        # one leaves such a file behind (the old zarr.json is intact).
        for d in (self.path, labels):
            for f in d.glob("zarr.*.partial"):
                f.unlink(missing_ok=True)

    # -- episodes

    def begin(self, flush_rows: int | None = 4096) -> EpisodeRecorder:
        """Start streaming an episode. ``flush_rows`` bounds the rows buffered in RAM per stream
        before they are written to staging (``None``: keep all until commit). A flush writes in
        the calling thread (tens of ms): a hard real-time loop should record from another
        thread or pass ``None``."""
        if self._lock._fd is None:
            raise StoreError(f"the writer of {self.path} is closed")
        if self._active is not None:
            raise StoreError("an episode is already being recorded; commit or abort it first")
        self._active = EpisodeRecorder(self, flush_rows)
        return self._active

    def append(self, episode: Episode) -> int:
        """Write a complete episode; returns its index."""
        with self.begin(flush_rows=None) as rec:
            for name, arrays in episode.streams.items():
                rec.append_block(name, arrays)
            return rec.commit(episode.meta)

    def _set_obs_width(self, width: int) -> None:
        current = self.store.obs_width
        if current is None:
            root = zarr.open_group(self._zstore, mode="r+")
            root.attrs["obs_width"] = int(width)
            self.store.refresh()
        elif current != width:
            raise ValueError(f"obs width {width} != store {self.path} obs width {current}")

    def _set_row_shape(self, attr: str, shape: tuple[int, ...]) -> None:
        current = self.store.row_shape_of(attr)
        if current is None:
            root = zarr.open_group(self._zstore, mode="r+")
            root.attrs[attr] = [int(d) for d in shape]
            self.store.refresh()
        elif current != tuple(shape):
            raise ValueError(f"{attr} {tuple(shape)} != store {self.path} {attr} {current}")

    def _commit_dir(self, staging_dir: Path) -> int:
        """Make a fully written episode directory visible as the next episode."""
        ep_root = self.path / EPISODES_DIR
        while (ep_root / episode_name(self._next_id)).exists():
            self._next_id += 1  # someone added one by hand; never overwrite
        i = self._next_id
        os.rename(staging_dir, ep_root / episode_name(i))
        _fsync_dir(ep_root)
        self._next_id += 1
        self.store.refresh()
        return i

    def import_episode_dir(self, src: Path, extra: Mapping[str, Any] | None = None) -> int:
        """Copy a committed episode directory of another store in (for merge); ``extra`` is
        merged into its metadata's ``extra`` (lineage)."""
        dst = self.path / STAGING_DIR / uuid.uuid4().hex
        shutil.copytree(src, dst)
        f = dst / "zarr.json"
        doc = json.loads(f.read_text())
        if extra:
            meta = doc["attributes"][EPISODE_META_KEY]
            meta["extra"] = {**meta.get("extra", {}), **extra}
        tmp = f.with_suffix(".tmp")
        tmp.write_text(json.dumps(doc, indent=2))
        os.replace(tmp, f)
        return self._commit_dir(dst)

    # -- labels

    def begin_labels(self, attrs: Mapping[str, Any]) -> LabelRunWriter:
        """Start a label run (invisible to readers until :meth:`LabelRunWriter.publish`)."""
        return LabelRunWriter(self, dict(attrs))


class EpisodeRecorder:
    """Builds one episode under ``_staging/<uuid>/``; nothing is visible until :meth:`commit`.

    ``append(stream, t, **fields)`` adds one row (scalars / row arrays) or a block (arrays with
    a leading time axis); rows are buffered and flushed to zarr every ``flush_rows``. Use as a
    context manager: leaving the block without ``commit`` (e.g. on an exception) aborts.

    Single rows take a fast path (a few µs: a list append, no numpy) because collectors call it
    from the 500 Hz loop; they are stacked and validated as a block when ``flush_rows`` rows
    have accumulated or at commit, so a bad row is reported then, with its stream and field.
    Arrays passed as rows must not be mutated afterwards (they are kept by reference).
    """

    def __init__(self, writer: EpisodeWriter, flush_rows: int | None):
        if flush_rows is not None and flush_rows < 1:
            raise ValueError(f"flush_rows must be >= 1, got {flush_rows}")
        self._writer = writer
        self._flush_rows = flush_rows
        self.dir = writer.path / STAGING_DIR / uuid.uuid4().hex
        self._zstore = LocalStore(self.dir)
        self._rows: dict[str, list[tuple[float, dict[str, Any]]]] = {}
        self._buf: dict[str, list[dict[str, np.ndarray]]] = {}
        self._buffered: dict[str, int] = {}
        self._written: dict[str, int] = {}
        self._last_t: dict[str, float] = {}
        self._arrays: dict[tuple[str, str], zarr.Array] = {}
        self._width = writer.store.obs_width
        self._shapes: dict[str, tuple[int, ...]] = {}  # shape_attr -> row shape (images)
        self._done = False
        self.dir.mkdir(parents=True)
        self._root = zarr.create_group(self._zstore, zarr_format=3)

    def __enter__(self) -> EpisodeRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        if not self._done:
            self.abort()

    def append(self, stream: str, t: float | np.ndarray, **fields: Any) -> None:
        """One row (``t`` a float [s]) or a block (``t`` of shape ``(n,)``) of ``stream``."""
        if isinstance(t, float | int | np.floating | np.integer):
            rows = self._rows.get(stream)
            if rows is None:
                if self._done:
                    raise StoreError("this episode was already committed or aborted")
                stream_spec(stream)  # unknown names fail at once, not at the flush
                rows = self._rows[stream] = []
            rows.append((t, fields))
            if self._flush_rows is not None and len(rows) >= self._flush_rows:
                self._stack_rows(stream)
            return
        self.append_block(stream, {"t": t, **fields})

    def _stack_rows(self, stream: str) -> None:
        rows = self._rows.pop(stream, None)
        if not rows:
            return
        spec = stream_spec(stream)
        block: dict[str, Any] = {"t": np.array([r[0] for r in rows], dtype=np.float64)}
        for f in spec.fields:
            try:
                block[f] = np.stack([np.asarray(r[1][f]) for r in rows])
            except KeyError:
                raise ValueError(f"stream {stream!r}: a row has no field {f!r}") from None
            except ValueError as e:
                raise ValueError(
                    f"stream {stream!r} field {f!r}: rows differ in shape ({e})"
                ) from None
        extra = set().union(*(r[1] for r in rows)) - set(spec.fields)
        if extra:
            raise ValueError(f"stream {stream!r}: unknown fields {sorted(extra)}")
        self._append_checked(stream, block)

    def append_block(self, stream: str, arrays: Mapping[str, np.ndarray]) -> None:
        """A block of rows: every field of the stream with a leading time axis."""
        self._stack_rows(stream)  # keep the order of earlier single rows
        self._append_checked(stream, arrays)

    def _append_checked(self, stream: str, arrays: Mapping[str, np.ndarray]) -> None:
        if self._done:
            raise StoreError("this episode was already committed or aborted")
        spec = stream_spec(stream)
        block, width = check_block(spec, arrays, self._width, self._last_t.get(stream))
        if any(f.has_width for f in spec.fields.values()):
            self._width = width
        for name, f in spec.fields.items():
            if f.shape_attr is not None:
                # Every frame of a store has one size: this episode's earlier blocks, the store.
                row = tuple(block[name].shape[1:])
                want = self._shapes.get(f.shape_attr) or self._writer.store.row_shape_of(
                    f.shape_attr
                )
                if want is not None and row != want:
                    raise ValueError(
                        f"stream {stream!r} field {name!r}: rows of shape {row} != "
                        f"{f.shape_attr} {want} of store {self._writer.path}"
                    )
                self._shapes[f.shape_attr] = row
        n = len(block["t"])
        if n:
            self._last_t[stream] = float(block["t"][-1])
        self._buf.setdefault(stream, []).append(block)
        self._buffered[stream] = self._buffered.get(stream, 0) + n
        if self._flush_rows is not None and self._buffered[stream] >= self._flush_rows:
            self._flush(stream)

    def _flush(self, stream: str, final: bool = False) -> None:
        blocks = self._buf.pop(stream, [])
        self._buffered[stream] = 0
        spec = stream_spec(stream)
        first = stream not in self._written
        if first:
            self._root.create_group(stream, attributes={"nominal_rate_hz": spec.nominal_rate_hz})
            self._written[stream] = 0
        n = 0
        for f in spec.all_fields:
            data = (
                np.concatenate([b[f] for b in blocks])
                if blocks
                else np.zeros(
                    (0, *spec.field_spec(f).resolve(self._width)), spec.field_spec(f).np_dtype
                )
            )
            n = len(data)
            if first:
                fs = spec.field_spec(f)
                shape = data.shape[1:] if fs.shape_attr is not None else None
                rows = chunk_rows_for(fs, self._width, shape)
                self._arrays[stream, f] = _write_array(
                    self._zstore, f"{stream}/{f}", data, rows, final=final
                )
            elif n:
                self._arrays[stream, f].append(data, axis=0)
        self._written[stream] += n

    def commit(self, meta: EpisodeMeta) -> int:
        """Flush, check completeness, then atomically publish; returns the episode index."""
        if self._done:
            raise StoreError("this episode was already committed or aborted")
        if not isinstance(meta, EpisodeMeta):
            raise TypeError("meta must be an EpisodeMeta")
        store = self._writer.store
        if store.task not in (meta.task, "mixed"):
            raise ValueError(f"episode task {meta.task!r} != store task {store.task!r}")
        for s in list(self._rows):
            self._stack_rows(s)
        for s in list(self._buf):
            self._flush(s, final=True)
        for name, spec in STREAMS.items():
            if spec.required and spec.events and name not in self._written:
                self._flush(name, final=True)  # no events: an empty stream, not a missing one
        missing = [n for n, s in STREAMS.items() if s.required and n not in self._written]
        if missing:
            raise ValueError(f"episode is missing required streams {missing}")
        if self._written["robot"] == 0:
            raise ValueError("episode has no robot samples")
        if "obs" in self._written and self._width is not None:
            self._writer._set_obs_width(self._width)
        for attr, shape in self._shapes.items():
            self._writer._set_row_shape(attr, shape)
        t_robot = self._arrays["robot", "t"]
        duration = float(t_robot[-1]) if t_robot.shape[0] else 0.0
        self._root.attrs.update(
            {
                EPISODE_META_KEY: meta.to_json(),
                "rows": dict(self._written),
                "duration_s": duration,
                "committed_utc": _now_utc(),
            }
        )
        i = self._writer._commit_dir(self.dir)
        self._done = True
        self._writer._active = None
        return i

    def abort(self) -> None:
        """Discard the episode in progress."""
        if not self._done:
            shutil.rmtree(self.dir, ignore_errors=True)
            self._done = True
            self._writer._active = None


class LabelRunWriter:
    """Writes one decomposition run under ``labels/<run>/``; :meth:`publish` switches readers to
    it in one atomic metadata write. Keeps the previous run for readers still using it."""

    def __init__(self, writer: EpisodeWriter, attrs: dict[str, Any]):
        self._writer = writer
        stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%S")
        self.run_id = f"run-{stamp}-{uuid.uuid4().hex[:8]}"
        self._zstore = LocalStore(writer.path / LABELS_DIR / self.run_id)
        self._root = zarr.create_group(self._zstore, zarr_format=3, attributes=attrs)
        self._episodes: list[int] = []

    def write(self, i: int, arrays: Mapping[str, np.ndarray], attrs: Mapping[str, Any]) -> None:
        """Labels of episode ``i``: every field of ``LABEL_SPEC`` at the robot rows."""
        block, _ = check_block(LABEL_SPEC, arrays)
        n = self._writer.store.rows(i, "robot")
        if len(block["t"]) != n:
            raise ValueError(f"episode {i}: {len(block['t'])} label rows != {n} robot rows")
        name = episode_name(i)
        self._root.create_group(name, attributes=dict(attrs))
        for f in LABEL_SPEC.all_fields:
            rows = chunk_rows_for(LABEL_SPEC.field_spec(f))
            _write_array(self._zstore, f"{name}/{f}", block[f], rows)
        self._episodes.append(i)

    def discard(self) -> None:
        """Delete this unpublished run (the current labels stay as they were)."""
        shutil.rmtree(self._writer.path / LABELS_DIR / self.run_id, ignore_errors=True)

    def publish(self, summary: Mapping[str, Any] | None = None) -> str:
        attrs = {**self._root.attrs.asdict(), "episodes": self._episodes, **(summary or {})}
        self._root.attrs.update(attrs)
        w = self._writer
        pointer = w.store._read_labels_pointer()
        labels = zarr.open_group(w._zstore, path=LABELS_DIR, mode="r+")
        # One zarr.json rewrite (temporary file + rename inside zarr's LocalStore): readers see
        # either the old run or the new one, never a mixture.
        labels.attrs.update({"current": self.run_id, "previous": pointer.get("current")})
        keep = {self.run_id, pointer.get("current")}
        for e in os.scandir(w.path / LABELS_DIR):
            if e.is_dir() and e.name not in keep:
                shutil.rmtree(e.path, ignore_errors=True)
        w.store.refresh()
        return self.run_id


def _decode_failure(e: Exception) -> str:
    if "checksum" in str(e).lower():
        return (
            "chunk checksum mismatch: the chunk file was truncated or its bytes changed after "
            "it was written (disk or copy error, or an edit); re-collect or drop this episode"
        )
    return f"chunk data is unreadable ({e})"


def has_checksums(arr: zarr.Array) -> bool:
    """Whether the chunks of ``arr`` carry a CRC32C (schema 2; schema-1 arrays do not)."""
    return any(isinstance(c, Crc32cCodec) for c in arr.metadata.codecs)


def _fsync_dir(path: Path) -> None:
    # Persist the rename itself; cheap, and makes a committed episode survive a power cut on
    # file systems that honour directory fsync (chunk files are not fsynced: see the docs).
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def append_episode(store: EpisodeStore | str | os.PathLike[str], episode: Episode) -> int:
    """Append one episode (opening the writer just for it); returns its index."""
    if not isinstance(store, EpisodeStore):
        store = EpisodeStore.open(store)
    with store.writer() as w:
        return w.append(episode)
