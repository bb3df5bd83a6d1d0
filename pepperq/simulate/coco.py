"""COCO detection export of annotated (simulated) captures, for detector training and evaluation.

Categories are the quality classes, ids from 1 (0 is the background in torchvision):
``1 green, 2 mixed, 3 red``. Every ``every_nth_frame``-th frame of each selected capture becomes an
image (also frames without fruit: they are negatives). A ground-truth box is exported when the fruit's
``visible_fraction >= min_visible_fraction`` and the box is at least ``min_box_px`` wide and high;
fainter glimpses are left out everywhere, consistently, and the threshold is written into the json's
``info``. Split the paper's way by rows: export the training rows into one folder and the evaluation
rows into another (``rows=``).

Extra keys beside the standard ones: images carry ``date``, ``row``, ``sub_region``, ``frame``;
annotations carry ``fruit_id``, ``quality``, ``visible_fraction`` and ``juvenile``.
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import os
import shutil
import tempfile
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from pepperq.capture.ground_truth import iter_ground_truth
from pepperq.capture.manifest import CaptureError, iter_dates
from pepperq.simulate.farm import QUALITY_NAMES

__all__ = ["COCO_CATEGORIES", "DEFAULT_MIN_VISIBLE_FRACTION", "export_coco"]

log = logging.getLogger(__name__)

#: Boxes of fruit less visible than this are not annotated (a sliver behind a leaf is not a fair target).
DEFAULT_MIN_VISIBLE_FRACTION = 0.2
COCO_CATEGORIES = [{"id": i + 1, "name": q, "supercategory": "pepper"} for i, q in enumerate(QUALITY_NAMES)]


def _place_image(src: Path, dst: Path) -> None:
    if dst.exists():
        dst.unlink()
    try:
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)


def export_coco(
    captures_dir: str | Path,
    out_dir: str | Path,
    rows: Sequence[str] | None = None,
    every_nth_frame: int = 5,
    min_visible_fraction: float = DEFAULT_MIN_VISIBLE_FRACTION,
    dates: Sequence[dt.date | str] | None = None,
    min_box_px: float = 2.0,
) -> Path:
    """Export captures with ground truth as a COCO detection json plus images.

    Args:
        captures_dir: the captures folder (``<date>/<row>/<sub_region>/``).
        out_dir: where ``annotations.json`` and ``images/`` go (images are hard-linked when possible).
        rows: only these rows (the paper trains on some rows and evaluates on others); None = all.
        every_nth_frame: take frames 0, n, 2n, ... of each capture.
        min_visible_fraction: annotate a fruit only when at least this share of it is visible.
        dates: only these capture nights; None = all.
        min_box_px: annotate only boxes at least this wide and high (px).

    Returns:
        Path of the written ``annotations.json``.

    Raises:
        CaptureError: a manifest or ground-truth file is invalid (the message names it).
        ValueError: bad arguments, or no capture with ground truth matched.
    """
    if not isinstance(every_nth_frame, int) or every_nth_frame < 1:
        raise ValueError(f"every_nth_frame must be an int >= 1, got {every_nth_frame!r}")
    if not 0.0 <= min_visible_fraction <= 1.0:
        raise ValueError(f"min_visible_fraction must be in [0, 1], got {min_visible_fraction!r}")
    captures = Path(captures_dir)
    if not captures.is_dir():
        raise FileNotFoundError(f"{captures}: captures folder not found")
    out = Path(out_dir)
    img_dir = out / "images"
    img_dir.mkdir(parents=True, exist_ok=True)
    wanted_dates = None if dates is None else {str(d) for d in dates}
    images, annotations = [], []
    n_skipped_faint = 0
    # Named nights without a folder are passed over here (they simply match nothing).
    nights = [d for d in iter_dates(captures) if wanted_dates is None or d.isoformat() in wanted_dates]
    for ref, manifest, gt in iter_ground_truth(captures, nights, rows):
        n = manifest.num_frames if manifest.num_frames is not None else int(gt.frame.max(initial=-1)) + 1
        wanted = list(range(0, n, every_nth_frame))
        frames = _read_frames(ref.path, manifest, wanted)
        for index in wanted:
            name = f"{ref.date.isoformat()}_{ref.row}_{ref.sub_region}_{index:06d}.jpg"
            src = frames.get(index)
            if src is None:
                log.warning("%s: frame %d missing, skipped", ref.path, index)
                continue
            if isinstance(src, Path):
                _place_image(src, img_dir / name)
            else:
                cv2.imwrite(str(img_dir / name), src, [cv2.IMWRITE_JPEG_QUALITY, 95])
            image_id = len(images) + 1
            w, h = manifest.frame_size
            images.append(
                {"id": image_id, "file_name": f"images/{name}", "width": w, "height": h,
                 "date": ref.date.isoformat(), "row": ref.row, "sub_region": ref.sub_region, "frame": index}
            )
            for r in gt.frame_rows(index):
                x1, y1, x2, y2 = (float(v) for v in gt.xyxy[r])
                vf = float(gt.visible_fraction[r])
                if vf < min_visible_fraction or x2 - x1 < min_box_px or y2 - y1 < min_box_px:
                    n_skipped_faint += 1
                    continue
                q = str(gt.quality[r])
                annotations.append(
                    {"id": len(annotations) + 1, "image_id": image_id, "category_id": QUALITY_NAMES.index(q) + 1,
                     "bbox": [x1, y1, x2 - x1, y2 - y1], "area": (x2 - x1) * (y2 - y1), "iscrowd": 0,
                     "fruit_id": int(gt.fruit_id[r]), "quality": q, "visible_fraction": round(vf, 4),
                     "juvenile": bool(gt.juvenile[r])}
                )
    if not images:
        raise ValueError(f"{captures}: no capture with ground truth matched rows={rows} dates={dates}")
    doc = {
        "info": {
            "description": "pepperq simulated greenhouse rows",
            "min_visible_fraction": min_visible_fraction,
            "min_box_px": min_box_px,
            "every_nth_frame": every_nth_frame,
            "rows": sorted({i["row"] for i in images}),
            "boxes_left_out_as_too_faint": n_skipped_faint,
        },
        "images": images,
        "annotations": annotations,
        "categories": COCO_CATEGORIES,
    }
    target = out / "annotations.json"
    fd, tmp = tempfile.mkstemp(suffix=".tmp", dir=out)
    with os.fdopen(fd, "w", encoding="utf-8") as fh:
        json.dump(doc, fh)
    os.replace(tmp, target)
    log.info("%s: %d images, %d boxes", target, len(images), len(annotations))
    return target


def _read_frames(folder: Path, manifest, wanted: list[int]) -> dict[int, Path | np.ndarray]:
    """Frame files (for image folders) or decoded images (for videos) of the wanted indices."""
    if manifest.source_kind == "frames":
        found = {}
        for i in wanted:
            p = folder / manifest.source_path.format(index=i)
            if p.is_file():
                found[i] = p
        return found
    path = folder / manifest.source_path
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise CaptureError(f"{path}: cannot open video")
    want = set(wanted)
    found: dict[int, Path | np.ndarray] = {}
    i = 0
    try:
        while want:
            ok, img = cap.read()
            if not ok:
                break
            if i in want:
                found[i] = img
                want.discard(i)
            i += 1
    finally:
        cap.release()
    return found
