"""The shipped default model: loads without arguments and finds simulated fruit on an unseen row."""

import datetime as dt

import numpy as np
import pytest

from pepperq.detect.inference import DEFAULT_MODEL_PATH, load_detector
from pepperq.detect.metrics import FrameTruth, evaluate_detections
from pepperq.types import FrameDetector

pytestmark = pytest.mark.skipif(not DEFAULT_MODEL_PATH.is_file(),
                                reason=f"the shipped model {DEFAULT_MODEL_PATH} is missing from this checkout or install")


def test_default_model_loads_and_is_small():
    det = load_detector(None)
    assert isinstance(det, FrameDetector)
    assert det.config.variant == "parallel" and det.qualities.names == ("green", "mixed", "red")
    assert len(det.version) == 12
    assert DEFAULT_MODEL_PATH.stat().st_size <= 20e6


def test_default_model_finds_fruit_on_a_row_it_never_saw():
    from pepperq.simulate import FarmSpec, iter_frames

    spec = FarmSpec(seed=77, days=1, start_date=dt.date(2026, 12, 1), rows=("row-09",), sub_regions_per_row=1,
                    frames_per_sub_region=31)
    frames = [(img, t) for i, img, t in iter_frames(spec, spec.dates[0], "row-09", 0) if i % 10 == 0]
    det = load_detector(None, num_threads=1)
    preds = det.detect_batch([f[0] for f in frames], list(range(len(frames))))
    for d in preds:
        assert d.quality_probs.shape == (len(d), 3)
        np.testing.assert_allclose(d.quality_probs.sum(1), 1.0, atol=1e-4)
    truths = [FrameTruth(t.xyxy[t.visible_fraction >= 0.5], np.asarray(t.quality)[t.visible_fraction >= 0.5])
              for _, t in frames]
    res = evaluate_detections(preds, truths, det.qualities, iou_thresholds=(0.4,))
    assert res["num_gt"] > 0
    assert res["detection"]["0.4"]["best_f1"]["f1"] >= 0.7
