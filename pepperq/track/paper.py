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
  ground-truth rule. ``all_tracks`` restores the paper's behaviour.

Active tracks are held as arrays; each frame's association is one compiled call
(:mod:`pepperq.track.kernel`); per-frame history is appended as one block per frame and split into
tracks once, vectorised, in :meth:`PaperTracker.finish`.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from pepperq.config import TrackerConfig
from pepperq.track.kernel import associate
from pepperq.track.motion import ImageShiftEstimator
from pepperq.types import Detections, QualityClasses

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
]

log = logging.getLogger(__name__)

DIRECTIONS = ("right_to_left", "left_to_right")


@dataclass(frozen=True)
class Track:
    """One tracked fruit over a run.

    Attributes:
        track_id: id unique within its tracker run, from 1.
        first_frame: frame index of its first detection (the initialisation frame).
        last_frame: frame index of its last detection.
        frames: (F,) int64 consecutive frame indices first_frame..last_frame.
        xyxy: (F, 4) float32 box per frame, px (the held / predicted box on missed frames).
        detected: (F,) bool whether a detection was matched in that frame.
        scores: (F,) float32 fruit score per frame (0 where not detected).
        quality_probs: (F, K) float32 quality probabilities per frame (zeros where not detected).
        quality: fused final quality index.
        quality_votes: (K,) int64 number of detected frames whose argmax quality is each class.
        counted: whether the track counts as a fruit of this run (``TrackerConfig.count_rule``).
    """

    track_id: int
    first_frame: int
    last_frame: int
    frames: np.ndarray
    xyxy: np.ndarray
    detected: np.ndarray
    scores: np.ndarray
    quality_probs: np.ndarray
    quality: int
    quality_votes: np.ndarray
    counted: bool = True

    def __post_init__(self) -> None:
        f = self.frames.shape[0]
        if f < 1:
            raise ValueError(f"track {self.track_id}: needs at least one frame, got 0")
        for name, shape in (("xyxy", (f, 4)), ("detected", (f,)), ("scores", (f,))):
            if getattr(self, name).shape != shape:
                raise ValueError(f"track {self.track_id}: {name} must be {shape}, got {getattr(self, name).shape}")
        if self.quality_probs.ndim != 2 or self.quality_probs.shape[0] != f:
            raise ValueError(f"track {self.track_id}: quality_probs must be ({f}, K), got {self.quality_probs.shape}")

    @classmethod
    def _trusted(cls, **fields) -> "Track":
        """Build without the shape checks, for arrays the tracker made itself (finish() builds
        hundreds of tracks per run; the checked constructor was a fifth of its time)."""
        track = object.__new__(cls)
        track.__dict__.update(fields)
        return track

    @property
    def num_detections(self) -> int:
        """Number of frames in which the track was matched to a detection."""
        return int(self.detected.sum())

    @property
    def num_qualities(self) -> int:
        return int(self.quality_probs.shape[1])

    @property
    def mean_score(self) -> float:
        """Mean fruit score over the detected frames."""
        return float(self.scores[self.detected].mean())


def fuse_quality(quality_probs: np.ndarray, detected: np.ndarray, method: str = "majority") -> tuple[int, np.ndarray]:
    """Fuse per-frame quality estimates of one track into its final quality.

    Args:
        quality_probs: (F, K) per-frame quality probabilities.
        detected: (F,) bool; only detected frames vote.
        method: ``"majority"`` (the paper: most frequent per-frame argmax; ties -> larger summed
            probability, then lower index) or ``"mean_probs"`` (argmax of the mean probabilities).

    Returns:
        (quality index, (K,) int64 votes).

    Raises:
        ValueError: unknown method, or no detected frame.
    """
    probs = np.asarray(quality_probs, np.float64)[np.asarray(detected, bool)]
    k = quality_probs.shape[1]
    if probs.shape[0] == 0:
        raise ValueError("fuse_quality needs at least one detected frame")
    votes = np.bincount(probs.argmax(axis=1), minlength=k).astype(np.int64)
    summed = probs.sum(axis=0)
    if method == "majority":
        # lexsort: last key is primary -> most votes, then larger summed probability, then lower index.
        order = np.lexsort((np.arange(k), -summed, -votes))
        return int(order[0]), votes
    if method == "mean_probs":
        return int(np.argmax(summed)), votes
    raise ValueError(f"quality fusion must be 'majority' or 'mean_probs', got {method!r}")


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
        direction: str = "right_to_left",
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
        self._ids = itertools.count(1)
        self._frame = 0
        self._finished: list[Track] | None = None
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
        return np.fromiter(itertools.islice(self._ids, n), np.int64, count=n)

    def _keep(self, keep: np.ndarray) -> None:
        self._act_ids = self._act_ids[keep]
        self._act_boxes = self._act_boxes[keep]
        self._act_area = self._act_area[keep]
        self._act_unseen = self._act_unseen[keep]
        if self.cfg.motion_compensation:
            self._act_vel = self._act_vel[keep]
            self._act_has_vel = self._act_has_vel[keep]
            self._act_last_c = self._act_last_c[keep]
            self._act_last_f = self._act_last_f[keep]

    def _add_tracks(self, frame: int, boxes: np.ndarray, areas: np.ndarray) -> np.ndarray:
        n = boxes.shape[0]
        new_ids = self._new_ids(n)
        self._act_ids = np.concatenate([self._act_ids, new_ids])
        self._act_boxes = np.concatenate([self._act_boxes, boxes])
        self._act_area = np.concatenate([self._act_area, areas])
        self._act_unseen = np.concatenate([self._act_unseen, np.zeros(n, np.int64)])
        if self.cfg.motion_compensation:
            self._act_vel = np.concatenate([self._act_vel, np.zeros((n, 2))])
            self._act_has_vel = np.concatenate([self._act_has_vel, np.zeros(n, bool)])
            self._act_last_c = np.concatenate([self._act_last_c, centres_2d(boxes).astype(np.float64)])
            self._act_last_f = np.concatenate([self._act_last_f, np.full(n, frame, np.int64)])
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

    # ------------------------------------------------------------------ update
    def update(self, dets: Detections, image: np.ndarray | None = None) -> np.ndarray:
        """Process the next frame.

        Args:
            dets: the frame's detections (N may be 0); quality_probs must have K columns.
            image: the frame (H, W, 3) BGR uint8; used only when ``cfg.motion_compensation``.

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
        xyxy = dets.xyxy
        n = xyxy.shape[0]
        if frame == 0:
            out = np.full(n, -1, np.int64)
            cand = np.flatnonzero(dets.scores >= cfg.min_score)
            boxes = xyxy[cand]
            wh = boxes[:, 2:] - boxes[:, :2]
            out[cand] = self._add_tracks(frame, boxes, wh[:, 0] * wh[:, 1])
            self._log.append((frame, self._act_ids, self._act_boxes.copy(), cand, dets))
            if cfg.motion_compensation and image is not None:
                self._shift_estimator.update(image)
            return out

        if cfg.motion_compensation:
            self._predict(image)
        # Tracks in Z_stop close. Without motion prediction only frame-0 tracks can be there (a
        # matched box is a detection outside Z_stop and a held box does not move).
        if self._act_ids.size and (cfg.motion_compensation or frame == 1):
            gone = self._travel(self._act_boxes) >= self._stop_u
            if gone.any():
                self._keep(~gone)

        # Score and stop-zone filtering, stage 1 (greedy IoU association) and stage 2 (new-track
        # suppression by gamma_merge and gamma_bndry against every active track at its updated
        # box), compiled: see track/kernel.py.
        track_row, det_row, born = associate(
            self._act_boxes, self._act_area, self._act_unseen, xyxy, dets.scores, cfg.min_score,
            self._sign, self._start_u, self._stop_u, cfg.min_match_iou, cfg.merge_iou, cfg.boundary_containment)
        matched = track_row >= 0
        out = np.where(matched, self._act_ids[track_row], -1) if self._act_ids.size else track_row
        if cfg.motion_compensation and matched.any():
            self._measure_velocity(frame, track_row[matched], xyxy[matched])
        # Death after max_unseen_frames consecutive misses.
        dead = self._act_unseen >= cfg.max_unseen_frames
        if dead.any():
            keep = ~dead
            det_row = det_row[keep]
            self._keep(keep)
        if born.any():
            rest = np.flatnonzero(born)
            boxes = xyxy[rest]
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
            from pepperq.track.relink import merge_forward_backward

            back = PaperTracker(
                dataclasses.replace(cfg, backward_min_shared=0, relink_max_gap_frames=0, min_track_detections=1,
                                    min_track_mean_score=0.0, min_track_mean_score_per_quality=(),
                                    count_rule="all_tracks"),
                self.frame_size, "left_to_right" if self.direction == "right_to_left" else "right_to_left",
                self.num_qualities)
            for entry in reversed(self._log):
                back.update(entry[4])
            b_frame, b_ids, _, _, _, _, b_row = back._flat_log()
            frame, ids, boxes, scores, probs, detected = merge_forward_backward(
                (frame, ids, boxes, scores, probs, detected, det_row),
                (self._frame - 1 - b_frame, b_ids, b_row), cfg.backward_min_shared)  # back to forward frame numbers
        self._log = []
        line_x = self.frame_size[0] * cfg.count_line_frac if cfg.count_rule == "centre_line" else None
        limits = cfg.mean_score_limits(self.num_qualities)
        if cfg.relink_max_gap_frames > 0 or cfg.relink_max_overlap_frames > 0:
            from pepperq.track.relink import relink_tracks

            tracks = tracks_from_log(frame, ids, boxes, scores, probs, detected, fusion=cfg.quality_fusion)
            tracks = relink_tracks(tracks, cfg, direction=self.direction)
            tracks = filter_tracks(tracks, cfg.min_track_detections, limits)
            if line_x is not None:
                tracks = mark_centre_line_crossings(tracks, self._frame, line_x)
        else:
            tracks = tracks_from_log(frame, ids, boxes, scores, probs, detected, fusion=cfg.quality_fusion,
                                     min_detections=cfg.min_track_detections,
                                     min_mean_score=limits, count_line_x=line_x,
                                     num_frames=self._frame)
        self._keep(np.zeros(self._act_ids.size, bool))
        self._finished = tracks
        log.debug("tracker finished after %d frames: %d tracks", self._frame, len(tracks))
        return tracks


def centres_2d(xyxy: np.ndarray) -> np.ndarray:
    """(N, 4) xyxy -> (N, 2) box centres px."""
    return 0.5 * (xyxy[:, :2] + xyxy[:, 2:])


def filter_tracks(tracks: Sequence[Track], min_detections: int = 1,
                  min_mean_score: float | Sequence[float] = 0.0) -> list[Track]:
    """Tracks matched in at least ``min_detections`` frames with a mean score of at least ``min_mean_score``.

    ``min_mean_score`` is one limit, or one per quality index (a track is held to its fused quality's).
    """
    limits = np.asarray(min_mean_score, np.float64)

    def passes(t: Track) -> bool:
        limit = float(limits[t.quality] if limits.ndim else limits)
        return t.num_detections >= min_detections and (limit <= 0 or t.mean_score >= limit)

    return [t for t in tracks if passes(t)]


def tracks_from_log(
    frame: np.ndarray,
    track_id: np.ndarray,
    xyxy: np.ndarray,
    scores: np.ndarray,
    probs: np.ndarray,
    detected: np.ndarray,
    fusion: str = "majority",
    min_detections: int = 1,
    min_mean_score: float | Sequence[float] = 0.0,
    count_line_x: float | None = None,
    num_frames: int = 0,
) -> list[Track]:
    """Group per-(frame, track) rows into :class:`Track` objects.

    Rows of one track must have distinct frames. Trailing (and leading) undetected rows are dropped;
    a track with no detected row is dropped. Frames inside a track that have no row at all (e.g.
    from a baseline tracker that does not report misses) are filled with ``detected = False`` and
    the previous box.

    Args:
        frame: (R,) int64 frame per row.
        track_id: (R,) int64.
        xyxy: (R, 4) float32 px.
        scores: (R,) float32.
        probs: (R, K) float32.
        detected: (R,) bool.
        fusion: quality fusion method (see :func:`fuse_quality`).
        min_detections, min_mean_score: keep only tracks that pass :func:`filter_tracks` (the
            mean-score limit may be one per quality index).
        count_line_x: when given, set ``counted`` by :func:`mark_centre_line_crossings` with
            ``num_frames`` (over the kept tracks).
        num_frames: frames of the run (for ``count_line_x``).

    Returns:
        list[Track] sorted by track_id.
    """
    if frame.size == 0:
        return []
    order = np.lexsort((frame, track_id))
    frame, track_id, xyxy = frame[order], track_id[order], xyxy[order]
    scores, probs, detected = scores[order], probs[order], np.asarray(detected, bool)[order]
    probs = np.where(detected[:, None], probs, 0.0).astype(np.float32)
    n = track_id.size
    starts = np.flatnonzero(np.r_[True, track_id[1:] != track_id[:-1]])
    ends = np.r_[starts[1:], n]
    # Trim leading / trailing undetected rows of every track (vectorised over tracks).
    idx = np.arange(n)
    last_hit = np.maximum.reduceat(np.where(detected, idx, -1), starts)
    first_hit = -np.maximum.reduceat(np.where(detected, -idx, -(n + 1)), starts)
    ok = last_hit >= 0
    starts, ends, first_hit, last_hit = starts[ok], ends[ok], first_hit[ok], last_hit[ok] + 1
    if starts.size == 0:
        return []
    same_track = track_id[1:] == track_id[:-1]
    if np.any(same_track & (frame[1:] == frame[:-1])):  # sorted: duplicates are adjacent
        raise ValueError("a track has two rows for one frame")
    contiguous = bool(np.all((frame[1:] - frame[:-1] == 1) | ~same_track))
    if not contiguous:
        tracks = _tracks_with_gaps(frame, track_id, xyxy, scores, probs, detected, first_hit, last_hit, fusion)
        tracks = filter_tracks(tracks, min_detections, min_mean_score)
        if count_line_x is not None:
            tracks = mark_centre_line_crossings(tracks, num_frames, count_line_x)
        return tracks
    # Fuse every track's quality at once: votes per (track, class) and summed probabilities.
    k = probs.shape[1]
    lengths = last_hit - first_hit
    inside = np.cumsum(np.bincount(first_hit, minlength=n + 1) - np.bincount(last_hit, minlength=n + 1))[:-1] > 0
    rows = np.flatnonzero(inside)
    seg_start = np.cumsum(lengths) - lengths  # each track's first position in `rows`
    num = first_hit.size
    seg_of = np.repeat(np.arange(num), lengths)
    det_rows = detected[rows]
    votes = np.bincount(seg_of[det_rows] * k + probs[rows[det_rows]].argmax(axis=1),
                        minlength=num * k).reshape(num, k).astype(np.int64)
    summed = np.add.reduceat(probs[rows].astype(np.float64), seg_start, axis=0)
    n_det = votes.sum(axis=1)
    if fusion == "majority":
        quality = np.argmax(votes + summed / (n_det[:, None] + 1.0), axis=1)
    elif fusion == "mean_probs":
        quality = np.argmax(summed, axis=1)
    else:
        raise ValueError(f"quality fusion must be 'majority' or 'mean_probs', got {fusion!r}")
    keep = n_det >= min_detections
    limit = np.asarray(min_mean_score, np.float64)
    if limit.ndim:  # one limit per quality: each track is held to its fused quality's
        limit = limit[quality]
    if np.any(limit > 0):
        score_sum = np.add.reduceat(scores[rows].astype(np.float64), seg_start)
        keep &= (limit <= 0) | (score_sum / n_det >= limit)
    counted = np.ones(num, bool)
    if count_line_x is not None and keep.any():
        # The kept tracks' detected rows, grouped by track, for the centre-line rule.
        det_pos = rows[det_rows]
        det_seg = seg_of[det_rows]
        sel = keep[det_seg]
        det_pos, det_seg = det_pos[sel], det_seg[sel]
        kept_n = n_det[keep]
        d_ends = np.cumsum(kept_n)
        cx = 0.5 * (xyxy[det_pos, 0] + xyxy[det_pos, 2]).astype(np.float64)
        counted[keep] = _crosses_line(frame[det_pos], cx, d_ends - kept_n, d_ends, num_frames, count_line_x)
    first_l, last_l, quality_l, counted_l = first_hit.tolist(), last_hit.tolist(), quality.tolist(), counted.tolist()
    xyxy = np.ascontiguousarray(xyxy, np.float32)
    scores = np.ascontiguousarray(scores, np.float32)
    return [
        Track._trusted(
            track_id=int(track_id[first_l[i]]),
            first_frame=int(frame[first_l[i]]),
            last_frame=int(frame[last_l[i] - 1]),
            frames=frame[first_l[i]:last_l[i]],
            xyxy=xyxy[first_l[i]:last_l[i]],
            detected=detected[first_l[i]:last_l[i]],
            scores=scores[first_l[i]:last_l[i]],
            quality_probs=probs[first_l[i]:last_l[i]],
            quality=quality_l[i],
            quality_votes=votes[i],
            counted=counted_l[i],
        )
        for i in np.flatnonzero(keep).tolist()
    ]


def _tracks_with_gaps(frame, track_id, xyxy, scores, probs, detected, first_hit, last_hit, fusion) -> list[Track]:
    """:func:`tracks_from_log` for rows with missing frames inside a track (filled, track by track)."""
    tracks: list[Track] = []
    for s, e in zip(first_hit.tolist(), last_hit.tolist()):
        f = frame[s:e]
        first, last = int(f[0]), int(f[-1])
        if f.size != last - first + 1:
            full = np.arange(first, last + 1)
            pos = np.searchsorted(f, full, side="right") - 1  # previous row for gaps
            exact = f[pos] == full
            box = xyxy[s:e][pos]
            sc = np.where(exact, scores[s:e][pos], 0.0).astype(np.float32)
            pr = np.where(exact[:, None], probs[s:e][pos], 0.0).astype(np.float32)
            dt = np.where(exact, detected[s:e][pos], False)
            f = full
        else:
            box, sc, pr, dt = xyxy[s:e], scores[s:e], probs[s:e], detected[s:e]
        quality, votes = fuse_quality(pr, dt, fusion)
        tracks.append(
            Track(
                track_id=int(track_id[s]),
                first_frame=first,
                last_frame=last,
                frames=f.astype(np.int64),
                xyxy=np.ascontiguousarray(box, np.float32),
                detected=np.ascontiguousarray(dt, bool),
                scores=np.ascontiguousarray(sc, np.float32),
                quality_probs=np.ascontiguousarray(pr, np.float32),
                quality=quality,
                quality_votes=votes,
            )
        )
    return tracks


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
