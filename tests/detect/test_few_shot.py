"""Few-frame fine-tuning: validation and patience in steps, a step budget, no split of a tiny set, the
``few-shot`` recipe, and the real-photo augmentations."""

import json

import numpy as np
import pytest

from pepperq.cli import main
from pepperq.config import DetectorConfig
from pepperq.detect.data import AugmentSettings, _augment, load_coco
from pepperq.detect.recipes import MIN_IMAGES_FOR_VAL_SPLIT, RECIPES, auto_val_fraction
from pepperq.detect.train import TrainSettings, train_detector
from pepperq.detect.weights import read_metadata
from pepperq.types import QualityClasses

from .conftest import write_coco

TINY = dict(backbone="tiny_fpn", min_size=64, max_size=96)
TINY_ARGS = ["--backbone", "tiny_fpn", "--min-size", "64", "--max-size", "96", "--threads", "1", "--crop", "48"]


def _samples(tmp_path, n=2):
    js = write_coco(tmp_path / "data", n_images=n)
    samples, _ = load_coco(js, tmp_path / "data" / "images", QualityClasses())
    return samples


def _vals(run_dir):
    lines = (run_dir / "history.jsonl").read_text().splitlines()
    return [json.loads(x) for x in lines if '"val"' in x]


def test_validation_and_patience_count_steps_not_epochs(tmp_path):
    samples = _samples(tmp_path)
    cfg = DetectorConfig(variant="parallel", **TINY)
    # One training image, batch 2: an epoch is one step. lr ~ 0: the val F1 never improves after the first.
    settings = TrainSettings(epochs=50, batch_size=2, lr=1e-12, warmup_iters=1, num_threads=1, crop_px=48,
                             val_every_steps=3, patience_vals=2)
    res = train_detector(samples[:1], samples[1:], cfg, settings, tmp_path / "run")
    vals = _vals(tmp_path / "run")
    # Validations after steps 3 (best), 6 and 9 (two stale): stop at step 9, not after 3 epochs' validations.
    assert [v["step"] for v in vals] == [3, 6, 9]
    assert res.iterations == 9 and res.best_model is not None


def test_step_budget_stops_training_and_the_schedule_ends_there(tmp_path):
    samples = _samples(tmp_path, n=3)
    cfg = DetectorConfig(variant="parallel", **TINY)
    settings = TrainSettings(epochs=1000, batch_size=1, lr=1e-3, warmup_iters=1, num_threads=1, crop_px=48,
                             max_steps=7)
    res = train_detector(samples[:2], samples[2:], cfg, settings, tmp_path / "run")
    assert res.iterations == 7
    vals = _vals(tmp_path / "run")
    # Epoch validations (every epoch of 2 steps) then the final one at the budget, once.
    assert [v["step"] for v in vals] == [2, 4, 6, 7]


@pytest.mark.parametrize("n, expected", [(1, 0.0), (MIN_IMAGES_FOR_VAL_SPLIT - 1, 0.0),
                                         (MIN_IMAGES_FOR_VAL_SPLIT, 0.1), (500, 0.1)],
                         ids=["one", "just-below", "at-threshold", "many"])
def test_auto_val_fraction(n, expected):
    assert auto_val_fraction(n) == expected


def test_tiny_set_trains_on_every_image_unless_a_split_is_asked(tmp_path, capsys):
    js = write_coco(tmp_path / "data", n_images=5)
    base = ["train", "--coco", str(js), "--images", str(tmp_path / "data" / "images"), "--epochs", "1",
            "--batch-size", "2", "--warmup-iters", "1", *TINY_ARGS]
    assert main(base + ["--out", str(tmp_path / "auto")]) == 0
    assert "no validation split" in capsys.readouterr().err
    _, info = read_metadata(tmp_path / "auto" / "model.safetensors")
    assert info["data"]["train_images"] == 5 and info["data"]["val_images"] == 0
    assert not (tmp_path / "auto" / "best.safetensors").exists()
    assert main(base + ["--out", str(tmp_path / "asked"), "--val-fraction", "0.4"]) == 0
    _, info = read_metadata(tmp_path / "asked" / "model.safetensors")
    assert info["data"]["train_images"] == 3 and info["data"]["val_images"] == 2


def test_few_shot_recipe_fills_what_the_command_line_leaves_out(tmp_path):
    js = write_coco(tmp_path / "data", n_images=3)
    # --backbone tiny_fpn and --lr given: they win; the recipe gives the rest (step budget, warm-up, ...).
    assert main(["train", "--coco", str(js), "--images", str(tmp_path / "data" / "images"), "--out",
                 str(tmp_path / "run"), "--recipe", "few-shot", "--max-steps", "3", "--lr", "5e-4",
                 "--min-size", "64", "--max-size", "96", "--crop", "48", "--backbone", "tiny_fpn"]) == 0
    cfg, info = read_metadata(tmp_path / "run" / "model.safetensors")
    ts = info["train_settings"]
    few = RECIPES["few-shot"].options
    assert cfg.backbone == "tiny_fpn" and ts["lr"] == 5e-4 and ts["max_steps"] == 3
    assert ts["warmup_iters"] == few["warmup_iters"] and ts["freeze_backbone_iters"] == few["freeze_backbone_iters"]
    assert ts["backbone_lr_factor"] == few["backbone_lr_factor"] == 0.1
    assert ts["augment"]["white_balance"] == RECIPES["few-shot"].augment.white_balance > 0
    assert info["recipe"] == "few-shot" and info["step"] == 3


def test_an_option_typed_at_its_default_value_still_wins_over_the_recipe(tmp_path):
    """--batch-size 8 is the parser's default; typed, it is the user's choice, not a gap for the recipe's 4."""
    js = write_coco(tmp_path / "data", n_images=3)
    assert RECIPES["few-shot"].options["batch_size"] != 8
    common = ["train", "--coco", str(js), "--images", str(tmp_path / "data" / "images"), "--recipe", "few-shot",
              "--max-steps", "1", "--min-size", "64", "--max-size", "96", "--crop", "48", "--backbone", "tiny_fpn"]
    for i, typed in enumerate((["--batch-size", "8"], ["--batch=8"])):  # --batch: argparse's prefix of --batch-size
        assert main(common + ["--out", str(tmp_path / f"typed{i}"), *typed]) == 0
        ts = read_metadata(tmp_path / f"typed{i}" / "model.safetensors")[1]["train_settings"]
        assert ts["batch_size"] == 8
    assert main(common + ["--out", str(tmp_path / "left")]) == 0
    ts = read_metadata(tmp_path / "left" / "model.safetensors")[1]["train_settings"]
    assert ts["batch_size"] == RECIPES["few-shot"].options["batch_size"]


def test_typed_options_are_what_argparse_read_from_the_command_line(capsys):
    from pepperq.cli import typed_options

    typed = typed_options(["-v", "train", "--coco", "a.json", "--images", "im", "--out", "r", "--batch=8", "--lr", "2e-3"])
    assert {"batch_size", "lr", "coco", "images", "out", "verbose"} <= typed
    assert not typed & {"max_steps", "warmup_iters", "crop", "func", "_train_parser"}
    # A deprecated spelling counts as its option, and its warning is not printed a second time.
    assert "farm_config" in typed_options(["evaluate-counts", "--captures", "c", "--config", "f.toml"])
    assert capsys.readouterr().err == ""


def _picture():
    img = np.full((40, 60, 3), (60, 90, 60), np.uint8)
    img[4:14, 10:30] = (30, 30, 210)  # a red box near the top
    return img, np.array([[10, 4, 30, 14]], np.float32), np.array([2])


def test_new_photometric_options_off_give_the_old_images():
    img, xyxy, q = _picture()
    old = AugmentSettings(crop_prob=0.0, zoom_out_prob=0.0)
    explicit_off = AugmentSettings(crop_prob=0.0, zoom_out_prob=0.0, vflip_prob=0.0, saturation=0.0, hue_deg=0.0,
                                   white_balance=0.0, blur_prob=0.0, noise_std=0.0)
    a = _augment(img, xyxy, q, old, np.random.default_rng(3))
    b = _augment(img, xyxy, q, explicit_off, np.random.default_rng(3))
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def test_vertical_flip_moves_the_box_with_the_fruit():
    img, xyxy, q = _picture()
    a = AugmentSettings(hflip_prob=0.0, vflip_prob=1.0, crop_prob=0.0, zoom_out_prob=0.0, brightness=0.0,
                        contrast=0.0)
    out, boxes, quality = _augment(img, xyxy, q, a, np.random.default_rng(0))
    assert boxes.tolist() == [[10, 26, 30, 36]] and quality.tolist() == [2]
    x1, y1, x2, y2 = boxes[0].astype(int)
    assert (out[y1:y2, x1:x2] == (30, 30, 210)).all()


def test_real_photo_augmentation_changes_pixels_but_keeps_red_red():
    img, xyxy, q = _picture()
    a = AugmentSettings(hflip_prob=0.0, crop_prob=0.0, zoom_out_prob=0.0, brightness=0.0, contrast=0.0,
                        **{k: getattr(RECIPES["few-shot"].augment, k)
                           for k in ("saturation", "hue_deg", "white_balance", "noise_std")}, blur_prob=0.0)
    for seed in range(20):
        out, boxes, _ = _augment(img, xyxy, q, a, np.random.default_rng(seed))
        assert np.array_equal(boxes, xyxy)
        b, g, r = out[6:12, 14:26].reshape(-1, 3).mean(axis=0)
        assert r > 1.8 * max(g, b), (seed, b, g, r)  # still red: the ripeness label stays true
    assert not np.array_equal(out, img)
