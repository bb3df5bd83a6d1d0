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


def _rows(tracks):
    """Hand-built pass rows: tracks = {id: [(frame, detection row in that frame or -1), ...]}."""
    frame, ids, index = [], [], []
    for tid, rows in tracks.items():
        for f, d in rows:
            frame.append(f), ids.append(tid), index.append(d)
    n = len(frame)
    frame, ids, index = np.array(frame, np.int64), np.array(ids, np.int64), np.array(index, np.int64)
    boxes = np.tile(np.array([[0, 0, 10, 10]], np.float32), (n, 1)) + index[:, None].astype(np.float32)
    scores = np.where(index >= 0, 0.5 + 0.01 * index, 0).astype(np.float32)
    probs = np.zeros((n, 3), np.float32)
    probs[:, 2] = index >= 0
    return frame, ids, boxes, scores, probs, index >= 0, index


def _back(rows):
    """A backward pass needs only (frame, track id, detection row)."""
    return rows[0], rows[1], rows[6]


def test_a_backward_track_joins_the_two_forward_fragments_it_spans():
    from pepperq.track.relink import merge_forward_backward

    fwd = _rows({1: [(f, f) for f in range(5)], 2: [(f, f) for f in range(5, 10)], 3: [(f, 20 + f) for f in range(10)]})
    bwd = _rows({7: [(f, f) for f in range(2, 8)], 8: [(f, 20 + f) for f in range(10)]})
    frame, ids, boxes, scores, probs, detected = merge_forward_backward(fwd, _back(bwd), min_shared=3)
    assert sorted(set(ids.tolist())) == [1, 3]  # 1 and 2 share 3 detections each with backward track 7
    assert frame[ids == 1].tolist() == list(range(10)) and detected[ids == 1].all()
    # Sharing fewer than min_shared detections joins nothing.
    _, ids4, *_ = merge_forward_backward(fwd, _back(bwd), min_shared=4)
    assert sorted(set(ids4.tolist())) == [1, 2, 3]


def test_joined_fragments_overlapping_in_time_keep_one_row_per_frame_the_detected_higher_score():
    from pepperq.track.relink import merge_forward_backward

    # Forward track 2 was born while 1 was still alive (frames 3-4 of both); 1 missed frame 4.
    fwd = _rows({1: [(0, 0), (1, 1), (2, 2), (3, 3), (4, -1)], 2: [(3, 10), (4, 11), (5, 12), (6, 13)]})
    bwd = _rows({5: [(0, 0), (1, 1), (2, 2), (3, 10), (4, 11), (5, 12), (6, 13)]})
    frame, ids, boxes, scores, probs, detected = merge_forward_backward(fwd, _back(bwd), min_shared=2)
    assert ids.tolist() == [1] * 7 and frame.tolist() == list(range(7))
    assert detected.all()
    assert scores[3] == np.float32(0.5 + 0.1)  # frame 3: detection 10 (score 0.60) beats detection 3 (0.53)


def test_backward_pass_joins_fragments_without_new_detections_or_mixing_fruit():
    from pepperq.simulate.detections import synthetic_sequence

    # Jittered, often-missed fruit: some fragments of the forward pass are one backward track.
    seq = synthetic_sequence(num_frames=60, num_fruit=25, speed_px=10.0, box_size_px=(30, 50), miss_prob=0.3,
                             jitter_px=4.0, seed=5)

    def track(**cfg):
        t = PaperTracker(TrackerConfig(count_rule="all_tracks", **cfg), frame_size=seq.frame_size)
        for d in seq.detections:
            t.update(d)
        return t.finish()

    plain = track()
    both = track(backward_min_shared=2)
    assert 0 < len(both) < len(plain)

    def covered(tracks):
        return sorted((int(f), tuple(np.round(b, 3))) for t in tracks for f, b, d in zip(t.frames, t.xyxy, t.detected) if d)

    # Every detection a joined track holds is one the forward pass had; where two joined fragments
    # were both detected in one frame only one row stays (a track holds one detection per frame).
    assert set(covered(both)) <= set(covered(plain))
    ids = [t.track_id for t in both]
    assert len(ids) == len(set(ids))
    # Joining never puts two fruit into one track that the forward pass kept apart.
    fruit_of = {(f, tuple(np.round(b, 3))): int(fid) for f, (d, fids) in enumerate(zip(seq.detections, seq.fruit_ids))
                for b, fid in zip(d.xyxy, fids)}

    def mixed_tracks(tracks):
        return sum(len({fruit_of[(int(f), tuple(np.round(b, 3)))] for f, b, d in zip(t.frames, t.xyxy, t.detected)
                        if d}) > 1 for t in tracks)

    assert mixed_tracks(both) <= mixed_tracks(plain)


def handoff(overlap=(17, 20), n=40, speed=8, start=450, y=200, shift=-30, a_until=20):
    """One fruit whose box jumps ``-shift`` px ahead at frame ``overlap[0]`` (a leaf now hides its rear
    part): both boxes are detected in ``overlap`` frames, then only the new one. The new box starts
    a track (IoU 0.25 < merge 0.4, containment 0.4 < 0.5) and the old track dies unseen."""
    out = []
    for f in range(n):
        cx = start - speed * f
        boxes = []
        if f < a_until:
            boxes.append((cx - 25, y, cx + 25, y + 50))
        if f >= overlap[0]:
            boxes.append((cx + shift - 25, y, cx + shift + 25, y + 50))
        out.append(boxes)
    return out


def test_a_box_that_took_over_while_the_old_one_was_still_seen_is_joined_within_the_overlap():
    frames = handoff()
    assert len(run(frames)) == 2
    assert len(run(frames, relink_max_gap_frames=15)) == 2  # gap closing alone: B starts before A ends
    assert len(run(frames, relink_max_overlap_frames=2)) == 2  # 3 frames of overlap > 2
    (tr,) = run(frames, relink_max_overlap_frames=3)
    assert tr.track_id == 1 and tr.frames.tolist() == list(range(40))
    assert tr.detected.all()  # one row per frame; in the overlap the detected row is kept
    assert tr.quality == 2


def test_a_neighbour_that_appears_beside_a_fruit_seen_on_is_never_joined():
    frames = handoff(a_until=40)  # the first fruit stays seen to the end: a second fruit, not a handoff
    assert len(run(frames, relink_max_overlap_frames=30, relink_max_gap_frames=60)) == 2
    far = handoff(shift=-120)  # a handoff pattern, but the new box is 2.4 box sizes away
    assert len(run(far, relink_max_overlap_frames=3)) == 2
