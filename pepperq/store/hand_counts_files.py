"""Where a night's hand counts live in the store, and how one version of them is written and read.

Layout (beside ``data/`` and ``attempts/``, see :mod:`pepperq.store.track_store`)::

    hand_counts/date=YYYY-MM-DD/<import id>.parquet    one complete version of the night's hand counts
    hand_counts/date=YYYY-MM-DD/.<import id>.parquet.tmp  a version being written (invisible)

The night's current version is the file with the greatest import id (ids sort by time,
:func:`pepperq.store.layout.new_run_id`). A version is written whole to a hidden temp file, fsynced and
renamed into place, so a crash leaves the previous version current; the night is then re-published
(:meth:`pepperq.store.publish.NightPublisher.publish_night` copies the current version into the published
night, ``published/date=<date>/hand_counts.parquet``, under the night's manifest), which is what the views
read. Older versions are removed once the new one is published.
"""

from __future__ import annotations

import os
import uuid
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from pepperq.store.layout import _conform, _date_text, _file_metadata, _fsync_path
from pepperq.store.schema import HAND_COUNTS

__all__ = ["HAND_COUNTS_DIR", "current_hand_counts", "hand_counts_dir", "read_hand_counts_file",
           "write_hand_counts_version", "remove_old_versions", "remove_temp_versions"]

HAND_COUNTS_DIR = "hand_counts"


def hand_counts_dir(root: Path, date: str) -> Path:
    """The folder of one night's hand-count versions."""
    return Path(root) / HAND_COUNTS_DIR / f"date={_date_text(date)}"


def _versions(root: Path, date: str) -> list[str]:
    folder = hand_counts_dir(root, date)
    if not folder.is_dir():
        return []
    return sorted(p.name for p in folder.glob("*.parquet") if not p.name.startswith("."))


def current_hand_counts(root: Path, date: str) -> str | None:
    """The file name of the night's current hand-count version, ``None`` if it has none."""
    names = _versions(root, date)
    return names[-1] if names else None


def read_hand_counts_file(root: Path, date: str, name: str) -> pa.Table:
    """One hand-count version of a night, in the :data:`~pepperq.store.schema.HAND_COUNTS` schema."""
    return pq.read_table(hand_counts_dir(root, date) / name, schema=HAND_COUNTS)


def write_hand_counts_version(root: Path, date: str, table: pa.Table, import_id: str) -> Path:
    """Write ``table`` as the night's newest version, atomically (temp file, fsync, rename); returns its path.

    Raises:
        ValueError: the table does not fit the schema, or ``import_id`` does not sort after the current version.
    """
    table = _conform(table, HAND_COUNTS, f"hand counts of {date}").replace_schema_metadata(_file_metadata())
    folder = hand_counts_dir(root, date)
    folder.mkdir(parents=True, exist_ok=True)
    target = folder / f"{import_id}.parquet"
    current = current_hand_counts(root, date)
    if current is not None and target.name <= current:
        raise ValueError(f"{target}: import id {import_id!r} does not sort after the current version {current!r}")
    tmp = folder / f".{target.name}.{uuid.uuid4().hex[:8]}.tmp"
    try:
        pq.write_table(table, tmp, compression="zstd")
        _fsync_path(tmp)
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)  # a full disk must not leave a half-written version behind
        raise
    _fsync_path(folder)
    return target


def remove_old_versions(root: Path, date: str) -> list[str]:
    """Remove every version but the current one (call after the night was published); returns the names removed."""
    names = _versions(root, date)
    for name in names[:-1]:
        (hand_counts_dir(root, date) / name).unlink(missing_ok=True)
    return names[:-1]


def remove_temp_versions(root: Path, date: str) -> list[Path]:
    """Remove the night's hidden temp files left by a killed import (only safe under the night's lock)."""
    folder = hand_counts_dir(root, date)
    found = sorted(folder.glob(".*.tmp")) if folder.is_dir() else []
    for p in found:
        p.unlink(missing_ok=True)
    return found
