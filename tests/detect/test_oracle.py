"""GroundTruthDetector: exact ground truth, visibility filter, seeded noise."""

import numpy as np
import pytest

from pepperq.capture.ground_truth import GroundTruth
from pepperq.detect.oracle import GroundTruthDetector, OracleNoise
from pepperq.types import FrameDetector, QualityClasses

Q = QualityClasses()


def _gt() -> GroundTruth:
    # frame 0: two fruit; frame 1: one fruit (barely visible); frame 2: none.
    return GroundTruth(
        frame=np.array([0, 0, 1], np.int32),
        fruit_id=np.array([1, 2, 1], np.int64),
        xyxy=np.array([[10, 10, 50, 60], [100, 100, 140, 170], [20, 10, 60, 60]], np.float32),
        quality=np.array(["red", "mixed", "red"], object),
        visible_fraction=np.array([1.0, 0.8, 0.1], np.float32),
        juvenile=np.zeros(3, bool),
        counts={"red": 1, "mixed": 1, "green": 0},
        counted_ids=frozenset({1, 2}),
    )


IMG = np.zeros((240, 320, 3), np.uint8)


def test_exact_ground_truth_per_frame():
    det = GroundTruthDetector(_gt(), Q)
    assert isinstance(det, FrameDetector)
    out = det.detect_batch([IMG, IMG, IMG], [0, 1, 2])
    assert [len(d) for d in out] == [2, 1, 0]
    np.testing.assert_array_equal(out[0].xyxy, _gt().xyxy[:2])
    assert out[0].quality.tolist() == [2, 1]
    assert np.all(out[0].scores == 1.0)
    assert out[2].quality_probs.shape == (0, 3)


def test_min_visible_fraction_hides_occluded_fruit():
    det = GroundTruthDetector(_gt(), Q, min_visible_fraction=0.5)
    assert len(det.detect_batch([IMG], [1])[0]) == 0
    assert len(det.detect_batch([IMG], [0])[0]) == 2


def test_unknown_quality_name_is_refused():
    with pytest.raises(ValueError, match="purple"):
        gt = _gt()
        GroundTruthDetector(
            GroundTruth(gt.frame, gt.fruit_id, gt.xyxy, np.array(["red", "purple", "red"], object),
                        gt.visible_fraction, gt.juvenile, gt.counts, gt.counted_ids),
            Q,
        )


def test_noise_is_seeded_per_frame_and_independent_of_batching():
    noise = OracleNoise(box_jitter_frac=0.05, drop_prob=0.3, false_positives_per_frame=2.0, seed=7)
    det = GroundTruthDetector(_gt(), Q, noise=noise)
    together = det.detect_batch([IMG, IMG], [0, 1])
    alone = det.detect_batch([IMG], [1])
    np.testing.assert_array_equal(together[1].xyxy, alone[0].xyxy)
    again = GroundTruthDetector(_gt(), Q, noise=noise).detect_batch([IMG], [0])[0]
    np.testing.assert_array_equal(again.xyxy, together[0].xyxy)
    other = GroundTruthDetector(_gt(), Q, noise=OracleNoise(box_jitter_frac=0.05, seed=8)).detect_batch([IMG], [0])[0]
    assert not np.array_equal(other.xyxy, together[0].xyxy[: len(other)]) or len(other) != len(together[0])


def test_noise_statistics():
    gt = _gt()
    many = GroundTruth(
        frame=np.repeat(np.arange(500, dtype=np.int32), 2), fruit_id=np.tile([1, 2], 500).astype(np.int64),
        xyxy=np.tile(gt.xyxy[:2], (500, 1)), quality=np.tile(gt.quality[:2], 500),
        visible_fraction=np.ones(1000, np.float32), juvenile=np.zeros(1000, bool), counts={}, counted_ids=frozenset(),
    )
    det = GroundTruthDetector(many, Q, noise=OracleNoise(drop_prob=0.2, quality_flip_prob=0.1,
                                                         false_positives_per_frame=1.0, seed=1))
    out = det.detect_batch([IMG] * 500, list(range(500)))
    tp = sum(int((d.scores >= 0.7).sum()) for d in out)
    fp = sum(int((d.scores < 0.7).sum()) for d in out)
    assert 0.75 < tp / 1000 < 0.85
    assert 0.85 < fp / 500 < 1.15
    for d in out:
        assert np.all(d.xyxy[:, 2] <= 320) and np.all(d.xyxy[:, 3] <= 240) and np.all(d.xyxy >= 0)
    flips = GroundTruthDetector(many, Q, noise=OracleNoise(quality_flip_prob=0.1, seed=2))
    out = flips.detect_batch([IMG] * 500, list(range(500)))
    changed = sum(int((d.quality != np.array([2, 1])).sum()) for d in out)
    assert 0.07 < changed / 1000 < 0.13


def test_batch_length_mismatch():
    with pytest.raises(ValueError, match="frame indices"):
        GroundTruthDetector(_gt(), Q).detect_batch([IMG], [0, 1])


@pytest.mark.parametrize("kw", [{"drop_prob": 1.5}, {"box_jitter_frac": -1}, {"score_range": (0.9, 0.5)}],
                         ids=["drop>1", "jitter<0", "score-range"])
def test_bad_noise_settings(kw):
    with pytest.raises(ValueError):
        OracleNoise(**kw)
