"""Pieces of the farm's truth loop shared by ``make demo-farm`` and ``benchmarks/bench_select_frames.py``.

- :func:`truth_coco`: "label" picked frames from the simulator's truth (what a person correcting the
  pre-labels would end with): the COCO export of exactly those frames.
- :func:`finetune`: the README's fine-tuning recipe (``pepperq train --init``: lr 2e-4, 20 warm-up steps,
  the backbone frozen at first, 256 px crops, batches of 4) for a fixed number of steps.
- :func:`heldout_f1`: the paper's F1@0.4 (precision = recall) and quality accuracy on held-out frames.

Only for simulated captures (their ground truth stands in for the person's corrected labels).
"""

from __future__ import annotations

import json
import math
import shutil
import tempfile
from pathlib import Path
from typing import Iterable

__all__ = ["truth_coco", "finetune", "heldout_f1"]


def truth_coco(captures: str | Path, frame_names: Iterable[str], out_dir: str | Path, stride: int,
               dates: Iterable[str] | None = None) -> Path:
    """A COCO file (``out_dir/annotations.json`` + ``images/``) of the named frames, boxes from the truth.

    Args:
        captures: simulated captures (with ground truth).
        frame_names: ``<date>_<row>_<sub_region>_<frame:06d>.jpg``, as ``select-frames`` names them.
        out_dir: where to write (created).
        stride: the frames' stride (every picked frame index is a multiple of it).
        dates: only these nights (faster); default all.

    Raises:
        ValueError: a named frame is not among the exported ones (wrong stride, night or name).
    """
    from pepperq.simulate.coco import export_coco

    out_dir = Path(out_dir)
    wanted = set(frame_names)
    with tempfile.TemporaryDirectory(dir=out_dir.parent if out_dir.parent.exists() else None) as tmp:
        full = json.loads(export_coco(captures, tmp, every_nth_frame=stride,
                                      dates=None if dates is None else list(dates)).read_text())
        by_name = {Path(im["file_name"]).name: im for im in full["images"]}
        missing = sorted(wanted - set(by_name))
        if missing:
            raise ValueError(f"{captures}: frames {missing[:5]} not in the truth export (stride {stride})")
        (out_dir / "images").mkdir(parents=True, exist_ok=True)
        images = [by_name[n] for n in sorted(wanted)]
        ids = {im["id"] for im in images}
        for im in images:
            shutil.copyfile(Path(tmp) / im["file_name"], out_dir / im["file_name"])
        doc = {**full, "images": images, "annotations": [a for a in full["annotations"] if a["image_id"] in ids]}
    path = out_dir / "annotations.json"
    path.write_text(json.dumps(doc), encoding="utf-8")
    return path


def finetune(coco: str | Path, images: str | Path, out_dir: str | Path, *, steps: int = 120, seed: int = 0,
             threads: int | None = 1, max_minutes: float | None = None, init: str | Path | None = None,
             freeze_backbone_iters: int = 40, name: str = "farm_finetuned") -> dict:
    """Fine-tune ``init`` (default: the shipped model) on ``coco`` with the README recipe for ``steps`` steps.

    Returns:
        ``{"model": path, "steps": done, "wall_s": seconds, "images": n}``.
    """
    from pepperq.config import DetectorConfig
    from pepperq.detect.data import load_coco
    from pepperq.detect.inference import DEFAULT_MODEL_PATH
    from pepperq.detect.train import TrainSettings, train_detector
    from pepperq.detect.weights import read_metadata

    init = Path(init) if init is not None else DEFAULT_MODEL_PATH
    cfg, _ = read_metadata(init)
    config = DetectorConfig(variant=cfg.variant, qualities=cfg.qualities, min_size=cfg.min_size,
                            max_size=cfg.max_size, backbone=cfg.backbone, proposals=cfg.proposals)
    samples, _ = load_coco(coco, images, _qualities(cfg.qualities))
    batch = 4
    epochs = max(1, math.ceil(steps / max(1, math.ceil(len(samples) / batch))))
    settings = TrainSettings(epochs=epochs, batch_size=batch, lr=2e-4, warmup_iters=20, seed=seed,
                             max_minutes=max_minutes, num_threads=threads, crop_px=256,
                             freeze_backbone_iters=freeze_backbone_iters)
    result = train_detector(samples, [], config, settings, out_dir, init=init, overwrite=True,
                            info={"name": name, "data": {"coco": str(coco), "train_images": len(samples)},
                                  "init": str(init)})
    return {"model": str(result.final_model), "steps": result.iterations, "wall_s": round(result.wall_s, 1),
            "images": len(samples)}


def _qualities(names):
    from pepperq.types import QualityClasses

    return QualityClasses(tuple(names))


def heldout_f1(model: str | Path | None, coco: str | Path, images: str | Path, threads: int | None = 1) -> dict:
    """F1@0.4 (P = R, the paper's) and quality accuracy of a model on held-out labelled frames."""
    from pepperq.detect import load_detector
    from pepperq.detect.data import load_coco
    from pepperq.detect.train import evaluate_model

    det = load_detector(model, num_threads=threads)
    samples, _ = load_coco(coco, images, det.qualities)
    r = evaluate_model(det.model, det.config, samples)
    return {"f1": round(float(r["detection"]["0.4"]["f1_equal_pr"]["f1"]), 4),
            "quality_accuracy": round(float(r["quality"]["average_accuracy"]), 2), "images": len(samples),
            "model": f"{det.name}@{det.version}"}
