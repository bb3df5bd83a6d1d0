"""The paper's tracking-via-detection counter (Methods -> Tracking via Detection).

One :class:`PaperTracker` per sub-region sequence. Each :meth:`PaperTracker.update` takes one
frame's :class:`~pepperq.types.Detections` and returns, row-aligned, the id of the track each
detection went to (-1 when it was dropped). :meth:`PaperTracker.finish` closes the run and returns
every :class:`Track`; the fruit count is the number of tracks (:func:`count_by_quality`).

Choices where the paper is silent or ambiguous (each pinned by a test in tests/track/):

* **Frame 0** initialises a track from every detection with score >= ``min_score``; the start and
  stop zones do not apply to it ("all detected fruit within that frame are treated as unique").
* **Stage 1** takes pairs greedily by highest IoU and accepts a pair only when IoU > gamma_dt
  (strictly); it stops at the first pair that is not above it; equal IoUs are taken in row-major
  order. The tracker runs this compiled (:func:`pepperq.track.kernel.associate`); a property test
  checks it against the literal loop :func:`greedy_match` on boxes with exact ties.
* **"Unseen for three frames"** means three *consecutive* frames without a match: the unseen
  counter resets whenever the track takes a detection, and after the ``max_unseen_frames``-th
  consecutive miss the track is inactive at the end of that frame (so gaps of up to
  ``max_unseen_frames - 1`` missing frames are bridged). An unseen track keeps its last box (or,
  with motion compensation, its predicted box), still takes part in stage 1, and still blocks new
  tracks in stage 2.
* **Stage 2** compares the left-over detections with *all* active tracks after stage 1 (matched
  ones at their new box); a detection is dropped if IoU > gamma_merge or S_bndry > gamma_bndry for
  any of them. Stage-2 survivors do not suppress one another (the paper does not say they should).
* **Zones** are tested on the box centre x. With ``right_to_left`` motion, fruit enter at the right:
  Z_start is the right ``start_zone_frac`` of the width and Z_stop the left ``stop_zone_frac``;
  ``left_to_right`` mirrors both. A detection in Z_start may still match an existing track in
  stage 1 but never starts one. A detection in Z_stop is removed before stage 1; a track whose box
  centre is in Z_stop (a frame-0 track, or one moved there by motion prediction) is closed at once.
* **Track history** covers the frames from its first to its last *matched* frame; frames missed in
  between have ``detected = False``, score 0, zero quality probabilities and the box the tracker
  held for it (the trailing misses before death are not kept).
* **Final quality**: ``majority`` = most frequent per-frame argmax quality over detected frames,
  ties broken by the larger summed probability, then the lower class index; ``mean_probs`` =
  argmax of the mean probability vector (beyond the paper).
* **What is counted** (``count_rule``): the paper counts every track of a run. Sub-regions of a row
  are contiguous captures, so a fruit visible at the end of one and the start of the next would be
  counted twice; the default ``centre_line`` counts a track only when its centre crosses the image's
  vertical centre line during the run (extrapolated at its velocity), which is also the simulator's
  ground-truth rule. ``row_position`` places each track on the row with odometry and depth
  (:func:`~pepperq.track.row_position.mark_row_positions`) and falls back to the centre line without them.
  ``all_tracks`` restores the paper's behaviour.

Active tracks are held as arrays; each frame's association is one compiled call
(:mod:`pepperq.track.kernel`); per-frame history is appended as one block per frame and split into
tracks once, vectorised, in :meth:`PaperTracker.finish`.
"""

from __future__ import annotations

import dataclasses
import logging
import math

import numpy as np

from pepperq.config import TrackerConfig
from pepperq.track.boxes import centres_2d
from pepperq.track.building import filter_tracks, tracks_from_log
from pepperq.track.count_rule import count_by_quality, mark_centre_line_crossings, track_velocities_x
from pepperq.track.fragments import absorb_parts, merge_new_parts, second_chance
from pepperq.track.kernel import associate
from pepperq.track.motion import CameraMotion, ImageShiftEstimator, TrackMotion
from pepperq.track.relink import merge_forward_backward, relink_tracks
from pepperq.track.row_position import RowPositions, join_same_place, mark_row_positions
from pepperq.track.tracks import Track, fuse_quality
from pepperq.types import DIRECTIONS, Detections, Direction

# Track, its building and the counting rule live in their own modules (tracks, building, count_rule);
# they are re-exported here, where callers have always found them.
__all__ = [
    "DIRECTIONS",
    "PaperTracker",
    "Track",
    "count_by_quality",
    "fuse_quality",
    "greedy_match",
    "filter_tracks",
    "mark_centre_line_crossings",
    "track_velocities_x",
    "tracks_from_log",
]

log = logging.getLogger(__name__)


def greedy_match(similarity: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """The paper's stage-1 association: repeatedly take the highest pair while it is > threshold.

    Args:
        similarity: (M, K) e.g. IoU between tracks (rows) and detections (columns).
        threshold: accept a pair only when its similarity is strictly greater.

    Returns:
        (rows, cols) int64 arrays of the accepted pairs, in the order they were taken.
    """
    m, k = similarity.shape
    rows: list[int] = []
    cols: list[int] = []
    if m == 0 or k == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    sim = np.array(similarity, np.float64, copy=True)
    for _ in range(min(m, k)):
        flat = int(np.argmax(sim))
        r, c = divmod(flat, k)
        if not sim[r, c] > threshold:
            break
        rows.append(r)
        cols.append(c)
        sim[r, :] = -1.0
        sim[:, c] = -1.0
    return np.asarray(rows, np.int64), np.asarray(cols, np.int64)


class PaperTracker:
    """The paper's two-stage tracking-via-detection, one instance per sub-region run.

    Args:
        cfg: thresholds and options (:class:`pepperq.config.TrackerConfig`; the paper's defaults).
        frame_size: (width, height) of the images, px; the zones are fractions of the width.
        direction: apparent motion of the scene, ``"right_to_left"`` (fruit enter at the right) or
            ``"left_to_right"``; from the manifest.
        num_qualities: K, the number of quality classes of the detections.

    Raises:
        ValueError: bad direction, frame size or number of qualities.
    """

    def __init__(
        self,
        cfg: TrackerConfig | None = None,
        frame_size: tuple[int, int] = (640, 480),
        direction: Direction = "right_to_left",
        num_qualities: int = 3,
    ) -> None:
        self.cfg = cfg if cfg is not None else TrackerConfig()
        if direction not in DIRECTIONS:
            raise ValueError(f"direction must be one of {list(DIRECTIONS)}, got {direction!r}")
        if len(frame_size) != 2 or min(frame_size) <= 0:
            raise ValueError(f"frame_size must be (width, height) > 0, got {frame_size!r}")
        if int(num_qualities) < 1:
            raise ValueError(f"num_qualities must be >= 1, got {num_qualities}")
        self.frame_size = (int(frame_size[0]), int(frame_size[1]))
        self.direction = direction
        self.num_qualities = int(num_qualities)
        self.cfg.mean_score_limits(self.num_qualities)  # a per-quality list of the wrong length fails here
        width = float(self.frame_size[0])
        # Zones on the signed doubled centre u = sign * (x1 + x2), which grows along the travel:
        # Z_start is u <= start_u (where fruit enter), Z_stop is u >= stop_u (before they leave).
        self._sign = -1.0 if direction == "right_to_left" else 1.0
        if direction == "right_to_left":
            self._start_u = -2.0 * width * (1.0 - self.cfg.start_zone_frac)
            self._stop_u = -2.0 * width * self.cfg.stop_zone_frac
        else:
            self._start_u = 2.0 * width * self.cfg.start_zone_frac
            self._stop_u = 2.0 * width * (1.0 - self.cfg.stop_zone_frac)
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget every track and restart ids at 1 and frames at 0."""
        self._next_id = 1
        self._frame = 0
        self._finished: list[Track] | None = None
        self._positions = (RowPositions(self.direction, self.frame_size[0]) if self.cfg.count_rule == "row_position"
                           else None)
        # Active tracks, row-aligned arrays (replaced, never resized in place).
        self._act_ids = np.zeros(0, np.int64)
        self._act_boxes = np.zeros((0, 4), np.float32)  # held (plain) or predicted (compensated) box
        self._act_area = np.zeros(0, np.float32)
        self._act_unseen = np.zeros(0, np.int64)  # consecutive frames without a match
        self._act_vel = np.zeros((0, 2), np.float64)  # own centre velocity px / frame (motion comp.)
        self._act_has_vel = np.zeros(0, bool)  # own velocity measured yet?
        self._act_last_c = np.zeros((0, 2), np.float64)  # centre of the last matched detection
        self._act_last_f = np.zeros(0, np.int64)  # frame of the last matched detection
        self._scene_velocity = np.zeros(2, np.float64)  # median track velocity, for young tracks
        self._shift_estimator = ImageShiftEstimator()
        self._track_motion = (TrackMotion(self.cfg.motion, self._sign, self.frame_size[0])
                              if self.cfg.motion in TrackMotion.SOURCES else None)
        self._act_k = np.zeros(0, np.float64)  # parallax factor: own x motion / scene x motion
        self._act_has_k = np.zeros(0, bool)
        self._act_acc = np.zeros(0, np.float64)  # scene x travel since the last match, px
        # Per frame: (frame, active ids, their boxes, detection row per track or -1, the Detections).
        self._log: list[tuple[int, np.ndarray, np.ndarray, np.ndarray, Detections]] = []

    @property
    def frame_index(self) -> int:
        """Index the next :meth:`update` call will get."""
        return self._frame

    @property
    def active_track_ids(self) -> np.ndarray:
        """(M,) int64 ids of the currently active tracks."""
        return self._act_ids.copy()

    @property
    def active_boxes(self) -> np.ndarray:
        """(M, 4) float32 boxes the active tracks hold (last matched or predicted), px."""
        return self._act_boxes.copy()

    def _travel(self, xyxy: np.ndarray) -> np.ndarray:
        """Twice the box centre x, signed so that it grows along the direction of travel."""
        return self._sign * (xyxy[:, 0] + xyxy[:, 2])

    def _new_ids(self, n: int) -> np.ndarray:
        ids = np.arange(self._next_id, self._next_id + n, dtype=np.int64)
        self._next_id += n
        return ids

    def _keep(self, keep: np.ndarray) -> None:
        self._act_ids = self._act_ids[keep]
        self._act_boxes = self._act_boxes[keep]
        self._act_area = self._act_area[keep]
        self._act_unseen = self._act_unseen[keep]
        if self.cfg.motion_on:
            self._act_vel = self._act_vel[keep]
            self._act_has_vel = self._act_has_vel[keep]
            self._act_last_c = self._act_last_c[keep]
            self._act_last_f = self._act_last_f[keep]
            self._act_k = self._act_k[keep]
            self._act_has_k = self._act_has_k[keep]
            self._act_acc = self._act_acc[keep]

    def _add_tracks(self, frame: int, boxes: np.ndarray, areas: np.ndarray) -> np.ndarray:
        n = boxes.shape[0]
        new_ids = self._new_ids(n)
        self._act_ids = np.concatenate([self._act_ids, new_ids])
        self._act_boxes = np.concatenate([self._act_boxes, boxes])
        self._act_area = np.concatenate([self._act_area, areas])
        self._act_unseen = np.concatenate([self._act_unseen, np.zeros(n, np.int64)])
        if self.cfg.motion_on:
            self._act_vel = np.concatenate([self._act_vel, np.zeros((n, 2))])
            self._act_has_vel = np.concatenate([self._act_has_vel, np.zeros(n, bool)])
            self._act_last_c = np.concatenate([self._act_last_c, centres_2d(boxes).astype(np.float64)])
            self._act_last_f = np.concatenate([self._act_last_f, np.full(n, frame, np.int64)])
            self._act_k = np.concatenate([self._act_k, np.ones(n)])
            self._act_has_k = np.concatenate([self._act_has_k, np.zeros(n, bool)])
            self._act_acc = np.concatenate([self._act_acc, np.zeros(n)])
        return new_ids

    def _predict(self, image: np.ndarray | None) -> None:
        """Move every active track to where it should be in this frame (motion compensation).

        A track that has been matched twice moves at its own measured velocity (fruit at different
        depths move at different image speeds: parallax); a younger one moves by the image shift
        from phase correlation when an image is given, else by the median velocity of the tracks.
        """
        shift = self._shift_estimator.update(image) if image is not None else None
        scene = self._scene_velocity if shift is None else np.asarray(shift, np.float64)
        if self._act_ids.size == 0:
            return
        vel = np.where(self._act_has_vel[:, None], self._act_vel, scene[None, :])
        self._act_boxes = (self._act_boxes + np.concatenate([vel, vel], axis=1)).astype(np.float32)

    def _measure_velocity(self, frame: int, rows: np.ndarray, boxes: np.ndarray) -> None:
        """Update matched tracks' velocities from their new detection (EMA, weight 0.5)."""
        c = centres_2d(boxes).astype(np.float64)
        dt = (frame - self._act_last_f[rows]).astype(np.float64)
        meas = (c - self._act_last_c[rows]) / dt[:, None]
        had = self._act_has_vel[rows]
        self._act_vel[rows] = np.where(had[:, None], 0.5 * self._act_vel[rows] + 0.5 * meas, meas)
        self._act_has_vel[rows] = True
        self._act_last_c[rows] = c
        self._act_last_f[rows] = frame
        self._scene_velocity = np.median(self._act_vel[self._act_has_vel], axis=0)

    def _predict_tracks(self, xyxy: np.ndarray, scores: np.ndarray, image: np.ndarray | None,
                        camera: CameraMotion | None) -> None:
        """Move every active track by its predicted shift (the sources of :class:`TrackMotion`)."""
        cand = xyxy[scores >= self.cfg.min_score]
        shifts = self._track_motion.predict(self._act_boxes.astype(np.float64), self._act_k, self._act_has_k, cand,
                                            image, camera)
        if self._act_ids.size == 0:
            return
        scene = self._track_motion.scene
        if scene is not None:
            self._act_acc = self._act_acc + scene[0]
        self._act_boxes = (self._act_boxes + np.concatenate([shifts, shifts], axis=1)).astype(np.float32)

    def _measure_parallax(self, frame: int, rows: np.ndarray, boxes: np.ndarray) -> None:
        """Update matched tracks' parallax factors: their x travel since the last match over the scene's."""
        c = centres_2d(boxes).astype(np.float64)
        acc = self._act_acc[rows]
        moved = c[:, 0] - self._act_last_c[rows, 0]
        # A ratio only over enough scene travel (a quarter of the box): while the robot stops, box
        # jitter over a near-zero travel would set any factor; the travel then keeps accumulating.
        ok = np.abs(acc) >= np.maximum(1.0, 0.25 * (boxes[:, 2] - boxes[:, 0]))
        ratio = np.clip(np.divide(moved, acc, out=np.ones_like(acc), where=ok), 0.2, 5.0)
        had = self._act_has_k[rows]
        self._act_k[rows] = np.where(ok, np.where(had, 0.5 * self._act_k[rows] + 0.5 * ratio, ratio), self._act_k[rows])
        self._act_has_k[rows] = had | ok
        r = rows[ok]
        self._act_acc[r] = 0.0
        self._act_last_c[r] = c[ok]
        self._act_last_f[r] = frame

    def _second_chance_reference(self, det_of_track: np.ndarray, track_row: np.ndarray, born: np.ndarray,
                       xyxy: np.ndarray, scores: np.ndarray) -> None:
        """Predicted-position gating: unmatched tracks take the nearest unmatched detection within
        ``gate_distance`` box sizes (similar height, centres within half a height vertically). In place.
        The numpy reference of :func:`pepperq.track.fragments.second_chance` (what update runs)."""
        free_t = np.flatnonzero(det_of_track < 0)
        u = self._travel(xyxy)
        free_d = np.flatnonzero((track_row < 0) & (scores >= self.cfg.min_score) & (u < self._stop_u))
        if free_t.size == 0 or free_d.size == 0:
            return
        tb = self._act_boxes[free_t].astype(np.float64)
        db = xyxy[free_d].astype(np.float64)
        tc, dc = centres_2d(tb), centres_2d(db)
        th = tb[:, 3] - tb[:, 1]
        tsize = np.maximum(tb[:, 2] - tb[:, 0], th)
        dh = db[:, 3] - db[:, 1]
        dist = np.hypot(tc[:, None, 0] - dc[None, :, 0], tc[:, None, 1] - dc[None, :, 1]) / tsize[:, None]
        ok = (dist < self.cfg.gate_distance) & (np.abs(tc[:, None, 1] - dc[None, :, 1]) < 0.5 * th[:, None])
        ok &= (dh[None, :] < 2.0 * th[:, None]) & (dh[None, :] > 0.5 * th[:, None])
        dist = np.where(ok, dist, np.inf)
        for flat in np.argsort(dist, axis=None, kind="mergesort"):
            r, c = divmod(int(flat), free_d.size)
            if not np.isfinite(dist[r, c]):
                break
            i, j = free_t[r], free_d[c]
            if det_of_track[i] >= 0 or track_row[j] >= 0:
                continue
            det_of_track[i], track_row[j], born[j] = j, i, False
            self._act_boxes[i] = xyxy[j]
            self._act_area[i] = float((xyxy[j, 2] - xyxy[j, 0]) * (xyxy[j, 3] - xyxy[j, 1]))
            self._act_unseen[i] = 0

    def _absorb_reference(self, predicted: np.ndarray, det_of_track: np.ndarray, born: np.ndarray, xyxy: np.ndarray) -> None:
        """Fragments (``absorb_fragments``), in place.

        A matched track whose detection is a part of its predicted box (same height, at most 80 % of
        the width, overlapping it) keeps the predicted box's width, aligned on the part's nearer
        vertical edge (a leaf hides the other side), so it does not shrink to the part. A would-be
        new track lying inside a matched track's box (more than ``absorb_fragments`` of its area) is
        another part of that fruit: it starts no track and the track's box becomes the union.
        The numpy reference of :func:`pepperq.track.fragments.absorb_parts` (what update runs).
        """
        rows = np.flatnonzero(det_of_track >= 0)
        if rows.size == 0:
            return
        p = predicted[rows].astype(np.float64)
        d = xyxy[det_of_track[rows]].astype(np.float64)
        pw, ph = p[:, 2] - p[:, 0], p[:, 3] - p[:, 1]
        dw, dh = d[:, 2] - d[:, 0], d[:, 3] - d[:, 1]
        ov = np.clip(np.minimum(p[:, 2], d[:, 2]) - np.maximum(p[:, 0], d[:, 0]), 0, None)
        part = (dw < 0.8 * pw) & (np.abs(dh - ph) < 0.2 * ph) & (ov > 0.7 * dw)
        if part.any():
            left, right = d[:, 0] - p[:, 0], d[:, 2] - p[:, 2]
            dx = np.where(np.abs(left) < np.abs(right), left, right)
            kept = np.column_stack([p[:, 0] + dx, d[:, 1], p[:, 2] + dx, d[:, 3]])
            i = rows[part]
            self._act_boxes[i] = kept[part].astype(np.float32)
            self._act_area[i] = (pw[part] * dh[part]).astype(np.float32)
        cand = np.flatnonzero(born)
        if cand.size == 0:
            return
        t = self._act_boxes[rows].astype(np.float64)
        c = xyxy[cand].astype(np.float64)
        w = np.clip(np.minimum(t[:, None, 2], c[None, :, 2]) - np.maximum(t[:, None, 0], c[None, :, 0]), 0, None)
        h = np.clip(np.minimum(t[:, None, 3], c[None, :, 3]) - np.maximum(t[:, None, 1], c[None, :, 1]), 0, None)
        area = np.maximum((c[:, 2] - c[:, 0]) * (c[:, 3] - c[:, 1]), 1e-9)
        inside = w * h / area[None, :]
        # A part beside the kept box (a few px of prediction error cut a narrow part's overlap): the
        # same top and bottom within 15 % of the height and the union at most 1.25 x the box's width.
        th = t[:, 3] - t[:, 1]
        same_rows = ((np.abs(t[:, None, 1] - c[None, :, 1]) < 0.15 * th[:, None])
                     & (np.abs(t[:, None, 3] - c[None, :, 3]) < 0.15 * th[:, None]))
        union_w = np.maximum(t[:, None, 2], c[None, :, 2]) - np.minimum(t[:, None, 0], c[None, :, 0])
        beside = same_rows & (union_w <= 1.25 * (t[:, 2] - t[:, 0])[:, None]) & (inside > 0.2)
        inside = np.where(beside, np.maximum(inside, 1.0), inside)
        best = inside.argmax(axis=0)
        for k, j in enumerate(cand):
            r = best[k]
            if inside[r, k] <= self.cfg.absorb_fragments:
                continue
            i = rows[r]
            b = self._act_boxes[i]
            u = np.array([min(b[0], xyxy[j, 0]), min(b[1], xyxy[j, 1]), max(b[2], xyxy[j, 2]), max(b[3], xyxy[j, 3])],
                         np.float32)
            self._act_boxes[i] = u
            self._act_area[i] = float((u[2] - u[0]) * (u[3] - u[1]))
            born[j] = False

    def _max_unseen(self) -> int:
        """Misses before a track dies: ``max_unseen_frames``, or more with ``max_unseen_visible_frac``
        at the motion estimate's running speed."""
        cfg = self.cfg
        speed = self._track_motion.speed_px if self._track_motion is not None else None
        if cfg.max_unseen_visible_frac <= 0 or not speed:
            return cfg.max_unseen_frames
        return max(cfg.max_unseen_frames, int(math.ceil(cfg.max_unseen_visible_frac * self.expected_visible_frames(speed))))

    def expected_visible_frames(self, speed_px):
        """Frames a fruit moving ``speed_px`` per frame stays in the counting region (width minus zones); a float,
        or an array for an array of speeds."""
        region = self.frame_size[0] * (1.0 - self.cfg.start_zone_frac - self.cfg.stop_zone_frac)
        if np.ndim(speed_px):
            return region / np.maximum(np.abs(np.asarray(speed_px, np.float64)), 0.5)
        return region / max(abs(speed_px), 0.5)

    # ------------------------------------------------------------------ update
    def update(self, dets: Detections, image: np.ndarray | None = None,
               camera: CameraMotion | None = None) -> np.ndarray:
        """Process the next frame.

        Args:
            dets: the frame's detections (N may be 0); quality_probs must have K columns.
            image: the frame (H, W, 3) BGR uint8; used only by the image motion sources
                (``cfg.motion`` "phase", "flow", "auto").
            camera: the frame's odometry and depth; used only by ``cfg.motion`` "odometry" / "auto".

        Returns:
            (N,) int64 track id per detection, row-aligned with ``dets``; -1 when the detection
            was not assigned (score below ``min_score``, in the stop zone, or dropped in stage 2).

        Raises:
            RuntimeError: called after :meth:`finish`.
            ValueError: ``dets`` has the wrong number of quality columns.
        """
        if self._finished is not None:
            raise RuntimeError("PaperTracker.update() called after finish(); call reset() to start a new run")
        probs = dets.quality_probs
        if probs.shape[1] != self.num_qualities:
            raise ValueError(f"detections have {probs.shape[1]} quality columns, tracker expects {self.num_qualities}")
        cfg = self.cfg
        frame = self._frame
        self._frame += 1
        if self._positions is not None:
            self._positions.add(frame, camera)
        xyxy = dets.xyxy
        n = xyxy.shape[0]
        if frame == 0:
            out = np.full(n, -1, np.int64)
            cand = np.flatnonzero(dets.scores >= cfg.min_score)
            boxes = xyxy[cand]
            if cfg.absorb_fragments > 0 and cand.size > 1:
                cand, boxes = merge_new_parts(cand, boxes, xyxy[:, 2] - xyxy[:, 0])
            wh = boxes[:, 2:] - boxes[:, :2]
            if self._track_motion is not None:
                self._track_motion.predict(np.zeros((0, 4)), np.zeros(0), np.zeros(0, bool), boxes, image, camera)
            out[cand] = self._add_tracks(frame, boxes, wh[:, 0] * wh[:, 1])
            self._log.append((frame, self._act_ids, self._act_boxes.copy(), cand, dets))
            if cfg.motion == "phase" and image is not None:
                self._shift_estimator.update(image)
            return out

        if self._track_motion is not None:
            self._predict_tracks(xyxy, dets.scores, image, camera)
        elif cfg.motion == "phase":
            self._predict(image)
        # Tracks in Z_stop close. Without motion prediction only frame-0 tracks can be there (a
        # matched box is a detection outside Z_stop and a held box does not move).
        if self._act_ids.size and (cfg.motion_on or frame == 1):
            gone = self._travel(self._act_boxes) >= self._stop_u
            if gone.any():
                self._keep(~gone)

        # Score and stop-zone filtering, stage 1 (greedy IoU association) and stage 2 (new-track
        # suppression by gamma_merge and gamma_bndry against every active track at its updated
        # box), compiled: see track/kernel.py.
        predicted = self._act_boxes.copy() if cfg.absorb_fragments > 0 else None
        track_row, det_row, born, candidate = associate(
            self._act_boxes, self._act_area, self._act_unseen, xyxy, dets.scores, cfg.min_score,
            self._sign, self._start_u, self._stop_u, cfg.min_match_iou, cfg.merge_iou, cfg.boundary_containment)
        if cfg.gate_distance > 0 and self._act_ids.size:  # unmatched candidates are free
            second_chance(self._act_boxes, self._act_area, self._act_unseen, det_row, track_row, born, xyxy,
                          candidate, float(cfg.gate_distance))
        if predicted is not None:
            absorb_parts(self._act_boxes, self._act_area, predicted, det_row, born, xyxy, float(cfg.absorb_fragments))
        matched = track_row >= 0
        out = np.where(matched, self._act_ids[track_row], -1) if self._act_ids.size else track_row
        if self._track_motion is not None:
            if matched.any():
                self._measure_parallax(frame, track_row[matched], self._act_boxes[track_row[matched]])
        elif cfg.motion == "phase" and matched.any():
            self._measure_velocity(frame, track_row[matched], xyxy[matched])
        # Death after max_unseen_frames consecutive misses.
        dead = self._act_unseen >= self._max_unseen()
        if dead.any():
            keep = ~dead
            det_row = det_row[keep]
            self._keep(keep)
        rest = np.flatnonzero(born)
        if rest.size:
            boxes = xyxy[rest]
            if cfg.absorb_fragments > 0 and rest.size > 1:
                rest, boxes = merge_new_parts(rest, boxes, xyxy[:, 2] - xyxy[:, 0])
            wh = boxes[:, 2:] - boxes[:, :2]
            out[rest] = self._add_tracks(frame, boxes, wh[:, 0] * wh[:, 1])
            det_row = np.concatenate([det_row, rest])
        self._log.append((frame, self._act_ids, self._act_boxes.copy(), det_row, dets))
        return out

    # ------------------------------------------------------------------ finish
    def _flat_log(self):
        """The run so far as one row per (frame, active track): frame, track id, held box, score,
        quality probabilities and detected flag (score and probabilities 0 when not detected), and
        the row in that frame's Detections of the detection the track took (-1 if none)."""
        k = self.num_qualities
        if not self._log:
            z = np.zeros(0, np.int64)
            return z, z, np.zeros((0, 4), np.float32), np.zeros(0, np.float32), np.zeros((0, k), np.float32), \
                np.zeros(0, bool), z
        counts = np.array([e[1].size for e in self._log], np.int64)
        frame = np.repeat(np.array([e[0] for e in self._log], np.int64), counts)
        ids = np.concatenate([e[1] for e in self._log])
        boxes = np.concatenate([e[2] for e in self._log]).reshape(-1, 4)
        # Detection rows -> rows of all frames' detections stacked.
        sizes = np.array([len(e[4]) for e in self._log], np.int64)
        offset = np.repeat(np.cumsum(sizes) - sizes, counts)
        row = np.concatenate([e[3] for e in self._log]).astype(np.int64)
        detected = row >= 0
        flat = np.where(detected, offset + row, 0)
        all_scores = np.concatenate([e[4].scores for e in self._log] + [np.zeros(1, np.float32)])
        all_probs = np.concatenate([e[4].quality_probs for e in self._log] + [np.zeros((1, k), np.float32)])
        scores = np.where(detected, all_scores[flat], 0.0).astype(np.float32)
        probs = np.where(detected[:, None], all_probs[flat], 0.0).astype(np.float32)
        return frame, ids, boxes, scores, probs, detected, row

    @property
    def _speed_free(self) -> bool:
        cfg = self.cfg
        return (cfg.min_track_visible_frac > 0 or cfg.relink_max_gap_visible_frac > 0
                or cfg.relink_max_overlap_visible_frac > 0)

    def run_speed_px(self, tracks: list[Track]) -> float | None:
        """The run's measured speed along the travel, px / frame: the median |velocity| of tracks detected
        at least 3 times, else the motion estimate's; ``None`` when neither is known."""
        v = track_velocities_x([t for t in tracks if t.num_detections >= 3])
        if v.size:
            return float(np.median(np.abs(v)))
        return self._track_motion.speed_px if self._track_motion is not None else None

    def _speed_free_finish(self, tracks: list[Track], limits) -> list[Track]:
        """Re-linking and confirmation with the limits given as fractions of the expected visible frames."""
        cfg = self.cfg
        speed = self.run_speed_px(tracks)
        expected = self.expected_visible_frames(speed) if speed else None
        relink_cfg = cfg
        if expected is not None and cfg.relink_max_gap_visible_frac > 0:
            relink_cfg = dataclasses.replace(
                relink_cfg, relink_max_gap_frames=max(1, math.ceil(cfg.relink_max_gap_visible_frac * expected)),
                relink_max_gap_visible_frac=0.0)
        if expected is not None and cfg.relink_max_overlap_visible_frac > 0:
            relink_cfg = dataclasses.replace(
                relink_cfg, relink_max_overlap_frames=math.ceil(cfg.relink_max_overlap_visible_frac * expected),
                relink_max_overlap_visible_frac=0.0)
        if relink_cfg.relink_max_gap_frames > 0 or relink_cfg.relink_max_overlap_frames > 0:
            tracks = relink_tracks(tracks, relink_cfg, direction=self.direction)
        if cfg.min_track_visible_frac > 0 and tracks:
            # Each track against the frames a fruit at *its* speed is visible (near fruit pass faster),
            # its speed held within [1/2, 2] x the run's (a short fragment track's own is noise).
            v = np.abs(track_velocities_x(tracks))
            if speed:
                v = np.clip(v, 0.5 * speed, 2.0 * speed)
            expected = self.expected_visible_frames(v)
            if self._positions is not None and len(self._positions):
                # With odometry and depth: the frames each track's fruit was in the counting region, from
                # its place on the row and the camera's travel (a stop or a fast stretch is no guess).
                width = self.frame_size[0]
                region = (width * cfg.stop_zone_frac, width * (1.0 - cfg.start_zone_frac))
                if self.direction == "left_to_right":
                    region = (width * cfg.start_zone_frac, width * (1.0 - cfg.stop_zone_frac))
                seen = self._positions.frames_in_view(tracks, region)
                expected = np.where(np.isfinite(seen), np.maximum(seen, 1.0), expected)
            need = np.maximum(np.ceil(cfg.min_track_visible_frac * expected), 1)
            tracks = [t for t, k in zip(tracks, need) if t.num_detections >= k]
            return filter_tracks(tracks, 1, limits)
        return filter_tracks(tracks, cfg.min_track_detections, limits)

    def finish(self) -> list[Track]:
        """Close every track and return all tracks of the run, sorted by ``track_id``.

        Calling it again returns the same list; :meth:`update` is refused until :meth:`reset`.
        When ``cfg.relink_max_gap_frames > 0`` fragmented tracks are re-linked first
        (:func:`pepperq.track.relink.relink_tracks`); then tracks matched in fewer than
        ``cfg.min_track_detections`` frames, or with a mean score below ``cfg.min_track_mean_score``
        (or their fused quality's ``cfg.min_track_mean_score_per_quality``), are dropped (the
        defaults keep all, as the paper does); with
        ``cfg.count_rule == "centre_line"`` each track's ``counted`` flag says whether it crossed
        the counting line during the run (:func:`mark_centre_line_crossings`).
        """
        if self._finished is not None:
            return self._finished
        frame, ids, boxes, scores, probs, detected, det_row = self._flat_log()
        cfg = self.cfg
        if cfg.backward_min_shared > 0 and self._log:
            back = PaperTracker(
                dataclasses.replace(cfg, backward_min_shared=0, relink_max_gap_frames=0, min_track_detections=1,
                                    min_track_mean_score=0.0, min_track_mean_score_per_quality=(),
                                    count_rule="all_tracks", min_track_visible_frac=0.0,
                                    relink_max_gap_visible_frac=0.0, relink_max_overlap_visible_frac=0.0),
                self.frame_size, "left_to_right" if self.direction == "right_to_left" else "right_to_left",
                self.num_qualities)
            for entry in reversed(self._log):
                back.update(entry[4])
            b_frame, b_ids, _, _, _, _, b_row = back._flat_log()
            frame, ids, boxes, scores, probs, detected = merge_forward_backward(
                (frame, ids, boxes, scores, probs, detected, det_row),
                (self._frame - 1 - b_frame, b_ids, b_row), cfg.backward_min_shared)  # back to forward frame numbers
        self._log = []
        line_x = self.frame_size[0] * cfg.count_line_frac if cfg.count_rule != "all_tracks" else None
        limits = cfg.mean_score_limits(self.num_qualities)
        relink = cfg.relink_max_gap_frames > 0 or cfg.relink_max_overlap_frames > 0
        joining = self._positions is not None and cfg.row_merge_widths > 0
        if self._speed_free or relink or joining:
            tracks = tracks_from_log(frame, ids, boxes, scores, probs, detected, fusion=cfg.quality_fusion)
            if joining:  # before confirmation: a fruit lost behind a leaf is confirmed on all its detections
                tracks = join_same_place(tracks, self._positions, cfg.row_merge_widths, cfg.quality_fusion)
            if self._speed_free:
                tracks = self._speed_free_finish(tracks, limits)
            else:
                if relink:
                    tracks = relink_tracks(tracks, cfg, direction=self.direction)
                tracks = filter_tracks(tracks, cfg.min_track_detections, limits)
            if line_x is not None:
                tracks = mark_centre_line_crossings(tracks, self._frame, line_x)
        else:
            tracks = tracks_from_log(frame, ids, boxes, scores, probs, detected, fusion=cfg.quality_fusion,
                                     min_detections=cfg.min_track_detections,
                                     min_mean_score=limits, count_line_x=line_x,
                                     num_frames=self._frame)
        if self._positions is not None:
            tracks = mark_row_positions(tracks, self._positions, self._frame)
        self._keep(np.zeros(self._act_ids.size, bool))
        self._finished = tracks
        log.debug("tracker finished after %d frames: %d tracks", self._frame, len(tracks))
        return tracks
