"""The paper's detection evaluation on hand-built cases with known answers, cross-checked with pycocotools."""

import contextlib
import io

import numpy as np
import pytest

from pepperq.detect.metrics import (
    FrameTruth,
    evaluate_detections,
    iou_matrix,
    match_frame,
    pr_curve,
    write_plots,
    write_results,
)
from pepperq.types import Detections, QualityClasses

Q = QualityClasses()


def _det(boxes, scores, quality):
    return Detections.from_labels(np.array(boxes, np.float32).reshape(-1, 4), quality, 3,
                                  scores=np.array(scores, np.float32))


def _scene():
    """Image 1: gt A, B; dets TP(A) 0.9, duplicate of A 0.8 (FP), TP(B) 0.7. Image 2: gt C; a far FP 0.6."""
    preds = [
        _det([[0, 0, 10, 10], [1, 0, 11, 10], [20, 0, 30, 10]], [0.9, 0.8, 0.7], [2, 2, 0]),
        _det([[50, 50, 60, 60]], [0.6], [1]),
    ]
    truths = [FrameTruth([[0, 0, 10, 10], [20, 0, 30, 10]], [2, 1]), FrameTruth([[0, 0, 10, 10]], [0])]
    return preds, truths


def test_iou_matrix_known_values():
    iou = iou_matrix([[0, 0, 10, 10]], [[0, 0, 10, 10], [5, 0, 15, 10], [20, 20, 30, 30], [0, 0, 0, 0]])
    np.testing.assert_allclose(iou, [[1.0, 50 / 150, 0.0, 0.0]])
    assert iou_matrix(np.zeros((0, 4)), [[0, 0, 1, 1]]).shape == (0, 1)


def test_matching_is_one_per_gt_highest_score_first():
    gt = [[0, 0, 10, 10]]
    # The lower-scored detection overlaps better, but the higher score is matched first.
    m = match_frame(np.array([[0, 0, 10, 20], [0, 0, 10, 10]], float), np.array([0.9, 0.5]), np.array(gt, float), 0.4)
    assert m.tolist() == [0, -1]
    # A detection between two boxes takes the one it overlaps most; below the threshold it is unmatched.
    m = match_frame(np.array([[4, 0, 14, 10]], float), np.array([0.5]), np.array([[0, 0, 10, 10], [6, 0, 16, 10]], float), 0.4)
    assert m.tolist() == [1]
    assert match_frame(np.array([[4, 0, 14, 10]], float), np.array([0.5]), np.array(gt, float), 0.5).tolist() == [-1]
    assert match_frame(np.zeros((0, 4)), np.zeros(0), np.array(gt, float), 0.4).tolist() == []


def test_pr_curve_and_f1_hand_computed():
    preds, truths = _scene()
    curve, matches = pr_curve([(d.xyxy, d.scores) for d in preds], [t.xyxy for t in truths], 0.4)
    # Sorted: 0.9 TP, 0.8 FP, 0.7 TP, 0.6 FP; 3 ground-truth boxes.
    np.testing.assert_allclose(curve.precision, [1, 1 / 2, 2 / 3, 1 / 2])
    np.testing.assert_allclose(curve.recall, [1 / 3, 1 / 3, 2 / 3, 2 / 3])
    eq = curve.equal_point()
    assert eq["score_threshold"] == pytest.approx(0.7) and eq["f1"] == pytest.approx(2 / 3)
    assert curve.best_point()["f1"] == pytest.approx(2 / 3)
    assert matches[0].tolist() == [0, -1, 1] and matches[1].tolist() == [-1]


def test_equal_point_differs_from_best_f1():
    # gt 4; dets: TP .9, TP .8, TP .7, FP .6, FP .5, TP .4
    gt = [[i * 20, 0, i * 20 + 10, 10] for i in range(4)]
    boxes = [gt[0], gt[1], gt[2], [100, 100, 110, 110], [120, 100, 130, 110], gt[3]]
    curve, _ = pr_curve([(np.array(boxes, float), np.array([0.9, 0.8, 0.7, 0.6, 0.5, 0.4]))], [np.array(gt, float)], 0.5)
    # P: 1, 1, 1, .75, .6, .667 ; R: .25, .5, .75, .75, .75, 1
    eq = curve.equal_point()
    assert eq["precision"] == pytest.approx(0.75) and eq["recall"] == pytest.approx(0.75)  # first |P-R| = 0 point
    assert eq["f1"] == pytest.approx(0.75)
    assert eq["score_threshold"] == pytest.approx(0.6)
    best = curve.best_point()  # F1 per point: .4, .667, .857, .75, .667, .8
    assert best["f1"] == pytest.approx(6 / 7) and best["score_threshold"] == pytest.approx(0.7)


def test_quality_confusion_and_average_accuracy():
    preds, truths = _scene()
    r = evaluate_detections(preds, truths, Q, iou_thresholds=(0.4,), min_score=0.5)
    # matched: A (true red, predicted red), B (true mixed, predicted green)
    assert r["quality"]["confusion_counts"] == [[0, 0, 0], [1, 0, 0], [0, 0, 1]]
    assert r["quality"]["accuracy_per_quality"] == {"green": None, "mixed": 0.0, "red": 100.0}
    assert r["quality"]["average_accuracy"] == pytest.approx(50.0)
    assert r["quality"]["confusion_row_percent"][1] == [100.0, 0.0, 0.0]
    # A min_score above the matched detections' scores leaves the matrix empty.
    r = evaluate_detections(preds, truths, Q, iou_thresholds=(0.4,), min_score=0.95)
    assert r["quality"]["matched"] == 0 and r["quality"]["average_accuracy"] is None


def test_per_quality_curves_multiclass():
    preds, truths = _scene()
    r = evaluate_detections(preds, truths, Q, iou_thresholds=(0.4,), per_quality=True)
    # red: dets .9 (TP A), .8 (FP dup); 1 red gt -> P=R=1 at .9
    assert r["per_quality"]["red"]["0.4"]["f1_equal_pr"]["f1"] == pytest.approx(1.0)
    # green: det .7 at B (B is mixed -> FP); gt C green missed -> F1 0
    assert r["per_quality"]["green"]["0.4"]["f1_equal_pr"]["f1"] == 0.0


def test_juvenile_recall_at_operating_point():
    preds, truths = _scene()
    truths = [FrameTruth(truths[0].xyxy, truths[0].quality, [False, True]), FrameTruth(truths[1].xyxy, [0], [True])]
    r = evaluate_detections(preds, truths, Q, iou_thresholds=(0.4,))
    # operating threshold 0.7 keeps TP(A) and TP(B): B juvenile found, C juvenile missed.
    assert r["juvenile"]["recall_juvenile"] == pytest.approx(0.5)
    assert r["juvenile"]["recall_non_juvenile"] == pytest.approx(1.0)


def test_recall_by_size_bins_the_true_boxes_and_counts_them_found_at_best_f1_and_at_any_score():
    """Three 10 px boxes and one 100 px box: the big one found only below the best-F1 score; scaled x4 the small
    boxes move into the 32-48 px bin. An image without boxes adds nothing."""
    truths = [FrameTruth([[0, 0, 10, 10], [20, 0, 30, 10], [40, 0, 50, 10], [100, 100, 200, 200]], [0, 0, 0, 2]),
              FrameTruth(np.zeros((0, 4)), [])]
    preds = [_det([[0, 0, 10, 10], [20, 0, 30, 10], [40, 0, 50, 10], [100, 100, 200, 200], [300, 300, 310, 310],
                   [320, 300, 330, 310]], [0.9, 0.9, 0.9, 0.1, 0.5, 0.5], [0, 0, 0, 2, 0, 0]),
             _det([[0, 0, 10, 10]], [0.05], [0])]
    r = evaluate_detections(preds, truths, Q, iou_thresholds=(0.4,))["recall_by_size"]
    assert r["score_threshold"] == pytest.approx(0.9) and r["pixels"] == "image"
    by = {b["min_px"]: b for b in r["bins"]}
    assert (by[0.0]["num_gt"], by[0.0]["recall"], by[0.0]["recall_any_score"]) == (3, 1.0, 1.0)
    assert (by[96.0]["num_gt"], by[96.0]["recall"], by[96.0]["recall_any_score"]) == (1, 0.0, 1.0)
    assert by[16.0]["num_gt"] == 0 and by[16.0]["recall"] is None
    assert sum(b["num_gt"] for b in r["bins"]) == 4 and r["bins"][-1]["max_px"] is None
    scaled = evaluate_detections(preds, truths, Q, iou_thresholds=(0.4,), size_scales=[4.0, 1.0])["recall_by_size"]
    by = {b["min_px"]: b["num_gt"] for b in scaled["bins"]}
    assert by[32.0] == 3 and by[192.0] == 1 and by[0.0] == 0
    with pytest.raises(ValueError, match="1 size scales for 2 images"):
        evaluate_detections(preds, truths, Q, size_scales=[1.0])


def test_empty_frames_and_no_detections(tmp_path):
    r = evaluate_detections([Detections.empty(3)] * 2, [FrameTruth(np.zeros((0, 4)), []), FrameTruth([[0, 0, 5, 5]], [1])], Q)
    assert r["detection"]["0.4"]["f1_equal_pr"]["f1"] == 0.0 and r["num_gt"] == 1
    write_results(r, tmp_path)
    paths = write_plots(r, tmp_path)
    assert all(p.stat().st_size > 0 for p in paths)
    with pytest.raises(ValueError, match="ground-truth images"):
        evaluate_detections([Detections.empty(3)], [], Q)


def test_plots_and_json(tmp_path):
    preds, truths = _scene()
    r = evaluate_detections(preds, truths, Q, per_quality=True)
    assert set(r["detection"]) == {"0.2", "0.3", "0.4", "0.5", "0.6", "0.7", "0.8"}
    assert write_results(r, tmp_path).is_file()
    names = {p.name for p in write_plots(r, tmp_path, title="parallel")}
    assert names == {"pr_curves.png", "pr_curves_per_quality.png", "quality_confusion.png"}


def test_cross_check_with_pycocotools():
    """Our matching + curve reproduce COCOeval's AP@0.5 and AP@0.75 (101-point) on a random scene set."""
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    rng = np.random.default_rng(3)
    images, anns, dets, preds, truths = [], [], [], [], []
    for i in range(12):
        n = int(rng.integers(0, 6))
        xy = rng.uniform(0, 200, (n, 2))
        wh = rng.uniform(15, 60, (n, 2))
        gt = np.concatenate([xy, xy + wh], 1)
        images.append({"id": i + 1, "width": 300, "height": 300})
        for b in gt:
            anns.append({"id": len(anns) + 1, "image_id": i + 1, "category_id": 1, "iscrowd": 0,
                         "bbox": [b[0], b[1], b[2] - b[0], b[3] - b[1]], "area": float((b[2] - b[0]) * (b[3] - b[1]))})
        # detections: jittered copies of some gt, plus random false positives
        keep = gt[rng.random(n) < 0.8]
        jit = keep + rng.normal(0, 6, keep.shape)
        fp_xy = rng.uniform(0, 200, (int(rng.integers(0, 3)), 2))
        fps = np.concatenate([fp_xy, fp_xy + rng.uniform(15, 60, fp_xy.shape)], 1)
        boxes = np.concatenate([jit, fps]).reshape(-1, 4)
        boxes = np.concatenate([np.minimum(boxes[:, :2], boxes[:, 2:]), np.maximum(boxes[:, :2], boxes[:, 2:])], 1)
        scores = rng.uniform(0.05, 1.0, len(boxes))
        for b, s in zip(boxes, scores):
            dets.append({"image_id": i + 1, "category_id": 1, "score": float(s),
                         "bbox": [b[0], b[1], b[2] - b[0], b[3] - b[1]]})
        preds.append((boxes, scores))
        truths.append(gt)
    coco = COCO()
    coco.dataset = {"images": images, "annotations": anns, "categories": [{"id": 1, "name": "fruit"}]}
    with contextlib.redirect_stdout(io.StringIO()):
        coco.createIndex()
        ev = COCOeval(coco, coco.loadRes(dets), "bbox")
        ev.params.areaRng = [[0, 1e10]] * 4  # no area-range filtering
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    for thr, stat in ((0.5, 1), (0.75, 2)):
        curve, _ = pr_curve(preds, truths, thr)
        assert curve.average_precision_coco() == pytest.approx(ev.stats[stat], abs=1e-6)
    # COCOeval's max recall at IoU 0.5 (100 dets per image) equals our final recall.
    curve, _ = pr_curve(preds, truths, 0.5)
    assert curve.recall[-1] == pytest.approx(ev.eval["recall"][0, 0, 0, 2], abs=1e-9)


def test_ignore_regions_neither_reward_nor_penalise():
    from pepperq.detect.metrics import IGNORED

    gt = np.array([[0, 0, 10, 10]], float)
    ignore = np.array([[50, 50, 60, 60]], float)
    dets = np.array([[0, 0, 10, 10], [50, 50, 60, 61], [0, 0, 10, 10], [80, 80, 90, 90]], float)
    scores = np.array([0.9, 0.8, 0.7, 0.6])
    m = match_frame(dets, scores, gt, 0.5, ignore)
    # the duplicate of the matched gt is a false positive even if it also... it does not overlap the ignore region
    assert m.tolist() == [0, IGNORED, -1, -1]
    curve, _ = pr_curve([(dets, scores)], [gt], 0.5, [ignore])
    np.testing.assert_allclose(curve.precision, [1, 1 / 2, 1 / 3])  # the ignored detection left the curve
    np.testing.assert_allclose(curve.recall, [1, 1, 1])
    t = FrameTruth(gt, [0], ignore_xyxy=ignore)
    r = evaluate_detections([_det(dets, scores, [0, 0, 0, 0])], [t], Q, iou_thresholds=(0.5,))
    assert r["num_gt"] == 1 and r["num_ignore_regions"] == 1
    assert r["curves"]["0.5"]["num_detections"] == 3
