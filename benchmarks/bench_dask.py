"""Dask benchmark: the nightly flow on 1 and 2 single-threaded Dask workers, with the shipped detector.

A simulated night (``--rows`` x ``--sub-regions`` x ``--frames`` frames) runs through
``flows.nightly.nightly`` with ``dask_workers=1`` and ``dask_workers=2`` (a local
``dask.distributed`` cluster of single-threaded processes, each task one torch thread), and, for
reference, on the local thread pool with ``max_parallel=1``. The flow's own temporary Prefect server
is started once before the runs (not counted). Per run: wall time; start-up (flow start to the first
sub-region's start: cluster, worker processes, torch import, Prefect in the workers); per task the
model load (the run's total minus its read/detect/track/write), detect, read, track and write
seconds; the worker pids (the runs' ``host`` field); the counts per row and quality.

``--unfixed`` adds a run of 2 workers not told the flow's API address (the behaviour before issue 18:
each worker process started its own temporary Prefect server).

    nice -n 5 .venv/bin/python benchmarks/bench_dask.py [--frames 480] [--unfixed]

Results go to ``benchmarks/results/dask.json``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import resource
import shutil
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")
os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "180")

DATE = dt.date(2026, 12, 1)


def simulate(captures: Path, rows: int, sub_regions: int, frames: int) -> None:
    from pepperq.simulate import FarmSpec, simulate_farm

    marker = captures / f".spec-{rows}-{sub_regions}-{frames}"
    if not marker.exists():
        shutil.rmtree(captures, ignore_errors=True)
        spec = FarmSpec(seed=1, start_date=DATE, days=1, rows=tuple(f"row-{i + 1:02d}" for i in range(rows)),
                        sub_regions_per_row=sub_regions, frames_per_sub_region=frames)
        t0 = time.perf_counter()
        simulate_farm(captures, spec)
        print(f"  simulated {rows * sub_regions} x {frames} frames in {time.perf_counter() - t0:.0f} s", flush=True)
        marker.touch()


def _cpu_s() -> dict[str, float]:
    """CPU seconds of this process and of its finished children (a local cluster's worker processes)."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return {"flow_process": own.ru_utime + own.ru_stime, "worker_processes": children.ru_utime + children.ru_stime}


def _seconds(a: dt.datetime, b: dt.datetime) -> float:
    return (b - a).total_seconds()


def run_night(captures: Path, store: Path, label: str, **params) -> dict:
    """One nightly run and what it cost, phase by phase."""
    from flows.nightly import NightParameters, nightly
    from pepperq.store import TrackStore

    shutil.rmtree(store, ignore_errors=True)
    cpu0 = _cpu_s()
    t_start = dt.datetime.now(dt.timezone.utc)
    t0 = time.perf_counter()
    state = nightly(date=DATE.isoformat(), params=NightParameters(captures=str(captures), store=str(store),
                                                                 **params), return_state=True)
    wall = time.perf_counter() - t0
    cpu = {k: round(v - cpu0[k], 2) for k, v in _cpu_s().items()}
    summary = state.result(raise_on_failure=False)
    ts = TrackStore(store)
    runs = ts.query("SELECT row, sub_region, host, started_at, finished_at, total_s, read_s, detect_s, track_s, "
                    "write_s FROM runs ORDER BY started_at").to_pylist()
    counts = ts.query("SELECT row, quality_name, sum(count)::INT AS n FROM counts GROUP BY ALL ORDER BY ALL")
    tasks = [{"sub_region": f"{r['row']}/{r['sub_region']}", "host": r["host"],
              "model_load_s": round(r["total_s"] - r["read_s"] - r["detect_s"] - r["track_s"] - r["write_s"], 2),
              **{k: round(r[k], 2) for k in ("total_s", "read_s", "detect_s", "track_s", "write_s")}} for r in runs]
    first = min(r["started_at"] for r in runs).replace(tzinfo=dt.timezone.utc)
    last = max(r["finished_at"] for r in runs).replace(tzinfo=dt.timezone.utc)
    out = {"label": label, "params": params, "status": summary["status"], "wall_s": round(wall, 2),
           "startup_s": round(_seconds(t_start, first), 2), "processing_span_s": round(_seconds(first, last), 2),
           "after_last_task_s": round(wall - _seconds(t_start, last), 2),
           "frames": summary["frames_read"], "fps": round(summary["frames_read"] / wall, 2),
           "worker_pids": sorted({r["host"] for r in runs}), "tasks": tasks, "cpu_s": cpu,
           "load_average_after": os.getloadavg(),
           "counts": {f"{c['row']}/{c['quality_name']}": c["n"] for c in counts.to_pylist()},
           "fruit": sum(c["n"] for c in counts.to_pylist())}
    print(f"  {label}: {wall:.1f} s wall ({out['fps']:.1f} frames/s), start-up {out['startup_s']:.1f} s, "
          f"{len(out['worker_pids'])} process(es), {out['fruit']} fruit, CPU {cpu}; detect per task "
          f"{[t['detect_s'] for t in tasks]} s, model load {[t['model_load_s'] for t in tasks]} s", flush=True)
    return out


def _summarise(doc: dict) -> None:
    """The speed-up of 2 workers over 1 and whether every run counted the same, once both have run."""
    runs = doc["runs"]
    if "dask_1" in runs and "dask_2" in runs:
        doc["speedup_2_over_1_dask_workers"] = round(runs["dask_1"]["wall_s"] / runs["dask_2"]["wall_s"], 3)
        doc["speedup_target"] = 1.7
        doc["two_worker_processes"] = len(runs["dask_2"]["worker_pids"]) == 2
    doc["same_counts"] = len({json.dumps(r["counts"], sort_keys=True) for r in runs.values()}) == 1
    doc["load_average_after"] = os.getloadavg()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--work", default="/tmp/pepperq-bench-dask")
    p.add_argument("--rows", type=int, default=2)
    p.add_argument("--sub-regions", type=int, default=2)
    p.add_argument("--frames", type=int, default=480)
    p.add_argument("--model", default=None, help="default: the shipped detector")
    p.add_argument("--unfixed", action="store_true", help="also run 2 workers without the flow's API address")
    p.add_argument("--skip-thread-pool", action="store_true")
    p.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "dask.json"))
    args = p.parse_args(argv)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    doc: dict = {"benchmark": "dask", "when": dt.datetime.now(dt.timezone.utc).isoformat(), "machine": platform.node(),
                 "cpu_count": os.cpu_count(), "load_average_before": os.getloadavg(),
                 "detector": args.model or "shipped (pepperq/models/parallel_frcnn_pepper)",
                 "command": "nice -n 5 .venv/bin/python benchmarks/bench_dask.py " + " ".join(argv or sys.argv[1:])}
    captures = work / "night"
    simulate(captures, args.rows, args.sub_regions, args.frames)
    doc["night"] = {"sub_regions": args.rows * args.sub_regions, "frames_per_sub_region": args.frames}
    from prefect.client.orchestration import get_client

    t0 = time.perf_counter()
    with get_client(sync_client=True) as client:  # the flow process's temporary server, started once
        client.hello()
    doc["flow_server_start_s"] = round(time.perf_counter() - t0, 2)
    runs: dict = {}
    doc["runs"] = runs

    def record(key: str, label: str, **params) -> None:  # each run's result is written as soon as it is measured
        runs[key] = run_night(captures, work / f"store-{key}", label, model=args.model, **params)
        _summarise(doc)
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(doc, indent=2, default=str))

    if not args.skip_thread_pool:
        record("thread_pool_1", "thread pool, max_parallel=1", max_parallel=1)
    record("dask_1", "1 Dask worker x 1 thread", dask_workers=1)
    record("dask_2", "2 Dask workers x 1 thread", dask_workers=2)
    print(f"  2 workers / 1 worker: {doc['speedup_2_over_1_dask_workers']:.2f}x (target >= 1.7); same counts: "
          f"{doc['same_counts']}; load average before {doc['load_average_before']}, after {doc['load_average_after']}")
    if args.unfixed:
        import flows.nightly

        fixed = flows.nightly._flow_api_url
        flows.nightly._flow_api_url = lambda: None
        try:
            record("dask_2_unfixed", "2 Dask workers, own Prefect servers", dask_workers=2)
        finally:
            flows.nightly._flow_api_url = fixed
    print(f"results in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
