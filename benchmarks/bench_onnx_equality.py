"""Detections of the ONNX Runtime backbone vs eager PyTorch on real-looking frames, per model.

Both backends run every frame; the detections must pair up one to one (same count, same order) and the
largest box / score / quality-probability differences are reported. Usage:

    nice -n 5 .venv/bin/python benchmarks/bench_onnx_equality.py --model shipped RUN/model.safetensors \
        [--frames DIR] [--count 20] [--out benchmarks/results/detector_onnx_equality.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def compare(model: str | None, files: list[Path], cache_dir: Path) -> dict:
    """Max differences between the two backends' detections of ``model`` on ``files`` (1 thread)."""
    import cv2
    import numpy as np

    from pepperq.detect.inference import load_detector

    eager = load_detector(model, num_threads=1)
    ort = load_detector(model, num_threads=1, backend="onnxruntime", cache_dir=cache_dir)
    out = {"model": model or "shipped", "backbone": eager.config.backbone, "frames": len(files), "detections": 0,
           "count_mismatches": 0, "max_abs_box_px": 0.0, "max_abs_score": 0.0, "max_abs_quality_prob": 0.0}
    for f in files:
        img = cv2.imread(str(f))
        a, b = eager.detect_batch([img])[0], ort.detect_batch([img])[0]
        out["detections"] += len(a)
        if len(a) != len(b):
            out["count_mismatches"] += 1
            continue
        if len(a):
            out["max_abs_box_px"] = max(out["max_abs_box_px"], float(np.abs(a.xyxy - b.xyxy).max()))
            out["max_abs_score"] = max(out["max_abs_score"], float(np.abs(a.scores - b.scores).max()))
            out["max_abs_quality_prob"] = max(out["max_abs_quality_prob"],
                                              float(np.abs(a.quality_probs - b.quality_probs).max()))
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", nargs="+", default=["shipped"])
    ap.add_argument("--frames", type=Path, default=Path("/work/simtomato/coco/images"))
    ap.add_argument("--count", type=int, default=20)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "detector_onnx_equality.json")
    args = ap.parse_args()

    import torch

    torch.set_flush_denormal(True)
    files = sorted(args.frames.glob("*.jpg"))
    if not files:
        ap.error(f"{args.frames}: no .jpg frames")
    step = max(1, len(files) // args.count)
    files = files[::step][:args.count]  # spread over the folder (several rows and days)
    rows = []
    with tempfile.TemporaryDirectory(prefix="pepperq-onnx-") as cache:
        for m in args.model:
            row = compare(None if m == "shipped" else m, files, Path(cache))
            rows.append(row)
            print(json.dumps(row), flush=True)
    doc = {"benchmark": "ONNX Runtime backbone vs eager PyTorch: detections on the same frames",
           "command": "python benchmarks/bench_onnx_equality.py " + " ".join(sys.argv[1:]),
           "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "frames_dir": str(args.frames),
           "torch": torch.__version__, "rows": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=2))
    print(f"-> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
