"""Benchmark the simulator: frames/s rendering (in memory and written to disk) at 640x480, one process.

Run:  nice -n 5 .venv/bin/python benchmarks/bench_simulate.py [--frames 240] [--out benchmarks/results/simulate.json]
Writes a JSON with the measured rates, the spec used and the machine's CPU count.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2

from pepperq.simulate import FarmSpec, iter_frames, simulate_farm
from pepperq.simulate.render import SubRegionScene


REFERENCE = Path("/work/shared/reference")


def image_stats(images: list) -> dict:
    """Colour and texture statistics used to compare the look with real frames (never to tune on them)."""
    import numpy as np

    hsv = np.concatenate([cv2.cvtColor(im, cv2.COLOR_BGR2HSV).reshape(-1, 3) for im in images]).astype(float)
    lap = [cv2.Laplacian(cv2.cvtColor(im, cv2.COLOR_BGR2GRAY), cv2.CV_64F).std() for im in images]
    return {
        "hue_median_opencv": float(np.median(hsv[:, 0])),
        "saturation_p10_p50_p90": np.percentile(hsv[:, 1], [10, 50, 90]).round(1).tolist(),
        "value_p10_p50_p90": np.percentile(hsv[:, 2], [10, 50, 90]).round(1).tolist(),
        "near_white_fraction": round(float((hsv[:, 2] > 230).mean()), 4),
        "laplacian_std": round(float(np.mean(lap)), 2),
    }


def look(w: int, h: int) -> dict:
    out = {}
    for foliage in ("dense", "sparse"):
        spec = FarmSpec(seed=1, days=1, rows=("row-01",), sub_regions_per_row=1, frames_per_sub_region=60,
                        foliage=(foliage,), frame_size=(w, h))
        imgs = [img for i, img, _t in iter_frames(spec, spec.dates[0], "row-01", 0) if i % 6 == 0]
        out[f"simulated_{foliage}"] = image_stats(imgs)
    refs = sorted(REFERENCE.glob("*.jpg")) if REFERENCE.is_dir() else []
    if refs:
        imgs = [cv2.resize(cv2.imread(str(p)), (w, int(w * 9 / 16)), interpolation=cv2.INTER_AREA) for p in refs]
        out["reference_real_frames"] = image_stats(imgs)
    return out


def gt_stats(w: int, h: int, frames: int = 300) -> dict:
    """Box sizes, time in view and fruit per frame from the ground truth (the brief's geometry targets)."""
    import collections

    import numpy as np

    out = {}
    for foliage in ("sparse", "dense"):
        spec = FarmSpec(seed=2, days=1, rows=("row-01",), sub_regions_per_row=2, frames_per_sub_region=frames,
                        foliage=(foliage,), juvenile_frac=0.3, frame_size=(w, h))
        mature, juvenile, per_frame, vfs = [], [], [], []
        life = collections.defaultdict(list)
        for k in range(spec.sub_regions_per_row):
            for i, _img, t in iter_frames(spec, spec.dates[0], "row-01", k, compress=False):
                per_frame.append(len(t.fruit_id))
                vfs.extend(t.visible_fraction.tolist())
                for fid, b, vf, j in zip(t.fruit_id.tolist(), t.xyxy, t.visible_fraction, t.juvenile):
                    life[(k, fid)].append(i)
                    inside = b[0] > 0 and b[1] > 0 and b[2] < w and b[3] < h
                    if vf > 0.97 and inside:
                        (juvenile if j else mature).append(float(b[2] - b[0]))
        spans = [max(v) - min(v) + 1 for v in life.values() if min(v) > 0 and max(v) < frames - 1]
        pct = lambda xs, q: np.percentile(xs, q).round(1).tolist() if len(xs) else None  # noqa: E731
        out[foliage] = {
            "mature_full_box_width_px_p5_p50_p95": pct(mature, [5, 50, 95]),
            "juvenile_full_box_width_px_p5_p50_p95": pct(juvenile, [5, 50, 95]),
            "seconds_in_view_p10_p50_p90": pct(np.asarray(spans) / spec.frame_rate_hz, [10, 50, 90]),
            "fruit_boxes_per_frame_mean": round(float(np.mean(per_frame)), 2),
            "visible_fraction_p25_p50_p75": pct(vfs, [25, 50, 75]),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=240)
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--repeat", type=int, default=3, help="runs per measurement; the median is reported")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "simulate.json")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)  # one core, as the brief's target says
    w, h = (int(v) for v in args.size.split("x"))
    results = {}
    for foliage in ("dense", "sparse"):
        spec = FarmSpec(seed=0, days=1, rows=("row-01",), sub_regions_per_row=1, frames_per_sub_region=args.frames,
                        foliage=(foliage,), frame_size=(w, h))
        date = spec.dates[0]
        # Warm the per-farm caches (leaf bank, background texture) once, as a long run would.
        SubRegionScene(spec, "row-01", date, 0)
        n = args.frames
        med = lambda xs: statistics.median(xs)  # noqa: E731
        setups, raws, jpegs, disks = [], [], [], []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            scene = SubRegionScene(spec, "row-01", date, 0)
            setups.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            assert sum(1 for _ in scene.frames()) == n
            raws.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            assert sum(1 for _ in iter_frames(spec, date, "row-01", 0)) == n
            jpegs.append(time.perf_counter() - t0)
            with tempfile.TemporaryDirectory() as tmp:
                t0 = time.perf_counter()
                simulate_farm(tmp, spec)
                disks.append(time.perf_counter() - t0)
        t_setup, t_raw, t_jpeg, t_disk = med(setups), med(raws), med(jpegs), med(disks)
        results[foliage] = {
            "scene_setup_s": round(t_setup, 3),
            "render_fps_no_compression": round(n / t_raw, 1),
            "iter_frames_fps_with_jpeg_roundtrip": round(n / t_jpeg, 1),
            "simulate_farm_fps_to_disk": round(n / t_disk, 1),
        }
        print(foliage, results[foliage], file=sys.stderr)
    doc = {
        "benchmark": "pepperq simulate",
        "when_utc": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "frame_size": [w, h],
        "frames_per_run": args.frames,
        "repeats_median_of": args.repeat,
        "opencv_threads": 1,
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "note": "shared 2-core machine (other jobs running); rates include the per-chunk strip building",
        "results": results,
        "look": look(w, h),
        "ground_truth_geometry": gt_stats(w, h),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=2))
    print(json.dumps(doc, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
