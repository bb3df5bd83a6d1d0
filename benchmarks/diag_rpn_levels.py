"""Per FPN level: how strong the features are and whether the RPN ever scores an anchor there as fruit.

For each model and each level (strides 8, 16, 32 and the max-pool level 64) it prints the standard deviation of
the body's and the FPN's feature maps and the largest RPN objectness logit over the frames given. A level whose
largest logit stays below 0 on frames with large fruit proposes none of them: that is how the EfficientNet
detectors were found to miss large fruit (model card, "Release 4 candidate"). Usage:

    .venv/bin/python benchmarks/diag_rpn_levels.py --model shipped RUN/model.safetensors --images A.jpg B.jpg
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def level_stats(model_path: str | None, images: list[Path], input_size: int | None = None) -> dict:
    """{"model", "levels": {name: {"stride", "body_std", "body_image_spread", "fpn_std", "max_objectness_logit"}}}
    over ``images`` (``body_image_spread``: ``None`` for the pool level or a single image)."""
    import cv2
    import numpy as np
    import torch

    from pepperq.detect.inference import load_detector

    torch.set_flush_denormal(True)
    det = load_detector(model_path, num_threads=1, input_size=input_size)
    model = det.model.eval()
    levels: dict[str, dict] = {}
    pooled: dict[str, list] = {}  # per body level, each image's channel means: how much the level varies by image
    for path in images:
        img = cv2.imread(str(path))
        if img is None:
            raise SystemExit(f"{path}: not an image")
        t = torch.from_numpy(np.ascontiguousarray(img[:, :, ::-1])).permute(2, 0, 1).float().div_(255)
        with torch.inference_mode():
            batch, _ = model.transform([t])
            body = model.backbone.body(batch.tensors)
            fpn = model.backbone.fpn(body)
            objectness, _ = model.rpn.head(list(fpn.values()))
        body_std = [float(v.std()) for v in body.values()] + [None]  # the pool level has no body map
        for name, v in body.items():
            pooled.setdefault(name, []).append(v.mean(dim=(0, 2, 3)))
        for (name, f), o, b in zip(fpn.items(), objectness, body_std):
            lv = levels.setdefault(name, {"stride": int(round(batch.tensors.shape[-1] / f.shape[-1])),
                                          "body_std": [], "fpn_std": [], "max_objectness_logit": -1e9})
            if b is not None:
                lv["body_std"].append(b)
            lv["fpn_std"].append(float(f.std()))
            lv["max_objectness_logit"] = max(lv["max_objectness_logit"], float(o.max()))
    for name, lv in levels.items():
        # The std across images of each channel's mean, over channels: 0 for a level whose output is the same
        # for every image (a dead stage; EfficientNet's stride-32 stage after lr 1e-3, model card).
        means = torch.stack(pooled[name]) if name in pooled and len(pooled[name]) > 1 else None
        lv["body_image_spread"] = None if means is None else round(float(means.std(dim=0).mean()), 4)
        for key in ("body_std", "fpn_std"):
            lv[key] = round(sum(lv[key]) / len(lv[key]), 3) if lv[key] else None
        lv["max_objectness_logit"] = round(lv["max_objectness_logit"], 2)
    return {"model": f"{det.name} {det.version} ({det.config.backbone})", "levels": levels}


def main(argv: list[str] | None = None) -> int:
    from pepperq.detect.cli import input_size

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", nargs="+", default=["shipped"], help="model files ('shipped': the shipped model)")
    p.add_argument("--images", nargs="+", type=Path, required=True, help="frames to look at")
    p.add_argument("--input-size", type=input_size, default=None, help="network shorter side, px (default: the model's)")
    p.add_argument("--json", type=Path, default=None, help="also write the table here")
    args = p.parse_args(argv)
    missing = [str(i) for i in args.images if not i.is_file()]
    if missing:
        p.error(f"no such image: {', '.join(missing)}")
    rows = [level_stats(None if m == "shipped" else m, args.images, args.input_size) for m in args.model]
    for row in rows:
        print(row["model"])
        for name, lv in row["levels"].items():
            print(f"  level {name:>4} stride {lv['stride']:>2}: body std {lv['body_std']}, "
                  f"spread across images {lv['body_image_spread']}, FPN std {lv['fpn_std']}, "
                  f"max objectness logit {lv['max_objectness_logit']:+.2f}")
    if args.json:
        args.json.write_text(json.dumps({"images": [str(i) for i in args.images], "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
