"""benchmarks/diag_rpn_levels.py: per FPN level feature scale and the largest RPN objectness logit."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from pepperq.config import DetectorConfig
from pepperq.detect.models import build_model
from pepperq.detect.weights import save_weights

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "diag_rpn_levels.py"


def _load():
    spec = importlib.util.spec_from_file_location("diag_rpn_levels", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_every_level_is_reported_with_its_stride(tmp_path):
    cfg = DetectorConfig(backbone="tiny_fpn", min_size=256, max_size=384)
    model = save_weights(tmp_path / "m.safetensors", build_model(cfg).state_dict(), cfg)
    img = tmp_path / "a.png"
    cv2.imwrite(str(img), np.random.default_rng(0).integers(0, 255, (256, 384, 3), dtype=np.uint8))
    out = tmp_path / "levels.json"
    assert _load().main(["--model", str(model), "--images", str(img), "--json", str(out)]) == 0
    levels = json.loads(out.read_text())["rows"][0]["levels"]
    assert [lv["stride"] for lv in levels.values()] == [8, 16, 32, 64]
    assert all(lv["fpn_std"] > 0 for lv in levels.values()) and levels["pool"]["body_std"] is None


def test_a_missing_image_is_refused_naming_it(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        _load().main(["--images", str(tmp_path / "nope.jpg")])
    assert exit_.value.code == 2 and "no such image" in capsys.readouterr().err


@pytest.mark.parametrize("value", ["16", "nan", "99999"])
def test_a_bad_input_size_is_refused_before_any_model_loads(tmp_path, capsys, value):
    img = tmp_path / "a.png"
    cv2.imwrite(str(img), np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(SystemExit) as exit_:
        _load().main(["--model", str(tmp_path / "none.safetensors"), "--images", str(img), "--input-size", value])
    assert exit_.value.code == 2 and "argument --input-size" in capsys.readouterr().err


def test_a_level_that_no_longer_depends_on_the_image_shows_zero_spread(tmp_path):
    """The failure the spread was added for: a body stage whose output is the same for every image. Zeroing the
    last stage's conv kernels makes it so; the other levels still vary from image to image."""
    import torch

    cfg = DetectorConfig(backbone="tiny_fpn", min_size=128, max_size=192)
    model = build_model(cfg)
    with torch.no_grad():
        for name, p in model.backbone.body.named_parameters():
            if name.startswith("4.") and p.ndim == 4:
                p.zero_()
    path = save_weights(tmp_path / "m.safetensors", model.state_dict(), cfg)
    rng = np.random.default_rng(1)
    images = []
    for i in range(2):
        images.append(tmp_path / f"{i}.png")
        cv2.imwrite(str(images[-1]), rng.integers(0, 255, (128, 192, 3), dtype=np.uint8))
    out = tmp_path / "levels.json"
    assert _load().main(["--model", str(path), "--images", *map(str, images), "--json", str(out)]) == 0
    levels = json.loads(out.read_text())["rows"][0]["levels"]
    assert levels["2"]["body_image_spread"] == 0.0
    assert levels["0"]["body_image_spread"] > 0 and levels["1"]["body_image_spread"] > 0
    assert levels["pool"]["body_image_spread"] is None
