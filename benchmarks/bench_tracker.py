"""Tracker speed: the paper's tracker vs the `trackers` package (ByteTrack, SORT, OC-SORT), same detections.

Also the paper tracker with each motion source (``TrackerConfig.motion``: phase, detections, flow,
odometry, auto) on a synthetic parallax row (``parallax_sequence``, two depths, images and depth
frames made before timing), beside ByteTrack on the same boxes, so every ratio is measured in one run.

Synthetic boxes sliding across a 640x480 frame, ~30 detections per frame, with misses and jitter.
Each tracker runs the whole sequence `--repeats` times, interleaved; the best run is reported (per-frame time).
The baselines get pre-built `supervision.Detections` (their native input), so conversion is not
charged to them; the paper tracker's time includes `finish()` (building the Track objects) and the
compilation-free steady state of its Numba kernel (compiled, or loaded from the cache, before timing).

    .venv/bin/python benchmarks/bench_tracker.py            # writes benchmarks/results/tracker.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
import warnings
from pathlib import Path

import numpy as np


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=600)
    parser.add_argument("--per-frame", type=int, default=30, help="target detections per frame")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "tracker.json")
    args = parser.parse_args()

    import supervision as sv
    from trackers import ByteTrackTracker, OCSORTTracker, SORTTracker

    from pepperq.config import TrackerConfig
    from pepperq.track import PaperTracker
    from pepperq.simulate.detections import synthetic_sequence

    speed = 8.0
    strip = args.frames * speed + 640
    num_fruit = int(round(args.per_frame * strip / 640 * 1.12))  # ~12 % of boxes are cut by the edges / missed
    seq = synthetic_sequence(num_frames=args.frames, num_fruit=num_fruit, speed_px=speed, box_size_px=(30, 50),
                             miss_prob=0.05, jitter_px=1.0, seed=0)
    dets = seq.detections
    mean_n = float(np.mean([len(d) for d in dets]))
    sv_dets = [sv.Detections(xyxy=d.xyxy.copy(), confidence=d.scores.copy()) for d in dets]

    def run_paper(cfg: TrackerConfig, finish: bool = True):
        t = PaperTracker(cfg, frame_size=(640, 480))
        for d in dets:
            t.update(d)
        return len(t.finish()) if finish else None

    def run_baseline(cls):
        t = cls(frame_rate=15.0)
        for d in sv_dets:
            t.update(d)
        return None

    # The motion sources need frames / odometry: a parallax row of the same density, rendered up front.
    from pepperq.simulate.detections import parallax_sequence

    prow = parallax_sequence(num_frames=min(args.frames, 300), fruit_per_frame=args.per_frame, speed_fruit_widths=0.5,
                             fruit_width_px=40.0, fragment_prob=0.05, seed=0)
    p_dets = prow.detections
    p_images = [prow.image(i) for i in range(prow.num_frames)]
    p_cams = [prow.camera(i) for i in range(prow.num_frames)]
    p_sv = [sv.Detections(xyxy=d.xyxy.copy(), confidence=d.scores.copy()) for d in p_dets]
    sources = ("none", "phase", "detections", "flow", "odometry", "auto")
    speed_free = dict(gate_distance=1.0, absorb_fragments=0.8, min_track_visible_frac=0.15, min_track_detections=1,
                      max_unseen_visible_frac=0.15)

    def run_motion(source: str, paper_settings: bool = False, count_rule: str = "centre_line"):
        cfg = TrackerConfig() if paper_settings else TrackerConfig(motion=source, count_rule=count_rule, **speed_free)
        t = PaperTracker(cfg, frame_size=prow.frame_size)
        imgs = cfg.motion_needs_images
        cams = cfg.needs_odometry
        for i, d in enumerate(p_dets):
            t.update(d, p_images[i] if imgs else None, p_cams[i] if cams else None)
        return len(t.finish())

    def run_baseline_parallax(cls):
        t = cls(frame_rate=15.0)
        for d in p_sv:
            t.update(d)

    candidates = {
        "paper": lambda: run_paper(TrackerConfig()),
        "paper (update only)": lambda: run_paper(TrackerConfig(), finish=False),
        "paper+motion": lambda: run_paper(TrackerConfig(motion_compensation=True)),
        "paper+motion+relink": lambda: run_paper(TrackerConfig(motion_compensation=True, relink_max_gap_frames=60)),
        "paper+backward pass": lambda: run_paper(TrackerConfig(backward_min_shared=3)),
        "bytetrack": lambda: run_baseline(ByteTrackTracker),
        "sort": lambda: run_baseline(SORTTracker),
        "ocsort": lambda: run_baseline(OCSORTTracker),
        "parallax: bytetrack": lambda: run_baseline_parallax(ByteTrackTracker),
        "parallax: paper, paper's settings": lambda: run_motion("none", paper_settings=True),
        **{f"parallax: paper motion={m}": (lambda m=m: run_motion(m)) for m in sources},
        # The row-position counting rule reads odometry + depth (each frame's depth subsampled and kept).
        "parallax: paper motion=none, count_rule=row_position": lambda: run_motion("none", count_rule="row_position"),
        "parallax: paper motion=odometry, count_rule=row_position":
            lambda: run_motion("odometry", count_rule="row_position"),
    }
    warnings.simplefilter("ignore")
    run_paper(TrackerConfig())  # compile (or load) the Numba kernels outside the timed rounds
    for m in sources:
        run_motion(m)
    # Interleaved repeats (every tracker once per round) so that load from other processes on the
    # shared machine hits all of them alike; the best round of each is reported.
    best = {name: float("inf") for name in candidates}
    for _ in range(args.repeats):
        for name, fn in candidates.items():
            t0 = time.perf_counter()
            fn()
            best[name] = min(best[name], time.perf_counter() - t0)
    frames_of = {name: (prow.num_frames if name.startswith("parallax") else args.frames) for name in best}
    results = {name: {"seconds": sec, "us_per_frame": 1e6 * sec / frames_of[name]} for name, sec in best.items()}
    for name, r in results.items():
        print(f"{name:<40}{r['us_per_frame']:>10.1f} us/frame")
    speedup = results["bytetrack"]["seconds"] / results["paper"]["seconds"]
    print(f"paper tracker is {speedup:.1f}x faster than trackers' ByteTrack ({mean_n:.1f} detections/frame; "
          f"{results['bytetrack']['seconds'] / results['paper (update only)']['seconds']:.1f}x without finish()); "
          f"load average {os.getloadavg()[0]:.1f}")
    byte_p = results["parallax: bytetrack"]["seconds"]
    motion_ratios = {m: byte_p / results[f"parallax: paper motion={m}"]["seconds"] for m in sources}
    for m in ("none", "odometry"):
        key = f"parallax: paper motion={m}, count_rule=row_position"
        motion_ratios[f"{m}, count_rule=row_position"] = byte_p / results[key]["seconds"]
    motion_ratios["none, paper's settings (no gating / fragments / speed-free limits)"] = \
        byte_p / results["parallax: paper, paper's settings"]["seconds"]
    print(f"parallax row ({prow.num_frames} frames, {np.mean([len(d) for d in p_dets]):.1f} detections/frame): "
          "ByteTrack time / paper time with motion = " + ", ".join(f"{m} {r:.1f}x" for m, r in motion_ratios.items()))
    doc = {
        "benchmark": "tracker",
        "frames": args.frames,
        "mean_detections_per_frame": mean_n,
        "repeats": args.repeats,
        "results": results,
        "speedup_vs_bytetrack": speedup,
        "speedup_vs_bytetrack_update_only": results["bytetrack"]["seconds"] / results["paper (update only)"]["seconds"],
        "speedup_vs_bytetrack_with_motion": results["bytetrack"]["seconds"] / results["paper+motion"]["seconds"],
        "speedup_vs_bytetrack_parallax_row_by_motion_source": motion_ratios,
        "parallax_row_frames": prow.num_frames,
        "parallax_row_mean_detections_per_frame": float(np.mean([len(d) for d in p_dets])),
        "load_average_1min": os.getloadavg()[0],
        "python": platform.python_version(),
        "machine": platform.machine(),
        "note": "best of repeats; baselines fed pre-built supervision.Detections; shared 2-core machine; "
                "parallax rows: images and depth frames made before timing (the motion sources' own work is timed)",
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
