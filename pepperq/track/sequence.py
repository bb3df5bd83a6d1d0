"""The one detect -> track loop step: a sequence's frames fed to a tracker in capture order.

The nightly run (:func:`pepperq.pipeline.process_sub_region`, streaming frames from disk) and the
count evaluation (:func:`pepperq.evaluate.counting.run_tracker`, detections held in memory) both
track through :class:`SequenceRun`, so the counts the README quotes are the counts the farm gets.
"""

from __future__ import annotations

from typing import Iterable

import numpy as np

from pepperq.types import CameraMotion, Detections, Tracker

__all__ = ["SequenceRun", "track_sequence"]


class SequenceRun:
    """One tracker run over one sequence, fed frame by frame.

    A frame index skipped between two calls (a corrupt or missing frame) is fed as an empty frame: the
    tracker's frame numbers stay the capture's, and tracks age as time really passed.

    Args:
        tracker: a new tracker (:func:`pepperq.track.registry.make_tracker`).
        num_qualities: K, for the empty frames.
        use_images: pass each frame's image to the tracker (motion compensation); else ``None``.
    """

    def __init__(self, tracker: Tracker, num_qualities: int, use_images: bool = False) -> None:
        self.tracker = tracker
        self.num_qualities = int(num_qualities)
        self.use_images = bool(use_images)
        self.frames_fed = 0

    def _fill_to(self, index: int) -> None:
        for _ in range(index - self.frames_fed):
            self.tracker.update(Detections.empty(self.num_qualities))
        self.frames_fed = max(self.frames_fed, index)

    def step(self, index: int, dets: Detections, image: np.ndarray | None = None,
             camera: CameraMotion | None = None) -> np.ndarray:
        """Feed frame ``index`` (with its odometry + depth ``camera`` when the capture has them); returns
        (N,) int64 track id per detection row, -1 when unassigned.

        Raises:
            ValueError: ``index`` is not after the previous frame's.
        """
        if index < self.frames_fed:
            raise ValueError(f"frame {index} comes after frame {self.frames_fed - 1}: frames must be in order")
        self._fill_to(index)
        image = image if self.use_images else None
        ids = self.tracker.update(dets, image) if camera is None else self.tracker.update(dets, image, camera)
        self.frames_fed = index + 1
        return ids

    def finish(self, num_frames: int | None = None) -> list:
        """Close the run (after feeding frames up to ``num_frames`` as empty, when given); returns the tracks."""
        if num_frames is not None:
            self._fill_to(num_frames)
        return self.tracker.finish()


def track_sequence(
    frames: Iterable[tuple],
    tracker: Tracker,
    num_qualities: int,
    use_images: bool = False,
    num_frames: int | None = None,
) -> list:
    """Track a whole sequence: ``(frame index, detections, image or None)`` in order -> the tracks.

    Args:
        frames: the sequence's frames in capture order (indices may skip: those frames are empty):
            ``(index, detections, image or None)``, or with a fourth item, the frame's
            :class:`~pepperq.types.CameraMotion` (or ``None``).
        tracker: a new tracker.
        num_qualities: K.
        use_images: pass the images to the tracker (motion compensation).
        num_frames: the sequence's length; frames after the last given are fed empty.

    Returns:
        ``tracker.finish()``: the tracks, sorted by id.
    """
    run = SequenceRun(tracker, num_qualities, use_images)
    for item in frames:
        run.step(*item)
    return run.finish(num_frames)
