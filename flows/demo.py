"""``make demo``: simulate a small farm for a few nights, run the nightly flow on each, show the counts.

No Prefect server is needed (Prefect's ephemeral mode starts a temporary one for this process).
The detector is the shipped model when ``pepperq.detect.load_detector(None)`` loads, else the
ground-truth oracle (``--model oracle`` / ``--model path/to/weights.safetensors`` to choose).

    python -m flows.demo [--out build/demo] [--nights 3] [--rows 2] [--frames 120] [--reports-dir DIR]

The reports go where the nightly flow puts them, ``<store>/reports/<date>/`` (``build/demo/store/reports/``).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import logging
import os
import sys
import time
from pathlib import Path

__all__ = ["main", "pick_model"]


def pick_model(requested: str) -> str | None:
    """``"auto"`` -> ``None`` (the shipped model) if it loads, else ``"oracle"``; anything else as given."""
    if requested != "auto":
        return requested
    try:
        from pepperq.pipeline import _load_model

        _load_model(None)
        return None
    except (ImportError, FileNotFoundError, ValueError, OSError) as exc:
        print(f"(no shipped detector model: {exc}; using the ground-truth oracle)")
        return "oracle"


def _first_night(nights: int) -> dt.date:
    wanted = dt.date(2026, 12, 1)
    latest = dt.date.today() - dt.timedelta(days=nights)
    return min(wanted, latest)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m flows.demo", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="build/demo", help="demo folder (captures/ and store/)")
    p.add_argument("--nights", type=int, default=3)
    p.add_argument("--rows", type=int, default=2)
    p.add_argument("--sub-regions", type=int, default=2)
    p.add_argument("--frames", type=int, default=120, help="frames per sub-region")
    p.add_argument("--model", default="auto", help="'auto', 'oracle', or a weights file")
    p.add_argument("--max-parallel", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--farm-config", default="configs/farm.toml",
                   help="farm TOML (tracker, labour); '' = the model's tuned tracker settings, default labour")
    p.add_argument("--reports-dir", default=None,
                   help="reports root; a night's reports go to <reports-dir>/<date>/ (default: <out>/store/reports, "
                        "as the nightly flow's <store>/reports)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    # Prefect's temporary server gets 20 s to answer by default; on a busy 2-core machine it took longer (measured).
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")

    from pepperq.simulate import FarmSpec, simulate_farm
    from pepperq.store import TrackStore

    from flows.nightly import NightParameters, nightly, tracker_settings_of

    out = Path(args.out).absolute()
    captures, store = out / "captures", out / "store"
    reports = Path(args.reports_dir).absolute() if args.reports_dir else store / "reports"
    spec = FarmSpec(seed=args.seed, start_date=_first_night(args.nights), days=args.nights,
                    rows=tuple(f"row-{i + 1:02d}" for i in range(args.rows)),
                    sub_regions_per_row=args.sub_regions, frames_per_sub_region=args.frames)
    t0 = time.perf_counter()
    print(f"simulating {args.nights} night(s) x {args.rows} row(s) x {args.sub_regions} sub-region(s) x "
          f"{args.frames} frames into {captures} ...", flush=True)
    refs = simulate_farm(captures, spec)
    print(f"  {len(refs)} sub-region captures in {time.perf_counter() - t0:.1f} s", flush=True)
    model = pick_model(args.model)
    params = NightParameters(captures=str(captures), store=str(store), model=model, max_parallel=args.max_parallel,
                             reports_dir=str(reports), farm_config=args.farm_config or None)
    settings = tracker_settings_of(params)
    print(f"detector: {'the shipped model (pepperq/models/)' if model is None else model}; tracker settings: "
          f"{settings.source}; labour settings: {args.farm_config or 'built-in defaults'}", flush=True)
    statuses = {}
    for day in spec.dates:
        t1 = time.perf_counter()
        state = nightly(date=day.isoformat(), params=params, return_state=True)
        summary = state.result(raise_on_failure=False)
        statuses[day.isoformat()] = summary.get("status", state.name) if isinstance(summary, dict) else state.name
        print(f"night {day}: {state.name} in {time.perf_counter() - t1:.1f} s", flush=True)

    ts = TrackStore(store)
    rows = ts.query(
        "SELECT date, row, quality_name, count FROM quality_by_row_day ORDER BY date, row, quality"
    ).to_pylist()
    truth: dict[tuple[str, str], int] = {}
    for ref in refs:
        counts = json.loads((ref.path / "ground_truth" / "counts.json").read_text(encoding="utf-8"))
        key = (ref.date.isoformat(), ref.row)
        truth[key] = truth.get(key, 0) + int(counts.get("total", sum(counts["counts"].values())))
    table: dict[tuple[str, str], dict[str, int]] = {}
    qualities: list[str] = []
    for r in rows:
        if r["quality_name"] not in qualities:
            qualities.append(r["quality_name"])
        table.setdefault((r["date"].isoformat(), r["row"]), {})[r["quality_name"]] = r["count"]

    print()
    print(f"store:   {store}   (query: pepperq sql \"SELECT * FROM row_day_summary\" --store {store})")
    print(f"reports: {reports}/<date>/")
    for day in spec.dates:
        rdir = reports / day.isoformat()
        entry = next((f for f in ("index.html", "summary.md") if (rdir / f).is_file()), None)
        print(f"  {day}: {rdir / entry if entry else rdir}  [{statuses.get(day.isoformat())}]")
    print()
    header = f"{'date':<12}{'row':<10}" + "".join(f"{q:>8}" for q in qualities) + f"{'total':>8}{'truth':>8}"
    print(header)
    print("-" * len(header))
    for (day, row), c in sorted(table.items()):
        total = sum(c.values())
        print(f"{day:<12}{row:<10}" + "".join(f"{c.get(q, 0):>8}" for q in qualities)
              + f"{total:>8}{truth.get((day, row), 0):>8}")
    print(f"\n(per-row counts from SQL on the store; truth = simulator ground truth) "
          f"total time {time.perf_counter() - t0:.0f} s")
    return 0 if all(s == "complete" for s in statuses.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
