"""The track store: Parquet files (the source of truth) plus a DuckDB file of SQL views over them.

Layout under the store root (hive-partitioned by date and row)::

    store.json                                   {"schema_version": 1, ...}
    pepperq.duckdb                               views from sql/*.sql (absolute paths to published/)
    sql/*.sql                                    copies of the view SQL last applied
    data/date=YYYY-MM-DD/row=<row>/              the source of truth, one slice per sub-region
        sub_region=<sr>  -> .gen~<sr>~<run_id>   symlink: the committed slice
        .gen~<sr>~<run_id>/                      one committed generation of the slice
            detections.parquet tracks.parquet counts.parquet runs.parquet
        .tmp~<sr>~<run_id>/                      a slice being written (invisible to readers)
    attempts/date=YYYY-MM-DD/row=<row>/sub_region=<sr>/<run_id>.parquet
                                                 every processing attempt, ok or failed
    published/date=YYYY-MM-DD -> .night~<date>~<id>   symlink: the night as the views read it
        .night~<date>~<id>/{detections,tracks,counts,runs,attempts,hand_counts}.parquet + sources.json
                                                 + manifest.json (size, mtime, sha256 of each file)
    published/date=1970-01-01/                   zero-row files so the views bind on an empty store
    locks/date=YYYY-MM-DD.lock                   held (flock) by the nightly run writing that night
    hand_counts/date=YYYY-MM-DD/<import id>.parquet   counts made by hand (pepperq hand-counts import);
                                                 published with the night (pepperq.store.hand_counts_files)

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

The views' SQL (``sql/``) uses paths relative to the store root; the views written into
``pepperq.duckdb`` read the same files through absolute paths (DuckDB keeps no ``file_search_path`` in a
database file), so any DuckDB client opens it from any folder (``duckdb -readonly store/pepperq.duckdb``).
A moved or copied store still names its old folder until the next refresh or :meth:`TrackStore.rehome`
(``pepperq store rehome``); meanwhile :meth:`TrackStore.connect` notices and reads its own files. :meth:`TrackStore.query` (and
``pepperq sql``) runs on an in-memory connection whose views are pinned to the published night
folders, locked in DuckDB's sandbox, and runs a statement only once DuckDB's parser shows it to be one
read-only query (:mod:`pepperq.store.sandbox`).

Code: :class:`TrackStore` is layered, one concern a module: :mod:`pepperq.store.layout` (names, paths,
``store.json``, the seed night), :mod:`pepperq.store.publish` (building, swapping in and checking the
published nights), :mod:`pepperq.store.queries` (slices, views, sandboxed queries); this module holds the
writes (:class:`SliceWriter`, attempts, deletes), the night lock and :meth:`TrackStore.verify`.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import logging
import os
import shutil
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import pyarrow as pa
import pyarrow.parquet as pq

from pepperq.store.errors import FileAccessError, QueryRefused, QueryTimeout, StoreError
from pepperq.store.layout import (
    ATTEMPTS_DIR, DATA_DIR, DB_NAME, LOCKS_DIR, PUBLISHED_DIR, SEED_DATE, STALE_TMP_AGE_S,
    STORE_META, SliceKey, _conform, _date_text, _file_metadata, _fsync_path, _remove_entry,
    default_sql_dir, host_name, new_run_id,
)
from pepperq.store.hand_counts_files import hand_counts_dir
from pepperq.store.locking import flock_within
from pepperq.store.queries import QueryResult, StoreQueries
from pepperq.store.schema import RUNS, SLICE_TABLES, TABLES
from pepperq.types import validate_name

__all__ = [
    "FileAccessError", "QueryRefused", "QueryResult", "QueryTimeout", "StoreError", "TrackStore", "SliceWriter",
    "SliceKey", "VerifyReport", "new_run_id", "default_sql_dir", "host_name",
    "ATTEMPTS_DIR", "DATA_DIR", "DB_NAME", "LOCKS_DIR", "PUBLISHED_DIR", "SEED_DATE", "STORE_META",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class VerifyReport:
    """What :meth:`TrackStore.verify` found: ``(where, what is wrong)`` pairs, and what it repaired (one line each)."""

    nights_checked: int
    problems: list[tuple[str, str]]
    repaired: list[str]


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


class TrackStore(StoreQueries):
    """A folder of Parquet tables plus a DuckDB file of views, written per (date, row, sub-region).

    The class is built in layers, one concern a module: :class:`~pepperq.store.layout.StoreLayout` (paths,
    metadata, the seed night), :class:`~pepperq.store.publish.NightPublisher` (the published nights),
    :class:`~pepperq.store.queries.StoreQueries` (views and queries); this module adds the writes, the
    night lock and :meth:`verify`.

    Args:
        root: the store folder (created on first write).
        sql_dir: folder of ``*.sql`` view definitions (default: :func:`default_sql_dir`).

    Raises:
        StoreError: the folder holds a store of another schema version.
    """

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
            if not flock_within(fd, wait_s, poll_s):
                holder = os.pread(fd, 512, 0).decode("utf-8", "replace").strip() or "another process"
                raise StoreError(f"{path}: night {day} is being processed by {holder}; "
                                 "wait for it to finish (or stop it) and run again")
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
        found += list(hand_counts_dir(self.root, day).glob(".*.tmp"))  # a killed hand-counts import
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

    # ------------------------------------------------------------------ checks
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
