"""pepperq.track: the paper's tracking-via-detection counter, motion compensation and re-linking.

Public API::

    from pepperq.track import PaperTracker, Track, count_by_quality
    tracker = PaperTracker(cfg.tracker, frame_size=(w, h), direction="right_to_left", num_qualities=3)
    ids = tracker.update(dets, image=None)   # (N,) int64, -1 = not assigned
    tracks = tracker.finish()                # list[Track], sorted by track_id
    counts = count_by_quality(tracks, qualities)  # {"green": .., "mixed": .., "red": .., "total": ..}
"""

from pepperq.track.paper import PaperTracker, Track, count_by_quality, fuse_quality, greedy_match
from pepperq.track.relink import relink_tracks

__all__ = ["PaperTracker", "Track", "count_by_quality", "fuse_quality", "greedy_match", "relink_tracks"]
