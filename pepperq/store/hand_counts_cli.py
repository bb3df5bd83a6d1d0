"""``pepperq hand-counts import|list``: a scout's counts into the store, and back out (:mod:`pepperq.store.hand_counts`)."""

from __future__ import annotations

import argparse
import csv
import datetime as dt
import sys
from pathlib import Path

from pepperq.store.errors import StoreError


def _store(path: Path):
    from pepperq.store import TrackStore

    if not (path / "store.json").is_file():
        raise StoreError(f"--store {path}: not a pepperq store (no store.json); run a night first")
    return TrackStore(path)


def _import(args: argparse.Namespace) -> int:
    from pepperq.store.hand_counts import import_hand_counts

    try:
        report = import_hand_counts(args.file, _store(args.store), lock_wait_s=args.lock_wait_s, dry_run=args.dry_run)
    except StoreError as exc:
        print(f"pepperq hand-counts import: error: {exc}", file=sys.stderr)
        return 2
    prefix = "would import (dry run, nothing written): " if args.dry_run else ""
    for line in report.lines():
        print(prefix + line)
    if not args.dry_run:
        print(f"{args.file}: {len(report.written)} night(s) written to {args.store}"
              + ("" if report.written else " (the store already holds these hand counts)"))
    return 0


def _list(args: argparse.Namespace) -> int:
    from pepperq.store.hand_counts import list_hand_counts

    try:
        rows = list_hand_counts(_store(args.store), args.date.isoformat() if args.date else None).to_pylist()
    except StoreError as exc:
        print(f"pepperq hand-counts list: error: {exc}", file=sys.stderr)
        return 2
    if args.format == "csv":
        qualities = rows[0]["qualities"] if rows else []
        w = csv.writer(sys.stdout, lineterminator="\n")
        w.writerow(["date", "row", "sub_region", *qualities, "who", "note"])
        for r in rows:
            w.writerow([r["date"], r["row"], r["sub_region"], *r["counts"], r["who"], r["note"]])
        return 0
    if not rows:
        print(f"no hand counts in {args.store}" + (f" for {args.date}" if args.date else ""))
        return 0
    print(f"{'date':<12}{'row':<14}{'sub_region':<14}{'counts':<28}{'total':>6}  who / note (source)")
    for r in rows:
        counts = " ".join(f"{q} {n}" for q, n in zip(r["qualities"], r["counts"]))
        note = f"{r['who']}" + (f": {r['note']}" if r["note"] else "")
        print(f"{r['date']:<12}{r['row']:<14}{r['sub_region']:<14}{counts:<28}{r['total']:>6}  {note} ({r['source']})")
    print(f"{len(rows)} hand-counted sub-region(s)")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("hand-counts", help="a scout's counts by hand: import a CSV into the store, list them",
                              description="Hand counts validate and tune the estimates (see README, 'Hand counts').")
    sub = p.add_subparsers(dest="hand_counts_command", metavar="ACTION", required=True)
    q = sub.add_parser("import", help="check a hand-counts CSV and load it into the store",
                       description="Columns: date,row,sub_region, one per quality class (the night's, e.g. "
                       "green,mixed,red), who,note. Every line is checked first; on any problem nothing is "
                       "written. Importing again replaces the sub-regions the file names and keeps the others.")
    q.add_argument("file", type=Path, help="the CSV file")
    q.add_argument("--store", required=True, type=Path, help="the track store")
    q.add_argument("--dry-run", action="store_true", help="check and show what would change; write nothing")
    q.add_argument("--lock-wait-s", type=float, default=30.0,
                   help="wait this long for a nightly run holding a night (default 30 s), then give up")
    q.set_defaults(func=_import)
    q = sub.add_parser("list", help="the hand counts in the store")
    q.add_argument("--store", required=True, type=Path, help="the track store")
    q.add_argument("--date", type=dt.date.fromisoformat, default=None, help="only this night (YYYY-MM-DD)")
    q.add_argument("--format", choices=("text", "csv"), default="text",
                   help="csv: the import format (importing it again changes nothing)")
    q.set_defaults(func=_list)
