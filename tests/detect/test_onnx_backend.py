"""The ONNX Runtime backbone: same feature maps and detections as eager PyTorch, the export cache, its failures."""

from __future__ import annotations

import datetime as dt
import json
import logging
import sys

import cv2
import numpy as np
import pytest
import torch
from torchvision.ops import FrozenBatchNorm2d

from pepperq.cli import main
from pepperq.config import DetectorConfig
from pepperq.detect import onnx_backend
from pepperq.detect.fuse import fold_batchnorm
from pepperq.detect.inference import DEFAULT_MODEL_PATH, load_detector
from pepperq.detect.models import build_model
from pepperq.detect.onnx_backend import (CHECK_RTOL, OnnxBackbone, cache_file, max_relative_error,
                                         onnx_backbone)
from pepperq.detect.weights import file_sha256, save_weights

TINY = dict(backbone="tiny_fpn", min_size=64, max_size=96, score_threshold=0.0)
FAKE_SHA = "ab" * 32
#: Detections of the two backends may differ by float32 rounding only (measured on the shipped model over 20
#: simulated 640x480 frames: 1.2e-4 px, scores 2.5e-6, quality probabilities 1.3e-6).
BOX_ATOL_PX, SCORE_ATOL, PROB_ATOL = 1e-2, 1e-4, 1e-4


@pytest.fixture
def tiny_model_file(tmp_path):
    torch.manual_seed(3)
    cfg = DetectorConfig(**TINY)
    return save_weights(tmp_path / "tiny.safetensors", build_model(cfg).state_dict(), cfg)


@pytest.fixture
def export_calls(monkeypatch):
    """Counts :func:`onnx_backend.export_backbone` calls (the real export still runs)."""
    calls = []
    real = onnx_backend.export_backbone

    def counting(backbone, path):
        calls.append(path)
        return real(backbone, path)

    monkeypatch.setattr(onnx_backend, "export_backbone", counting)
    return calls


def _assert_same_detections(got, expected):
    assert len(got) == len(expected)
    for g, e in zip(got, expected):
        assert len(g) == len(e)
        np.testing.assert_allclose(g.xyxy, e.xyxy, rtol=0, atol=BOX_ATOL_PX)
        np.testing.assert_allclose(g.scores, e.scores, rtol=0, atol=SCORE_ATOL)
        np.testing.assert_allclose(g.quality_probs, e.quality_probs, rtol=0, atol=PROB_ATOL)


@pytest.fixture(scope="module", params=["tiny_fpn", "efficientnet_lite0_fpn"], ids=["tiny_fpn", "efficientnet_lite0"])
def exported(request, tmp_path_factory):
    """(eager model, its ONNX Runtime backbone); one export per backbone for the module."""
    torch.set_flush_denormal(True)
    # EfficientNet with its ImageNet weights: realistic activations (up to ~80), and TensorFlow "SAME" padding
    # whose amount depends on the size.
    model = build_model(DetectorConfig(**{**TINY, "backbone": request.param}), pretrained_backbone=True).eval()
    ort_backbone = onnx_backbone(model.backbone, FAKE_SHA, cache_dir=tmp_path_factory.mktemp("onnx"), num_threads=1)
    return model, ort_backbone


@pytest.mark.parametrize("shape", [(2, 3, 128, 224), (1, 3, 100, 150)], ids=["batch2-non-square", "odd-size"])
def test_feature_maps_match_eager(exported, shape):
    # 100x150 is no multiple of 32 (the export traced 128x192): each stride-2 conv pads odd sizes there.
    model, ort_backbone = exported
    assert isinstance(ort_backbone, OnnxBackbone) and ort_backbone.out_channels == model.backbone.out_channels
    x = torch.rand(shape, generator=torch.Generator().manual_seed(5))
    with torch.inference_mode():
        expected, got = model.backbone(x), ort_backbone(x)
    assert list(got) == list(expected) == ["0", "1", "2", "pool"]
    for name in expected:
        assert got[name].shape == expected[name].shape and got[name].dtype == torch.float32
    assert max_relative_error(got, expected) <= CHECK_RTOL
    assert max_relative_error(got, {k: v + 1.0 for k, v in expected.items()}) > CHECK_RTOL  # the measure can fail


@pytest.mark.skipif(not DEFAULT_MODEL_PATH.is_file(), reason="the shipped model is missing from this checkout")
def test_detections_match_eager_on_simulated_frames(tmp_path):
    from pepperq.simulate import FarmSpec, iter_frames

    spec = FarmSpec(seed=77, days=1, start_date=dt.date(2026, 12, 1), rows=("row-09",), sub_regions_per_row=1,
                    frames_per_sub_region=21)
    frames = [img for i, img, _ in iter_frames(spec, spec.dates[0], "row-09", 0) if i % 10 == 0]
    eager = load_detector(None, num_threads=1)
    ort = load_detector(None, num_threads=1, backend="onnxruntime", cache_dir=tmp_path)
    assert ort.backend == "onnxruntime" and eager.backend == "torch" and ort.version == eager.version
    expected = eager.detect_batch(frames)
    assert sum(len(d) for d in expected) >= 3  # fruit found: boxes, scores and qualities are compared
    _assert_same_detections(ort.detect_batch(frames), expected)


def test_empty_list_and_frames_of_unusual_size(tmp_path, tiny_model_file):
    eager = load_detector(tiny_model_file, num_threads=1)
    ort = load_detector(tiny_model_file, num_threads=1, backend="onnxruntime", cache_dir=tmp_path / "cache")
    assert ort.detect_batch([]) == []
    rng = np.random.default_rng(2)
    frames = [rng.integers(0, 255, (37, 251, 3), dtype=np.uint8), rng.integers(0, 255, (300, 41, 3), dtype=np.uint8)]
    expected = eager.detect_batch(frames)
    assert sum(len(d) for d in expected) > 0  # score threshold 0: an untrained model still returns boxes
    _assert_same_detections(ort.detect_batch(frames), expected)


def test_the_export_is_cached_and_reused(tmp_path, tiny_model_file, export_calls):
    cache = tmp_path / "cache"
    load_detector(tiny_model_file, backend="onnxruntime", cache_dir=cache)
    path = cache_file(cache, file_sha256(tiny_model_file))
    assert export_calls == [path] and path.is_file()
    stamp = path.stat().st_mtime_ns
    det = load_detector(tiny_model_file, backend="onnxruntime", cache_dir=cache)
    assert export_calls == [path] and path.stat().st_mtime_ns == stamp  # opened, not exported again
    assert det.model.backbone.path == path
    assert sorted(p.name for p in cache.iterdir()) == [path.name]  # no temporary file left behind
    cfg = DetectorConfig(**TINY)
    other = save_weights(tmp_path / "other.safetensors", build_model(cfg).state_dict(), cfg)
    load_detector(other, backend="onnxruntime", cache_dir=cache)
    assert len(export_calls) == 2 and export_calls[1] != path  # another model file, another cache file


@pytest.mark.parametrize("content", ["garbage", "another-model"], ids=["not-onnx", "another-models-export"])
def test_a_bad_cache_file_is_named_and_exported_again(tmp_path, tiny_model_file, export_calls, caplog, content):
    cache = tmp_path / "cache"
    path = cache_file(cache, file_sha256(tiny_model_file))
    cache.mkdir()
    if content == "garbage":
        path.write_bytes(b"\x00 not an onnx file")
    else:  # a valid ONNX file of a backbone with other weights: only the check against eager can tell
        torch.manual_seed(99)
        onnx_backend.export_backbone(build_model(DetectorConfig(**TINY)).backbone, path)
        export_calls.clear()
    with caplog.at_level(logging.WARNING, logger="pepperq.detect.onnx_backend"):
        det = load_detector(tiny_model_file, num_threads=1, backend="onnxruntime", cache_dir=cache)
    assert export_calls == [path]
    warning = "\n".join(r.getMessage() for r in caplog.records)
    assert str(path) in warning and "exporting it again" in warning
    reason = "cannot load it" if content == "garbage" else "differ from the eager backbone"
    assert reason in warning
    eager = load_detector(tiny_model_file, num_threads=1)
    frame = np.random.default_rng(0).integers(0, 255, (64, 96, 3), dtype=np.uint8)
    _assert_same_detections(det.detect_batch([frame]), eager.detect_batch([frame]))


def test_a_cache_folder_that_cannot_be_written_is_named(tmp_path, tiny_model_file):
    not_a_folder = tmp_path / "cache"
    not_a_folder.write_text("a file where the cache folder should be")
    with pytest.raises(ValueError, match=rf"{not_a_folder}.*cannot write the ONNX export"):
        load_detector(tiny_model_file, backend="onnxruntime", cache_dir=not_a_folder)


def test_without_onnxruntime_the_error_says_what_to_install(tmp_path, tiny_model_file, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import onnxruntime now raises ImportError
    with pytest.raises(ImportError, match=r"backend 'onnxruntime' needs the onnxruntime package.*pip install"):
        load_detector(tiny_model_file, backend="onnxruntime", cache_dir=tmp_path / "cache")
    assert not (tmp_path / "cache").exists()  # refused before any export
    load_detector(tiny_model_file)  # the torch backend does not need it
    img = tmp_path / "a.png"
    cv2.imwrite(str(img), np.zeros((32, 32, 3), np.uint8))
    with pytest.raises(SystemExit) as exit_:
        main(["detect", str(img), "--out", str(tmp_path / "out"), "--model", str(tiny_model_file),
              "--backend", "onnxruntime"])
    assert exit_.value.code == 2
    assert "argument --backend: onnxruntime is not installed (pip install onnxruntime onnx)" in capsys.readouterr().err


def test_an_unknown_backend_is_refused(tiny_model_file, capsys, tmp_path):
    with pytest.raises(ValueError, match=r"backend must be one of \['torch', 'onnxruntime'\], got 'tensorrt'"):
        load_detector(tiny_model_file, backend="tensorrt")
    with pytest.raises(SystemExit):
        main(["detect", str(tmp_path), "--out", str(tmp_path / "out"), "--backend", "tensorrt"])
    assert "argument --backend: expected one of torch, onnxruntime, got 'tensorrt'" in capsys.readouterr().err


def test_the_onnx_backbone_refuses_training_mode(tmp_path, tiny_model_file):
    det = load_detector(tiny_model_file, backend="onnxruntime", cache_dir=tmp_path / "cache")
    det.model.train()
    with pytest.raises(RuntimeError, match="inference-only"):
        det.model.backbone(torch.zeros((1, 3, 64, 64)))


def test_detect_cli_with_onnxruntime_writes_the_same_detections(tmp_path, tiny_model_file, monkeypatch):
    monkeypatch.setattr(onnx_backend, "default_cache_dir", lambda: tmp_path / "cache")
    img = tmp_path / "frames" / "a.png"
    img.parent.mkdir()
    cv2.imwrite(str(img), np.random.default_rng(1).integers(0, 255, (70, 110, 3), dtype=np.uint8))
    docs = {}
    for backend in ("torch", "onnxruntime"):
        out = tmp_path / backend
        assert main(["detect", str(img.parent), "--out", str(out), "--model", str(tiny_model_file), "--min-score",
                     "0", "--no-draw", "--threads", "1", "--backend", backend]) == 0
        docs[backend] = json.loads((out / "results_coco.json").read_text())
    assert list((tmp_path / "cache").glob("*.onnx"))  # the CLI's backend did go through ONNX Runtime
    assert len(docs["torch"]) == len(docs["onnxruntime"]) > 0
    for a, b in zip(docs["torch"], docs["onnxruntime"]):
        np.testing.assert_allclose(a["bbox"], b["bbox"], atol=0.02)  # rounded to 0.01 px in the file
        assert abs(a["score"] - b["score"]) <= 2e-4


@pytest.mark.parametrize("backbone", ["tiny_fpn", "efficientnet_lite0_fpn"], ids=["tiny_fpn", "efficientnet_lite0"])
def test_folded_batchnorm_gives_the_same_feature_maps(backbone):
    model = build_model(DetectorConfig(**{**TINY, "backbone": backbone}), pretrained_backbone=True).eval()
    with torch.no_grad():  # BatchNorm statistics that are not the identity, so a wrong fold shows
        for m in model.backbone.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
    folded = fold_batchnorm(model.backbone)
    norms = (torch.nn.BatchNorm2d, FrozenBatchNorm2d)
    assert not any(isinstance(m, norms) for m in folded.modules())
    assert any(isinstance(m, norms) for m in model.backbone.modules())  # the original is untouched
    x = torch.rand((1, 3, 96, 128), generator=torch.Generator().manual_seed(0))
    with torch.inference_mode():
        assert max_relative_error(folded(x), model.backbone(x)) <= 1e-5



def test_the_default_cache_follows_xdg_cache_home(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert onnx_backend.default_cache_dir() == tmp_path / "xdg" / "pepperq" / "onnx"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert onnx_backend.default_cache_dir() == tmp_path / "home" / ".cache" / "pepperq" / "onnx"
