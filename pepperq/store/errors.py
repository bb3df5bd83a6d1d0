"""The store's exceptions (one module, so the store and its SQL sandbox share them without an import cycle)."""

from __future__ import annotations

__all__ = ["StoreError", "FileAccessError", "QueryRefused", "QueryTimeout"]


class StoreError(RuntimeError):
    """The store is unusable (wrong schema version, locked, a bad query); the message names the path."""


class FileAccessError(StoreError):
    """A query tried to read a file outside the store's published files while file access was limited."""


class QueryRefused(StoreError):
    """The SQL is not one statement that DuckDB's parser shows to be read-only; the message says what it is."""


class QueryTimeout(StoreError):
    """A query ran longer than its time limit and was interrupted."""
