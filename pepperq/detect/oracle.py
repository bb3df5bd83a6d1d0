"""A detector that reads the ground truth instead of the pixels.

The pipeline and the tracker evaluation use :class:`GroundTruthDetector` before (or instead of) a
trained model: it satisfies :class:`pepperq.types.FrameDetector` and returns, for each frame, the
ground-truth boxes visible in it, with one-hot quality probabilities. Optional, seeded noise
(box jitter, missed fruit, false positives, quality flips) imitates an imperfect detector so the
tracker can be tested against realistic input while the exact answer is still known.

Noise is drawn per frame from ``(seed, frame_index)``, so a frame gets the same detections whatever
the batch size or the order the frames are requested in.
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from pepperq.capture.ground_truth import GroundTruth
from pepperq.types import Detections, QualityClasses

__all__ = ["OracleNoise", "GroundTruthDetector"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class OracleNoise:
    """Seeded imperfections applied by :class:`GroundTruthDetector`.

    Attributes:
        box_jitter_frac: std-dev of the Gaussian noise added to each box edge, as a fraction of the
            box width (x edges) or height (y edges).
        drop_prob: probability that a visible fruit is missed in a frame.
        false_positives_per_frame: mean (Poisson) number of spurious boxes per frame.
        false_positive_size_px: (min, max) side length of a spurious box, px.
        quality_flip_prob: probability that a detection's quality is replaced by another class.
        score_range: (low, high) uniform range of true-positive scores; false positives get
            scores from (0.05, low).
        seed: base seed; each frame draws from ``(seed, frame_index)``.
    """

    box_jitter_frac: float = 0.0
    drop_prob: float = 0.0
    false_positives_per_frame: float = 0.0
    false_positive_size_px: tuple[float, float] = (20.0, 90.0)
    quality_flip_prob: float = 0.0
    score_range: tuple[float, float] = (0.7, 1.0)
    seed: int = 0

    def __post_init__(self) -> None:
        for key in ("drop_prob", "quality_flip_prob"):
            v = getattr(self, key)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"OracleNoise.{key} must be in [0, 1], got {v!r}")
        if self.box_jitter_frac < 0:
            raise ValueError(f"OracleNoise.box_jitter_frac must be >= 0, got {self.box_jitter_frac!r}")
        if self.false_positives_per_frame < 0:
            raise ValueError(
                f"OracleNoise.false_positives_per_frame must be >= 0, got {self.false_positives_per_frame!r}"
            )
        lo, hi = self.score_range
        if not 0.05 <= lo <= hi <= 1.0:
            raise ValueError(f"OracleNoise.score_range must satisfy 0.05 <= low <= high <= 1, got {self.score_range}")
        smin, smax = self.false_positive_size_px
        if not 1.0 <= smin <= smax:
            raise ValueError(f"OracleNoise.false_positive_size_px must satisfy 1 <= min <= max, got {(smin, smax)}")

    @property
    def is_noiseless(self) -> bool:
        return (
            self.box_jitter_frac == 0
            and self.drop_prob == 0
            and self.false_positives_per_frame == 0
            and self.quality_flip_prob == 0
        )


def _frame_rng(seed: int, frame_index: int) -> np.random.Generator:
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, int(frame_index) & 0xFFFFFFFF])


class GroundTruthDetector:
    """A :class:`~pepperq.types.FrameDetector` that returns a sub-region's ground-truth boxes.

    Args:
        ground_truth: the sub-region's ground truth (``pepperq.capture.ground_truth.load_ground_truth``).
        qualities: the quality classes; every quality name in ``ground_truth`` must be one of them.
        min_visible_fraction: boxes whose fruit is less visible than this are not reported
            (0 reports every visible fruit).
        noise: optional :class:`OracleNoise`; ``None`` gives exact ground truth with score 1.

    Raises:
        ValueError: a ground-truth quality is not in ``qualities``, or ``min_visible_fraction`` is
            outside [0, 1].
    """

    def __init__(
        self,
        ground_truth: GroundTruth,
        qualities: QualityClasses,
        min_visible_fraction: float = 0.0,
        noise: OracleNoise | None = None,
    ) -> None:
        if not 0.0 <= min_visible_fraction <= 1.0:
            raise ValueError(f"min_visible_fraction must be in [0, 1], got {min_visible_fraction!r}")
        self.qualities = qualities
        self.ground_truth = ground_truth
        self.min_visible_fraction = float(min_visible_fraction)
        self.noise = noise if noise is not None else OracleNoise()
        names = np.asarray(ground_truth.quality, dtype=object)
        unknown = sorted({str(q) for q in names} - set(qualities.names))
        if unknown:
            raise ValueError(
                f"ground truth has quality name(s) {unknown} not in the quality classes {list(qualities.names)}"
            )
        lookup = {n: i for i, n in enumerate(qualities.names)}
        self._quality_idx = np.fromiter((lookup[str(q)] for q in names), dtype=np.int64, count=len(names))
        self._keep = np.asarray(ground_truth.visible_fraction, np.float32) >= self.min_visible_fraction
        self.name = "ground-truth-oracle" if self.noise.is_noiseless else "ground-truth-oracle-noisy"
        digest = hashlib.sha256(
            repr((self.min_visible_fraction, self.noise, len(names), tuple(qualities.names))).encode()
        ).hexdigest()
        self.version = digest[:12]

    def detect_frame(self, frame_index: int, image_hw: tuple[int, int] | None = None) -> Detections:
        """Detections for one frame.

        Args:
            frame_index: the frame's index in the sub-region's sequence.
            image_hw: (height, width) px, used to clip boxes and place false positives; ``None``
                skips clipping and false positives.

        Returns:
            The frame's :class:`Detections` (``empty()`` when no fruit is visible).
        """
        k = len(self.qualities)
        rows = self.ground_truth.frame_rows(int(frame_index))
        rows = rows[self._keep[rows]]
        xyxy = self.ground_truth.xyxy[rows].astype(np.float32).copy()
        quality = self._quality_idx[rows].copy()
        noise = self.noise
        if noise.is_noiseless:
            return Detections.from_labels(xyxy, quality, k)

        rng = _frame_rng(noise.seed, frame_index)
        n = len(rows)
        # Always draw the same number of variates per frame so each noise kind is independent of the others.
        keep = rng.random(n) >= noise.drop_prob
        jitter = rng.normal(0.0, 1.0, size=(n, 4)).astype(np.float32)
        flip = rng.random(n) < noise.quality_flip_prob
        flip_to = rng.integers(1, max(k, 2), size=n)
        lo, hi = noise.score_range
        scores = rng.uniform(lo, hi, size=n).astype(np.float32)

        if noise.box_jitter_frac > 0 and n:
            wh = np.concatenate([xyxy[:, 2:] - xyxy[:, :2]] * 2, axis=1)
            xyxy = xyxy + jitter * noise.box_jitter_frac * wh
            xyxy = np.concatenate([np.minimum(xyxy[:, :2], xyxy[:, 2:]), np.maximum(xyxy[:, :2], xyxy[:, 2:])], 1)
        if k > 1:
            quality = np.where(flip, (quality + flip_to) % k, quality)
        xyxy, quality, scores = xyxy[keep], quality[keep], scores[keep]

        if image_hw is not None and noise.false_positives_per_frame > 0:
            h, w = image_hw
            m = int(rng.poisson(noise.false_positives_per_frame))
            smin, smax = noise.false_positive_size_px
            side = rng.uniform(smin, smax, size=(m, 2))
            x1 = rng.uniform(0.0, np.maximum(w - side[:, 0], 1.0))
            y1 = rng.uniform(0.0, np.maximum(h - side[:, 1], 1.0))
            fp = np.stack([x1, y1, x1 + side[:, 0], y1 + side[:, 1]], axis=1).astype(np.float32)
            xyxy = np.concatenate([xyxy, fp.reshape(-1, 4)])
            quality = np.concatenate([quality, rng.integers(0, k, size=m)])
            scores = np.concatenate([scores, rng.uniform(0.05, lo, size=m).astype(np.float32)])
        if image_hw is not None and len(xyxy):
            h, w = image_hw
            xyxy[:, [0, 2]] = np.clip(xyxy[:, [0, 2]], 0, w)
            xyxy[:, [1, 3]] = np.clip(xyxy[:, [1, 3]], 0, h)
            ok = (xyxy[:, 2] > xyxy[:, 0]) & (xyxy[:, 3] > xyxy[:, 1])
            xyxy, quality, scores = xyxy[ok], quality[ok], scores[ok]
        return Detections.from_labels(xyxy, quality, k, scores=scores)

    def detect_batch(self, images: Sequence[np.ndarray], frame_indices: Sequence[int]) -> list[Detections]:
        """One :class:`Detections` per frame; ``images`` give only the frame sizes.

        Raises:
            ValueError: ``images`` and ``frame_indices`` differ in length.
        """
        if len(images) != len(frame_indices):
            raise ValueError(f"got {len(images)} images but {len(frame_indices)} frame indices")
        out = []
        for image, idx in zip(images, frame_indices):
            hw = None if image is None else (int(image.shape[0]), int(image.shape[1]))
            out.append(self.detect_frame(int(idx), hw))
        return out
