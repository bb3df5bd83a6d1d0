"""Synthetic box sequences for tracker tests and benchmarks (no images).

Fruit are boxes that slide across the frame at a constant speed (the robot driving past), with
optional misses, box jitter, quality noise and false positives. The truth (fruit id per detection,
true quality) is returned beside the detections.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pepperq.types import Detections, Direction

__all__ = ["SyntheticSequence", "synthetic_sequence", "write_synthetic_capture"]


@dataclass(frozen=True)
class SyntheticSequence:
    """A synthetic run.

    Attributes:
        detections: one Detections per frame.
        fruit_ids: per frame, (N,) int64 true fruit id of each detection row, -1 for a false positive.
        fruit_quality: (F,) int64 true quality of fruit 0..F-1.
        visible: (F,) bool whether each fruit was ever detected.
        frame_size: (width, height) px.
    """

    detections: list[Detections]
    fruit_ids: list[np.ndarray]
    fruit_quality: np.ndarray
    visible: np.ndarray
    frame_size: tuple[int, int]


def synthetic_sequence(
    num_frames: int = 100,
    num_fruit: int = 40,
    speed_px: float = 8.0,
    frame_size: tuple[int, int] = (640, 480),
    direction: Direction = "right_to_left",
    box_size_px: tuple[float, float] = (40.0, 70.0),
    miss_prob: float = 0.0,
    jitter_px: float = 0.0,
    false_positives_per_frame: float = 0.0,
    quality_noise: float = 0.0,
    num_qualities: int = 3,
    seed: int = 0,
) -> SyntheticSequence:
    """Boxes moving across the frame at ``speed_px`` per frame.

    Fruit are spread along a strip ``num_frames * speed_px + width`` long so that they enter over
    the whole run; each is detected in every frame its box is fully inside the image, except with
    probability ``miss_prob``.

    Args:
        num_frames: frames to generate.
        num_fruit: fruit along the strip.
        speed_px: apparent motion per frame, px (> 0).
        frame_size: (width, height) px.
        direction: ``right_to_left`` or ``left_to_right``.
        box_size_px: (min, max) box side, px.
        miss_prob: chance a visible fruit is not detected in a frame.
        jitter_px: std-dev of Gaussian noise added to each box coordinate, px.
        false_positives_per_frame: mean number of random spurious boxes per frame (Poisson).
        quality_noise: chance a frame's quality estimate is a random other class.
        num_qualities: K.
        seed: random seed.

    Returns:
        SyntheticSequence.
    """
    if speed_px <= 0:
        raise ValueError(f"speed_px must be > 0, got {speed_px}")
    rng = np.random.default_rng(seed)
    w, h = frame_size
    strip = num_frames * speed_px + w
    size = rng.uniform(box_size_px[0], box_size_px[1], size=(num_fruit, 2))
    x0 = rng.uniform(0, strip - size[:, 0])  # left edge in strip coordinates at frame 0
    y0 = rng.uniform(0, h - size[:, 1])
    quality = rng.integers(0, num_qualities, size=num_fruit)
    sign = -1.0 if direction == "right_to_left" else 1.0
    # right_to_left: strip coordinate s maps to image x = s - t * speed (fruit far along the strip
    # enter later from the right). left_to_right mirrors it.
    dets: list[Detections] = []
    ids: list[np.ndarray] = []
    seen = np.zeros(num_fruit, bool)
    for t in range(num_frames):
        if sign < 0:
            x1 = x0 - t * speed_px
        else:
            x1 = w - (x0 + size[:, 0]) + t * speed_px
        boxes = np.stack([x1, y0, x1 + size[:, 0], y0 + size[:, 1]], axis=1)
        inside = (boxes[:, 0] >= 0) & (boxes[:, 2] <= w)
        inside &= rng.random(num_fruit) >= miss_prob
        idx = np.flatnonzero(inside)
        seen[idx] = True
        b = boxes[idx] + rng.normal(0, jitter_px, size=(idx.size, 4)) if jitter_px > 0 else boxes[idx]
        q = quality[idx].copy()
        flip = rng.random(idx.size) < quality_noise
        q[flip] = (q[flip] + rng.integers(1, max(num_qualities, 2), size=int(flip.sum()))) % num_qualities
        n_fp = int(rng.poisson(false_positives_per_frame)) if false_positives_per_frame > 0 else 0
        fp_size = rng.uniform(box_size_px[0], box_size_px[1], size=(n_fp, 2))
        fp_xy = rng.uniform(0, 1, size=(n_fp, 2)) * (np.array([w, h]) - fp_size)
        fp = np.concatenate([fp_xy, fp_xy + fp_size], axis=1)
        all_boxes = np.concatenate([b, fp]).astype(np.float32)
        all_boxes[:, [0, 2]] = np.clip(all_boxes[:, [0, 2]], 0, w)
        all_boxes[:, [1, 3]] = np.clip(all_boxes[:, [1, 3]], 0, h)
        all_boxes[:, 2:] = np.maximum(all_boxes[:, 2:], all_boxes[:, :2])
        all_q = np.concatenate([q, rng.integers(0, num_qualities, size=n_fp)])
        scores = np.concatenate([rng.uniform(0.7, 1.0, idx.size), rng.uniform(0.5, 0.8, n_fp)]).astype(np.float32)
        dets.append(Detections.from_labels(all_boxes, all_q, num_qualities, scores=scores))
        ids.append(np.concatenate([idx, np.full(n_fp, -1)]).astype(np.int64))
    return SyntheticSequence(dets, ids, quality.astype(np.int64), seen, (int(w), int(h)))


def write_synthetic_capture(
    captures, date: str, row: str, sub_region: str, seq: SyntheticSequence, direction: Direction = "right_to_left",
    frame_rate_hz: float = 15.0, quality_names: tuple[str, ...] = ("green", "mixed", "red"),
):
    """Write ``seq`` as a capture folder with ground truth only (no images), for tests and demos.

    The ground-truth count follows the simulator's rule: a fruit counts when its box centre is seen
    on both sides of the image's vertical centre line.

    Args:
        captures: captures folder.
        date, row, sub_region: where (``<captures>/<date>/<row>/<sub_region>``).
        seq: the synthetic run (its detections of fruit become the GT boxes; false positives are left out).
        direction: the manifest's direction (must match the one ``seq`` was generated with).
        frame_rate_hz: the manifest's frame rate.
        quality_names: class names for the quality indices.

    Returns:
        the sub-region folder (pathlib.Path).
    """
    import datetime as dt
    from pathlib import Path

    import pyarrow as pa

    from pepperq.capture.ground_truth import write_ground_truth
    from pepperq.capture.manifest import Manifest, write_manifest

    folder = Path(captures) / date / row / sub_region
    frames, ids, boxes = [], [], []
    for f, (d, fid) in enumerate(zip(seq.detections, seq.fruit_ids)):
        m = fid >= 0
        frames.append(np.full(int(m.sum()), f))
        ids.append(fid[m])
        boxes.append(d.xyxy[m])
    fid = np.concatenate(ids).astype(np.int64)
    b = np.concatenate(boxes).reshape(-1, 4)
    names = np.array(quality_names, dtype=object)
    table = pa.table({
        "frame": np.concatenate(frames).astype(np.int32), "fruit_id": fid, "x1": b[:, 0], "y1": b[:, 1],
        "x2": b[:, 2], "y2": b[:, 3], "quality": names[seq.fruit_quality[fid]].astype(str),
        "visible_fraction": np.ones(fid.size, np.float32), "juvenile": np.zeros(fid.size, bool),
    })
    line = seq.frame_size[0] / 2.0
    cx = 0.5 * (b[:, 0] + b[:, 2])
    counted = [int(i) for i in np.unique(fid) if (cx[fid == i] > line).any() and (cx[fid == i] <= line).any()]
    counts = {q: int(sum(seq.fruit_quality[i] == k for i in counted)) for k, q in enumerate(quality_names)}
    gt_boxes, gt_counts = write_ground_truth(folder, table, {
        "qualities": list(quality_names), "counts": counts, "total": len(counted),
        "rule": "box centre seen on both sides of the vertical centre line",
        "fruit": [{"fruit_id": i, "quality": quality_names[seq.fruit_quality[i]]} for i in counted],
    })
    manifest = Manifest(frame_rate_hz=frame_rate_hz, frame_size=seq.frame_size, direction=direction,
                        start_time=dt.datetime.combine(dt.date.fromisoformat(date), dt.time(22), tzinfo=dt.timezone.utc), source_kind="frames",
                        source_path="frames/{index:06d}.jpg", num_frames=len(seq.detections), gt_boxes=gt_boxes,
                        gt_counts=gt_counts, qualities=tuple(quality_names))
    write_manifest(folder, manifest)
    return folder
