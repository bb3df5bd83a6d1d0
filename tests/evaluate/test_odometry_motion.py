"""motion = "odometry" on a capture with odometry.csv, intrinsics and depth frames; captures without them still work."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from pepperq.capture.camera_motion import camera_motions
from pepperq.capture.manifest import CameraIntrinsics, CaptureError, load_manifest, write_manifest
from pepperq.capture.odometry import Odometry, write_odometry_csv
from pepperq.config import TrackerConfig
from pepperq.evaluate.counting import load_sequences, run_tracker
from pepperq.simulate.detections import parallax_sequence, write_synthetic_capture
from pepperq.types import QualityClasses

CFG = TrackerConfig(min_match_iou=0.2, merge_iou=0.3, boundary_containment=0.9, start_zone_frac=0.1,
                    stop_zone_frac=0.15, max_unseen_frames=3, max_unseen_visible_frac=0.15, gate_distance=1.0,
                    absorb_fragments=0.8, min_track_visible_frac=0.15, min_track_detections=1)


def _capture(tmp_path, direction="right_to_left", odometry=True, bad_time=False):
    seq = parallax_sequence(num_frames=40, speed_fruit_widths=1.4, direction=direction, seed=11)
    folder = write_synthetic_capture(tmp_path / "cap", "2026-12-05", "row-01", "sub-01", seq, direction=direction)
    m = load_manifest(folder)
    if odometry:
        t = np.arange(seq.num_frames) / 15.0
        if bad_time:
            t[7] = t[5]
        # The capture's x_m grows towards the image's right edge: the travel for right_to_left.
        x = seq.camera_position_m * (1.0 if direction == "right_to_left" else -1.0)
        write_odometry_csv(folder / "odometry.csv", Odometry(t, x) if not bad_time else _raw(t, x))
        (folder / "depth").mkdir()
        for i in range(seq.num_frames):
            cv2.imwrite(str(folder / "depth" / f"{i:06d}.png"), np.rint(seq.depth(i) * 1000).astype(np.uint16))
        m = dataclasses.replace(m, intrinsics=CameraIntrinsics(seq.focal_px, seq.focal_px, 320.0, 240.0),
                                odometry_path="odometry.csv", depth_pattern="depth/{index:06d}.png")
    write_manifest(folder, m)
    return seq, folder


def _raw(t, x):
    """An Odometry-like holder that skips validation (to write a bad file)."""
    class Raw:
        timestamp_s, x_m = t, x
    return Raw()


@pytest.mark.parametrize("direction", ["right_to_left", "left_to_right"])
def test_odometry_and_depth_reach_the_tracker(tmp_path, direction):
    seq, folder = _capture(tmp_path, direction)
    cams = camera_motions(folder, load_manifest(folder))
    c0, c5 = cams(0), cams(5)
    # Travel along the direction of travel, whatever the direction; depth at a fruit is its own.
    assert c5.position_m - c0.position_m == pytest.approx(seq.camera_position_m[5] - seq.camera_position_m[0], abs=1e-5)
    f = int(np.flatnonzero(seq.fruit_ids[5] >= 0)[0])
    fid = seq.fruit_ids[5][f]
    x1, y1, x2, y2 = seq.true_boxes[5, fid]
    assert np.nanmedian(c5.depth_m[int(y1) + 5:int(y2) - 5, int(x1) + 5:int(x2) - 5]) == pytest.approx(
        seq.fruit_depth_m[fid], abs=0.05)
    q = QualityClasses()
    (s,) = load_sequences(tmp_path / "cap", q, "gt", with_cameras=True, min_visible_fraction=0.0)
    assert s.cameras is not None
    truth = seq.truth_count()
    odo = sum(t.counted for t in run_tracker(s, dataclasses.replace(CFG, motion="odometry"), q))
    plain = sum(t.counted for t in run_tracker(s, CFG, q))
    assert abs(odo - truth) <= 1
    assert abs(plain - truth) >= 3  # 56 px / frame: without motion the boxes do not overlap


def test_capture_without_odometry_still_works_with_auto(tmp_path):
    seq, folder = _capture(tmp_path, odometry=False)
    assert camera_motions(folder, load_manifest(folder)) is None
    q = QualityClasses()
    (s,) = load_sequences(tmp_path / "cap", q, "gt", with_cameras=True, min_visible_fraction=0.0)
    assert s.cameras is None
    auto = sum(t.counted for t in run_tracker(s, dataclasses.replace(CFG, motion="auto"), q))
    assert abs(auto - seq.truth_count()) <= 1  # falls back to the detections' own shift


def test_bad_odometry_is_an_error_naming_the_file(tmp_path):
    _, folder = _capture(tmp_path, bad_time=True)
    with pytest.raises(CaptureError, match="odometry.csv.*timestamp"):
        load_sequences(tmp_path / "cap", QualityClasses(), "gt", with_cameras=True)
    # Not asked for (motion without odometry), the capture loads as before.
    assert len(load_sequences(tmp_path / "cap", QualityClasses(), "gt")) == 1


@pytest.mark.parametrize("direction,span", [("right_to_left", (2.0, 3.5)), ("left_to_right", (-3.5, -2.0))])
def test_the_manifest_gives_the_principal_point_and_the_captures_stretch_of_row(tmp_path, direction, span):
    seq, folder = _capture(tmp_path, direction)
    m = dataclasses.replace(load_manifest(folder), row_offset_m=2.0, length_m=1.5,
                            intrinsics=CameraIntrinsics(seq.focal_px, seq.focal_px, 300.0, 240.0))
    write_manifest(folder, m)
    cam = camera_motions(folder, load_manifest(folder))(3)
    assert cam.principal_x_px == 300.0
    assert cam.capture_span_m == pytest.approx(span)  # in position_m's coordinate, growing along the travel
    write_manifest(folder, dataclasses.replace(m, row_offset_m=None))
    assert camera_motions(folder, load_manifest(folder))(3).capture_span_m is None


def test_row_position_counts_a_capture_with_odometry(tmp_path):
    seq, folder = _capture(tmp_path)
    q = QualityClasses()
    (s,) = load_sequences(tmp_path / "cap", q, "gt", with_cameras=True, min_visible_fraction=0.0)
    cfg = dataclasses.replace(CFG, motion="odometry", count_rule="row_position", stop_zone_frac=0.0)
    tracks = run_tracker(s, cfg, q)
    assert abs(sum(t.counted for t in tracks) - seq.truth_count()) <= 1
    # The odometry, intrinsics and depth PNGs reached the counting rule: every track has its place on the row.
    assert tracks and all(t.row_x_m is not None for t in tracks)
