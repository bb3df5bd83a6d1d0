"""EfficientNet-Lite0 with the ImageNet weights of the PyPI package: every tensor mapped, a real photo recognised."""

from __future__ import annotations

import pickle
from collections import OrderedDict
from pathlib import Path

import cv2
import matplotlib
import numpy as np
import pytest
import torch

from pepperq.detect.efficientnet import (
    EfficientNetLite, imagenet_weights_path, key_map, load_imagenet_weights,
)

#: ImageNet class of matplotlib's sample photo of Grace Hopper in uniform (the classic classifier check).
MILITARY_UNIFORM = 652
PHOTO = Path(matplotlib.get_data_path()) / "sample_data" / "grace_hopper.jpg"


@pytest.fixture(scope="module")
def model() -> EfficientNetLite:
    torch.set_flush_denormal(True)
    return load_imagenet_weights(EfficientNetLite("lite0")).eval()


def _input(rgb: np.ndarray) -> torch.Tensor:
    """Resize the short side to 256 and centre-crop 224, scaled to [-1, 1] (the weights' preprocessing)."""
    h, w = rgb.shape[:2]
    s = 256 / min(h, w)
    rgb = cv2.resize(rgb, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
    h, w = rgb.shape[:2]
    y, x = (h - 224) // 2, (w - 224) // 2
    crop = np.ascontiguousarray(rgb[y:y + 224, x:x + 224])
    return ((torch.from_numpy(crop).permute(2, 0, 1).float() / 255 - 0.5) / 0.5)[None]


def test_every_tensor_of_the_file_maps_onto_the_model() -> None:
    source = torch.load(imagenet_weights_path("lite0"), map_location="cpu", weights_only=True)
    mapping = key_map(EfficientNetLite("lite0"), source)
    assert sorted(mapping.values()) == sorted(source)            # each of theirs used once
    assert len(mapping) == len(EfficientNetLite("lite0").state_dict())
    assert mapping["features.0.0.weight"] == "_conv_stem.weight"
    assert mapping["classifier.weight"] == "_fc.weight"
    assert mapping["features.2.body.0.0.weight"] == "_blocks.1._expand_conv.weight"


def test_a_file_that_does_not_fit_is_refused_naming_the_tensor() -> None:
    source = torch.load(imagenet_weights_path("lite0"), map_location="cpu", weights_only=True)
    fewer = OrderedDict(list(source.items())[:-1])
    with pytest.raises(ValueError, match="295 tensors, the model 296"):
        key_map(EfficientNetLite("lite0"), fewer)
    with pytest.raises(ValueError, match=r"_conv_stem.weight \(32, 3, 3, 3\).*features.0.0.weight"):
        key_map(_wider_stem(), source)


def _wider_stem() -> EfficientNetLite:
    m = EfficientNetLite("lite0")
    m.features[0][0] = torch.nn.Conv2d(3, 32, 5, bias=False)  # same count, another shape
    return m


def test_imagenet_head_recognises_a_real_photo_and_is_stable(model: EfficientNetLite) -> None:
    rgb = cv2.imread(str(PHOTO))[:, :, ::-1]
    with torch.no_grad():
        probs = model(_input(rgb)).softmax(-1)[0]
        flipped = model(_input(rgb[:, ::-1])).softmax(-1)[0]
        shifted = model(_input(rgb[8:, 8:])).softmax(-1)[0]
    top5 = probs.topk(5).indices.tolist()
    assert MILITARY_UNIFORM in top5, top5
    assert float(probs.max()) > 0.2  # untrained weights give ~0.001 for every class
    for other in (flipped, shifted):
        assert MILITARY_UNIFORM in other.topk(5).indices.tolist()
        assert float(0.5 * (probs - other).abs().sum()) < 0.5  # total variation between the two predictions


def test_an_untrained_model_does_not_pass_the_photo_check() -> None:
    """The photo check above can fail: the same network without the weights does not recognise the photo."""
    torch.manual_seed(0)
    rgb = cv2.imread(str(PHOTO))[:, :, ::-1]
    with torch.no_grad():
        probs = EfficientNetLite("lite0").eval()(_input(rgb)).softmax(-1)[0]
    assert float(probs.max()) < 0.2


def test_weights_file_with_pickled_code_is_refused(tmp_path: Path) -> None:
    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return (Path.touch, (marker,))

    evil = tmp_path / "evil.pth"
    evil.write_bytes(pickle.dumps({"_conv_stem.weight": Payload()}))
    with pytest.raises(pickle.UnpicklingError):
        load_imagenet_weights(EfficientNetLite("lite0"), evil)
    assert not marker.exists()


def test_detector_backbone_starts_from_the_imagenet_weights_only_when_asked() -> None:
    from dataclasses import replace

    from pepperq.config import DetectorConfig
    from pepperq.detect.models import build_model

    source = torch.load(imagenet_weights_path("lite0"), map_location="cpu", weights_only=True)
    config = replace(DetectorConfig(), backbone="efficientnet_lite0_fpn")
    pretrained = build_model(config, pretrained_backbone=True).eval()
    body = pretrained.backbone.body
    assert torch.equal(body["0"][0].weight, source["_conv_stem.weight"])
    assert torch.equal(body["16"].body[2][1].running_var, source["_blocks.15._bn2.running_var"])
    assert pretrained.transform.image_mean == [0.5, 0.5, 0.5] and pretrained.transform.image_std == [0.5, 0.5, 0.5]
    scratch = build_model(config)
    assert not torch.equal(scratch.backbone.body["0"][0].weight, source["_conv_stem.weight"])
    with torch.no_grad():
        (out,) = pretrained([torch.rand(3, 96, 128)])
    assert out["boxes"].shape[1] == 4 and out["quality_probs"].shape[1] == len(config.qualities)


def test_a_new_training_run_starts_from_imagenet_and_says_so(tmp_path: Path) -> None:
    from pepperq.cli import main
    from pepperq.detect.weights import load_weights, read_metadata

    from .conftest import write_coco

    js = write_coco(tmp_path / "data", n_images=2)
    run = tmp_path / "run"
    assert main(["train", "--coco", str(js), "--images", str(tmp_path / "data" / "images"), "--out", str(run),
                 "--epochs", "1", "--batch-size", "2", "--val-fraction", "0", "--lr", "1e-9", "--warmup-iters", "1",
                 "--backbone", "efficientnet_lite0_fpn", "--min-size", "64", "--max-size", "96",
                 "--threads", "1", "--crop", "48"]) == 0
    _, info = read_metadata(run / "last.safetensors")
    assert info["backbone_init"] == "imagenet"
    state, _, _ = load_weights(run / "last.safetensors")
    source = torch.load(imagenet_weights_path("lite0"), map_location="cpu", weights_only=True)
    # lr 1e-9: the weights moved by ~1e-9 from ImageNet's; the frozen BatchNorm statistics not at all
    assert torch.allclose(state["backbone.body.0.0.weight"].float(), source["_conv_stem.weight"], atol=1e-6)
    assert torch.equal(state["backbone.body.0.1.running_var"].float(), source["_bn0.running_var"])
