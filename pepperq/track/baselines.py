"""Baseline trackers from the ``trackers`` package (SORT, ByteTrack, OC-SORT, BoT-SORT) behind our API.

:class:`BaselineTracker` has the same ``update`` / ``finish`` interface as
:class:`pepperq.track.PaperTracker`, so counting and MOT evaluation run on it unchanged. The
baselines are used as shipped (their own Kalman filters, thresholds and births); they have no start
/ stop zones, which are the paper's own device. Their tracks are counted with the same rule as the
paper tracker's (``TrackerConfig.count_rule``), so the comparison is of tracking, not of counting.
They are made by name through :mod:`pepperq.track.registry`. BoT-SORT runs with its camera-motion
compensation (``trackers``' CMC: sparse optical flow on the background, the detections masked out)
when it is given the frames (``wants_images``), as a standard CMC baseline.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from pepperq.track.building import tracks_from_log
from pepperq.track.count_rule import mark_centre_line_crossings
from pepperq.track.row_position import RowPositions, join_same_place, mark_row_positions
from pepperq.track.tracks import Track
from pepperq.types import Detections

__all__ = ["BASELINES", "IMAGE_BASELINES", "BaselineTracker"]


def _sort(frame_rate: float):
    from trackers import SORTTracker

    return SORTTracker(frame_rate=frame_rate)


def _bytetrack(frame_rate: float):
    from trackers import ByteTrackTracker

    return ByteTrackTracker(frame_rate=frame_rate)


def _ocsort(frame_rate: float):
    from trackers import OCSORTTracker

    return OCSORTTracker(frame_rate=frame_rate)


def _botsort(frame_rate: float):
    from trackers import BoTSORTTracker

    return BoTSORTTracker(frame_rate=frame_rate, enable_cmc=True)


#: Baseline name -> factory(frame_rate_hz) of the ``trackers`` object.
BASELINES: dict[str, Callable[[float], object]] = {"sort": _sort, "bytetrack": _bytetrack, "ocsort": _ocsort,
                                                    "botsort": _botsort}
#: Baselines that use the frames (camera-motion compensation).
IMAGE_BASELINES = frozenset({"botsort"})


class BaselineTracker:
    """A ``trackers`` tracker adapted to :class:`~pepperq.types.Detections` in, :class:`Track` out.

    Args:
        name: one of :data:`BASELINES`.
        frame_rate_hz: the sequence's frame rate (the baselines scale their lost-track buffer by it).
        num_qualities: K.
        quality_fusion: how a track's per-frame qualities are fused (see :func:`fuse_quality`).
        count_line_x: apply the centre-line counting rule at this x (px) to the tracks, as the
            paper tracker does with ``count_rule="centre_line"``; ``None`` counts every track.
        new_positions: makes each run's :class:`RowPositions` (e.g. ``functools.partial(RowPositions,
            direction, width)``): place tracks on the row with the frames' odometry and depth and count
            those inside the run's span, as the paper tracker does with ``count_rule="row_position"``
            (the centre-line rule where a track has no position); ``None``: not used.
        row_merge_widths: with ``new_positions``, join tracks that are one fruit by their place (see
            :func:`mark_row_positions`); 0: off.

    Raises:
        ValueError: unknown name.
    """

    def __init__(self, name: str, frame_rate_hz: float = 15.0, num_qualities: int = 3,
                 quality_fusion: str = "majority", count_line_x: float | None = None,
                 new_positions: Callable[[], RowPositions] | None = None, row_merge_widths: float = 0.0) -> None:
        if name not in BASELINES:
            raise ValueError(f"unknown baseline tracker {name!r}; expected one of {sorted(BASELINES)}")
        import supervision as sv  # the trackers package's detection type

        self._sv = sv
        self.name = name
        self.frame_rate_hz = float(frame_rate_hz)
        self.num_qualities = int(num_qualities)
        self.quality_fusion = quality_fusion
        self.count_line_x = count_line_x
        self._new_positions = new_positions
        self.row_merge_widths = float(row_merge_widths)
        self.wants_images = name in IMAGE_BASELINES
        self.reset()

    def reset(self) -> None:
        self._tracker = BASELINES[self.name](self.frame_rate_hz)
        self._frame = 0
        self._rows: list[tuple[np.ndarray, ...]] = []
        self._finished: list[Track] | None = None
        self._positions = self._new_positions() if self._new_positions is not None else None

    def update(self, dets: Detections, image: np.ndarray | None = None, camera=None) -> np.ndarray:
        """Feed one frame (the image only reaches BoT-SORT's CMC; odometry only the row-position counting
        rule); returns (N,) int64 track id per detection row, -1 when unassigned."""
        if self._finished is not None:
            raise RuntimeError(f"{self.name}: update() called after finish()")
        frame = self._frame
        self._frame += 1
        if self._positions is not None:
            self._positions.add(frame, camera)
        n = len(dets)
        out = np.full(n, -1, np.int64)
        sv_dets = self._sv.Detections(
            xyxy=dets.xyxy.astype(np.float32).reshape(-1, 4),
            confidence=dets.scores.astype(np.float32),
            data={"row": np.arange(n)},
        )
        res = self._tracker.update(sv_dets, image) if self.wants_images else self._tracker.update(sv_dets)
        if len(res) == 0:
            return out
        rows = np.asarray(res.data["row"], np.int64)
        tid = np.asarray(res.tracker_id, np.int64)
        ok = tid >= 0
        rows, tid = rows[ok], tid[ok]
        out[rows] = tid
        if rows.size:
            self._rows.append((np.full(rows.size, frame, np.int64), tid, dets.xyxy[rows], dets.scores[rows],
                               dets.quality_probs[rows]))
        return out

    def finish(self) -> list[Track]:
        """All tracks of the run, sorted by id (missed frames inside a track filled as not detected)."""
        if self._finished is None:
            if self._rows:
                f, i, b, s, p = (np.concatenate(c) for c in zip(*self._rows))
                self._finished = tracks_from_log(f, i, b, s, p, np.ones(f.size, bool), fusion=self.quality_fusion)
            else:
                self._finished = []
            if self.count_line_x is not None:
                self._finished = mark_centre_line_crossings(self._finished, self._frame, self.count_line_x)
            if self._positions is not None:
                joined = join_same_place(self._finished, self._positions, self.row_merge_widths, self.quality_fusion)
                self._finished = mark_row_positions(joined, self._positions, self._frame)
        return self._finished
