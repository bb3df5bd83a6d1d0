"""pepperq evaluate's error review: which labels were missed, which detections were false, drawn to look at."""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np
import pytest

from pepperq.detect.data import Sample
from pepperq.detect.metrics import FrameTruth
from pepperq.detect.review import TILE_PX, review_errors, write_review
from pepperq.types import Detections, QualityClasses

Q = QualityClasses()


def _det(boxes, scores, quality):
    return Detections.from_labels(np.array(boxes, np.float32).reshape(-1, 4), quality, 3,
                                  scores=np.array(scores, np.float32))


def _truth(boxes, quality, ignore=None):
    return FrameTruth(np.array(boxes, np.float32).reshape(-1, 4), np.array(quality, np.int64),
                      ignore_xyxy=None if ignore is None else np.array(ignore, np.float32).reshape(-1, 4))


def test_missed_labels_and_false_positives_at_the_operating_point():
    truths = [_truth([[10, 10, 50, 50], [100, 100, 200, 200], [300, 300, 320, 320]], [0, 2, 1]),
              _truth([[0, 0, 30, 30]], [1], ignore=[[200, 0, 260, 60]])]
    preds = [_det([[12, 12, 50, 52],       # finds label 0
                   [105, 100, 200, 205],   # finds label 1, but scores below the operating point
                   [400, 400, 440, 440]],  # nothing there: a false positive
                  [0.9, 0.2, 0.7], [0, 2, 2]),
             _det([[200, 0, 258, 60],      # on the ignore region: no error
                   [5, 0, 35, 30]],        # beside the label (IoU 0.71): found
                  [0.8, 0.6], [1, 1])]
    items = review_errors(preds, truths, min_score=0.5)
    missed = [it for it in items if it.kind == "missed"]
    fps = [it for it in items if it.kind == "false_positive"]
    # Label 1 (below the threshold) and label 2 are missed, the larger first; the low score still overlaps label 1.
    assert [(it.image, it.xyxy, it.quality) for it in missed] == [(0, (100, 100, 200, 200), 2), (0, (300, 300, 320, 320), 1)]
    assert missed[0].best_iou == 0.0 and np.isnan(missed[0].score)  # only detections >= 0.5 are looked at
    assert [(it.image, it.xyxy, it.score, it.quality) for it in fps] == [(0, (400, 400, 440, 440), pytest.approx(0.7), 2)]
    assert items == missed + fps
    # At a lower operating point the 0.2 detection finds label 1.
    assert [it.xyxy for it in review_errors(preds, truths, 0.1) if it.kind == "missed"] == [(300, 300, 320, 320)]


def test_false_positives_come_highest_score_first_and_a_shifted_label_shows_in_best_iou():
    truths = [_truth([[100, 100, 140, 140]], [0])]
    preds = [_det([[120, 100, 160, 140], [300, 0, 340, 40], [0, 300, 40, 340]], [0.6, 0.9, 0.7], [0, 0, 0])]
    items = review_errors(preds, truths, 0.5)
    fps = [it for it in items if it.kind == "false_positive"]
    assert [it.score for it in fps] == pytest.approx([0.9, 0.7, 0.6])
    # The 0.6 detection sits half a fruit beside the label: IoU 1/3, below the 0.4 that matches.
    assert fps[2].best_iou == pytest.approx(1 / 3, abs=1e-6)
    missed = [it for it in items if it.kind == "missed"]
    assert len(missed) == 1 and missed[0].best_iou == pytest.approx(1 / 3, abs=1e-6)


def test_empty_frames_give_no_errors_and_lengths_must_agree():
    empty_pred = _det(np.zeros((0, 4)), [], [])
    assert review_errors([empty_pred], [_truth(np.zeros((0, 4)), [])], 0.5) == []
    only_truth = review_errors([empty_pred], [_truth([[0, 0, 10, 10]], [0])], 0.5)
    assert [it.kind for it in only_truth] == ["missed"] and only_truth[0].best_iou == 0.0
    only_pred = review_errors([_det([[0, 0, 10, 10]], [0.9], [1])], [_truth(np.zeros((0, 4)), [])], 0.5)
    assert [it.kind for it in only_pred] == ["false_positive"] and only_pred[0].best_iou == 0.0
    with pytest.raises(ValueError, match="2 predictions for 1 images"):
        review_errors([empty_pred, empty_pred], [_truth(np.zeros((0, 4)), [])], 0.5)


def _sample(tmp_path: Path, name: str, colour, size=(320, 240)) -> Sample:
    img = np.zeros((size[1], size[0], 3), np.uint8)
    img[:] = colour
    path = tmp_path / name
    cv2.imwrite(str(path), img)
    z = np.zeros((0, 4), np.float32)
    return Sample(path, 1, size[0], size[1], z, np.zeros(0, np.int64), np.zeros(0, bool))


def test_review_files_list_every_error_and_draw_the_first_n_of_each_kind(tmp_path):
    samples = [_sample(tmp_path, "a.png", (0, 0, 200)), _sample(tmp_path, "b.png", (200, 0, 0))]
    truths = [_truth([[10, 10, 60, 60], [100, 100, 120, 120], [200, 50, 230, 80]], [0, 1, 2]), _truth([], [])]
    preds = [_det(np.zeros((0, 4)), [], []), _det([[20, 20, 60, 60], [300, 200, 330, 250]], [0.9, 0.8], [2, 0])]
    items = review_errors(preds, truths, 0.5)
    out = tmp_path / "eval"
    written = write_review(items, samples, Q, out, max_tiles=2)
    assert [p.name for p in written] == ["review.csv", "review_missed.jpg", "review_false_positives.jpg"]
    rows = list(csv.DictReader((out / "review.csv").open()))
    assert [r["kind"] for r in rows] == ["missed"] * 3 + ["false_positive"] * 2  # every error, not only those drawn
    assert rows[0]["image"].endswith("a.png") and rows[0]["quality"] == "green" and rows[0]["score"] == ""
    assert rows[3]["image"].endswith("b.png") and rows[3]["score"] == "0.900" and rows[3]["quality"] == "red"
    missed = cv2.imread(str(out / "review_missed.jpg"))
    assert missed.shape == (TILE_PX, 8 * TILE_PX, 3)  # 2 tiles drawn, one sheet row
    # The tiles are crops of the image the error is in (red frame a, blue frame b, BGR); blank tiles fill the row.
    assert missed[TILE_PX // 2, TILE_PX // 2, 2] > 150 and missed[TILE_PX // 2, 2 * TILE_PX + 60].max() < 30
    fps = cv2.imread(str(out / "review_false_positives.jpg"))
    assert fps[TILE_PX // 2, TILE_PX // 2 + 20, 0] > 150
    # Nothing to draw with max_tiles 0, and no sheet for a kind with no errors.
    assert [p.name for p in write_review(items, samples, Q, tmp_path / "e2", max_tiles=0)] == ["review.csv"]
    no_fp = [it for it in items if it.kind == "missed"]
    assert [p.name for p in write_review(no_fp, samples, Q, tmp_path / "e3")] == ["review.csv", "review_missed.jpg"]


def test_an_image_gone_since_evaluation_is_named(tmp_path):
    samples = [_sample(tmp_path, "a.png", (0, 0, 200))]
    items = review_errors([_det(np.zeros((0, 4)), [], [])], [_truth([[10, 10, 60, 60]], [0])], 0.5)
    samples[0].path.unlink()
    with pytest.raises(OSError, match="a.png: image unreadable"):
        write_review(items, samples, Q, tmp_path / "eval")


def test_the_tile_count_is_bounded_by_what_a_jpeg_can_hold(tmp_path, capsys):
    from pepperq.cli import main
    from pepperq.detect.review import MAX_TILES, TILES_PER_ROW

    assert -(-MAX_TILES // TILES_PER_ROW) * TILE_PX <= 65500  # libjpeg's largest dimension
    samples = [_sample(tmp_path, "a.png", (0, 0, 200))]
    items = review_errors([_det(np.zeros((0, 4)), [], [])], [_truth([[10, 10, 60, 60]], [0])], 0.5)
    for bad in (-1, MAX_TILES + 1):
        with pytest.raises(ValueError, match=f"max_tiles must be 0-{MAX_TILES}"):
            write_review(items, samples, Q, tmp_path / "eval", max_tiles=bad)
    with pytest.raises(SystemExit):
        main(["evaluate", "--coco", "x.json", "--images", ".", "--out", str(tmp_path / "e"),
              "--review", str(MAX_TILES + 1)])
    assert "at most 4000 tiles" in capsys.readouterr().err and MAX_TILES == 4000


def test_missed_labels_come_largest_first_across_images():
    truths = [_truth([[0, 0, 10, 10], [50, 50, 90, 90]], [0, 1]), _truth([[0, 0, 60, 60], [100, 100, 120, 120]], [2, 0])]
    empty = _det(np.zeros((0, 4)), [], [])
    items = review_errors([empty, empty], truths, 0.5)
    assert [(it.image, it.xyxy[2] - it.xyxy[0]) for it in items] == [(1, 60), (0, 40), (1, 20), (0, 10)]
