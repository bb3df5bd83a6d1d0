"""GroundTruthDetector: exact ground truth, visibility filter, and the shared seeded noise model."""

import numpy as np
import pytest

from pepperq.capture.ground_truth import GroundTruth
from pepperq.evaluate.oracle import DetectionNoise, GroundTruthDetector, degrade_detections, scene_shift_from_gt
from pepperq.types import FrameDetector, QualityClasses

from tests.capture.helpers import make_manifest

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


def test_noise_is_seeded_and_independent_of_batching_and_order():
    noise = DetectionNoise(jitter_frac=0.05, drop_prob=0.3, false_positives_per_frame=2.0)
    det = GroundTruthDetector(_gt(), Q, noise=noise, seed=7)
    assert det.name == "ground-truth-oracle-noisy"
    together = det.detect_batch([IMG, IMG], [0, 1])
    fresh = GroundTruthDetector(_gt(), Q, noise=noise, seed=7)
    backwards = fresh.detect_batch([IMG, IMG], [1, 0])
    for a, b in zip(together, backwards[::-1]):
        np.testing.assert_array_equal(a.xyxy, b.xyxy)
        np.testing.assert_array_equal(a.scores, b.scores)
    alone = GroundTruthDetector(_gt(), Q, noise=noise, seed=7).detect_batch([IMG], [1])[0]
    np.testing.assert_array_equal(alone.xyxy, together[1].xyxy)
    other = GroundTruthDetector(_gt(), Q, noise=noise, seed=8)
    assert other.version != det.version
    assert any(len(a) != len(b) or not np.array_equal(a.xyxy, b.xyxy)
               for a, b in zip(other.detect_batch([IMG, IMG], [0, 1]), together))


def test_noisy_oracle_draws_exactly_the_gt_noisy_stand_in():
    """One noise model: the detector gives what count evaluation's degrade_detections gives."""
    from pepperq.evaluate.counting import gt_detections

    gt = _many(60, step_px=-2.0)
    manifest = make_manifest(num_frames=60, frame_size=(320, 240))
    noise = DetectionNoise(false_positives_per_frame=0.8)
    expected = degrade_detections(gt_detections(gt, manifest, Q, 0.3), (320, 240), noise, seed=5,
                                  scene_shift_px=scene_shift_from_gt(gt))
    assert scene_shift_from_gt(gt) == pytest.approx(-2.0)
    det = GroundTruthDetector(gt, Q, min_visible_fraction=0.3, noise=noise, seed=5, num_frames=60)
    got = det.detect_batch([IMG] * 60, list(range(60)))
    assert sum(len(d) for d in got) > 0
    for a, b in zip(got, expected):
        np.testing.assert_array_equal(a.xyxy, b.xyxy)
        np.testing.assert_array_equal(a.scores, b.scores)
        np.testing.assert_array_equal(a.quality_probs, b.quality_probs)


def test_frames_beyond_the_ground_truth_extend_without_changing_earlier_frames():
    noise = DetectionNoise(false_positives_per_frame=1.5)
    late_first = GroundTruthDetector(_gt(), Q, noise=noise, seed=3, frame_size=(320, 240))
    late = late_first.detect_frame(40)
    early = late_first.detect_frame(0)
    ref = GroundTruthDetector(_gt(), Q, noise=noise, seed=3, frame_size=(320, 240)).detect_frame(0)
    np.testing.assert_array_equal(early.xyxy, ref.xyxy)
    assert late.quality_probs.shape[1] == 3 and np.all(late.scores < 0.75)  # only false positives there


def test_noise_needs_a_frame_size_and_frame_indices_are_not_negative():
    det = GroundTruthDetector(_gt(), Q, noise=DetectionNoise())
    with pytest.raises(ValueError, match="frame size"):
        det.detect_batch([None], [0])
    with pytest.raises(ValueError, match="frame_index must be >= 0"):
        det.detect_frame(-1, (240, 320))
    sized = GroundTruthDetector(_gt(), Q, noise=DetectionNoise(), frame_size=(320, 240))
    assert sized.detect_batch([None], [0])[0].quality_probs.shape[1] == 3


def _many(num_frames: int, step_px: float = 0.0) -> GroundTruth:
    gt = _gt()
    # Frame 0's two fruit in every frame, moved step_px to the right per frame.
    step = np.repeat(np.arange(num_frames, dtype=np.float32) * step_px, 2)[:, None]
    shift = step * np.array([1, 0, 1, 0], np.float32)
    return GroundTruth(
        frame=np.repeat(np.arange(num_frames, dtype=np.int32), 2),
        fruit_id=np.tile([1, 2], num_frames).astype(np.int64),
        xyxy=np.tile(gt.xyxy[:2], (num_frames, 1)) + 50 + shift, quality=np.tile(gt.quality[:2], num_frames),
        visible_fraction=np.ones(2 * num_frames, np.float32), juvenile=np.zeros(2 * num_frames, bool), counts={},
        counted_ids=frozenset(),
    )


def test_noise_statistics():
    many = _many(500)
    # Scores of true and false positives kept apart, and one-frame false positives, to count each kind.
    noise = DetectionNoise(jitter_frac=0.0, drop_prob=0.2, quality_flip_prob=0.1, false_positives_per_frame=1.0,
                           fp_mean_frames=1.0, score_range=(0.8, 1.0), fp_score_range=(0.3, 0.75))
    out = GroundTruthDetector(many, Q, noise=noise, seed=1).detect_batch([IMG] * 500, list(range(500)))
    tp = sum(int((d.scores >= 0.8).sum()) for d in out)
    fp = sum(int((d.scores < 0.8).sum()) for d in out)
    assert 0.75 < tp / 1000 < 0.85
    assert 0.85 < fp / 500 < 1.15
    for d in out:
        assert np.all(d.xyxy[:, 2] <= 320) and np.all(d.xyxy[:, 3] <= 240) and np.all(d.xyxy >= 0)
        np.testing.assert_allclose(d.quality_probs.sum(axis=1), 1.0, rtol=1e-5)
        assert np.all(d.quality_probs.max(axis=1) == np.float32(noise.quality_confidence))
    flips_only = DetectionNoise(jitter_frac=0.0, drop_prob=0.0, false_positives_per_frame=0.0, quality_flip_prob=0.1)
    out = GroundTruthDetector(many, Q, noise=flips_only, seed=2).detect_batch([IMG] * 500, list(range(500)))
    assert all(len(d) == 2 for d in out)
    np.testing.assert_array_equal(out[7].xyxy, many.xyxy[14:16])
    changed = sum(int((d.quality != np.array([2, 1])).sum()) for d in out)
    assert 0.07 < changed / 1000 < 0.13


def test_batch_length_mismatch():
    with pytest.raises(ValueError, match="frame indices"):
        GroundTruthDetector(_gt(), Q).detect_batch([IMG], [0, 1])


@pytest.mark.parametrize(
    "kw, field",
    [({"drop_prob": 1.5}, "drop_prob"), ({"jitter_frac": -1}, "jitter_frac"),
     ({"score_range": (0.9, 0.5)}, "score_range"), ({"fp_score_range": (-0.1, 0.5)}, "fp_score_range"),
     ({"fp_mean_frames": 0.5}, "fp_mean_frames"), ({"false_positives_per_frame": -1.0}, "false_positives_per_frame"),
     ({"quality_confidence": 0.4}, "quality_confidence")],
    ids=["drop>1", "jitter<0", "score-range", "fp-score-range", "fp-life<1", "fp-rate<0", "confidence<=0.5"],
)
def test_bad_noise_settings_name_the_setting(kw, field):
    with pytest.raises(ValueError, match=f"DetectionNoise.{field} must"):
        DetectionNoise(**kw)
