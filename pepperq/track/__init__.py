"""pepperq.track: the paper's tracking-via-detection counter, motion compensation and re-linking.

Public API::

    from pepperq.track import PaperTracker, Track, count_by_quality
    tracker = PaperTracker(cfg.tracker, frame_size=(w, h), direction="right_to_left", num_qualities=3)
    ids = tracker.update(dets, image=None)   # (N,) int64, -1 = not assigned
    tracks = tracker.finish()                # list[Track], sorted by track_id
    counts = count_by_quality(tracks, qualities)  # {"green": .., "mixed": .., "red": .., "total": ..}

``count_by_quality`` counts the tracks whose ``counted`` flag is set: with the default
``TrackerConfig.count_rule = "centre_line"`` only tracks whose centre crosses the image's vertical
centre line during the run (so contiguous sub-regions of a row never count a fruit twice, which is
also the simulator's ground-truth rule); ``"all_tracks"`` is the paper's count of every track.
Modules: :mod:`~pepperq.track.paper` (the tracker), :mod:`~pepperq.track.tracks` (a track and its
quality fusion), :mod:`~pepperq.track.building` (tracks from a tracker's log),
:mod:`~pepperq.track.count_rule` (what is counted), :mod:`~pepperq.track.motion` (image shift),
:mod:`~pepperq.track.relink` (offline gap closing), :mod:`~pepperq.track.baselines` (SORT,
ByteTrack, OC-SORT adapters), :mod:`~pepperq.track.registry` (trackers by name),
:mod:`~pepperq.track.sequence` (the one loop feeding a sequence to a tracker). The commands that
evaluate and tune the tracker are in :mod:`pepperq.evaluate.cli`.
"""

from pepperq.track.count_rule import count_by_quality
from pepperq.track.paper import PaperTracker, greedy_match
from pepperq.track.tracks import Track, fuse_quality
from pepperq.track.relink import relink_tracks

__all__ = ["PaperTracker", "Track", "count_by_quality", "fuse_quality", "greedy_match", "relink_tracks"]
