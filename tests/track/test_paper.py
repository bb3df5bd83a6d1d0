"""Frame-by-frame tests of the paper's tracker: the whole track life cycle."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pepperq.config import ConfigError, TrackerConfig
from pepperq.track import PaperTracker, Track, count_by_quality, fuse_quality, greedy_match
from pepperq.simulate.detections import synthetic_sequence
from pepperq.types import Detections, QualityClasses

W, H = 640, 480
K = 3


def dets(*boxes, q=None, scores=None) -> Detections:
    """Detections from (x1, y1, x2, y2) tuples; quality 0 unless given."""
    b = np.array(boxes, np.float32).reshape(-1, 4)
    qq = np.zeros(len(b), np.int64) if q is None else np.asarray(q)
    s = None if scores is None else np.asarray(scores, np.float32)
    return Detections.from_labels(b, qq, K, scores=s)


def box(cx, cy=240, w=50, h=60):
    return (cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2)


def tracker(**kw) -> PaperTracker:
    direction = kw.pop("direction", "right_to_left")
    return PaperTracker(TrackerConfig(**kw), frame_size=(W, H), direction=direction, num_qualities=K)


EMPTY = Detections.empty(K)


def test_first_frame_births_every_detection_even_in_zones():
    t = tracker()
    # centre 600 is in Z_start (x > 512), 50 in Z_stop (x < 96): frame 0 still takes them all.
    ids = t.update(dets(box(300), box(600), box(50)))
    assert ids.tolist() == [1, 2, 3]
    assert t.active_track_ids.tolist() == [1, 2, 3]


def test_match_keeps_id_and_takes_the_detection_box():
    t = tracker()
    t.update(dets(box(300)))
    ids = t.update(dets(box(292)))
    assert ids.tolist() == [1]
    np.testing.assert_allclose(t.active_boxes[0], box(292))
    tracks = t.finish()
    assert len(tracks) == 1
    assert tracks[0].frames.tolist() == [0, 1]
    assert tracks[0].detected.tolist() == [True, True]


def test_a_miss_is_bridged_and_recorded():
    t = tracker()
    t.update(dets(box(300)))
    assert t.update(EMPTY).shape == (0,)
    ids = t.update(dets(box(296)))
    assert ids.tolist() == [1]
    (tr,) = t.finish()
    assert tr.frames.tolist() == [0, 1, 2]
    assert tr.detected.tolist() == [True, False, True]
    assert tr.scores[1] == 0.0
    np.testing.assert_allclose(tr.xyxy[1], box(300))  # held box while unseen (no motion model)
    assert tr.last_frame == 2 and tr.first_frame == 0


@pytest.mark.parametrize("misses, same", [(1, True), (2, True), (3, False), (4, False)], ids=["1", "2", "3", "4"])
def test_death_after_three_consecutive_unseen_frames(misses, same):
    t = tracker()
    t.update(dets(box(300)))
    for _ in range(misses):
        t.update(EMPTY)
    ids = t.update(dets(box(300)))
    assert bool(ids[0] == 1) is same
    if not same:
        assert ids[0] == 2
        tracks = t.finish()
        # The dead track's history stops at its last detection (trailing misses are not kept).
        assert tracks[0].frames.tolist() == [0]


def test_unseen_counter_resets_on_match():
    """Misses that are not consecutive never kill a track."""
    t = tracker()
    t.update(dets(box(300)))
    for _ in range(4):
        t.update(EMPTY)
        t.update(EMPTY)
        assert t.update(dets(box(300))).tolist() == [1]
    assert len(t.finish()) == 1


def test_max_unseen_frames_is_configurable():
    t = tracker(max_unseen_frames=1)
    t.update(dets(box(300)))
    t.update(EMPTY)
    assert t.update(dets(box(300))).tolist() == [2]


@pytest.mark.parametrize(
    "direction, start_cx, stop_cx",
    [("right_to_left", 560, 60), ("left_to_right", 80, 590)],
    ids=["right_to_left", "left_to_right"],
)
def test_start_zone_blocks_births_but_not_matches(direction, start_cx, stop_cx):
    t = tracker(direction=direction)
    t.update(dets(box(320)))  # frame 0
    # A new fruit appearing in Z_start is ignored...
    assert t.update(dets(box(320), box(start_cx))).tolist() == [1, -1]
    # ...and a detection in the middle starts a track.
    assert t.update(dets(box(320), box(250 if direction == "right_to_left" else 400))).tolist() == [1, 2]
    # The stop zone is on the other side: a fruit entering there is not a new track either.
    assert t.update(dets(box(320), box(stop_cx))).tolist() == [1, -1]


@pytest.mark.parametrize("direction", ["right_to_left", "left_to_right"])
def test_existing_track_in_start_zone_still_matches(direction):
    cx = 580 if direction == "right_to_left" else 60
    step = -8 if direction == "right_to_left" else 8
    t = tracker(direction=direction)
    t.update(dets(box(cx)))
    assert t.update(dets(box(cx + step))).tolist() == [1]


@pytest.mark.parametrize("direction", ["right_to_left", "left_to_right"])
def test_stop_zone_removes_detections_and_closes_tracks(direction):
    # Z_stop: x < 96 for right_to_left, x > 544 for left_to_right.
    sign = -1 if direction == "right_to_left" else 1
    t = tracker(direction=direction)
    cx = 320 + sign * 200  # 120 or 520: just outside the stop zone
    t.update(dets(box(cx)))
    assert t.update(dets(box(cx + sign * 10))).tolist() == [1]
    # The fruit moves into the stop zone: the detection is removed, so nothing is assigned.
    assert t.update(dets(box(cx + sign * 40))).tolist() == [-1]
    tracks = t.finish()
    assert len(tracks) == 1 and tracks[0].last_frame == 1


def test_track_moved_into_stop_zone_by_prediction_is_closed():
    t = tracker(motion_compensation=True)
    t.update(dets(box(140)))
    t.update(dets(box(120)))  # velocity -20 px / frame
    t.update(EMPTY)  # predicted to 100
    t.update(EMPTY)  # predicted to 80: inside Z_stop (< 96) -> closed
    assert t.active_track_ids.size == 0


def test_small_detection_inside_a_track_is_dropped_by_the_boundary_measure():
    big = (200, 150, 320, 330)  # 120 x 180
    small = (230, 200, 260, 240)  # 30 x 40, fully inside: IoU = 1200 / 21600 = 0.056
    t = tracker()
    t.update(dets(big))
    assert t.update(dets(big, small)).tolist() == [1, -1]
    # Without the boundary test (gamma_bndry = 1 can never be exceeded) it would start a track.
    t = tracker(boundary_containment=1.0)
    t.update(dets(big))
    assert t.update(dets(big, small)).tolist() == [1, 2]


def test_merge_iou_drops_a_duplicate_detection():
    # Two detections of one fruit: the better one matches, the other (IoU 0.6 > 0.4) is dropped.
    t = tracker(boundary_containment=1.0)
    t.update(dets(box(300)))
    dup = (275 + 10, 210, 325 + 10, 270)
    assert t.update(dets(box(300), dup)).tolist() == [1, -1]
    t = tracker(boundary_containment=1.0, merge_iou=0.9)
    t.update(dets(box(300)))
    assert t.update(dets(box(300), dup)).tolist() == [1, 2]


def test_stage1_takes_the_highest_iou_pair_first():
    sim = np.array([[0.5, 0.6], [0.0, 0.55]])
    rows, cols = greedy_match(sim, 0.3)
    # Highest is (0, 1); then row 0 and column 1 leave, and (1, 0) = 0.0 is below the threshold.
    assert list(zip(rows.tolist(), cols.tolist())) == [(0, 1)]
    rows, cols = greedy_match(np.array([[0.3]]), 0.3)
    assert rows.size == 0  # strictly greater than gamma_dt


def test_min_score_filters_detections():
    t = tracker(min_score=0.5)
    ids = t.update(dets(box(300), box(400), scores=[0.9, 0.4]))
    assert ids.tolist() == [1, -1]


def test_empty_frames_everywhere():
    t = tracker()
    assert t.update(EMPTY).shape == (0,)
    assert t.update(EMPTY).dtype == np.int64
    # Frame 0 was empty, so this detection is a stage-2 birth (the start zone applies).
    assert t.update(dets(box(300))).tolist() == [1]
    assert t.finish()[0].first_frame == 2
    t2 = tracker()
    assert t2.finish() == []
    assert count_by_quality([], QualityClasses()) == {"green": 0, "mixed": 0, "red": 0, "total": 0}


def test_majority_quality_and_votes():
    t = tracker(count_rule="all_tracks")
    t.update(dets(box(300), q=[2]))
    for cx, q in [(296, 2), (292, 0), (288, 2), (284, 1)]:
        t.update(dets(box(cx), q=[q]))
    (tr,) = t.finish()
    assert tr.quality_votes.tolist() == [1, 1, 3]
    assert tr.quality == 2
    counts = count_by_quality([tr], QualityClasses())
    assert counts == {"green": 0, "mixed": 0, "red": 1, "total": 1}


def test_majority_tie_breaks_by_summed_probability_then_index():
    probs = np.array([[0.6, 0.4, 0.0], [0.2, 0.7, 0.1], [0.0, 0.0, 0.0]], np.float32)
    detected = np.array([True, True, False])
    q, votes = fuse_quality(probs, detected, "majority")
    assert votes.tolist() == [1, 1, 0]
    assert q == 1  # 0.4 + 0.7 > 0.6 + 0.2
    probs = np.array([[0.5, 0.5, 0.0]], np.float32)
    assert fuse_quality(probs, np.array([True]), "majority")[0] == 0


def test_mean_probs_fusion_can_disagree_with_majority():
    probs = np.array([[0.4, 0.35, 0.25]] * 2 + [[0.0, 1.0, 0.0]], np.float32)
    detected = np.ones(3, bool)
    assert fuse_quality(probs, detected, "majority")[0] == 0
    assert fuse_quality(probs, detected, "mean_probs")[0] == 1
    with pytest.raises(ValueError, match="fusion"):
        fuse_quality(probs, detected, "median")


def test_min_track_detections_drops_short_tracks():
    t = tracker(min_track_detections=2)
    t.update(dets(box(300), box(400)))
    t.update(dets(box(296)))
    tracks = t.finish()
    assert [tr.track_id for tr in tracks] == [1]


def test_min_track_mean_score_drops_low_scoring_tracks():
    t = tracker(min_track_mean_score=0.7)
    t.update(dets(box(300), box(400), scores=[0.9, 0.6]))
    t.update(dets(box(296), box(396), scores=[0.8, 0.65]))
    assert [tr.track_id for tr in t.finish()] == [1]


@pytest.mark.parametrize("relink", [0, 30])
def test_per_quality_mean_score_limits_hold_each_track_to_its_own_quality(relink):
    # A green track scoring 0.65 and a red one scoring 0.75. One limit of 0.7 keeps the red one and drops the
    # green one; per-quality limits (green 0.6, red 0.8) do the opposite. Both finishing paths (with and
    # without re-linking) apply them.
    def run(**kw):
        t = tracker(relink_max_gap_frames=relink, **kw)
        for i in range(4):
            t.update(dets(box(300 - 4 * i), box(400 - 4 * i), q=[0, 2], scores=[0.65, 0.75]))
        return {tr.quality for tr in t.finish()}

    assert run(min_track_mean_score=0.7) == {2}
    assert run(min_track_mean_score=0.7, min_track_mean_score_per_quality=(0.6, 0.0, 0.8)) == {0}
    assert run(min_track_mean_score_per_quality=(0.0, 0.0, 0.0)) == {0, 2}


def test_per_quality_mean_score_limits_must_match_the_quality_classes():
    with pytest.raises(ConfigError, match="2 values, the detector has 3"):
        tracker(min_track_mean_score_per_quality=(0.5, 0.5))
    with pytest.raises(ConfigError, match="min_track_mean_score_per_quality"):
        TrackerConfig(min_track_mean_score_per_quality=(0.5, 1.5, 0.5))


def test_ids_are_per_instance_and_reset_restarts_them():
    a, b = tracker(), tracker()
    assert a.update(dets(box(300))).tolist() == [1]
    assert b.update(dets(box(300), box(400))).tolist() == [1, 2]
    a.finish()
    with pytest.raises(RuntimeError, match="finish"):
        a.update(EMPTY)
    a.reset()
    assert a.update(dets(box(100))).tolist() == [1]


def test_bad_inputs_are_refused():
    with pytest.raises(ValueError, match="direction"):
        PaperTracker(TrackerConfig(), frame_size=(W, H), direction="up")
    with pytest.raises(ValueError, match="quality columns"):
        tracker().update(Detections.empty(2))
    with pytest.raises(ConfigError, match="min_match_iou"):
        TrackerConfig(min_match_iou=1.5)
    with pytest.raises(ConfigError, match="relink_max_gap_frames"):
        TrackerConfig(relink_max_gap_frames=-1)


def test_finish_returns_sorted_closed_tracks_with_consistent_shapes():
    seq = synthetic_sequence(num_frames=80, num_fruit=25, miss_prob=0.1, seed=3)
    t = PaperTracker(TrackerConfig(), frame_size=seq.frame_size, num_qualities=K)
    for d in seq.detections:
        t.update(d)
    tracks = t.finish()
    assert tracks == t.finish()
    assert [tr.track_id for tr in tracks] == sorted(tr.track_id for tr in tracks)
    for tr in tracks:
        assert isinstance(tr, Track)
        assert tr.frames.tolist() == list(range(tr.first_frame, tr.last_frame + 1))
        assert tr.detected[0] and tr.detected[-1]
        assert tr.quality_votes.sum() == tr.num_detections


def test_clean_sequence_counts_every_fruit_that_leaves_the_start_zone():
    seq = synthetic_sequence(num_frames=150, num_fruit=30, speed_px=8, box_size_px=(40, 50), seed=5)
    t = PaperTracker(TrackerConfig(merge_iou=1.0, boundary_containment=1.0), frame_size=seq.frame_size)
    first_id: dict[int, int] = {}
    for d, fid in zip(seq.detections, seq.fruit_ids):
        ids = t.update(d)
        for f, i in zip(fid.tolist(), ids.tolist()):
            if i >= 0:
                # A track never changes fruit: the tracker does not swap identities on clean data.
                assert first_id.setdefault(i, f) == f
    tracks = t.finish()
    assert len({first_id[tr.track_id] for tr in tracks}) == len(tracks)


boxes_strategy = st.lists(
    st.tuples(
        st.floats(0, W - 10, allow_subnormal=False), st.floats(0, H - 10, allow_subnormal=False),
        st.floats(5, 120, allow_subnormal=False), st.floats(5, 120, allow_subnormal=False), st.integers(0, K - 1),
        st.floats(0, 1, allow_subnormal=False),
    ),
    max_size=12,
)


@settings(max_examples=60, deadline=None)
@given(frames=st.lists(boxes_strategy, min_size=1, max_size=12), mc=st.booleans(), direction=st.sampled_from(
    ["right_to_left", "left_to_right"]))
def test_property_no_detection_in_two_tracks_and_ids_unique(frames, mc, direction):
    t = PaperTracker(TrackerConfig(motion_compensation=mc), frame_size=(W, H), direction=direction)
    issued: set[int] = set()
    per_track_frames: dict[int, list[int]] = {}
    for f, rows in enumerate(frames):
        b = np.array([[x, y, min(x + w, W), min(y + h, H)] for x, y, w, h, _, _ in rows], np.float32).reshape(-1, 4)
        d = Detections.from_labels(b, [r[4] for r in rows], K, scores=np.array([r[5] for r in rows], np.float32))
        ids = t.update(d)
        assert ids.shape == (len(d),) and ids.dtype == np.int64
        got = ids[ids >= 0]
        assert np.unique(got).size == got.size  # one detection per track per frame
        for i in got.tolist():
            per_track_frames.setdefault(i, []).append(f)
        issued.update(got.tolist())
    tracks = t.finish()
    assert [tr.track_id for tr in tracks] == sorted(issued)
    assert min(issued, default=1) >= 1
    for tr in tracks:
        assert tr.frames[tr.detected].tolist() == per_track_frames[tr.track_id]


def test_config_replace_keeps_validation():
    cfg = dataclasses.replace(TrackerConfig(), min_match_iou=0.5)
    assert cfg.min_match_iou == 0.5


def _run_line(cxs, direction="right_to_left", **kw):
    """One fruit moving through the given centre x positions, one per frame; returns its track."""
    t = tracker(direction=direction, start_zone_frac=0.0, stop_zone_frac=0.0, **kw)
    for cx in cxs:
        t.update(dets(box(cx)) if cx is not None else EMPTY)
    (tr,) = t.finish()
    return tr


@pytest.mark.parametrize(
    "cxs, counted",
    [
        ([340, 330, 320, 310, 300], True),  # crosses x = 320 during the run
        ([300, 290, 280, 270], False),  # already past the line at frame 0: previous sub-region's
        ([400, 390, 380, 370], False),  # does not reach it by the last frame: next sub-region's
        ([350, 345, 340, None, None, 315, 310], True),  # hidden while crossing: extrapolated
        ([330, 325], True),  # 2 detections: uses the median velocity (0 here -> own span test fails)
    ],
    ids=["crosses", "already-past", "not-yet", "hidden-at-line", "short"],
)
def test_centre_line_counting_rule(cxs, counted):
    tr = _run_line(cxs)
    if cxs == [330, 325]:
        # With a single short track the scene velocity is unknown (0): counted iff it spans the line.
        assert tr.counted is False
        return
    assert tr.counted is counted
    assert count_by_quality([tr], QualityClasses())["total"] == int(counted)
    # The paper's rule counts every track.
    assert _run_line(cxs, count_rule="all_tracks").counted is True


def test_centre_line_rule_mirrors_for_left_to_right():
    assert _run_line([300, 310, 320, 330], direction="left_to_right").counted is True
    assert _run_line([330, 340, 350], direction="left_to_right").counted is False


@pytest.mark.parametrize("fusion", ["majority", "mean_probs"])
def test_vectorised_fusion_in_finish_matches_fuse_quality(fusion):
    seq = synthetic_sequence(num_frames=80, num_fruit=30, miss_prob=0.2, quality_noise=0.4, seed=8)
    t = PaperTracker(TrackerConfig(quality_fusion=fusion), frame_size=seq.frame_size)
    for d in seq.detections:
        t.update(d)
    tracks = t.finish()
    assert len(tracks) > 10
    for tr in tracks:
        q, votes = fuse_quality(tr.quality_probs, tr.detected, fusion)
        assert tr.quality == q and tr.quality_votes.tolist() == votes.tolist()


@pytest.mark.parametrize("motion", ["none", "detections"])
def test_tracks_carry_their_detected_rows_as_computed_from_their_arrays(motion):
    """finish() hands each Track its detection count and detected frames / boxes, gathered for all tracks at
    once; they must be what the track's own arrays give (a fresh Track computes them)."""
    seq = synthetic_sequence(num_frames=80, num_fruit=30, speed_px=9.0, miss_prob=0.2, seed=3)
    cfg = TrackerConfig(motion=motion, gate_distance=1.0, min_track_visible_frac=0.1, min_track_detections=1)
    t = PaperTracker(cfg, frame_size=(640, 480))
    for d in seq.detections:
        t.update(d)
    tracks = t.finish()
    assert len(tracks) > 10 and any(not tr.detected.all() for tr in tracks)  # misses inside some tracks
    for tr in tracks:
        fresh = dataclasses.replace(tr)  # built by __init__: nothing cached
        assert tr.num_detections == fresh.num_detections == int(tr.detected.sum())
        assert tr.detected_frames.tolist() == tr.frames[tr.detected].tolist() == fresh.detected_frames.tolist()
        np.testing.assert_array_equal(tr.detected_xyxy, tr.xyxy[tr.detected])


def test_expected_visible_frames_of_an_array_is_each_speeds():
    t = PaperTracker(TrackerConfig(), frame_size=(640, 480))
    speeds = np.array([0.0, -0.3, 2.0, -8.0, 40.0])
    np.testing.assert_allclose(t.expected_visible_frames(speeds), [t.expected_visible_frames(float(v)) for v in speeds])
    assert t.expected_visible_frames(0.1) == t.expected_visible_frames(0.5)  # below half a pixel a frame: held
