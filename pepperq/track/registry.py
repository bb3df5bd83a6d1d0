"""Trackers by name: the one place a tracker is made from a name (the commands, the nightly run).

Each entry is a factory ``(cfg, frame_size=, direction=, num_qualities=, frame_rate_hz=) -> Tracker``
(:class:`pepperq.types.Tracker`). A new tracker is its own module plus one line in :data:`TRACKERS`
(or one :func:`register_tracker` call from outside the package).
"""

from __future__ import annotations

import functools
from typing import Callable

from pepperq.config import TrackerConfig
from pepperq.track.baselines import BASELINES, BaselineTracker
from pepperq.track.row_position import RowPositions
from pepperq.track.paper import PaperTracker
from pepperq.types import Direction, Tracker

__all__ = ["TRACKERS", "TrackerFactory", "make_tracker", "register_tracker", "tracker_names"]

#: ``factory(cfg, *, frame_size, direction, num_qualities, frame_rate_hz) -> Tracker``.
TrackerFactory = Callable[..., Tracker]


def _paper(cfg: TrackerConfig, *, frame_size: tuple[int, int], direction: Direction, num_qualities: int,
           frame_rate_hz: float) -> Tracker:
    del frame_rate_hz  # the paper's tracker counts in frames
    return PaperTracker(cfg, frame_size=frame_size, direction=direction, num_qualities=num_qualities)


def _baseline(name: str) -> TrackerFactory:
    def make(cfg: TrackerConfig, *, frame_size: tuple[int, int], direction: Direction, num_qualities: int,
             frame_rate_hz: float) -> Tracker:
        # The same counting rule as the paper tracker's, so a comparison is of tracking, not of counting
        # (the baselines have no start / stop zones; the direction only places tracks on the row).
        line = frame_size[0] * cfg.count_line_frac if cfg.count_rule != "all_tracks" else None
        positions = functools.partial(RowPositions, direction, frame_size[0]) if cfg.count_rule == "row_position" \
            else None
        return BaselineTracker(name, frame_rate_hz=frame_rate_hz, num_qualities=num_qualities,
                               quality_fusion=cfg.quality_fusion, count_line_x=line, new_positions=positions,
                               row_merge_widths=cfg.row_merge_widths)

    return make


#: Tracker name -> factory. ``paper`` is the paper's tracking-via-detection; the others are the
#: ``trackers`` package's SORT, ByteTrack, OC-SORT and BoT-SORT with CMC (:mod:`pepperq.track.baselines`).
TRACKERS: dict[str, TrackerFactory] = {"paper": _paper, **{name: _baseline(name) for name in BASELINES}}


def tracker_names() -> tuple[str, ...]:
    """The registered tracker names, ``paper`` first."""
    return tuple(TRACKERS)


def register_tracker(name: str, factory: TrackerFactory) -> None:
    """Add a tracker under ``name``.

    Raises:
        ValueError: ``name`` is already registered.
    """
    if name in TRACKERS:
        raise ValueError(f"tracker {name!r} is already registered")
    TRACKERS[name] = factory


def make_tracker(name: str, cfg: TrackerConfig, frame_size: tuple[int, int], direction: Direction, num_qualities: int,
                 frame_rate_hz: float = 15.0) -> Tracker:
    """A new tracker by name, for one sub-region run.

    Args:
        name: one of :func:`tracker_names`.
        cfg: the tracker settings (the baselines use only its quality fusion and counting rule).
        frame_size: (width, height) px.
        direction: the manifest's direction.
        num_qualities: K.
        frame_rate_hz: the (effective) frame rate.

    Raises:
        ValueError: an unknown name (the message lists the registered ones).
    """
    if name not in TRACKERS:
        raise ValueError(f"unknown tracker {name!r}; registered trackers: {', '.join(TRACKERS)}")
    return TRACKERS[name](cfg, frame_size=frame_size, direction=direction, num_qualities=num_qualities,
                          frame_rate_hz=frame_rate_hz)
