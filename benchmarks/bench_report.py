"""Report benchmark: time to build one night's reports from a simulated season in a real track store.

Writes ``--nights`` x ``--rows`` x ``--sub-regions`` slices through :class:`pepperq.store.TrackStore`
(tracks with positions, counts, run records; the last night partial), then times, ``--repeat`` times
each: the report's SQL (:func:`pepperq.report.load_night_data`), the rendering of every HTML page, CSV
table and the Markdown summary, and the PDF with WeasyPrint and with Chromium (when installed).

Run:  nice -n 5 .venv/bin/python benchmarks/bench_report.py [--rows 10 --sub-regions 4 --nights 14]
Writes ``benchmarks/results/report.json``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pepperq.report import load_night_data  # noqa: E402
from pepperq.report.pdf import chromium_binary, html_to_pdf  # noqa: E402
from pepperq.report.render import (  # noqa: E402
    build_context,
    render_csv_tables,
    render_document,
    render_markdown,
    render_pages,
)
from pepperq.store import TrackStore  # noqa: E402
from tests.report.sim_store import START, SimFarm, write_night  # noqa: E402


def timed(fn, repeat: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=10)
    ap.add_argument("--sub-regions", type=int, default=4)
    ap.add_argument("--nights", type=int, default=14)
    ap.add_argument("--fruit", type=int, default=60, help="fruit per sub-region")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "report.json"))
    args = ap.parse_args(argv)

    rows = tuple(f"row-{i + 1:02d}" for i in range(args.rows))
    subs = tuple(f"sub-{i + 1:02d}" for i in range(args.sub_regions))
    farm = SimFarm(rows=rows, sub_regions=subs, fruit_per_sub_region=args.fruit, pick_prob=0.3)
    with tempfile.TemporaryDirectory(prefix="pepperq-bench-report-") as tmp:
        store = TrackStore(Path(tmp) / "store")
        t0 = time.perf_counter()
        last = START + dt.timedelta(days=args.nights - 1)
        for i in range(args.nights):
            day = START + dt.timedelta(days=i)
            failed = [(rows[0], subs[-1])] if day == last else []
            write_night(store, farm, day, failed=failed)
            farm.advance()
        write_s = time.perf_counter() - t0

        sql_s, data = timed(lambda: load_night_data(store, last), args.repeat)
        ctx = build_context(data)

        def render_all():
            c = build_context(data)
            return render_pages(c), render_csv_tables(c), render_markdown(c)

        render_s, (pages, tables, _md) = timed(render_all, args.repeat)
        doc_html = render_document(ctx)
        pdf_path = Path(tmp) / "r.pdf"
        weasy_s, weasy_engine = timed(lambda: html_to_pdf(doc_html, pdf_path, engine="weasyprint"), 1)
        weasy_bytes = pdf_path.stat().st_size if weasy_engine else None
        chrome_s = chrome_engine = None
        if chromium_binary():
            chrome_s, chrome_engine = timed(lambda: html_to_pdf(doc_html, pdf_path, engine="chromium"), 1)

    result = {
        "benchmark": "report",
        "measured_at": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
        "store": {"rows": args.rows, "sub_regions": args.sub_regions, "nights": args.nights,
                  "fruit_per_sub_region": args.fruit, "slices": args.rows * args.sub_regions * args.nights,
                  "write_s": round(write_s, 2)},
        "night": {"sub_regions": len(data.sub_regions), "positions": len(data.positions),
                  "history_points": len(data.history), "transition_groups": len(data.transitions),
                  "pages": len(pages), "csv_tables": len(tables),
                  "html_bytes_total": sum(len(p.encode()) for p in pages.values())},
        "median_s": {"sql_load_night_data": round(sql_s, 4), "render_html_csv_md": round(render_s, 4)},
        "pdf": {"weasyprint_s": round(weasy_s, 2) if weasy_engine else None, "weasyprint_bytes": weasy_bytes,
                "chromium_s": round(chrome_s, 2) if chrome_engine else None},
        "repeat": args.repeat,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
