"""The paper's detection and quality evaluation (Methods -> Evaluation Measures; Results -> Experiment I).

* Matching: per image, detections are taken highest score first; each takes the unmatched
  ground-truth box with which it has the highest IoU, if that IoU is >= the threshold (one
  detection per ground-truth box, as COCO does). Others are false positives.
* Precision-recall curves over the score threshold, for IoU thresholds 0.2 ... 0.8.
* F1 at the operating point where precision equals recall (the paper's definition): the real
  score threshold on the curve that minimises |P - R| (ties: the higher threshold); F1 =
  2PR / (P + R) there. The best F1 over all thresholds is reported too.
* Quality: the confusion matrix at IoU 0.4 over matched detections with score >= ``min_score``
  (the paper keeps a region when the fruit score beats background, i.e. 0.5), rows = true quality,
  row-normalised %; the average quality accuracy is the mean of the diagonal (the paper's 82.1 % is
  the mean of 94.0, 62.7 and 89.5).
* MultiClass: the same curves per quality (detections of class q against ground truth of quality q).
* Juvenile (small) fruit: recall on them at the IoU-0.4 P=R threshold.
* Optional ignore regions (VOC *difficult* / COCO *iscrowd*): fruit too hidden to annotate; a detection
  on one is neither a true nor a false positive. Without them such detections count as false positives.

No torch here: IoU is a vectorised numpy matrix. It lives in ``pepperq.detect`` because training
selects its checkpoints by it (and ``evaluate`` sits above ``detect``); ``pepperq.evaluate.detection``
re-exports it.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from pepperq.types import Detections, QualityClasses

__all__ = [
    "PAPER_IOU_THRESHOLDS",
    "FrameTruth",
    "IGNORED",
    "PRCurve",
    "iou_matrix",
    "match_frame",
    "pr_curve",
    "quality_confusion",
    "evaluate_detections",
    "curve_groups",
    "write_plots",
    "write_results",
]

log = logging.getLogger(__name__)

#: IoU thresholds of the paper's P-R figures (0.2 added to the paper's 0.3 ... 0.8).
PAPER_IOU_THRESHOLDS: tuple[float, ...] = (0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8)
QUALITY_IOU = 0.4
#: The units of the numbers in a result (``results.json``): the commands print all of them as percent.
UNITS = {"f1": "fraction 0-1", "precision": "fraction 0-1", "recall": "fraction 0-1", "ap_coco": "fraction 0-1",
         "recall_juvenile": "fraction 0-1", "recall_non_juvenile": "fraction 0-1",
         "accuracy_per_quality": "percent", "average_accuracy": "percent", "confusion_row_percent": "percent",
         "confusion_counts": "matched detections", "recall_by_size": "fraction 0-1 per bin of box side (px)"}

#: Bin edges of ``recall_by_size`` (a box's side, the square root of its area, px): the anchor sizes' octaves
#: and half octaves, so a bin the model misses points at the FPN level and anchors that should find it.
SIZE_BINS = (0.0, 16.0, 24.0, 32.0, 48.0, 64.0, 96.0, 128.0, 192.0, float("inf"))


@dataclass(frozen=True)
class FrameTruth:
    """One image's ground truth.

    Attributes:
        xyxy: (M, 4) float32 boxes, px.
        quality: (M,) int64 quality index.
        juvenile: (M,) bool, small/young fruit (reported separately).
        ignore_xyxy: (G, 4) "ignore" regions (PASCAL VOC's *difficult*, COCO's *iscrowd*): e.g. fruit
            too hidden to be annotated. A detection that matches no box but one of these at the IoU
            threshold is neither a true nor a false positive; they never count as missed.
    """

    xyxy: np.ndarray
    quality: np.ndarray
    juvenile: np.ndarray | None = None
    ignore_xyxy: np.ndarray | None = None

    def __post_init__(self) -> None:
        xyxy = np.asarray(self.xyxy, np.float32).reshape(-1, 4)
        q = np.asarray(self.quality, np.int64).reshape(-1)
        if q.shape[0] != xyxy.shape[0]:
            raise ValueError(f"quality must be ({xyxy.shape[0]},), got {q.shape}")
        j = np.zeros(len(q), bool) if self.juvenile is None else np.asarray(self.juvenile, bool).reshape(-1)
        if j.shape[0] != xyxy.shape[0]:
            raise ValueError(f"juvenile must be ({xyxy.shape[0]},), got {j.shape}")
        ign = np.zeros((0, 4), np.float32) if self.ignore_xyxy is None else np.asarray(self.ignore_xyxy, np.float32)
        object.__setattr__(self, "xyxy", xyxy)
        object.__setattr__(self, "quality", q)
        object.__setattr__(self, "juvenile", j)
        object.__setattr__(self, "ignore_xyxy", ign.reshape(-1, 4))

    def __len__(self) -> int:
        return int(self.xyxy.shape[0])


def iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 4) x (M, 4) xyxy -> (N, M) IoU (0 where a union is empty)."""
    a = np.asarray(a, np.float64).reshape(-1, 4)
    b = np.asarray(b, np.float64).reshape(-1, 4)
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.clip(rb - lt, 0, None).prod(axis=2)
    area_a = np.clip(a[:, 2:] - a[:, :2], 0, None).prod(axis=1)
    area_b = np.clip(b[:, 2:] - b[:, :2], 0, None).prod(axis=1)
    union = area_a[:, None] + area_b[None, :] - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(union > 0, inter / union, 0.0)


#: :func:`match_frame` value of a detection absorbed by an ignore region.
IGNORED = -2


def match_frame(
    det_xyxy: np.ndarray,
    det_scores: np.ndarray,
    gt_xyxy: np.ndarray,
    iou_threshold: float,
    ignore_xyxy: np.ndarray | None = None,
) -> np.ndarray:
    """Greedy one-to-one matching, highest score first.

    Args:
        det_xyxy: (D, 4) detections; det_scores: (D,) scores.
        gt_xyxy: (M, 4) ground truth.
        iou_threshold: a pair matches when IoU >= this.
        ignore_xyxy: (G, 4) ignore regions; a detection left unmatched that overlaps one of them
            with IoU >= the threshold is marked :data:`IGNORED` (any number may).

    Returns:
        (D,) int64: the index of the ground-truth box each detection matched, -1 (false
        positive) or :data:`IGNORED`.
    """
    d = len(det_scores)
    out = np.full(d, -1, np.int64)
    if d == 0:
        return out
    if len(gt_xyxy):
        iou = iou_matrix(det_xyxy, gt_xyxy)
        taken = np.zeros(iou.shape[1], bool)
        for i in np.argsort(-np.asarray(det_scores), kind="stable"):
            cand = np.where(taken, -1.0, iou[i])
            j = int(np.argmax(cand))
            if cand[j] >= iou_threshold:
                out[i] = j
                taken[j] = True
    if ignore_xyxy is not None and len(ignore_xyxy):
        free = out == -1
        if free.any():
            hit = iou_matrix(det_xyxy[free], ignore_xyxy).max(axis=1) >= iou_threshold
            idx = np.where(free)[0][hit]
            out[idx] = IGNORED
    return out


@dataclass
class PRCurve:
    """Precision and recall at every score threshold (detections sorted by descending score).

    Attributes:
        scores, precision, recall: (D,) arrays; point i keeps the i+1 highest-scoring detections.
        num_gt: ground-truth boxes.
    """

    scores: np.ndarray
    precision: np.ndarray
    recall: np.ndarray
    num_gt: int

    @property
    def f1(self) -> np.ndarray:
        p, r = self.precision, self.recall
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(p + r > 0, 2 * p * r / (p + r), 0.0)

    def equal_point(self) -> dict:
        """The paper's operating point: P closest to R (ties: higher score threshold)."""
        if len(self.scores) == 0:
            return {"f1": 0.0, "precision": 0.0, "recall": 0.0, "score_threshold": None}
        i = int(np.argmin(np.abs(self.precision - self.recall)))
        return self._point(i)

    def best_point(self) -> dict:
        if len(self.scores) == 0:
            return {"f1": 0.0, "precision": 0.0, "recall": 0.0, "score_threshold": None}
        return self._point(int(np.argmax(self.f1)))

    def _point(self, i: int) -> dict:
        return {
            "f1": float(self.f1[i]),
            "precision": float(self.precision[i]),
            "recall": float(self.recall[i]),
            "score_threshold": float(self.scores[i]),
        }

    def average_precision_coco(self) -> float:
        """101-point interpolated AP as pycocotools computes it (for cross-checks)."""
        if len(self.scores) == 0 or self.num_gt == 0:
            return 0.0
        p = self.precision.copy()
        for i in range(len(p) - 2, -1, -1):
            p[i] = max(p[i], p[i + 1])
        rec_pts = np.linspace(0, 1, 101)
        idx = np.searchsorted(self.recall, rec_pts, side="left")
        return float(np.mean([p[i] if i < len(p) else 0.0 for i in idx]))

    def to_dict(self, max_points: int = 200) -> dict:
        step = max(1, len(self.scores) // max_points)
        sel = np.r_[np.arange(0, len(self.scores), step), len(self.scores) - 1] if len(self.scores) else []
        sel = np.unique(np.asarray(sel, dtype=np.int64))
        return {
            "num_gt": self.num_gt,
            "num_detections": int(len(self.scores)),
            "scores": self.scores[sel].round(5).tolist(),
            "precision": self.precision[sel].round(5).tolist(),
            "recall": self.recall[sel].round(5).tolist(),
        }


def pr_curve(
    predictions: Sequence[tuple[np.ndarray, np.ndarray]],
    truths: Sequence[np.ndarray],
    iou_threshold: float,
    ignores: Sequence[np.ndarray] | None = None,
) -> tuple[PRCurve, list[np.ndarray]]:
    """P-R curve over a set of images.

    Args:
        predictions: per image (xyxy (D, 4), scores (D,)).
        truths: per image ground-truth xyxy (M, 4).
        iou_threshold: match threshold.
        ignores: per image ignore regions (G, 4), or ``None``; ignored detections leave the curve.

    Returns:
        (curve, matches): ``matches[i]`` is :func:`match_frame`'s result for image i.

    Raises:
        ValueError: different numbers of images.
    """
    if len(predictions) != len(truths):
        raise ValueError(f"{len(predictions)} predicted images but {len(truths)} ground-truth images")
    matches, all_scores, all_tp = [], [], []
    num_gt = 0
    for k, ((xyxy, scores), gt) in enumerate(zip(predictions, truths)):
        m = match_frame(xyxy, scores, gt, iou_threshold, None if ignores is None else ignores[k])
        matches.append(m)
        counted = m != IGNORED
        all_scores.append(np.asarray(scores, np.float64).reshape(-1)[counted])
        all_tp.append(m[counted] >= 0)
        num_gt += len(gt)
    scores = np.concatenate(all_scores) if all_scores else np.zeros(0)
    tp = np.concatenate(all_tp) if all_tp else np.zeros(0, bool)
    order = np.argsort(-scores, kind="stable")
    scores, tp = scores[order], tp[order]
    ctp = np.cumsum(tp)
    cfp = np.cumsum(~tp)
    precision = ctp / np.maximum(ctp + cfp, 1)
    recall = ctp / num_gt if num_gt else np.zeros_like(precision, dtype=np.float64)
    return PRCurve(scores, precision.astype(np.float64), recall.astype(np.float64), num_gt), matches


def quality_confusion(
    predictions: Sequence[Detections], truths: Sequence[FrameTruth], num_qualities: int, matches: Sequence[np.ndarray],
    min_score: float,
) -> np.ndarray:
    """(K, K) counts: rows = true quality, columns = predicted quality, over matched detections with score >= min_score."""
    cm = np.zeros((num_qualities, num_qualities), np.int64)
    for det, gt, m in zip(predictions, truths, matches):
        ok = (m >= 0) & (det.scores >= min_score)
        if ok.any():
            np.add.at(cm, (gt.quality[m[ok]], det.quality[ok]), 1)
    return cm


def _row_percent(cm: np.ndarray) -> np.ndarray:
    rows = cm.sum(axis=1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(rows > 0, 100.0 * cm / np.maximum(rows, 1), np.nan)


def recall_by_size(
    predictions: Sequence[Detections], truths: Sequence[FrameTruth], matches: Sequence[np.ndarray],
    score_threshold: float | None, iou: float, size_scales: Sequence[float] | None = None,
) -> dict:
    """How much of the ground truth is found, per bin of box side (:data:`SIZE_BINS`): where a model is blind.

    Args:
        predictions, truths: as :func:`evaluate_detections`.
        matches: :func:`match_frame`'s result per image at ``iou``.
        score_threshold: the operating point (``None``: no detection counts there).
        iou: the match IoU ``matches`` were made at (recorded).
        size_scales: per image, the factor from its pixels to the binned ones (``None``: 1).

    Returns:
        ``{"iou", "score_threshold", "pixels", "bins": [{"min_px", "max_px", "num_gt", "recall",
        "recall_any_score"}]}``; a bin's recalls are ``None`` when it holds no box.
    """
    if size_scales is not None and len(size_scales) != len(truths):
        raise ValueError(f"{len(size_scales)} size scales for {len(truths)} images")
    edges = np.asarray(SIZE_BINS)
    total, found, found_any = (np.zeros(len(edges) - 1, np.int64) for _ in range(3))
    thr = np.inf if score_threshold is None else score_threshold
    for i, (d, t, m) in enumerate(zip(predictions, truths, matches)):
        if not len(t):
            continue
        wh = np.clip(t.xyxy[:, 2:] - t.xyxy[:, :2], 0, None)
        side = np.sqrt(wh[:, 0] * wh[:, 1]) * (1.0 if size_scales is None else float(size_scales[i]))
        b = np.clip(np.searchsorted(edges, side, side="right") - 1, 0, len(edges) - 2)
        hit_any = np.zeros(len(t), bool)
        hit_any[m[m >= 0]] = True
        hit = np.zeros(len(t), bool)
        hit[m[(m >= 0) & (d.scores >= thr)]] = True
        np.add.at(total, b, 1)
        np.add.at(found, b, hit)
        np.add.at(found_any, b, hit_any)
    bins = [{"min_px": float(lo), "max_px": None if np.isinf(hi) else float(hi), "num_gt": int(n),
             "recall": float(f / n) if n else None, "recall_any_score": float(a / n) if n else None}
            for lo, hi, n, f, a in zip(edges[:-1], edges[1:], total, found, found_any)]
    return {"iou": iou, "score_threshold": score_threshold,
            "pixels": "image" if size_scales is None else "scaled (the network input's)", "bins": bins}


def evaluate_detections(
    predictions: Sequence[Detections],
    truths: Sequence[FrameTruth],
    qualities: QualityClasses,
    iou_thresholds: Sequence[float] = PAPER_IOU_THRESHOLDS,
    quality_iou: float = QUALITY_IOU,
    min_score: float = 0.5,
    per_quality: bool = False,
    size_scales: Sequence[float] | None = None,
) -> dict:
    """The paper's evaluation over a set of images.

    Args:
        predictions: one :class:`Detections` per image.
        truths: one :class:`FrameTruth` per image, same order.
        qualities: the quality classes.
        iou_thresholds: IoU thresholds of the P-R curves.
        quality_iou: IoU for the quality confusion matrix and juvenile recall (paper: 0.4).
        min_score: detections below this are left out of the confusion matrix.
        per_quality: also compute curves per quality class (MultiClass-FRCNN).
        size_scales: per image, the factor from its pixels to the ones ``recall_by_size`` bins by (the
            network input's, for a detector's scale); ``None``: the image's own pixels.

    Returns:
        A JSON-able dict: ``detection`` (per IoU: F1 at P=R, best F1, curve), ``quality``
        (confusion counts and row %, per-class and average accuracy), ``per_quality`` (if asked),
        ``juvenile`` (recall), ``recall_by_size`` (per :data:`SIZE_BINS` bin of the true box's side: its
        count and recall at the best-F1 score and at any score, at IoU 0.4), ``num_images``, ``num_gt``.

    Raises:
        ValueError: different numbers of images, or quality counts differing from ``qualities``.
    """
    if len(predictions) != len(truths):
        raise ValueError(f"{len(predictions)} predicted images but {len(truths)} ground-truth images")
    k = len(qualities)
    for i, d in enumerate(predictions):
        if d.num_qualities != k:
            raise ValueError(f"image {i}: detections have {d.num_qualities} quality classes, expected {k}")
    preds = [(d.xyxy, d.scores) for d in predictions]
    gts = [t.xyxy for t in truths]
    ignores = [t.ignore_xyxy for t in truths]
    result: dict = {"units": UNITS, "num_images": len(truths), "num_gt": int(sum(len(t) for t in truths)),
                    "num_ignore_regions": int(sum(len(t.ignore_xyxy) for t in truths)),
                    "qualities": list(qualities.names), "detection": {}, "curves": {}}
    matches_at_q = None
    curve_at_q = None
    for thr in iou_thresholds:
        curve, matches = pr_curve(preds, gts, float(thr), ignores)
        key = f"{float(thr):.1f}"
        result["detection"][key] = {"f1_equal_pr": curve.equal_point(), "best_f1": curve.best_point(),
                                    "ap_coco": curve.average_precision_coco()}
        result["curves"][key] = curve.to_dict()
        if abs(float(thr) - quality_iou) < 1e-9:
            matches_at_q, curve_at_q = matches, curve
    if matches_at_q is None:
        curve_at_q, matches_at_q = pr_curve(preds, gts, quality_iou, ignores)

    cm = quality_confusion(predictions, truths, k, matches_at_q, min_score)
    pct = _row_percent(cm)
    per_class = {qualities.name(i): (None if np.isnan(pct[i, i]) else float(pct[i, i])) for i in range(k)}
    valid = [v for v in per_class.values() if v is not None]
    result["quality"] = {
        "iou": quality_iou,
        "min_score": min_score,
        "confusion_counts": cm.tolist(),
        "confusion_row_percent": [[None if np.isnan(v) else round(float(v), 2) for v in row] for row in pct],
        "accuracy_per_quality": per_class,
        "average_accuracy": float(np.mean(valid)) if valid else None,
        "matched": int(cm.sum()),
    }

    # Juvenile recall at the IoU-0.4 operating point.
    thr_score = curve_at_q.equal_point()["score_threshold"]
    juv_total = int(sum(t.juvenile.sum() for t in truths))
    juv_found = 0
    adult_total = adult_found = 0
    for d, t, m in zip(predictions, truths, matches_at_q):
        keep = (m >= 0) & (d.scores >= (thr_score if thr_score is not None else np.inf))
        found = np.zeros(len(t), bool)
        found[m[keep]] = True
        juv_found += int((found & t.juvenile).sum())
        adult_found += int((found & ~t.juvenile).sum())
        adult_total += int((~t.juvenile).sum())
    result["juvenile"] = {
        "iou": quality_iou,
        "score_threshold": thr_score,
        "num_juvenile": juv_total,
        "recall_juvenile": (juv_found / juv_total) if juv_total else None,
        "recall_non_juvenile": (adult_found / adult_total) if adult_total else None,
    }

    result["recall_by_size"] = recall_by_size(predictions, truths, matches_at_q,
                                              curve_at_q.best_point()["score_threshold"], quality_iou, size_scales)

    if per_quality:
        result["per_quality"] = {}
        result["per_quality_curves"] = {}
        for qi, qname in enumerate(qualities.names):
            p_q = [(d.xyxy[d.quality == qi], d.scores[d.quality == qi]) for d in predictions]
            g_q = [t.xyxy[t.quality == qi] for t in truths]
            result["per_quality"][qname] = {}
            result["per_quality_curves"][qname] = {}
            for thr in iou_thresholds:
                curve, _ = pr_curve(p_q, g_q, float(thr), ignores)
                key = f"{float(thr):.1f}"
                result["per_quality"][qname][key] = {"f1_equal_pr": curve.equal_point(), "best_f1": curve.best_point()}
                result["per_quality_curves"][qname][key] = curve.to_dict()
    return result


def write_results(result: dict, out_dir: str | Path) -> Path:
    """Write ``results.json`` into ``out_dir``; returns its path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "results.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=2), encoding="utf-8")
    tmp.replace(path)
    return path


#: Curves closer than this (precision, 0-1, at every recall both reach; and in their largest recall) are drawn
#: as one line with one legend entry: on a 5-inch plot they would lie under each other's line width.
OVERLAP_TOLERANCE = 0.01
_LINE_STYLES = ("-", "--", "-.", ":")


def _curve_distance(a: dict, b: dict) -> float:
    """Largest gap between two P-R curves: in precision at a common recall, or in the largest recall."""
    ra, pa = np.asarray(a["recall"], float), np.asarray(a["precision"], float)
    rb, pb = np.asarray(b["recall"], float), np.asarray(b["precision"], float)
    if ra.size == 0 or rb.size == 0:
        return 0.0 if ra.size == rb.size else 1.0
    top = min(ra[-1], rb[-1])
    grid = np.linspace(0.0, top, 101)
    gap = np.abs(np.interp(grid, ra, pa) - np.interp(grid, rb, pb)).max() if top > 0 else 0.0
    return float(max(gap, abs(ra[-1] - rb[-1])))


def curve_groups(curves: dict, tolerance: float = OVERLAP_TOLERANCE) -> list[list[str]]:
    """The IoU keys of ``curves`` in order, consecutive ones that overlap (within ``tolerance``) grouped."""
    groups: list[list[str]] = []
    for key in sorted(curves, key=float):
        if groups and _curve_distance(curves[groups[-1][0]], curves[key]) <= tolerance:
            groups[-1].append(key)
        else:
            groups.append([key])
    return groups


def _f1_label(f1s: list[float]) -> str:
    lo, hi = 100 * min(f1s), 100 * max(f1s)
    return f"F1 {lo:.1f}" if f"{lo:.1f}" == f"{hi:.1f}" else f"F1 {lo:.1f}-{hi:.1f}"


def _draw_curves(ax, curves: dict, detection: dict, label: str) -> int:
    """One line per group of overlapping curves, its legend naming every IoU in it; returns the lines drawn."""
    import matplotlib.pyplot as plt

    colours = plt.get_cmap("viridis")
    groups = curve_groups(curves)
    for i, keys in enumerate(groups):
        c = curves[keys[0]]
        f1s = [detection.get(k, {}).get("f1_equal_pr", {}).get("f1", 0.0) for k in keys]
        ious = f"IoU {keys[0]}" if len(keys) == 1 else f"IoU {keys[0]}-{keys[-1]} (overlapping)"
        ax.plot(c["recall"], c["precision"], _LINE_STYLES[i % len(_LINE_STYLES)],
                color=colours(i / max(1, len(groups) - 1) * 0.9), linewidth=1.8,
                label=f"{ious}, {_f1_label(f1s)}")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("Recall")
    ax.set_ylabel("Precision")
    ax.set_title(label, fontsize=10)
    ax.grid(alpha=0.3)
    if groups and any(len(curves[k[0]]["recall"]) for k in groups):
        ax.legend(loc="lower left", fontsize=7)
    else:
        ax.text(0.5, 0.5, "no detections", ha="center", va="center", transform=ax.transAxes)
    return len(groups)


def write_plots(result: dict, out_dir: str | Path, title: str = "") -> list[Path]:
    """P-R curves (like the paper's figures), per-quality curves and the quality confusion matrix as PNGs.

    Curves of different IoU thresholds that lie on top of each other are drawn once, their legend entry
    naming every threshold they stand for, so each legend entry is a line one can see. The confusion matrix
    shows row percent and the count of matched detections in each cell.

    Returns:
        The paths written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []

    fig, ax = plt.subplots(figsize=(5, 4.5))
    f1 = result["detection"].get(f"{QUALITY_IOU:.1f}", {}).get("f1_equal_pr", {}).get("f1", float("nan"))
    _draw_curves(ax, result["curves"], result["detection"],
                 f"{title} any fruit (F1@0.4 = {100 * f1:.1f})".strip())
    fig.tight_layout()
    p = out / "pr_curves.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    if "per_quality_curves" in result:
        names = list(result["per_quality_curves"])
        fig, axes = plt.subplots(1, len(names), figsize=(4.5 * len(names), 4.2), squeeze=False)
        for ax, q in zip(axes[0], names):
            f1q = result["per_quality"][q].get(f"{QUALITY_IOU:.1f}", {}).get("f1_equal_pr", {}).get("f1", float("nan"))
            _draw_curves(ax, result["per_quality_curves"][q], result["per_quality"][q],
                         f"{q} (F1@0.4 = {100 * f1q:.1f})")
        fig.suptitle(f"{title} per quality: detections graded Q against the fruit of quality Q".strip(), fontsize=10)
        fig.tight_layout()
        p = out / "pr_curves_per_quality.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)

    q = result["quality"]
    pct = np.array([[np.nan if v is None else v for v in row] for row in q["confusion_row_percent"]], float)
    counts = np.asarray(q["confusion_counts"], np.int64)
    names = result["qualities"]
    fig, ax = plt.subplots(figsize=(1.6 * len(names) + 1.6, 1.4 * len(names) + 1.4))
    ax.imshow(np.nan_to_num(pct), cmap="Blues", vmin=0, vmax=100)
    for i in range(len(names)):
        for j in range(len(names)):
            v = pct[i, j]
            ax.text(j, i, "-" if np.isnan(v) else f"{v:.1f} %\n({counts[i, j]})", ha="center", va="center",
                    fontsize=9, color="white" if (not np.isnan(v) and v > 60) else "black")
    ax.set_xticks(range(len(names)), names)
    ax.set_yticks(range(len(names)), [f"{n} ({counts[i].sum()})" for i, n in enumerate(names)])
    ax.set_xlabel("predicted quality")
    ax.set_ylabel("true quality (matched fruit)")
    avg = q["average_accuracy"]
    ax.set_title(f"quality @ IoU {q['iou']}: row %, (count)\navg accuracy {avg:.1f} %" if avg is not None
                 else f"quality @ IoU {q['iou']}: no matched fruit", fontsize=10)
    fig.tight_layout()
    p = out / "quality_confusion.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    return paths
