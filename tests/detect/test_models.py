"""Parallel-FRCNN's quality head: zero-safe loss, background masked out, gradients, row-aligned inference."""

import numpy as np
import pytest
import torch

from pepperq.config import DetectorConfig
from pepperq.detect.models import BACKBONES, QualityRoIHeads, build_model, quality_loss

TINY = dict(backbone="tiny_fpn", min_size=64, max_size=96)


def _targets(quality=(2,), boxes=((10.0, 10.0, 40.0, 40.0),), variant="parallel"):
    q = torch.tensor(quality, dtype=torch.int64)
    b = torch.tensor(boxes, dtype=torch.float32).reshape(-1, 4)
    labels = torch.ones_like(q) if variant == "parallel" else q + 1
    return {"boxes": b, "labels": labels, "quality": q}


def test_quality_loss_masks_background_regions():
    logits = torch.tensor([[5.0, 0.0, 0.0], [0.0, 0.0, 9.0], [0.0, 9.0, 0.0]], requires_grad=True)
    targets = torch.tensor([0, 0, 0])
    labels = torch.tensor([1, 0, 0])  # only the first region is fruit
    loss = quality_loss(logits, targets, labels)
    expected = torch.nn.functional.cross_entropy(logits[:1], targets[:1])
    assert torch.isclose(loss, expected)
    loss.backward()
    assert torch.all(logits.grad[1:] == 0) and torch.any(logits.grad[0] != 0)


def test_quality_weights_scale_each_class_and_still_mask_background():
    logits = torch.tensor([[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 3.0], [9.0, 0.0, 0.0]], requires_grad=True)
    targets = torch.tensor([1, 1, 0, 2])
    labels = torch.tensor([1, 1, 1, 0])  # the last region is background: its target must not count
    w = torch.tensor([1.0, 3.0, 1.0])
    per_region = torch.nn.functional.cross_entropy(logits[:3], targets[:3], reduction="none")
    expected = (per_region * w[targets[:3]]).sum() / w[targets[:3]].sum()
    assert torch.isclose(quality_loss(logits, targets, labels, w), expected)
    assert not torch.isclose(quality_loss(logits, targets, labels), expected)  # the weights changed something


def test_quality_loss_is_zero_and_connected_without_fruit():
    logits = torch.randn(4, 3, requires_grad=True)
    loss = quality_loss(logits, torch.zeros(4, dtype=torch.int64), torch.zeros(4, dtype=torch.int64))
    assert loss.item() == 0.0 and loss.requires_grad
    loss.backward()
    assert torch.all(logits.grad == 0)


def test_fruitless_image_trains_without_error():
    model = build_model(DetectorConfig(**TINY)).train()
    images = [torch.rand(3, 64, 96), torch.rand(3, 64, 96)]
    empty = _targets(quality=(), boxes=())
    losses = model(images, [empty, empty])
    assert losses["loss_quality"].item() == 0.0
    sum(losses.values()).backward()
    mixed = model(images, [empty, _targets()])
    assert torch.isfinite(mixed["loss_quality"]) and mixed["loss_quality"].item() > 0


def test_gradient_reaches_the_quality_layer():
    model = build_model(DetectorConfig(**TINY)).train()
    assert isinstance(model.roi_heads, QualityRoIHeads)
    losses = model([torch.rand(3, 64, 96)], [_targets(boxes=((10, 10, 40, 40),) * 1)])
    losses["loss_quality"].backward()
    w = model.roi_heads.quality_predictor.weight.grad
    assert w is not None and w.abs().sum() > 0
    # The fruit/background classifier gets nothing from the quality loss alone.
    assert model.roi_heads.box_predictor.cls_score.weight.grad is None or \
        model.roi_heads.box_predictor.cls_score.weight.grad.abs().sum() == 0


def test_inference_returns_row_aligned_quality_probs():
    cfg = DetectorConfig(**TINY, score_threshold=0.0)
    model = build_model(cfg).eval()
    with torch.inference_mode():
        out = model([torch.rand(3, 64, 96), torch.rand(3, 50, 70)])
    for r in out:
        n = r["boxes"].shape[0]
        assert r["quality_probs"].shape == (n, 3) and r["scores"].shape == (n,)
        if n:
            assert torch.allclose(r["quality_probs"].sum(1), torch.ones(n), atol=1e-5)
    # Row alignment: row i's probabilities are the quality layer applied to box i's own re-pooled features.
    # A 64x96 image is not resized by the transform (min_size 64, max_size 96), so boxes are in input pixels.
    r = out[0]
    assert r["boxes"].shape[0] >= 2
    rh = model.roi_heads
    with torch.inference_mode():
        image = torch.rand(3, 64, 96)
        r = model([image])[0]
        il, _ = model.transform([image])
        feats = model.backbone(il.tensors)
        pooled = rh.box_head(rh.box_roi_pool(feats, [r["boxes"]], il.image_sizes))
        expected = torch.softmax(rh.quality_predictor(pooled), -1)
    assert torch.allclose(r["quality_probs"], expected, atol=1e-5)


def test_quality_count_is_configuration():
    model = build_model(DetectorConfig(**TINY, qualities=("ripe", "unripe")))
    assert model.roi_heads.quality_predictor.out_features == 2
    mc = build_model(DetectorConfig(**TINY, variant="multiclass", qualities=("ripe", "unripe")))
    assert mc.roi_heads.box_predictor.cls_score.out_features == 3
    assert not hasattr(mc.roi_heads, "quality_predictor")


def test_unknown_backbone():
    with pytest.raises(ValueError, match="unknown backbone"):
        build_model(DetectorConfig(backbone="resnet9000"))
    assert "convnet_fpn" in BACKBONES


# The RPN / RoI numbers every saved model was trained with; BackboneSpec's defaults must keep them.
SHIPPED_RPN_ROI = dict(rpn_pre_nms_top_n_train=600, rpn_post_nms_top_n_train=300, rpn_pre_nms_top_n_test=300,
                       rpn_post_nms_top_n_test=150, rpn_batch_size_per_image=256, box_batch_size_per_image=128,
                       box_fg_iou_thresh=0.5, box_bg_iou_thresh=0.5, box_positive_fraction=0.25, box_nms_thresh=0.5,
                       roi_output_size=7, roi_sampling_ratio=1)


def _rpn_roi_settings(model) -> dict:
    rpn, roi = model.rpn, model.roi_heads
    return dict(
        rpn_pre_nms_top_n_train=rpn._pre_nms_top_n["training"], rpn_post_nms_top_n_train=rpn._post_nms_top_n["training"],
        rpn_pre_nms_top_n_test=rpn._pre_nms_top_n["testing"], rpn_post_nms_top_n_test=rpn._post_nms_top_n["testing"],
        rpn_batch_size_per_image=rpn.fg_bg_sampler.batch_size_per_image,
        box_batch_size_per_image=roi.fg_bg_sampler.batch_size_per_image,
        box_fg_iou_thresh=roi.proposal_matcher.high_threshold, box_bg_iou_thresh=roi.proposal_matcher.low_threshold,
        box_positive_fraction=roi.fg_bg_sampler.positive_fraction, box_nms_thresh=roi.nms_thresh,
        roi_output_size=roi.box_roi_pool.output_size[0], roi_sampling_ratio=roi.box_roi_pool.sampling_ratio,
    )


@pytest.mark.parametrize("variant", ["parallel", "multiclass"], ids=["parallel", "multiclass"])
@pytest.mark.parametrize("backbone", sorted(BACKBONES), ids=sorted(BACKBONES))
def test_rpn_and_roi_settings_come_from_the_spec_with_the_shipped_defaults(backbone, variant):
    spec = BACKBONES[backbone]
    assert {k: getattr(spec, k) for k in SHIPPED_RPN_ROI} == SHIPPED_RPN_ROI
    if backbone != "tiny_fpn":
        return  # building every backbone is slow; the wiring below is the same for all
    model = build_model(DetectorConfig(**TINY, variant=variant))
    assert _rpn_roi_settings(model) == SHIPPED_RPN_ROI
    assert model.roi_heads.box_head.fc6.in_features == spec.fpn_channels * 7 * 7


def test_a_spec_with_other_rpn_and_roi_settings_builds_them(monkeypatch):
    import dataclasses

    changed = dict(rpn_pre_nms_top_n_train=50, rpn_post_nms_top_n_train=40, rpn_pre_nms_top_n_test=30,
                   rpn_post_nms_top_n_test=20, rpn_batch_size_per_image=64, box_batch_size_per_image=32,
                   box_fg_iou_thresh=0.6, box_bg_iou_thresh=0.4, box_positive_fraction=0.5, box_nms_thresh=0.3,
                   roi_output_size=5, roi_sampling_ratio=2)
    monkeypatch.setitem(BACKBONES, "tiny_fpn", dataclasses.replace(BACKBONES["tiny_fpn"], **changed))
    for variant in ("parallel", "multiclass"):
        model = build_model(DetectorConfig(**TINY, variant=variant))
        assert _rpn_roi_settings(model) == changed
        out = model.eval()([torch.rand(3, 64, 80)])
        assert out[0]["boxes"].shape[1] == 4


def test_test_time_proposals_grow_with_the_input_area_and_the_weights_keep_their_keys():
    from torchvision.models.detection.rpn import RegionProposalNetwork

    from pepperq.detect.models import PROPOSALS_REFERENCE_AREA, AreaScaledRPN

    torch.manual_seed(0)
    model = build_model(DetectorConfig(**{**TINY, "min_size": 384, "max_size": 512})).eval()
    assert isinstance(model.rpn, AreaScaledRPN) and PROPOSALS_REFERENCE_AREA == 384 * 512
    stock = RegionProposalNetwork(model.rpn.anchor_generator, model.rpn.head, 0.7, 0.3, 256, 0.5,
                                  dict(training=1, testing=1), dict(training=1, testing=1), 0.7)
    assert model.rpn.state_dict().keys() == stock.state_dict().keys()  # every model file loads as before
    spec = BACKBONES[TINY["backbone"]]
    proposals = {}

    def keep(_module, _inputs, output):
        proposals["n"] = output[0][0].shape[0]

    model.rpn.register_forward_hook(keep)
    with torch.inference_mode():
        model([torch.rand(3, 480, 640)])  # -> 384 x 512, the reference area: the spec's counts
        at_reference = proposals["n"], model.rpn.pre_nms_top_n(), model.rpn.post_nms_top_n()
        model.transform.min_size, model.transform.max_size = (768,), 1024
        model([torch.rand(3, 480, 640)])  # -> 768 x 1024, 4x the area: 4x the proposals
        large = proposals["n"], model.rpn.pre_nms_top_n(), model.rpn.post_nms_top_n()
    assert at_reference[1:] == (spec.rpn_pre_nms_top_n_test, spec.rpn_post_nms_top_n_test)
    assert at_reference[0] <= spec.rpn_post_nms_top_n_test
    assert large[1:] == (4 * spec.rpn_pre_nms_top_n_test, 4 * spec.rpn_post_nms_top_n_test)
    assert spec.rpn_post_nms_top_n_test < large[0] <= 4 * spec.rpn_post_nms_top_n_test
    model.train()  # training counts never scale (training crops are small)
    assert model.rpn.post_nms_top_n() == spec.rpn_post_nms_top_n_train


def test_anchor_scales_give_every_level_one_anchor_per_scale_and_ratio(monkeypatch):
    import dataclasses
    import math

    monkeypatch.setitem(BACKBONES, "tiny_fpn", dataclasses.replace(BACKBONES["tiny_fpn"], anchor_scales=(2 ** -0.5, 1.0)))
    model = build_model(DetectorConfig(**TINY)).eval()
    sizes = model.rpn.anchor_generator.sizes
    assert [len(s) for s in sizes] == [2, 2, 2, 2]
    flat = sorted(x for s in sizes for x in s)
    assert flat[0] == pytest.approx(16 / math.sqrt(2)) and flat[-1] == 128
    assert all(b / a == pytest.approx(math.sqrt(2)) for a, b in zip(flat, flat[1:]))  # every half octave
    assert model.rpn.head.cls_logits.out_channels == 2 * 3  # sizes x aspect ratios per location
    assert model([torch.rand(3, 64, 80)])[0]["boxes"].shape[1] == 4
    plain = build_model(DetectorConfig(**{**TINY, "backbone": "convnet_small_fpn"}))
    assert plain.rpn.head.cls_logits.out_channels == 3


def test_the_multi_scale_efficientnet_is_the_efficientnet_with_more_anchors():
    import dataclasses

    ms, plain = BACKBONES["efficientnet_lite0_fpn_ms"], BACKBONES["efficientnet_lite0_fpn"]
    assert dataclasses.replace(ms, anchor_scales=plain.anchor_scales) == plain
    assert len(ms.anchor_scales) == 2


def test_each_thread_reads_its_own_batchs_proposal_scale():
    """Threads sharing one model (the nightly flow's max_parallel) each get the proposal counts of their own
    input size, even when another thread's forward pass ran in between; a copied model starts fresh."""
    import copy
    import threading

    model = build_model(DetectorConfig(**{**TINY, "min_size": 384, "max_size": 512})).eval()
    spec = BACKBONES[TINY["backbone"]]
    small_done, large_done = threading.Event(), threading.Event()
    seen = {}

    def run(name, size, done, wait):
        with torch.inference_mode():
            model.rpn(*_rpn_inputs(model, size))
        done.set()
        wait.wait(10)  # the other thread's forward runs here
        seen[name] = model.rpn.post_nms_top_n()

    def _start(*args):
        t = threading.Thread(target=run, args=args)
        t.start()
        return t

    a = _start("small", 384, small_done, large_done)
    small_done.wait(10)
    b = _start("large", 768, large_done, threading.Event())
    a.join(20)
    b.join(20)
    assert seen["small"] == spec.rpn_post_nms_top_n_test
    assert seen["large"] == 4 * spec.rpn_post_nms_top_n_test
    assert copy.deepcopy(model).rpn.post_nms_top_n() == spec.rpn_post_nms_top_n_test


def _rpn_inputs(model, size):
    """(ImageList, features) of one random frame at shorter side ``size``, as the RPN sees them."""
    from torchvision.models.detection.image_list import ImageList

    h, w = size, 4 * size // 3
    images = ImageList(torch.rand(1, 3, h, w), [(h, w)])
    return images, model.backbone(images.tensors)


def test_fpn_norm_brings_every_level_of_a_pretrained_body_to_one_scale():
    """efficientnet_lite0_fpn_bn is efficientnet_lite0_fpn with BatchNorm in its FPN. The frozen ImageNet body
    hands the FPN levels of very different magnitude; in training the FPN's BatchNorm gives each level the same
    scale, so the one RPN head sees them alike."""
    import dataclasses

    bn, plain = BACKBONES["efficientnet_lite0_fpn_bn"], BACKBONES["efficientnet_lite0_fpn"]
    assert dataclasses.replace(bn, fpn_norm=False) == plain and bn.fpn_norm

    def level_stds(backbone: str) -> list[float]:
        torch.manual_seed(0)
        model = build_model(DetectorConfig(**{**TINY, "backbone": backbone}), pretrained_backbone=True).train()
        x = torch.rand(2, 3, 256, 256) * 2 - 1
        with torch.no_grad():
            return [float(v.std()) for v in model.backbone(x).values()]

    plain_stds, bn_stds = level_stds("efficientnet_lite0_fpn"), level_stds("efficientnet_lite0_fpn_bn")
    assert max(plain_stds) / min(plain_stds) > 2.0, plain_stds
    assert max(bn_stds) / min(bn_stds) < 1.5, bn_stds


def test_dead_levels_names_a_stage_whose_output_ignores_the_image():
    """Zeroing the last stage's kernels leaves it a constant map (the EfficientNet failure, made on purpose): it and
    only it is named; an untouched model has none; one image cannot tell."""
    from pepperq.detect.models import dead_levels

    torch.manual_seed(0)
    cfg = DetectorConfig(backbone="tiny_fpn", min_size=96, max_size=128)
    images = [torch.rand(3, 96, 128), torch.rand(3, 96, 128)]
    model = build_model(cfg).train()
    assert dead_levels(model, images) == [] and model.training  # the mode is restored
    with torch.no_grad():
        for name, p in model.backbone.body.named_parameters():
            if name.startswith("4.") and p.ndim == 4:
                p.zero_()
    assert dead_levels(model, images) == ["2"]
    assert dead_levels(model, images[:1]) == []
