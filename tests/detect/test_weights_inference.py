"""Weights round-trip through safetensors with their config; load_detector; TorchDetector output."""

import json

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from pepperq.config import DetectorConfig
from pepperq.detect.inference import TorchDetector, load_detector, outputs_to_detections
from pepperq.detect.models import build_model
from pepperq.detect.weights import file_sha256, load_weights, read_metadata, save_weights
from pepperq.types import FrameDetector

TINY = dict(backbone="tiny_fpn", min_size=64, max_size=96, score_threshold=0.0)


@pytest.mark.parametrize("variant", ["parallel", "multiclass"])
def test_round_trip_fp16(tmp_path, variant):
    cfg = DetectorConfig(variant=variant, qualities=("ripe", "unripe"), **TINY)
    model = build_model(cfg).eval()
    path = save_weights(tmp_path / "m.safetensors", model.state_dict(), cfg, {"name": "tomato"}, half=True)
    state, cfg2, info = load_weights(path)
    assert cfg2 == cfg and info["name"] == "tomato"
    for k, v in model.state_dict().items():
        assert state[k].dtype == (torch.float32 if v.is_floating_point() else v.dtype)
        torch.testing.assert_close(state[k].float(), v.float().half().float(), rtol=0, atol=0)
    det = load_detector(path)
    assert isinstance(det, FrameDetector)
    assert det.version == file_sha256(path)[:12] and det.name == "tomato"
    assert det.qualities.names == ("ripe", "unripe") and det.config == cfg


def test_detect_batch_shapes_and_empty_input(tmp_path):
    cfg = DetectorConfig(**TINY)
    path = save_weights(tmp_path / "m.safetensors", build_model(cfg).state_dict(), cfg)
    det = load_detector(path)
    imgs = [np.zeros((64, 96, 3), np.uint8), np.full((80, 120, 3), 128, np.uint8)]
    out = det.detect_batch(imgs, [0, 1])
    assert len(out) == 2
    for d, img in zip(out, imgs):
        assert d.quality_probs.shape == (len(d), 3)
        if len(d):
            assert d.xyxy[:, 2].max() <= img.shape[1] + 1e-3 and d.xyxy[:, 3].max() <= img.shape[0] + 1e-3
    assert det.detect_batch([], []) == []
    with pytest.raises(ValueError, match="uint8"):
        det.detect_batch([np.zeros((64, 96), np.uint8)], [0])


def test_multiclass_quality_probs_are_one_hot_of_label():
    cfg = DetectorConfig(variant="multiclass", **TINY)
    out = {"boxes": torch.tensor([[0.0, 0, 5, 5], [1, 1, 9, 9]]), "scores": torch.tensor([0.9, 0.4]),
           "labels": torch.tensor([3, 1])}
    d = outputs_to_detections(out, cfg)
    np.testing.assert_array_equal(d.quality_probs, [[0, 0, 1], [1, 0, 0]])
    np.testing.assert_allclose(d.scores, [0.9, 0.4])


def test_refuses_foreign_files(tmp_path):
    save_file({"w": torch.zeros(2)}, str(tmp_path / "plain.safetensors"))
    with pytest.raises(ValueError, match="not a pepperq detector"):
        load_detector(tmp_path / "plain.safetensors")
    (tmp_path / "pickle.safetensors").write_bytes(b"\x80\x04K\x01.")
    with pytest.raises(ValueError, match="not a safetensors"):
        read_metadata(tmp_path / "pickle.safetensors")
    with pytest.raises(FileNotFoundError):
        load_detector(tmp_path / "missing.safetensors")


def test_weights_not_fitting_config(tmp_path):
    cfg = DetectorConfig(**TINY)
    state = build_model(cfg).state_dict()
    other = DetectorConfig(**{**TINY, "qualities": ("a", "b")})
    path = save_weights(tmp_path / "m.safetensors", state, other)
    with pytest.raises(ValueError, match="do not fit"):
        load_detector(path)


def test_input_size_runs_the_network_at_another_scale(tmp_path):
    """input_size replaces the model's min_size (max_size scales with it); the model's own size changes nothing;
    a bad size is refused before any model is built."""
    cfg = DetectorConfig(**TINY)
    torch.manual_seed(0)
    path = save_weights(tmp_path / "m.safetensors", build_model(cfg).state_dict(), cfg)
    seen = []
    det = load_detector(path, input_size=32)
    assert (det.config.min_size, det.config.max_size) == (32, 48)
    assert det.model.transform.min_size == (32,) and det.model.transform.max_size == 48
    det.model.backbone.register_forward_pre_hook(lambda m, a: seen.append(tuple(a[0].shape[-2:])))
    img = np.random.default_rng(0).integers(0, 255, (64, 96, 3), dtype=np.uint8)
    det.detect_batch([img], [0])
    assert seen and max(seen[0]) <= 64 and min(seen[0]) >= 32  # 32x48 padded to the size divisor, not 64x96
    own, same = load_detector(path), load_detector(path, input_size=64)
    a, b = own.detect_batch([img], [0])[0], same.detect_batch([img], [0])[0]
    np.testing.assert_array_equal(a.xyxy, b.xyxy)
    for bad in (16, 5000, 64.0, True):
        with pytest.raises(ValueError, match="input_size must be an int in 32-4096"):
            load_detector(path, input_size=bad)


def test_proposals_replace_the_backbones_test_time_count_and_are_stored_with_the_model(tmp_path):
    """DetectorConfig.proposals sets the RPN's test-time post-NMS count (pre-NMS keeps the spec's ratio, never
    below the spec's own); it round-trips through the model file; load_detector(proposals=) overrides it; files
    without the key (older models) keep the backbone's count; bad values are refused naming the key."""
    from pepperq.detect.models import BACKBONES

    spec = BACKBONES["tiny_fpn"]
    plain = build_model(DetectorConfig(**TINY))
    assert plain.rpn._post_nms_top_n["testing"] == spec.rpn_post_nms_top_n_test
    assert plain.rpn._pre_nms_top_n["testing"] == spec.rpn_pre_nms_top_n_test
    cfg = DetectorConfig(**TINY, proposals=1000)
    model = build_model(cfg)
    assert model.rpn._post_nms_top_n["testing"] == 1000 and model.rpn._pre_nms_top_n["testing"] == 2000
    assert model.rpn._post_nms_top_n["training"] == spec.rpn_post_nms_top_n_train  # training counts unchanged
    assert build_model(DetectorConfig(**TINY, proposals=10)).rpn._pre_nms_top_n["testing"] == 300
    path = save_weights(tmp_path / "m.safetensors", model.state_dict(), cfg)
    assert load_weights(path)[1].proposals == 1000
    det = load_detector(path, proposals=20)
    assert det.config.proposals == 20 and det.model.rpn._post_nms_top_n["testing"] == 20
    img = np.random.default_rng(0).integers(0, 255, (64, 96, 3), dtype=np.uint8)
    seen = []
    det.model.roi_heads.register_forward_pre_hook(lambda m, a: seen.append(len(a[1][0])))
    det.detect_batch([img], [0])
    assert 0 < seen[0] <= 20  # the RoI heads see at most the 20 proposals asked for
    from safetensors import safe_open

    with safe_open(str(path), "pt") as f:  # a file written before the key existed: its stored config lacks it
        meta, tensors = dict(f.metadata()), {k: f.get_tensor(k) for k in f.keys()}
    stored = json.loads(meta["pepperq.config"])
    del stored["proposals"]
    save_file(tensors, str(tmp_path / "old.safetensors"), {**meta, "pepperq.config": json.dumps(stored)})
    legacy = load_detector(tmp_path / "old.safetensors")
    assert legacy.config.proposals is None
    assert legacy.model.rpn._post_nms_top_n["testing"] == spec.rpn_post_nms_top_n_test
    for bad in (0, 10001, 2.5, True):
        with pytest.raises(ValueError, match="proposals"):
            load_detector(path, proposals=bad)
