"""``make demo-farm``: the farm's own truth loop on a simulated farm that looks unlike the training farms.

1. simulate a night of a farm in another look (:data:`pepperq.simulate.look.NEW_FARM_LOOK`: other foliage,
   lamp, fruit skin and camera) and run night 1 through the nightly flow with the shipped model;
2. a scout counts ``--hand-counted`` sub-regions by hand (the simulator's truth with a scout's noise:
   each fruit missed with 3 % and counted twice with 1 % probability) -> ``pepperq hand-counts import``;
3. ``pepperq select-frames`` picks ``--label`` frames of night 1 with the shipped model's pre-labels; they are
   "corrected" from the simulator's truth (a person would correct the pre-labels in CVAT / Label Studio);
4. fine-tune the shipped model on them (``pepperq train --init`` recipe), tune its tracker on the hand counts
   (``pepperq tune-tracker --hand-counts``), and ``pepperq models promote`` it, checked on the farm's
   held-out labelled frames (two other rows of the farm, never trained on);
5. rerun night 1 through the same flow with its default parameters: it counts with the promoted model and
   its tuned settings; print the count error before and after on the sub-regions nobody counted by hand.

    python -m flows.demo_farm [--out build/demo-farm] [--rows 4] [--sub-regions 4] [--frames 40]
                              [--hand-counted 10] [--label 25] [--steps 120] [--no-hand-counts]
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import datetime as dt
import json
import logging
import os
import shutil
import sys
import time
from pathlib import Path

__all__ = ["main", "scout_counts"]


def scout_counts(truth: dict[str, int], rng) -> dict[str, int]:
    """A scout's count of one sub-region: each fruit missed with 3 %, counted twice with 1 % probability."""
    out = {}
    for q, n in truth.items():
        missed = int(rng.binomial(n, 0.03))
        twice = int(rng.binomial(n, 0.01))
        out[q] = n - missed + twice
    return out


def _truth(captures: Path, date: str) -> dict[tuple[str, str], dict[str, int]]:
    out = {}
    for f in sorted((captures / date).glob("*/*/ground_truth/counts.json")):
        doc = json.loads(f.read_text(encoding="utf-8"))
        out[(f.parents[2].name, f.parents[1].name)] = {k: int(v) for k, v in doc["counts"].items()}
    return out


def _estimates(store: Path, date: str) -> dict[tuple[str, str], int]:
    from pepperq.store import TrackStore

    rows = TrackStore(store).query(
        "SELECT row, sub_region, sum(count)::BIGINT AS n FROM counts WHERE date = ?::DATE GROUP BY ALL",
        [date]).to_pylist()
    return {(r["row"], r["sub_region"]): int(r["n"]) for r in rows}


def _error(est: dict, truth: dict, keys) -> tuple[int, int, float]:
    e = sum(est.get(k, 0) for k in keys)
    t = sum(sum(truth[k].values()) for k in keys)
    return e, t, (100.0 * (e - t) / t if t else float("nan"))


def _cli(argv: list[str], may_fail: bool = False) -> int:
    from pepperq.cli import main as pepperq

    print(f"$ pepperq {' '.join(argv)}", flush=True)
    code = pepperq(argv)
    if code != 0 and not may_fail:
        raise SystemExit(f"pepperq {argv[0]} failed (exit {code})")
    return code


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m flows.demo_farm", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="build/demo-farm", help="demo folder (replaced)")
    p.add_argument("--rows", type=int, default=4)
    p.add_argument("--sub-regions", type=int, default=4, help="sub-regions per row")
    p.add_argument("--frames", type=int, default=40, help="frames per sub-region")
    p.add_argument("--hand-counted", type=int, default=10, help="sub-regions the scout counts by hand")
    p.add_argument("--label", type=int, default=25, help="frames to select and label")
    p.add_argument("--steps", type=int, default=120, help="fine-tuning steps")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--threads", type=int, default=2, help="torch threads for selection and fine-tuning")
    p.add_argument("--no-hand-counts", action="store_true",
                   help="skip the scout and the tuning on hand counts: the fine-tuned model keeps the settings tuned "
                        "for the shipped model")
    args = p.parse_args(argv)
    if not args.no_hand_counts and args.hand_counted >= args.rows * args.sub_regions:
        p.error("--hand-counted must leave some sub-regions not counted by hand (they measure the error)")
    logging.basicConfig(level=logging.WARNING)
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    # Prefect gives its ephemeral server 20 s to start; on a loaded 2-core machine that is not always enough.
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")
    os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")

    import numpy as np

    from flows.nightly import NightParameters, nightly, tracker_settings_of
    from pepperq.evaluate.farm_loop import finetune, truth_coco
    from pepperq.simulate import FarmSpec, simulate_farm
    from pepperq.simulate.coco import export_coco
    from pepperq.simulate.look import NEW_FARM_LOOK, restyle_captures

    t0 = time.perf_counter()
    out = Path(args.out).absolute()
    if out.exists():
        shutil.rmtree(out)
    captures, store, work = out / "captures", out / "store", out / "work"
    work.mkdir(parents=True)
    start = min(dt.date(2026, 12, 1), dt.date.today() - dt.timedelta(days=1))
    night = start.isoformat()
    spec = FarmSpec(seed=args.seed, start_date=start, days=1, rows=tuple(f"row-{i + 1:02d}" for i in range(args.rows)),
                    sub_regions_per_row=args.sub_regions, frames_per_sub_region=args.frames, foliage=("dense",))
    # The farm's held-out labelled frames: two other rows of the same farm (same look), never trained on.
    held_spec = FarmSpec(seed=args.seed + 1000, start_date=start, days=1, rows=("row-91", "row-92"),
                         sub_regions_per_row=2, frames_per_sub_region=args.frames, foliage=("dense",))
    print(f"1. simulating a farm in another look: {args.rows} rows x {args.sub_regions} sub-regions x {args.frames} "
          f"frames -> {captures} (+ 2 held-out rows)", flush=True)
    simulate_farm(captures, spec)
    restyle_captures(captures, NEW_FARM_LOOK)
    simulate_farm(out / "heldout_captures", held_spec)
    restyle_captures(out / "heldout_captures", NEW_FARM_LOOK)
    params = NightParameters(captures=str(captures), store=str(store), reports_dir=str(out / "reports"),
                             max_parallel=1)
    print(f"   tracker settings: {tracker_settings_of(params).source}", flush=True)

    def run_night(label: str) -> dict:
        t = time.perf_counter()
        state = nightly(date=night, params=params, return_state=True)
        print(f"   night {night} ({label}): {state.name} in {time.perf_counter() - t:.0f} s", flush=True)
        return _estimates(store, night)

    before = run_night("the shipped model")
    truth = _truth(captures, night)
    keys = sorted(truth)
    rng = np.random.default_rng(args.seed)
    counted = sorted(map(tuple, rng.permutation(np.array(keys))[: args.hand_counted].tolist()))
    others = [k for k in keys if k not in counted]

    if args.no_hand_counts:
        print("2. (--no-hand-counts: no scout)", flush=True)
        counted, others = [], keys
    else:
        print(f"2. a scout counts {len(counted)} sub-regions by hand", flush=True)
        qualities = list(next(iter(truth.values())))
        csv_path = work / "hand_counts.csv"
        with csv_path.open("w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow(["date", "row", "sub_region", *qualities, "who", "note"])
            for k in counted:
                c = scout_counts(truth[k], rng)
                w.writerow([night, k[0], k[1], *[c[q] for q in qualities], "demo scout", "simulated"])
        _cli(["hand-counts", "import", str(csv_path), "--store", str(store)])

    print(f"3. select {args.label} frames worth labelling, with the shipped model's pre-labels", flush=True)
    sel = work / "to_label"
    _cli(["select-frames", "--captures", str(captures), "--date", night, "--n", str(args.label), "--out", str(sel),
          "--store", str(store), "--threads", str(args.threads)])
    names = [Path(f["file_name"]).name for f in json.loads((sel / "selection.json").read_text())["frames"]]
    labelled = truth_coco(captures, names, work / "labelled", stride=5, dates=[night])
    print(f"   'corrected' from the simulator's truth: {labelled}", flush=True)

    print(f"4. fine-tune the shipped model on them ({args.steps} steps), tune its tracker on the hand counts, "
          "promote it", flush=True)
    t = time.perf_counter()
    ft = finetune(labelled, labelled.parent, work / "finetune", steps=args.steps, seed=args.seed,
                  threads=args.threads, name="demo_farm_finetuned")
    model = work / "farm_model.safetensors"
    shutil.copyfile(ft["model"], model)
    print(f"   {ft['steps']} steps on {ft['images']} frames in {time.perf_counter() - t:.0f} s -> {model}", flush=True)
    # The grid starts from the settings tuned for the shipped model (its card), not the paper's defaults.
    from pepperq.pipeline import model_tracker_settings

    base = work / "shipped_tracker.json"
    base.write_text(json.dumps({"best_config": dataclasses.asdict(model_tracker_settings(None).config)}))
    tuned = work / "tuned.json"
    if args.no_hand_counts:
        tuned = base
    else:
        _cli(["tune-tracker", "--hand-counts", "--captures", str(captures), "--store", str(store), "--detections",
              "model", "--model", str(model), "--tracker-json", str(base), "--threads", str(args.threads),
              "--json", str(tuned)])
    held = export_coco(out / "heldout_captures", work / "heldout", every_nth_frame=10)
    refused = _cli(["models", "promote", str(model), "--store", str(store), "--coco", str(held), "--images",
                    str(held.parent), "--tracker-json", str(tuned), "--reason",
                    f"fine-tuned on {args.label} selected frames of this farm", "--threads", str(args.threads)],
                   may_fail=True)
    if refused:
        print("   the fine-tuned model was refused: the flow keeps counting with the current model", flush=True)
    _cli(["models", "list", "--store", str(store)])

    print("5. rerun the night with the flow's default parameters (now: the promoted model, its tuned settings)",
          flush=True)
    print(f"   tracker settings: {tracker_settings_of(params).source}", flush=True)
    after = run_night("the promoted model")
    if not args.no_hand_counts:
        _cli(["evaluate-counts", "--hand-counts", "--store", str(store)])

    print()
    print(f"count error against the simulator's truth, night {night}:")
    for label, ks in ((f"{len(others)} sub-regions not counted by hand", others), (f"all {len(keys)}", keys)):
        for when, est in (("before", before), ("after", after)):
            e, tr, pct = _error(est, truth, ks)
            print(f"  {label:<36}{when:<7} estimated {e:>5} vs true {tr:>5}: {pct:+6.1f} %")
    print(f"report: {out / 'reports' / night}")
    print(f"total time {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
