"""The counting rule: which tracks count as a fruit of a run (the centre line) and the count by quality.

Sub-regions of a row are contiguous captures, so a fruit seen at the end of one and the start of the
next would be counted twice by the paper's "every track" rule; the centre-line rule counts a track only
when its centre crosses the image's vertical centre line during the run (``TrackerConfig.count_rule``).

With odometry, intrinsics and depth (``count_rule = "row_position"``) a track counts when its *position
along the row* lies inside the stretch the camera's centre travelled during the run. That position is the
camera's plus the track's offset from the principal point scaled by its depth, ``p + s (c_x - c_0) Z / f``,
so it is known from a single detection anywhere in the frame: a fruit seen only near an image edge (a fast
robot, a leaf in front of it while it passed the centre) is placed as well as one seen crossing the line,
and nothing is extrapolated at a velocity measured over two or three frames.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numpy as np

from pepperq.track.motion import depth_at_boxes
from pepperq.track.tracks import Track
from pepperq.types import CameraMotion, Direction, QualityClasses

__all__ = ["RowPositions", "count_by_quality", "mark_centre_line_crossings", "mark_row_positions",
           "track_velocities_x"]


def _detected_centres(tracks: Sequence[Track]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """All tracks' detected frames and centre x stacked: (frames, cx, segment starts, segment ends)."""
    frames = [t.frames[t.detected] for t in tracks]
    lengths = np.array([f.size for f in frames], np.int64)
    ends = np.cumsum(lengths)
    starts = ends - lengths
    if not tracks:
        return np.zeros(0, np.int64), np.zeros(0), starts, ends
    boxes = np.concatenate([t.xyxy[t.detected] for t in tracks])
    return np.concatenate(frames), 0.5 * (boxes[:, 0] + boxes[:, 2]).astype(np.float64), starts, ends


def _velocities_x(frames: np.ndarray, cx: np.ndarray, starts: np.ndarray, ends: np.ndarray,
                  min_detections: int = 3) -> np.ndarray:
    """:func:`track_velocities_x` on detected rows grouped by track (segments ``starts:ends``)."""
    span = (frames[ends - 1] - frames[starts]).astype(np.float64)
    ok = ((ends - starts) >= min_detections) & (span > 0)
    v = np.divide(cx[ends - 1] - cx[starts], span, out=np.zeros(starts.size), where=ok)
    v[~ok] = np.median(v[ok]) if ok.any() else 0.0
    return v


def _crosses_line(frames: np.ndarray, cx: np.ndarray, starts: np.ndarray, ends: np.ndarray, num_frames: int,
                  line_x: float) -> np.ndarray:
    """:func:`mark_centre_line_crossings` on detected rows grouped by track: (T,) bool counted."""
    vel = _velocities_x(frames, cx, starts, ends)
    seg = np.repeat(np.arange(starts.size), ends - starts)
    dist = np.abs(cx - line_x)
    order = np.lexsort((dist, seg))  # by track, nearest detection first
    nearest = order[starts]
    moving = np.abs(vel) >= 1e-6
    crossing = frames[nearest] + np.divide(line_x - cx[nearest], vel, out=np.zeros_like(vel), where=moving)
    # The centre is at the line at `crossing`; it crossed during the run if that lies in
    # [0, num_frames - 1] (+/- half a frame for sampling). Static tracks: do their centres span it?
    spans = (np.minimum.reduceat(cx, starts) <= line_x) & (np.maximum.reduceat(cx, starts) >= line_x)
    return np.where(moving, (crossing >= -0.5) & (crossing < num_frames - 0.5), spans)


def track_velocities_x(tracks: Sequence[Track], min_detections: int = 3) -> np.ndarray:
    """(T,) px/frame horizontal centre velocity per track: its own (first to last detection) when it
    has ``min_detections`` detections, else the median of those that have (the scene moves as one),
    else 0."""
    if not tracks:
        return np.zeros(0)
    return _velocities_x(*_detected_centres(tracks), min_detections=min_detections)


def mark_centre_line_crossings(tracks: Sequence[Track], num_frames: int, line_x: float) -> list[Track]:
    """Set ``counted`` on each track: does its box centre cross ``x = line_x`` in frames [0, num_frames)?

    The crossing frame is extrapolated from the detection nearest the line at the track's velocity
    (:func:`track_velocities_x`), so a fruit hidden by a leaf as it passes the line still counts,
    and one already past the line at frame 0 (counted in the previous sub-region) or not yet at it
    in the last frame (the next sub-region's) does not. A track with no horizontal motion counts
    when its detected centres span the line.

    Args:
        tracks: the run's tracks.
        num_frames: frames processed in the run.
        line_x: the counting line, px.

    Returns:
        the tracks with ``counted`` set.
    """
    if not tracks:
        return []
    counted = _crosses_line(*_detected_centres(tracks), num_frames, line_x)
    return [t if bool(c) == t.counted else dataclasses.replace(t, counted=bool(c)) for t, c in zip(tracks, counted)]


class RowPositions:
    """A run's camera positions along the row, focal lengths, principal points and (subsampled) depth
    frames, frame by frame: what :func:`mark_row_positions` needs to place each track on the row.

    Args:
        direction: the manifest's direction (which image side is ahead of the camera).
        frame_width: px; the principal point when a frame's :class:`CameraMotion` does not give one.
        depth_step: keep every ``depth_step``-th depth pixel in each direction (4: a 640 x 480 depth
            frame is 38 kB as float16; the box depth is a median over a 5 x 5 grid inside the box, which a
            fruit box of 10 px or more still covers).
    """

    def __init__(self, direction: Direction, frame_width: int, depth_step: int = 4) -> None:
        self.sign = 1.0 if direction == "right_to_left" else -1.0
        self.frame_width = int(frame_width)
        self.depth_step = int(depth_step)
        self._frame: list[int] = []
        self._camera: list[tuple[float, float, float]] = []  # position_m, focal_px, principal x px
        self._depth: dict[int, np.ndarray] = {}
        self._capture_span: tuple[float, float] | None = None

    def add(self, frame: int, camera: CameraMotion | None) -> None:
        """Record frame ``frame``'s camera (``None``: a frame without odometry, skipped)."""
        if camera is None:
            return
        c0 = camera.principal_x_px if camera.principal_x_px is not None else 0.5 * self.frame_width
        if camera.capture_span_m is not None:
            self._capture_span = (float(camera.capture_span_m[0]), float(camera.capture_span_m[1]))
        self._frame.append(int(frame))
        self._camera.append((float(camera.position_m), float(camera.focal_px), float(c0)))
        if camera.depth_m is not None:
            k = self.depth_step
            self._depth[int(frame)] = np.asarray(camera.depth_m)[k // 2::k, k // 2::k].astype(np.float16)

    def __len__(self) -> int:
        return len(self._frame)

    def span_m(self, num_frames: int) -> tuple[float, float] | None:
        """The stretch of row the run counts: the capture's own (``CameraMotion.capture_span_m``, from the
        manifest) when it gives one; else the stretch the camera's centre covered in frames
        [0, num_frames), from half a frame's travel before frame 0 to half a frame's travel after the
        last (frames without odometry at either end extrapolated at the nearest frames' speed), the
        centre-line rule's half-frame margins in metres. ``None`` with fewer than two frames of odometry."""
        if self._capture_span is not None and self._frame:
            return self._capture_span
        if len(self._frame) < 2:
            return None
        f = np.asarray(self._frame, np.float64)
        p = np.asarray([c[0] for c in self._camera])
        v0 = (p[1] - p[0]) / (f[1] - f[0])
        v1 = (p[-1] - p[-2]) / (f[-1] - f[-2])
        start = p[0] - (f[0] + 0.5) * v0
        end = p[-1] + (num_frames - 1 - f[-1] + 0.5) * v1
        return (min(start, end), max(start, end))

    def place(self, track: Track) -> tuple[float, float]:
        """The track's position along the row, m (the travel's coordinate, as ``position_m``), and its
        depth, m; ``(nan, nan)`` when none of its detected frames has odometry and depth at its box
        (:meth:`place_all` of one track)."""
        pos, depth = self.place_all([track])
        return float(pos[0]), float(depth[0])

    def place_all(self, tracks: Sequence[Track]) -> tuple[np.ndarray, np.ndarray]:
        """(T,) positions along the row (m, the travel's coordinate, as ``position_m``) and (T,) depths (m)
        of the tracks; NaN for a track none of whose detected frames has odometry and depth at its box.

        A track's depth is the median over its detected frames (a leaf in front of the fruit in one
        frame does not move it); its position is the median of the per-frame positions of the detections
        nearest the principal point (the half of them, at least one), where an error in depth moves the
        position least. The depth frames are read once per frame for every track's boxes in it.
        """
        n = len(tracks)
        pos, depth = np.full(n, np.nan), np.full(n, np.nan)
        if n == 0 or not self._frame:
            return pos, depth
        frames = [t.frames[t.detected] for t in tracks]
        seg = np.repeat(np.arange(n), [f.size for f in frames])
        f = np.concatenate(frames).astype(np.int64)
        boxes = np.concatenate([t.xyxy[t.detected] for t in tracks]).astype(np.float64).reshape(-1, 4)
        index = np.full(max(self._frame) + 1, -1, np.int64)
        index[np.asarray(self._frame)] = np.arange(len(self._frame))
        j = np.where((f >= 0) & (f < index.size), index[np.clip(f, 0, index.size - 1)], -1)
        keep = j >= 0
        seg, f, boxes, j = seg[keep], f[keep], boxes[keep], j[keep]
        z = np.full(f.size, np.nan)
        k = self.depth_step
        for frame in np.unique(f):
            d = self._depth.get(int(frame))
            if d is not None:
                rows = np.flatnonzero(f == frame)
                z[rows] = depth_at_boxes(d, boxes[rows] / k)
        cam = np.asarray(self._camera, np.float64)[j] if j.size else np.zeros((0, 3))
        offset = 0.5 * (boxes[:, 0] + boxes[:, 2]) - cam[:, 2]
        order = np.lexsort((np.abs(offset), seg))  # by track, nearest the principal point first
        starts = np.searchsorted(seg[order], np.arange(n))
        ends = np.searchsorted(seg[order], np.arange(n), side="right")
        for t in range(n):
            rows = order[starts[t]:ends[t]]
            zt = z[rows]
            zt = zt[np.isfinite(zt) & (zt > 0)]
            if rows.size == 0 or zt.size == 0:
                continue
            depth[t] = np.median(zt)
            near = rows[: max(1, math.ceil(rows.size / 2))]
            pos[t] = np.median(cam[near, 0] + self.sign * offset[near] * depth[t] / cam[near, 1])
        return pos, depth

    def track_position_m(self, track: Track) -> float:
        """:meth:`place`'s position alone."""
        return self.place(track)[0]

    def frames_in_view(self, tracks: Sequence[Track], x_range: tuple[float, float]) -> np.ndarray:
        """(T,) how many of the run's frames with odometry show each track's fruit with its centre inside
        ``x_range`` (px): the frames a fruit at its place and depth is expected in view, whatever the
        robot's speed did (a stop keeps it in view; a fast stretch passes it in two frames). NaN for a
        track without a place (:meth:`place_all`)."""
        pos, depth = self.place_all(tracks)
        out = np.full(len(tracks), np.nan)
        cam = np.asarray(self._camera, np.float64)
        for t in np.flatnonzero(np.isfinite(pos)):
            x = cam[:, 2] + self.sign * (pos[t] - cam[:, 0]) * cam[:, 1] / depth[t]
            out[t] = np.count_nonzero((x >= x_range[0]) & (x < x_range[1]))
        return out


def mark_row_positions(tracks: Sequence[Track], positions: RowPositions, num_frames: int) -> list[Track]:
    """Set ``counted`` on each track whose position along the row is known: inside the run's span
    (:meth:`RowPositions.span_m`, start inclusive, end exclusive, so consecutive runs of a row partition
    it), and ``row_x_m`` to that position in the capture's odometry coordinate. Tracks without a position
    (no depth at their boxes) and runs without odometry keep the flag they have (the centre-line rule's)."""
    span = positions.span_m(num_frames)
    if span is None or not tracks:
        return list(tracks)
    out = []
    for t, x in zip(tracks, positions.place_all(tracks)[0]):
        if math.isfinite(x):
            t = dataclasses.replace(t, counted=bool(span[0] <= x < span[1]), row_x_m=float(positions.sign * x))
        out.append(t)
    return out


def count_by_quality(
    tracks: Sequence[Track], qualities: QualityClasses, min_detections: int = 1
) -> dict[str, int]:
    """The fruit count: one per counted track (``Track.counted``), by fused quality.

    Args:
        tracks: a run's tracks (:meth:`PaperTracker.finish`).
        qualities: the quality classes; every name appears in the result, 0 when none.
        min_detections: tracks matched in fewer frames are not counted (1 = every track, the paper).

    Returns:
        ``{name: count for every quality} | {"total": sum}``; ``"total"`` is the number of counted
        tracks (so it is also the sum of the per-quality counts).

    Raises:
        ValueError: a track's quality index is outside the classes.
    """
    k = len(qualities)
    if "total" in qualities.names:
        raise ValueError("a quality class may not be called 'total' (the key of the overall count)")
    q = np.array([t.quality for t in tracks if t.counted and t.num_detections >= min_detections], np.int64)
    if q.size and (q.min() < 0 or q.max() >= k):
        raise ValueError(f"track quality index out of range 0..{k - 1}: got {q.min()}..{q.max()}")
    per = np.bincount(q, minlength=k)
    counts = {name: int(per[i]) for i, name in enumerate(qualities.names)}
    counts["total"] = int(q.size)
    return counts
