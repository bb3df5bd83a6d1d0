"""``pepperq sql``: read-only SQL over the track store (argument, file or stdin), printed as a table, markdown,
CSV or JSON; ``pepperq store verify`` and ``rehome``.

The query runs only if DuckDB's parser shows it to be one read-only query, on an in-memory
connection locked in DuckDB's sandbox (:mod:`pepperq.store.sandbox`). It may read only the store's
published files unless ``--allow-files`` is given: DuckDB's table functions (``read_csv('/etc/passwd')``,
``glob``, ...) would otherwise read any local file the user running it can read. It never writes.
It is interrupted after ``--timeout`` seconds, and at most ``--max-rows`` rows are fetched and printed.

``pepperq store verify`` checks every published night against its manifest (:meth:`TrackStore.verify`);
``pepperq store rehome`` points a moved or copied store's database at its folder (:meth:`TrackStore.rehome`).
"""

from __future__ import annotations

import argparse
import csv
import datetime as dt
import decimal
import io
import json
import sys
from pathlib import Path
from typing import Any, TextIO

import pyarrow as pa

from pepperq.store.track_store import FileAccessError, StoreError, TrackStore

__all__ = ["register", "format_table", "format_markdown", "quality_columns", "render", "sql_text"]

#: Cells wider than this are cut in the text table (CSV and JSON are never cut).
MAX_CELL = 60
#: Default --max-rows: rows printed in table format, and in CSV / JSON (an export).
DEFAULT_MAX_ROWS = {"table": 200, "markdown": 200, "csv": 1_000_000, "json": 1_000_000}
#: ``--format`` choices.
FORMATS = ("table", "markdown", "csv", "json")
#: Default --timeout, seconds.
DEFAULT_TIMEOUT_S = 60.0
#: Largest --timeout, seconds (a day).
MAX_TIMEOUT_S = 86400.0


def register(subparsers: argparse._SubParsersAction) -> None:
    _register_sql(subparsers)
    _register_store(subparsers)


def _register_store(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("store", help="check the track store, or point its database at a new folder",
                              description="Check the track store, or point its database at the folder it was moved to.")
    sub = p.add_subparsers(dest="store_command", metavar="COMMAND", required=True)
    v = sub.add_parser(
        "verify",
        help="check every published night against its manifest and its slices; republish the wrong ones",
        description=(
            "Hash every published file and compare it with the night's manifest (size, sha256), check each "
            "night was built from the slices now in data/, and republish every night found wrong from its "
            "slices (unless --check-only). Exit 0: everything matched; 1: problems found (each listed; "
            "repaired unless --check-only, so a second run exits 0); 2: not a store, or a repair failed."
        ),
    )
    v.add_argument("--store", default="store", help="track store folder (default: ./store)")
    v.add_argument("--check-only", action="store_true", help="report problems, change nothing")
    v.set_defaults(func=_verify)
    h = sub.add_parser(
        "rehome",
        help="point pepperq.duckdb's views at the store's folder (after moving or copying the store)",
        description=(
            "pepperq.duckdb's views read the published files through absolute paths, so any DuckDB client can "
            "open it from any folder. A store moved or copied elsewhere still names its old folder (a copy would "
            "read the original's files) until its next refresh (a night run) or this command, which rewrites "
            "the views over the store's own folder and changes nothing else. Exit 0: done; 2: not a store, or "
            "the database is locked by a writer."
        ),
    )
    h.add_argument("--store", default="store", help="track store folder (default: ./store)")
    h.set_defaults(func=_rehome)


def _verify(args: argparse.Namespace) -> int:
    try:
        report = TrackStore(args.store).verify(repair=not args.check_only)
    except StoreError as exc:
        print(f"pepperq store verify: error: {exc}", file=sys.stderr)
        return 2
    for where, problem in report.problems:
        print(f"{where}: {problem}")
    for line in report.repaired:
        print(line)
    nights = f"{report.nights_checked} night{'s' if report.nights_checked != 1 else ''}"
    if not report.problems:
        print(f"store {args.store}: {nights} checked, every published file matches its manifest and the slices")
        return 0
    wrong = len({n for n, _ in report.problems})
    action = "nothing changed (--check-only)" if args.check_only else f"{len(report.repaired)} repaired"
    print(f"store {args.store}: {nights} checked, {wrong} wrong; {action}")
    return 1


def _rehome(args: argparse.Namespace) -> int:
    store = TrackStore(args.store)
    try:
        before = store.database_root()
        views = store.rehome()
    except StoreError as exc:
        print(f"pepperq store rehome: error: {exc}", file=sys.stderr)
        return 2
    was = "" if before is None or before == store.root else f" (they read {before} before)"
    print(f"store {args.store}: {len(views)} views of {store.db_path} now read {store.root}{was}")
    return 0


def _register_sql(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "sql",
        help="run a read-only SQL query on the track store",
        description=(
            "Run one read-only query (SELECT, WITH, DESCRIBE, SHOW, EXPLAIN) over the store's views: "
            "detections, tracks, counts, runs, attempts, quality_by_row_day, row_day_summary, "
            "sub_region_summary, night_runs, failures. The SQL is the argument, a file (--file) or standard "
            "input ('-'). Anything else (COPY, EXPLAIN ANALYZE, SET, ATTACH, INSTALL, more than one statement, "
            "a table function that acts) is refused with exit code 2; files other than the store's published "
            "files cannot be read unless --allow-files is given. In table and markdown output a list of "
            "{quality, count} (the by_quality column of row_day_summary, sub_region_summary) is shown as one "
            "column per quality."
        ),
    )
    p.add_argument("query", nargs="?", default=None,
                   help='the SQL, e.g. "SELECT row, sum(count) FROM counts GROUP BY row ORDER BY row"; '
                        "'-' reads it from standard input")
    p.add_argument("-f", "--file", default=None, metavar="PATH",
                   help="read the SQL from this file instead ('-': standard input)")
    p.add_argument("--store", default="store", help="track store folder (default: ./store)")
    p.add_argument("--format", choices=FORMATS, default="table",
                   help="output format (default: table; markdown: a pipe table to paste into a document)")
    p.add_argument("--param", action="append", default=[], metavar="VALUE",
                   help="a value bound to the next '?' in the query (repeatable)")
    p.add_argument("--max-rows", type=_non_negative(int), default=None,
                   help="rows fetched and printed, the rest cut with a note (default 200 in table and markdown "
                        "format, 1000000 in csv/json; 0: no cap)")
    # At most a day: a timer beyond the platform's limit (1e308 s) makes its thread fail instead of waiting.
    p.add_argument("--timeout", type=_non_negative(float, most=MAX_TIMEOUT_S), default=DEFAULT_TIMEOUT_S,
                   metavar="SECONDS", help=f"interrupt the query after this many seconds (default "
                                          f"{DEFAULT_TIMEOUT_S:g}, at most {MAX_TIMEOUT_S:g}; 0: no limit)")
    p.add_argument("--allow-files", action="store_true",
                   help="let the query read any local file (read_csv, read_parquet, glob, ...); "
                        "by default only the store's published files are readable. Nothing is ever written")
    p.set_defaults(func=_run)


def _non_negative(kind: type, most: float | None = None) -> Any:
    def parse(text: str) -> Any:
        value = kind(text)
        if not value >= 0:
            raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
        if most is not None and value > most:
            raise argparse.ArgumentTypeError(f"must be at most {most:g}, got {text}")
        return value
    return parse


class _SqlSourceError(ValueError):
    """The SQL could not be read (no query, both a query and --file, a missing or empty file)."""


def sql_text(query: str | None, file: str | None, stdin: TextIO) -> str:
    """The SQL to run: the argument, the ``--file`` or standard input (``-`` as either).

    Raises:
        _SqlSourceError: none or both given, the file unreadable, or the SQL empty (the message names the source).
    """
    if (query is None) == (file is None):
        raise _SqlSourceError("give the SQL as the argument or with --file (one of them; '-' reads standard input)"
                              if query is None else "give the SQL as the argument or with --file, not both")
    source = file if file is not None else query
    if file is not None or query == "-":
        where = "standard input" if source == "-" else f"--file {source}"
        try:
            text = stdin.read() if source == "-" else Path(source).read_text(encoding="utf-8")
        except FileNotFoundError:
            raise _SqlSourceError(f"{where}: no such file") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise _SqlSourceError(f"{where}: cannot read the SQL: {exc}") from None
    else:
        where, text = "the query argument", source
    if not text.strip():
        raise _SqlSourceError(f"{where}: no SQL in it (empty)")
    return text


def _run(args: argparse.Namespace) -> int:
    max_rows = DEFAULT_MAX_ROWS[args.format] if args.max_rows is None else args.max_rows
    try:
        sql = sql_text(args.query, args.file, sys.stdin)
    except _SqlSourceError as exc:
        print(f"pepperq sql: error: {exc}", file=sys.stderr)
        return 2
    try:
        result = TrackStore(args.store).run_query(
            sql, list(args.param) if args.param else None, allow_files=args.allow_files,
            timeout_s=args.timeout or None, max_rows=max_rows or None)
    except FileAccessError as exc:
        print(f"pepperq sql: error: {exc}\n(--allow-files lets a query read local files)", file=sys.stderr)
        return 2
    except StoreError as exc:
        print(f"pepperq sql: error: {exc}", file=sys.stderr)
        return 2
    sys.stdout.write(render(result.table, args.format, max_rows, truncated=result.truncated))
    if result.truncated and args.format != "table":
        print(f"pepperq sql: note: {_cut_note(max_rows)}", file=sys.stderr)
    return 0


def _cut_note(max_rows: int) -> str:
    return f"result cut at --max-rows {max_rows}: more rows follow (raise --max-rows, or add LIMIT / a filter)"


def _plain(value: Any) -> Any:
    if isinstance(value, (dt.date, dt.datetime, dt.time)):
        return value.isoformat()
    if isinstance(value, decimal.Decimal):
        return float(value)
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def render(table: pa.Table, fmt: str, max_rows: int = 200, truncated: bool = False) -> str:
    """``table`` as text: ``"table"`` (aligned columns), ``"markdown"``, ``"csv"`` or ``"json"`` (a list of objects).

    ``truncated`` says the query had more rows than ``table`` (the table format says so in its last line).
    Table and markdown show a per-quality list as one column per quality (:func:`quality_columns`).
    """
    if fmt == "json":
        return json.dumps([_plain(r) for r in table.to_pylist()], indent=2) + "\n"
    if fmt == "csv":
        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(table.column_names)
        for r in table.to_pylist():
            w.writerow([json.dumps(_plain(v)) if isinstance(v, (list, dict)) else _plain(v) for v in r.values()])
        return buf.getvalue()
    columns, rows = quality_columns(table)
    if fmt == "markdown":
        return format_markdown(columns, rows, max_rows, numeric=_numeric_columns(table, columns))
    return format_table(columns, rows, max_rows, truncated)


def _is_per_quality(type_: pa.DataType) -> bool:
    """A list of ``{quality, count}`` structs (as ``row_day_summary.by_quality``)."""
    return (pa.types.is_list(type_) or pa.types.is_large_list(type_)) and pa.types.is_struct(type_.value_type) \
        and {type_.value_type.field(i).name for i in range(type_.value_type.num_fields)} == {"quality", "count"}


def quality_columns(table: pa.Table) -> tuple[list[str], list[tuple]]:
    """Column names and rows of ``table`` with every per-quality list spread into one column per quality.

    The qualities are taken in the order the lists give them (the views order them by quality index);
    a quality a row's list lacks is ``NULL`` there. The new columns are named after the qualities, or
    ``<column>.<quality>`` when that name is taken or the table has several such lists.
    """
    spread = [name for name, field in zip(table.column_names, table.schema) if _is_per_quality(field.type)]
    rows = table.to_pylist()
    if not spread:
        return table.column_names, [tuple(r.values()) for r in rows]
    qualities = {name: list(dict.fromkeys(q["quality"] for r in rows for q in (r[name] or []) if q)) for name in spread}
    taken = set(table.column_names)
    bare = len(spread) == 1 and not (set(qualities[spread[0]]) & taken)
    columns: list[str] = []
    for name in table.column_names:
        if name in qualities:
            columns += [q if bare else f"{name}.{q}" for q in qualities[name]]
        else:
            columns.append(name)
    out = []
    for r in rows:
        cells: list[Any] = []
        for name in table.column_names:
            if name in qualities:
                have = {q["quality"]: q["count"] for q in (r[name] or []) if q}
                cells += [have.get(q) for q in qualities[name]]
            else:
                cells.append(r[name])
        out.append(tuple(cells))
    return columns, out


def _numeric_columns(table: pa.Table, columns: list[str]) -> list[bool]:
    numeric = {name: pa.types.is_integer(f.type) or pa.types.is_floating(f.type) or pa.types.is_decimal(f.type)
               for name, f in zip(table.column_names, table.schema)}
    return [numeric.get(c, True) for c in columns]  # a spread quality column holds counts


def _cell(v: Any, cut: bool = True) -> str:
    if v is None:
        return "NULL"
    if isinstance(v, float):
        text = f"{v:.4g}" if abs(v) < 1e6 else f"{v:.6g}"
    elif isinstance(v, (list, dict)):
        text = json.dumps(_plain(v))
    else:
        text = str(_plain(v))
    return text if not cut or len(text) <= MAX_CELL else text[: MAX_CELL - 1] + "…"


def format_table(columns: list[str], rows: list[tuple], max_rows: int = 200, truncated: bool = False) -> str:
    """An aligned text table with a header rule and a row count line (``truncated``: the query had more rows)."""
    max_rows = max_rows or len(rows)
    shown = [[_cell(v) for v in r] for r in rows[:max_rows]]
    widths = [max([len(c)] + [len(r[i]) for r in shown]) for i, c in enumerate(columns)]
    line = lambda cells: "  ".join(c.ljust(w) for c, w in zip(cells, widths)).rstrip()  # noqa: E731
    out = [line(columns), line(["-" * w for w in widths])] + [line(r) for r in shown]
    if truncated:
        out.append(f"(first {len(shown)} rows shown; {_cut_note(max_rows)})")
    else:
        more = f" (showing {max_rows})" if len(rows) > max_rows else ""
        out.append(f"({len(rows)} row{'s' if len(rows) != 1 else ''}{more})")
    return "\n".join(out) + "\n"


def _markdown_cell(v: Any) -> str:
    return _cell(v, cut=False).replace("\\", "\\\\").replace("|", "\\|").replace("\r", " ").replace("\n", " ")


def format_markdown(columns: list[str], rows: list[tuple], max_rows: int = 200,
                    numeric: list[bool] | None = None) -> str:
    """A markdown (GitHub) pipe table: cells never cut, ``|`` escaped, numeric columns right-aligned."""
    max_rows = max_rows or len(rows)
    numeric = numeric or [False] * len(columns)
    line = lambda cells: "| " + " | ".join(cells) + " |"  # noqa: E731
    out = [line([_markdown_cell(c) for c in columns]), line(["---:" if n else "---" for n in numeric])]
    out += [line([_markdown_cell(v) for v in r]) for r in rows[:max_rows]]
    return "\n".join(out) + "\n"
