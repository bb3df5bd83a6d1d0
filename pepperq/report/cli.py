"""``pepperq report``: build one night's reports from the track store."""

from __future__ import annotations

import argparse
import datetime as dt
import sys

__all__ = ["register"]


def _date(text: str) -> dt.date:
    try:
        return dt.date.fromisoformat(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a date YYYY-MM-DD, got {text!r}") from None


def register(subparsers) -> None:
    """Add the ``report`` sub-command."""
    p = subparsers.add_parser(
        "report",
        help="write a night's farm, row and labour reports (HTML, PDF, CSV, Markdown)",
        description="Write <reports-dir>/<date>/ (default <store>/reports/<date>/, where the nightly flow writes "
        "them): index.html (farm overview), labour.html, one page per row, report.pdf, summary.md and csv/*.csv, "
        "from the track store.",
    )
    p.add_argument("--date", required=True, type=_date, help="capture night, YYYY-MM-DD")
    p.add_argument("--store", default="store", help="track store folder (default: store)")
    p.add_argument("--reports-dir", default=None,
                   help="reports root; a night's reports go to <reports-dir>/<date>/ (default: <store>/reports, "
                   "the nightly flow's)")
    # The old name of --reports-dir, still accepted (hidden from --help).
    p.add_argument("--out", dest="reports_dir", help=argparse.SUPPRESS)
    p.add_argument("--farm-config", default=None, help="farm TOML (timezone, row length, labour parameters)")
    p.add_argument("--captures", default=None,
                   help="captures root, optional: adds sub-region lengths, ground truth and unprocessed captures")
    p.add_argument("--models-dir", default=None, help="folder of model cards (default: pepperq/models)")
    p.add_argument("--history-days", type=int, default=28, help="trend window in days (default: 28)")
    p.add_argument("--pdf", choices=("auto", "weasyprint", "chromium", "none"), default="auto",
                   help="PDF engine (default: auto = WeasyPrint, else Chromium)")
    p.add_argument("--allow-empty", action="store_true",
                   help="for a night the store has no data of, write a report saying so "
                   "(default: refuse with exit code 2)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from pepperq.config import load_farm_config
    from pepperq.report.build import NoNightData, build_night_reports
    from pepperq.store import StoreError, TrackStore

    if not Path(args.store).is_dir():
        raise FileNotFoundError(f"{args.store}: track store folder not found")
    farm = load_farm_config(args.farm_config)
    reports_dir = args.reports_dir if args.reports_dir is not None else str(Path(args.store) / "reports")
    try:
        result = build_night_reports(
            TrackStore(args.store), args.date, reports_dir, farm=farm, captures=args.captures,
            models_dir=args.models_dir, history_days=args.history_days, pdf_engine=args.pdf,
            allow_empty=args.allow_empty,
        )
    except NoNightData as exc:
        print(f"pepperq report: error: {exc}; nothing written (--allow-empty writes a report that says so)",
              file=sys.stderr)
        return 2
    except (StoreError, TimeoutError) as exc:
        print(f"pepperq report: error: {exc}", file=sys.stderr)
        return 2
    print(f"report written to {result.out_dir}/ (open {result.index_html})")
    if result.pdf_path is None and args.pdf != "none":
        print("note: no PDF made (neither WeasyPrint nor Chromium worked here)", file=sys.stderr)
    return 0
