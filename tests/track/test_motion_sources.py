"""Each motion source on synthetic sequences with a known shift, including parallax (two depths, two speeds)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pepperq.config import TrackerConfig
from pepperq.simulate.detections import parallax_sequence
from pepperq.track import PaperTracker
from pepperq.track.motion import TrackMotion, box_flow, depth_at_boxes, odometry_shifts
from pepperq.track.fragments import merge_new_parts
from pepperq.track.shift import detection_shift, shift_modes
from pepperq.track.sequence import track_sequence
from pepperq.types import CameraMotion, Detections


def _boxes(cx, cy, w=40.0, h=50.0):
    cx, cy = np.asarray(cx, float), np.asarray(cy, float)
    return np.column_stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2])


def _layers(rng, n_near=8, n_far=8, near=-30.0, far=-18.0, dy=2.0):
    """Boxes of one frame and the next: near fruit move ``near`` px, far ones ``far`` (parallax)."""
    cx = rng.uniform(60, 580, n_near + n_far)
    cy = rng.uniform(60, 420, n_near + n_far)
    shift = np.where(np.arange(cx.size) < n_near, near, far)
    return _boxes(cx, cy), _boxes(cx + shift, cy + dy), shift


# ------------------------------------------------------------------------------------ (b) detections
def test_detection_shift_finds_the_one_shift_among_chance_pairs():
    rng = np.random.default_rng(0)
    a, b, _ = _layers(rng, n_near=12, n_far=0, near=-25.0)
    # A false positive in each frame and one fruit missed in the second: outliers, not the answer.
    a = np.vstack([a, _boxes([100], [100])])
    b = np.vstack([b[1:], _boxes([500], [300])])
    np.testing.assert_allclose(detection_shift(a, b, -1.0, 300.0), [-25.0, 2.0], atol=0.5)
    # Against the travel direction nothing is proposed: the same boxes read left_to_right give no -25.
    assert detection_shift(a, b, +1.0, 300.0) is None or abs(detection_shift(a, b, +1.0, 300.0)[0] + 25) > 5


def test_shift_modes_separate_two_depths():
    rng = np.random.default_rng(1)
    a, b, _ = _layers(rng, near=-36.0, far=-20.0)
    modes = shift_modes(a, b, -1.0, 300.0, max_modes=3)
    found = sorted(modes[:2, 0])
    np.testing.assert_allclose(found, [-36.0, -20.0], atol=1.0)
    assert (modes[:2, 3] >= 6).all()  # each supported by (nearly) all boxes of its layer
    assert shift_modes(a[:1], b, -1.0, 300.0).shape == (0, 4)  # one box cannot support a shift


# ------------------------------------------------------------------------------------ (c) optical flow
def _textured(h=480, w=900, seed=0):
    import cv2

    rng = np.random.default_rng(seed)
    g = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 2.5)
    return cv2.normalize(g, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)


def test_box_flow_measures_each_box_its_own_shift():
    """Two patches moving by different amounts over a static background: each box gets its own."""
    bg = _textured(seed=2)[:, :640]
    tex = _textured(seed=3)
    a, b = bg.copy(), bg.copy()
    boxes = np.array([[100, 100, 160, 170], [400, 250, 460, 320]], float)
    shifts = [(-14, 0), (-6, 1)]
    for (x1, y1, x2, y2), (dx, dy) in zip(boxes.astype(int), shifts):
        patch = tex[y1:y2, x1 + 200:x2 + 200]
        a[y1:y2, x1:x2] = patch
        b[y1 + dy:y2 + dy, x1 + dx:x2 + dx] = patch
    got = box_flow(a, b, boxes)
    np.testing.assert_allclose(got, shifts, atol=0.5)
    # With the prediction as the starting point a large shift converges too.
    c = bg.copy()
    x1, y1, x2, y2 = boxes[0].astype(int)
    c[y1:y2, x1 - 45:x2 - 45] = tex[y1:y2, x1 + 200:x2 + 200]
    np.testing.assert_allclose(box_flow(a, c, boxes[:1], guess=np.array([[-40.0, 0.0]])), [[-45, 0]], atol=0.5)
    # A featureless box gives no shift (NaN), not a wrong one.
    flat = np.full_like(a, 128)
    assert np.isnan(box_flow(flat, flat, boxes)).all()


# ------------------------------------------------------------------------------------ (d) odometry + depth
def test_odometry_shift_is_f_travel_over_depth():
    depth = np.full((480, 640), 3.0, np.float32)
    depth[100:200, 100:200] = 0.45
    depth[300:400, 300:400] = 0.6
    depth[300:310, 300:400] = 0.1  # a leaf across the top edge of the second box: the median ignores it
    depth[0:50, 500:600] = 0.0  # no depth there
    boxes = np.array([[100, 100, 200, 200], [300, 300, 400, 400], [500, 0, 600, 50]], float)
    z = depth_at_boxes(depth, boxes)
    np.testing.assert_allclose(z[:2], [0.45, 0.6], rtol=1e-6)
    assert np.isnan(z[2])
    s = odometry_shifts(0.03, 600.0, z, -1.0)
    np.testing.assert_allclose(s[:2, 0], [-40.0, -30.0])
    assert np.isnan(s[2, 0])


# ------------------------------------------------------------------------------------ TrackMotion per source
@pytest.fixture(scope="module")
def fast_row():
    """1.2 fruit widths / frame, fruit at 0.45 and 0.6 m (near ones 1.33x faster), shake, a stop."""
    return parallax_sequence(num_frames=40, speed_fruit_widths=1.2, depths_m=(0.45, 0.6), depth_jitter=0.0,
                             miss_prob=0.0, jitter_px=0.0, shake_px=1.0, seed=3)


@pytest.mark.parametrize("source", ["detections", "flow", "odometry", "auto"])
def test_each_source_predicts_the_true_per_fruit_shift_with_parallax(fast_row, source):
    seq = fast_row
    motion = TrackMotion(source, -1.0, seq.frame_size[0])
    errors, layer_err = [], {True: [], False: []}
    motion.predict(np.zeros((0, 4)), np.ones(0), np.zeros(0, bool), seq.detections[0].xyxy, seq.image(0),
                   seq.camera(0))
    for t in range(seq.num_frames - 1):
        boxes = seq.true_boxes[t]
        vis = (boxes[:, 0] >= 0) & (boxes[:, 2] <= seq.frame_size[0])
        m = int(vis.sum())
        # Young tracks (no parallax factor yet): the source alone must place each fruit.
        pred = motion.predict(boxes[vis], np.ones(m), np.zeros(m, bool), seq.detections[t + 1].xyxy,
                              seq.image(t + 1), seq.camera(t + 1))
        true = 0.5 * (seq.true_boxes[t + 1, vis, :2] + seq.true_boxes[t + 1, vis, 2:]) \
            - 0.5 * (boxes[vis, :2] + boxes[vis, 2:])
        if t > 0 and np.abs(true[:, 0]).max() > 5:  # moving
            errors.append(np.abs(pred[:, 0] - true[:, 0]))
            near = seq.fruit_depth_m[vis] < 0.5
            for layer in (True, False):
                layer_err[layer].append(np.abs(pred[near == layer, 0] - true[near == layer, 0]))
    err = np.concatenate(errors)
    # Fruit move ~48 px / frame (near ones ~55); the prediction is within a few px for nearly all.
    assert np.median(err) < 2.0, source
    # Flow: a far fruit's box partly covered by a near one follows the near one (occlusion): fewer.
    assert np.mean(err < 6.0) > (0.75 if source == "flow" else 0.9), source
    # Parallax: each layer at its own speed (near ~55, far ~41 px / frame): both layers right.
    for layer in (True, False):
        assert np.median(np.concatenate(layer_err[layer])) < 2.0, (source, layer)
    expected = {"detections": "detections", "flow": "flow", "odometry": "odometry", "auto": "odometry"}[source]
    assert motion.last_source == expected


def test_auto_falls_back_to_flow_then_detections_without_odometry(fast_row):
    seq = fast_row
    m = TrackMotion("auto", -1.0, seq.frame_size[0])
    b = seq.true_boxes[0][(seq.true_boxes[0][:, 0] >= 0) & (seq.true_boxes[0][:, 2] <= 640)]
    m.predict(np.zeros((0, 4)), np.ones(0), np.zeros(0, bool), seq.detections[0].xyxy, seq.image(0), None)
    m.predict(b, np.ones(len(b)), np.zeros(len(b), bool), seq.detections[1].xyxy, seq.image(1), None)
    assert m.last_source == "flow"
    m.predict(b, np.ones(len(b)), np.zeros(len(b), bool), seq.detections[2].xyxy, None, None)
    assert m.last_source == "detections"
    with pytest.raises(ValueError, match="source"):
        TrackMotion("phase", -1.0, 640)


# ------------------------------------------------------------------------------------ end to end
def _count(seq, cfg):
    images = cfg.motion_needs_images
    odo = cfg.motion in ("odometry", "auto")
    t = PaperTracker(cfg, frame_size=seq.frame_size, direction=seq.direction)
    frames = [(i, d, seq.image(i) if images else None, seq.camera(i) if odo else None)
              for i, d in enumerate(seq.detections)]
    return sum(tr.counted for tr in track_sequence(frames, t, 3, use_images=images, num_frames=seq.num_frames))


SPEED_FREE = TrackerConfig(min_match_iou=0.2, merge_iou=0.3, boundary_containment=0.9, start_zone_frac=0.1,
                           stop_zone_frac=0.15, max_unseen_frames=3, max_unseen_visible_frac=0.15,
                           gate_distance=1.0, absorb_fragments=0.8, min_track_visible_frac=0.15,
                           min_track_detections=1)


@pytest.mark.parametrize("speed", [0.3, 1.4])
@pytest.mark.parametrize("source", ["detections", "flow", "odometry"])
def test_counts_on_parallax_rows_at_two_speeds(speed, source):
    """Two depths, leaf-split fragments, shake and a stop: each source counts within 1 fruit; the
    tracker without motion does not at the fast speed (boxes do not overlap between frames)."""
    seq = parallax_sequence(num_frames=int(2400 / (40 * speed)), speed_fruit_widths=speed, fragment_prob=0.1,
                            speed_period_s=8.0, seed=5)
    truth = seq.truth_count()
    assert truth > 20
    assert abs(_count(seq, dataclasses.replace(SPEED_FREE, motion=source)) - truth) <= 1
    if speed > 1:
        assert abs(_count(seq, SPEED_FREE) - truth) >= 3


def test_one_setting_holds_from_slow_to_fast_where_min_track_detections_does_not():
    """min_track_detections = 10 (configs/farm.toml before) drops every fruit at a fast robot; the
    same confirmation as a fraction of the expected visible frames keeps them."""
    fast = parallax_sequence(num_frames=60, speed_fruit_widths=1.5, seed=8)
    frames10 = dataclasses.replace(SPEED_FREE, motion="detections", min_track_visible_frac=0.0,
                                   min_track_detections=10)
    assert _count(fast, frames10) < 0.5 * fast.truth_count()
    free = dataclasses.replace(SPEED_FREE, motion="detections")
    assert abs(_count(fast, free) - fast.truth_count()) <= 1
    slow = parallax_sequence(num_frames=300, speed_fruit_widths=0.25, seed=8)
    assert abs(_count(slow, free) - slow.truth_count()) <= 1


# ------------------------------------------------------------------------------------ fragments
def test_a_fruit_split_by_a_leaf_stays_one_track():
    """Frame 0: one fruit whole; frame 1: its two visible parts; frame 2: whole again -> one track."""
    cfg = dataclasses.replace(SPEED_FREE, motion="detections", count_rule="all_tracks")
    t = PaperTracker(cfg, frame_size=(640, 480))
    whole = lambda cx: Detections.from_labels(_boxes([cx, 200], [200, 300]).astype(np.float32), [0, 0], 3)
    assert t.update(whole(400)).tolist() == [1, 2]
    parts = np.array([[370, 175, 386, 225], [395, 175, 410, 225], [180, 275, 220, 325]], np.float32)
    ids = t.update(Detections.from_labels(parts, [0, 0, 0], 3))
    assert ids[0] in (1, -1) and ids[1] in (1, -1) and 1 in ids[:2] and ids[2] == 2
    np.testing.assert_allclose(t.active_boxes[0], [370, 175, 410, 225], atol=1)  # the union: the whole fruit
    assert t.update(whole(380)).tolist() == [1, 2]
    # The paper's rules (no absorption) start a track for the second part.
    p = PaperTracker(dataclasses.replace(cfg, absorb_fragments=0.0), frame_size=(640, 480))
    p.update(whole(400))
    assert (p.update(Detections.from_labels(parts, [0, 0, 0], 3)) == 3).any()


def test_merge_parts_joins_a_split_newborn_and_not_two_neighbours():
    rows = np.arange(4)
    boxes = np.array([[100, 100, 115, 150], [122, 100, 140, 150],   # one fruit, two parts
                      [300, 100, 340, 150], [342, 100, 382, 150]], np.float32)  # two whole fruit side by side
    kept, merged = merge_new_parts(rows, boxes, np.full(9, 40.0, np.float32))  # the frame's fruit: 40 px wide
    assert kept.tolist() == [1, 2, 3]
    np.testing.assert_allclose(merged[0], [100, 100, 140, 150])
    np.testing.assert_allclose(merged[1:], boxes[2:])


def test_truth_counts_each_crossing_once_over_consecutive_runs():
    """The truth rule partitions a row: two halves of one run count what the whole run counts."""
    seq = parallax_sequence(num_frames=120, speed_fruit_widths=0.8, seed=4)
    t = seq.crossing_frames()
    whole = seq.counted_truth()
    first = np.isfinite(t) & (t >= -0.5) & (t < 59.5)
    second = np.isfinite(t) & (t >= 59.5) & (t < 119.5)
    assert not (first & second).any()
    assert ((first | second) == whole).all()
    assert whole.sum() > 20


# ------------------------------------------------------------------------------------ compiled == numpy
def _scene(rng, m=12, n=14):
    cx = rng.uniform(50, 600, m)
    cy = rng.uniform(50, 430, m)
    tracks = _boxes(cx, cy).astype(np.float32)
    # Detections near some tracks, parts of others, a few strays.
    src = rng.integers(0, m, n)
    dets = tracks[src] + rng.normal(0, 8, (n, 4)).astype(np.float32)
    part = rng.random(n) < 0.4
    w = dets[:, 2] - dets[:, 0]
    dets[part, 2] = dets[part, 0] + w[part] * rng.uniform(0.3, 0.6, part.sum())
    dets[:, 2:] = np.maximum(dets[:, 2:], dets[:, :2] + 2)
    det_of_track = np.full(m, -1, np.int64)
    track_row = np.full(n, -1, np.int64)
    for i, j in zip(rng.permutation(m)[: m // 2], rng.permutation(n)[: m // 2]):
        det_of_track[i], track_row[j] = j, i
    born = (track_row < 0) & (rng.random(n) < 0.7)
    return tracks, dets, det_of_track, track_row, born


@pytest.mark.parametrize("seed", range(20))
def test_compiled_gating_and_absorption_match_the_numpy_reference(seed):
    from pepperq.track.fragments import absorb_parts, second_chance

    rng = np.random.default_rng(seed)
    tracks, dets, det_of_track, track_row, born = _scene(rng)
    cfg = dataclasses.replace(SPEED_FREE, motion="detections", min_score=0.0, stop_zone_frac=0.0)
    ref = PaperTracker(cfg, frame_size=(640, 480))

    def state():
        return (tracks.copy(), ((tracks[:, 2] - tracks[:, 0]) * (tracks[:, 3] - tracks[:, 1])).astype(np.float32),
                np.ones(len(tracks), np.int64), det_of_track.copy(), track_row.copy(), born.copy())

    b, a, u, dt, tr, bo = state()
    ref._act_boxes, ref._act_area, ref._act_unseen = b, a, u
    ref._second_chance_reference(dt, tr, bo, dets, np.ones(len(dets), np.float32))
    predicted = tracks.copy()
    ref._absorb_reference(predicted, dt, bo, dets)
    b2, a2, u2, dt2, tr2, bo2 = state()
    free = (tr2 < 0) & (ref._travel(dets) < ref._stop_u)
    second_chance(b2, a2, u2, dt2, tr2, bo2, dets, free, float(cfg.gate_distance))
    absorb_parts(b2, a2, predicted, dt2, bo2, dets, float(cfg.absorb_fragments))
    assert (dt == dt2).all() and (tr == tr2).all() and (bo == bo2).all() and (u == u2).all()
    np.testing.assert_allclose(b, b2, atol=1e-3)
    np.testing.assert_allclose(a, a2, rtol=1e-4)


def test_parts_merge_only_side_by_side_at_one_height_and_within_a_fruit_width():
    widths = np.full(9, 40.0, np.float32)  # the frame's fruit: 40 px wide
    rows = np.arange(2)

    def merged(a, b):
        return merge_new_parts(rows, np.array([a, b], np.float32), widths)

    kept, boxes = merged([100, 100, 118, 150], [121, 100, 138, 150])  # a fruit split by a leaf
    assert kept.tolist() == [0] and boxes.tolist() == [[100, 100, 138, 150]] and boxes.dtype == np.float32
    kept, boxes = merged([100, 100, 116, 150], [119, 102, 138, 151])  # the wider part keeps its row
    assert kept.tolist() == [1] and boxes.tolist() == [[100, 100, 138, 151]]
    assert merged([100, 100, 118, 150], [121, 120, 138, 170])[0].tolist() == [0, 1]  # not one height
    assert merged([100, 100, 128, 150], [131, 100, 158, 150])[0].tolist() == [0, 1]  # together wider than 1.3x
    assert merged([100, 100, 131, 150], [121, 100, 138, 150])[0].tolist() == [0, 1]  # one part is a whole fruit
    # Three parts of one fruit become one track; the median width comes from all the frame's detections.
    kept, boxes = merge_new_parts(np.arange(3), np.array([[100, 100, 112, 150], [114, 100, 126, 150],
                                                          [128, 100, 140, 150]], np.float32), widths)
    assert kept.size == 1 and boxes.tolist() == [[100, 100, 140, 150]]
    assert merge_new_parts(rows, np.array([[100, 100, 118, 150], [121, 100, 138, 150]], np.float32),
                           np.full(9, 20.0, np.float32))[0].tolist() == [0, 1]  # 18 px is a whole fruit of 20


def test_a_speed_free_limit_and_its_frame_counted_twin_are_not_both_set():
    from pepperq.config import ConfigError

    with pytest.raises(ConfigError, match="replaces min_track_detections"):
        TrackerConfig(min_track_visible_frac=0.1, min_track_detections=5)
    with pytest.raises(ConfigError, match="replaces relink_max_gap_frames"):
        TrackerConfig(relink_max_gap_visible_frac=0.4, relink_max_gap_frames=30)
    # The re-linking reach in frames is derived at the end of a run without tripping the check.
    seq = parallax_sequence(num_frames=80, speed_fruit_widths=0.6, seed=2)
    cfg = dataclasses.replace(SPEED_FREE, motion="detections", relink_max_gap_visible_frac=0.45,
                              relink_max_overlap_visible_frac=0.05)
    assert abs(_count(seq, cfg) - seq.truth_count()) <= 1
