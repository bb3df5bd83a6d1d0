"""The track store's folder layout: names, keys, the store root and its metadata, small file helpers.

The layout itself (what lives where, and why writes are atomic) is described in
:mod:`pepperq.store.track_store`; this module holds the names and the :class:`StoreLayout` base that
the publishing (:mod:`pepperq.store.publish`) and query (:mod:`pepperq.store.queries`) parts of
:class:`~pepperq.store.track_store.TrackStore` build on.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import shutil
import socket
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from pepperq.resources import sql_dir
from pepperq.store.errors import StoreError
from pepperq.store.schema import PUBLISHED, SCHEMA_VERSION
from pepperq.types import validate_name

STORE_META = "store.json"
DB_NAME = "pepperq.duckdb"
DATA_DIR = "data"
ATTEMPTS_DIR = "attempts"
PUBLISHED_DIR = "published"
LOCKS_DIR = "locks"
#: Placeholder night holding zero-row published files so the views bind on an empty store.
SEED_DATE = "1970-01-01"
SOURCES_NAME = "sources.json"
#: The files of a published night folder that its manifest lists (the manifest itself is written last).
NIGHT_FILES = tuple(f"{name}.parquet" for name in PUBLISHED) + (SOURCES_NAME,)
#: Hidden directories of crashed writers older than this are removed at the next commit of their slice.
STALE_TMP_AGE_S = 3600.0


def new_run_id(now: dt.datetime | None = None) -> str:
    """A sortable, unique run id: ``YYYYmmddTHHMMSSffffffZ-<8 hex>`` (UTC)."""
    now = now or dt.datetime.now(dt.timezone.utc)
    return now.astimezone(dt.timezone.utc).strftime("%Y%m%dT%H%M%S%fZ") + "-" + uuid.uuid4().hex[:8]


def default_sql_dir() -> Path:
    """The ``sql/`` folder with the view definitions, as shipped with pepperq (:func:`pepperq.resources.sql_dir`)."""
    try:
        return sql_dir()
    except FileNotFoundError as exc:
        raise StoreError(str(exc)) from None


def _date_text(date: dt.date | str) -> str:
    if isinstance(date, dt.date):
        return date.isoformat()
    try:
        return dt.date.fromisoformat(str(date)).isoformat()
    except ValueError:
        raise ValueError(f"date must be YYYY-MM-DD, got {date!r}") from None


@dataclass(frozen=True)
class SliceKey:
    """One (date, row, sub-region) slice of the store."""

    date: str
    row: str
    sub_region: str

    def __post_init__(self) -> None:
        object.__setattr__(self, "date", _date_text(self.date))
        validate_name(self.row, "row")
        validate_name(self.sub_region, "sub-region")

    def __str__(self) -> str:
        return f"{self.date}/{self.row}/{self.sub_region}"


def _fsync_path(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _conform(table: pa.Table, schema: pa.Schema, what: str) -> pa.Table:
    """Select and cast ``table``'s columns to ``schema``; missing columns are an error naming them."""
    missing = [n for n in schema.names if n not in table.column_names]
    if missing:
        raise ValueError(f"{what}: missing column(s) {missing}; expected {schema.names}")
    try:
        return table.select(schema.names).cast(schema)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError, pa.ArrowTypeError) as exc:
        raise ValueError(f"{what}: columns do not fit the schema: {exc}") from None


def _with_keys(table: pa.Table, row: str, sub_region: str) -> pa.Table:
    n = table.num_rows
    table = table.add_column(0, "sub_region", pa.array([sub_region] * n, pa.string()))
    return table.add_column(0, "row", pa.array([row] * n, pa.string()))


def _file_metadata() -> dict[bytes, bytes]:
    return {b"pepperq.schema_version": str(SCHEMA_VERSION).encode()}


class StoreLayout:
    """Where a store's files are: the root, its metadata and seed night, and the path of every slice and night.

    Args:
        root: the store folder (created on first write).
        sql_dir: folder of ``*.sql`` view definitions (default: :func:`default_sql_dir`).

    Raises:
        StoreError: the folder holds a store of another schema version.
    """

    def __init__(self, root: str | Path, sql_dir: str | Path | None = None) -> None:
        self.root = Path(root).absolute()
        self._sql_dir = Path(sql_dir) if sql_dir is not None else None
        meta = self.root / STORE_META
        if meta.is_file():
            try:
                version = json.loads(meta.read_text(encoding="utf-8"))["schema_version"]
            except (ValueError, KeyError, TypeError) as exc:
                raise StoreError(f"{meta}: unreadable store metadata: {exc}") from None
            if version != SCHEMA_VERSION:
                raise StoreError(
                    f"{meta}: store schema_version {version} differs from this pepperq's {SCHEMA_VERSION}; "
                    "rebuild the store (re-run the nights) or migrate it"
                )

    @property
    def db_path(self) -> Path:
        return self.root / DB_NAME

    @property
    def sql_dir(self) -> Path:
        return self._sql_dir if self._sql_dir is not None else default_sql_dir()

    def row_dir(self, date: dt.date | str, row: str) -> Path:
        return self.root / DATA_DIR / f"date={_date_text(date)}" / f"row={validate_name(row, 'row')}"

    def slice_dir(self, key: SliceKey) -> Path:
        """The published ``sub_region=`` link of a slice (may not exist)."""
        return self.row_dir(key.date, key.row) / f"sub_region={key.sub_region}"

    def init(self) -> None:
        """Create the folder, ``store.json`` and the zero-row seed files (idempotent)."""
        self.root.mkdir(parents=True, exist_ok=True)
        meta = self.root / STORE_META
        if not meta.is_file():
            doc = {"schema_version": SCHEMA_VERSION, "created_at": dt.datetime.now(dt.timezone.utc).isoformat(),
                   "layout": "data/date=*/row=*/sub_region=*/<table>.parquet (see pepperq.store.track_store)"}
            _atomic_write_text(meta, json.dumps(doc, indent=2))
        self._write_seed(rewrite=False)

    def _write_seed(self, rewrite: bool) -> None:
        """The zero-row files of the seed night (each replaced atomically when ``rewrite``, else only if missing)."""
        seed = self.root / PUBLISHED_DIR / f"date={SEED_DATE}"
        seed.mkdir(parents=True, exist_ok=True)
        for name, schema in PUBLISHED.items():
            path = seed / f"{name}.parquet"
            if rewrite or not path.is_file():
                tmp = path.with_name(path.name + f".{uuid.uuid4().hex[:8]}.tmp")
                pq.write_table(schema.empty_table().replace_schema_metadata(_file_metadata()), tmp)
                os.replace(tmp, path)

    def published_dir(self, date: dt.date | str) -> Path:
        """The ``published/date=<date>`` link of a night (may not exist)."""
        return self.root / PUBLISHED_DIR / f"date={_date_text(date)}"

    def night_record_dir(self, date: dt.date | str) -> Path:
        return self.root / "nights" / _date_text(date)

    def _database_problem(self) -> str | None:
        """Why ``pepperq.duckdb`` cannot be the views' database (it exists but is not a DuckDB file), or ``None``."""
        try:
            with open(self.db_path, "rb") as f:
                header = f.read(16)
        except FileNotFoundError:
            return None
        # A DuckDB file starts with an 8-byte checksum and the magic "DUCK" (duckdb/storage/storage_info.hpp).
        if header[8:12] != b"DUCK":
            return f"not a valid DuckDB database file (header {header[:12]!r})"
        return None


def _is_date(text: str) -> bool:
    try:
        dt.date.fromisoformat(text)
        return len(text) == 10
    except ValueError:
        return False


def _read_json(path: Path) -> Any:
    """The JSON in ``path``, or ``None`` when it is missing or not JSON."""
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def _remove_entry(path: Path) -> None:
    if path.is_symlink() or path.is_file():
        path.unlink(missing_ok=True)
    elif path.is_dir():
        shutil.rmtree(path, ignore_errors=True)


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def host_name() -> str:
    """``<hostname>:<pid>`` of the process writing a run record (which worker did it)."""
    return f"{socket.gethostname()}:{os.getpid()}"
