"""Season benchmark (issue 7, load): a season-sized store built night by night as the nightly flow writes it.

Generated tracks (no rendering, no detector): ``--nights`` x ``--rows`` x ``--sub-regions`` slices,
each with about ``--tracks`` tracks and their detections, counts and run record
(``benchmarks/bench_store.py``'s generator). Every night is written the way the nightly flow writes
one: each slice with :meth:`TrackStore.write_sub_region` (``publish=False``, atomic swap, fsync), then
:func:`pepperq.pipeline.refresh_store` (publish the night, re-create the views). Each night's write
and refresh are timed, so the result shows whether a night gets slower as the season grows (a
least-squares slope over the nights, and the first vs last 10 nights).

At the end every documented query is timed on a fresh read-only connection (as ``pepperq sql``
opens it; results fetched as Arrow, as pepperq reads them): the views (sql/01_tables.sql,
sql/02_summaries.sql), the named query (sql/queries/night_counts_by_row.sql), each report macro (sql/report_*.sql), the whole report data
load (``pepperq.report.queries.load_night_data``), the report's transitions as it computes them
(``report_transition_fruit`` + numpy), the full report (``build_night_reports``, no PDF) and ``pepperq sql``
itself (in-process). Target: each < 1 s. Each timing also has the process's CPU time and the load average:
on a shared machine the wall time says as much about the neighbours as about the query.
Writes ``benchmarks/results/season.json``.

    nice -n 5 .venv/bin/python benchmarks/bench_season.py                   # 100 nights x 20 rows x 4
    nice -n 5 .venv/bin/python benchmarks/bench_season.py --reuse                           # re-time the queries
    nice -n 5 .venv/bin/python benchmarks/bench_season.py --nights 10 --rows 4 --out /tmp/s.json  # a quick look
    # a farm of 100 row-sides over a season (>= 20 M detections; results/season_farm.json): build once, then --reuse
    nice -n 10 .venv/bin/python benchmarks/bench_season.py --store /work/season-store/store --nights 100 \
        --rows 100 --sub-regions 2 --tracks 88 --max-minutes 24 --out benchmarks/results/season_farm.json
    # ... stopped by --max-minutes (exit 3): go on where it stopped (the season is read from <store>.build.json)
    nice -n 10 .venv/bin/python benchmarks/bench_season.py --store /work/season-store/store --resume \
        --max-minutes 24 --out benchmarks/results/season_farm.json
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import io
import json
import os
import platform
import shutil
import statistics
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from bench_store import REPORT_MACROS, VIEW_QUERIES, slice_tables  # noqa: E402

from pepperq import pipeline  # noqa: E402
from pepperq.store import TrackStore, new_run_id  # noqa: E402

START = dt.date(2026, 1, 1)
#: Example queries of ``pepperq sql --help`` and the README, run through the CLI code path.
CLI_QUERIES = {
    "pepperq sql: fruit per row (season)": ("SELECT row, sum(count) FROM counts GROUP BY row ORDER BY row", []),
    "pepperq sql: failures": ("SELECT * FROM failures ORDER BY date, row, sub_region", []),
    "pepperq sql: night per row x quality": (
        "SELECT row, quality_name, sum(count) FROM counts WHERE date = ?::DATE GROUP BY ALL ORDER BY ALL", ["night"]),
}


def write_night(store: TrackStore, rng: np.random.Generator, day: dt.date, rows: int, sub_regions: int,
                n_tracks: int) -> dict:
    night_run = new_run_id()
    t0, c0 = time.perf_counter(), time.process_time()
    for r in range(rows):
        for s in range(sub_regions):
            n = int(rng.integers(n_tracks // 2, n_tracks * 3 // 2))
            t = slice_tables(rng, new_run_id(), night_run, n, 12.5 * s)
            store.write_sub_region(day, f"row-{r + 1:02d}", f"sub-{s + 1:02d}", **t, publish=False)
    t1, c1 = time.perf_counter(), time.process_time()
    pipeline.refresh_store(store.root)
    t2, c2 = time.perf_counter(), time.process_time()
    # CPU time too: on a shared machine the wall time follows the neighbours' load more than the season.
    return {"date": day.isoformat(), "write_s": t1 - t0, "refresh_s": t2 - t1, "total_s": t2 - t0,
            "write_cpu_s": c1 - c0, "refresh_cpu_s": c2 - c1, "load_average_1m": os.getloadavg()[0]}


def slope_per_100_nights(values: list[float]) -> float:
    """Least-squares slope of ``values`` against the night number, in seconds per 100 nights."""
    x = np.arange(len(values), dtype=float)
    return float(np.polyfit(x, np.asarray(values), 1)[0] * 100) if len(values) > 1 else 0.0


def timed(fn, repeats: int) -> dict:
    """Wall time (the target) and this process's CPU time (every DuckDB thread; what a shared, loaded machine
    does not inflate), with the 1-minute load average while it ran."""
    times, cpu, rows = [], [], None
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        rows = fn()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return {"median_s": statistics.median(times), "max_s": max(times), "first_s": times[0],
            "median_cpu_s": statistics.median(cpu), "load_average_1m": os.getloadavg()[0], "rows": rows}


def time_queries(store: TrackStore, night: str, start: str, repeats: int, out_dir: Path) -> dict:
    def on_fresh_connection(sql: str, params: list | None):
        def run():
            con = store.connect()
            try:
                for f in sorted(store.sql_dir.glob("report_*.sql")):
                    con.execute(f.read_text(encoding="utf-8"))
                # Fetched as Arrow, as pepperq reads every query (pepperq sql, the report): Python tuples would
                # time the interpreter's object building (0.5 M of them for report_transition_fruit: ~1.4 s).
                return (con.execute(sql, params) if params else con.execute(sql)).to_arrow_table().num_rows
            finally:
                con.close()
        return run

    results = {}
    for name, params in REPORT_MACROS.items():
        args_ = params(night, start)
        results[f"macro {name}"] = timed(on_fresh_connection(
            f"SELECT * FROM {name}({', '.join('?' for _ in args_)})", args_), repeats)
    for name, (sql, param) in VIEW_QUERIES.items():
        results[f"view {name}"] = timed(on_fresh_connection(sql, [night] if param else None), repeats)
    results["query night_counts_by_row"] = timed(on_fresh_connection(store.named_query("night_counts_by_row"),
                                                                     [night]), repeats)
    from pepperq.cli import main as cli

    for name, (sql, params) in CLI_QUERIES.items():
        argv = ["sql", sql, "--store", str(store.root), "--format", "csv"] + sum(
            (["--param", night if p == "night" else p] for p in params), [])

        def run(argv=argv):
            buf = io.StringIO()
            with contextlib.redirect_stdout(buf):
                assert cli(argv) == 0
            return buf.getvalue().count("\n") - 1

        results[name] = timed(run, repeats)
    from pepperq.report.build import build_night_reports
    from pepperq.report.queries import _define_macros, load_night_data, report_sql_dir, report_transitions

    def transitions_as_the_report_runs_them():
        con = store.connect(snapshot=True, nights=(start, night))
        try:
            _define_macros(con, report_sql_dir())
            return len(report_transitions(con, dt.date.fromisoformat(start), dt.date.fromisoformat(night), 0.05))
        finally:
            con.close()

    results["report transitions (numpy, per night, snapshot)"] = timed(transitions_as_the_report_runs_them, repeats)

    day = dt.date.fromisoformat(night)
    results["report data (load_night_data)"] = timed(lambda: len(load_night_data(store, day).sub_regions), repeats)
    results["report (build_night_reports, no PDF)"] = timed(
        lambda: len(build_night_reports(store, day, out_dir, pdf_engine="none").pages or []), repeats)
    return results


def progress_path(root: Path) -> Path:
    """Where a build records its season and finished nights (beside the store, so ``rm -r`` of the store keeps it)."""
    return root.parent / f"{root.name}.build.json"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--store", default="/tmp/pepperq-bench-season")
    p.add_argument("--nights", type=int, default=100)
    p.add_argument("--rows", type=int, default=20)
    p.add_argument("--sub-regions", type=int, default=4)
    p.add_argument("--tracks", type=int, default=40, help="mean tracks per sub-region")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "season.json"))
    p.add_argument("--reuse", action="store_true",
                   help="only re-time the queries on the store --store built before (its <store>.build.json)")
    p.add_argument("--resume", action="store_true",
                   help="go on building the store --store from the night after the last one written")
    p.add_argument("--max-minutes", type=float, default=None,
                   help="stop writing nights after this long (exit 3; go on later with --resume)")
    args = p.parse_args(argv)
    root = Path(args.store)
    progress = progress_path(root)
    season_keys = ("nights", "rows", "sub_regions", "tracks")
    if args.reuse or args.resume:
        if not progress.is_file():
            p.error(f"{progress}: no record of a store built there (build it first, without --reuse / --resume)")
        previous = json.loads(progress.read_text())
        nights, build_s = previous["nights"], previous["build_s"]
        args.nights, args.rows, args.sub_regions, args.tracks = (previous["season"][k] for k in season_keys)
        store = TrackStore(root)
    else:
        shutil.rmtree(root, ignore_errors=True)
        store = TrackStore(root)
        nights, build_s = [], 0.0
    if not args.reuse and len(nights) < args.nights:
        t0 = time.perf_counter()
        print(f"writing nights {len(nights) + 1}..{args.nights} of {args.nights} nights x {args.rows} rows x "
              f"{args.sub_regions} sub-regions to {root} ...", flush=True)
        season = {k: getattr(args, k) for k in season_keys}
        for d in range(len(nights), args.nights):
            if args.max_minutes is not None and time.perf_counter() - t0 > args.max_minutes * 60:
                print(f"stopped after {len(nights)} nights (--max-minutes); go on with --resume", flush=True)
                return 3
            day = START + dt.timedelta(days=d)
            # One generator per night: a resumed build writes what one run would have.
            nights.append(write_night(store, np.random.default_rng([0, d]), day, args.rows, args.sub_regions,
                                      args.tracks))
            progress.write_text(json.dumps({"season": season, "nights": nights,
                                            "build_s": build_s + time.perf_counter() - t0}, indent=1))
            if d % 10 == 9:
                last = nights[-10:]
                print(f"  {d + 1:4d} nights: last 10 nights write {statistics.mean(n['write_s'] for n in last):.2f} s,"
                      f" refresh {statistics.mean(n['refresh_s'] for n in last):.2f} s per night", flush=True)
        build_s += time.perf_counter() - t0
    night = nights[-1]["date"]
    start = (dt.date.fromisoformat(night) - dt.timedelta(days=27)).isoformat()
    sizes = {t: store.query(f"SELECT count(*) AS n FROM {t}").column("n").to_pylist()[0]
             for t in ("detections", "tracks", "counts", "runs")}
    queries = time_queries(store, night, start, args.repeats, root.parent / "pepperq-bench-season-reports")
    for name, r in queries.items():
        print(f"  {name:<50} median {r['median_s']:.3f} s  max {r['max_s']:.3f} s  cpu {r['median_cpu_s']:.3f} s "
              f"(load {r['load_average_1m']:.1f})")
    k = min(10, len(nights) // 2) or 1
    totals = [n["total_s"] for n in nights]
    growth = {
        "first_nights_mean_s": statistics.mean(totals[:k]), "last_nights_mean_s": statistics.mean(totals[-k:]),
        "nights_averaged": k,
        "last_over_first": statistics.mean(totals[-k:]) / statistics.mean(totals[:k]),
        "total_slope_s_per_100_nights": slope_per_100_nights(totals),
        "write_slope_s_per_100_nights": slope_per_100_nights([n["write_s"] for n in nights]),
        "refresh_slope_s_per_100_nights": slope_per_100_nights([n["refresh_s"] for n in nights]),
    }
    with_cpu = [n for n in nights if "write_cpu_s" in n]  # nights written by a build that measured CPU time
    if len(with_cpu) >= 2:
        kc = min(10, len(with_cpu) // 2)
        cpu = [n["write_cpu_s"] + n["refresh_cpu_s"] for n in with_cpu]
        growth.update({
            "cpu_nights": [with_cpu[0]["date"], with_cpu[-1]["date"], len(with_cpu)],
            "first_cpu_nights_mean_s": statistics.mean(cpu[:kc]), "last_cpu_nights_mean_s": statistics.mean(cpu[-kc:]),
            "cpu_last_over_first": statistics.mean(cpu[-kc:]) / statistics.mean(cpu[:kc]),
            "cpu_slope_s_per_100_nights": slope_per_100_nights(cpu),
            "refresh_cpu_slope_s_per_100_nights": slope_per_100_nights([n["refresh_cpu_s"] for n in with_cpu]),
        })
    worst = max(r["max_s"] for r in queries.values())
    worst_median = max(r["median_s"] for r in queries.values())
    doc = {
        "benchmark": "season", "when": dt.datetime.now(dt.timezone.utc).isoformat(), "machine": platform.node(),
        "cpu_count": os.cpu_count(), "load_average_1m_at_end": os.getloadavg()[0],
        "season": {"nights": args.nights, "rows": args.rows, "sub_regions": args.sub_regions,
                   "slices": args.nights * args.rows * args.sub_regions, "mean_tracks_per_slice": args.tracks},
        "queries_reused_store": bool(args.reuse), "build_resumed": bool(args.resume), "table_rows": sizes, "build_s": build_s, "night": night,
        "window_start": start,
        "nightly_write_growth": growth, "nights": nights, "queries": queries,
        "worst_query_max_s": worst, "worst_query_median_s": worst_median, "target_s": 1.0,
        "meets_target_median": worst_median < 1.0, "meets_target_max": worst < 1.0,
        "command": "nice -n 5 .venv/bin/python benchmarks/bench_season.py " + " ".join(argv or sys.argv[1:]),
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(doc, indent=2, default=str))
    print(f"night write: first {k} nights {growth['first_nights_mean_s']:.2f} s, last {k} "
          f"{growth['last_nights_mean_s']:.2f} s (x{growth['last_over_first']:.2f}); worst query median "
          f"{worst_median:.3f} s, max {worst:.3f} s (target < 1 s); results in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
