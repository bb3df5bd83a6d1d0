"""Store benchmark: report queries over a simulated season, written through the real store API.

Generates tracks directly (no rendering): ``--nights`` x ``--rows`` x ``--sub-regions`` slices,
each with ``--tracks`` tracks and their detections, counts and run record, written with
:meth:`TrackStore.write_sub_region` (atomic swaps, fsync). Then times every report query (the
``sql/report_*.sql`` macros the report stage runs, and the summary views), each on a fresh
read-only connection as ``pepperq sql`` opens it, and writes ``benchmarks/results/store.json``.

    nice -n 5 .venv/bin/python benchmarks/bench_store.py            # 100 nights x 20 rows x 2 sub-regions
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pepperq.store import SCHEMA_VERSION, TrackStore, new_run_id  # noqa: E402
from pepperq.store.schema import COUNTS, DETECTIONS, RUNS, TRACKS  # noqa: E402

QUALS = ["green", "mixed", "red"]
REPORT_MACROS = {
    "report_sub_regions": lambda night, start: [night],
    "report_counts": lambda night, start: [start, night],
    "report_expected": lambda night, start: [start, night],
    "report_positions": lambda night, start: [night],
    "report_transitions": lambda night, start: [start, night, 0.05],
    "report_transition_fruit": lambda night, start: [start, night],
}
VIEW_QUERIES = {
    "row_day_summary(night)": ("SELECT * FROM row_day_summary WHERE date = ?::DATE ORDER BY row", "night"),
    "quality_by_row_day(season)": ("SELECT date, quality_name, sum(count) FROM quality_by_row_day GROUP BY ALL "
                                   "ORDER BY ALL", None),
    "quality_by_row_day(night)": ("SELECT * FROM quality_by_row_day WHERE date = ?::DATE ORDER BY row, quality",
                                  "night"),
    "sub_region_summary(night)": ("SELECT * FROM sub_region_summary WHERE date = ?::DATE", "night"),
    "tracks per row (season)": ("SELECT row, quality_name, count(*) FROM tracks WHERE counted GROUP BY ALL", None),
    "night_runs": ("SELECT * FROM night_runs ORDER BY date", None),
    "failures": ("SELECT * FROM failures", None),
}


def slice_tables(rng: np.random.Generator, run_id: str, night_run_id: str, n_tracks: int, offset_m: float,
                 frames: int = 300) -> dict[str, pa.Table]:
    q = rng.choice(3, size=n_tracks, p=[0.36, 0.08, 0.56]).astype(np.int16)
    first = np.sort(rng.integers(0, frames - 20, n_tracks)).astype(np.int32)
    length = rng.integers(5, 20, n_tracks).astype(np.int32)
    det_frames = np.concatenate([np.arange(f, f + n) for f, n in zip(first, length)]).astype(np.int32)
    tid = np.repeat(np.arange(1, n_tracks + 1), length)
    nd = det_frames.size
    probs = rng.dirichlet([1, 1, 1], nd).astype(np.float32)
    x1 = rng.uniform(0, 600, nd).astype(np.float32)
    y1 = rng.uniform(0, 440, nd).astype(np.float32)
    dets = pa.table({
        "run_id": [run_id] * nd, "frame": det_frames, "det_index": np.zeros(nd, np.int32), "track_id": tid,
        "x1": x1, "y1": y1, "x2": x1 + 40, "y2": y1 + 40, "score": rng.uniform(0.5, 1, nd).astype(np.float32),
        "quality": probs.argmax(1).astype(np.int16),
        "quality_probs": pa.FixedSizeListArray.from_arrays(pa.array(probs.ravel()), 3).cast(pa.list_(pa.float32())),
    }, schema=DETECTIONS)
    f32 = lambda lo, hi: rng.uniform(lo, hi, n_tracks).astype(np.float32)  # noqa: E731
    votes = np.zeros((n_tracks, 3), np.int64)
    votes[np.arange(n_tracks), q] = length
    tracks = pa.table({
        "run_id": [run_id] * n_tracks, "track_id": np.arange(1, n_tracks + 1), "first_frame": first,
        "last_frame": first + length - 1, "num_frames": length, "num_detections": length,
        "counted": np.ones(n_tracks, bool), "first_cx_px": f32(500, 640), "first_cy_px": f32(0, 480),
        "last_cx_px": f32(0, 140), "last_cy_px": f32(0, 480), "mean_width_px": f32(20, 60),
        "mean_height_px": f32(20, 60), "max_width_px": f32(40, 80), "max_height_px": f32(40, 80),
        "mean_score": f32(0.5, 1), "max_score": f32(0.8, 1), "quality_votes": list(votes),
        "quality": q, "quality_name": [QUALS[i] for i in q],
        "position_m": offset_m + first.astype(np.float64) * (12.5 / frames),
    }, schema=TRACKS)
    counts = pa.table({"run_id": [run_id] * 3, "quality": np.arange(3, dtype=np.int16), "quality_name": QUALS,
                       "count": np.bincount(q, minlength=3).astype(np.int64)}, schema=COUNTS)
    now = dt.datetime.now(dt.timezone.utc)
    run = {n: [None] for n in RUNS.names}
    run.update(run_id=[run_id], night_run_id=[night_run_id], status=["ok"], model_name=["bench"],
               model_version=["0"], qualities=[QUALS], frames_expected=[frames], frames_read=[frames],
               frames_skipped=[0], frames_missing=[0], skip_reasons=["{}"], num_detections=[nd],
               num_tracks=[n_tracks], num_counted=[n_tracks], total_s=[1.0], started_at=[now], finished_at=[now],
               schema_version=[SCHEMA_VERSION], host=["bench"])
    return {"detections": dets, "tracks": tracks, "counts": counts, "run": pa.table(run, schema=RUNS)}


def generate(store: TrackStore, nights: int, rows: int, sub_regions: int, n_tracks: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    start = dt.date(2026, 1, 1)
    t0 = time.perf_counter()
    n = 0
    for d in range(nights):
        day = start + dt.timedelta(days=d)
        night_run = new_run_id()
        for r in range(rows):
            for s in range(sub_regions):
                run_id = new_run_id()
                t = slice_tables(rng, run_id, night_run, int(rng.integers(n_tracks // 2, n_tracks * 3 // 2)), 12.5 * s)
                store.write_sub_region(day, f"row-{r + 1:02d}", f"sub-{s + 1:02d}", **t, publish=False)
                n += 1
        if d % 10 == 9:
            print(f"  {d + 1}/{nights} nights written ({n / (time.perf_counter() - t0):.0f} slices/s)", flush=True)
    return {"slices": n, "write_s": time.perf_counter() - t0, "slices_per_s": n / (time.perf_counter() - t0)}


def time_query(store: TrackStore, sql: str, params: list | None, repeats: int) -> dict:
    times, rows = [], 0
    for _ in range(repeats):
        t0 = time.perf_counter()
        con = store.connect()  # fresh read-only connection each time, like `pepperq sql`
        try:
            for f in sorted(store.sql_dir.glob("report_*.sql")):
                con.execute(f.read_text(encoding="utf-8"))
            rows = len(con.execute(sql, params).fetchall()) if params else len(con.execute(sql).fetchall())
        finally:
            con.close()
        times.append(time.perf_counter() - t0)
    return {"median_s": statistics.median(times), "max_s": max(times), "first_s": times[0], "rows": rows}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--store", default="/tmp/pepperq-bench-store")
    p.add_argument("--nights", type=int, default=100)
    p.add_argument("--rows", type=int, default=20)
    p.add_argument("--sub-regions", type=int, default=2)
    p.add_argument("--tracks", type=int, default=40, help="mean tracks per sub-region")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--reuse", action="store_true", help="query an existing store without regenerating it")
    p.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "store.json"))
    args = p.parse_args(argv)
    root = Path(args.store)
    if not args.reuse:
        import shutil

        shutil.rmtree(root, ignore_errors=True)
    store = TrackStore(root)
    gen = {"reused": True}
    if not args.reuse:
        print(f"writing {args.nights} nights x {args.rows} rows x {args.sub_regions} sub-regions to {root} ...")
        gen = generate(store, args.nights, args.rows, args.sub_regions, args.tracks, seed=0)
    t0 = time.perf_counter()
    store.refresh_views()  # publishes every night not yet published
    gen["publish_and_refresh_s"] = time.perf_counter() - t0
    print(f"  published and refreshed views in {gen['publish_and_refresh_s']:.1f} s", flush=True)
    last = store.query("SELECT max(date) AS d FROM runs").column("d").to_pylist()[0]
    night, start = last.isoformat(), (last - dt.timedelta(days=27)).isoformat()
    sizes = {t: store.query(f"SELECT count(*) AS n FROM {t}").column("n").to_pylist()[0]
             for t in ("detections", "tracks", "counts", "runs")}
    results = {}
    for name, params in REPORT_MACROS.items():
        if not (store.sql_dir / f"{name}.sql").is_file():
            continue
        args_ = params(night, start)
        sql = f"SELECT * FROM {name}({', '.join('?' for _ in args_)})"
        results[name] = time_query(store, sql, args_, args.repeats)
        print(f"  {name:<30} median {results[name]['median_s']:.3f} s  max {results[name]['max_s']:.3f} s")
    for name, (sql, param) in VIEW_QUERIES.items():
        results[name] = time_query(store, sql, [night] if param else None, args.repeats)
        print(f"  {name:<30} median {results[name]['median_s']:.3f} s  max {results[name]['max_s']:.3f} s")
    worst = max(r["max_s"] for r in results.values())
    doc = {
        "benchmark": "store", "when": dt.datetime.now(dt.timezone.utc).isoformat(), "machine": platform.node(),
        "cpu_count": __import__("os").cpu_count(), "season": {"nights": args.nights, "rows": args.rows,
                                                              "sub_regions": args.sub_regions},
        "table_rows": sizes, "generate": gen, "night": night, "window_start": start, "queries": results,
        "load_average_1m_at_end": __import__("os").getloadavg()[0],
        "worst_query_s": worst, "target_s": 1.0, "meets_target": worst < 1.0,
        "command": "nice -n 5 .venv/bin/python benchmarks/bench_store.py " + " ".join(argv or sys.argv[1:]),
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(doc, indent=2, default=str))
    print(f"worst query {worst:.3f} s (target < 1 s); results in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
