"""Detector throughput at 640x480: the shipped model vs torchvision's fasterrcnn_mobilenet_v3_large_320_fpn.

Each (model, threads, batch) case runs in its own subprocess so peak memory (ru_maxrss) is per case.
Writes benchmarks/results/detector.json. Usage:

    .venv/bin/python benchmarks/bench_detector.py [--model M.safetensors ...] [--iters 30] [--threads 1 2]
        [--out FILE]

Several ``--model`` files are timed in the same run, interleaved with the baseline (``shipped`` names the
shipped model): compare the backbones by the ratios of one run, not across runs on a shared machine.
``--backends torch onnxruntime`` times each pepperq model with each backbone backend, interleaved the same way
(the ONNX export is cached in ``~/.cache/pepperq/onnx`` and made before the timed frames).
``--frames DIR`` reads 640x480 JPEGs from DIR (default: the simulator's dense evaluation set if present, else
blurred noise, which has fewer detections and so less RoI-head work).

The torchvision baseline is untrained (weights=None): it returns up to 100 low-score boxes per frame,
so its post-processing does the most work it can; the shipped model is trained.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # this checkout's pepperq, also from a git worktree beside the installed one
OUT = ROOT / "benchmarks" / "results" / "detector.json"
FRAMES = Path("/work/train/sim/coco_eval_dense/images")


def _frames(n: int, folder: Path = FRAMES):
    """Realistic frames: simulator images if present, else a noisy synthetic scene."""
    import cv2
    import numpy as np

    files = sorted(folder.glob("*.jpg"))[:n] if folder.is_dir() else []
    imgs = [cv2.imread(str(f)) for f in files]
    imgs = [i for i in imgs if i is not None and i.shape == (480, 640, 3)]
    rng = np.random.default_rng(0)
    while len(imgs) < n:
        img = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
        imgs.append(cv2.GaussianBlur(img, (0, 0), 3))
    return imgs


def _child(kind: str, model_path: str | None, threads: int, batch: int, iters: int, backend: str = "torch",
           frames_dir: Path = FRAMES, input_size: int | None = None) -> dict:
    import numpy as np
    import torch

    torch.set_flush_denormal(True)
    torch.set_num_threads(threads)
    frames = _frames(max(8, batch), frames_dir)
    if kind == "pepperq":
        from pepperq.detect.inference import load_detector

        det = load_detector(model_path, num_threads=threads, backend=backend, input_size=input_size)
        run = lambda imgs: det.detect_batch(imgs, list(range(len(imgs))))  # noqa: E731
        name = (f"pepperq {det.name} ({det.config.variant}, {det.config.backbone}, {det.config.min_size}px, "
                f"{backend})")
        params = sum(p.numel() for p in det.model.parameters())
    else:
        from torchvision.models.detection import fasterrcnn_mobilenet_v3_large_320_fpn

        model = fasterrcnn_mobilenet_v3_large_320_fpn(weights=None, weights_backbone=None).eval()
        model = model.to(memory_format=torch.channels_last)

        def run(imgs):
            ts = [torch.from_numpy(np.ascontiguousarray(i[:, :, ::-1])).permute(2, 0, 1).float().div_(255) for i in imgs]
            with torch.inference_mode():
                return model(ts)

        name = "torchvision fasterrcnn_mobilenet_v3_large_320_fpn (weights=None)"
        params = sum(p.numel() for p in model.parameters())
    for k in range(3):
        run([frames[(k + j) % len(frames)] for j in range(batch)])
    t0 = time.perf_counter()
    n = 0
    for k in range(iters):
        run([frames[(k * batch + j) % len(frames)] for j in range(batch)])
        n += batch
    dt = time.perf_counter() - t0
    return {"model": name, "backend": backend if kind == "pepperq" else "torch", "threads": threads, "batch": batch,
            "input_size": input_size, "frames": n, "fps": n / dt,
            "ms_per_frame": 1000 * dt / n, "params_m": params / 1e6,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def _input_size_or_own(text: str) -> int:
    """``0`` (the model's own input size) or an ``--input-size`` of ``pepperq detect``."""
    from pepperq.detect.cli import input_size

    return 0 if text.strip() == "0" else input_size(text)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", nargs="+", default=["shipped"],
                    help="pepperq model files ('shipped': the shipped model; default: it alone)")
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--iters", type=int, default=30)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--backends", nargs="+", default=["torch"], choices=["torch", "onnxruntime"],
                    help="what runs the pepperq models' backbones; each model is timed with each")
    ap.add_argument("--frames", type=Path, default=FRAMES, help="folder of 640x480 .jpg frames")
    ap.add_argument("--input-sizes", type=_input_size_or_own, nargs="+", default=[0], metavar="PX",
                    help="shorter sides fed to the pepperq models (pepperq detect --input-size; 0 = the model's own); "
                         "each model is timed at each")
    ap.add_argument("--child", nargs=8, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        kind, model, threads, batch, iters, backend, frames, size = args.child
        print(json.dumps(_child(kind, None if model == "-" else model, int(threads), int(batch), int(iters),
                                backend, Path(frames), int(size) or None)))
        return 0
    if len(set(args.model)) != len(args.model):
        ap.error(f"--model names a file twice: {args.model}")
    if len(set(args.backends)) != len(args.backends):
        ap.error(f"--backends names a backend twice: {args.backends}")
    if len(set(args.input_sizes)) != len(args.input_sizes):
        ap.error(f"--input-sizes names a size twice: {args.input_sizes}")
    # The torch backend at the model's own size keeps the keys of earlier results ("pepperq", "pepperq:<path>");
    # another backend adds "@<backend>", another input size "#<px>".
    models = [("pepperq", "-" if m == "shipped" else m, b, px,
               ("pepperq" if m == "shipped" else f"pepperq:{m}") + ("" if b == "torch" else f"@{b}")
               + (f"#{px}" if px else ""))
              for m in args.model for b in args.backends for px in args.input_sizes]
    models.append(("torchvision", "-", "torch", 0, "torchvision"))
    cases = []
    for threads in args.threads:  # models interleaved per (threads, batch): the neighbours' load hits them alike
        for batch in args.batches:
            for kind, model, backend, px, key in models:
                iters = max(3, args.iters // batch) if kind == "pepperq" else max(3, args.iters // (2 * batch))
                cmd = [sys.executable, __file__, "--child", kind, model, str(threads), str(batch), str(iters),
                       backend, str(args.frames), str(px)]
                res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
                if res.returncode != 0:
                    print(res.stderr, file=sys.stderr)
                    return 1
                case = {"key": key, **json.loads(res.stdout.strip().splitlines()[-1])}
                cases.append(case)
                print(f"{case['model'][:70]:70s} threads={threads} batch={batch}: {case['fps']:.1f} fps, "
                      f"peak RSS {case['peak_rss_mb']:.0f} MB")
    summary = {}
    for *_, key in models:
        mine = [c for c in cases if c["key"] == key]
        b1 = max((c for c in mine if c["batch"] == 1), key=lambda c: c["fps"])
        best = max(mine, key=lambda c: c["fps"])
        one = [c for c in mine if c["batch"] == 1 and c["threads"] == 1]
        summary[key] = {"model": b1["model"], "fps_batch1": round(b1["fps"], 2), "threads_batch1": b1["threads"],
                        "fps_batch1_1thread": round(one[0]["fps"], 2) if one else None,
                        "fps_best": round(best["fps"], 2), "best_batch": best["batch"], "best_threads": best["threads"],
                        "peak_rss_mb": round(max(c["peak_rss_mb"] for c in mine), 1)}
    # Backend ratios within this run (fps of a backend / fps of torch, same model, threads and batch).
    ratios = {}
    for case in cases:
        if case.get("backend", "torch") != "torch" and case["key"] != "torchvision":
            base_key = case["key"].replace(f"@{case['backend']}", "")  # the same model and size on torch
            base = [c for c in cases if c["key"] == base_key and c["threads"] == case["threads"]
                    and c["batch"] == case["batch"]]
            if base:
                ratios[f"{case['key']} threads={case['threads']} batch={case['batch']}"] = round(
                    case["fps"] / base[0]["fps"], 3)
    doc = {
        "benchmark": "detector throughput, 640x480 BGR frames, CPU",
        "command": "python benchmarks/bench_detector.py " + " ".join(sys.argv[1:]),
        "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                    "load_avg_1m_at_start": os.getloadavg()[0]},
        "target_fps": 15.0,
        "frames": str(args.frames) if args.frames.is_dir() else "synthetic (blurred noise)",
        "summary": summary,
        "backend_fps_ratio": ratios,
        "cases": cases,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=2))
    print(json.dumps(summary, indent=2))
    if ratios:
        print(json.dumps(ratios, indent=2))
    print(f"-> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
