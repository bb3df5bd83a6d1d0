"""Where a detector's time goes on one 640x480 frame: transform, backbone (body + FPN), RPN, RoI heads.

Runs the four parts of torchvision's GeneralizedRCNN by hand on the same frame, each timed over ``--iters``
repeats (median ms), and the whole ``detect_batch`` for comparison. Usage:

    nice -n 5 .venv/bin/python benchmarks/profile_detector.py --model shipped RUN/model.safetensors \
        [--threads 1] [--iters 30] [--backend torch onnxruntime] [--variants eager fold_bn]

``--variants`` adds eager-PyTorch variants of the backbone: ``channels_last`` off (``contiguous``) and BatchNorm
folded into the preceding convolution (``fold_bn``), timed in the same process as the default.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

FRAMES = Path("/work/simtomato/coco/images")


def _frame():
    import cv2
    import numpy as np

    files = sorted(FRAMES.glob("*.jpg"))[:1] if FRAMES.is_dir() else []
    img = cv2.imread(str(files[0])) if files else None
    if img is None or img.shape != (480, 640, 3):
        rng = np.random.default_rng(0)
        img = cv2.GaussianBlur(rng.integers(0, 255, (480, 640, 3), dtype=np.uint8), (0, 0), 3)
    return img


def _median_ms(fn, iters: int) -> float:
    fn()
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        times.append(1000 * (time.perf_counter() - t0))
    return statistics.median(times)


def profile(det, img, iters: int) -> dict[str, float]:
    """Median ms of each part of ``det.model`` on ``img`` (BGR uint8), and of the whole ``detect_batch``."""
    import numpy as np
    import torch

    model = det.model
    x = [torch.from_numpy(np.ascontiguousarray(img[:, :, ::-1])).permute(2, 0, 1).float().div_(255.0)]
    with torch.inference_mode():
        images, _ = model.transform(x)
        features = model.backbone(images.tensors)
        proposals, _ = model.rpn(images, features)
        out = {
            "transform": _median_ms(lambda: model.transform(x), iters),
            "backbone": _median_ms(lambda: model.backbone(images.tensors), iters),
            "rpn": _median_ms(lambda: model.rpn(images, features), iters),
            "roi_heads": _median_ms(lambda: model.roi_heads(features, proposals, images.image_sizes), iters),
        }
        detections, _ = model.roi_heads(features, proposals, images.image_sizes)
        out["postprocess"] = _median_ms(
            lambda: model.transform.postprocess(detections, images.image_sizes, [img.shape[:2]]), iters)
    out["detect_batch"] = _median_ms(lambda: det.detect_batch([img]), iters)
    out["detections"] = int(len(det.detect_batch([img])[0]))
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", nargs="+", default=["shipped"])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--iters", type=int, default=30)
    ap.add_argument("--backend", nargs="+", default=["torch"], choices=["torch", "onnxruntime"])
    ap.add_argument("--variants", nargs="+", default=["eager"], choices=["eager", "contiguous", "fold_bn"])
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()

    import torch

    from pepperq.detect.inference import load_detector

    torch.set_flush_denormal(True)
    torch.set_num_threads(args.threads)
    img = _frame()
    rows = []
    for m in args.model:
        for backend in args.backend:
            for variant in args.variants if backend == "torch" else ["eager"]:
                det = load_detector(None if m == "shipped" else m, num_threads=args.threads, backend=backend)
                if variant == "contiguous":
                    det.model.to(memory_format=torch.contiguous_format)
                elif variant == "fold_bn":
                    from pepperq.detect.fuse import fold_batchnorm

                    det.model.backbone = fold_batchnorm(det.model.backbone)
                res = profile(det, img, args.iters)
                row = {"model": m, "backbone_name": det.config.backbone, "backend": backend, "variant": variant,
                       "threads": args.threads, **{k: round(v, 2) for k, v in res.items()}}
                rows.append(row)
                print(json.dumps(row), flush=True)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"command": "python benchmarks/profile_detector.py " + " ".join(sys.argv[1:]),
                                        "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                                        "frame": str(FRAMES), "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
