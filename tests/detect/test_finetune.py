"""Fine-tuning from a trained model (`--init`): what is kept, what starts fresh, and detect's COCO output."""

import json
import logging

import pytest
import torch

from pepperq.cli import main
from pepperq.config import DetectorConfig
from pepperq.detect.data import load_coco
from pepperq.detect.models import build_model
from pepperq.detect.train import TrainSettings, init_from_model, train_detector
from pepperq.detect.weights import load_weights, read_metadata, save_weights
from pepperq.types import QualityClasses

from .conftest import write_coco

TINY = dict(backbone="tiny_fpn", min_size=64, max_size=96)
CLASS_FREE = ("backbone.body.", "backbone.fpn.", "rpn.", "roi_heads.box_head.")


def _init_file(tmp_path, variant="parallel", qualities=("green", "mixed", "red"), seed=1):
    cfg = DetectorConfig(variant=variant, qualities=qualities, **TINY)
    torch.manual_seed(seed)
    return save_weights(tmp_path / f"init_{variant}.safetensors", build_model(cfg).state_dict(), cfg, {"name": "init"})


def _all_equal(state, init_state, prefix):
    keys = [k for k in state if k.startswith(prefix)]
    return bool(keys) and all(k in init_state and torch.equal(state[k], init_state[k]) for k in keys)


@pytest.mark.parametrize(
    "variant, init_variant, qualities, fresh",
    [
        ("parallel", "parallel", ("ripe", "unripe"), {"quality layer"}),
        ("parallel", "parallel", ("a", "b", "c"), {"quality layer"}),  # same shape, other meaning
        ("parallel", "parallel", ("green", "mixed", "red"), set()),
        ("multiclass", "multiclass", ("ripe", "unripe"), {"classifier", "box regressor"}),
        ("multiclass", "parallel", ("green", "mixed", "red"), {"classifier", "box regressor"}),
    ],
    ids=["parallel-tomato", "parallel-renamed", "parallel-same", "multiclass-tomato", "parallel-to-multiclass"],
)
def test_init_keeps_class_free_layers_and_refreshes_class_layers(tmp_path, caplog, variant, init_variant, qualities,
                                                                  fresh):
    path = _init_file(tmp_path, init_variant)
    init_state, _, _ = load_weights(path)
    cfg = DetectorConfig(variant=variant, qualities=qualities, **TINY)
    torch.manual_seed(2)
    model = build_model(cfg)
    with caplog.at_level(logging.INFO, logger="pepperq.detect.train"):
        groups = init_from_model(model, cfg, path)
    assert {g for g, v in groups.items() if v != "taken"} == fresh
    assert all(groups[g] == "taken" for g in ("backbone", "fpn", "rpn", "box head"))
    sd = model.state_dict()
    for prefix in CLASS_FREE:
        assert _all_equal(sd, init_state, prefix), prefix
    if variant == "parallel":
        q = sd["roi_heads.quality_predictor.weight"]
        assert q.shape == (len(qualities), 64)
        init_q = init_state["roi_heads.quality_predictor.weight"]
        assert torch.equal(q, init_q) == ("quality layer" not in fresh)
    else:
        cls = sd["roi_heads.box_predictor.cls_score.weight"]
        assert cls.shape == (len(qualities) + 1, 64)
        assert cls.shape != init_state["roi_heads.box_predictor.cls_score.weight"].shape  # so it must be fresh
    log_text = caplog.text
    assert "taken backbone, fpn, rpn, box head" in log_text
    for g in fresh:
        assert g in log_text.split("started fresh")[1]


def test_init_with_another_backbone_is_refused(tmp_path):
    path = _init_file(tmp_path)
    cfg = DetectorConfig(variant="parallel", backbone="convnet_small_fpn", min_size=64, max_size=96)
    with pytest.raises(ValueError, match="init model has backbone 'tiny_fpn'"):
        init_from_model(build_model(cfg), cfg, path)


def test_frozen_backbone_stays_at_the_init_weights(tmp_path):
    js = write_coco(tmp_path / "data", n_images=2)
    samples, _ = load_coco(js, tmp_path / "data" / "images", QualityClasses())
    path = _init_file(tmp_path)
    init_state, _, _ = load_weights(path)
    cfg = DetectorConfig(variant="parallel", **TINY)
    settings = TrainSettings(epochs=2, batch_size=2, lr=5e-3, warmup_iters=1, num_threads=1, crop_px=48,
                             freeze_backbone_iters=100)
    train_detector(samples, [], cfg, settings, tmp_path / "run", init=path)
    state, _, info = load_weights(tmp_path / "run" / "last.safetensors")
    params = {n for n, _ in build_model(cfg).named_parameters()}
    body = [k for k in params if k.startswith("backbone.body.")]
    assert body and all(torch.equal(state[k], init_state[k]) for k in body)
    fpn = [k for k in params if k.startswith("backbone.fpn.")]
    assert any(not torch.equal(state[k], init_state[k]) for k in fpn)  # the rest did train
    assert info["init"]["groups"]["backbone"] == "taken"


def test_finetune_cli_other_classes_then_detect_gives_valid_coco_results(tmp_path, caplog):
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    def tomato(doc):
        doc["categories"] = [{"id": 1, "name": "Unripe"}, {"id": 2, "name": "flower"}, {"id": 3, "name": "Ripe"}]

    js = write_coco(tmp_path / "data", n_images=4, extra=tomato)
    images = tmp_path / "data" / "images"
    init = _init_file(tmp_path)
    run = tmp_path / "run"
    with caplog.at_level(logging.INFO, logger="pepperq.detect.train"):
        rc = main(["train", "--coco", str(js), "--images", str(images), "--out", str(run), "--init", str(init),
                   "--qualities", "ripe,unripe", "--category-map", "Ripe=ripe,Unripe=unripe", "--epochs", "1",
                   "--batch-size", "2", "--val-fraction", "0", "--threads", "1", "--crop", "48",
                   "--warmup-iters", "1", "--freeze-backbone-iters", "1"])
    assert rc == 0
    assert "started fresh: quality layer (qualities ['green', 'mixed', 'red'] -> ['ripe', 'unripe'])" in caplog.text
    cfg, info = read_metadata(run / "model.safetensors")
    assert cfg.backbone == "tiny_fpn" and cfg.min_size == 64 and cfg.qualities == ("ripe", "unripe")  # from --init
    assert info["init"]["groups"]["quality layer"].startswith("fresh")

    out = tmp_path / "det"
    assert main(["detect", "--model", str(run / "model.safetensors"), str(images), "--out", str(out),
                 "--min-score", "0.0", "--coco", str(js), "--no-draw"]) == 0
    results = json.loads((out / "results_coco.json").read_text())
    assert results, "an untrained tiny model with min-score 0 still returns boxes"
    for r in results:
        assert len(r["quality_probs"]) == 2 and r["quality"] in ("ripe", "unripe") and len(r["bbox"]) == 4
    gt = COCO(str(js))
    dt = gt.loadRes(str(out / "results_coco.json"))  # asserts the image ids belong to the ground truth
    assert len(dt.getAnnIds()) == len(results)
    ev = COCOeval(gt, dt, "bbox")
    ev.params.useCats = 0
    ev.evaluate()
    ev.accumulate()
    own = COCO(str(out / "detections.json"))  # detections.json is a COCO dataset in its own right
    assert len(own.getAnnIds()) == len(results) and len(own.getImgIds()) == 4


def test_detect_with_a_coco_that_lacks_the_image_is_refused(tmp_path, capsys):
    js = write_coco(tmp_path / "data", n_images=1)
    other = write_coco(tmp_path / "other", n_images=2)
    init = _init_file(tmp_path)
    rc = main(["detect", "--model", str(init), str(tmp_path / "other" / "images"), "--out", str(tmp_path / "d"),
               "--coco", str(js), "--no-draw"])
    assert rc == 2 and "no image with file name 'img_001.png'" in capsys.readouterr().err
    assert other.is_file()


def test_early_stopping_on_the_validation_split(tmp_path):
    js = write_coco(tmp_path / "data", n_images=2)
    samples, _ = load_coco(js, tmp_path / "data" / "images", QualityClasses())
    cfg = DetectorConfig(variant="parallel", **TINY)
    # lr ~ 0: the weights (so the val F1) never change, so no validation after the first improves on it.
    settings = TrainSettings(epochs=50, batch_size=2, lr=1e-12, warmup_iters=1, num_threads=1, crop_px=48,
                             patience_vals=2)
    res = train_detector(samples[:1], samples[1:], cfg, settings, tmp_path / "run", init=_init_file(tmp_path))
    vals = [h for h in res.history if h["type"] == "val"]
    assert res.epochs_done == 3 and len(vals) == 3 and res.best_model is not None


def test_early_stopping_patience_carries_across_resume(tmp_path):
    js = write_coco(tmp_path / "data", n_images=2)
    samples, _ = load_coco(js, tmp_path / "data" / "images", QualityClasses())
    cfg = DetectorConfig(variant="parallel", **TINY)
    init = _init_file(tmp_path)
    base = dict(batch_size=2, lr=1e-12, warmup_iters=1, num_threads=1, crop_px=48, patience_vals=3)
    # Session 1: 3 epochs -> validations after epochs 1, 2 and 3 (the first sets the best, two are stale).
    train_detector(samples[:1], samples[1:], cfg, TrainSettings(epochs=3, **base), tmp_path / "run", init=init)
    # Session 2 (resumed, up to 50 epochs): the stale count goes on from 2, so the third validation without
    # improvement comes after epoch 4 (a count restarted from zero would stop after epoch 6).
    res = train_detector(samples[:1], samples[1:], cfg, TrainSettings(epochs=50, **base), tmp_path / "run",
                         resume=True)
    vals = [h for h in (tmp_path / "run" / "history.jsonl").read_text().splitlines() if '"val"' in h]
    assert res.epochs_done == 4 and len(vals) == 4


def test_quality_weights_reach_the_training_loss(tmp_path):
    js = write_coco(tmp_path / "data", n_images=2)
    samples, _ = load_coco(js, tmp_path / "data" / "images", QualityClasses())
    cfg = DetectorConfig(variant="parallel", **TINY)

    def first_quality_loss(weights, name):
        seen = []
        settings = TrainSettings(epochs=1, batch_size=2, lr=1e-3, warmup_iters=1, num_threads=1, crop_px=None,
                                 quality_weights=weights)
        train_detector(samples, [], cfg, settings, tmp_path / name, on_step=lambda s, n, losses: seen.append(losses))
        return seen[0]["loss_quality"]

    plain = first_quality_loss(None, "plain")
    assert first_quality_loss((1.0, 1.0, 1.0), "ones") == pytest.approx(plain, rel=1e-5)  # same seed, same batch
    assert first_quality_loss((1.0, 5.0, 1.0), "mixed_x5") != pytest.approx(plain, rel=1e-3)


def test_quality_loss_ramps_from_zero_and_leaves_the_detection_losses_alone():
    from pepperq.detect.train import quality_loss_factor, total_loss

    assert [quality_loss_factor(s, 100) for s in (0, 25, 100, 500)] == [0.0, 0.25, 1.0, 1.0]
    assert quality_loss_factor(0, 0) == 1.0  # no ramp: the paper's L = Ld + Lq from the first step
    losses = {"loss_classifier": torch.tensor(0.5), "loss_box_reg": torch.tensor(0.25), "loss_quality": torch.tensor(2.0)}
    assert float(total_loss(losses)) == pytest.approx(2.75)
    assert float(total_loss(losses, 0.25)) == pytest.approx(1.25)
    assert float(total_loss({k: v for k, v in losses.items() if k != "loss_quality"}, 0.0)) == pytest.approx(0.75)
    with pytest.raises(ValueError, match="quality_ramp_iters"):
        TrainSettings(quality_ramp_iters=-1)


def test_quality_layer_gets_no_gradient_while_the_ramp_is_at_zero(tmp_path):
    """With the ramp at 0 (its first step), one SGD-like step must leave the quality layer exactly as it was."""
    js = write_coco(tmp_path / "data", n_images=2)
    samples, _ = load_coco(js, tmp_path / "data" / "images", QualityClasses())
    cfg = DetectorConfig(variant="parallel", **TINY)
    init = _init_file(tmp_path)

    def quality_layer_after_one_step(ramp, name):
        settings = TrainSettings(epochs=1, batch_size=2, lr=1e-2, warmup_iters=1, num_threads=1, crop_px=None,
                                 weight_decay=0.0, quality_ramp_iters=ramp)
        train_detector(samples, [], cfg, settings, tmp_path / name, init=init)
        state, _, _ = load_weights(tmp_path / name / "last.safetensors")
        return {k: v for k, v in state.items() if "quality_predictor" in k}

    before = {k: v for k, v in load_weights(init)[0].items() if "quality_predictor" in k}
    ramped, plain = quality_layer_after_one_step(1000, "ramped"), quality_layer_after_one_step(0, "plain")
    assert before and all(torch.equal(ramped[k], before[k]) for k in before)
    assert any(not torch.equal(plain[k], before[k]) for k in before)
