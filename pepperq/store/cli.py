"""``pepperq sql``: read-only SQL over the track store, printed as a table, CSV or JSON; ``pepperq store verify``.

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
from typing import Any

import pyarrow as pa

from pepperq.store.track_store import FileAccessError, StoreError, TrackStore

__all__ = ["register", "format_table"]

#: Cells wider than this are cut in the text table (CSV and JSON are never cut).
MAX_CELL = 60
#: Default --max-rows: rows printed in table format, and in CSV / JSON (an export).
DEFAULT_MAX_ROWS = {"table": 200, "csv": 1_000_000, "json": 1_000_000}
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
            "sub_region_summary, night_runs, failures. Anything else (COPY, EXPLAIN ANALYZE, SET, ATTACH, "
            "INSTALL, more than one statement, a table function that acts) is refused with exit code 2; "
            "files other than the store's published files cannot be read unless --allow-files is given."
        ),
    )
    p.add_argument("query", help='the SQL, e.g. "SELECT row, sum(count) FROM counts GROUP BY row"')
    p.add_argument("--store", default="store", help="track store folder (default: ./store)")
    p.add_argument("--format", choices=("table", "csv", "json"), default="table", help="output format")
    p.add_argument("--param", action="append", default=[], metavar="VALUE",
                   help="a value bound to the next '?' in the query (repeatable)")
    p.add_argument("--max-rows", type=_non_negative(int), default=None,
                   help="rows fetched and printed, the rest cut with a note (default 200 in table format, "
                        "1000000 in csv/json; 0: no cap)")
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


def _run(args: argparse.Namespace) -> int:
    max_rows = DEFAULT_MAX_ROWS[args.format] if args.max_rows is None else args.max_rows
    try:
        result = TrackStore(args.store).run_query(
            args.query, list(args.param) if args.param else None, allow_files=args.allow_files,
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
    """``table`` as text: ``"table"`` (aligned columns), ``"csv"`` or ``"json"`` (a list of objects).

    ``truncated`` says the query had more rows than ``table`` (the table format says so in its last line).
    """
    rows = table.to_pylist()
    if fmt == "json":
        return json.dumps([_plain(r) for r in rows], indent=2) + "\n"
    if fmt == "csv":
        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(table.column_names)
        for r in rows:
            w.writerow([json.dumps(_plain(v)) if isinstance(v, (list, dict)) else _plain(v) for v in r.values()])
        return buf.getvalue()
    return format_table(table.column_names, [tuple(r.values()) for r in rows], max_rows, truncated)


def _cell(v: Any) -> str:
    if v is None:
        return "NULL"
    if isinstance(v, float):
        text = f"{v:.4g}" if abs(v) < 1e6 else f"{v:.6g}"
    elif isinstance(v, (list, dict)):
        text = json.dumps(_plain(v))
    else:
        text = str(_plain(v))
    return text if len(text) <= MAX_CELL else text[: MAX_CELL - 1] + "…"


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
