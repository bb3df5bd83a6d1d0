"""count_rule = "row_position": tracks placed on the row with odometry + depth, counted by where they are."""

from __future__ import annotations

import dataclasses
import datetime as dt

import numpy as np
import pytest

from pepperq.config import TrackerConfig
from pepperq.simulate.detections import parallax_sequence
from pepperq.track import PaperTracker
from pepperq.track.count_rule import mark_centre_line_crossings
from pepperq.track.row_position import RowPositions, join_same_place, mark_row_positions
from pepperq.track.registry import make_tracker
from pepperq.track.sequence import track_sequence
from pepperq.track.tracks import Track
from pepperq.types import CameraMotion

W, H, F, C0 = 640, 480, 500.0, 320.0


def _cameras(positions, depth_m=0.5, span=None, leaf_frame=None):
    """One CameraMotion per frame: a flat depth frame (a leaf at 0.3 m over the whole frame ``leaf_frame``)."""
    out = []
    for i, p in enumerate(positions):
        d = np.full((H, W), depth_m if i != leaf_frame else 0.3, np.float32)
        out.append(CameraMotion(float(p), F, d, C0, span))
    return out


def _image_x(x_m, p_m, depth_m=0.5, sign=1.0):
    """Where a fruit at x_m along the row images when the camera is at p_m (pinhole, no shake)."""
    return C0 + sign * (x_m - p_m) * F / depth_m


def _track(track_id, frames, cx, w=40.0):
    frames = np.asarray(frames, np.int64)
    cx = np.asarray(cx, np.float64)
    xyxy = np.column_stack([cx - w / 2, np.full(cx.size, 200.0), cx + w / 2, np.full(cx.size, 240.0)]).astype(np.float32)
    n = frames.size
    return Track(track_id, int(frames[0]), int(frames[-1]), frames, xyxy, np.ones(n, bool), np.ones(n, np.float32),
                 np.tile(np.float32([1, 0, 0]), (n, 1)), 0, np.array([n, 0, 0]))


def _positions(cameras, direction="right_to_left"):
    rp = RowPositions(direction, W)
    for i, c in enumerate(cameras):
        rp.add(i, c)
    return rp


def test_place_recovers_the_fruit_position_from_any_part_of_the_frame():
    p = 0.05 * np.arange(20)
    rp = _positions(_cameras(p, leaf_frame=5))  # one frame's depth is a leaf in front: the median ignores it
    for frames in (range(3, 13), range(12, 15), [2]):  # the whole pass, the left edge only, one frame
        frames = list(frames)
        t = _track(1, frames, [_image_x(0.4, p[f]) for f in frames])
        pos, depth = rp.place(t)
        assert pos == pytest.approx(0.4, abs=1e-3)
        assert depth == pytest.approx(0.5, abs=1e-3)
    # left_to_right: the image's left side is ahead of the camera.
    rp = _positions(_cameras(p), "left_to_right")
    t = _track(1, [4, 5, 6], [_image_x(0.4, p[f], sign=-1.0) for f in (4, 5, 6)])
    assert rp.place(t)[0] == pytest.approx(0.4, abs=1e-3)


def test_span_is_the_captures_own_when_given_else_the_travel_with_half_frame_margins():
    p = 1.0 + 0.05 * np.arange(20)
    assert _positions(_cameras(p)).span_m(20) == pytest.approx((0.975, 1.975))
    # Frames 18-19 without odometry: extrapolated at the last frames' speed.
    rp = RowPositions("right_to_left", W)
    for i, c in enumerate(_cameras(p[:18])):
        rp.add(i, c)
    rp.add(18, None)
    assert rp.span_m(20) == pytest.approx((0.975, 1.975))
    assert _positions(_cameras(p, span=(1.0, 2.0))).span_m(20) == (1.0, 2.0)
    assert _positions(_cameras(p[:1])).span_m(20) is None  # one frame: no travel to speak of


def test_a_fast_near_fruit_seen_twice_is_counted_where_the_centre_line_guesses_wrong():
    """Far fruit (0.6 m) set the run's velocity; a near fruit (0.3 m) seen in two frames at the right
    edge crosses the centre later in the run at twice their image speed. The centre line extrapolates it
    at the far speed (not reaching the line: not counted); its place on the row says it is inside."""
    p = 0.02 * np.arange(12)  # span [-0.01, 0.23)
    depth = np.full((H, W), 0.6, np.float32)
    depth[:, 540:] = 0.3  # the near fruit's column at frames 0-1
    cams = [CameraMotion(float(q), F, depth, C0) for q in p]
    far = [_track(k + 1, range(12), [_image_x(x, q, 0.6) for q in p]) for k, x in enumerate((0.1, 0.15, 0.2))]
    near = _track(9, [0, 1], [_image_x(0.17, q, 0.3) for q in p[:2]])  # at 0.17 m: crosses the centre at frame 8.5
    assert 540 < near.xyxy[:, 0].min()
    tracks = mark_centre_line_crossings(far + [near], 12, W / 2)
    assert not tracks[-1].counted  # the centre-line rule's guess
    rp = _positions(cams)
    marked = mark_row_positions(tracks, rp, 12)
    assert [t.counted for t in marked] == [True, True, True, True]
    assert rp.place(near)[0] == pytest.approx(0.17, abs=1e-3)
    assert marked[-1].row_x_m == pytest.approx(0.17, abs=1e-3)
    # Just past the span's end (0.23 m): not counted.
    outside = _track(10, [10, 11], [_image_x(0.235, q, 0.6) for q in p[10:]])
    assert not mark_row_positions([outside], rp, 12)[0].counted


def test_tracks_without_depth_and_runs_without_odometry_keep_the_centre_line_flag():
    p = 0.05 * np.arange(20)
    t = _track(1, [3, 4, 5], [_image_x(2.0, q) for q in p[3:6]])  # far outside the run, counted=True
    no_depth = _positions([CameraMotion(float(q), F, None, C0) for q in p])
    assert mark_row_positions([t], no_depth, 20)[0].counted
    assert mark_row_positions([t], RowPositions("right_to_left", W), 20)[0].counted
    assert not mark_row_positions([t], _positions(_cameras(p)), 20)[0].counted


def test_frames_in_view_follow_the_robot_through_a_stop():
    p = np.concatenate([0.05 * np.arange(10), np.full(10, 0.45), 0.45 + 0.05 * np.arange(1, 11)])
    rp = _positions(_cameras(p))
    t = _track(1, [10, 11], [_image_x(0.5, p[10])] * 2)
    x = _image_x(0.5, p)
    expected = np.count_nonzero((x >= 64) & (x < 576))
    assert rp.frames_in_view([t], (64, 576))[0] == expected
    assert expected >= 15  # the ten stopped frames and the pass either side
    assert np.isnan(_positions([CameraMotion(0.0, F, None, C0)] * 3).frames_in_view([t], (0, W))[0])


SPEED_FREE = TrackerConfig(min_match_iou=0.2, merge_iou=0.3, boundary_containment=0.9, start_zone_frac=0.1,
                           stop_zone_frac=0.0, max_unseen_frames=3, max_unseen_visible_frac=0.15,
                           gate_distance=1.0, absorb_fragments=0.8, min_track_visible_frac=0.15,
                           min_track_detections=1, motion="odometry")


def _count(seq, cfg, tracker="paper"):
    t = make_tracker(tracker, cfg, seq.frame_size, seq.direction, 3, frame_rate_hz=seq.frame_rate_hz)
    frames = [(i, d, None, seq.camera(i)) for i, d in enumerate(seq.detections)]
    tracks = track_sequence(frames, t, 3, num_frames=seq.num_frames)
    if cfg.count_rule == "row_position":
        assert all(tr.row_x_m is not None for tr in tracks)  # every track was placed, none fell back
    return sum(tr.counted for tr in tracks)


@pytest.mark.parametrize("speed", [0.3, 1.4])
def test_row_position_counts_parallax_rows_at_two_speeds(speed):
    seq = parallax_sequence(num_frames=int(2400 / (40 * speed)), speed_fruit_widths=speed, fragment_prob=0.1,
                            speed_period_s=8.0, seed=5)
    truth = seq.truth_count()
    assert abs(_count(seq, dataclasses.replace(SPEED_FREE, count_rule="row_position")) - truth) <= 1


def test_the_baselines_count_by_row_position_too():
    seq = parallax_sequence(num_frames=80, speed_fruit_widths=0.5, seed=6)
    cfg = dataclasses.replace(SPEED_FREE, count_rule="row_position")
    t = make_tracker("bytetrack", cfg, seq.frame_size, seq.direction, 3, frame_rate_hz=seq.frame_rate_hz)
    tracks = track_sequence([(i, d, None, seq.camera(i)) for i, d in enumerate(seq.detections)], t, 3,
                            num_frames=seq.num_frames)
    rp = RowPositions(seq.direction, seq.frame_size[0])
    for i in range(seq.num_frames):
        rp.add(i, seq.camera(i))
    by_hand = mark_row_positions(mark_centre_line_crossings(tracks, seq.num_frames, seq.frame_size[0] / 2), rp,
                                 seq.num_frames)
    assert [x.counted for x in tracks] == [x.counted for x in by_hand]
    assert tracks and all(x.row_x_m is not None for x in tracks)  # placed by the baseline's own finish()
    assert (rp.frames_in_view(tracks, (0, seq.frame_size[0])) > 0).any()


def test_the_paper_tracker_without_cameras_counts_as_the_centre_line():
    seq = parallax_sequence(num_frames=120, speed_fruit_widths=0.3, seed=7)
    cfg = dataclasses.replace(SPEED_FREE, motion="detections")
    runs = []
    for rule in ("centre_line", "row_position"):
        t = PaperTracker(dataclasses.replace(cfg, count_rule=rule), seq.frame_size, seq.direction)
        runs.append([x.counted for x in track_sequence([(i, d, None) for i, d in enumerate(seq.detections)], t, 3,
                                                       num_frames=seq.num_frames)])
    assert runs[0] == runs[1]


def test_the_track_store_gets_the_place_on_the_row():
    """tracks.position_m is the row-position rule's place (odometry x_m), else the frame-count estimate."""
    from pepperq.capture.manifest import Manifest
    from pepperq.pipeline import tracks_table
    from pepperq.types import QualityClasses

    p = 0.05 * np.arange(20)
    rp = _positions(_cameras(p), "left_to_right")
    t = _track(1, [4, 5, 6], [_image_x(0.4, p[f], sign=-1.0) for f in (4, 5, 6)])
    (placed,) = mark_row_positions([t], rp, 20)
    assert placed.row_x_m == pytest.approx(-0.4, abs=1e-3)  # x_m grows towards the image's right edge
    m = Manifest(frame_rate_hz=10.0, frame_size=(W, H), direction="left_to_right", start_time=dt.datetime(2026, 12, 1),
                 source_kind="frames", source_path="{index:06d}.jpg", num_frames=20, row_offset_m=0.0, length_m=1.0)
    table = tracks_table([placed, t], QualityClasses(), "run", m, 20).to_pylist()
    assert table[0]["position_m"] == pytest.approx(-0.4, abs=1e-3)
    assert table[1]["position_m"] == pytest.approx(6 * 1.0 / 20)  # frame 6 is the nearest the centre


def test_tracks_lost_behind_a_leaf_at_one_place_are_one_fruit():
    """A fruit the tracker lost for a while (two tracks of one pass, one place, height and depth) is one
    track; a fruit above it, one a fruit width along and one behind it (another depth) stay their own."""
    p = 0.02 * np.arange(30)
    near, far = np.full((H, W), 0.5, np.float32), np.full((H, W), 0.65, np.float32)
    rp = _positions([CameraMotion(float(q), F, far if 14 <= i < 18 else near, C0) for i, q in enumerate(p)])

    def at(track_id, x, frames, y=200.0, z=0.5):
        t = _track(track_id, frames, [_image_x(x, p[f], z) for f in frames])
        return dataclasses.replace(t, xyxy=t.xyxy + np.float32([0, y - 220.0, 0, y - 220.0]))

    a, b = at(1, 0.3, range(8, 12)), at(2, 0.302, range(20, 24))  # lost for frames 12-19
    above = at(3, 0.3, range(24, 28), y=100.0)
    along = at(4, 0.3 + 0.04, range(24, 28))  # a fruit width (40 px at 0.5 m = 0.04 m) along
    behind = at(5, 0.3, range(14, 18), z=0.65)  # between a and b, at a's place and height, further back
    tracks = [a, b, above, along, behind]
    assert rp.place(behind) == pytest.approx((0.3, 0.65), abs=1e-3)
    out = join_same_place(tracks, rp, 0.25)
    assert [t.track_id for t in out] == [1, 3, 4, 5]
    assert out[0].frames.tolist() == list(range(8, 24)) and out[0].num_detections == 8
    assert not out[0].detected[4:12].any()  # the frames it was lost
    (first,) = mark_row_positions(out[:1], rp, 30)
    assert first.row_x_m == pytest.approx(0.301, abs=2e-3)
    assert len(join_same_place(tracks, rp, 0.0)) == 5


def test_a_stop_does_not_drop_the_fruit_passed_at_speed():
    """The robot passes 8 fruit at 150 px a frame (each in view 4 frames), then stands for 30 frames in front
    of 10 more. Tracks of >= 3 detections are then mostly the standing ones, so a run speed measured from the
    tracks reads ~0 and the speed-free confirmation would ask for dozens of detections; counted by place,
    each fruit's frames in view come from the odometry and every fruit inside the stretch counts."""
    from pepperq.types import Detections

    steps = np.concatenate([np.full(12, 0.15), np.zeros(30)])
    p = np.concatenate([[0.0], np.cumsum(steps)])  # 43 frames, camera from 0 to 1.8 m
    fruit = np.concatenate([0.15 + 0.15 * np.arange(8), 1.55 + 0.06 * np.arange(10)])  # along the row, m; at 0.5 m
    y = np.where(np.arange(fruit.size) % 2 == 0, 150.0, 330.0)
    depth = np.full((H, W), 0.5, np.float32)
    frames = []
    for i, q in enumerate(p):
        cx = _image_x(fruit, q)
        seen = (cx > 20) & (cx < W - 20)
        boxes = np.column_stack([cx - 20, y - 20, cx + 20, y + 20])[seen]
        dets = Detections(boxes, np.ones(len(boxes)), np.tile(np.float32([0, 0, 1]), (len(boxes), 1)))
        frames.append((i, dets, None, CameraMotion(float(q), F, depth, C0, (0.0, 2.0))))
    inside = fruit[fruit < 2.0]  # the capture's stretch is [0, 2) m
    cfg = dataclasses.replace(SPEED_FREE, count_rule="row_position", start_zone_frac=0.0)
    t = PaperTracker(cfg, frame_size=(W, H))
    tracks = track_sequence(frames, t, 3, num_frames=len(frames))
    assert sorted(round(x.row_x_m, 2) for x in tracks if x.counted) == sorted(np.round(inside, 2).tolist())
