"""A detector that reads the ground truth instead of the pixels, and pepperq's one detection-noise model.

The pipeline and the tracker evaluation use :class:`GroundTruthDetector` before (or instead of) a
trained model: it satisfies :class:`pepperq.types.FrameDetector` and returns, for each frame, the
ground-truth boxes visible in it, with one-hot quality probabilities.

:class:`DetectionNoise` with :func:`degrade_detections` imitates an imperfect detector (box jitter,
missed fruit, persistent false positives, quality flips, scores) so the tracker can be tested
against realistic input while the exact answer is still known. It is the ``gt-noisy`` stand-in of
count evaluation and tracker tuning (``pepperq.evaluate.counting`` re-exports it), and a noisy
:class:`GroundTruthDetector` applies the very same draws: a whole sub-region is degraded at once
from one seed, because false positives live for several frames; the detector keeps the result, so
a frame gets the same detections whatever the batch size or the order frames are asked for.
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from pepperq.capture.ground_truth import GroundTruth
from pepperq.types import Detections, QualityClasses

__all__ = ["DetectionNoise", "GroundTruthDetector", "degrade_detections", "scene_shift_from_gt"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DetectionNoise:
    """How :func:`degrade_detections` turns ground-truth boxes into a detector stand-in.

    The one noise model of pepperq: the ``gt-noisy`` detections of ``pepperq evaluate-counts`` /
    ``tune-tracker`` and a noisy :class:`GroundTruthDetector` both draw from it.

    Attributes:
        jitter_frac: std-dev of each box edge's noise, as a fraction of the box width / height.
        drop_prob: chance a true box is missed in a frame.
        false_positives_per_frame: mean (Poisson) number of spurious boxes per frame.
        fp_score_range: their fruit scores, uniform (some fall under the tracker's min_score).
        fp_mean_frames: mean number of consecutive frames a false positive persists.
        score_range: fruit scores of true detections, uniform.
        quality_flip_prob: chance a detection's quality is a random other class.
        quality_confidence: probability mass on the reported class (the rest spread evenly);
            above 0.5 so the reported class stays the most probable one.

    Raises:
        ValueError: a setting is out of range (the message names it and what it got).
    """

    jitter_frac: float = 0.04
    drop_prob: float = 0.1
    false_positives_per_frame: float = 0.1
    fp_score_range: tuple[float, float] = (0.3, 0.75)
    fp_mean_frames: float = 3.0
    score_range: tuple[float, float] = (0.6, 1.0)
    quality_flip_prob: float = 0.1
    quality_confidence: float = 0.8

    def __post_init__(self) -> None:
        for key in ("drop_prob", "quality_flip_prob"):
            v = getattr(self, key)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"DetectionNoise.{key} must be in [0, 1], got {v!r}")
        if not self.jitter_frac >= 0:
            raise ValueError(f"DetectionNoise.jitter_frac must be >= 0, got {self.jitter_frac!r}")
        if not self.false_positives_per_frame >= 0:
            raise ValueError(
                f"DetectionNoise.false_positives_per_frame must be >= 0, got {self.false_positives_per_frame!r}"
            )
        if not self.fp_mean_frames >= 1:
            raise ValueError(f"DetectionNoise.fp_mean_frames must be >= 1, got {self.fp_mean_frames!r}")
        for key in ("score_range", "fp_score_range"):
            lo, hi = getattr(self, key)
            if not 0.0 <= lo <= hi <= 1.0:
                raise ValueError(f"DetectionNoise.{key} must satisfy 0 <= low <= high <= 1, got {(lo, hi)}")
        if not 0.5 < self.quality_confidence <= 1.0:
            raise ValueError(f"DetectionNoise.quality_confidence must be in (0.5, 1], got {self.quality_confidence!r}")


def degrade_detections(
    dets: Sequence[Detections],
    frame_size: tuple[int, int],
    noise: DetectionNoise = DetectionNoise(),
    seed: int = 0,
    scene_shift_px: float = 0.0,
) -> list[Detections]:
    """A detector stand-in: jittered, dropped, spurious and mis-graded copies of clean detections.

    False positives behave like a detector firing on a leaf: each appears at a random place, lives
    for Geometric(1 / fp_mean_frames) >= 1 frames (``fp_mean_frames`` on average) and moves with the
    scene (``scene_shift_px`` per frame, with the same jitter as true boxes).

    All draws come from one generator in a fixed order, frame after frame, so a seed always gives
    the same sequence (the tracker-tuning results depend on it: do not reorder the draws).

    Args:
        dets: clean per-frame detections (e.g. :func:`pepperq.evaluate.counting.gt_detections`).
        frame_size: (width, height) px; boxes are clipped to it.
        noise: the degradation.
        seed: random seed (deterministic output).
        scene_shift_px: apparent horizontal motion per frame, px (negative for right_to_left).

    Returns:
        list of per-frame :class:`Detections`, same length.
    """
    rng = np.random.default_rng(seed)
    w, h = frame_size
    out = []
    all_sizes = np.concatenate([d.xyxy[:, 2:] - d.xyxy[:, :2] for d in dets]) if dets else np.zeros((0, 2))
    typical = np.median(all_sizes, axis=0) if all_sizes.size else np.array([40.0, 40.0])
    k = dets[0].num_qualities if dets else 1
    fp_boxes = np.zeros((0, 4))
    fp_life = np.zeros(0, np.int64)
    fp_q = np.zeros(0, np.int64)
    fp_s = np.zeros(0)
    for d in dets:
        keep = rng.random(len(d)) >= noise.drop_prob
        b = d.xyxy[keep].astype(np.float64)
        wh = b[:, 2:] - b[:, :2]
        b = b + rng.normal(0.0, noise.jitter_frac, size=b.shape) * np.concatenate([wh, wh], axis=1)
        q = d.quality[keep]
        # Persistent false positives: age the living ones, then spawn new ones.
        fp_boxes = fp_boxes + np.array([scene_shift_px, 0.0, scene_shift_px, 0.0])
        alive = (fp_life > 0) & (fp_boxes[:, 2] > 0) & (fp_boxes[:, 0] < w)
        fp_boxes, fp_life, fp_q, fp_s = fp_boxes[alive], fp_life[alive], fp_q[alive], fp_s[alive]
        n_new = int(rng.poisson(noise.false_positives_per_frame)) if noise.false_positives_per_frame > 0 else 0
        new_wh = typical * rng.uniform(0.6, 1.4, size=(n_new, 2))
        new_xy = rng.uniform(0, 1, size=(n_new, 2)) * np.maximum(np.array([w, h]) - new_wh, 1)
        fp_boxes = np.concatenate([fp_boxes, np.concatenate([new_xy, new_xy + new_wh], axis=1)])
        fp_life = np.concatenate([fp_life, rng.geometric(1.0 / noise.fp_mean_frames, size=n_new)])
        fp_q = np.concatenate([fp_q, rng.integers(0, k, size=n_new)])
        fp_s = np.concatenate([fp_s, rng.uniform(*noise.fp_score_range, size=n_new)])
        fwh = fp_boxes[:, 2:] - fp_boxes[:, :2]
        fb = fp_boxes + rng.normal(0.0, noise.jitter_frac, size=fp_boxes.shape) * np.concatenate([fwh, fwh], axis=1)
        fp_life = fp_life - 1
        b = np.concatenate([b, fb])
        q = np.concatenate([q, fp_q])
        if k > 1:
            flip = rng.random(q.size) < noise.quality_flip_prob
            q[flip] = (q[flip] + rng.integers(1, k, size=int(flip.sum()))) % k
            probs = np.full((q.size, k), (1.0 - noise.quality_confidence) / (k - 1), np.float32)
            probs[np.arange(q.size), q] = noise.quality_confidence
        else:
            probs = np.ones((q.size, 1), np.float32)
        scores = np.concatenate([rng.uniform(*noise.score_range, size=int(keep.sum())), fp_s]).astype(np.float32)
        b[:, [0, 2]] = np.clip(b[:, [0, 2]], 0, w)
        b[:, [1, 3]] = np.clip(b[:, [1, 3]], 0, h)
        b[:, 2:] = np.maximum(b[:, 2:], b[:, :2])
        out.append(Detections(b.astype(np.float32), scores, probs))
    return out


def scene_shift_from_gt(gt: GroundTruth) -> float:
    """Median horizontal displacement per frame of the ground-truth fruit boxes, px (signed)."""
    if gt.frame.size < 2:
        return 0.0
    order = np.lexsort((gt.frame, gt.fruit_id))
    fid, frame = gt.fruit_id[order], gt.frame[order]
    cx = 0.5 * (gt.xyxy[order, 0] + gt.xyxy[order, 2])
    same = (fid[1:] == fid[:-1]) & (frame[1:] == frame[:-1] + 1)
    if not same.any():
        return 0.0
    return float(np.median((cx[1:] - cx[:-1])[same]))


class GroundTruthDetector:
    """A :class:`~pepperq.types.FrameDetector` that returns a sub-region's ground-truth boxes.

    Args:
        ground_truth: the sub-region's ground truth (``pepperq.capture.ground_truth.load_ground_truth``).
        qualities: the quality classes; every quality name in ``ground_truth`` must be one of them.
        min_visible_fraction: boxes whose fruit is less visible than this are not reported
            (0 reports every visible fruit).
        noise: optional :class:`DetectionNoise`; ``None`` gives exact ground truth with score 1.
        seed: seed of the noise (the same seed gives the same detections as
            ``degrade_detections(..., seed=seed)`` on the clean ground-truth detections).
        frame_size: (width, height) px; needed with ``noise`` when frames come without images.
        num_frames: frames in the sub-region (default: up to the last ground-truth frame); frames
            asked for beyond it extend the sequence without changing earlier frames.

    Raises:
        ValueError: a ground-truth quality is not in ``qualities``, or ``min_visible_fraction`` is
            outside [0, 1].
    """

    def __init__(
        self,
        ground_truth: GroundTruth,
        qualities: QualityClasses,
        min_visible_fraction: float = 0.0,
        noise: DetectionNoise | None = None,
        seed: int = 0,
        frame_size: tuple[int, int] | None = None,
        num_frames: int | None = None,
    ) -> None:
        if not 0.0 <= min_visible_fraction <= 1.0:
            raise ValueError(f"min_visible_fraction must be in [0, 1], got {min_visible_fraction!r}")
        self.qualities = qualities
        self.ground_truth = ground_truth
        self.min_visible_fraction = float(min_visible_fraction)
        self.noise = noise
        self.seed = int(seed)
        self.frame_size = None if frame_size is None else (int(frame_size[0]), int(frame_size[1]))
        self.num_frames = num_frames
        names = np.asarray(ground_truth.quality, dtype=object)
        unknown = sorted({str(q) for q in names} - set(qualities.names))
        if unknown:
            raise ValueError(
                f"ground truth has quality name(s) {unknown} not in the quality classes {list(qualities.names)}"
            )
        lookup = {n: i for i, n in enumerate(qualities.names)}
        self._quality_idx = np.fromiter((lookup[str(q)] for q in names), dtype=np.int64, count=len(names))
        self._keep = np.asarray(ground_truth.visible_fraction, np.float32) >= self.min_visible_fraction
        self._noisy: tuple[tuple[int, int], list[Detections]] | None = None
        self.name = "ground-truth-oracle" if noise is None else "ground-truth-oracle-noisy"
        key = (self.min_visible_fraction, noise, len(names), tuple(qualities.names))
        if noise is not None:
            key += (self.seed,)
        self.version = hashlib.sha256(repr(key).encode()).hexdigest()[:12]

    def _clean(self, frame_index: int) -> Detections:
        rows = self.ground_truth.frame_rows(int(frame_index))
        rows = rows[self._keep[rows]]
        return Detections.from_labels(
            self.ground_truth.xyxy[rows].astype(np.float32), self._quality_idx[rows].copy(), len(self.qualities)
        )

    def _noisy_sequence(self, frame_size: tuple[int, int], upto: int) -> list[Detections]:
        """The degraded sequence covering frame ``upto``, computed once per frame size and kept."""
        if self._noisy is not None and self._noisy[0] == frame_size and upto < len(self._noisy[1]):
            return self._noisy[1]
        gt = self.ground_truth
        n = max(upto + 1, self.num_frames or 0, int(gt.frame.max()) + 1 if gt.frame.size else 0)
        if self._noisy is not None and self._noisy[0] == frame_size:
            n = max(n, 2 * len(self._noisy[1]))  # grow geometrically when frames beyond the end are asked for
        clean = [self._clean(f) for f in range(n)]
        dets = degrade_detections(clean, frame_size, self.noise, seed=self.seed, scene_shift_px=scene_shift_from_gt(gt))
        self._noisy = (frame_size, dets)
        return dets

    def detect_frame(self, frame_index: int, image_hw: tuple[int, int] | None = None) -> Detections:
        """Detections for one frame.

        Args:
            frame_index: the frame's index (>= 0) in the sub-region's sequence.
            image_hw: (height, width) px of the frame; with noise it sets the frame size boxes are
                clipped to and false positives placed in (default: ``frame_size``).

        Returns:
            The frame's :class:`Detections` (``empty()`` when no fruit is visible).

        Raises:
            ValueError: a negative frame index, or noise without any frame size.
        """
        frame_index = int(frame_index)
        if frame_index < 0:
            raise ValueError(f"frame_index must be >= 0, got {frame_index}")
        if self.noise is None:
            return self._clean(frame_index)
        if image_hw is not None:
            frame_size = (int(image_hw[1]), int(image_hw[0]))
        elif self.frame_size is not None:
            frame_size = self.frame_size
        else:
            raise ValueError("a noisy GroundTruthDetector needs the frame size: pass images or frame_size=(w, h)")
        return self._noisy_sequence(frame_size, frame_index)[frame_index]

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
