"""Offline re-linking of fragmented tracks."""

from __future__ import annotations

import numpy as np

from pepperq.config import TrackerConfig
from pepperq.track import PaperTracker, relink_tracks
from pepperq.types import Detections


def run(frames, **cfg):
    t = PaperTracker(TrackerConfig(count_rule="all_tracks", **cfg), frame_size=(640, 480))
    for boxes in frames:
        b = np.array(boxes, np.float32).reshape(-1, 4)
        t.update(Detections.from_labels(b, [2] * len(b), 3))
    return t.finish()


def occluded_fruit(gap=(10, 20), y=200, speed=8, start=450, n=40):
    out = []
    for f in range(n):
        cx = start - speed * f
        out.append([] if gap[0] <= f < gap[1] else [(cx - 25, y, cx + 25, y + 50)])
    return out


def test_a_fruit_hidden_for_ten_frames_is_two_tracks_online_and_one_after_relinking():
    frames = occluded_fruit()
    online = run(frames)
    assert len(online) == 2
    linked = run(frames, relink_max_gap_frames=15)
    assert len(linked) == 1
    (tr,) = linked
    assert tr.track_id == 1
    assert tr.frames.tolist() == list(range(40))
    assert tr.detected[10:20].sum() == 0 and tr.detected.sum() == 30
    assert tr.quality == 2 and tr.quality_votes.tolist() == [0, 0, 30]


def test_gap_longer_than_allowed_is_not_linked():
    assert len(run(occluded_fruit(gap=(10, 30)), relink_max_gap_frames=15)) == 2


def test_a_different_fruit_elsewhere_is_not_linked():
    a = occluded_fruit(gap=(20, 40))  # fruit A leaves at frame 20
    b = occluded_fruit(gap=(0, 25), y=380)  # fruit B appears at frame 25, far below
    frames = [fa + fb for fa, fb in zip(a, b)]
    tracks = run(frames, relink_max_gap_frames=30)
    assert len(tracks) == 2


def test_relink_is_a_no_op_without_candidates_and_keeps_order():
    tracks = run(occluded_fruit(gap=(0, 0)))
    assert relink_tracks(tracks, TrackerConfig(relink_max_gap_frames=10)) == tracks
    assert relink_tracks([], TrackerConfig(relink_max_gap_frames=10)) == []
