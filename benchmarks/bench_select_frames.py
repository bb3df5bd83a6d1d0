"""Fine-tuning on 25 frames picked by ``select-frames`` vs 25 random frames of the same night, several seeds.

A farm rendered in another look (:data:`pepperq.simulate.look.NEW_FARM_LOOK`: other foliage, lamp, fruit
skin and camera) stands in for a new farm. Night 1 is the labelling pool: every 5th frame of each
sub-region is a candidate (what ``select-frames --stride 5`` looks at). Per seed:

- ``selected``: :func:`~pepperq.evaluate.select_frames.pick_frames` with that seed (the shipped model's
  uncertainty, spread over sub-regions and foliage, no near-duplicates);
- ``random``: 25 candidates drawn uniformly with that seed;

each "labelled" from the simulator's truth and fine-tuned from the shipped model with the README recipe for
a fixed number of steps (same training seed for both), then scored on night 2 (held out: another night of
the same rows, every 6th frame): the paper's F1@0.4 (P = R) and quality accuracy. Results:
``benchmarks/results/select_frames.json``.

    nice -n 10 .venv/bin/python benchmarks/bench_select_frames.py [--seeds 0 1 2] [--steps 120] [--frames 25]
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "benchmarks" / "results" / "select_frames.json"
sys.path.insert(0, str(ROOT))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--frames", type=int, default=25, help="frames to label per run (default 25)")
    p.add_argument("--steps", type=int, default=120, help="fine-tuning steps per run (default 120)")
    p.add_argument("--max-minutes", type=float, default=5.0, help="cap per fine-tuning run (default 5)")
    p.add_argument("--rows", type=int, default=3)
    p.add_argument("--sub-regions", type=int, default=2)
    p.add_argument("--frames-per-sub-region", type=int, default=60)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, default=OUT)
    p.add_argument("--append", action="store_true",
                   help="keep the runs already in --out (same setup; e.g. more seeds in a second bounded job)")
    args = p.parse_args(argv)

    import numpy as np
    import torch

    torch.set_flush_denormal(True)
    from pepperq.detect import load_detector
    from pepperq.evaluate.farm_loop import finetune, heldout_f1, truth_coco
    from pepperq.evaluate.select_frames import SelectionSettings, night_candidates, pick_frames
    from pepperq.simulate import FarmSpec, simulate_farm
    from pepperq.simulate.coco import export_coco
    from pepperq.simulate.look import NEW_FARM_LOOK, restyle_captures

    t_all = time.monotonic()
    start = dt.date(2026, 12, 1)
    nights = [start.isoformat(), (start + dt.timedelta(days=1)).isoformat()]
    with tempfile.TemporaryDirectory(prefix="bench_select_") as tmp:
        tmp = Path(tmp)
        spec = FarmSpec(seed=21, start_date=start, days=2, rows=tuple(f"row-{i + 1:02d}" for i in range(args.rows)),
                        sub_regions_per_row=args.sub_regions, frames_per_sub_region=args.frames_per_sub_region,
                        foliage=("dense", "sparse"))
        simulate_farm(tmp / "captures", spec)
        restyle_captures(tmp / "captures", NEW_FARM_LOOK)
        held = export_coco(tmp / "captures", tmp / "heldout", every_nth_frame=6, dates=[nights[1]])
        baseline = heldout_f1(None, held, held.parent, args.threads)
        print(f"shipped model on the held-out night: F1 {100 * baseline['f1']:.1f}, quality "
              f"{baseline['quality_accuracy']:.1f} % ({baseline['images']} frames)", flush=True)
        det = load_detector(None, num_threads=args.threads)
        base_settings = SelectionSettings(n=args.frames, stride=5, min_gap_frames=10)
        cands = night_candidates(tmp / "captures", nights[0], det, base_settings)
        runs = []
        if args.append and args.out.is_file():
            old = json.loads(args.out.read_text(encoding="utf-8"))
            runs = [r for r in old["runs"] if r["seed"] not in args.seeds]
            print(f"kept {len(runs)} run(s) of seeds {sorted({r['seed'] for r in runs})} from {args.out}", flush=True)
        for seed in args.seeds:
            s = SelectionSettings(n=args.frames, stride=5, min_gap_frames=10, seed=seed)
            picks = {"selected": [c.name for c in pick_frames(cands, s)],
                     "random": [cands[i].name for i in
                                np.random.default_rng(seed).choice(len(cands), args.frames, replace=False)]}
            for how, names in picks.items():
                d = tmp / f"{how}_{seed}"
                coco = truth_coco(tmp / "captures", names, d / "data", stride=5, dates=[nights[0]])
                boxes = len(json.loads(coco.read_text())["annotations"])
                ft = finetune(coco, coco.parent, d / "run", steps=args.steps, seed=seed, threads=args.threads,
                              max_minutes=args.max_minutes, name=f"bench_{how}_{seed}")
                score = heldout_f1(ft["model"], held, held.parent, args.threads)
                per_sr = {}
                for n in names:
                    key = "_".join(n.split("_")[1:3])
                    per_sr[key] = per_sr.get(key, 0) + 1
                runs.append({"seed": seed, "frames": how, "labelled_boxes": boxes, "steps": ft["steps"],
                             "train_s": ft["wall_s"], "f1": score["f1"], "quality_accuracy": score["quality_accuracy"],
                             "frames_per_sub_region": per_sr})
                print(f"seed {seed} {how:8s}: {boxes} boxes in {len(names)} frames, {ft['steps']} steps in "
                      f"{ft['wall_s']:.0f} s -> F1 {100 * score['f1']:.1f}, quality {score['quality_accuracy']:.1f} %",
                      flush=True)
                args.out.parent.mkdir(parents=True, exist_ok=True)
                _write(args, baseline, runs, len(cands), time.monotonic() - t_all, partial=True)
        _write(args, baseline, runs, len(cands), time.monotonic() - t_all, partial=False)
    summary = _summary(runs)
    for how in ("selected", "random"):
        s = summary[how]
        print(f"{how:8s}: mean F1 {100 * s['mean_f1']:.1f} over seeds {s['seeds']} (min {100 * s['min_f1']:.1f}, "
              f"max {100 * s['max_f1']:.1f}); mean quality {s['mean_quality_accuracy']:.1f} %")
    print(f"results -> {args.out}")
    return 0


def _summary(runs: list[dict]) -> dict:
    out = {}
    for how in ("selected", "random"):
        rs = [r for r in runs if r["frames"] == how]
        if rs:
            f1 = [r["f1"] for r in rs]
            out[how] = {"seeds": [r["seed"] for r in rs], "mean_f1": round(statistics.mean(f1), 4),
                        "min_f1": min(f1), "max_f1": max(f1),
                        "mean_quality_accuracy": round(statistics.mean(r["quality_accuracy"] for r in rs), 2),
                        "mean_labelled_boxes": round(statistics.mean(r["labelled_boxes"] for r in rs), 1)}
    sel = {r["seed"]: r["f1"] for r in runs if r["frames"] == "selected"}
    rnd = {r["seed"]: r["f1"] for r in runs if r["frames"] == "random"}
    both = sorted(set(sel) & set(rnd))
    if both:
        out["selected_minus_random_f1_per_seed"] = {str(s): round(sel[s] - rnd[s], 4) for s in both}
        out["selected_wins"] = sum(sel[s] > rnd[s] for s in both)
    return out


def _write(args, baseline, runs, n_cands, wall_s, partial: bool) -> None:
    doc = {
        "benchmark": "bench_select_frames.py",
        "command": "benchmarks/bench_select_frames.py " + " ".join(sys.argv[1:]),
        "measured_at": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "host": {"machine": platform.machine(), "python": platform.python_version(), "torch_threads": args.threads},
        "setup": {"farm": "FarmSpec(seed=21), 2 nights, NEW_FARM_LOOK", "rows": args.rows,
                  "sub_regions_per_row": args.sub_regions, "frames_per_sub_region": args.frames_per_sub_region,
                  "pool": "night 1, every 5th frame", "candidates": n_cands, "frames_labelled": args.frames,
                  "held_out": "night 2, every 6th frame", "recipe": "init shipped, lr 2e-4, warmup 20, "
                  "freeze-backbone 40 steps, crop 256, batch 4, no validation split", "steps": args.steps,
                  "max_minutes_per_run": args.max_minutes},
        "shipped_model_heldout": baseline,
        "runs": runs,
        "summary": _summary(runs),
        "partial": partial,
        "wall_s": round(wall_s, 1),
    }
    args.out.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")


if __name__ == "__main__":
    sys.exit(main())
