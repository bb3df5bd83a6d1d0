"""What a model got wrong, to look at: the labelled fruit it missed and its confident false positives.

A score hides what kind of error it is. ``pepperq evaluate`` writes, beside ``results.json``, contact sheets
of the errors at the operating point (the score where precision equals recall, IoU 0.4):

- ``review_missed.jpg``: labelled fruit no detection found, largest first. A large, plainly visible fruit here
  is the model's blind spot; a box on leaves, stems or floor is a **labelling mistake** (on Laboro Tomato's
  test split this is how a third of its annotations were found to hold no tomato).
- ``review_false_positives.jpg``: detections that match no label, highest score first: often fruit the
  labeller left out.
- ``review.csv``: every error (not only those drawn), with its image, box, score, quality and the best IoU it
  has with the other side (0.1-0.4: a label or a detection beside the fruit, not on it).

Each tile is a square crop around the box (1.6x its longer side), the box drawn, its row number in
``review.csv`` written in the corner.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import cv2
import numpy as np

from pepperq.detect.metrics import FrameTruth, iou_matrix, match_frame
from pepperq.types import Detections, QualityClasses

if TYPE_CHECKING:
    from pepperq.detect.data import Sample

__all__ = ["MAX_TILES", "ReviewItem", "review_errors", "write_review"]

#: Tile side of the contact sheets, px, and tiles per sheet row.
TILE_PX = 128
TILES_PER_ROW = 8
#: Most tiles a sheet may have: libjpeg writes no image taller than 65500 px (500 rows of tiles).
MAX_TILES = 500 * TILES_PER_ROW


@dataclass(frozen=True)
class ReviewItem:
    """One error at the operating point.

    Attributes:
        kind: ``"missed"`` (a labelled fruit no detection matched) or ``"false_positive"``.
        image: index into the evaluated images.
        xyxy: the box (the label's or the detection's), px.
        score: the detection's score (``nan`` for a missed label).
        quality: the label's quality index, or the detection's most likely one.
        best_iou: the largest IoU with any box of the other side (detections at the operating point for a
            missed label, labels for a false positive).
    """

    kind: str
    image: int
    xyxy: tuple[float, float, float, float]
    score: float
    quality: int
    best_iou: float


def review_errors(preds: Sequence[Detections], truths: Sequence[FrameTruth], min_score: float,
                  iou_threshold: float = 0.4) -> list[ReviewItem]:
    """The missed labels (largest box first) and false positives (highest score first) of detections scoring at
    least ``min_score``, matched as the evaluation matches them (:func:`pepperq.detect.metrics.match_frame`;
    a detection on an ignore region is no error, an ignore region is never missed).

    Raises:
        ValueError: ``preds`` and ``truths`` differ in length.
    """
    if len(preds) != len(truths):
        raise ValueError(f"{len(preds)} predictions for {len(truths)} images")
    missed: list[ReviewItem] = []
    false_pos: list[ReviewItem] = []
    for i, (p, t) in enumerate(zip(preds, truths)):
        keep = p.scores >= min_score
        boxes, scores, probs = p.xyxy[keep], p.scores[keep], p.quality_probs[keep]
        match = match_frame(boxes, scores, t.xyxy, iou_threshold, t.ignore_xyxy)
        iou = iou_matrix(boxes, t.xyxy) if len(boxes) and len(t.xyxy) else np.zeros((len(boxes), len(t.xyxy)))
        found = np.zeros(len(t.xyxy), bool)
        found[match[match >= 0]] = True
        for j in np.flatnonzero(~found):
            missed.append(ReviewItem("missed", i, tuple(map(float, t.xyxy[j])), float("nan"), int(t.quality[j]),
                                     float(iou[:, j].max()) if len(boxes) else 0.0))
        for d in np.flatnonzero(match == -1):
            false_pos.append(ReviewItem("false_positive", i, tuple(map(float, boxes[d])), float(scores[d]),
                                        int(np.argmax(probs[d])), float(iou[d].max()) if len(t.xyxy) else 0.0))
    area = [(it.xyxy[2] - it.xyxy[0]) * (it.xyxy[3] - it.xyxy[1]) for it in missed]
    missed = [missed[k] for k in np.argsort(-np.asarray(area, np.float64), kind="stable")]
    false_pos.sort(key=lambda it: -it.score)
    return missed + false_pos


def _tile(image: np.ndarray, xyxy: tuple[float, float, float, float], label: str) -> np.ndarray:
    """A TILE_PX square crop around ``xyxy`` (1.6x its longer side, padded black past the image), box drawn."""
    x1, y1, x2, y2 = xyxy
    side = max(x2 - x1, y2 - y1, 4.0) * 1.6
    cx, cy = 0.5 * (x1 + x2), 0.5 * (y1 + y2)
    ox, oy = cx - side / 2, cy - side / 2
    scale = TILE_PX / side
    # An affine warp crops, pads and scales in one step (no copy of the whole frame padded).
    m = np.array([[scale, 0.0, -ox * scale], [0.0, scale, -oy * scale]], np.float64)
    tile = cv2.warpAffine(image, m, (TILE_PX, TILE_PX), flags=cv2.INTER_AREA, borderValue=(0, 0, 0))
    p1 = (int(round((x1 - ox) * scale)), int(round((y1 - oy) * scale)))
    p2 = (int(round((x2 - ox) * scale)), int(round((y2 - oy) * scale)))
    cv2.rectangle(tile, p1, p2, (255, 0, 255), 1)
    cv2.putText(tile, label, (3, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(tile, label, (3, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 255, 255), 1, cv2.LINE_AA)
    return tile


def _sheet(tiles: list[np.ndarray]) -> np.ndarray:
    rows = [tiles[k:k + TILES_PER_ROW] for k in range(0, len(tiles), TILES_PER_ROW)]
    blank = np.zeros((TILE_PX, TILE_PX, 3), np.uint8)
    return np.vstack([np.hstack(r + [blank] * (TILES_PER_ROW - len(r))) for r in rows])


def write_review(items: Sequence[ReviewItem], samples: Sequence[Sample], qualities: QualityClasses,
                 out_dir: str | Path, max_tiles: int = 48) -> list[Path]:
    """Write ``review.csv`` (every item) and, for each kind that has any, a contact sheet of its first
    ``max_tiles`` items (``review_missed.jpg``, ``review_false_positives.jpg``). ``samples`` are the evaluated
    images (their paths and sizes: boxes are in the size the annotations give). Returns the paths written.

    Raises:
        ValueError: ``max_tiles`` is negative or above :data:`MAX_TILES`.
        OSError: an image of a drawn item cannot be read (names the file).
    """
    if not 0 <= max_tiles <= MAX_TILES:
        raise ValueError(f"max_tiles must be 0-{MAX_TILES} (a JPEG is at most 65500 px tall), got {max_tiles}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    csv_path = out / "review.csv"
    with csv_path.open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(["row", "kind", "image", "x1", "y1", "x2", "y2", "score", "quality", "best_iou"])
        for k, it in enumerate(items):
            w.writerow([k, it.kind, str(samples[it.image].path), *(f"{v:.1f}" for v in it.xyxy),
                        "" if np.isnan(it.score) else f"{it.score:.3f}", qualities.name(it.quality),
                        f"{it.best_iou:.2f}"])
    written = [csv_path]
    cache: dict[int, np.ndarray] = {}
    for kind, name in (("missed", "review_missed.jpg"), ("false_positive", "review_false_positives.jpg")):
        rows = [k for k, it in enumerate(items) if it.kind == kind][:max_tiles]
        if not rows or max_tiles <= 0:
            continue
        tiles = []
        for k in rows:
            it = items[k]
            if it.image not in cache:
                s = samples[it.image]
                img = cv2.imread(str(s.path), cv2.IMREAD_COLOR)
                if img is None:
                    raise OSError(f"{s.path}: image unreadable (drawing {csv_path.name} row {k})")
                if (img.shape[1], img.shape[0]) != (s.width, s.height):  # as the evaluation saw it
                    img = cv2.resize(img, (s.width, s.height), interpolation=cv2.INTER_LINEAR)
                cache[it.image] = img
            tiles.append(_tile(cache[it.image], it.xyxy, str(k)))
        path = out / name
        if not cv2.imwrite(str(path), _sheet(tiles), [cv2.IMWRITE_JPEG_QUALITY, 90]):
            raise OSError(f"{path}: could not write the contact sheet")
        written.append(path)
    return written
