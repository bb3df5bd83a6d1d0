"""Reading the store: its slices, the SQL views, and read-only queries in DuckDB's sandbox.

See :mod:`pepperq.store.track_store` for what the views read (the published nights) and
:mod:`pepperq.store.sandbox` for how a query typed by a user is kept read-only.
"""

from __future__ import annotations

import datetime as dt
import logging
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import duckdb
import pyarrow as pa
import pyarrow.parquet as pq

from pepperq.store.errors import FileAccessError, StoreError
from pepperq.store.layout import DATA_DIR, DB_NAME, PUBLISHED_DIR, SEED_DATE, SliceKey, _atomic_write_text, _date_text, new_run_id
from pepperq.store.publish import NightPublisher
from pepperq.store.sandbox import lock_down, read_only_statement, run_limited
from pepperq.store.schema import PUBLISHED, TABLES
from pepperq.types import validate_name

#: The store's one logger: its warnings (a night changed behind its back, ...) are filtered by this name.
log = logging.getLogger("pepperq.store.track_store")


@dataclass(frozen=True)
class QueryResult:
    """A query's result as fetched: at most ``max_rows`` rows, and whether the result had more."""

    table: pa.Table
    truncated: bool


class StoreQueries(NightPublisher):
    """The read side: published slices, the views (made after publishing every changed night), and queries."""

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

        The views written into ``pepperq.duckdb`` read the published files through absolute paths
        (:func:`rooted_sql`), so any DuckDB client opens the database from any folder; a store moved
        or copied elsewhere is pointed at its new folder by the next refresh or by :meth:`rehome`.
        Also copies the SQL applied into ``<root>/sql/`` (as written, with relative paths) so the store
        is self-describing. A ``pepperq.duckdb`` that is not a DuckDB database any more (overwritten)
        holds nothing but views: it is moved aside to ``pepperq.duckdb.broken-<id>`` (logged) and made again.

        Raises:
            StoreError: the database stays locked by another process, or a view fails to bind.
        """
        self.init()
        self.publish_all()
        return self.rehome(retries=retries, delay_s=delay_s)

    def rehome(self, retries: int = 20, delay_s: float = 0.25) -> list[str]:
        """(Re)create the views of ``pepperq.duckdb`` over this folder's published files; returns the view names.

        :meth:`refresh_views` without publishing: after a store was moved or copied (``mv``, ``rsync``,
        a backup restored elsewhere) its database's views still name the old folder (a copy would even
        read the original's files); this points them here. Changes nothing but the database and
        ``<root>/sql/``.

        Raises:
            StoreError: not a store, the database stays locked by another process, or a view fails to bind.
        """
        if not (self.root / PUBLISHED_DIR).is_dir():
            raise StoreError(f"{self.root}: not a pepperq store (no {PUBLISHED_DIR}/ folder); run a night first")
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
                    con.execute(rooted_sql(f.read_text(encoding="utf-8"), self.root))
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

    def database_root(self) -> Path | None:
        """The folder whose published files ``pepperq.duckdb``'s views read (``None``: no database, or
        views with relative paths, as a store refreshed before pepperq wrote absolute ones)."""
        if not self.db_path.is_file() or self._database_problem():
            return None
        con = _connect_with_retry(self.db_path, read_only=True, retries=20, delay_s=0.25)
        try:
            return _views_root(con)
        finally:
            con.close()

    def connect(
        self, retries: int = 20, delay_s: float = 0.25, snapshot: bool = False, allow_files: bool = True,
        nights: tuple[dt.date | str, dt.date | str] | None = None,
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
            nights: with ``snapshot``, pin only the nights from ``nights[0]`` to ``nights[1]`` (inclusive):
                a reader whose every query is limited to that window (a report's history) then opens
                those nights' files only, not the season's.
        """
        if not allow_files:
            return self.sandboxed(allow_files=False)
        if self.db_path.is_file() and not snapshot:
            con = _connect_with_retry(self.db_path, read_only=True, retries=retries, delay_s=delay_s)
            con.execute("SET file_search_path = ?", [str(self.root)])
            elsewhere = _views_root(con)
            if elsewhere is not None and elsewhere != Path(os.path.abspath(self.root)):
                con.close()  # a moved or copied store: its database reads the old folder's files
                log.warning("%s: its views read %s, not this store (moved or copied?); reading this store's files "
                            "instead. `pepperq store rehome --store %s` points the database here", self.db_path,
                            elsewhere / PUBLISHED_DIR, self.root)
                con = self._memory_views()
        else:
            con = self._memory_views()
            self._pin_published(con, nights if snapshot else None)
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

    def _pin_published(self, con: duckdb.DuckDBPyConnection,
                       nights: tuple[dt.date | str, dt.date | str] | None = None) -> list[str]:
        """Replace the table views of an in-memory connection with views over the night generations published now.

        ``nights`` (first, last): only those nights, and the empty seed night that keeps the views bound.

        Returns:
            The absolute paths of the files the views read, and of their ``published/date=<date>/`` names.
        """
        pub = Path(os.path.abspath(self.root)) / PUBLISHED_DIR  # absolute, no "..": see sandboxed()
        links = sorted(pub.glob("date=*"))
        if nights is not None:
            first, last = (_date_text(d) for d in nights)
            links = [p for p in links if p.name[5:] == SEED_DATE or first <= p.name[5:] <= last]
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


#: A path in the view SQL relative to the store root: a quoted string literal starting ``published/``.
_RELATIVE_PATH = re.compile(r"'(" + PUBLISHED_DIR + r"/[^']*)'")
#: Characters DuckDB's file globbing gives a meaning to: a store path holding one cannot be named in a view.
_GLOB_CHARACTERS = frozenset("*?[]{}")


def rooted_sql(sql: str, root: Path) -> str:
    """``sql`` with every ``'published/...'`` path literal made absolute under ``root``.

    DuckDB keeps no setting in a database file (``file_search_path`` included, checked with 1.5.6), so
    views over relative paths only work from the store folder; with absolute paths any client opens
    ``pepperq.duckdb`` from anywhere. ``sql/`` keeps the relative form, runnable from the store folder.
    A store path holding a character DuckDB reads as a file pattern (``*?[]{}``) keeps the relative
    paths (logged): such a path cannot be named in a pattern.
    """
    prefix = os.path.abspath(root)
    if set(prefix) & _GLOB_CHARACTERS:
        log.warning("%s: the store's path holds one of %s, which DuckDB reads as a file pattern: pepperq.duckdb's "
                    "views keep relative paths (open it from the store folder)", prefix, "".join(sorted(_GLOB_CHARACTERS)))
        return sql
    quoted = prefix.replace("'", "''")
    return _RELATIVE_PATH.sub(lambda m: f"'{quoted}/{m.group(1)}'", sql)


def _views_root(con: duckdb.DuckDBPyConnection) -> Path | None:
    """The store folder the ``counts`` view of ``con``'s database reads (``None``: relative paths, or no view)."""
    row = con.execute("SELECT sql FROM duckdb_views() WHERE view_name = 'counts' AND NOT internal").fetchone()
    found = re.search(r"'((?:[^']|'')*)/" + PUBLISHED_DIR + r"/date=\*/counts\.parquet'", row[0]) if row else None
    return Path(found.group(1).replace("''", "'")) if found else None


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
