"""The simulated camera and its motion along the row: a pinhole model, speed changes, stops, drops and shake.

Renderer 2 (:mod:`pepperq.simulate.depth_scene`) projects every leaf, stem and fruit through
:class:`PinholeCamera` from its own position ``(X, Y, Z)`` (m: along the row, down, away from the camera)::

    u = cx + fx * (X - x_cam) / Z + fx * yaw        v = cy + fy * (Y - y_cam) / Z + fy * pitch

then rolls the image by ``roll`` about the principal point (small angles). A point at depth Z therefore moves
by ``-fx * dx / Z`` px when the camera moves by dx along the row: near leaves fast, fruit slower, the next
row slowest (parallax); the rotations move every depth alike (shake the odometry does not see).

:func:`camera_trajectory` draws one capture's motion from its own generator (deterministic per seed, row,
night and sub-region): a smooth speed that varies around the mean, stops (the speed ramps down to zero,
holds, ramps up), dropped frames (the next frame is a period later, so time and travel jump; frame numbers
stay contiguous), a vertical bob of the platform, and pitch / yaw / roll jitter. Travel is scaled so each
capture covers exactly its sub-region (``frames * spec.step_m``): the nominal speed is the mean over the
capture's time, and a run with stops moves faster between them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pepperq.capture.manifest import CameraIntrinsics

__all__ = [
    "FRUIT_WIDTH_M",
    "CameraTrajectory",
    "MotionSpec",
    "PinholeCamera",
    "camera_trajectory",
    "focal_px",
]

#: Horizontal focal length as a share of the image width: a RealSense colour camera's ~68 degree field.
FOCAL_FRAC = 0.74
#: The unit of ``MotionSpec.speed_fw_per_frame``: the mean body width of a mature fruit (uniform 0.065-0.092 m,
#: grown to ~98 %). A fruit's image width and its image shift both scale with f / Z, so "fruit widths per
#: frame" is the same at every depth.
FRUIT_WIDTH_M = 0.077
#: Shake at ``MotionSpec.shake = 1``: (smooth amplitude, per-frame jitter std) of the platform's vertical bob
#: (m) and of the pitch, yaw and roll (degrees).
SHAKE_BOB_M = (0.003, 0.0005)
SHAKE_PITCH_DEG = (0.25, 0.08)
SHAKE_YAW_DEG = (0.08, 0.04)
SHAKE_ROLL_DEG = (0.3, 0.08)
#: Seconds over which a stop ramps the speed down (and up again), and a stop's length range in seconds. The
#: motion is drawn in time, not in frames, so the same robot filmed at 5 or 30 fps stops and shakes alike.
STOP_RAMP_S = 0.3
STOP_S = (0.3, 1.0)
#: Periods (s) of the smooth speed changes, of the platform's bob and of the rotations.
SPEED_PERIOD_S = (2.7, 10.7)
BOB_PERIOD_S = (1.3, 4.0)
ROTATION_PERIOD_S = (1.0, 3.3)


def focal_px(width_px: int) -> float:
    """The simulated camera's focal length (px) for an image ``width_px`` wide (fx = fy, square pixels)."""
    return FOCAL_FRAC * width_px


def _plain(value: object) -> str:
    """A value as a user reads it: numpy scalars as plain numbers (``nan``, not ``np.float64(nan)``)."""
    if isinstance(value, (np.generic,)):
        value = value.item()
    return repr(value)


#: (attribute, low, high, None allowed) of each MotionSpec number.
_MOTION_RANGES = (
    ("speed_fw_per_frame", 0.01, 3.0, True),
    ("speed_variation", 0.0, 0.8, False),
    ("stops_per_capture", 0.0, 5.0, False),
    ("drop_rate", 0.0, 0.3, False),
    ("shake", 0.0, 5.0, False),
    ("depth_spread", 0.0, 2.0, False),
    ("exposure_ms", 0.01, 1000.0, True),
)


@dataclass(frozen=True)
class MotionSpec:
    """How the camera moves in renderer 2 (a :class:`~pepperq.simulate.spec.FarmSpec` with ``motion`` set).

    Attributes:
        speed_fw_per_frame: mean speed in fruit widths per frame (:data:`FRUIT_WIDTH_M`); sets the farm's
            ``speed_m_s`` (= this * FRUIT_WIDTH_M * frame_rate_hz). None keeps ``speed_m_s``.
        speed_variation: relative amplitude of the smooth speed changes within a run (0 = steady).
        stops_per_capture: expected number of stops per sub-region capture (Poisson), each 0.3-1 s.
        drop_rate: share of frames the camera drops (the next frame comes a period later).
        shake: scale of the camera shake (0 = none, 1 = a 3 mm bob, 0.25 / 0.08 / 0.3 degree pitch / yaw / roll).
        depth_spread: scale of each object's own distance about the middle of its layer's range (0 = one depth per
            layer; see :data:`pepperq.simulate.depth_scene.DEPTH_RANGES`).
        exposure_ms: exposure time, for motion blur; None = a share (0.15-0.45, per night) of the frame period,
            as renderer 1.
    """

    speed_fw_per_frame: float | None = None
    speed_variation: float = 0.25
    stops_per_capture: float = 0.5
    drop_rate: float = 0.01
    shake: float = 1.0
    depth_spread: float = 1.0
    exposure_ms: float | None = None

    def __post_init__(self) -> None:
        for key, lo, hi, allow_none in _MOTION_RANGES:
            v = getattr(self, key)
            if v is None and allow_none:
                continue
            number = isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))
            if not (number and math.isfinite(float(v)) and lo <= float(v) <= hi):
                raise ValueError(f"MotionSpec.{key} must be a number in [{lo:g}, {hi:g}], got {_plain(v)}")
            object.__setattr__(self, key, float(v))  # plain floats: no numpy scalars in the manifest or messages

    def to_json(self) -> dict:
        return dict(self.__dict__)


@dataclass(frozen=True)
class PinholeCamera:
    """Square-pixel pinhole camera of an image ``width`` x ``height`` px, principal point at the centre;
    ``zoom`` multiplies the focal length (a narrower lens, or the whole row closer: ``FarmSpec.camera_zoom``)."""

    width: int
    height: int
    zoom: float = 1.0

    @property
    def f(self) -> float:
        return focal_px(self.width) * self.zoom

    @property
    def cx(self) -> float:
        return self.width / 2.0

    @property
    def cy(self) -> float:
        return self.height / 2.0

    def intrinsics(self) -> CameraIntrinsics:
        return CameraIntrinsics(fx=self.f, fy=self.f, cx=self.cx, cy=self.cy)


@dataclass(frozen=True)
class CameraTrajectory:
    """One capture's camera motion, arrays of length N (one per recorded frame).

    Attributes:
        timestamp_s: exposure time after the capture's start (s), strictly increasing; a dropped frame shows as
            a step of two frame periods.
        x_m: position along the row (m); +x is towards the image's right edge.
        y_m: vertical offset of the camera (m, + down): the platform's bob.
        pitch_rad, yaw_rad, roll_rad: camera rotation (small angles): pitch shifts the image down, yaw right,
            roll turns it clockwise about the principal point, each by the same amount at every depth.
        speed_m_s: the camera's speed along the row at each frame (for motion blur).
        dropped_before: frames the camera dropped just before this one (0 or more).
    """

    timestamp_s: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    pitch_rad: np.ndarray
    yaw_rad: np.ndarray
    roll_rad: np.ndarray
    speed_m_s: np.ndarray
    dropped_before: np.ndarray

    def __len__(self) -> int:
        return int(self.x_m.shape[0])


def _smooth(rng: np.random.Generator, n: int, periods: tuple[float, float]) -> np.ndarray:
    """A smooth zero-mean signal of amplitude ~1 over n samples: two sines with random periods (in samples)."""
    t = np.arange(n, dtype=np.float64)
    p1, p2 = rng.uniform(*periods), rng.uniform(*periods) * 0.45
    s = 0.8 * np.sin(2 * np.pi * t / p1 + rng.uniform(0, 2 * np.pi))
    s += 0.6 * np.sin(2 * np.pi * t / p2 + rng.uniform(0, 2 * np.pi))
    return s


def _stop_envelope(rng: np.random.Generator, n_slots: int, expected_stops: float, fps: float) -> np.ndarray:
    """(n_slots,) speed factor in [0, 1]: 0 while stopped, cosine ramps of STOP_RAMP_S either side."""
    env = np.ones(n_slots)
    k = int(rng.poisson(expected_stops)) if expected_stops > 0 else 0
    t = np.arange(n_slots, dtype=np.float64)
    ramp = max(STOP_RAMP_S * fps, 1.0)
    for _ in range(k):
        length = max(1.0, rng.uniform(*STOP_S) * fps)
        start = float(rng.uniform(0.1, 0.9) * n_slots)
        end = start + length
        down = np.clip((start - t) / ramp, 0, 1)  # 1 before the ramp, 0 from start on
        up = np.clip((t - end) / ramp, 0, 1)
        factor = np.maximum(0.5 - 0.5 * np.cos(np.pi * down), 0.5 - 0.5 * np.cos(np.pi * up))
        env = np.minimum(env, factor)
    return env


def camera_trajectory(
    motion: MotionSpec, rng: np.random.Generator, n_frames: int, frame_rate_hz: float, length_m: float
) -> CameraTrajectory:
    """Draw one capture's motion (see the module docstring).

    Args:
        motion: the motion settings.
        rng: the capture's own generator.
        n_frames: frames recorded.
        frame_rate_hz: the camera's frame rate.
        length_m: the travel the capture covers (its sub-region's length).

    Returns:
        The trajectory, with ``x_m`` relative to the capture's start (0 .. length_m); the caller adds the
        sub-region's offset and the direction.
    """
    n = int(n_frames)
    drops = np.zeros(n, np.int64)
    if motion.drop_rate > 0 and n > 1:
        # A drop is one missed frame, rarely two; never before the first frame.
        drops[1:] = rng.binomial(1, motion.drop_rate, n - 1) * (1 + (rng.random(n - 1) < 0.2))
    slot = np.arange(n) + np.cumsum(drops)
    n_slots = int(slot[-1]) + 1 if n else 0
    fps = float(frame_rate_hz)

    def in_slots(periods_s: tuple[float, float]) -> tuple[float, float]:
        return periods_s[0] * fps, periods_s[1] * fps

    speed = 1.0 + motion.speed_variation * _smooth(rng, n_slots, in_slots(SPEED_PERIOD_S))
    speed = np.maximum(speed, 0.15) * _stop_envelope(rng, n_slots, motion.stops_per_capture, fps)
    if not speed.sum() > 0:
        speed = np.ones(n_slots)
    step = speed * (length_m / speed.sum())  # travel in each frame period; the capture covers length_m
    centre = np.cumsum(step) - step / 2  # position at the middle of each period, as renderer 1's (i + 0.5) * step
    period = 1.0 / frame_rate_hz
    # Timestamps jitter by up to 2 % of a period (the camera's clock), always increasing.
    t = slot * period + rng.uniform(0, 0.02 * period, n)
    s = motion.shake
    deg = math.pi / 180
    bob = _smooth(rng, n_slots, in_slots(BOB_PERIOD_S))[slot]
    bob = s * (SHAKE_BOB_M[0] * bob + SHAKE_BOB_M[1] * rng.standard_normal(n))
    rot = []
    for amp, jitter in (SHAKE_PITCH_DEG, SHAKE_YAW_DEG, SHAKE_ROLL_DEG):
        smooth = _smooth(rng, n_slots, in_slots(ROTATION_PERIOD_S))[slot]
        rot.append(s * deg * (amp * smooth + jitter * rng.standard_normal(n)))
    return CameraTrajectory(
        timestamp_s=t,
        x_m=centre[slot],
        y_m=bob,
        pitch_rad=rot[0],
        yaw_rad=rot[1],
        roll_rad=rot[2],
        speed_m_s=step[slot] / period,
        dropped_before=drops,
    )
