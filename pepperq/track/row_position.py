"""Counting by place on the row (``TrackerConfig.count_rule = "row_position"``, beyond the paper).

With odometry, intrinsics and depth a track counts when its *position along the row* lies inside the
stretch of row the run covers. That position is the camera's plus the track's offset from the principal
point scaled by its depth, ``p + s (c_x - c_0) Z / f``, so it is known from a single detection anywhere in
the frame: a fruit seen only near an image edge (a fast robot, a leaf in front of it while it passed the
centre) is placed as well as one seen crossing the centre line, and nothing is extrapolated at a velocity
measured over two or three frames. Two tracks at one place, the second starting after the first ended while
its fruit was still in view, are one fruit the tracker lost (a leaf, a fast robot), and are joined before the
tracks are confirmed and counted.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numpy as np

from pepperq.track.motion import box_sample_grid, depth_at_boxes, median_valid
from pepperq.track.relink import join_chains
from pepperq.track.tracks import Track
from pepperq.types import CameraMotion, Direction

__all__ = ["RowPositions", "group_median", "join_same_place", "mark_row_positions"]


def group_median(values: np.ndarray, groups: np.ndarray, n: int) -> np.ndarray:
    """(n,) the median of ``values`` in each group ``0..n-1`` (NaN for an empty group), in one sort."""
    out = np.full(n, np.nan)
    if values.size == 0:
        return out
    order = np.lexsort((values, groups))
    v, g = values[order], groups[order]
    count = np.bincount(g, minlength=n)
    start = np.cumsum(count) - count
    has = count > 0
    lo = v[start[has] + (count[has] - 1) // 2]
    hi = v[start[has] + count[has] // 2]
    out[has] = 0.5 * (lo + hi)
    return out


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
        self._stack: tuple | None = None  # (depth frames stacked, frame -> index, array), rebuilt when one is added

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

    @property
    def focal_px(self) -> float:
        """The run's (median) horizontal focal length, px; NaN before the first frame."""
        return float(np.median([c[1] for c in self._camera])) if self._camera else math.nan

    def _box_depths(self, frames: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        """(R,) each box's depth in its frame (:func:`~pepperq.track.motion.depth_at_boxes` on the kept
        depth frames, all boxes in one gather); NaN where the frame has no depth."""
        z = np.full(frames.size, np.nan)
        if not self._depth or frames.size == 0:
            return z
        if self._stack is None or self._stack[0] != len(self._depth):
            keys = np.array(sorted(self._depth), np.int64)
            shapes = {self._depth[int(f)].shape for f in keys}
            if len(shapes) > 1:  # depth frames of several sizes: one by one
                self._stack = (len(self._depth), None, None)
            else:
                index = np.full(int(keys[-1]) + 1, -1, np.int64)
                index[keys] = np.arange(keys.size)
                self._stack = (len(self._depth), index, np.stack([self._depth[int(f)] for f in keys]))
        _, index, stack = self._stack
        if stack is None:
            for frame in np.unique(frames):
                if int(frame) in self._depth:
                    rows = frames == frame
                    z[rows] = depth_at_boxes(self._depth[int(frame)], boxes[rows] / self.depth_step)
            return z
        inside = (frames >= 0) & (frames < index.size)
        d = np.where(inside, index[np.clip(frames, 0, index.size - 1)], -1)
        rows = np.flatnonzero(d >= 0)
        ys, xs = box_sample_grid(boxes[rows] / self.depth_step, stack.shape[1], stack.shape[2])
        z[rows] = median_valid(stack[d[rows, None, None], ys[:, :, None], xs[:, None, :]].reshape(rows.size, -1))
        return z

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
        position least, leaving out boxes cut by the image's edge when it has others. The depth frames are
        read once per frame for every track's boxes in it.
        """
        n = len(tracks)
        if n == 0 or not self._frame:
            return np.full(n, np.nan), np.full(n, np.nan)
        frames = [t.frames[t.detected] for t in tracks]
        seg = np.repeat(np.arange(n), [f.size for f in frames])
        f = np.concatenate(frames).astype(np.int64)
        boxes = np.concatenate([t.xyxy[t.detected] for t in tracks]).astype(np.float64).reshape(-1, 4)
        index = np.full(max(self._frame) + 1, -1, np.int64)
        index[np.asarray(self._frame)] = np.arange(len(self._frame))
        j = np.where((f >= 0) & (f < index.size), index[np.clip(f, 0, index.size - 1)], -1)
        keep = j >= 0
        seg, f, boxes, j = seg[keep], f[keep], boxes[keep], j[keep]
        z = self._box_depths(f, boxes)
        cam = np.asarray(self._camera, np.float64)[j] if j.size else np.zeros((0, 3))
        # A box cut by the image's edge has its centre off the fruit's: its centre is put half a fruit width
        # in from its inner edge (the width from its height, at the run's width / height ratio of whole
        # boxes), and it places a track only when the track has no whole box.
        cut_left, cut_right = boxes[:, 0] <= 0.5, boxes[:, 2] >= self.frame_width - 0.5
        cut = cut_left | cut_right
        wh = boxes[:, 2:] - boxes[:, :2]
        whole = ~cut & (wh[:, 1] > 0)
        ratio = float(np.median(wh[whole, 0] / wh[whole, 1])) if whole.any() else 1.0
        half = 0.5 * np.maximum(ratio * wh[:, 1], wh[:, 0])
        centre = np.where(cut_left & ~cut_right, boxes[:, 2] - half,
                          np.where(cut_right & ~cut_left, boxes[:, 0] + half, 0.5 * (boxes[:, 0] + boxes[:, 2])))
        offset = centre - cam[:, 2]
        # The track's depth: the median of its valid box depths.
        valid = np.isfinite(z) & (z > 0)
        depth = group_median(z[valid], seg[valid], n)
        # Its position: the median over its whole boxes nearest the principal point (the half of them, at
        # least one; all its boxes when none is whole).
        order = np.lexsort((np.abs(offset), cut, seg))
        count = np.bincount(seg, minlength=n)
        n_whole = np.bincount(seg, weights=~cut, minlength=n).astype(np.int64)
        use = np.where(n_whole > 0, np.ceil(n_whole / 2), np.ceil(count / 2)).astype(np.int64)
        rank = np.empty(order.size, np.int64)
        rank[order] = np.arange(order.size) - (np.cumsum(count) - count)[seg[order]]
        near = (rank < use[seg]) & np.isfinite(depth[seg])
        est = cam[near, 0] + self.sign * offset[near] * depth[seg[near]] / cam[near, 1]
        pos = group_median(est, seg[near], n)
        return pos, depth

    def frames_in_view(self, tracks: Sequence[Track], x_range: tuple[float, float],
                       places: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """(T,) how many of the run's frames with odometry show each track's fruit with its centre inside
        ``x_range`` (px): the frames a fruit at its place and depth is expected in view, whatever the
        robot's speed did (a stop keeps it in view; a fast stretch passes it in two frames). NaN for a
        track without a place. ``places``: the tracks' :meth:`place_all`, when already known."""
        pos, depth = places if places is not None else self.place_all(tracks)
        out = np.full(len(tracks), np.nan)
        placed = np.flatnonzero(np.isfinite(pos))
        if placed.size == 0 or not self._camera:
            return out
        cam = np.asarray(self._camera, np.float64)
        x = cam[None, :, 2] + self.sign * (pos[placed, None] - cam[None, :, 0]) * cam[None, :, 1] / depth[placed, None]
        out[placed] = np.count_nonzero((x >= x_range[0]) & (x < x_range[1]), axis=1)
        return out


def _same_place_successors(tracks: Sequence[Track], pos: np.ndarray, depth: np.ndarray, focal_px: float,
                           merge_widths: float, max_gap_frames: np.ndarray, depth_tol: float = 0.2) -> np.ndarray:
    """(T,) the track each track's fruit continues as (-1: none): B after A when B starts 1 to
    ``max_gap_frames[A]`` frames after A ended (the frames A's fruit is in view: both are parts of one
    pass), their places on the row are within ``merge_widths`` fruit widths (box width x depth / f, the
    wider track's), their box centres at the same height in the image (within half a box height) and
    their depths within ``depth_tol``; pairs taken greedily, nearest first, each track once as either end."""
    n = len(tracks)
    nxt = np.full(n, -1, np.int64)
    if n < 2:
        return nxt
    first = np.array([t.first_frame for t in tracks])
    last = np.array([t.last_frame for t in tracks])
    b = np.concatenate([t.xyxy[t.detected] for t in tracks]).astype(np.float64).reshape(-1, 4)
    seg = np.repeat(np.arange(n), [t.num_detections for t in tracks])
    w = group_median(b[:, 2] - b[:, 0], seg, n)
    h = group_median(b[:, 3] - b[:, 1], seg, n)
    cy = group_median(0.5 * (b[:, 1] + b[:, 3]), seg, n)
    width_m = w * depth / focal_px
    allowed = merge_widths * np.maximum(width_m[:, None], width_m[None, :])  # a box cut by an edge is narrower
    dpos = np.abs(pos[:, None] - pos[None, :])
    gap = first[None, :] - last[:, None]
    max_gap = np.nan_to_num(np.asarray(max_gap_frames, np.float64), nan=0.0)[:, None]
    cand = ((gap >= 1) & (gap <= max_gap) & (dpos <= allowed)
            & (np.abs(cy[:, None] - cy[None, :]) <= 0.25 * (h[:, None] + h[None, :]))
            & (np.abs(depth[:, None] - depth[None, :]) <= depth_tol * np.minimum(depth[:, None], depth[None, :])))
    a, b = np.nonzero(cand)
    tail = np.zeros(n, bool)
    head = np.zeros(n, bool)
    for j in np.argsort(dpos[a, b] / np.maximum(allowed[a, b], 1e-12), kind="stable"):
        if not (tail[a[j]] or head[b[j]]):
            tail[a[j]] = head[b[j]] = True
            nxt[a[j]] = b[j]
    return nxt


def join_same_place(tracks: Sequence[Track], positions: RowPositions, merge_widths: float,
                    fusion: str = "majority") -> list[Track]:
    """Join placed tracks that are one fruit by their place: one starts after the other ended, within the
    frames the fruit is in view, their places within ``merge_widths`` fruit widths, at the same image
    height and depth (:func:`pepperq.track.relink.join_chains`, quality re-fused with ``fusion``). A
    fruit the tracker lost behind a leaf or between two frames of a fast robot is then one track, counted
    once and confirmed on all its detections. Tracks without a place are kept as they are.
    """
    tracks = list(tracks)
    if merge_widths <= 0 or len(tracks) < 2 or not len(positions):
        return tracks
    pos, depth = positions.place_all(tracks)
    placed = np.flatnonzero(np.isfinite(pos))
    if placed.size < 2:
        return tracks
    sub = [tracks[i] for i in placed]
    in_view = positions.frames_in_view(sub, (0.0, positions.frame_width), (pos[placed], depth[placed]))
    nxt = _same_place_successors(sub, pos[placed], depth[placed], positions.focal_px, merge_widths, in_view)
    if not (nxt >= 0).any():
        return tracks
    rest = [t for i, t in enumerate(tracks) if not np.isfinite(pos[i])]
    return sorted(join_chains(sub, nxt, fusion) + rest, key=lambda t: t.track_id)


def mark_row_positions(tracks: Sequence[Track], positions: RowPositions, num_frames: int) -> list[Track]:
    """Set ``counted`` on each track whose position along the row is known: inside the run's span
    (:meth:`RowPositions.span_m`, start inclusive, end exclusive, so consecutive runs of a row partition
    it), and ``row_x_m`` to that position in the capture's odometry coordinate. Tracks without a position
    (no depth at their boxes) and runs without odometry keep the flag they have (the centre-line rule's).
    """
    span = positions.span_m(num_frames)
    if span is None or not tracks:
        return list(tracks)
    out = []
    for t, x in zip(tracks, positions.place_all(tracks)[0]):
        if math.isfinite(x):
            t = dataclasses.replace(t, counted=bool(span[0] <= x < span[1]), row_x_m=float(positions.sign * x))
        out.append(t)
    return out
