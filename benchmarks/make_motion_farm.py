"""Render a motion farm for the tracker sweep: one captures folder per speed (fruit widths/frame) x frame rate.

Run (the issue-15 sweep, both foliages, ~15 min of one core at 640x480):

    nice -n 10 .venv/bin/python benchmarks/make_motion_farm.py --out /tmp/motion-farm \\
        --speeds 0.2,0.5,1.0,1.5 --fps 30,15,10,5

One cell only (speed 1.0 fruit widths per frame at 10 fps):

    .venv/bin/python benchmarks/make_motion_farm.py --out /tmp/motion-farm --speeds 1.0 --fps 10

Each cell ``<out>/s1.00_fps10/`` is an ordinary captures folder (``<date>/<row>/<sub>/`` with manifest.json,
frames, depth/, odometry.csv, ground_truth/); ``<out>/index.json`` lists the cells with their true totals.
Every cell films the same plants (same seed, same sub-region length in metres). Use a seed you did not tune on.
"""

from __future__ import annotations

import argparse
import datetime as dt
import logging
import sys
import time

from pepperq.simulate.camera import MotionSpec
from pepperq.simulate.spec import FarmSpec
from pepperq.simulate.sweep import write_motion_farm


def _floats(text: str) -> list[float]:
    try:
        return [float(p) for p in text.split(",") if p.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="folder for the cells and index.json")
    p.add_argument("--speeds", type=_floats, default=[0.2, 0.5, 1.0, 1.5], help="fruit widths per frame")
    p.add_argument("--fps", type=_floats, default=[30.0, 15.0, 10.0, 5.0], help="frame rates (Hz)")
    p.add_argument("--seed", type=int, default=1501)
    p.add_argument("--start-date", type=dt.date.fromisoformat, default=dt.date(2026, 11, 1))
    p.add_argument("--rows", type=int, default=2)
    p.add_argument("--sub-regions", type=int, default=1)
    p.add_argument("--sub-region-m", type=float, default=3.0, help="metres of row per sub-region")
    p.add_argument("--foliage", default="dense,sparse", help="one night per foliage level")
    p.add_argument("--size", default="640x480")
    p.add_argument("--speed-variation", type=float, default=MotionSpec().speed_variation)
    p.add_argument("--stops", type=float, default=MotionSpec().stops_per_capture)
    p.add_argument("--drop-rate", type=float, default=MotionSpec().drop_rate)
    p.add_argument("--shake", type=float, default=MotionSpec().shake)
    p.add_argument("--depth-spread", type=float, default=MotionSpec().depth_spread)
    p.add_argument("--exposure-ms", type=float, default=None,
                   help="fixed exposure (motion blur grows with speed); default a share of the frame period per night")
    p.add_argument("--no-depth", action="store_true", help="skip the depth PNGs (then no odometry + depth source)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    w, h = (int(v) for v in args.size.lower().split("x"))
    foliage = tuple(x.strip() for x in args.foliage.split(",") if x.strip())
    motion = MotionSpec(speed_variation=args.speed_variation, stops_per_capture=args.stops, drop_rate=args.drop_rate,
                        shake=args.shake, depth_spread=args.depth_spread, exposure_ms=args.exposure_ms)
    base = FarmSpec(seed=args.seed, start_date=args.start_date, days=len(foliage), foliage=foliage,
                    rows=tuple(f"row-{k + 1:02d}" for k in range(args.rows)), sub_regions_per_row=args.sub_regions,
                    frame_size=(w, h), write_depth=not args.no_depth, motion=motion)
    t0 = time.perf_counter()
    doc = write_motion_farm(args.out, base, args.speeds, args.fps, args.sub_region_m)
    print(f"{'cell':<14} {'fw/frame':>8} {'fps':>5} {'m/s':>6} {'frames':>6} {'true':>5}")
    for c in doc["cells"]:
        print(f"{c['name']:<14} {c['speed_fw_per_frame']:>8.2f} {c['fps']:>5g} {c['speed_m_s']:>6.3f} "
              f"{c['frames_per_sub_region']:>6} {c['true_total']:>5}")
    print(f"{len(doc['cells'])} cells in {time.perf_counter() - t0:.0f} s -> {args.out}/index.json")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
