"""Read-only SQL typed by a user: DuckDB's parser decides what may run, DuckDB's sandbox what it may touch.

Layer 1, the statement check (:func:`read_only_statement`). DuckDB's parser (``extract_statements``)
must find exactly one statement, and it must be a query (``StatementType.SELECT``: in DuckDB 1.5 that
includes WITH, FROM-first, VALUES, DESCRIBE, SHOW, SUMMARIZE and the PRAGMAs that expand to a query,
such as ``PRAGMA show_tables``) or ``EXPLAIN`` of one. ``EXPLAIN`` is the trap: the parser reports
``EXPLAIN ANALYZE COPY ... TO ...`` as ``StatementType.EXPLAIN``, and ANALYZE executes what it wraps. So
an EXPLAIN runs only when the text after its first token (DuckDB's tokenizer) parses on its own as one
query; ``EXPLAIN ANALYZE ...``, ``EXPLAIN (ANALYZE) ...`` and ``EXPLAIN COPY ...`` do not, and are
refused. The query's syntax tree (``json_serialize_sql``) is then walked: every table function in it
must be one of :data:`READ_TABLE_FUNCTIONS` or a table macro of the store's own SQL, because a few of
DuckDB's table functions act rather than read (measured with 1.5.6: ``enable_profiling(save_location=...)``
and ``enable_logging(storage='file', ...)`` write files even with the configuration locked, and
``query('...')`` runs SQL the outer parse never sees). A query DuckDB cannot serialise is refused: what
cannot be shown to be read-only does not run. What runs is the parser's own text of the checked statement.

Layer 2, the sandbox (:func:`lock_down`), defence in depth should layer 1 have a hole:
``enable_external_access = false`` with ``allowed_paths`` = exactly the store's published files (not
the store root: ``pepperq.duckdb``, ``data/`` and any new file are refused), no extension autoload or
autoinstall, no Python replacement scans, no spilling to a temp directory, and
``lock_configuration = true`` so no statement can undo it. Its measured limit (DuckDB 1.5.6): an allowed
path is writable too, so ``COPY ... TO '<a published file>' (USE_TMP_FILE false)`` would overwrite it
(a plain ``COPY`` is refused, as its ``tmp_`` file is not allowed); the per-night manifest of the
published files detects such a change (``pepperq store verify``, and every view refresh). With
``--allow-files`` the sandbox cannot limit files (the query may read any), so layer 1 alone stops writes.

:func:`run_limited` runs the checked statement under a time limit (``connection.interrupt()`` from a
timer thread) and streams the result, fetching at most ``max_rows + 1`` rows.
"""

from __future__ import annotations

import json
import threading
from typing import Any, Iterator, Sequence

import duckdb
import pyarrow as pa

from pepperq.store.errors import QueryRefused, QueryTimeout

__all__ = ["READ_TABLE_FUNCTIONS", "read_only_statement", "store_table_macros", "lock_down", "run_limited"]

#: Table functions that only read (files, the catalog, generated rows). Anything else in a query is refused.
READ_TABLE_FUNCTIONS = frozenset({
    "read_parquet", "parquet_scan", "parquet_metadata", "parquet_schema", "parquet_file_metadata",
    "parquet_kv_metadata", "parquet_full_metadata", "parquet_bloom_probe",
    "read_csv", "read_csv_auto", "sniff_csv", "read_json", "read_json_auto", "read_json_objects",
    "read_json_objects_auto", "read_ndjson", "read_ndjson_auto", "read_ndjson_objects",
    "read_ndjson_objects_auto", "read_text", "read_blob", "glob",
    "range", "generate_series", "unnest", "repeat", "repeat_row", "json_each", "json_tree", "summary",
    "duckdb_columns", "duckdb_constraints", "duckdb_databases", "duckdb_dependencies", "duckdb_extensions",
    "duckdb_functions", "duckdb_indexes", "duckdb_keywords", "duckdb_memory", "duckdb_optimizers",
    "duckdb_schemas", "duckdb_sequences", "duckdb_settings", "duckdb_tables", "duckdb_types", "duckdb_views",
    "duckdb_temporary_files", "duckdb_variables",
    "pragma_table_info", "pragma_show", "pragma_version", "pragma_platform", "pragma_database_size",
    "pragma_storage_info", "pragma_metadata_info", "pragma_collations",
    "test_all_types", "icu_calendar_names", "pg_timezone_names",
})

_ALLOWED = ("only read-only queries are allowed (one SELECT / WITH / FROM / VALUES / DESCRIBE / SHOW / SUMMARIZE, "
            "or EXPLAIN of one; not EXPLAIN ANALYZE, which runs the statement)")


def read_only_statement(con: duckdb.DuckDBPyConnection, sql: str) -> str:
    """The statement to run for ``sql``, if DuckDB's parser shows it to be one read-only query.

    Args:
        con: the connection the query will run on (used here only to parse, and to list the table
            macros the store's SQL defined on it, which the query may call besides :data:`READ_TABLE_FUNCTIONS`).
        sql: the user's SQL.

    Returns:
        The parser's text of the one statement (``EXPLAIN`` + the checked query for an EXPLAIN).

    Raises:
        QueryRefused: it does not parse, is not one statement, not a query, or calls a table function
            that is not known to only read.
    """
    statement = _one_statement(con, sql, "SQL")
    if statement.type == duckdb.StatementType.SELECT:
        query, text = statement, statement.query
    elif statement.type == duckdb.StatementType.EXPLAIN:
        query = _explained_query(con, statement.query)
        text = "EXPLAIN " + query.query
    else:
        raise QueryRefused(f"{_ALLOWED}; got a {statement.type.name} statement")
    refused = set(_table_functions(_syntax_tree(con, query.query))) - READ_TABLE_FUNCTIONS
    if refused:
        refused -= store_table_macros(con)  # listing functions costs ~40 ms: only when needed
    if refused:
        raise QueryRefused(f"table function(s) {sorted(refused)} are not allowed in a read-only query (they may act, "
                           "not only read); allowed: the store's views and macros, read_parquet, read_csv, read_json, "
                           "glob, range, unnest, the duckdb_* and pragma_* catalog functions and a few more "
                           "(pepperq.store.sandbox.READ_TABLE_FUNCTIONS)")
    return text


def _one_statement(con: duckdb.DuckDBPyConnection, sql: str, what: str) -> Any:
    try:
        statements = con.extract_statements(sql)
    except duckdb.Error as exc:
        raise QueryRefused(f"{what} does not parse: {exc}") from None
    if len(statements) != 1:
        raise QueryRefused(f"expected exactly one SQL statement, got {len(statements)}")
    return statements[0]


def _explained_query(con: duckdb.DuckDBPyConnection, text: str) -> Any:
    """The query an ``EXPLAIN`` statement shows, if what follows ``EXPLAIN`` parses as exactly one query."""
    tokens = duckdb.tokenize(text)
    first = tokens[0][0] if tokens else 0
    if len(tokens) < 2 or text[first:first + 7].upper() != "EXPLAIN":
        raise QueryRefused(f"{_ALLOWED}; cannot tell what this EXPLAIN shows")
    inner = text[tokens[1][0]:]
    try:
        statements = con.extract_statements(inner)
    except duckdb.Error:
        statements = []
    if len(statements) != 1 or statements[0].type != duckdb.StatementType.SELECT:
        raise QueryRefused(f"{_ALLOWED}; EXPLAIN is followed by {inner[:60]!r}, not by one query "
                           "(EXPLAIN ANALYZE and EXPLAIN options are refused)")
    return statements[0]


def _syntax_tree(con: duckdb.DuckDBPyConnection, query: str) -> dict:
    doc = json.loads(con.execute("SELECT json_serialize_sql(?)", [query]).fetchone()[0])
    if doc.get("error"):
        raise QueryRefused(f"cannot show the query is read-only (DuckDB cannot serialise it: "
                           f"{doc.get('error_message')})")
    return doc


def _table_functions(node: Any) -> Iterator[str]:
    """Every table function called anywhere in a ``json_serialize_sql`` tree (subqueries and CTEs included)."""
    if isinstance(node, dict):
        if node.get("type") == "TABLE_FUNCTION":
            function = node.get("function") or {}
            yield str(function.get("function_name", "<unnamed table function>")).lower()
        for value in node.values():
            yield from _table_functions(value)
    elif isinstance(node, list):
        for value in node:
            yield from _table_functions(value)


def store_table_macros(con: duckdb.DuckDBPyConnection) -> frozenset[str]:
    """The table macros defined on ``con`` by the store's own SQL (a user query cannot define any)."""
    rows = con.execute("SELECT DISTINCT lower(function_name) FROM duckdb_functions() "
                       "WHERE function_type = 'table_macro' AND NOT internal").fetchall()
    return frozenset(r[0] for r in rows)


def lock_down(con: duckdb.DuckDBPyConnection, readable_paths: Sequence[str] | None) -> None:
    """Switch DuckDB's sandbox on for ``con`` and lock its configuration.

    Args:
        con: a connection whose views are already created.
        readable_paths: the only files the connection may open (absolute paths), or ``None`` to leave
            local files readable (``--allow-files``; then only the statement check stops writes).
    """
    con.execute("SET autoload_known_extensions = false")
    con.execute("SET autoinstall_known_extensions = false")
    con.execute("SET python_enable_replacements = false")
    con.execute("SET temp_directory = ''")  # no spill files: a query writes nothing, not even there
    if readable_paths is not None:
        con.execute("SET allowed_paths = ?", [list(readable_paths)])
        con.execute("SET enable_external_access = false")
    con.execute("SET lock_configuration = true")


def run_limited(con: duckdb.DuckDBPyConnection, text: str, params: Sequence[Any] | dict | None,
                timeout_s: float | None, max_rows: int | None) -> tuple[pa.Table, bool]:
    """Run ``text`` with a time limit and fetch at most ``max_rows`` rows of its result.

    Args:
        con: the connection (interrupted from a timer thread when time is up).
        text: the statement; params: its bound values.
        timeout_s: seconds before the query is interrupted (``None``: no limit).
        max_rows: rows to return (``None``: all); the result is streamed, so a huge one is never held whole.

    Returns:
        ``(table, truncated)``: ``truncated`` is true when the result had more than ``max_rows`` rows.

    Raises:
        QueryTimeout: the query ran longer than ``timeout_s``.
    """
    timer = threading.Timer(timeout_s, con.interrupt) if timeout_s else None
    if timer is not None:
        timer.daemon = True
        timer.start()
    try:
        con.execute(text, params) if params is not None else con.execute(text)
        return _fetch(con, max_rows)
    except duckdb.InterruptException:
        raise QueryTimeout(f"query interrupted after {timeout_s:g} s (the time limit, --timeout)") from None
    finally:
        if timer is not None:
            timer.cancel()


def _fetch(con: duckdb.DuckDBPyConnection, max_rows: int | None) -> tuple[pa.Table, bool]:
    if max_rows is None:
        return con.to_arrow_table(), False
    reader = con.to_arrow_reader(max(1, min(max_rows + 1, 8192)))
    batches, n = [], 0
    for batch in reader:
        batches.append(batch)
        n += batch.num_rows
        if n > max_rows:
            break
    table = pa.Table.from_batches(batches, schema=reader.schema)
    return table.slice(0, max_rows), n > max_rows
