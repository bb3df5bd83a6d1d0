"""``pepperq sql``: read-only SQL over the track store, printed as a table, CSV or JSON.

The query may read only the store's own folder unless ``--allow-files`` is given: DuckDB's table
functions (``read_csv('/etc/passwd')``, ``glob``, ...) would otherwise read any local file the user
running it can read.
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


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "sql",
        help="run a read-only SQL query on the track store",
        description=(
            "Run one read-only query (SELECT, WITH, DESCRIBE, SHOW, EXPLAIN) over the store's views: "
            "detections, tracks, counts, runs, attempts, quality_by_row_day, row_day_summary, "
            "sub_region_summary, night_runs, failures. Writes are refused, and files outside the store "
            "cannot be read unless --allow-files is given."
        ),
    )
    p.add_argument("query", help='the SQL, e.g. "SELECT row, sum(count) FROM counts GROUP BY row"')
    p.add_argument("--store", default="store", help="track store folder (default: ./store)")
    p.add_argument("--format", choices=("table", "csv", "json"), default="table", help="output format")
    p.add_argument("--param", action="append", default=[], metavar="VALUE",
                   help="a value bound to the next '?' in the query (repeatable)")
    p.add_argument("--max-rows", type=int, default=200, help="rows shown in table format (default 200)")
    p.add_argument("--allow-files", action="store_true",
                   help="let the query read any local file (read_csv, read_parquet, glob, ...); "
                        "by default only the store's own folder is readable")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    try:
        result = TrackStore(args.store).query(args.query, list(args.param) if args.param else None,
                                              allow_files=args.allow_files)
    except FileAccessError as exc:
        print(f"pepperq sql: error: {exc}\n(--allow-files lets a query read local files)", file=sys.stderr)
        return 2
    except StoreError as exc:
        print(f"pepperq sql: error: {exc}", file=sys.stderr)
        return 2
    sys.stdout.write(render(result, args.format, args.max_rows))
    return 0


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


def render(table: pa.Table, fmt: str, max_rows: int = 200) -> str:
    """``table`` as text: ``"table"`` (aligned columns), ``"csv"`` or ``"json"`` (a list of objects)."""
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
    return format_table(table.column_names, [tuple(r.values()) for r in rows], max_rows)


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


def format_table(columns: list[str], rows: list[tuple], max_rows: int = 200) -> str:
    """An aligned text table with a header rule and a row count line."""
    shown = [[_cell(v) for v in r] for r in rows[:max_rows]]
    widths = [max([len(c)] + [len(r[i]) for r in shown]) for i, c in enumerate(columns)]
    line = lambda cells: "  ".join(c.ljust(w) for c, w in zip(cells, widths)).rstrip()  # noqa: E731
    out = [line(columns), line(["-" * w for w in widths])] + [line(r) for r in shown]
    more = f" (showing {max_rows})" if len(rows) > max_rows else ""
    out.append(f"({len(rows)} row{'s' if len(rows) != 1 else ''}{more})")
    return "\n".join(out) + "\n"
