"""Tuning the tracker on a new farm's hand counts: count error on the farm's other sub-regions, before and after.

Issue 17's target: on a farm rendered differently from the training farms, hand counts of 10 sub-regions bring
the total count error on the other sub-regions to <= 3 %. The farm:

- ``pepperq simulate`` with a seed no training, tuning or validation farm used, and ``medium`` foliage every
  night (the model's training, tuning and validation farms alternate ``dense`` and ``sparse`` nights);
- every frame then re-graded (:func:`regrade`): darker, warmer light (gain, gamma, white balance), foliage hue
  pushed towards yellow-green and colours less saturated (paler fruit). A global grade of the rendered frame:
  it changes the light and the colours of fruit and leaves alike, not the fruit's shape or the sprites.

The shipped model counts every sub-region (its detections are cached under ``--work``) with the tracker settings
tuned for it (the model card's ``tracker`` table: the "before"). A simulated scout counts 10 sub-regions
(seeded pick over rows and nights) by hand: the simulator's true counts with a scout's noise (each fruit missed
with ``--scout-miss``, counted twice with ``--scout-double``, put in a neighbouring quality with
``--scout-confuse``). :func:`pepperq.evaluate.hand_counts.tune_on_hand_counts` tunes on those hand counts only
(the ``hand_counts`` grid; 3 of the 10 held out inside the tuning, whose recommendation is adopted), and
both settings are scored on the other sub-regions against the simulator's truth. Usage::

    .venv/bin/python benchmarks/bench_hand_counts.py [--work DIR] [--rows 4 --sub-regions 4 --days 2]

Writes ``benchmarks/results/hand_counts.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import json
import os
import platform
import random
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "benchmarks" / "results" / "hand_counts.json"


@dataclasses.dataclass(frozen=True)
class Look:
    """A global re-grade of rendered frames: another light and colour of the crop."""

    gain: float = 0.78  # darker
    gamma: float = 1.15  # deeper shadows
    white_balance_bgr: tuple[float, float, float] = (0.86, 1.0, 1.08)  # warmer (sodium-lamp-like)
    hue_shift: int = -6  # OpenCV hue units (degrees / 2): greens towards yellow-green, reds towards orange
    saturation: float = 0.8  # paler fruit and leaves


#: ``--look``: the default grade, and a harsher one (dim, orange light, washed-out colours).
LOOKS = {"regraded": Look(),
         "harsh": Look(gain=0.6, gamma=1.3, white_balance_bgr=(0.72, 1.0, 1.15), hue_shift=-10, saturation=0.6)}


def regrade(img: np.ndarray, look: Look) -> np.ndarray:
    """``img`` (BGR uint8) under ``look``."""
    x = img.astype(np.float32) / 255.0
    x = np.clip(x * np.asarray(look.white_balance_bgr, np.float32) * look.gain, 0.0, 1.0) ** look.gamma
    hsv = cv2.cvtColor((x * 255.0 + 0.5).astype(np.uint8), cv2.COLOR_BGR2HSV)
    hsv[..., 0] = ((hsv[..., 0].astype(np.int16) + look.hue_shift) % 180).astype(np.uint8)
    hsv[..., 1] = np.clip(hsv[..., 1].astype(np.float32) * look.saturation, 0, 255).astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)


def regrade_farm(captures: Path, look: Look) -> int:
    n = 0
    for path in sorted(captures.glob("*/*/*/frames/*.jpg")):
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        cv2.imwrite(str(path), regrade(img, look), [cv2.IMWRITE_JPEG_QUALITY, 90])
        n += 1
    return n


def scout_counts(truth: dict[str, int], qualities: tuple[str, ...], rng: random.Random, miss: float,
                 double: float, confuse: float) -> dict[str, int]:
    """A scout's count of a sub-region whose true counts are ``truth``."""
    out = {q: 0 for q in qualities}
    for qi, q in enumerate(qualities):
        for _ in range(int(truth.get(q, 0))):
            if rng.random() < miss:
                continue
            seen = qi
            if rng.random() < confuse:
                seen = min(len(qualities) - 1, max(0, qi + rng.choice((-1, 1))))
            out[qualities[seen]] += 2 if rng.random() < double else 1
    return out


def pick(keys: list[tuple[str, str, str]], n: int, seed: int) -> list[tuple[str, str, str]]:
    """``n`` sub-regions spread over nights and rows: round-robin over (night, row), seeded order inside."""
    rng = random.Random(seed)
    groups: dict[tuple[str, str], list] = {}
    for k in keys:
        groups.setdefault(k[:2], []).append(k)
    for g in groups.values():
        rng.shuffle(g)
    order = list(groups)
    rng.shuffle(order)
    out: list = []
    while len(out) < n and any(groups.values()):
        for g in order:
            if groups[g] and len(out) < n:
                out.append(groups[g].pop())
    return sorted(out)


def summary_of(table) -> dict:
    s = table.summary()
    out = {k: s[k] for k in ("total_error_pct", "quality_error_pct", "mean_abs_sub_region_total_error_pct",
                             "estimated_total", "gt_total")}
    out["total_signed_error_pct"] = 100.0 * (s["estimated_total"] - s["gt_total"]) / s["gt_total"] if s["gt_total"] else None
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=None, help="keep the farm and detections here (default: temp)")
    ap.add_argument("--seed", type=int, default=71, help="farm seed (training/tuning/validation used 31-52)")
    ap.add_argument("--rows", type=int, default=4)
    ap.add_argument("--sub-regions", type=int, default=4)
    ap.add_argument("--days", type=int, default=2)
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--hand-counted", type=int, default=10)
    ap.add_argument("--pick-seed", type=int, default=0)
    ap.add_argument("--scout-miss", type=float, default=0.03)
    ap.add_argument("--scout-double", type=float, default=0.01)
    ap.add_argument("--scout-confuse", type=float, default=0.05)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--look", choices=sorted(LOOKS), default="regraded", help="the re-grade of the frames")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()

    import torch

    torch.set_flush_denormal(True)
    from pepperq.detect import load_detector
    from pepperq.evaluate.counting import evaluate_counts, load_sequences
    from pepperq.evaluate.grids import TUNING_GRIDS
    from pepperq.evaluate.hand_counts import hand_count_sequences, tune_on_hand_counts
    from pepperq.pipeline import model_tracker_settings
    from pepperq.simulate.spec import FarmSpec
    from pepperq.simulate.writer import simulate_farm

    t0 = time.time()
    work = args.work or Path(tempfile.mkdtemp(prefix="bench-hand-counts-"))
    captures, cache = work / "captures", work / "detections"
    look = LOOKS[args.look]
    spec = FarmSpec(seed=args.seed, start_date=dt.date(2026, 11, 14), days=args.days,
                    rows=tuple(f"row-{k + 1:02d}" for k in range(args.rows)), sub_regions_per_row=args.sub_regions,
                    frames_per_sub_region=args.frames, foliage=("medium",))
    done = work / "farm.done"
    if not done.is_file():
        simulate_farm(captures, spec)
        frames = regrade_farm(captures, look)
        done.write_text(json.dumps({"frames": frames}))
    t_farm = time.time() - t0

    detector = load_detector(None, num_threads=args.threads)
    qualities = detector.qualities
    base = model_tracker_settings(None).config
    seqs = load_sequences(captures, qualities, "model", detector=detector, detections_cache=cache)
    t_detect = time.time() - t0 - t_farm
    by_key = {(s.ref.date.isoformat(), s.ref.row, s.ref.sub_region): s for s in seqs}
    counted = pick(sorted(by_key), args.hand_counted, args.pick_seed)
    rng = random.Random(args.pick_seed)
    hand = {k: scout_counts(by_key[k].ground_truth.counts, qualities.names, rng, args.scout_miss,
                            args.scout_double, args.scout_confuse) for k in counted}
    hand_seqs = hand_count_sequences(hand, captures, qualities, "model", detector, cache)
    result = tune_on_hand_counts(hand_seqs, base, qualities, TUNING_GRIDS["hand_counts"], workers=args.workers)
    tuned = type(base)(**result["recommended_config"])
    best = type(base)(**result["best_config"])
    others = [s for k, s in sorted(by_key.items()) if k not in hand]
    before = summary_of(evaluate_counts(others, base, qualities))
    after = summary_of(evaluate_counts(others, tuned, qualities))
    after_best = summary_of(evaluate_counts(others, best, qualities))
    scout_err = 100.0 * (sum(sum(h.values()) for h in hand.values())
                         - sum(sum(by_key[k].ground_truth.counts.values()) for k in hand)) / max(
        1, sum(sum(by_key[k].ground_truth.counts.values()) for k in hand))
    doc = {
        "benchmark": "tracker tuned on 10 hand-counted sub-regions of a differently rendered farm",
        "command": "python benchmarks/bench_hand_counts.py " + " ".join(
            f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if k not in ("work", "out")),
        "date_utc": dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "load_avg_1m": os.getloadavg()[0]},
        "farm": {"spec": {k: (list(v) if isinstance(v, tuple) else str(v) if isinstance(v, dt.date) else v)
                          for k, v in dataclasses.asdict(spec).items()},
                 "look": dataclasses.asdict(look), "sub_regions": len(by_key),
                 "true_total": int(sum(sum(s.ground_truth.counts.values()) for s in seqs))},
        "model": f"{detector.name} {detector.version}",
        "hand_counted": ["/".join(k) for k in counted],
        "scout": {"miss": args.scout_miss, "double": args.scout_double, "confuse": args.scout_confuse,
                  "total_error_vs_truth_pct": scout_err},
        "tuning": {k: result[k] for k in ("train", "held_out", "before", "after", "recommendation", "grid_points")},
        "settings_before": dataclasses.asdict(base),
        "settings_after": result["recommended_config"],
        "other_sub_regions": len(others),
        "before": before,
        "after": after,
        "after_best_of_grid": after_best,
        "target_total_error_pct": 3.0,
        "met": abs(after["total_error_pct"]) <= 3.0,
        "seconds": {"farm": round(t_farm, 1), "detect": round(t_detect, 1), "total": round(time.time() - t0, 1)},
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=1, default=str) + "\n")
    print(f"{len(others)} other sub-regions: total count error before {before['total_error_pct']:.2f} % "
          f"(mean |sub-region| {before['mean_abs_sub_region_total_error_pct']:.1f} %), after "
          f"{after['total_error_pct']:.2f} % ({after['mean_abs_sub_region_total_error_pct']:.1f} %); "
          f"{result['recommendation']}; wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
