"""The optional per-frame odometry of a capture and its depth frames, read and checked.

A robot that knows where it is (wheel odometry on the heating-pipe rails, as PATHoBot's) can say how far the
camera moved between two frames; with the camera intrinsics and a depth frame, a tracker can predict how far
a fruit at depth Z moves in the image, ``du = -fx * dx / Z`` px (PATHoBot, Smitt et al. 2021). The manifest
points at the file (``"odometry": {"path": "odometry.csv"}``); a capture without it works as before.

``odometry.csv``: a header line, then one line per frame, in frame order::

    frame,timestamp_s,x_m
    0,0.000000,0.003333
    1,0.066667,0.010000

- ``frame``: the frame index, 0, 1, 2, ... with no gap and no repeat: one line per frame of the capture; with
  ``num_frames`` in the manifest, exactly that many lines.
- ``timestamp_s``: when the frame was exposed, in seconds after the manifest's ``start_time``: finite, >= 0,
  strictly increasing. A dropped frame shows as a step of two frame periods (the frame numbers stay
  contiguous: they count the frames recorded, not the camera's clock ticks).
- ``x_m``: the camera's position along the row, in metres, in the row's own coordinate (the one ``row_offset_m``
  is in). The row coordinate increases towards the image's right edge, so a point at depth ``Z`` moves by
  ``du = -fx * (x_j - x_i) / Z`` px from frame i to frame j: with ``direction = "right_to_left"`` the camera
  moves towards +x and ``x_m`` grows over the capture (``left_to_right``: it shrinks). Finite, |x_m| <= 10 000.
  The robot may stop (equal positions) or back up a little; a capture whose net travel contradicts
  ``direction`` is refused (a sign error would turn every prediction around).

Columns other than these three are ignored (named in a warning). Every error is a
:class:`~pepperq.capture.manifest.CaptureError` naming the file, the line and the value.

Depth frames (``"depth": {"pattern": "depth/{index:06d}.png", "scale_m": 0.001}``) are single-channel 16-bit
PNGs of the frame's size; a pixel's depth in metres is its value times ``scale_m``, and 0 means no depth (the
RealSense convention). :func:`read_depth_m` returns metres with NaN where there is none.
"""

from __future__ import annotations

import csv
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pepperq.capture.manifest import MAX_ROW_M, CaptureError, Manifest, load_manifest

__all__ = [
    "ODOMETRY_COLUMNS",
    "Odometry",
    "box_depth_m",
    "depth_path",
    "load_odometry",
    "read_depth_m",
    "read_odometry_csv",
    "write_odometry_csv",
]

log = logging.getLogger(__name__)

ODOMETRY_COLUMNS = ("frame", "timestamp_s", "x_m")
#: Net travel (m) below which a capture is treated as standing still: no direction check.
_STILL_M = 1e-3


@dataclass(frozen=True)
class Odometry:
    """A capture's odometry: row-aligned arrays, one entry per frame index 0..N-1.

    Attributes:
        timestamp_s: (N,) float64 seconds after the manifest's ``start_time``, strictly increasing.
        x_m: (N,) float64 camera position along the row (m); +x is towards the image's right edge.
        path: the file it was read from ("" when built in memory), for messages.
    """

    timestamp_s: np.ndarray
    x_m: np.ndarray
    path: str = ""

    def __post_init__(self) -> None:
        t = np.asarray(self.timestamp_s, np.float64)
        x = np.asarray(self.x_m, np.float64)
        where = self.path or "odometry"
        if t.ndim != 1 or x.shape != t.shape:
            raise CaptureError(f"{where}: timestamp_s and x_m must be (N,) arrays of one length, got {t.shape} "
                               f"and {x.shape}")
        _check_values(t, x, where)
        object.__setattr__(self, "timestamp_s", t)
        object.__setattr__(self, "x_m", x)

    def __len__(self) -> int:
        return int(self.x_m.shape[0])

    def travel_m(self, i: int | np.ndarray, j: int | np.ndarray) -> np.ndarray | float:
        """Camera displacement along the row (m) from frame ``i`` to frame ``j`` (+ = towards the image's right)."""
        return self.x_m[j] - self.x_m[i]

    def image_shift_px(self, i: int, j: int, depth_m: np.ndarray | float, fx: float) -> np.ndarray | float:
        """Predicted horizontal image shift (px) from frame ``i`` to ``j`` of points at ``depth_m`` (m).

        A static point at depth Z moves by ``-fx * dx / Z``: near leaves fast, the fruit slower, the next row
        slowest. Rotation of the camera (shake, yaw) is not in the odometry and adds to the real shift.
        """
        return -fx * self.travel_m(i, j) / np.asarray(depth_m, np.float64)

    def speed_m_s(self) -> np.ndarray:
        """(N,) camera speed along the row (m/s), central differences over the timestamps; 0 for one frame."""
        if len(self) < 2:
            return np.zeros(len(self))
        return np.gradient(self.x_m, self.timestamp_s)


def _check_values(t: np.ndarray, x: np.ndarray, where: str) -> None:
    bad = np.flatnonzero(~np.isfinite(t) | (t < 0))
    if bad.size:
        raise CaptureError(f"{where}: timestamp_s must be finite and >= 0 (seconds after start_time); frame "
                           f"{int(bad[0])} has {float(t[bad[0]])!r}")
    bad = np.flatnonzero(~np.isfinite(x) | (np.abs(x) > MAX_ROW_M))
    if bad.size:
        raise CaptureError(f"{where}: x_m must be finite and within +-{MAX_ROW_M:g} m; frame {int(bad[0])} has "
                           f"{float(x[bad[0]])!r}")
    back = np.flatnonzero(np.diff(t) <= 0)
    if back.size:
        k = int(back[0])
        raise CaptureError(f"{where}: timestamp_s must increase strictly frame to frame; frame {k + 1} has "
                           f"{float(t[k + 1])!r} after {float(t[k])!r} at frame {k}")


def read_odometry_csv(path: str | Path, *, num_frames: int | None = None, direction: str | None = None) -> Odometry:
    """Read and check an ``odometry.csv`` (format in the module docstring).

    Args:
        path: the file.
        num_frames: the capture's frame count, when known: the file must have exactly that many lines.
        direction: the manifest's ``direction``; the net travel must agree with it.

    Raises:
        CaptureError: missing, unreadable, a missing column, a bad value, frames out of order, a count that does
            not match, non-increasing timestamps, travel against ``direction``; the message names the file.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CaptureError(f"{path}: odometry file missing (named by the manifest's odometry.path)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CaptureError(f"{path}: cannot read odometry file: {exc}") from None
    reader = csv.reader(text.splitlines())
    header = [h.strip() for h in next(reader, [])]
    missing = [c for c in ODOMETRY_COLUMNS if c not in header]
    if missing:
        raise CaptureError(f"{path}: odometry is missing column(s) {missing}; the header must name "
                           f"{list(ODOMETRY_COLUMNS)}, got {header}")
    extra = [h for h in header if h not in ODOMETRY_COLUMNS]
    if extra:
        log.warning("%s: ignoring odometry column(s) %s", path, extra)
    col = {c: header.index(c) for c in ODOMETRY_COLUMNS}
    frames, ts, xs = [], [], []
    for line_no, row in enumerate(reader, start=2):
        if not row or all(not v.strip() for v in row):
            continue
        if len(row) != len(header):
            raise CaptureError(f"{path}: line {line_no} has {len(row)} fields, the header {len(header)}")
        frames.append(_number(row[col["frame"]], int, path, line_no, "frame"))
        ts.append(_number(row[col["timestamp_s"]], float, path, line_no, "timestamp_s"))
        xs.append(_number(row[col["x_m"]], float, path, line_no, "x_m"))
    if not frames:
        raise CaptureError(f"{path}: odometry has a header but no frame lines")
    frame = np.asarray(frames, np.int64)
    wrong = np.flatnonzero(frame != np.arange(len(frame)))
    if wrong.size:
        k = int(wrong[0])
        raise CaptureError(f"{path}: frame numbers must run 0, 1, 2, ... one line per frame; line {k + 2} has frame "
                           f"{int(frame[k])}, expected {k}")
    if num_frames is not None and len(frame) != num_frames:
        raise CaptureError(f"{path}: odometry has {len(frame)} frame lines, the manifest's num_frames is {num_frames}")
    odo = Odometry(np.asarray(ts, np.float64), np.asarray(xs, np.float64), str(path))
    if direction is not None:
        _check_direction(odo, direction, path)
    return odo


def _number(text: str, kind: type, path: Path, line_no: int, column: str):
    try:
        value = kind(text.strip())
    except ValueError:
        raise CaptureError(f"{path}: line {line_no}: {column} {text!r} is not {'an integer' if kind is int else 'a number'}"
                           ) from None
    if kind is float and not math.isfinite(value):
        raise CaptureError(f"{path}: line {line_no}: {column} must be finite, got {text!r}")
    return value


def _check_direction(odo: Odometry, direction: str, path: Path) -> None:
    net = float(odo.x_m[-1] - odo.x_m[0])
    want = 1.0 if direction == "right_to_left" else -1.0
    if abs(net) > _STILL_M and net * want < 0:
        raise CaptureError(
            f"{path}: x_m {'decreases' if net < 0 else 'increases'} by {abs(net):.3f} m over the capture, but the "
            f"manifest's direction is {direction!r}: x_m must {'increase' if want > 0 else 'decrease'} (the row "
            "coordinate grows towards the image's right edge); negate x_m if your odometry counts the other way")


def load_odometry(folder: str | Path, manifest: Manifest | None = None) -> Odometry | None:
    """The capture's odometry, or None when its manifest names none (captures without it keep working).

    Args:
        folder: the sub-region folder.
        manifest: its manifest, if already loaded (else read from ``folder``).

    Raises:
        CaptureError: the manifest names an odometry file that is missing or invalid (see
            :func:`read_odometry_csv`).
    """
    manifest = load_manifest(folder) if manifest is None else manifest
    if manifest.odometry_path is None:
        return None
    return read_odometry_csv(Path(folder) / manifest.odometry_path, num_frames=manifest.num_frames,
                             direction=manifest.direction)


def write_odometry_csv(path: str | Path, odometry: Odometry) -> Path:
    """Write ``odometry`` in the documented CSV format (µs and µm resolution)."""
    path = Path(path)
    lines = ["frame,timestamp_s,x_m"]
    lines += [f"{k},{t:.6f},{x:.6f}" for k, (t, x) in enumerate(zip(odometry.timestamp_s, odometry.x_m))]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def depth_path(folder: str | Path, manifest: Manifest, index: int) -> Path | None:
    """The depth PNG of frame ``index``, or None when the capture has no depth frames."""
    if manifest.depth_pattern is None:
        return None
    return Path(folder) / manifest.depth_pattern.format(index=index)


def read_depth_m(folder: str | Path, index: int, manifest: Manifest | None = None) -> np.ndarray | None:
    """Frame ``index``'s depth in metres, (H, W) float32, NaN where the sensor had none (value 0).

    Returns None when the capture has no depth frames.

    Raises:
        CaptureError: the depth file is missing, not a 16-bit single-channel PNG, or not the frame's size;
            the message names the file.
    """
    manifest = load_manifest(folder) if manifest is None else manifest
    path = depth_path(folder, manifest, index)
    if path is None:
        return None
    if not path.is_file():
        raise CaptureError(f"{path}: depth frame {index} missing (manifest depth.pattern {manifest.depth_pattern!r})")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise CaptureError(f"{path}: depth frame cannot be decoded")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise CaptureError(f"{path}: depth frame must be a single-channel 16-bit PNG, got {raw.dtype} with shape "
                           f"{raw.shape}")
    w, h = manifest.frame_size
    if raw.shape != (h, w):
        raise CaptureError(f"{path}: depth frame is {raw.shape[1]}x{raw.shape[0]}, the manifest's frame_size {w}x{h}")
    depth = raw.astype(np.float32) * np.float32(manifest.depth_scale_m)
    depth[raw == 0] = np.nan
    return depth


def box_depth_m(depth_m: np.ndarray, xyxy: np.ndarray, inner: float = 0.5) -> np.ndarray:
    """Median depth (m) inside the central ``inner`` share of each box; NaN where no pixel has depth.

    The centre of a box is mostly the object (its edges hold background or a leaf), and the median ignores
    the leaf that covers less than half of it.

    Args:
        depth_m: (H, W) metres, NaN for no depth.
        xyxy: (N, 4) boxes in px.
        inner: share of the width and height kept around the centre, in (0, 1].

    Returns:
        (N,) float32.
    """
    if not 0 < inner <= 1:
        raise ValueError(f"inner must be in (0, 1], got {inner}")
    boxes = np.asarray(xyxy, np.float64).reshape(-1, 4)
    h, w = depth_m.shape
    out = np.full(len(boxes), np.nan, np.float32)
    centre = (boxes[:, :2] + boxes[:, 2:]) / 2
    half = (boxes[:, 2:] - boxes[:, :2]) * inner / 2
    lo = np.clip(np.floor(centre - half), 0, [w, h]).astype(np.int64)
    hi = np.clip(np.ceil(centre + half), 0, [w, h]).astype(np.int64)
    hi = np.maximum(hi, np.minimum(lo + 1, [w, h]))
    for k, ((x0, y0), (x1, y1)) in enumerate(zip(lo, hi)):
        patch = depth_m[y0:y1, x0:x1]
        if patch.size and np.isfinite(patch).any():
            out[k] = np.nanmedian(patch)
    return out
