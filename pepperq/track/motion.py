"""Camera-motion estimation from the images alone (beyond the paper).

The robot drives along the row, so between two frames the whole scene shifts by nearly the same
amount. :class:`ImageShiftEstimator` measures that global shift with OpenCV phase correlation on
down-scaled grey images; the tracker moves every active track by it before the IoU test, so a track
still overlaps its fruit when the frame rate is low or a fruit was missed for a few frames.
"""

from __future__ import annotations

import logging

import cv2
import numpy as np

__all__ = ["ImageShiftEstimator", "estimate_shift"]

log = logging.getLogger(__name__)

#: Phase correlation runs on images down-scaled to at most this width (px): the shift is a global
#: quantity, and 160-320 px keeps it ~1 ms while staying sub-pixel accurate after re-scaling.
_WORK_WIDTH_PX = 320
#: Below this peak response the correlation is unreliable (blank or repetitive frames); the shift
#: is then reported as unknown.
_MIN_RESPONSE = 0.02


def _prepare(image: np.ndarray, scale: float) -> np.ndarray:
    if image.ndim == 3:
        grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    elif image.ndim == 2:
        grey = image
    else:
        raise ValueError(f"image must be (H, W) or (H, W, 3), got shape {image.shape}")
    if scale != 1.0:
        grey = cv2.resize(grey, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    return np.float32(grey)


def estimate_shift(previous: np.ndarray, current: np.ndarray) -> tuple[np.ndarray, float]:
    """Global translation of ``current`` relative to ``previous`` by phase correlation.

    Args:
        previous: (H, W, 3) BGR uint8 or (H, W) grey image.
        current: the next image, same shape.

    Returns:
        (shift, response): shift (2,) float64 ``(dx, dy)`` px such that a point at ``p`` in
        ``previous`` appears at ``p + shift`` in ``current``; response = correlation peak in [0, 1].

    Raises:
        ValueError: the images differ in shape or are not 2-D / 3-channel.
    """
    if previous.shape != current.shape:
        raise ValueError(f"images must have the same shape, got {previous.shape} and {current.shape}")
    width = current.shape[1]
    scale = min(1.0, _WORK_WIDTH_PX / float(width))
    a = _prepare(previous, scale)
    b = _prepare(current, scale)
    window = cv2.createHanningWindow((a.shape[1], a.shape[0]), cv2.CV_32F)
    (dx, dy), response = cv2.phaseCorrelate(a, b, window)
    return np.array([dx / scale, dy / scale], np.float64), float(response)


class ImageShiftEstimator:
    """Stateful frame-to-frame shift estimator: feed images in order, get each one's shift.

    The first image (and any image whose correlation is unreliable) gives ``None``: the caller
    then falls back to its own motion estimate.
    """

    def __init__(self) -> None:
        self._previous: np.ndarray | None = None

    def reset(self) -> None:
        self._previous = None

    def update(self, image: np.ndarray) -> np.ndarray | None:
        """Return the (2,) ``(dx, dy)`` px shift since the previous image, or ``None``."""
        previous, self._previous = self._previous, image
        if previous is None or previous.shape != image.shape:
            return None
        shift, response = estimate_shift(previous, image)
        if response < _MIN_RESPONSE:
            log.debug("phase correlation response %.3f too low; shift unknown", response)
            return None
        return shift
