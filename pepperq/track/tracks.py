"""A tracked fruit (:class:`Track`) and the fusion of its per-frame qualities into one.

A tracker's run ends as a list of :class:`Track` objects (built by :mod:`pepperq.track.building`);
the counting rule (:mod:`pepperq.track.count_rule`) and every metric read them.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

__all__ = ["Track", "fuse_quality"]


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
        row_x_m: where along the row the fruit is, m, in the capture's odometry coordinate (``x_m`` of
            ``odometry.csv``, growing towards the image's right edge), when the ``row_position`` rule
            placed it (:func:`pepperq.track.count_rule.mark_row_positions`); else ``None``.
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
    row_x_m: float | None = None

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

    # Cached: a run's finish() reads these for every track several times (confirmation, run speed, the
    # counting line), and a Track's arrays are never changed in place (a changed track is a new Track).
    @cached_property
    def num_detections(self) -> int:
        """Number of frames in which the track was matched to a detection."""
        return int(self.detected.sum())

    @cached_property
    def detected_frames(self) -> np.ndarray:
        """(D,) int64 the frames in which the track was matched to a detection."""
        return self.frames[self.detected]

    @cached_property
    def detected_xyxy(self) -> np.ndarray:
        """(D, 4) float32 the matched detections' boxes, px."""
        return self.xyxy[self.detected]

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
