"""Camera-motion compensation: the image shift estimate and its effect at a low frame rate."""

from __future__ import annotations

import numpy as np
import pytest

from pepperq.config import TrackerConfig
from pepperq.track import PaperTracker
from pepperq.track.motion import ImageShiftEstimator, estimate_shift
from pepperq.simulate.detections import synthetic_sequence


def texture_strip(width: int, height: int = 480, seed: int = 0) -> np.ndarray:
    """A smooth random texture (blurred noise), BGR uint8."""
    import cv2

    rng = np.random.default_rng(seed)
    noise = rng.random((height, width)).astype(np.float32)
    grey = cv2.GaussianBlur(noise, (0, 0), 3)
    grey = cv2.normalize(grey, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)


@pytest.mark.parametrize("dx, dy", [(-12.0, 0.0), (-40.0, 3.0), (25.0, -2.0)], ids=["slow", "fast", "reverse"])
def test_phase_correlation_recovers_the_shift(dx, dy):
    strip = texture_strip(1000)
    x0, y0 = 200, 10
    a = strip[y0:y0 + 400, x0:x0 + 640]
    # The scene moved by (dx, dy): what was at x is now at x + dx.
    b = strip[int(y0 - dy):int(y0 - dy) + 400, int(x0 - dx):int(x0 - dx) + 640]
    shift, response = estimate_shift(a, b)
    np.testing.assert_allclose(shift, [dx, dy], atol=1.0)
    assert response > 0.1


def test_estimator_needs_two_images_and_refuses_mismatched_shapes():
    est = ImageShiftEstimator()
    strip = texture_strip(800)
    assert est.update(strip[:, :640]) is None
    # The camera moved 8 px right: the scene moved 8 px left. Then 20 px more, measured from the last image.
    np.testing.assert_allclose(est.update(strip[:, 8:648]), [-8.0, 0.0], atol=1.0)
    np.testing.assert_allclose(est.update(strip[:, 28:668]), [-20.0, 0.0], atol=1.0)
    with pytest.raises(ValueError, match="same shape"):
        estimate_shift(strip[:, :640], strip[:100, :640])
    # A blank image gives no reliable peak: shift unknown, not a wrong number.
    est.reset()
    blank = np.zeros((480, 640, 3), np.uint8)
    est.update(blank)
    assert est.update(blank) is None


def _count(seq, cfg, images=None):
    t = PaperTracker(cfg, frame_size=seq.frame_size)
    for f, d in enumerate(seq.detections):
        t.update(d, None if images is None else images[f])
    return sum(tr.counted for tr in t.finish())


def test_compensation_keeps_counts_right_when_fruit_move_far_between_frames():
    """32 px / frame with 45 px boxes: consecutive boxes overlap with IoU < 0.3 (a quarter frame rate)."""
    speed = 32
    seq = synthetic_sequence(num_frames=40, num_fruit=12, speed_px=speed, box_size_px=(45, 45), seed=1)
    strip = texture_strip(640 + 40 * speed + 10)
    images = [strip[:, f * speed:f * speed + 640] for f in range(40)]
    every = TrackerConfig(count_rule="all_tracks")
    base = _count(synthetic_sequence(num_frames=160, num_fruit=12, speed_px=8, box_size_px=(45, 45), seed=1), every)
    plain = _count(seq, every)
    with_images = _count(seq, TrackerConfig(count_rule="all_tracks", motion_compensation=True), images)
    assert plain > base + 5  # every frame re-births tracks
    assert abs(with_images - base) <= 1


def test_detection_based_compensation_follows_a_track_through_misses():
    """Without images a track moves at its own measured velocity while unseen."""
    t = PaperTracker(TrackerConfig(motion_compensation=True, max_unseen_frames=6), frame_size=(640, 480))
    from pepperq.types import Detections

    def d(cx):
        return Detections.from_labels(np.array([[cx - 20, 200, cx + 20, 240]], np.float32), [0], 3)

    for cx in (400, 388, 376):
        assert t.update(d(cx)).tolist() == [1]
    for _ in range(4):
        t.update(Detections.empty(3))
    # Moved 12 px/frame for 5 frames: 376 - 60 = 316 (a held box would be 60 px away, IoU 0).
    assert t.update(d(316)).tolist() == [1]
    np.testing.assert_allclose(t.active_boxes[0], [296, 200, 336, 240])
