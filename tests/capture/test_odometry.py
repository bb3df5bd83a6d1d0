"""The optional odometry file, camera intrinsics and depth frames of a capture: round trips and bad input."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pepperq.capture.manifest import CameraIntrinsics, CaptureError, load_manifest, manifest_from_json, write_manifest
from pepperq.capture.odometry import (
    Odometry,
    box_depth_m,
    load_odometry,
    read_depth_m,
    read_odometry_csv,
    write_odometry_csv,
)
from pepperq.capture.sources import open_frames

from .helpers import H, W, make_frames_capture, make_manifest

GOOD = "frame,timestamp_s,x_m\n0,0.0,1.00\n1,0.0667,1.01\n2,0.1333,1.02\n3,0.2667,1.04\n"


def _capture(tmp_path, odometry_text: str | None = GOOD, n: int = 4, **manifest_kw):
    kw = dict(odometry_path="odometry.csv") if odometry_text is not None else {}
    kw.update(manifest_kw)
    make_frames_capture(tmp_path, n=n, **kw)
    if odometry_text is not None:
        (tmp_path / "odometry.csv").write_text(odometry_text)
    return tmp_path


def test_capture_without_odometry_still_works(tmp_path):
    folder = _capture(tmp_path, None)
    m = load_manifest(folder)
    assert m.odometry_path is None and m.intrinsics is None
    assert load_odometry(folder) is None
    assert read_depth_m(folder, 0) is None
    assert [f.index for f in open_frames(folder, m)] == [0, 1, 2, 3]


def test_odometry_round_trip_and_shift(tmp_path):
    intr = CameraIntrinsics(fx=400.0, fy=400.0, cx=16.0, cy=12.0)
    folder = _capture(tmp_path, intrinsics=intr)
    m = load_manifest(folder)
    assert m.intrinsics == intr and m.odometry_path == "odometry.csv"
    odo = load_odometry(folder)
    assert len(odo) == 4
    np.testing.assert_allclose(odo.x_m, [1.0, 1.01, 1.02, 1.04])
    # The capture's frames are unaffected by the odometry file.
    assert [f.index for f in open_frames(folder, m)] == [0, 1, 2, 3]
    # A point 0.4 m away moves left by fx * dx / Z: 400 * 0.04 / 0.4 = 40 px from frame 0 to frame 3.
    assert odo.image_shift_px(0, 3, 0.4, intr.fx) == pytest.approx(-40.0)
    back = write_odometry_csv(tmp_path / "copy.csv", odo)
    again = read_odometry_csv(back, num_frames=4, direction="right_to_left")
    np.testing.assert_allclose(again.x_m, odo.x_m, atol=1e-6)
    np.testing.assert_allclose(again.timestamp_s, odo.timestamp_s, atol=1e-6)
    # The dropped frame (a two-period step between frames 2 and 3) shows in the speed, not in the numbering.
    assert odo.speed_m_s()[1] == pytest.approx(0.02 / 0.1333, rel=1e-3)


BAD = [
    ("missing column", "frame,timestamp_s\n0,0\n1,0.1\n2,0.2\n3,0.3\n", "missing column(s) ['x_m']"),
    ("non-numeric", GOOD.replace("1.01", "abc"), "line 3: x_m 'abc' is not a number"),
    ("nan", GOOD.replace("1.01", "nan"), "line 3: x_m must be finite"),
    ("huge", GOOD.replace("1.01", "1e308"), "x_m must be finite and within"),
    ("negative time", GOOD.replace("0,0.0,", "0,-1.0,"), "timestamp_s must be finite and >= 0"),
    ("time back", GOOD.replace("0.1333", "0.05"), "timestamp_s must increase strictly"),
    ("time repeated", GOOD.replace("0.1333", "0.0667"), "frame 2 has 0.0667 after 0.0667"),
    ("frame gap", GOOD.replace("2,0.1333", "5,0.1333"), "line 4 has frame 5, expected 2"),
    ("frame not int", GOOD.replace("2,0.1333", "2.5,0.1333"), "frame '2.5' is not an integer"),
    ("too few", "frame,timestamp_s,x_m\n0,0.0,1.0\n1,0.1,1.1\n", "has 2 frame lines, the manifest's num_frames is 4"),
    ("too many", GOOD + "4,0.3,1.05\n", "has 5 frame lines, the manifest's num_frames is 4"),
    ("short line", GOOD.replace("1,0.0667,1.01", "1,0.0667"), "line 3 has 2 fields"),
    ("header only", "frame,timestamp_s,x_m\n", "header but no frame lines"),
    ("empty", "", "missing column(s)"),
    ("against direction", GOOD.replace("1.04", "0.90"), "x_m decreases by 0.100 m over the capture"),
]


@pytest.mark.parametrize("text, message", [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_bad_odometry_is_refused_naming_the_file(tmp_path, text, message):
    folder = _capture(tmp_path, text)
    with pytest.raises(CaptureError) as err:
        load_odometry(folder)
    assert str(folder / "odometry.csv") in str(err.value)
    assert message in str(err.value)


def test_missing_odometry_file_is_named(tmp_path):
    folder = _capture(tmp_path)
    (folder / "odometry.csv").unlink()
    with pytest.raises(CaptureError, match="odometry.csv: odometry file missing"):
        load_odometry(folder)


def test_left_to_right_capture_moves_towards_minus_x(tmp_path):
    text = "frame,timestamp_s,x_m\n0,0,2.0\n1,0.1,1.9\n2,0.2,1.9\n3,0.3,1.8\n"
    odo = load_odometry(_capture(tmp_path, text, direction="left_to_right"))
    assert odo.travel_m(0, 3) == pytest.approx(-0.2)


def test_standing_still_passes_direction_check(tmp_path):
    text = "frame,timestamp_s,x_m\n0,0,2.0\n1,0.1,2.0\n2,0.2,2.0\n3,0.3,2.0\n"
    assert load_odometry(_capture(tmp_path, text)).speed_m_s().tolist() == [0.0] * 4


def test_in_memory_odometry_is_validated():
    with pytest.raises(CaptureError, match="must increase strictly"):
        Odometry(np.array([0.0, 0.0]), np.array([1.0, 2.0]))
    with pytest.raises(CaptureError, match="one length"):
        Odometry(np.array([0.0, 0.1]), np.array([1.0]))


@pytest.mark.parametrize(
    "intrinsics, message",
    [
        ({"fx": 400, "fy": 400, "cx": 16}, "missing ['cy']"),
        ({"fx": 400, "fy": 400, "cx": 16, "cy": 12, "k1": 0.1}, "unknown ['k1']"),
        ({"fx": -1, "fy": 400, "cx": 16, "cy": 12}, "intrinsics.fx must be a focal length"),
        ({"fx": float("nan"), "fy": 400, "cx": 16, "cy": 12}, "intrinsics.fx must be a focal length"),
        ({"fx": 400, "fy": 1e308, "cx": 16, "cy": 12}, "intrinsics.fy must be a focal length"),
        ({"fx": 400, "fy": 400, "cx": 99, "cy": 12}, "intrinsics.cx must be inside the frame"),
        ({"fx": 400, "fy": 400, "cx": 16, "cy": "12"}, "'cy' must be"),
    ],
    ids=["missing", "unknown", "negative", "nan", "huge", "outside", "string"],
)
def test_bad_intrinsics_are_refused(intrinsics, message):
    doc = make_manifest().to_json()
    doc["intrinsics"] = intrinsics
    with pytest.raises(CaptureError, match=None) as err:
        manifest_from_json(doc, "cap/manifest.json")
    assert "cap/manifest.json" in str(err.value) and message in str(err.value)


@pytest.mark.parametrize(
    "key, value, message",
    [
        ("odometry", {"path": "../odo.csv"}, "relative path inside"),
        ("odometry", {"file": "odo.csv"}, "odometry has unknown key(s) ['file']"),
        ("depth", {"pattern": "depth/{index:06d}.png", "scale_m": 0}, "depth.scale_m must be"),
        ("depth", {"pattern": "depth/{index:06d}.png", "unit": "mm"}, "depth has unknown key(s) ['unit']"),
    ],
    ids=["odometry-outside", "odometry-key", "depth-scale", "depth-key"],
)
def test_bad_odometry_and_depth_keys_are_refused(key, value, message):
    doc = make_manifest().to_json()
    doc[key] = value
    with pytest.raises(CaptureError) as err:
        manifest_from_json(doc, "cap/manifest.json")
    assert message in str(err.value)


def test_depth_frames_in_metres(tmp_path):
    make_frames_capture(tmp_path, n=2, depth_pattern="depth/{index:06d}.png", depth_scale_m=0.000125)
    (tmp_path / "depth").mkdir()
    raw = np.full((H, W), 3200, np.uint16)  # 0.4 m at 1/8 mm per unit (an SR300)
    raw[:, :4] = 0
    raw[10:13, 10:20] = 2400  # a leaf 0.3 m away covering part of a box
    cv2.imwrite(str(tmp_path / "depth" / "000000.png"), raw)
    depth = read_depth_m(tmp_path, 0)
    assert depth.dtype == np.float32 and depth.shape == (H, W)
    assert np.isnan(depth[:, :4]).all()
    assert depth[0, 8] == pytest.approx(0.4)
    boxes = np.array([[8, 8, 24, 20], [0, 0, 4, 4], [9, 10, 21, 14]], np.float32)
    got = box_depth_m(depth, boxes)
    assert got[0] == pytest.approx(0.4)  # the leaf covers less than half of the box's centre
    assert np.isnan(got[1])  # no depth there
    assert got[2] == pytest.approx(0.3)
    assert box_depth_m(depth, np.zeros((0, 4), np.float32)).shape == (0,)
    with pytest.raises(CaptureError, match="000001.png: depth frame 1 missing"):
        read_depth_m(tmp_path, 1)
    cv2.imwrite(str(tmp_path / "depth" / "000001.png"), np.zeros((H, W), np.uint8))
    with pytest.raises(CaptureError, match="000001.png: depth frame must be a single-channel 16-bit PNG"):
        read_depth_m(tmp_path, 1)
    cv2.imwrite(str(tmp_path / "depth" / "000001.png"), np.zeros((H + 1, W), np.uint16))
    with pytest.raises(CaptureError, match="depth frame is 32x25, the manifest's frame_size 32x24"):
        read_depth_m(tmp_path, 1)


def test_manifest_round_trip_with_new_keys(tmp_path):
    m = make_manifest(num_frames=3, depth_pattern="depth/{index:06d}.png", depth_scale_m=0.000125,
                      intrinsics=CameraIntrinsics(300.0, 301.0, 15.5, 11.5), odometry_path="odometry.csv")
    write_manifest(tmp_path, m)
    assert load_manifest(tmp_path) == m
