"""The track store: Parquet files (the source of truth) plus a DuckDB file of SQL views over them.

Layout under the store root (hive-partitioned by date and row)::

    store.json                                   {"schema_version": 1, ...}
    pepperq.duckdb                               views from sql/*.sql (relative paths)
    sql/*.sql                                    copies of the view SQL last applied
    data/date=YYYY-MM-DD/row=<row>/              the source of truth, one slice per sub-region
        sub_region=<sr>  -> .gen~<sr>~<run_id>   symlink: the committed slice
        .gen~<sr>~<run_id>/                      one committed generation of the slice
            detections.parquet tracks.parquet counts.parquet runs.parquet
        .tmp~<sr>~<run_id>/                      a slice being written (invisible to readers)
    attempts/date=YYYY-MM-DD/row=<row>/sub_region=<sr>/<run_id>.parquet
                                                 every processing attempt, ok or failed
    published/date=YYYY-MM-DD -> .night~<date>~<id>   symlink: the night as the views read it
        .night~<date>~<id>/{detections,tracks,counts,runs,attempts}.parquet + sources.json
                                                 + manifest.json (size, mtime, sha256 of each file)
    published/date=1970-01-01/                   zero-row files so the views bind on an empty store
    locks/date=YYYY-MM-DD.lock                   held (flock) by the nightly run writing that night

Atomicity: a slice's four files are written into a hidden directory, then one ``os.replace`` of
the ``sub_region=<sr>`` symlink publishes them together. A crash at any point leaves the previous
generation in place (a left-over hidden directory is ignored and later removed). The previous
generation is kept until the next write so a reader that resolved it can still read it.

A nightly run holds the night's lock (:meth:`TrackStore.night_lock`) from plan to report: a second
run of the same night is refused, and the holder removes what writers of that night killed earlier
left behind (their hidden ``.tmp~`` / ``.lnk~`` entries and ``*.tmp`` files), since no other writer of
the night can be alive. The kernel drops the lock when its process dies, so a kill leaves none.

Views read ``published/``: per night, the concatenation of its slices (rebuilt from ``data/`` by
:meth:`TrackStore.publish_night` when a slice or attempt changed, then swapped in with one
symlink replace), so a season's query opens one file per night and table instead of one per
sub-region, and a reader sees a night before or after an update, never a mix. ``published/`` is
derived: delete it and :meth:`TrackStore.refresh_views` rebuilds it. Each night folder's manifest lets
a change behind the store's back be found: every publish checks size and mtime (hashing a file whose
mtime moved), :meth:`TrackStore.verify` (``pepperq store verify``) hashes every file, and a night found
changed is republished from its slices.

The views' SQL uses paths relative to the store root, so any DuckDB client started in the store
folder (``cd store && duckdb pepperq.duckdb``) can query them. :meth:`TrackStore.query` (and
``pepperq sql``) runs on an in-memory connection whose views are pinned to the published night
folders, locked in DuckDB's sandbox, and runs a statement only once DuckDB's parser shows it to be one
read-only query (:mod:`pepperq.store.sandbox`).
"""

from __future__ import annotations

import contextlib
import datetime as dt
import fcntl
import json
import logging
import os
import shutil
import socket
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence

import duckdb
import pyarrow as pa
import pyarrow.parquet as pq

from pepperq.resources import sql_dir
from pepperq.store.errors import FileAccessError, QueryRefused, QueryTimeout, StoreError
from pepperq.store.manifest import MANIFEST_NAME, empty_file_problems, manifest_problems, write_manifest
from pepperq.store.sandbox import lock_down, read_only_statement, run_limited
from pepperq.store.schema import PUBLISHED, RUNS, SCHEMA_VERSION, SLICE_TABLES, TABLES
from pepperq.types import validate_name

__all__ = [
    "FileAccessError", "QueryRefused", "QueryResult", "QueryTimeout", "StoreError", "TrackStore", "SliceWriter",
    "SliceKey", "VerifyReport", "new_run_id", "default_sql_dir",
]

log = logging.getLogger(__name__)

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


@dataclass(frozen=True)
class QueryResult:
    """A query's result as fetched: at most ``max_rows`` rows, and whether the result had more."""

    table: pa.Table
    truncated: bool


@dataclass(frozen=True)
class VerifyReport:
    """What :meth:`TrackStore.verify` found: ``(where, what is wrong)`` pairs, and what it repaired (one line each)."""

    nights_checked: int
    problems: list[tuple[str, str]]
    repaired: list[str]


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


class SliceWriter:
    """Writes one (date, row, sub-region) slice beside the published one, then swaps it in.

    Use as a context manager: leaving the block normally commits, an exception aborts (the
    previous data stays published). Detections may be streamed in pieces with
    :meth:`write_detections` (bounded memory); ``tracks``, ``counts`` and ``runs`` are written whole.

    Args:
        store: the :class:`TrackStore`.
        key: the slice.
        run_id: this attempt's id (:func:`new_run_id`).
    """

    def __init__(self, store: "TrackStore", key: SliceKey, run_id: str) -> None:
        self.store = store
        self.key = key
        self.run_id = run_id
        self.row_dir = store.row_dir(key.date, key.row)
        self.tmp_dir = self.row_dir / f".tmp~{key.sub_region}~{run_id}"
        self.gen_dir = self.row_dir / f".gen~{key.sub_region}~{run_id}"
        self.tmp_dir.mkdir(parents=True, exist_ok=False)
        self._det_writer: pq.ParquetWriter | None = None
        self._written: set[str] = set()
        self.committed = False
        self.num_detections = 0

    def __enter__(self) -> "SliceWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None and not self.committed:
            self.commit()
        elif exc_type is not None:
            self.abort()

    def _path(self, table: str) -> Path:
        return self.tmp_dir / f"{table}.parquet"

    def write_detections(self, table: pa.Table | pa.RecordBatch) -> None:
        """Append detections (any number of rows, also 0) to the slice's ``detections.parquet``."""
        if isinstance(table, pa.RecordBatch):
            table = pa.Table.from_batches([table])
        table = _conform(table, TABLES["detections"], f"{self.key} detections")
        if self._det_writer is None:
            schema = TABLES["detections"].with_metadata(_file_metadata())
            self._det_writer = pq.ParquetWriter(self._path("detections"), schema, compression="zstd")
            self._written.add("detections")
        if table.num_rows:
            self._det_writer.write_table(table.replace_schema_metadata(_file_metadata()))
            self.num_detections += table.num_rows

    def write_table(self, name: str, table: pa.Table) -> None:
        """Write the whole ``tracks``, ``counts`` or ``runs`` table of the slice."""
        if name not in ("tracks", "counts", "runs"):
            raise ValueError(f"write_table: table must be 'tracks', 'counts' or 'runs', got {name!r}")
        table = _conform(table, TABLES[name], f"{self.key} {name}").replace_schema_metadata(_file_metadata())
        pq.write_table(table, self._path(name), compression="zstd")
        self._written.add(name)

    def commit(self) -> Path:
        """Publish the slice atomically; returns the committed generation directory.

        Raises:
            ValueError: a table was not written (detections may be empty but must be opened).
        """
        link = self.row_dir / f"sub_region={self.key.sub_region}"
        tmp_link = self.row_dir / f".lnk~{self.key.sub_region}~{self.run_id}"
        try:
            if self._det_writer is None:
                self.write_detections(TABLES["detections"].empty_table())
            self._det_writer.close()
            missing = [t for t in SLICE_TABLES if t not in self._written]
            if missing:
                raise ValueError(f"{self.key}: cannot commit, table(s) {missing} not written")
            for name in SLICE_TABLES:
                _fsync_path(self._path(name))
            os.replace(self.tmp_dir, self.gen_dir)
            previous = None
            if link.is_symlink():
                previous = os.readlink(link)
            elif link.exists():
                raise StoreError(f"{link}: expected a symlink to a slice generation, found a real directory")
            os.symlink(self.gen_dir.name, tmp_link)
            os.replace(tmp_link, link)  # the commit point
        except BaseException:
            # Not committed (a full disk closing a file, a failed rename): leave nothing behind.
            self.abort()
            if tmp_link.is_symlink():
                tmp_link.unlink()
            if self.gen_dir.is_dir() and not (link.is_symlink() and os.readlink(link) == self.gen_dir.name):
                shutil.rmtree(self.gen_dir, ignore_errors=True)
            raise
        _fsync_path(self.row_dir)
        self.committed = True
        self.store._cleanup_slice(self.key, keep={self.gen_dir.name, previous})
        log.debug("%s: committed generation %s", self.key, self.gen_dir.name)
        return self.gen_dir

    def abort(self) -> None:
        """Drop what was written; the published slice is untouched."""
        if self._det_writer is not None:
            try:
                self._det_writer.close()
            except Exception:  # noqa: BLE001 - closing a half-written file on the error path
                pass
        shutil.rmtree(self.tmp_dir, ignore_errors=True)


class TrackStore:
    """A folder of Parquet tables plus a DuckDB file of views, written per (date, row, sub-region).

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

    # ------------------------------------------------------------------ layout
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

    # ------------------------------------------------------------------ writes
    def open_slice(self, date: dt.date | str, row: str, sub_region: str, run_id: str) -> SliceWriter:
        """A :class:`SliceWriter` for one slice (use it as a context manager)."""
        self.init()
        return SliceWriter(self, SliceKey(_date_text(date), row, sub_region), run_id)

    def write_sub_region(
        self,
        date: dt.date | str,
        row: str,
        sub_region: str,
        *,
        detections: pa.Table,
        tracks: pa.Table,
        counts: pa.Table,
        run: pa.Table,
        record_attempt: bool = True,
        publish: bool = True,
    ) -> Path:
        """Replace one slice with these tables, atomically; returns the committed generation dir.

        All tables must carry the same single ``run_id``. The run record is also appended to
        ``attempts`` unless ``record_attempt`` is false; the night is re-published for the views
        (:meth:`publish_night`) unless ``publish`` is false.

        Raises:
            ValueError: a table misses columns, or the run ids disagree.
        """
        ids = set(run.column("run_id").to_pylist()) if "run_id" in run.column_names else set()
        if len(ids) != 1 or run.num_rows != 1:
            raise ValueError(f"run must be one row with one run_id, got {run.num_rows} row(s), ids {sorted(ids)}")
        run_id = ids.pop()
        for name, t in (("detections", detections), ("tracks", tracks), ("counts", counts)):
            if t.num_rows and "run_id" in t.column_names and set(t.column("run_id").to_pylist()) != {run_id}:
                raise ValueError(f"{name}: run_id must be {run_id!r} on every row")
        with self.open_slice(date, row, sub_region, run_id) as w:
            w.write_detections(detections)
            w.write_table("tracks", tracks)
            w.write_table("counts", counts)
            w.write_table("runs", run)
        if record_attempt:
            self.record_attempt(date, row, sub_region, run)
        if publish:
            self.publish_night(date)
        return w.gen_dir

    def record_attempt(self, date: dt.date | str, row: str, sub_region: str, run: pa.Table) -> Path:
        """Append a run record (ok or failed) to the ``attempts`` history; returns its file."""
        self.init()
        key = SliceKey(_date_text(date), row, sub_region)
        run = _conform(run, RUNS, f"{key} run record")
        ids = run.column("run_id").to_pylist()
        if len(ids) != 1:
            raise ValueError(f"{key}: a run record is one row, got {len(ids)}")
        folder = (self.root / ATTEMPTS_DIR / f"date={key.date}" / f"row={key.row}"
                  / f"sub_region={key.sub_region}")
        folder.mkdir(parents=True, exist_ok=True)
        target = folder / f"{validate_name(ids[0], 'run id')}.parquet"
        tmp = folder / f".{target.name}.{uuid.uuid4().hex[:8]}.tmp"
        try:
            pq.write_table(run.replace_schema_metadata(_file_metadata()), tmp)
            os.replace(tmp, target)
        except BaseException:
            tmp.unlink(missing_ok=True)  # a full disk must not leave a half-written record behind
            raise
        return target

    def delete_sub_region(self, date: dt.date | str, row: str, sub_region: str, publish: bool = True) -> bool:
        """Remove one slice (its attempt history stays) and re-publish its night. Returns whether it existed."""
        key = SliceKey(_date_text(date), row, sub_region)
        link = self.slice_dir(key)
        existed = link.is_symlink()
        if existed:
            os.unlink(link)
        self._cleanup_slice(key, keep=set(), tmp_age_s=STALE_TMP_AGE_S)
        if publish:
            self.publish_night(key.date)
        return existed

    def _cleanup_slice(self, key: SliceKey, keep: set, tmp_age_s: float = STALE_TMP_AGE_S) -> None:
        row_dir = self.row_dir(key.date, key.row)
        now = time.time()
        for p in row_dir.glob(f".*~{key.sub_region}~*"):
            kind = p.name.split("~", 1)[0]
            if p.name in keep:
                continue
            try:
                if kind == ".gen":
                    shutil.rmtree(p, ignore_errors=True)
                elif kind in (".tmp", ".lnk") and now - p.lstat().st_mtime > tmp_age_s:
                    if p.is_symlink() or p.is_file():
                        p.unlink()
                    else:
                        shutil.rmtree(p, ignore_errors=True)
            except FileNotFoundError:
                continue

    # ------------------------------------------------------------------ one writer per night
    @contextlib.contextmanager
    def night_lock(self, date: dt.date | str, wait_s: float = 0.0, poll_s: float = 0.2) -> Iterator[Path]:
        """Hold the night's exclusive lock while a nightly run writes it; yields the lock file.

        On entry, removes the night's temp entries left by writers that died (see the module doc).
        The lock is an ``flock`` on ``locks/date=<date>.lock``: the kernel releases it when the holder
        exits or is killed, so it never goes stale. The file names the holder (host:pid, since).

        Args:
            date: the night.
            wait_s: how long to wait for another run to finish, seconds (0: refuse at once).
            poll_s: how often to retry while waiting, seconds.

        Raises:
            StoreError: another run holds the night for longer than ``wait_s``; the message names it.
        """
        day = _date_text(date)
        self.init()
        folder = self.root / LOCKS_DIR
        folder.mkdir(exist_ok=True)
        path = folder / f"date={day}.lock"
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            deadline = time.monotonic() + max(0.0, wait_s)
            while True:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    if time.monotonic() >= deadline:
                        holder = os.pread(fd, 512, 0).decode("utf-8", "replace").strip() or "another process"
                        raise StoreError(f"{path}: night {day} is being processed by {holder}; "
                                         "wait for it to finish (or stop it) and run again") from None
                    time.sleep(poll_s)
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{host_name()} since {dt.datetime.now(dt.timezone.utc).isoformat()}\n".encode(), 0)
            removed = self.remove_dead_temp(day)
            if removed:
                log.info("night %s: removed %d temp entr%s left by killed writers", day, len(removed),
                         "y" if len(removed) == 1 else "ies")
            yield path
        finally:
            os.close(fd)  # releases the lock

    def remove_dead_temp(self, date: dt.date | str) -> list[str]:
        """Remove a night's temp entries (``.tmp~`` / ``.lnk~`` slices and links, ``*.tmp`` attempt
        records, unfinished published nights). Only safe while holding :meth:`night_lock`.

        Returns:
            The removed paths, relative to the store root.
        """
        day = _date_text(date)
        found: list[Path] = []
        ddir = self.root / DATA_DIR / f"date={day}"
        if ddir.is_dir():
            found += [p for p in ddir.glob("row=*/.*") if p.name.startswith((".tmp~", ".lnk~"))]
        adir = self.root / ATTEMPTS_DIR / f"date={day}"
        if adir.is_dir():
            found += [p for p in adir.glob("row=*/sub_region=*/.*.tmp")]
        pdir = self.root / PUBLISHED_DIR
        found += list(pdir.glob(f".night~{day}~*.tmp")) + list(pdir.glob(f".lnk~{day}~*"))
        removed = []
        for p in found:
            try:
                if p.is_dir() and not p.is_symlink():
                    shutil.rmtree(p)
                else:
                    p.unlink()
                removed.append(str(p.relative_to(self.root)))
            except FileNotFoundError:
                continue
        return sorted(removed)

    # ------------------------------------------------------------------ publishing
    def _night_sources(self, date: str) -> dict[str, Any]:
        """What a night's published files are built from: slice generations and attempt files."""
        slices: dict[str, str] = {}
        ddir = self.root / DATA_DIR / f"date={date}"
        if ddir.is_dir():
            for rdir in sorted(ddir.glob("row=*")):
                for link in sorted(rdir.glob("sub_region=*")):
                    if link.is_symlink():
                        slices[f"{rdir.name[4:]}/{link.name[len('sub_region='):]}"] = os.readlink(link)
        attempts: list[str] = []
        adir = self.root / ATTEMPTS_DIR / f"date={date}"
        if adir.is_dir():
            attempts = sorted(str(p.relative_to(adir)) for p in adir.glob("row=*/sub_region=*/*.parquet"))
        return {"slices": slices, "attempts": attempts}

    def published_dir(self, date: dt.date | str) -> Path:
        """The ``published/date=<date>`` link of a night (may not exist)."""
        return self.root / PUBLISHED_DIR / f"date={_date_text(date)}"

    def publish_night(self, date: dt.date | str, force: bool = False, retries: int = 3, deep: bool = False) -> bool:
        """Rebuild a night's published files (what the views read) if its slices or attempts changed,
        or if they were changed behind the store's back.

        Concatenates every published slice's tables (with ``row`` and ``sub_region`` columns) and
        every attempt record into ``published/.night~<date>~<id>/``, writes its manifest (size, mtime,
        sha256 of each file: :mod:`pepperq.store.manifest`), then swaps the ``published/date=<date>``
        symlink: readers see the night before or after, never a mix. Views then read one file per
        table per night instead of one per sub-region, which keeps a season's queries fast.
        Concurrent publishers are safe (the last swap wins, and a stale one is rebuilt by the next
        call, since the night's sources differ).

        A night whose sources did not change is checked against its manifest (size and mtime, hashing
        a file whose mtime moved; every file's hash with ``deep``); a mismatch is logged as a warning
        naming the files, and the night is rebuilt from its slices. A ``published/date=<date>`` that is
        a real folder or a link elsewhere is not the store's: it is logged and removed.

        Returns:
            Whether the night was (re)built.
        """
        day = _date_text(date)
        self.init()
        link = self.published_dir(day)
        self._remove_foreign(link)
        for attempt in range(retries):
            sources = self._night_sources(day)
            if not force and _read_json(link / SOURCES_NAME) == sources:
                problems = self._manifest_problems(day, deep)
                if not problems:
                    return False
                log.warning("night %s: published files changed behind the store's back (%s); republishing the "
                            "night from its slices", day, "; ".join(problems))
            if not sources["slices"] and not sources["attempts"]:
                existed = link.is_symlink()
                if existed:
                    os.unlink(link)
                    self._cleanup_nights(day, keep=set())
                return existed
            try:
                self._build_night(day, sources, link)
                return True
            except FileNotFoundError:
                # A slice was rewritten twice while we read it (its generation is gone): read again.
                if attempt == retries - 1:
                    raise
        return False

    def _build_night(self, day: str, sources: dict[str, Any], link: Path) -> None:
        pub_root = self.root / PUBLISHED_DIR
        gen_name = f".night~{day}~{new_run_id()}"
        tmp = pub_root / (gen_name + ".tmp")
        tmp.mkdir(parents=True)
        try:
            parts: dict[str, list[pa.Table]] = {name: [] for name in PUBLISHED}
            ddir = self.root / DATA_DIR / f"date={day}"
            for key, target in sources["slices"].items():
                row, sub_region = key.split("/")
                gen_dir = ddir / f"row={row}" / target
                for name in SLICE_TABLES:
                    t = pq.read_table(gen_dir / f"{name}.parquet", schema=TABLES[name])
                    parts[name].append(_with_keys(t, row, sub_region))
            adir = self.root / ATTEMPTS_DIR / f"date={day}"
            for rel in sources["attempts"]:
                row_part, sr_part, _ = rel.split("/", 2)
                t = pq.read_table(adir / rel, schema=RUNS)
                parts["attempts"].append(_with_keys(t, row_part[4:], sr_part[len("sub_region="):]))
            for name, schema in PUBLISHED.items():
                table = pa.concat_tables(parts[name]) if parts[name] else schema.empty_table()
                pq.write_table(table.cast(schema).replace_schema_metadata(_file_metadata()),
                               tmp / f"{name}.parquet", compression="zstd")
                _fsync_path(tmp / f"{name}.parquet")
            (tmp / SOURCES_NAME).write_text(json.dumps(sources, indent=1, sort_keys=True), encoding="utf-8")
            write_manifest(tmp, NIGHT_FILES)
            os.replace(tmp, pub_root / gen_name)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        previous = os.readlink(link) if link.is_symlink() else None
        tmp_link = pub_root / f".lnk~{day}~{uuid.uuid4().hex[:8]}"
        os.symlink(gen_name, tmp_link)
        os.replace(tmp_link, link)
        _fsync_path(pub_root)
        self._cleanup_nights(day, keep={gen_name, previous})
        log.debug("night %s published: %d slice(s), %d attempt(s)", day, len(sources["slices"]),
                  len(sources["attempts"]))

    def _cleanup_nights(self, day: str, keep: set) -> None:
        now = time.time()
        for p in (self.root / PUBLISHED_DIR).glob(f".*~{day}~*"):
            if p.name in keep:
                continue
            try:
                if p.name.startswith(".night") and not p.name.endswith(".tmp"):
                    shutil.rmtree(p, ignore_errors=True)
                elif now - p.lstat().st_mtime > STALE_TMP_AGE_S:
                    p.unlink() if p.is_symlink() else shutil.rmtree(p, ignore_errors=True)
            except FileNotFoundError:
                continue

    def publish_all(self, force: bool = False, deep: bool = False) -> list[str]:
        """:meth:`publish_night` for every night with slices, attempts or published files; returns those rebuilt.

        Also rewrites the seed night's files if they are not empty, and removes ``published/date=<x>``
        entries whose ``<x>`` is not a date (both logged as warnings: the views would read them).
        """
        for name in self._undated_published():
            log.warning("published/%s: not a night (not a date), removed: the views would read it", name)
            _remove_entry(self.root / PUBLISHED_DIR / name)
        seed = self._seed_problems()
        if seed:
            log.warning("seed night changed behind the store's back (%s); rewritten", "; ".join(seed))
            self._write_seed(rewrite=True)
        return [d for d in self._days() if self.publish_night(d, force=force, deep=deep)]

    def _days(self) -> list[str]:
        """Every night (YYYY-MM-DD) with slices, attempts or a published entry, sorted; the seed excluded."""
        days: set[str] = set()
        for sub in (DATA_DIR, ATTEMPTS_DIR, PUBLISHED_DIR):
            base = self.root / sub
            if base.is_dir():
                days |= {p.name[5:] for p in base.glob("date=*") if _is_date(p.name[5:])}
        days.discard(SEED_DATE)
        return sorted(days)

    def _undated_published(self) -> list[str]:
        base = self.root / PUBLISHED_DIR
        return sorted(p.name for p in base.glob("date=*") if not _is_date(p.name[5:])) if base.is_dir() else []

    def _seed_problems(self) -> list[str]:
        shown = f"{PUBLISHED_DIR}/date={SEED_DATE}"
        return empty_file_problems(self.root / shown, shown, PUBLISHED)

    def _remove_foreign(self, link: Path) -> None:
        """Remove ``published/date=<date>`` if the store did not make it (a real folder, a link elsewhere)."""
        problem = self._foreign_problem(link)
        if problem:
            log.warning("%s; removed (the night is republished from its slices)", problem)
            _remove_entry(link)

    def _foreign_problem(self, link: Path) -> str | None:
        day = link.name[5:]
        if day == SEED_DATE:
            return None
        shown = f"{PUBLISHED_DIR}/{link.name}"
        if link.is_symlink():
            target = os.readlink(link)
            if "/" in target or not target.startswith(f".night~{day}~") or target.endswith(".tmp"):
                return f"{shown}: links to {target!r}, not to a night folder of the store"
            return None
        if link.exists():
            return f"{shown}: a real folder, not a night published by the store (a link to .night~{day}~<id>)"
        return None

    def _manifest_problems(self, day: str, deep: bool) -> list[str]:
        link = self.published_dir(day)
        if not link.is_symlink():
            return []
        folder = link.parent / os.readlink(link)  # resolved once: every file from the same generation
        return manifest_problems(folder, f"{PUBLISHED_DIR}/{link.name}", NIGHT_FILES, deep)

    def night_problems(self, date: dt.date | str, deep: bool = True) -> list[str]:
        """Everything wrong with one night's published copy; ``[]`` when it is what the slices give.

        Checked: ``published/date=<date>`` is the store's link; it exists exactly when the night has
        slices or attempts; its files match its manifest (every file's sha256, or size and mtime
        first unless ``deep``); it was built from the slices and attempts now in ``data/``.
        """
        day = _date_text(date)
        link = self.published_dir(day)
        shown = f"{PUBLISHED_DIR}/{link.name}"
        foreign = self._foreign_problem(link)
        if foreign:
            return [foreign]
        sources = self._night_sources(day)
        has_data = bool(sources["slices"] or sources["attempts"])
        if not link.is_symlink():
            return [f"{shown}: not published, though the night has slices or attempts"] if has_data else []
        if not has_data:
            return [f"{shown}: published, but the night has no slices or attempts any more"]
        problems = self._manifest_problems(day, deep)
        if not problems and _read_json(link / SOURCES_NAME) != sources:
            problems.append(f"{shown}: stale (built from other slices or attempts than data/ and attempts/ hold)")
        return problems

    def verify(self, repair: bool = True) -> VerifyReport:
        """Check every published night (every file's sha256 against its manifest, and against ``data/``),
        the empty seed night and the views' database; repair what is wrong unless ``repair`` is false.

        Repairs: a wrong night is republished from its slices, a ``published/date=<x>`` that is not a
        date is removed, the seed night's files are rewritten empty, a ``pepperq.duckdb`` that is not a
        DuckDB file is made again (:meth:`refresh_views`).

        Raises:
            StoreError: not a store, or a night is still wrong after it was republished.
        """
        if not (self.root / STORE_META).is_file():
            raise StoreError(f"{self.root}: not a pepperq store (no {STORE_META})")
        undated, seed, days = self._undated_published(), self._seed_problems(), self._days()
        found = {d: self.night_problems(d, deep=True) for d in days}
        database = self._database_problem()
        problems = [(f"{PUBLISHED_DIR}/{n}", "not a night (the name is not a date)") for n in undated]
        problems += [(f"seed night {SEED_DATE}", p) for p in seed]
        problems += [(f"night {d}", p) for d in days for p in found[d]]
        problems += [("database", f"{DB_NAME}: {database}")] if database else []
        repaired: list[str] = []
        if not repair:
            return VerifyReport(nights_checked=len(days), problems=problems, repaired=repaired)
        for name in undated:
            _remove_entry(self.root / PUBLISHED_DIR / name)
            repaired.append(f"{PUBLISHED_DIR}/{name}: removed")
        if seed:
            self._write_seed(rewrite=True)
            repaired.append(f"seed night {SEED_DATE}: rewritten empty")
        for day in [d for d in days if found[d]]:
            self.publish_night(day, force=True)
            left = self.night_problems(day, deep=True)
            if left:
                raise StoreError(f"night {day}: still wrong after republishing it: {'; '.join(left)}")
            repaired.append(f"night {day}: republished from its slices")
        if database:
            self.refresh_views()
            repaired.append(f"database: {DB_NAME} moved aside and made again")
        return VerifyReport(nights_checked=len(days), problems=problems, repaired=repaired)

    # ------------------------------------------------------------------ reads
    def slices(self, date: dt.date | str | None = None, row: str | None = None) -> list[SliceKey]:
        """The published slices, sorted, optionally for one date and/or row."""
        base = self.root / DATA_DIR
        if not base.is_dir():
            return []
        out = []
        dates = [f"date={_date_text(date)}"] if date is not None else sorted(p.name for p in base.iterdir())
        for dname in dates:
            ddir = base / dname
            if not ddir.is_dir() or dname == f"date={SEED_DATE}":
                continue
            rows = [f"row={validate_name(row, 'row')}"] if row is not None else sorted(p.name for p in ddir.iterdir())
            for rname in rows:
                rdir = ddir / rname
                if not rdir.is_dir():
                    continue
                for link in sorted(rdir.glob("sub_region=*")):
                    if link.is_symlink() and link.exists():
                        out.append(SliceKey(dname[5:], rname[4:], link.name[len("sub_region="):]))
        return out

    def read_slice(self, key: SliceKey, table: str) -> pa.Table:
        """One published slice's table (Parquet read through the symlink).

        Raises:
            FileNotFoundError: the slice is not published.
        """
        if table not in TABLES:
            raise ValueError(f"unknown table {table!r}; expected one of {sorted(TABLES)}")
        path = self.slice_dir(key) / f"{table}.parquet"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: slice {key} has no published {table}")
        return pq.read_table(path)

    def sql_files(self) -> list[Path]:
        files = sorted(self.sql_dir.glob("*.sql"))
        if not files:
            raise StoreError(f"{self.sql_dir}: no *.sql view definitions")
        return files

    def named_query(self, name: str) -> str:
        """The text of ``sql/queries/<name>.sql`` (parameterised; run it with :meth:`query`).

        Raises:
            StoreError: no such query file.
        """
        path = self.sql_dir / "queries" / f"{validate_name(name, 'query name')}.sql"
        if not path.is_file():
            raise StoreError(f"{path}: no such query")
        return path.read_text(encoding="utf-8")

    def refresh_views(self, retries: int = 20, delay_s: float = 0.25) -> list[str]:
        """Publish changed nights, then (re)create the SQL views from ``sql/*.sql``; returns the view names.

        Also copies the SQL applied into ``<root>/sql/`` so the store is self-describing. A
        ``pepperq.duckdb`` that is not a DuckDB database any more (overwritten) holds nothing but
        views: it is moved aside to ``pepperq.duckdb.broken-<id>`` (logged) and made again.

        Raises:
            StoreError: the database stays locked by another process, or a view fails to bind.
        """
        self.init()
        self.publish_all()
        files = self.sql_files()
        problem = self._database_problem()
        if problem:
            broken = self.db_path.with_name(f"{DB_NAME}.broken-{new_run_id()}")
            os.replace(self.db_path, broken)
            log.warning("%s: %s; moved to %s and made again from sql/", self.db_path, problem, broken.name)
        con = _connect_with_retry(self.db_path, read_only=False, retries=retries, delay_s=delay_s)
        try:
            con.execute("SET file_search_path = ?", [str(self.root)])
            for f in files:
                try:
                    con.execute(f.read_text(encoding="utf-8"))
                except duckdb.Error as exc:
                    raise StoreError(f"{f}: view definition failed: {exc}") from None
            views = [r[0] for r in con.execute(
                "SELECT view_name FROM duckdb_views() WHERE NOT internal ORDER BY view_name").fetchall()]
            con.execute("CHECKPOINT")
        finally:
            con.close()
        sql_copy = self.root / "sql"
        sql_copy.mkdir(exist_ok=True)
        for f in files:
            _atomic_write_text(sql_copy / f.name, f.read_text(encoding="utf-8"))
        log.info("store %s: %d views refreshed", self.root, len(views))
        return views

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

    def connect(
        self, retries: int = 20, delay_s: float = 0.25, snapshot: bool = False, allow_files: bool = True
    ) -> duckdb.DuckDBPyConnection:
        """A read-only DuckDB connection with the views, paths resolved against the store root.

        Uses ``pepperq.duckdb`` (opened read-only) when it exists, else (and always when ``snapshot``)
        an in-memory database with the views of ``sql/`` (the store is never written by a reader).

        Args:
            retries, delay_s: how long to wait while a writer holds the database file.
            snapshot: pin every night as published now, for a reader that runs several queries (a
                report): views over the resolved ``.night~`` folders replace the table views (and
                so feed the summary views), so a night re-published meanwhile does not mix into later
                queries. A pinned night stays readable through one more re-publish (the previous
                generation is kept until the next).
            allow_files: ``False`` returns :meth:`sandboxed`: pinned views, and DuckDB's sandbox limits
                the connection to the store's published files (see :mod:`pepperq.store.sandbox`).
        """
        if not allow_files:
            return self.sandboxed(allow_files=False)
        if self.db_path.is_file() and not snapshot:
            con = _connect_with_retry(self.db_path, read_only=True, retries=retries, delay_s=delay_s)
            con.execute("SET file_search_path = ?", [str(self.root)])
        else:
            con = self._memory_views()
            self._pin_published(con)
        con.execute("SET lock_configuration = true")
        return con

    def sandboxed(self, allow_files: bool = False) -> duckdb.DuckDBPyConnection:
        """An in-memory connection for SQL typed by a user, locked in DuckDB's sandbox.

        The views are pinned to the nights published now (as ``connect(snapshot=True)``), then
        :func:`pepperq.store.sandbox.lock_down` switches extension autoload/autoinstall, Python
        replacement scans and spilling off and locks the configuration; without ``allow_files`` the
        only files it may open are the published ones (``read_csv('/etc/passwd')``, ``glob``, the
        database file, ``data/`` and any write elsewhere are refused). The views read them through
        absolute paths, since DuckDB checks a relative path before ``file_search_path`` resolves it.

        Args:
            allow_files: let the connection read any local file (it still writes none only because
                :meth:`query` runs read-only statements alone).
        """
        con = self._memory_views()
        try:
            readable = self._pin_published(con)
            lock_down(con, None if allow_files else readable)
        except BaseException:
            con.close()
            raise
        return con

    def _memory_views(self) -> duckdb.DuckDBPyConnection:
        # A pinned reader builds its own in-memory views, so the pinned table views replace the
        # plain ones (a TEMP view over the read-only file would list every table twice in SHOW TABLES).
        if not (self.root / PUBLISHED_DIR).is_dir():
            raise StoreError(f"{self.root}: not a pepperq store (no {PUBLISHED_DIR}/ folder); run a night first")
        con = duckdb.connect(":memory:")
        con.execute("SET file_search_path = ?", [str(self.root)])
        for f in self.sql_files():
            con.execute(f.read_text(encoding="utf-8"))
        return con

    def _pin_published(self, con: duckdb.DuckDBPyConnection) -> list[str]:
        """Replace the table views of an in-memory connection with views over the night generations published now.

        Returns:
            The absolute paths of the files the views read, and of their ``published/date=<date>/`` names.
        """
        pub = Path(os.path.abspath(self.root)) / PUBLISHED_DIR  # absolute, no "..": see sandboxed()
        links = sorted(pub.glob("date=*"))
        folders = [pub / os.readlink(p) if p.is_symlink() else p for p in links]
        if not folders:
            return []  # nothing published (the plain views then fail as they would anyway)
        # The night is the date in the file's folder name (.night~<date>~<id> or the seed's date=<date>).
        date = r"regexp_extract(filename, '(\d{4}-\d{2}-\d{2})[^/]*/[^/]+$', 1)::DATE"
        for name in PUBLISHED:
            files = ", ".join("'" + str(f / f"{name}.parquet").replace("'", "''") + "'" for f in folders)
            con.execute(f"CREATE OR REPLACE VIEW {name} AS SELECT {date} AS date, * EXCLUDE (filename) "
                        f"FROM read_parquet([{files}], filename = true)")
        return sorted({str(d / f"{name}.parquet") for d in links + folders for name in PUBLISHED})

    def query(self, sql: str, params: Sequence[Any] | dict | None = None, allow_files: bool = True,
              timeout_s: float | None = None) -> pa.Table:
        """Run one read-only query (SELECT / WITH / DESCRIBE / SHOW / EXPLAIN); returns a pyarrow Table.

        See :meth:`run_query` (this is it without a row cap).
        """
        return self.run_query(sql, params, allow_files=allow_files, timeout_s=timeout_s).table

    def run_query(self, sql: str, params: Sequence[Any] | dict | None = None, *, allow_files: bool = True,
                  timeout_s: float | None = None, max_rows: int | None = None) -> QueryResult:
        """Run one read-only query on a :meth:`sandboxed` connection, under a time limit and a row cap.

        DuckDB's parser must show the SQL to be one read-only query, else it does not run (see
        :func:`pepperq.store.sandbox.read_only_statement`); the sandbox is the second layer.

        Args:
            sql: one SQL statement; values should be bound with ``?`` or ``$name`` parameters.
            params: the bound values.
            allow_files: ``False`` lets the query read only the store's published files; use it for
                SQL typed by a user (``pepperq sql``). ``True`` lets it read any local file, never write.
            timeout_s: interrupt the query after this many seconds (``None``: no limit).
            max_rows: fetch at most this many rows (``None``: all); the result says whether it was cut.

        Raises:
            QueryRefused: the SQL is not a single read-only query.
            QueryTimeout: it ran longer than ``timeout_s``.
            FileAccessError: with ``allow_files=False``, the query reads a file outside the published files.
            StoreError: the query fails.
        """
        con = self.sandboxed(allow_files=allow_files)
        try:
            text = read_only_statement(con, sql)
            try:
                table, truncated = run_limited(con, text, params, timeout_s, max_rows)
            except duckdb.PermissionException as exc:
                if allow_files:
                    raise StoreError(f"query failed: {exc}") from None
                raise FileAccessError(
                    f"query refused: it opens a file other than the store's published files under "
                    f"{os.path.abspath(self.root / PUBLISHED_DIR)}, and file access is limited to them: {exc}"
                ) from None
            except duckdb.Error as exc:
                raise StoreError(f"query failed: {exc}") from None
            return QueryResult(table, truncated)
        finally:
            con.close()

    def night_record_dir(self, date: dt.date | str) -> Path:
        return self.root / "nights" / _date_text(date)


def _connect_with_retry(path: Path, read_only: bool, retries: int, delay_s: float) -> duckdb.DuckDBPyConnection:
    """Open the DuckDB file, waiting while another process holds its write lock."""
    last: Exception | None = None
    for _ in range(max(1, retries)):
        try:
            return duckdb.connect(str(path), read_only=read_only)
        except duckdb.IOException as exc:
            if "lock" not in str(exc).lower():
                raise StoreError(f"{path}: cannot open the store database: {exc}") from None
            last = exc
            time.sleep(delay_s)
    raise StoreError(f"{path}: the store database stays locked by another process: {last}")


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


def iter_tables(store: TrackStore, keys: Iterable[SliceKey], table: str) -> Iterable[pa.Table]:
    """Each published slice's ``table``, in order (for tests and exports)."""
    for k in keys:
        yield store.read_slice(k, table)
