"""Errors of the episode store. Each names the store, and where it can, the episode and stream,
so a CLI can print it as is and a user knows what to delete, re-collect or re-run."""

from __future__ import annotations

__all__ = [
    "EpisodeCorruptError",
    "MissingLabelsError",
    "MissingStreamError",
    "NotAStoreError",
    "SchemaVersionError",
    "StoreError",
    "StoreLockedError",
]


class StoreError(Exception):
    """Base class: anything wrong with an episode store."""


class NotAStoreError(StoreError):
    """The path does not exist or is not a crdagger episode store."""


class SchemaVersionError(StoreError):
    """The store was written with a schema version this code does not read."""


class StoreLockedError(StoreError):
    """Another process holds the store's writer lock."""


class EpisodeCorruptError(StoreError):
    """An episode (or one stream or field of it) is unreadable or inconsistent."""

    def __init__(
        self, message: str, episode: int, stream: str | None = None, field: str | None = None
    ):
        where = f"episode {episode}"
        if stream is not None:
            where += f" stream {stream!r}"
        if field is not None:
            where += f" field {field!r}"
        super().__init__(f"{where}: {message}")
        self.episode, self.stream, self.field = episode, stream, field


class MissingStreamError(EpisodeCorruptError, KeyError):
    """The episode has no such stream (required: the episode is corrupt; optional: not recorded)."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])


class MissingLabelsError(StoreError, KeyError):
    """Labels were asked for but ``crdagger decompose`` has not produced them (for this episode)."""

    def __str__(self) -> str:
        return str(self.args[0])
