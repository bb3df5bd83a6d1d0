"""Which fruit a counter got wrong, not only by how much its total is off.

A total can hide errors that cancel: a fruit counted twice and a fruit never counted give the right
number. Matching each counted track to the ground-truth fruit its detected boxes overlap most often
splits the error into its kinds:

- ``duplicates``: counted tracks beyond the first of a fruit (a fruit counted twice is one duplicate);
- ``missed``: fruit the truth counts here with no counted track;
- ``other``: counted tracks of no fruit, or of a fruit the truth does not count here (seen too little,
  or outside the capture's stretch of row).

``counted - truth = duplicates + other - missed`` holds for every sequence. The tuning of the motion
farm's tracker settings (``pepperq.evaluate.motion_sweep.SWEEP_TRACKER``) minimised ``wrong``.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

from pepperq.capture.ground_truth import GroundTruth
from pepperq.track.boxes import iou_matrix
from pepperq.track.tracks import Track

__all__ = ["FruitErrors", "fruit_errors", "track_fruit"]


@dataclass(frozen=True)
class FruitErrors:
    """Counted tracks and truth of one or more sequences, by kind of error (see the module docstring)."""

    counted: int = 0
    truth: int = 0
    duplicates: int = 0
    missed: int = 0
    other: int = 0

    @property
    def wrong(self) -> int:
        """Fruit counted wrongly, whatever the kind."""
        return self.duplicates + self.missed + self.other

    def __add__(self, other: "FruitErrors") -> "FruitErrors":
        return FruitErrors(self.counted + other.counted, self.truth + other.truth, self.duplicates + other.duplicates,
                           self.missed + other.missed, self.other + other.other)

    def as_dict(self) -> dict[str, int]:
        return {"counted": self.counted, "truth": self.truth, "duplicates": self.duplicates, "missed": self.missed,
                "other": self.other, "wrong": self.wrong}


def track_fruit(gt: GroundTruth, tracks: Sequence[Track], min_iou: float = 0.3) -> list[int | None]:
    """Per track, the fruit id its detected boxes overlap (IoU > ``min_iou``) in the most frames; ``None``: none.
    A tie goes to the fruit the track overlapped first.

    One IoU matrix per frame, between the detected boxes of every track in that frame and the frame's truth;
    the votes are then counted in one pass over all (track, fruit) pairs.
    """
    frames, boxes, owner = [], [], []
    for i, t in enumerate(tracks):
        det = np.asarray(t.detected, bool)
        if det.any():
            frames.append(np.asarray(t.frames)[det])
            boxes.append(np.asarray(t.xyxy, np.float64)[det])
            owner.append(np.full(int(det.sum()), i))
    out: list[int | None] = [None] * len(tracks)
    if not frames:
        return out
    f_all, b_all, o_all = np.concatenate(frames), np.concatenate(boxes), np.concatenate(owner)
    order = np.argsort(f_all, kind="stable")
    f_all, b_all, o_all = f_all[order], b_all[order], o_all[order]
    starts = np.flatnonzero(np.r_[True, f_all[1:] != f_all[:-1]])
    vote_owner, vote_fruit = [], []
    for s, e in zip(starts, np.r_[starts[1:], len(f_all)]):
        rows = gt.frame_rows(int(f_all[s]))
        if rows.size == 0:
            continue
        iou = iou_matrix(b_all[s:e], gt.xyxy[rows].astype(np.float64))
        best = iou.argmax(axis=1)
        hit = iou[np.arange(e - s), best] > min_iou  # NaN boxes never vote
        vote_owner.append(o_all[s:e][hit])
        vote_fruit.append(gt.fruit_id[rows[best[hit]]])
    if not vote_owner:
        return out
    owners, fruit = np.concatenate(vote_owner), np.concatenate(vote_fruit).astype(np.int64)
    if owners.size == 0:
        return out
    # Distinct (track, fruit) pairs with their vote count and first vote (votes are in frame order).
    pairs, first, count = np.unique(np.stack([owners, fruit], axis=1), axis=0, return_index=True, return_counts=True)
    pick = np.lexsort((first, -count, pairs[:, 0]))  # per track: most votes, then earliest
    chosen = pick[np.r_[True, pairs[pick, 0][1:] != pairs[pick, 0][:-1]]]
    for track, f in pairs[chosen].tolist():
        out[track] = f
    return out


def fruit_errors(gt: GroundTruth, tracks: Iterable[Track], min_iou: float = 0.3) -> FruitErrors:
    """The counted tracks of one sequence against its truth (``gt.counted_ids``), by kind of error."""
    counted = [t for t in tracks if t.counted]
    per_fruit = Counter()
    other = 0
    for fruit in track_fruit(gt, counted, min_iou):
        if fruit is None or fruit not in gt.counted_ids:
            other += 1
        else:
            per_fruit[fruit] += 1
    return FruitErrors(
        counted=len(counted), truth=len(gt.counted_ids), duplicates=sum(n - 1 for n in per_fruit.values()),
        missed=sum(1 for f in gt.counted_ids if per_fruit[f] == 0), other=other)
