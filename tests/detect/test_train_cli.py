"""`pepperq train / evaluate / detect` end to end with a tiny model; resume; over-fitting two images."""

import json

import numpy as np
import pytest
import torch

from pepperq.cli import main
from pepperq.config import DetectorConfig
from pepperq.detect.data import AugmentSettings, load_coco
from pepperq.detect.inference import load_detector
from pepperq.detect.train import TrainSettings, evaluate_model, train_detector
from pepperq.detect.weights import read_metadata
from pepperq.types import QualityClasses

from .conftest import write_coco

TINY_ARGS = ["--backbone", "tiny_fpn", "--min-size", "64", "--max-size", "96", "--threads", "1", "--crop", "48"]


def test_train_resume_evaluate_detect(tmp_path, capsys):
    js = write_coco(tmp_path / "data", n_images=6)
    run = tmp_path / "run"
    base = ["train", "--coco", str(js), "--images", str(tmp_path / "data" / "images"), "--out", str(run),
            "--batch-size", "2", "--val-fraction", "0.34", "--warmup-iters", "2", *TINY_ARGS]
    assert main(base + ["--epochs", "1"]) == 0
    for name in ("model.safetensors", "last.safetensors", "state.pt", "history.jsonl", "import_report.json"):
        assert (run / name).is_file(), name
    cfg, info = read_metadata(run / "model.safetensors")
    assert cfg.variant == "parallel" and cfg.backbone == "tiny_fpn" and info["data"]["train_images"] == 4
    steps_1 = sum(1 for line in (run / "history.jsonl").read_text().splitlines() if '"val"' in line)
    assert main(base + ["--epochs", "2", "--resume"]) == 0
    history = [json.loads(x) for x in (run / "history.jsonl").read_text().splitlines()]
    vals = [h for h in history if h["type"] == "val"]
    assert len(vals) == steps_1 + 1 and vals[-1]["step"] == 4  # 2 epochs x 2 steps, resumed after the first

    out = tmp_path / "eval"
    assert main(["evaluate", "--model", str(run / "model.safetensors"), "--coco", str(js), "--images",
                 str(tmp_path / "data" / "images"), "--out", str(out)]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["num_images"] == 6 and res["num_gt"] == 12 and "0.4" in res["detection"]
    assert res["model"]["proposals"] is None  # the backbone's own
    assert main(["evaluate", "--model", str(run / "model.safetensors"), "--coco", str(js), "--images",
                 str(tmp_path / "data" / "images"), "--out", str(out), "--exist-ok", "--proposals", "40"]) == 0
    assert json.loads((out / "results.json").read_text())["model"]["proposals"] == 40
    assert (out / "pr_curves.png").is_file() and (out / "quality_confusion.png").is_file()

    det_out = tmp_path / "det"
    assert main(["detect", "--model", str(run / "model.safetensors"), str(tmp_path / "data" / "images"),
                 "--out", str(det_out), "--min-score", "0.0"]) == 0
    doc = json.loads((det_out / "detections.json").read_text())
    assert len(doc["images"]) == 6 and len(list(det_out.glob("*_det.jpg"))) == 6
    assert doc["model"]["proposals"] is None
    for a in doc["annotations"]:
        assert len(a["quality_probs"]) == 3 and a["quality"] in ("green", "mixed", "red")


def test_two_exports_train_together_with_auto_quality_weights(tmp_path, capsys):
    a = write_coco(tmp_path / "a", n_images=3)
    b = write_coco(tmp_path / "b", n_images=2)
    run = tmp_path / "run"
    assert main(["train", "--coco", str(a), "--images", str(tmp_path / "a" / "images"), "--coco", str(b),
                 "--images", str(tmp_path / "b" / "images"), "--out", str(run), "--epochs", "1",
                 "--val-fraction", "0", "--quality-weights", "auto", *TINY_ARGS]) == 0
    _, info = read_metadata(run / "model.safetensors")
    assert info["data"]["train_images"] == 5
    per_file = json.loads((run / "import_report.json").read_text())
    assert set(per_file) == {str(a), str(b)}
    weights = info["train_settings"]["quality_weights"]
    counts = [info["data"]["boxes_per_quality"][q] for q in ("green", "mixed", "red")]
    assert len(weights) == 3 and abs(sum(weights) / 3 - 1) < 1e-6
    assert np.argmax(weights) == np.argmin(counts)  # the rarest quality weighs most


def test_mismatched_coco_and_images_and_bad_weights_are_refused(tmp_path, capsys):
    a = write_coco(tmp_path / "a", n_images=2)
    base = ["train", "--coco", str(a), "--images", str(tmp_path / "a" / "images"), "--out", str(tmp_path / "run"),
            *TINY_ARGS]
    assert main(base + ["--coco", str(a)]) == 2
    assert "2 --coco file(s) but 1 --images" in capsys.readouterr().err
    assert main(base + ["--quality-weights", "1,2"]) == 2
    assert "2 weights for 3 qualities" in capsys.readouterr().err
    assert main(base + ["--quality-weights", "1,0,1"]) == 2
    assert "positive" in capsys.readouterr().err
    assert main(base + ["--quality-weights", "auto", "--variant", "multiclass"]) == 2
    assert "parallel variant only" in capsys.readouterr().err
    assert main(base + ["--quality-ramp-iters", "100", "--variant", "multiclass"]) == 2
    assert "--quality-ramp-iters applies to the parallel variant only" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_:  # refused by argparse, before anything is read
        main(base + ["--quality-ramp-iters", "-5"])
    assert exit_.value.code == 2
    assert "argument --quality-ramp-iters: expected a whole number >= 0, got '-5'" in capsys.readouterr().err


def test_resume_without_a_run_is_refused(tmp_path, capsys):
    js = write_coco(tmp_path / "data", n_images=2)
    rc = main(["train", "--coco", str(js), "--images", str(tmp_path / "data" / "images"), "--out",
               str(tmp_path / "run"), "--resume", *TINY_ARGS])
    assert rc == 2 and "nothing to resume" in capsys.readouterr().err


def test_tomato_trains_with_no_code_change(tmp_path):
    def tomato(doc):
        doc["categories"] = [{"id": 1, "name": "Unripe"}, {"id": 2, "name": "flower"}, {"id": 3, "name": "Ripe"}]

    js = write_coco(tmp_path / "data", n_images=2, extra=tomato)
    run = tmp_path / "run"
    assert main(["train", "--coco", str(js), "--images", str(tmp_path / "data" / "images"), "--out", str(run),
                 "--qualities", "ripe,unripe", "--category-map", "Ripe=ripe,Unripe=unripe", "--epochs", "1",
                 "--val-fraction", "0", "--variant", "multiclass", *TINY_ARGS]) == 0
    det = load_detector(run / "model.safetensors")
    assert det.qualities.names == ("ripe", "unripe") and det.config.variant == "multiclass"
    rep = json.loads((run / "import_report.json").read_text())
    assert rep["ignored_categories"] == {"flower": 1}


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["parallel", "multiclass"])
def test_tiny_model_overfits_two_images(tmp_path, variant):
    js = write_coco(tmp_path, n_images=2)
    samples, _ = load_coco(js, tmp_path / "images", QualityClasses())
    cfg = DetectorConfig(variant=variant, backbone="tiny_fpn", min_size=64, max_size=96)
    aug = AugmentSettings(hflip_prob=0.5, crop_prob=0.0, zoom_out_prob=0.0, brightness=0.0, contrast=0.0)
    settings = TrainSettings(epochs=120, batch_size=2, lr=5e-3, warmup_iters=10, augment=aug,
                             checkpoint_every_iters=10_000, val_every_epochs=10_000, num_threads=1)
    train_detector(samples, [], cfg, settings, tmp_path / "run")
    det = load_detector(tmp_path / "run" / "model.safetensors")
    res = evaluate_model(det.model, det.config, samples, iou_thresholds=(0.5,), quality_iou=0.5)
    assert res["detection"]["0.5"]["best_f1"]["f1"] >= 0.75
    assert res["quality"]["average_accuracy"] is not None and res["quality"]["average_accuracy"] >= 75


def test_scale_jitter_replaces_only_the_recipes_scale_range(tmp_path, capsys):
    import dataclasses

    from pepperq.detect.recipes import RECIPES

    js = write_coco(tmp_path / "data", n_images=3)
    run = tmp_path / "run"
    assert main(["train", "--coco", str(js), "--images", str(tmp_path / "data" / "images"), "--out", str(run),
                 "--recipe", "few-shot", "--max-steps", "1", "--scale-jitter", "1.5,2.5", *TINY_ARGS]) == 0
    _, info = read_metadata(run / "model.safetensors")
    got = info["train_settings"]["augment"]
    want = dataclasses.asdict(dataclasses.replace(RECIPES["few-shot"].augment, scale_jitter=(1.5, 2.5)))
    assert got == {k: list(v) if isinstance(v, tuple) else v for k, v in want.items()}
    assert RECIPES["few-shot"].augment.scale_jitter != (1.5, 2.5)  # the recipe's own range was replaced


@pytest.mark.parametrize("bad", ["0,1", "2,1", "1,9", "a,b", "1,2,3", "nan,1"])
def test_a_bad_scale_jitter_is_refused_naming_the_flag(tmp_path, capsys, bad):
    js = write_coco(tmp_path / "data", n_images=2)
    with pytest.raises(SystemExit) as exc:
        main(["train", "--coco", str(js), "--images", str(tmp_path / "data" / "images"), "--out", str(tmp_path / "r"),
              "--scale-jitter", bad, *TINY_ARGS])
    assert exc.value.code == 2
    assert "--scale-jitter" in capsys.readouterr().err and not (tmp_path / "r").exists()


def test_train_stores_proposals_in_the_model_and_a_fine_tune_inherits_them(tmp_path, capsys):
    js = write_coco(tmp_path / "data", n_images=2)
    base = ["train", "--coco", str(js), "--images", str(tmp_path / "data" / "images"), "--epochs", "1",
            "--val-fraction", "0", *TINY_ARGS]
    assert main(base + ["--out", str(tmp_path / "a"), "--proposals", "700"]) == 0
    assert read_metadata(tmp_path / "a" / "model.safetensors")[0].proposals == 700
    assert load_detector(tmp_path / "a" / "model.safetensors").model.rpn._post_nms_top_n["testing"] == 700
    assert main(base + ["--out", str(tmp_path / "b"), "--init", str(tmp_path / "a" / "model.safetensors")]) == 0
    assert read_metadata(tmp_path / "b" / "model.safetensors")[0].proposals == 700
    with pytest.raises(SystemExit) as exit_:
        main(base + ["--out", str(tmp_path / "c"), "--proposals", "0"])
    assert exit_.value.code == 2 and "argument --proposals" in capsys.readouterr().err
    assert not (tmp_path / "c").exists()


def test_backbone_lr_factor_scales_the_bodys_steps_and_zero_keeps_it_fixed(tmp_path):
    """From one initial model (same seed), the body moves not at all at factor 0 and about half as far at 0.5 as at 1
    (AdamW's step is proportional to the learning rate); the FPN and heads train at the full rate every time."""
    from pepperq.detect.weights import load_weights

    js = write_coco(tmp_path, n_images=2)
    samples, _ = load_coco(js, tmp_path / "images", QualityClasses())
    cfg = DetectorConfig(backbone="tiny_fpn", min_size=64, max_size=96)
    moved = {}
    for factor in (0.0, 0.5, 1.0):
        settings = TrainSettings(epochs=4, batch_size=2, lr=1e-3, warmup_iters=0, backbone_lr_factor=factor,
                                 checkpoint_every_iters=10_000, val_every_epochs=10_000, num_threads=1, seed=3)
        torch.manual_seed(3)
        start = {k: v.clone() for k, v in build_model_state(cfg).items()}
        result = train_detector(samples, [], cfg, settings, tmp_path / f"run{factor}")
        end, _, info = load_weights(result.final_model)
        assert info["dead_levels"] == []  # checked after training on the training images
        step = {part: max(float((end[k] - start[k].to(end[k].dtype)).abs().max()) for k in end
                          if k.startswith(part) and end[k].is_floating_point() and "running" not in k)
                for part in ("backbone.body.", "backbone.fpn.", "roi_heads.")}
        moved[factor] = step
    assert moved[0.0]["backbone.body."] < 1e-3  # fp16 storage rounding only
    assert 0.3 < moved[0.5]["backbone.body."] / moved[1.0]["backbone.body."] < 0.7
    for factor in (0.0, 0.5):
        assert moved[factor]["backbone.fpn."] > 0.5 * moved[1.0]["backbone.fpn."]
    with pytest.raises(ValueError, match="backbone_lr_factor"):
        TrainSettings(backbone_lr_factor=1.5)


def build_model_state(cfg):
    """The state a seeded run starts from (train_detector seeds torch with the settings' seed first)."""
    from pepperq.detect.models import build_model
    from pepperq.detect.train import _seed_everything

    _seed_everything(3)
    return build_model(cfg).state_dict()


def test_a_resume_with_another_backbone_lr_factor_is_refused_naming_the_run(tmp_path, capsys):
    js = write_coco(tmp_path / "data", n_images=2)
    base = ["train", "--coco", str(js), "--images", str(tmp_path / "data" / "images"), "--out", str(tmp_path / "run"),
            "--val-fraction", "0", *TINY_ARGS]
    assert main(base + ["--epochs", "1", "--backbone-lr-factor", "0.5"]) == 0
    for other in ("1", "0.25"):  # another number of optimiser groups, and the same number with another rate
        assert main(base + ["--epochs", "2", "--resume", "--backbone-lr-factor", other]) == 2
        err = capsys.readouterr().err
        assert "state.pt" in err and "resume with its --backbone-lr-factor" in err
    assert main(base + ["--epochs", "2", "--resume", "--backbone-lr-factor", "0.5"]) == 0
