"""The counting rule: which tracks count as a fruit of a run (the centre line) and the count by quality.

Sub-regions of a row are contiguous captures, so a fruit seen at the end of one and the start of the
next would be counted twice by the paper's "every track" rule; the centre-line rule counts a track only
when its centre crosses the image's vertical centre line during the run (``TrackerConfig.count_rule``).

With odometry, intrinsics and depth, ``count_rule = "row_position"`` counts by each track's place on the
row instead (:mod:`pepperq.track.row_position`).
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from pepperq.track.tracks import Track
from pepperq.types import QualityClasses

__all__ = ["count_by_quality", "mark_centre_line_crossings", "track_velocities_x"]


def _detected_centres(tracks: Sequence[Track]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """All tracks' detected frames and centre x stacked: (frames, cx, segment starts, segment ends)."""
    frames = [t.detected_frames for t in tracks]
    lengths = np.array([f.size for f in frames], np.int64)
    ends = np.cumsum(lengths)
    starts = ends - lengths
    if not tracks:
        return np.zeros(0, np.int64), np.zeros(0), starts, ends
    boxes = np.concatenate([t.detected_xyxy for t in tracks])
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
