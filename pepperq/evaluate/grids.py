"""The tracker tuning grids, as data: TrackerConfig field -> the values to try (every combination).

``pepperq tune-tracker --grid NAME`` picks one of :data:`TUNING_GRIDS`; :data:`DEFAULT_GRID` is
:func:`pepperq.evaluate.counting.tune_tracker`'s default. A new grid is one entry here.
"""

from __future__ import annotations

__all__ = ["DEFAULT_GRID", "TUNING_GRIDS"]

#: The default tuning grid (the paper tuned gamma_dt, gamma_merge, gamma_bndry; zones were set empirically).
DEFAULT_GRID: dict[str, tuple[float, ...]] = {
    "min_match_iou": (0.1, 0.2, 0.3, 0.4, 0.5),
    "merge_iou": (0.2, 0.3, 0.4, 0.5, 0.6),
    "boundary_containment": (0.3, 0.5, 0.7, 0.9),
    "start_zone_frac": (0.1, 0.2),
    "stop_zone_frac": (0.1, 0.15),
}

#: Named grids of ``pepperq tune-tracker --grid``.
TUNING_GRIDS: dict[str, dict[str, tuple[float, ...]]] = {
    # A two-point grid for smoke tests.
    "quick": {"min_match_iou": (0.3, 0.5)},
    # The paper tuned gamma_dt, gamma_merge, gamma_bndry on its train split and set the zones empirically.
    "paper": {
        "min_match_iou": (0.2, 0.3, 0.4, 0.5),
        "merge_iou": (0.3, 0.4, 0.5, 0.6),
        "boundary_containment": (0.5, 0.7, 0.9),
        "start_zone_frac": (0.1, 0.2),
        "stop_zone_frac": (0.1, 0.15),
    },
    # Beyond the paper: the same with offline re-linking and its gap / IoU.
    "extended": {
        "min_match_iou": (0.2, 0.3, 0.4),
        "merge_iou": (0.3, 0.4, 0.5),
        "boundary_containment": (0.5, 0.9),
        "start_zone_frac": (0.1, 0.2),
        "stop_zone_frac": (0.1, 0.15),
        "relink_max_gap_frames": (0, 60),
        "relink_max_distance": (0.5, 1.0, 1.5),
        "backward_min_shared": (0, 3),
    },
    # For a noisy detector: also the track-confirmation length that discards short spurious tracks.
    "noisy": {
        "min_match_iou": (0.2, 0.3),
        "merge_iou": (0.3, 0.4),
        "boundary_containment": (0.5, 0.9),
        "start_zone_frac": (0.1, 0.2),
        "stop_zone_frac": (0.15,),
        "relink_max_gap_frames": (0, 60),
        "relink_max_distance": (1.0,),
        "min_track_detections": (1, 3, 6),
        "min_track_mean_score": (0.0, 0.7),
        "backward_min_shared": (0, 3),
    },
    # For a real detector's detections (--detections model): its score threshold matters too.
    "detector": {
        "min_match_iou": (0.2, 0.3),
        "merge_iou": (0.3, 0.4),
        "boundary_containment": (0.5, 0.9),
        "start_zone_frac": (0.1, 0.2),
        "stop_zone_frac": (0.15,),
        "relink_max_gap_frames": (0, 60),
        "relink_max_distance": (1.0,),
        "min_track_detections": (3, 6, 10),
        "min_track_mean_score": (0.0, 0.7, 0.8),
        "min_score": (0.5, 0.7),
        "backward_min_shared": (0, 3),
        # A second box taking over a fruit overlapped the old track by 3-5 frames on farm 2.
        "relink_max_overlap_frames": (0, 6),
    },
    # Tuning on a farm's hand counts (tune-tracker --hand-counts): a few dozen counted sub-regions supervise only
    # totals, so few settings are searched, those a new look of the crop shifts most: the detection score limit
    # and the track confirmation limits (a farm whose fruit score lower loses partly hidden ones first). The
    # confirmation limit is speed-free, as in configs/farm.toml: 0.075 / 0.15 / 0.225 of the frames a fruit is
    # expected in view are 5 / 10 / 15 detections at the simulator's speed.
    "hand_counts": {
        # From 0.2: on a dim, orange-lit farm (bench_hand_counts --look harsh) the best point was 0.3, the old floor.
        "min_score": (0.2, 0.3, 0.4, 0.5, 0.6, 0.7),
        "min_track_visible_frac": (0.05, 0.075, 0.15, 0.225),
        "min_track_mean_score": (0.5, 0.6, 0.7, 0.8),
        "merge_iou": (0.3, 0.4),
    },
    # A second pass from a tuned config (--tracker-json): the offline re-linking's reach. The visible box of a
    # half-hidden fruit is off its centre, so the predicted position misses by more than one box size.
    "relink": {
        "relink_max_gap_frames": (30, 60, 90),
        "relink_max_distance": (1.0, 1.5, 2.0),
        "relink_max_area_ratio": (2.0, 3.0),
        "relink_max_overlap_frames": (0, 6, 12, 24),
    },
}
