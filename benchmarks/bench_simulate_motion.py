"""Renderer 2 (real motion) against renderer 1: CPU per frame and the look (colour and texture statistics).

Run:  nice -n 10 .venv/bin/python benchmarks/bench_simulate_motion.py [--frames 30] \\
          [--out benchmarks/results/simulate_motion.json]

Renders the same seed and sub-region with both renderers at 640x480 on a dense and a sparse night (renderer 2
with the default MotionSpec: speed changes, stops, drops and shake) and writes CPU seconds per frame (process
time, so other load on the machine does not count) and :func:`bench_simulate.image_stats` of every third frame.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_simulate import image_stats  # noqa: E402

from pepperq.simulate.camera import MotionSpec  # noqa: E402
from pepperq.simulate.spec import FarmSpec  # noqa: E402
from pepperq.simulate.writer import make_scene  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/simulate_motion.json"))
    args = p.parse_args(argv)
    rows = []
    for foliage in ("dense", "sparse"):
        for motion in (None, MotionSpec()):
            spec = FarmSpec(seed=21, start_date=dt.date(2026, 11, 2), days=1, rows=("row-01",), sub_regions_per_row=1,
                            frames_per_sub_region=args.frames, frame_size=(640, 480), foliage=(foliage,), motion=motion)
            t0 = time.process_time()
            images = [img for img, _depth, _truth in make_scene(spec, "row-01", spec.dates[0], 0).frames()]
            cpu = (time.process_time() - t0) / len(images)
            rows.append({"renderer": spec.renderer, "foliage": foliage, "cpu_s_per_frame": round(cpu, 4),
                         "look": image_stats(images[::3])})
            print(f"renderer {spec.renderer} {foliage:<6} {cpu:.3f} CPU s/frame  {rows[-1]['look']}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    doc = {"frames": args.frames, "frame_size": [640, 480], "machine": platform.processor() or platform.machine(),
           "results": rows}
    args.out.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    print(f"-> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
