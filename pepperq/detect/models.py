"""Parallel-FRCNN and MultiClass-FRCNN on torchvision's Faster R-CNN (the paper's two networks).

*Parallel-FRCNN* keeps the stock fruit/background classifier and box regressor and adds a quality
layer beside them on the same box-head features (paper Fig. 2b). Its loss is the detection loss plus
a cross-entropy quality loss on regions that contain fruit only (L = L_d + L_q); at inference the
quality layer runs only on regions kept as fruit: the final boxes are re-pooled through the same
RoI pool and box head, as torchvision's mask branch does, and each result carries ``quality_probs``.

*MultiClass-FRCNN* is the stock detector with N + 1 classes (background + one per quality, paper
Fig. 2a). A detection *is* a (box, class) pair there, so its ``quality_probs`` is the one-hot of its
label (documented choice: the same box may also appear under another class as a separate detection).

Backbone (chosen for training from scratch on a 2-core CPU, and for speed): MobileNetV3 with
trainable BatchNorm (FrozenBN without pre-training cannot learn its statistics), an FPN with
reduced channels on strides 8/16/32 (+ max-pool level), a 256-feature two-layer box head and
reduced RPN top-n. Stride 8 keeps juvenile fruit (15-35 px in 640x480, 8-18 px at 320 px input)
inside the anchor range. See :data:`BACKBONES`.
"""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass
from functools import partial
from typing import Any, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torchvision.models import mobilenet_v3_large, mobilenet_v3_small
from torchvision.models.detection import FasterRCNN
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.backbone_utils import BackboneWithFPN
from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
from torchvision.models.detection.rpn import RegionProposalNetwork
from torchvision.models.detection.roi_heads import RoIHeads, fastrcnn_loss
from torchvision.ops import FrozenBatchNorm2d, MultiScaleRoIAlign
from torchvision.ops.feature_pyramid_network import LastLevelMaxPool

from pepperq.config import DetectorConfig
from pepperq.detect.efficientnet import IMAGE_MEAN, IMAGE_STD, EfficientNetLite, load_imagenet_weights

__all__ = ["BACKBONES", "PROPOSALS_REFERENCE_AREA", "AreaScaledRPN", "BackboneSpec", "QualityRoIHeads", "build_model",
           "quality_loss"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BackboneSpec:
    """How one named backbone is built.

    Attributes:
        arch: "mobilenet_v3_small" or "mobilenet_v3_large".
        width_mult: MobileNet width multiplier.
        stages: indices (into the strided stages) of the feature maps fed to the FPN.
        fpn_channels: FPN output channels (torchvision uses 256; fewer is much faster on CPU).
        representation_size: box-head MLP width.
        anchor_sizes: one anchor size per FPN level (incl. the max-pool level), px at network input.
        anchor_scales: multipliers of each level's size: one anchor of each scale and aspect ratio per location
            (RetinaNet's 2^(k/3) octave scales). ``(1.0,)``: one size per level.
    """

    arch: str
    width_mult: float
    stages: tuple[int, ...]
    fpn_channels: int
    representation_size: int
    anchor_sizes: tuple[int, ...]
    anchor_scales: tuple[float, ...] = (1.0,)
    #: ``"imagenet"``: a new model's backbone starts from ImageNet weights (:func:`build_model`'s
    #: ``pretrained_backbone``) and keeps their BatchNorm statistics frozen; ``None``: from scratch.
    pretrained: str | None = None
    #: Input normalisation (torchvision's transform): ImageNet statistics, or what the pretrained weights expect.
    image_mean: tuple[float, float, float] = (0.485, 0.456, 0.406)
    image_std: tuple[float, float, float] = (0.229, 0.224, 0.225)
    #: RPN proposals kept before / after NMS per image, in training and at test time (torchvision: 2000/2000
    #: and 1000/1000; a few fruit per frame need far fewer, and fewer is faster on CPU).
    rpn_pre_nms_top_n_train: int = 600
    rpn_post_nms_top_n_train: int = 300
    rpn_pre_nms_top_n_test: int = 300
    rpn_post_nms_top_n_test: int = 150
    #: Anchors sampled per image for the RPN loss.
    rpn_batch_size_per_image: int = 256
    #: RoIs sampled per image for the box (and quality) loss (torchvision: 512).
    box_batch_size_per_image: int = 128
    #: IoU with a ground-truth box at or above which a RoI is fruit, below which it is background.
    box_fg_iou_thresh: float = 0.5
    box_bg_iou_thresh: float = 0.5
    #: Share of fruit RoIs in a sampled batch.
    box_positive_fraction: float = 0.25
    #: IoU above which the box head's NMS drops the lower-scored of two detections of one class.
    box_nms_thresh: float = 0.5
    #: RoIAlign output side (the box head sees ``fpn_channels * roi_output_size ** 2`` features) and its
    #: sampling points per bin.
    roi_output_size: int = 7
    roi_sampling_ratio: int = 1
    #: BatchNorm after the FPN's lateral and output convs (torchvision's ``norm_layer``). A frozen pretrained body
    #: hands the FPN levels of very different magnitude (EfficientNet-Lite0: feature std 9.7 / 6.8 / 1.5 at
    #: strides 8 / 16 / 32) to one RPN head shared by every level. This evens them; it was tried against the
    #: EfficientNet detectors' coarse levels never scoring a fruit, and does not cure that alone (model card,
    #: "Release 4 candidate").
    fpn_norm: bool = False


#: Named backbones. Fruit at 320 px input (scale 0.5 of 640x480): 20-55 px, juvenile 8-18 px.
BACKBONES: dict[str, BackboneSpec] = {
    "mobilenet_v3_small_fpn": BackboneSpec("mobilenet_v3_small", 1.0, (2, 3, 4), 96, 256, (16, 32, 64, 128)),
    "mobilenet_v3_large_fpn": BackboneSpec("mobilenet_v3_large", 1.0, (3, 4, 5), 128, 256, (16, 32, 64, 128)),
    # Plain residual convnet, strides 2..32; stages 2, 3, 4 are strides 8, 16, 32.
    "convnet_fpn": BackboneSpec("convnet:16,32,64,96,128:0,1,1,1,1", 1.0, (2, 3, 4), 64, 256, (16, 32, 64, 128)),
    "convnet_small_fpn": BackboneSpec("convnet:16,24,48,64,96:0,1,1,1,0", 1.0, (2, 3, 4), 64, 256, (16, 32, 64, 128)),
    # EfficientNet-Lite0 with ImageNet weights (pepperq/detect/efficientnet.py); stages 2, 3, 4 are strides 8, 16, 32.
    "efficientnet_lite0_fpn": BackboneSpec("efficientnet_lite0", 1.0, (2, 3, 4), 96, 256, (16, 32, 64, 128),
                                           pretrained="imagenet", image_mean=IMAGE_MEAN, image_std=IMAGE_STD),
    # The same with BatchNorm in the FPN, so every level reaches the shared RPN head at one scale.
    "efficientnet_lite0_fpn_bn": BackboneSpec("efficientnet_lite0", 1.0, (2, 3, 4), 96, 256, (16, 32, 64, 128),
                                              pretrained="imagenet", image_mean=IMAGE_MEAN, image_std=IMAGE_STD,
                                              fpn_norm=True),
    # The same with two anchor sizes per level (x 2^-1/2 and 1: every half octave from 11 to 128 px), where one
    # size per octave leaves a 22 px fruit (Laboro's cherry tomatoes) at IoU <= 0.53 with its nearest anchor.
    "efficientnet_lite0_fpn_ms": BackboneSpec("efficientnet_lite0", 1.0, (2, 3, 4), 96, 256, (16, 32, 64, 128),
                                              anchor_scales=(2 ** -0.5, 1.0), pretrained="imagenet",
                                              image_mean=IMAGE_MEAN, image_std=IMAGE_STD),
    # Used by the tests: a few ms per image.
    "tiny_fpn": BackboneSpec("convnet:8,16,24,32,32:0,0,0,0,0", 1.0, (2, 3, 4), 16, 64, (16, 32, 64, 128)),
}


#: Network input area (px) the test-time proposal counts of a :class:`BackboneSpec` are for: 384 x 512, a
#: 640 x 480 camera frame at the default ``min_size``.
PROPOSALS_REFERENCE_AREA = 384 * 512


class _PerThread(threading.local):
    """Per-thread state of a module (a fresh, empty one when the module is copied or pickled)."""

    area_scale = 1.0

    def __reduce__(self):
        return (type(self), ())


class AreaScaledRPN(RegionProposalNetwork):
    """torchvision's region proposal network whose test-time proposal counts (``pre_nms_top_n`` per level,
    ``post_nms_top_n`` per image) grow in proportion to the input's area beyond ``reference_area``.

    A fixed count spreads thin over a larger input: a model fine-tuned on Laboro Tomato photographs and run at
    576 x 768 (2.25x a camera frame's area) found 30 % of the held-out fruit with 150 proposals and 47 % with
    1000. Training counts are unchanged (training crops are small). Same parameters as the stock RPN (its
    state-dict keys), so every model file loads as before; at or below the reference area nothing changes.
    The batch's scale is kept per thread between ``forward`` and torchvision's count hooks (which take no
    argument), so threads sharing one model (the nightly flow's ``max_parallel``) never read each other's.
    """

    def __init__(self, *args, reference_area: int = PROPOSALS_REFERENCE_AREA, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.reference_area = int(reference_area)
        self._state = _PerThread()

    @classmethod
    def from_rpn(cls, rpn: RegionProposalNetwork, reference_area: int = PROPOSALS_REFERENCE_AREA) -> "AreaScaledRPN":
        """The same network (head and anchor generator shared, the same thresholds and counts), area-scaled."""
        return cls(rpn.anchor_generator, rpn.head, rpn.proposal_matcher.high_threshold,
                   rpn.proposal_matcher.low_threshold, rpn.fg_bg_sampler.batch_size_per_image,
                   rpn.fg_bg_sampler.positive_fraction, dict(rpn._pre_nms_top_n), dict(rpn._post_nms_top_n),
                   rpn.nms_thresh, rpn.score_thresh, reference_area=reference_area)

    def pre_nms_top_n(self) -> int:
        n = super().pre_nms_top_n()
        return n if self.training else int(math.ceil(n * self._state.area_scale))

    def post_nms_top_n(self) -> int:
        n = super().post_nms_top_n()
        return n if self.training else int(math.ceil(n * self._state.area_scale))

    def forward(self, images, features, targets=None):
        h, w = images.tensors.shape[-2:]
        self._state.area_scale = max(1.0, float(h * w) / self.reference_area)  # the padded batch: the anchors' cover
        return super().forward(images, features, targets)


class _ConvStage(nn.Sequential):
    """A stride-2 3x3 conv followed by ``depth`` residual 3x3 blocks (plain convs train fast on CPU)."""

    def __init__(self, cin: int, cout: int, depth: int) -> None:
        layers: list[nn.Module] = [nn.Conv2d(cin, cout, 3, 2, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)]
        layers += [_Residual(cout) for _ in range(depth)]
        super().__init__(*layers)
        self.out_channels = cout


class _Residual(nn.Module):
    def __init__(self, c: int) -> None:
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(c, c, 3, 1, 1, bias=False), nn.BatchNorm2d(c), nn.ReLU(inplace=True),
            nn.Conv2d(c, c, 3, 1, 1, bias=False), nn.BatchNorm2d(c),
        )

    def forward(self, x: Tensor) -> Tensor:
        return F.relu(x + self.body(x))


def _convnet_features(channels: tuple[int, ...], depths: tuple[int, ...]) -> nn.Sequential:
    stages, cin = [], 3
    for c, d in zip(channels, depths):
        stages.append(_ConvStage(cin, c, d))
        cin = c
    return nn.Sequential(*stages)


def _efficientnet_backbone(spec: BackboneSpec, pretrained: bool) -> BackboneWithFPN:
    """EfficientNet-Lite features with an FPN on the strided stages; BatchNorm frozen (ImageNet statistics)."""
    variant = spec.arch.removeprefix("efficientnet_")
    net = EfficientNetLite(variant, norm=partial(FrozenBatchNorm2d, eps=1e-3))
    if pretrained:
        load_imagenet_weights(net)
    ends = [net.stage_ends[s] for s in spec.stages]
    return BackboneWithFPN(net.features, {str(e): str(i) for i, e in enumerate(ends)}, [net.channels(e) for e in ends],
                           spec.fpn_channels, extra_blocks=LastLevelMaxPool(),
                           norm_layer=nn.BatchNorm2d if spec.fpn_norm else None)


def _backbone(spec: BackboneSpec, pretrained: bool = False) -> BackboneWithFPN:
    if spec.arch.startswith("efficientnet_"):
        return _efficientnet_backbone(spec, pretrained)
    if spec.arch.startswith("convnet"):
        # arch "convnet:16,32,48,96,128:0,1,1,1,1" -> channels and residual blocks per stride-2 stage.
        _, chans, depths = spec.arch.split(":")
        channels = tuple(int(c) for c in chans.split(","))
        features = _convnet_features(channels, tuple(int(d) for d in depths.split(",")))
        return_layers = {str(s): str(i) for i, s in enumerate(spec.stages)}
        return BackboneWithFPN(
            features, return_layers, [channels[s] for s in spec.stages], spec.fpn_channels,
            extra_blocks=LastLevelMaxPool(),
        )
    ctor = {"mobilenet_v3_small": mobilenet_v3_small, "mobilenet_v3_large": mobilenet_v3_large}[spec.arch]
    features = ctor(weights=None, width_mult=spec.width_mult, norm_layer=partial(nn.BatchNorm2d, momentum=0.03)).features
    # Strided stages, as torchvision's _mobilenet_extractor finds them: C0, the blocks marked _is_cn, and the last.
    stage_indices = [0] + [i for i, b in enumerate(features) if getattr(b, "_is_cn", False)] + [len(features) - 1]
    return_layers = {f"{stage_indices[s]}": str(i) for i, s in enumerate(spec.stages)}
    in_channels = [features[stage_indices[s]].out_channels for s in spec.stages]
    return BackboneWithFPN(
        features, return_layers, in_channels, spec.fpn_channels, extra_blocks=LastLevelMaxPool()
    )


def dead_levels(model: nn.Module, images: Sequence[Tensor], rel_tol: float = 1e-5) -> list[str]:
    """The backbone body's FPN inputs whose output does not depend on the image: a dead stage.

    Such a stage hands the FPN the same map for every image, so its levels can never score a fruit. AdamW at lr 1e-3
    did this to EfficientNet-Lite0's stride-32 stage (ReLU6 saturated everywhere; model card, "The dead stride-32
    stage"). A level counts as dead when the spread of its channel means across ``images`` is below ``rel_tol``
    of their size.

    Args:
        model: a detector from :func:`build_model` (put in eval mode for the check, then back).
        images: at least two different float (3, H, W) RGB tensors in [0, 1].

    Returns:
        The names of the dead levels (``"0"`` ... at strides 8, 16, 32); ``[]`` with fewer than two images.
    """
    if len(images) < 2:
        return []
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            batch, _ = model.transform(list(images))
            body = model.backbone.body(batch.tensors)
    finally:
        model.train(was_training)
    dead = []
    for name, f in body.items():
        means = f.mean(dim=(2, 3))  # (N, C)
        if float(means.std(dim=0).mean()) <= rel_tol * max(float(f.abs().mean()), 1e-12):
            dead.append(name)
    return dead


def quality_loss(
    quality_logits: Tensor, quality_targets: Tensor, labels: Tensor, weight: Tensor | None = None
) -> Tensor:
    """Cross-entropy on the quality layer over fruit regions only (paper: L_q "only if the region contains the crop").

    Args:
        quality_logits: (R, K) logits for the R sampled regions.
        quality_targets: (R,) int64 quality of each region's matched ground-truth box (ignored for background).
        labels: (R,) int64 region labels, 0 = background.
        weight: optional (K,) class weights (a weighted mean, as in ``F.cross_entropy``).

    Returns:
        A scalar; ``quality_logits.sum() * 0`` (still connected to the graph) when no region is fruit.
    """
    positive = labels > 0
    if not bool(positive.any()):
        return quality_logits.sum() * 0.0
    if weight is not None:
        weight = weight.to(quality_logits.device, quality_logits.dtype)
    return F.cross_entropy(quality_logits[positive], quality_targets[positive], weight=weight)


class QualityRoIHeads(RoIHeads):
    """torchvision's RoIHeads plus a parallel quality layer on the box-head features.

    Targets carry ``quality`` (int64 per box, index into the quality classes). Results carry
    ``quality_probs`` (D, K), row-aligned with ``boxes``. ``quality_weight`` (a (K,) tensor or ``None``)
    weights the quality loss per class; it is a training setting, not saved with the weights.
    """

    def __init__(self, *args: Any, quality_predictor: nn.Module, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.quality_predictor = quality_predictor
        self.quality_weight: Tensor | None = None

    def forward(self, features, proposals, image_shapes, targets=None):  # noqa: D401 - torchvision signature
        if self.training:
            if targets is None:
                raise ValueError("targets are required in training mode")
            for t in targets:
                if "quality" not in t:
                    raise ValueError("each target needs a 'quality' tensor for Parallel-FRCNN")
            proposals, matched_idxs, labels, regression_targets = self.select_training_samples(proposals, targets)
            box_features = self.box_head(self.box_roi_pool(features, proposals, image_shapes))
            class_logits, box_regression = self.box_predictor(box_features)
            quality_logits = self.quality_predictor(box_features)
            loss_classifier, loss_box_reg = fastrcnn_loss(class_logits, box_regression, labels, regression_targets)
            q_targets = []
            for t, idx in zip(targets, matched_idxs):
                q = t["quality"].to(torch.int64)
                if q.numel() == 0:
                    # A fruitless image: matched_idxs are all 0 (torchvision pads empty gt the same way).
                    q = torch.zeros((1,), dtype=torch.int64, device=idx.device)
                q_targets.append(q[idx])
            loss_q = quality_loss(quality_logits, torch.cat(q_targets), torch.cat(labels), self.quality_weight)
            losses = {"loss_classifier": loss_classifier, "loss_box_reg": loss_box_reg, "loss_quality": loss_q}
            return [], losses

        box_features = self.box_head(self.box_roi_pool(features, proposals, image_shapes))
        class_logits, box_regression = self.box_predictor(box_features)
        boxes, scores, labels = self.postprocess_detections(class_logits, box_regression, proposals, image_shapes)
        k = self.quality_predictor.out_features
        result = [{"boxes": b, "labels": lab, "scores": s} for b, s, lab in zip(boxes, scores, labels)]
        if sum(b.shape[0] for b in boxes) == 0:
            for r in result:
                r["quality_probs"] = torch.zeros((0, k), device=class_logits.device)
            return result, {}
        # Quality is evaluated only on regions kept as fruit: re-pool the final boxes.
        kept = self.box_head(self.box_roi_pool(features, boxes, image_shapes))
        probs = F.softmax(self.quality_predictor(kept), dim=-1).split([b.shape[0] for b in boxes])
        for r, p in zip(result, probs):
            r["quality_probs"] = p
        return result, {}


def build_model(config: DetectorConfig, pretrained_backbone: bool = False) -> FasterRCNN:
    """Build an untrained Parallel- or MultiClass-FRCNN (no downloads).

    Args:
        config: variant, quality classes, input size, thresholds and backbone name.
        pretrained_backbone: start the backbone from its packaged ImageNet weights, for a backbone that has
            them (``BackboneSpec.pretrained``); every other part starts from scratch. A model whose trained
            weights are loaded next does not need them.

    Returns:
        A torchvision ``FasterRCNN``. Inputs: lists of float (3, H, W) RGB tensors in [0, 1].
        Parallel: 2 classes; training targets need ``boxes``, ``labels`` (1) and ``quality``.
        MultiClass: K + 1 classes; training targets need ``labels`` = quality + 1.

    Raises:
        ValueError: an unknown backbone name.
    """
    if config.backbone not in BACKBONES:
        raise ValueError(f"unknown backbone {config.backbone!r}; expected one of {sorted(BACKBONES)}")
    spec = BACKBONES[config.backbone]
    backbone = _backbone(spec, pretrained=pretrained_backbone and spec.pretrained == "imagenet")
    levels = len(spec.stages) + 1
    if len(spec.anchor_sizes) != levels:
        raise ValueError(f"backbone {config.backbone}: {levels} FPN levels but {len(spec.anchor_sizes)} anchor sizes")
    anchors = AnchorGenerator(tuple(tuple(s * k for k in spec.anchor_scales) for s in spec.anchor_sizes),
                              ((0.5, 1.0, 2.0),) * levels)
    featmap_names = [str(i) for i in range(len(spec.stages))]
    # The config's proposal count replaces the spec's; the per-level pre-NMS count keeps the spec's ratio to it.
    post_nms_test = config.proposals or spec.rpn_post_nms_top_n_test
    pre_nms_test = max(spec.rpn_pre_nms_top_n_test,
                       round(post_nms_test * spec.rpn_pre_nms_top_n_test / spec.rpn_post_nms_top_n_test))
    roi_pool = MultiScaleRoIAlign(featmap_names=featmap_names, output_size=spec.roi_output_size,
                                  sampling_ratio=spec.roi_sampling_ratio)
    rep = spec.representation_size
    box_head = TwoMLPHead(spec.fpn_channels * spec.roi_output_size ** 2, rep)
    k = len(config.qualities)
    num_classes = 2 if config.variant == "parallel" else k + 1
    model = FasterRCNN(
        backbone,
        num_classes=None,
        min_size=config.min_size,
        max_size=config.max_size,
        image_mean=list(spec.image_mean),
        image_std=list(spec.image_std),
        rpn_anchor_generator=anchors,
        rpn_pre_nms_top_n_train=spec.rpn_pre_nms_top_n_train,
        rpn_post_nms_top_n_train=spec.rpn_post_nms_top_n_train,
        rpn_pre_nms_top_n_test=pre_nms_test,
        rpn_post_nms_top_n_test=post_nms_test,
        rpn_batch_size_per_image=spec.rpn_batch_size_per_image,
        box_roi_pool=roi_pool,
        box_head=box_head,
        box_predictor=FastRCNNPredictor(rep, num_classes),
        box_score_thresh=config.score_threshold,
        box_nms_thresh=spec.box_nms_thresh,
        box_detections_per_img=config.detections_per_img,
        box_fg_iou_thresh=spec.box_fg_iou_thresh,
        box_bg_iou_thresh=spec.box_bg_iou_thresh,
        box_batch_size_per_image=spec.box_batch_size_per_image,
        box_positive_fraction=spec.box_positive_fraction,
    )
    model.rpn = AreaScaledRPN.from_rpn(model.rpn)
    if config.variant == "parallel":
        model.roi_heads = _quality_roi_heads(model.roi_heads, spec, config, nn.Linear(rep, k))
    return model


def _quality_roi_heads(stock: RoIHeads, spec: BackboneSpec, config: DetectorConfig,
                       quality_predictor: nn.Module) -> QualityRoIHeads:
    """The stock RoI heads' pool, box head and predictor, with the spec's sampling and NMS and a quality layer."""
    return QualityRoIHeads(
        stock.box_roi_pool,
        stock.box_head,
        stock.box_predictor,
        fg_iou_thresh=spec.box_fg_iou_thresh,
        bg_iou_thresh=spec.box_bg_iou_thresh,
        batch_size_per_image=spec.box_batch_size_per_image,
        positive_fraction=spec.box_positive_fraction,
        bbox_reg_weights=None,
        score_thresh=config.score_threshold,
        nms_thresh=spec.box_nms_thresh,
        detections_per_img=config.detections_per_img,
        quality_predictor=quality_predictor,
    )
