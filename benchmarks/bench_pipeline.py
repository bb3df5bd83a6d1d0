"""Pipeline benchmark: orchestration overhead, throughput, and peak memory against sequence length.

1. A simulated night (``--rows`` x ``--sub-regions`` x ``--frames`` frames, 640x480) is processed
   (a) by calling the library directly, sequentially (plan, every sub-region, views, report), and
   (b) by the Prefect ``nightly`` flow (ephemeral server, already warm) with 1 and with 2 parallel
   sub-regions. Overhead per sub-region = (flow with 1 worker - direct) / sub-regions.
2. Peak memory: one sub-region of ``--short`` and of ``--long`` frames (320x240), each processed in
   a fresh subprocess; peak RSS (``ru_maxrss``) and the Python heap peak (tracemalloc) compared.

The detector is the ground-truth oracle, so detection is cheap and the measured overhead is the
orchestration's own. Results go to ``benchmarks/results/pipeline.json``.

    nice -n 5 .venv/bin/python benchmarks/bench_pipeline.py
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")

DATE = dt.date(2026, 12, 1)

MEMORY_CHILD = r"""
import json, resource, sys, time, tracemalloc
sys.path.insert(0, {repo!r})
from pepperq import pipeline
import pepperq.track, pepperq.evaluate.oracle  # imports before the baseline
rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
tracemalloc.start()
t0 = time.perf_counter()
res = pipeline.run_sub_region({captures!r}, {date!r}, "row-01", "sub-01", {store!r}, model="oracle", batch_size=8)
wall = time.perf_counter() - t0
_, peak = tracemalloc.get_traced_memory()
rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({{"frames": res["frames_read"], "tracks": res["num_tracks"], "detections": res["num_detections"],
                  "peak_rss_mb": rss1 / 1024, "rss_before_mb": rss0 / 1024, "heap_peak_mb": peak / 2**20,
                  "wall_s": wall, "fps": res["frames_read"] / wall}}))
"""


def simulate(captures: Path, rows: int, sub_regions: int, frames: int, frame_size: tuple[int, int]) -> list:
    from pepperq.simulate import FarmSpec, simulate_farm

    marker = captures / f".spec-{rows}-{sub_regions}-{frames}-{frame_size[0]}x{frame_size[1]}"
    spec = FarmSpec(seed=1, start_date=DATE, days=1, rows=tuple(f"row-{i + 1:02d}" for i in range(rows)),
                    sub_regions_per_row=sub_regions, frames_per_sub_region=frames, frame_size=frame_size)
    if not marker.exists():
        shutil.rmtree(captures, ignore_errors=True)
        t0 = time.perf_counter()
        simulate_farm(captures, spec)
        print(f"  simulated {rows * sub_regions} x {frames} frames in {time.perf_counter() - t0:.0f} s", flush=True)
        marker.touch()
    return [(r, s) for r in spec.rows for s in spec.sub_regions]


def direct_night(captures: Path, store: Path, items: list) -> dict:
    from pepperq import pipeline

    shutil.rmtree(store, ignore_errors=True)
    t0 = time.perf_counter()
    plan = pipeline.plan_night(captures, DATE.isoformat(), store, night_run_id="direct")
    t_process = time.perf_counter()
    # publish=False: like the flow, publish the night once, in the refresh step.
    results = [pipeline.run_sub_region(captures, DATE.isoformat(), v["row"], v["sub_region"], store, model="oracle",
                                       night_run_id="direct", publish=False) for v in plan["valid"]]
    t_process = time.perf_counter() - t_process
    pipeline.refresh_store(store)
    summary = pipeline.summarise_night(store, DATE.isoformat(), "direct", results, [], captures=captures)
    wall = time.perf_counter() - t0
    frames = sum(r["frames_read"] for r in results)
    return {"wall_s": wall, "process_s": t_process, "frames": frames, "fps": frames / wall,
            "library_work_s": sum(r["durations_s"]["total_s"] for r in results), "status": summary["status"],
            "fruit": sum(r["total"] for r in summary["rows"])}


def flow_night(captures: Path, store: Path, max_parallel: int) -> dict:
    from flows.nightly import NightParameters, nightly

    shutil.rmtree(store, ignore_errors=True)
    t0 = time.perf_counter()
    params = NightParameters(captures=str(captures), store=str(store), model="oracle", max_parallel=max_parallel)
    state = nightly(date=DATE.isoformat(), params=params, return_state=True)
    wall = time.perf_counter() - t0
    summary = state.result(raise_on_failure=False)
    return {"wall_s": wall, "frames": summary["frames_read"], "fps": summary["frames_read"] / wall,
            "library_work_s": summary["processing_s"], "status": summary["status"],
            "fruit": sum(r["total"] for r in summary["rows"]), "max_parallel": max_parallel}


def memory_run(captures: Path, store: Path) -> dict:
    shutil.rmtree(store, ignore_errors=True)
    code = MEMORY_CHILD.format(repo=str(REPO), captures=str(captures), date=DATE.isoformat(), store=str(store))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--work", default="/tmp/pepperq-bench-pipeline")
    p.add_argument("--rows", type=int, default=2)
    p.add_argument("--sub-regions", type=int, default=2)
    p.add_argument("--frames", type=int, default=150)
    p.add_argument("--short", type=int, default=500)
    p.add_argument("--long", type=int, default=5000)
    p.add_argument("--skip-memory", action="store_true")
    p.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "pipeline.json"))
    args = p.parse_args(argv)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    doc: dict = {"benchmark": "pipeline", "when": dt.datetime.now(dt.timezone.utc).isoformat(),
                 "machine": platform.node(), "cpu_count": os.cpu_count(), "detector": "ground-truth oracle",
                 "command": "nice -n 5 .venv/bin/python benchmarks/bench_pipeline.py " + " ".join(argv or sys.argv[1:])}

    print("1. orchestration overhead and throughput", flush=True)
    captures = work / "night"
    items = simulate(captures, args.rows, args.sub_regions, args.frames, (640, 480))
    n = len(items)
    from flows.nightly import NightParameters, nightly

    t0 = time.perf_counter()
    nightly(date=DATE.isoformat(), params=NightParameters(captures=str(captures), store=str(work / "warmup-store"),
                                                          model="oracle"), return_state=True)
    doc["flow_warmup_s"] = time.perf_counter() - t0  # ephemeral server start + first-run imports
    direct = direct_night(captures, work / "store-direct", items)
    flow1 = flow_night(captures, work / "store-flow1", 1)
    flow2 = flow_night(captures, work / "store-flow2", 2)
    overhead = (flow1["wall_s"] - direct["wall_s"]) / n
    doc["night"] = {"sub_regions": n, "frames_per_sub_region": args.frames, "frame_size": [640, 480],
                    "direct_sequential": direct, "flow_1_worker": flow1, "flow_2_workers": flow2,
                    "overhead_per_sub_region_s": overhead, "overhead_target_s": 1.0,
                    "meets_overhead_target": overhead < 1.0,
                    "same_fruit_count": direct["fruit"] == flow1["fruit"] == flow2["fruit"]}
    print(f"  direct {direct['wall_s']:.2f} s ({direct['fps']:.0f} frames/s); flow x1 {flow1['wall_s']:.2f} s "
          f"({flow1['fps']:.0f} frames/s); flow x2 {flow2['wall_s']:.2f} s ({flow2['fps']:.0f} frames/s); "
          f"overhead {overhead:.3f} s per sub-region", flush=True)

    if args.skip_memory and Path(args.out).is_file():
        previous = json.loads(Path(args.out).read_text())
        if "memory" in previous:
            doc["memory"] = previous["memory"] | {"from_run": previous.get("when")}
    if not args.skip_memory:
        print("2. peak memory against sequence length", flush=True)
        mem = {}
        for frames in (args.short, args.long):
            cap = work / f"seq-{frames}"
            simulate(cap, 1, 1, frames, (320, 240))
            mem[frames] = memory_run(cap, work / f"store-seq-{frames}")
            print(f"  {frames} frames: peak RSS {mem[frames]['peak_rss_mb']:.1f} MB, heap peak "
                  f"{mem[frames]['heap_peak_mb']:.1f} MB, {mem[frames]['fps']:.0f} frames/s", flush=True)
        short, long = mem[args.short], mem[args.long]
        ratio = long["peak_rss_mb"] / short["peak_rss_mb"]
        doc["memory"] = {"runs": {str(k): v for k, v in mem.items()}, "peak_rss_ratio_long_over_short": ratio,
                         "heap_peak_ratio_long_over_short": long["heap_peak_mb"] / short["heap_peak_mb"],
                         "target_ratio_max": 1.10, "meets_target": ratio <= 1.10}
        print(f"  peak RSS ratio {args.long}/{args.short} frames = {ratio:.3f} (target <= 1.10)", flush=True)

    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(doc, indent=2, default=str))
    print(f"results in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
