"""Count error on a rendered motion farm: every speed x fps cell of ``make_motion_farm.py``, one column per tracker.

The cells are renderer-2 captures (per-object depth and parallax, shake, speed changes and stops, frame
drops, odometry and depth frames). Each column counts every cell's sub-regions with ground-truth boxes
(``--detections gt``, fruit >= 30 % visible, the counting rule's own threshold) or with a model's
(``--detections model``); the paper tracker plain and with each motion source runs one speed-free setting
(:data:`pepperq.evaluate.motion_sweep.SWEEP_TRACKER`, or ``--farm-config`` / ``--set``), the baselines are
``trackers``' defaults counted by the same rule. Per cell and column: the count against the truth (total
error %), the mean |error| over the sub-regions, and the fruit it got wrong
(:mod:`pepperq.evaluate.fruit_errors`: second tracks of a fruit, fruit with no counted track, counted tracks of
no counted fruit; printed as the third number, the total can hide them by cancelling).

    nice -n 10 .venv/bin/python benchmarks/make_motion_farm.py --out FARM --seed 2212 --rows 2 --sub-regions 2
    nice -n 5 .venv/bin/python benchmarks/bench_motion_farm.py --farm FARM --json benchmarks/results/motion_farm.json

Use a farm whose seed no setting was tuned on.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import json
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _detector(args):
    if args.detections != "model":
        return None
    from pepperq.detect import load_detector

    return load_detector(args.model, num_threads=args.threads)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--farm", required=True, help="make_motion_farm.py's --out folder (with index.json)")
    p.add_argument("--cells", nargs="*", help="only these cells (e.g. s1.00_fps10); default all")
    p.add_argument("--variants", nargs="*", help="columns (default: plain detections odometry auto bytetrack botsort)")
    p.add_argument("--detections", choices=("gt", "model"), default="gt")
    p.add_argument("--model", default=None, help="with --detections model: weights (default: the shipped model)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--detections-cache", default=None, help="with --detections model: keep detections here")
    p.add_argument("--farm-config", default=None, help="tracker settings from this farm TOML (default: the sweep's)")
    p.add_argument("--tracker-json", default=None, help="tune-tracker JSON output (its best_config)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override one tracker setting, as pepperq evaluate-counts --set (TOML value)")
    p.add_argument("--json", default=None, help="write the results here")
    args = p.parse_args(argv)

    from pepperq.config import ConfigError
    from pepperq.evaluate.cli import tracker_config
    from pepperq.evaluate.counting import capture_qualities, load_sequences, run_tracker
    from pepperq.evaluate.fruit_errors import FruitErrors, fruit_errors
    from pepperq.evaluate.motion_sweep import SWEEP_TRACKER, variants

    farm = Path(args.farm)
    try:
        index = json.loads((farm / "index.json").read_text(encoding="utf-8"))
        cells = index["cells"]
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as exc:
        p.error(f"{farm / 'index.json'}: not a make_motion_farm.py index ({exc})")
    known = [c["name"] for c in cells]
    missing = sorted(set(args.cells or ()) - set(known))
    if missing:
        p.error(f"--cells: {missing} not in {farm / 'index.json'} (it has {known})")
    absent = [str(farm / c["captures"]) for c in cells if (not args.cells or c["name"] in args.cells)
              and not (farm / c["captures"]).is_dir()]
    if absent:
        p.error(f"{farm / 'index.json'} lists cells whose captures are not there: {absent}")
    try:
        base = tracker_config(args, default=SWEEP_TRACKER)
    except ConfigError as exc:
        p.error(str(exc))
    cols = variants(base)
    names = list(args.variants) if args.variants else ["plain", "detections", "odometry", "auto", "bytetrack",
                                                       "botsort"]
    unknown = sorted(set(names) - set(cols))
    if unknown:
        p.error(f"--variants: unknown {unknown}; choose from {list(cols)}")
    detector = _detector(args)
    doc = {"benchmark": "motion_farm", "when": dt.datetime.now(dt.timezone.utc).isoformat(),
           "command": "benchmarks/bench_motion_farm.py " + " ".join(argv if argv is not None else sys.argv[1:]),
           "farm": str(farm), "farm_spec": index.get("spec"), "detections": args.detections,
           "tracker_config": json.loads(json.dumps(dataclasses.asdict(base))), "variants": names, "cells": [],
           "load_average_before": os.getloadavg()}
    head = f"{'cell':<13}{'truth':>6}" + "".join(f"{n:>19}" for n in names)
    print(f"count error % total (mean |sub-region| %), {args.detections} boxes; settings: "
          f"{'farm config' if args.farm_config else 'SWEEP_TRACKER'} {args.set or ''}")
    print(head)
    for cell in cells:
        if args.cells and cell["name"] not in args.cells:
            continue
        path = farm / cell["captures"]
        q = capture_qualities([path])
        need_images = any(cols[n][1].motion_needs_images or cols[n][0] == "botsort" for n in names)
        seqs = load_sequences(path, q, args.detections, with_images=need_images, with_cameras=True,
                              detector=detector, detections_cache=args.detections_cache)
        truth = [len(s.ground_truth.counted_ids) for s in seqs]
        row = {"cell": cell["name"], "speed_fw_per_frame": cell["speed_fw_per_frame"], "fps": cell["fps"],
               "truth": int(sum(truth)), "sub_regions": len(seqs), "counts": {}, "error_pct": {},
               "mean_abs_sub_region_error_pct": {}, "fruit_errors": {}, "tracker_seconds": {}}
        for name in names:
            tracker, cfg = cols[name]
            t0 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # the baselines' deprecation chatter
                runs = [run_tracker(s, cfg, q, tracker=tracker) for s in seqs]
            row["tracker_seconds"][name] = round(time.perf_counter() - t0, 2)
            est = [sum(1 for t in tracks if t.counted) for tracks in runs]
            row["fruit_errors"][name] = sum((fruit_errors(s.ground_truth, tracks) for s, tracks in zip(seqs, runs)),
                                            FruitErrors()).as_dict()
            row["counts"][name] = int(sum(est))
            row["error_pct"][name] = round(100.0 * (sum(est) - sum(truth)) / max(sum(truth), 1), 2)
            row["mean_abs_sub_region_error_pct"][name] = round(float(np.mean(
                [100.0 * abs(e - g) / max(g, 1) for e, g in zip(est, truth)])), 2)
        doc["cells"].append(row)
        print(f"{row['cell']:<13}{row['truth']:>6}" + "".join(
            f"{row['error_pct'][n]:>+8.1f} ({row['mean_abs_sub_region_error_pct'][n]:>4.1f}) {row['fruit_errors'][n]['wrong']:>3}"
            for n in names), flush=True)
        if args.json:
            Path(args.json).write_text(json.dumps(doc, indent=2))
    worst = {n: max(abs(r["error_pct"][n]) for r in doc["cells"]) for n in names} if doc["cells"] else {}
    doc["max_abs_error_pct"] = worst
    doc["wrong_fruit"] = {n: sum(r["fruit_errors"][n]["wrong"] for r in doc["cells"]) for n in names}
    doc["load_average_after"] = os.getloadavg()
    print(f"{'max |err| %':<19}" + "".join(f"{worst[n]:>19.1f}" for n in names))
    print(f"{'wrong fruit':<19}" + "".join(f"{doc['wrong_fruit'][n]:>19d}" for n in names))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(doc, indent=2))
        print(f"results in {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
