"""What a researcher reads after training / evaluation: results.csv + plot, legends, confusion counts, drawn labels."""

from __future__ import annotations

import csv

import cv2
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from pepperq.cli import main  # noqa: E402
from pepperq.detect.draw import bgr_colours, draw_detections, label_box  # noqa: E402
from pepperq.detect.metrics import FrameTruth, _draw_curves, curve_groups, evaluate_detections  # noqa: E402
from pepperq.detect.run_log import RunLog, plot_results, read_results  # noqa: E402
from pepperq.types import Detections, QualityClasses, quality_colours  # noqa: E402

from .conftest import write_coco  # noqa: E402
from .test_train_cli import TINY_ARGS  # noqa: E402

Q = QualityClasses()


def _det(boxes, scores, quality):
    return Detections.from_labels(np.array(boxes, np.float32).reshape(-1, 4), quality, 3,
                                  scores=np.array(scores, np.float32))


# ------------------------------------------------------------------------------------------------ training
def test_training_writes_results_csv_and_plot_and_never_overwrites_a_run(tmp_path, capsys):
    js = write_coco(tmp_path / "data", n_images=6)
    run = tmp_path / "run"
    base = ["train", "--coco", str(js), "--images", str(tmp_path / "data" / "images"), "--out", str(run),
            "--batch-size", "2", "--val-fraction", "0.34", "--warmup-iters", "2", *TINY_ARGS]
    assert main(base + ["--epochs", "2"]) == 0
    err = capsys.readouterr().err
    assert "scratch recipe: lr 0.002" in err and "best val F1@0.4 " in err
    rows = read_results(run / "results.csv")
    train = [r for r in rows if r["kind"] == "train"]
    val = [r for r in rows if r["kind"] == "val"]
    assert [int(r["step"]) for r in train] == [1, 2, 3, 4]  # 4 train images / batch 2 x 2 epochs
    assert all(float(r["loss"]) > 0 and float(r["lr"]) > 0 for r in train)
    assert [int(r["step"]) for r in val] == [2, 4]
    for r in val:  # one unit: percent
        assert 0.0 <= float(r["val_f1_04_pct"]) <= 100.0
        assert {f"val_acc_{q}_pct" for q in Q.names} <= set(r)
    png = cv2.imread(str(run / "results.png"))
    assert png is not None and png.shape[1] >= 800

    # Resuming continues the file, no step twice.
    assert main(base + ["--epochs", "3", "--resume"]) == 0
    steps = [int(r["step"]) for r in read_results(run / "results.csv") if r["kind"] == "train"]
    assert steps == [1, 2, 3, 4, 5, 6]

    # The same --out again: a new numbered run, the first one untouched.
    before = (run / "model.safetensors").read_bytes()
    assert main(base + ["--epochs", "1"]) == 0
    assert "run2" in capsys.readouterr().err
    assert (tmp_path / "run2" / "results.csv").is_file() and (run / "model.safetensors").read_bytes() == before


def test_resumed_log_drops_the_rows_after_its_checkpoint(tmp_path):
    log = RunLog(tmp_path, Q.names)
    for step in range(1, 6):
        log.step(step, 0, 1e-3, {"loss": 1.0 / step, "loss_classifier": 0.5})
    log.validation(5, 0, {"val_f1_04": 0.5, "val_best_f1_04": 0.6, "val_quality_acc": 70.0,
                          "val_quality_per_class": {"green": 80.0, "mixed": None, "red": 60.0}})
    log.close()
    again = RunLog(tmp_path, Q.names, keep_upto_step=3)  # the checkpoint was at step 3: 4, 5 are trained again
    again.close()
    rows = read_results(tmp_path / "results.csv")
    assert [(r["kind"], int(r["step"])) for r in rows] == [("train", 1), ("train", 2), ("train", 3)]
    fresh = RunLog(tmp_path, Q.names)  # a new run starts afresh
    fresh.close()
    assert read_results(tmp_path / "results.csv") == []
    # Percent in the file; the empty per-class accuracy stays empty, not 0.
    (tmp_path / "b").mkdir()
    log = RunLog(tmp_path / "b", Q.names)
    log.validation(1, 0, {"val_f1_04": 0.25, "val_best_f1_04": 0.3, "val_quality_acc": 50.0,
                          "val_quality_per_class": {"green": 50.0, "mixed": None, "red": 50.0}})
    log.close()
    with open(tmp_path / "b" / "results.csv", newline="") as fh:
        (row,) = list(csv.DictReader(fh))
    assert row["val_f1_04_pct"] == "25.00" and row["val_acc_mixed_pct"] == "" and row["val_acc_red_pct"] == "50.00"
    assert plot_results(tmp_path / "b" / "results.csv", tmp_path / "b" / "p.png").stat().st_size > 1000


# ------------------------------------------------------------------------------------------------ evaluation
def _curves_scene():
    """One gt per image; a det at IoU 1 and one at IoU 0.625 (100 / 160 px) with the other gt."""
    preds = [_det([[0, 0, 10, 10]], [0.9], [0]), _det([[0, 0, 10, 16]], [0.8], [2])]
    truths = [FrameTruth([[0, 0, 10, 10]], [0]), FrameTruth([[0, 6, 10, 16]], [2])]
    return evaluate_detections(preds, truths, Q, per_quality=True)


def test_overlapping_curves_share_one_legend_entry_and_every_entry_is_a_line():
    r = _curves_scene()
    groups = curve_groups(r["curves"])
    assert groups == [["0.2", "0.3", "0.4", "0.5", "0.6"], ["0.7", "0.8"]]
    fig, ax = plt.subplots()
    assert _draw_curves(ax, r["curves"], r["detection"], "t") == 2
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert len(labels) == len(ax.lines) == 2
    assert labels[0].startswith("IoU 0.2-0.6 (overlapping), F1 100.0") and labels[1].startswith("IoU 0.7-0.8 (overlapping), F1 50.0")
    plt.close(fig)


def test_evaluate_writes_counts_in_the_confusion_and_prints_percent(tmp_path, capsys):
    js = write_coco(tmp_path / "data", n_images=4)
    run = tmp_path / "run"
    assert main(["train", "--coco", str(js), "--images", str(tmp_path / "data" / "images"), "--out", str(run),
                 "--epochs", "1", "--val-fraction", "0", *TINY_ARGS]) == 0
    out = tmp_path / "eval"
    args = ["evaluate", "--model", str(run / "model.safetensors"), "--coco", str(js), "--images",
            str(tmp_path / "data" / "images"), "--out", str(out), "--min-score", "0"]
    assert main(args) == 0
    captured = capsys.readouterr()
    printed = captured.out
    assert "F1@0.4 (P=R) " in printed and " %" in printed
    f1_text = printed.split("F1@0.4 (P=R) ")[1].split(" %")[0]
    assert f1_text == "n/a" or (0 <= float(f1_text) <= 100 and "." in f1_text and len(f1_text.split(".")[1]) == 1)
    import json

    doc = json.loads((out / "results.json").read_text())
    assert doc["units"]["f1"] == "fraction 0-1" and doc["units"]["average_accuracy"] == "percent"
    assert {p.name for p in out.glob("*.png")} == {"pr_curves.png", "pr_curves_per_quality.png",
                                                     "quality_confusion.png"}
    # The error review: every missed label and false positive at the P=R point, in review.csv.
    rows = list(csv.DictReader((out / "review.csv").open()))
    op = doc["detection"]["0.4"]["f1_equal_pr"]
    n_gt = doc["num_gt"]
    missed = sum(r["kind"] == "missed" for r in rows)
    assert missed == round(n_gt * (1 - op["recall"]))
    assert f"review: {missed} missed labels" in captured.err
    assert main(args) == 0  # again: eval2, the first kept
    assert (tmp_path / "eval2" / "results.json").is_file()


# ------------------------------------------------------------------------------------------------ drawing
def test_drawn_labels_use_the_report_colours_and_stay_inside_the_image():
    assert bgr_colours(3)[0][1] > bgr_colours(3)[0][2]  # least ripe is green
    assert bgr_colours(3)[2][2] > bgr_colours(3)[2][1]  # ripest is red (no longer drawn green)
    for hex_colour, (b, g, r) in zip(quality_colours(3), bgr_colours(3)):
        assert hex_colour == f"#{r:02x}{g:02x}{b:02x}"
    # A box at the top-right corner: its label is moved inside, whole.
    x0, y0, x1, y1 = label_box((190, 0, 200, 12), (60, 10), 3, (200, 100))
    assert 0 <= x0 and x1 <= 200 and 0 <= y0 and y1 <= 100 and x1 - x0 == 66
    # Room above: the label sits above the box.
    assert label_box((50, 40, 90, 80), (30, 10), 3, (200, 100))[3] == 40


def test_draw_detections_paints_a_filled_label_and_leaves_the_input_alone():
    img = np.zeros((60, 120, 3), np.uint8)
    dets = _det([[100, 0, 119, 20]], [0.87], [2])
    out = draw_detections(img, dets, Q.names)
    assert img.sum() == 0 and out.shape == img.shape
    red = np.array(bgr_colours(3)[2])
    painted = np.all(out == red, axis=2)
    assert painted.sum() > 100  # a filled background, not a 1 px text outline
    ys, xs = np.nonzero(painted)
    assert xs.max() <= 119 and ys.min() >= 0
    assert draw_detections(img, Detections.empty(3), Q.names).sum() == 0  # an empty frame is fine


@pytest.mark.parametrize("k", [1, 2, 5])
def test_bgr_colours_for_any_class_count(k):
    assert len(set(bgr_colours(k))) == k
