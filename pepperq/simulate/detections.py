"""Synthetic box sequences for tracker tests and benchmarks (no images).

Fruit are boxes that slide across the frame at a constant speed (the robot driving past), with
optional misses, box jitter, quality noise and false positives. The truth (fruit id per detection,
true quality) is returned beside the detections.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pepperq.types import CameraMotion, Detections, Direction

__all__ = ["ParallaxSequence", "SyntheticSequence", "parallax_sequence", "synthetic_sequence", "write_synthetic_capture"]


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


# ------------------------------------------------------------------------------------------------ parallax
@dataclass(frozen=True)
class ParallaxSequence:
    """A synthetic run with real camera motion: fruit at their own depths seen by a pinhole camera
    moving along the row (near fruit move faster: parallax), a far background moving slowly, camera
    shake, speed that varies and stops, dropped frames; with the odometry, depth and images that
    go with it (:meth:`image`, :meth:`camera`).

    Attributes:
        detections: one Detections per frame (a dropped frame has none).
        fruit_ids: per frame, (N,) int64 true fruit id of each detection row (-1: false positive);
            fragments of one fruit (a leaf split its box) share its id.
        fruit_quality: (F,) int64 true quality.
        fruit_depth_m: (F,) depth of each fruit, m.
        true_boxes: (T, F, 4) float64 every fruit's full box in every frame, px (off-image too).
        camera_position_m: (T,) camera position along the row, m.
        shake_px: (T,) the frame's vertical camera shake, px.
        dropped: (T,) bool frames lost by the camera (no detections, image or odometry).
        focal_px: f, px.
        background_depth_m: depth of the far background, m.
        frame_size: (width, height) px.
        direction: "right_to_left" or "left_to_right".
        frame_rate_hz: the run's frame rate.
        seed: the seed the images' textures derive from.
    """

    detections: list[Detections]
    fruit_ids: list[np.ndarray]
    fruit_quality: np.ndarray
    fruit_depth_m: np.ndarray
    true_boxes: np.ndarray
    camera_position_m: np.ndarray
    shake_px: np.ndarray
    dropped: np.ndarray
    focal_px: float
    background_depth_m: float
    frame_size: tuple[int, int]
    direction: str
    frame_rate_hz: float
    seed: int

    @property
    def num_frames(self) -> int:
        return len(self.detections)

    def crossing_frames(self, line_frac: float = 0.5) -> np.ndarray:
        """(F,) the (fractional) frame at which each fruit's true centre crosses the counting line,
        interpolated between frames and extrapolated past the run's ends at the end frames' speed;
        NaN for a fruit that never reaches it (or does not move at the end)."""
        line = self.frame_size[0] * line_frac
        sign = -1.0 if self.direction == "right_to_left" else 1.0
        u = sign * (0.5 * (self.true_boxes[:, :, 0] + self.true_boxes[:, :, 2]) - line)  # grows along the travel
        t_n, f_n = u.shape
        out = np.full(f_n, np.nan)
        before = u[:-1] < 0
        after = u[1:] >= 0
        k = np.argmax(before & after, axis=0)
        hit = (before & after)[k, np.arange(f_n)]
        a, b = u[k, np.arange(f_n)], u[k + 1, np.arange(f_n)]
        out[hit] = k[hit] + (-a[hit]) / np.maximum(b[hit] - a[hit], 1e-12)
        # Not crossed inside the run: extrapolate from the end nearer the line.
        v0 = u[1] - u[0]
        v1 = u[-1] - u[-2]
        early = ~hit & (u[0] >= 0) & (v0 > 0)
        out[early] = -u[0, early] / v0[early]
        late = ~hit & (u[-1] < 0) & (v1 > 0)
        out[late] = (t_n - 1) - u[-1, late] / v1[late]
        return out

    def counted_truth(self, line_frac: float = 0.5) -> np.ndarray:
        """(F,) bool: the fruit whose true centre crosses the counting line in frames [-0.5, T - 0.5)
        (:meth:`crossing_frames`): consecutive runs of a row partition it, as the tracker's
        ``centre_line`` rule does."""
        t = self.crossing_frames(line_frac)
        return np.isfinite(t) & (t >= -0.5) & (t < self.num_frames - 0.5)

    def truth_count(self, line_frac: float = 0.5) -> int:
        return int(self.counted_truth(line_frac).sum())

    def camera(self, t: int):
        """Frame ``t``'s :class:`pepperq.types.CameraMotion` (position, focal length, depth frame),
        or ``None`` for a dropped frame."""
        if self.dropped[t]:
            return None
        return CameraMotion(float(self.camera_position_m[t]), float(self.focal_px), self.depth(t))

    def _far_to_near(self) -> np.ndarray:
        return np.argsort(-self.fruit_depth_m, kind="stable")

    def depth(self, t: int) -> np.ndarray:
        """(H, W) float32 depth frame, m: the background, with every fruit's box at its depth (near on top)."""
        w, h = self.frame_size
        out = np.full((h, w), self.background_depth_m, np.float32)
        for f in self._far_to_near():
            x1, y1, x2, y2 = np.rint(self.true_boxes[t, f]).astype(int)
            if x2 <= 0 or x1 >= w:
                continue
            out[max(y1, 0):max(min(y2, h), 0), max(x1, 0):max(min(x2, w), 0)] = self.fruit_depth_m[f]
        return out

    def image(self, t: int) -> np.ndarray | None:
        """(H, W, 3) BGR uint8 frame: a textured far background shifted by its own (small) parallax and
        shake, each fruit a textured patch of its quality's colour at its box (near on top); ``None``
        for a dropped frame."""
        import cv2

        if self.dropped[t]:
            return None
        w, h = self.frame_size
        bg, patches = _textures(self)
        sign = -1.0 if self.direction == "right_to_left" else 1.0
        bg_shift = sign * self.focal_px * self.camera_position_m[t] / self.background_depth_m
        x0 = int(round(-bg_shift)) if sign < 0 else int(round(bg.shape[1] - w - bg_shift))
        x0 = int(np.clip(x0, 0, bg.shape[1] - w))
        y0 = int(np.clip(round(20 - self.shake_px[t]), 0, bg.shape[0] - h))
        img = bg[y0:y0 + h, x0:x0 + w].copy()
        for f in self._far_to_near():
            x1, y1, x2, y2 = np.rint(self.true_boxes[t, f]).astype(int)
            if x2 - x1 < 2 or y2 - y1 < 2 or x2 <= 0 or x1 >= w:
                continue
            patch = cv2.resize(patches[f], (x2 - x1, y2 - y1), interpolation=cv2.INTER_LINEAR)
            a, b = max(x1, 0), min(x2, w)
            c, d = max(y1, 0), min(y2, h)
            if b > a and d > c:
                img[c:d, a:b] = patch[c - y1:d - y1, a - x1:b - x1]
        return img


_TEXTURE_CACHE: dict[int, tuple] = {}


def _textures(seq: ParallaxSequence):
    """The run's background strip and fruit patches (made once per sequence object, from its seed)."""
    import cv2

    key = id(seq)
    if key in _TEXTURE_CACHE and _TEXTURE_CACHE[key][0] is seq:
        return _TEXTURE_CACHE[key][1]
    rng = np.random.default_rng(seq.seed + 7919)
    w, h = seq.frame_size
    travel = seq.focal_px * abs(seq.camera_position_m[-1] - seq.camera_position_m[0]) / seq.background_depth_m
    bw = int(w + travel + 64)
    noise = rng.random((h + 40, bw)).astype(np.float32)
    grey = cv2.normalize(cv2.GaussianBlur(noise, (0, 0), 4), None, 40, 160, cv2.NORM_MINMAX)
    bg = np.stack([grey * 0.5, grey, grey * 0.6], axis=-1).astype(np.uint8)  # greenish BGR
    colours = np.array([[40, 160, 40], [40, 140, 200], [40, 40, 200]], np.float32)  # green, mixed, red (BGR)
    patches = []
    for q in seq.fruit_quality:
        n = cv2.GaussianBlur(rng.random((48, 48)).astype(np.float32), (0, 0), 2)
        n = cv2.normalize(n, None, 0.6, 1.4, cv2.NORM_MINMAX)
        patches.append(np.clip(colours[int(q) % 3][None, None, :] * n[:, :, None], 0, 255).astype(np.uint8))
    if len(_TEXTURE_CACHE) > 8:
        _TEXTURE_CACHE.clear()
    _TEXTURE_CACHE[key] = (seq, (bg, patches))
    return bg, patches


def _camera_path(num_frames: int, step_m: float, speed_variation: float, stop_fraction: float,
                 rng: np.random.Generator, period_frames: float | None = None) -> np.ndarray:
    """(T,) camera positions: a nominal step per frame, varied sinusoidally (period ``period_frames``,
    default half the run), with one stop."""
    t = np.arange(num_frames)
    phase = rng.uniform(0, 2 * np.pi)
    period = period_frames if period_frames else max(num_frames / 2.0, 1.0)
    steps = step_m * (1.0 + speed_variation * np.sin(2 * np.pi * t / period + phase))
    n_stop = int(round(stop_fraction * num_frames))
    if n_stop:
        start = int(rng.integers(num_frames // 4, max(num_frames // 4 + 1, num_frames - n_stop - num_frames // 4)))
        steps[start:start + n_stop] = 0.0
    steps[0] = 0.0
    return np.cumsum(steps)


def _split(box: np.ndarray, rng: np.random.Generator) -> list[np.ndarray]:
    """A leaf across a fruit: its two visible parts (a vertical band hidden), or one part."""
    x1, y1, x2, y2 = box
    w = x2 - x1
    if rng.random() < 0.5:
        a = rng.uniform(0.3, 0.5)
        gap = rng.uniform(0.15, 0.3)
        return [np.array([x1, y1, x1 + a * w, y2]), np.array([x1 + (a + gap) * w, y1, x2, y2])]
    keep = rng.uniform(0.5, 0.7)
    if rng.random() < 0.5:
        return [np.array([x1, y1, x1 + keep * w, y2])]
    return [np.array([x2 - keep * w, y1, x2, y2])]


def parallax_sequence(
    num_frames: int = 200,
    fruit_per_frame: float = 12.0,
    speed_fruit_widths: float = 0.5,
    fruit_width_px: float = 40.0,
    depths_m: tuple[float, ...] = (0.45, 0.6),
    depth_jitter: float = 0.03,
    focal_px: float = 500.0,
    background_depth_m: float = 3.0,
    frame_size: tuple[int, int] = (640, 480),
    direction: str = "right_to_left",
    frame_rate_hz: float = 15.0,
    speed_variation: float = 0.3,
    speed_period_s: float | None = None,
    stop_fraction: float = 0.1,
    shake_px: float = 2.0,
    drop_prob: float = 0.0,
    miss_prob: float = 0.05,
    fragment_prob: float = 0.0,
    jitter_px: float = 1.0,
    false_positives_per_frame: float = 0.0,
    num_qualities: int = 3,
    seed: int = 0,
) -> ParallaxSequence:
    """Fruit at depths ``depths_m`` past a camera moving along the row (see :class:`ParallaxSequence`).

    The nominal speed is ``speed_fruit_widths`` fruit widths per frame for a fruit at the median of
    ``depths_m`` (``fruit_width_px`` wide there); a fruit at depth Z moves and measures
    ``median / Z`` times that. The speed varies sinusoidally by +/- ``speed_variation`` and stops for
    ``stop_fraction`` of the frames.

    Args:
        num_frames: frames.
        fruit_per_frame: mean number of fruit fully in view (sets the density along the row).
        speed_fruit_widths: nominal speed, fruit widths per frame.
        fruit_width_px: a fruit's width at the median depth, px.
        depths_m: the depth layers fruit are drawn from (uniformly), m.
        depth_jitter: relative spread of depth within a layer.
        focal_px: camera focal length f, px.
        background_depth_m: depth of the far background (moves ``median / background`` times as fast).
        frame_size: (width, height) px.
        direction: "right_to_left" (the camera moves so that the scene moves left) or "left_to_right".
        frame_rate_hz: recorded (the baselines' buffers are in seconds).
        speed_variation, stop_fraction: see above.
        speed_period_s: the speed variation's period, s (at ``frame_rate_hz``); default half the run.
        shake_px: std-dev of the per-frame vertical camera shake, px (uncorrelated between frames).
        drop_prob: chance a frame is lost (no detections, image or odometry).
        miss_prob: chance a visible fruit is not detected in a frame.
        fragment_prob: chance a visible fruit's box is split by a leaf into its visible parts.
        jitter_px: std-dev of box coordinate noise, px.
        false_positives_per_frame: mean spurious boxes per frame.
        num_qualities: K.
        seed: random seed.

    Raises:
        ValueError: a non-positive speed, depth, focal length or fruit width, or a bad direction.
    """
    if speed_fruit_widths <= 0 or fruit_width_px <= 0 or focal_px <= 0 or not depths_m or min(depths_m) <= 0:
        raise ValueError("parallax_sequence: speed, fruit width, focal length and depths must be > 0")
    if direction not in ("right_to_left", "left_to_right"):
        raise ValueError(f"direction must be 'right_to_left' or 'left_to_right', got {direction!r}")
    rng = np.random.default_rng(seed)
    w, h = frame_size
    z_ref = float(np.median(depths_m))
    step_m = speed_fruit_widths * fruit_width_px * z_ref / focal_px
    pos = _camera_path(num_frames, step_m, speed_variation, stop_fraction, rng,
                       speed_period_s * frame_rate_hz if speed_period_s else None)
    fruit_m = fruit_width_px * z_ref / focal_px
    # Fruit spread along the row so that ~fruit_per_frame are in view at the reference depth.
    view_m = w * z_ref / focal_px
    lo, hi = pos[0] - 0.5 * w * max(depths_m) / focal_px - fruit_m, pos[-1] + 0.5 * w * max(depths_m) / focal_px + fruit_m
    num_fruit = max(1, int(round(fruit_per_frame * (hi - lo) / view_m)))
    xw = rng.uniform(lo, hi, num_fruit)
    z = np.asarray(depths_m, np.float64)[rng.integers(0, len(depths_m), num_fruit)]
    z = z * (1.0 + rng.uniform(-depth_jitter, depth_jitter, num_fruit))
    size_m = fruit_m * rng.uniform(0.85, 1.15, (num_fruit, 2)) * np.array([1.0, 1.4])
    cy0 = rng.uniform(0.15 * h, 0.85 * h, num_fruit)
    quality = rng.integers(0, num_qualities, num_fruit)
    shake = rng.normal(0, shake_px, num_frames) if shake_px > 0 else np.zeros(num_frames)
    dropped = rng.random(num_frames) < drop_prob
    dropped[0] = False
    sign = 1.0 if direction == "right_to_left" else -1.0  # image x grows with X - s for right_to_left
    cx = w / 2.0 + sign * focal_px * (xw[None, :] - pos[:, None]) / z[None, :]
    bw = focal_px * size_m[:, 0] / z
    bh = focal_px * size_m[:, 1] / z
    cy = cy0[None, :] + shake[:, None]
    true = np.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], axis=-1)
    dets, ids = [], []
    for t in range(num_frames):
        if dropped[t]:
            dets.append(Detections.empty(num_qualities))
            ids.append(np.zeros(0, np.int64))
            continue
        boxes = true[t]
        inside = (boxes[:, 0] >= 0) & (boxes[:, 2] <= w) & (rng.random(num_fruit) >= miss_prob)
        out_b, out_i = [], []
        for f in np.flatnonzero(inside):
            parts = _split(boxes[f], rng) if fragment_prob > 0 and rng.random() < fragment_prob else [boxes[f]]
            out_b.extend(parts)
            out_i.extend([f] * len(parts))
        b = np.array(out_b, np.float64).reshape(-1, 4)
        if jitter_px > 0 and len(b):
            b = b + rng.normal(0, jitter_px, b.shape)
        n_fp = int(rng.poisson(false_positives_per_frame)) if false_positives_per_frame > 0 else 0
        fp_wh = np.column_stack([rng.uniform(0.7, 1.3, n_fp) * fruit_width_px, rng.uniform(1.0, 1.8, n_fp) * fruit_width_px])
        fp_xy = rng.uniform(0, 1, (n_fp, 2)) * (np.array([w, h]) - fp_wh)
        all_b = np.concatenate([b, np.concatenate([fp_xy, fp_xy + fp_wh], axis=1)]).astype(np.float32)
        all_b[:, [0, 2]] = np.clip(all_b[:, [0, 2]], 0, w)
        all_b[:, [1, 3]] = np.clip(all_b[:, [1, 3]], 0, h)
        all_b[:, 2:] = np.maximum(all_b[:, 2:], all_b[:, :2] + 1)
        fid = np.array(out_i + [-1] * n_fp, np.int64)
        q = np.where(fid >= 0, quality[np.maximum(fid, 0)], rng.integers(0, num_qualities, fid.size))
        scores = np.where(fid >= 0, rng.uniform(0.7, 1.0, fid.size), rng.uniform(0.5, 0.8, fid.size)).astype(np.float32)
        dets.append(Detections.from_labels(all_b, q, num_qualities, scores=scores))
        ids.append(fid)
    return ParallaxSequence(dets, ids, quality.astype(np.int64), z, true, pos, shake, dropped, float(focal_px),
                            float(background_depth_m), (int(w), int(h)), direction, float(frame_rate_hz), int(seed))
