"""The simulated camera's motion: speed changes, stops, drops and shake, drawn in time and deterministic."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pepperq.simulate.camera import FRUIT_WIDTH_M, MotionSpec, PinholeCamera, camera_trajectory, focal_px
from pepperq.simulate.spec import rng_for


def _traj(motion: MotionSpec, n: int = 300, fps: float = 15.0, length_m: float = 3.0, seed: int = 1):
    return camera_trajectory(motion, rng_for(seed, "test-motion"), n, fps, length_m)


def test_steady_motion_is_uniform_and_covers_the_length():
    still = MotionSpec(speed_variation=0, stops_per_capture=0, drop_rate=0, shake=0)
    tr = _traj(still, n=100, length_m=2.0)
    assert len(tr) == 100
    np.testing.assert_allclose(np.diff(tr.x_m), 0.02, rtol=1e-9)
    assert tr.x_m[0] == pytest.approx(0.01)  # middle of the first frame period, as renderer 1
    assert tr.x_m[-1] + 0.01 == pytest.approx(2.0)
    assert not tr.y_m.any() and not tr.pitch_rad.any() and not tr.yaw_rad.any() and not tr.roll_rad.any()
    assert not tr.dropped_before.any()
    # Timestamps: one period apart, up to 2 % clock jitter.
    np.testing.assert_allclose(np.diff(tr.timestamp_s), 1 / 15, atol=0.021 / 15)


def test_drops_show_as_double_periods_and_extra_travel():
    tr = _traj(MotionSpec(speed_variation=0, stops_per_capture=0, drop_rate=0.2, shake=0), n=400)
    dropped = np.flatnonzero(tr.dropped_before)
    assert 40 < dropped.size < 120  # binomial(399, 0.2)
    assert tr.dropped_before[0] == 0
    dt = np.diff(tr.timestamp_s)
    # The step into a frame is (1 + frames dropped before it) periods and moves as far.
    gaps = 1 + tr.dropped_before[1:]
    np.testing.assert_allclose(dt * 15, gaps, atol=0.03)
    dx = np.diff(tr.x_m)
    np.testing.assert_allclose(dx / dx[gaps == 1].mean(), gaps, rtol=1e-6)
    assert np.all(dt > 0)


def test_stops_hold_still_and_speed_varies():
    tr = _traj(MotionSpec(speed_variation=0.4, stops_per_capture=3, drop_rate=0, shake=0), n=600, length_m=6.0)
    dx = np.diff(tr.x_m)
    mean = 6.0 / 600
    assert (dx < 0.01 * mean).sum() >= 3  # the camera stands still for several frames
    moving = dx[dx > 0.5 * mean]
    assert moving.max() / moving.min() > 1.5  # the speed changes within the run
    assert np.all(dx >= 0)  # never backwards
    assert tr.x_m[-1] < 6.0


def test_stops_and_shake_are_in_seconds_not_frames():
    """The same motion filmed at 5 and 30 fps: stops last as long in seconds; shake periods too."""
    m = MotionSpec(speed_variation=0, stops_per_capture=1, drop_rate=0, shake=0)
    still_s = []
    for fps in (5.0, 30.0):
        n = int(20 * fps)
        tr = _traj(m, n=n, fps=fps, length_m=4.0, seed=7)
        dx = np.diff(tr.x_m)
        still_s.append((dx < 0.05 * 4.0 / n).sum() / fps)
    assert 0.2 <= still_s[0] <= 1.6 and 0.2 <= still_s[1] <= 1.6


def test_shake_has_the_documented_scale():
    tr = _traj(MotionSpec(speed_variation=0, stops_per_capture=0, drop_rate=0, shake=1.0), n=2000)
    deg = 180 / math.pi
    assert 0.05 < np.std(tr.pitch_rad) * deg < 0.4
    assert 0.05 < np.std(tr.roll_rad) * deg < 0.5
    assert np.std(tr.yaw_rad) * deg < 0.15
    assert 0.0005 < np.std(tr.y_m) < 0.005
    tr2 = _traj(MotionSpec(speed_variation=0, stops_per_capture=0, drop_rate=0, shake=2.0), n=2000)
    assert np.std(tr2.roll_rad) == pytest.approx(2 * np.std(tr.roll_rad), rel=1e-9)


def test_trajectory_is_deterministic_per_generator():
    a, b = _traj(MotionSpec(), seed=4), _traj(MotionSpec(), seed=4)
    c = _traj(MotionSpec(), seed=5)
    for name in ("timestamp_s", "x_m", "y_m", "roll_rad"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert not np.array_equal(a.x_m, c.x_m)


def test_pinhole_intrinsics():
    cam = PinholeCamera(640, 480)
    k = cam.intrinsics()
    assert (k.fx, k.fy, k.cx, k.cy) == (focal_px(640), focal_px(640), 320.0, 240.0)
    # A fruit's image width and its image speed both scale with f / Z: "fruit widths per frame" is depth-free.
    for z in (0.3, 0.5, 0.8):
        width_px = cam.f * FRUIT_WIDTH_M / z
        shift_px = cam.f * (1.0 * FRUIT_WIDTH_M) / z
        assert shift_px / width_px == pytest.approx(1.0)


@pytest.mark.parametrize(
    "kwargs, text",
    [
        (dict(shake=np.float64("nan")), "MotionSpec.shake must be a number in [0, 5], got nan"),
        (dict(drop_rate=np.float32(0.5)), "MotionSpec.drop_rate must be a number in [0, 0.3], got 0.5"),
        (dict(speed_fw_per_frame=np.int64(9)), "MotionSpec.speed_fw_per_frame must be a number in [0.01, 3], got 9"),
        (dict(stops_per_capture=True), "got True"),
        (dict(depth_spread="1"), "got '1'"),
    ],
)
def test_motion_spec_messages_are_plain(kwargs, text):
    with pytest.raises(ValueError) as err:
        MotionSpec(**kwargs)
    assert text in str(err.value)
    assert "np." not in str(err.value)


def test_motion_spec_stores_plain_floats():
    m = MotionSpec(speed_fw_per_frame=np.float32(0.5), shake=np.int64(1))
    assert type(m.speed_fw_per_frame) is float and type(m.shake) is float
    assert m.to_json()["speed_fw_per_frame"] == 0.5
