"""Motion estimation for the tracker (beyond the paper): where each track should be in this frame.

The robot drives along the row, so between two frames the scene shifts; the tracker moves every
active track by its predicted shift before the IoU test, so a track still overlaps its fruit when the
robot is fast, the frame rate low, or a fruit was missed for a few frames. The sources
(``TrackerConfig.motion``):

* ``phase``: :class:`ImageShiftEstimator`, whole-image phase correlation (the first version). It
  measures what dominates the image (background, near leaves), not the fruit.
* ``detections``: :func:`pepperq.track.shift.shift_modes`, the shift the detections themselves vote for.
* ``flow``: :func:`box_flow`, sparse Lucas-Kanade flow of corner points inside each track's box: each
  track gets its own shift, so parallax (near fruit move faster) is measured, not modelled.
* ``odometry``: :func:`odometry_shifts`, ``f * camera travel / depth at the track's box`` from the
  capture's odometry and depth frames (:class:`CameraMotion`), as PATHoBot does.

:class:`TrackMotion` holds a run's state and combines them (see its docstring).
"""

from __future__ import annotations

import logging

import cv2
import numpy as np

from pepperq.track.shift import shift_modes
from pepperq.types import CameraMotion

__all__ = ["CameraMotion", "ImageShiftEstimator", "TrackMotion", "box_flow", "box_sample_grid", "depth_at_boxes",
           "estimate_shift", "median_valid", "odometry_shifts"]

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


# ---------------------------------------------------------------------------------------------- odometry
def depth_at_boxes(depth: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(M,) median valid depth (m) over a 5 x 5 grid inside the middle half of each box; NaN where none.

    The middle half and the median keep a leaf across a box's edge from setting its depth.
    """
    if boxes.shape[0] == 0:
        return np.full(0, np.nan)
    ys, xs = box_sample_grid(boxes, *depth.shape)
    return median_valid(depth[ys[:, :, None], xs[:, None, :]].reshape(boxes.shape[0], -1))


def box_sample_grid(boxes: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(M, 5) rows and (M, 5) columns of a 5 x 5 grid inside the middle half of each box, clipped to the
    image (the samples of :func:`depth_at_boxes`)."""
    t = (np.arange(5) + 0.5) / 5.0 * 0.5 + 0.25
    cx = boxes[:, 0:1] + (boxes[:, 2:3] - boxes[:, 0:1]) * t[None, :]
    cy = boxes[:, 1:2] + (boxes[:, 3:4] - boxes[:, 1:2]) * t[None, :]
    xs = np.clip(np.rint(cx).astype(np.int64), 0, width - 1)
    ys = np.clip(np.rint(cy).astype(np.int64), 0, height - 1)
    return ys, xs


def median_valid(samples: np.ndarray) -> np.ndarray:
    """(M,) the median of each row's finite, positive samples; NaN for a row with none. (np.nanmedian is
    ~40x slower on many small rows: here the row is sorted with the invalid ones last.)"""
    samples = np.array(samples, np.float64)  # a copy: sorted in place below
    out = np.full(samples.shape[0], np.nan)
    samples[~np.isfinite(samples) | (samples <= 0)] = np.inf
    samples.sort(axis=1)
    k = np.isfinite(samples).sum(axis=1)
    rows = np.flatnonzero(k > 0)
    out[rows] = 0.5 * (samples[rows, (k[rows] - 1) // 2] + samples[rows, k[rows] // 2])
    return out


def odometry_shifts(travel_m: float, focal_px: float, depth_m: np.ndarray, sign: float) -> np.ndarray:
    """(M, 2) px shift of points at depths ``depth_m`` when the camera travels ``travel_m`` along the row:
    ``sign * f * travel / Z`` horizontally (a pinhole camera moving parallel to the image plane), 0
    vertically; NaN rows where the depth is unknown."""
    z = np.asarray(depth_m, np.float64)
    dx = sign * focal_px * travel_m / z
    return np.column_stack([dx, np.zeros_like(dx)])


# ---------------------------------------------------------------------------------------------- optical flow
_LK = dict(winSize=(21, 21), maxLevel=4, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
#: Points whose forward-backward track disagrees by more than this (px) are dropped.
_FB_MAX_PX = 1.5
#: A detection mode is a candidate scene shift when it has this fraction of the best mode's boxes.
STRONG = 0.4


def _grey(image: np.ndarray) -> np.ndarray:
    if image.ndim == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.ndim == 2:
        return image if image.dtype == np.uint8 else cv2.convertScaleAbs(image)
    raise ValueError(f"image must be (H, W) or (H, W, 3), got shape {image.shape}")


def _box_points(grey: np.ndarray, boxes: np.ndarray, per_box: int) -> tuple[np.ndarray, np.ndarray]:
    """Corner points inside the middle 80 % of each box (a 3 x 3 grid where a box has no corners)."""
    h, w = grey.shape
    pts, owner = [], []
    for i, (x1, y1, x2, y2) in enumerate(boxes):
        bw, bh = x2 - x1, y2 - y1
        a, b = int(max(0, x1 + 0.1 * bw)), int(max(0, y1 + 0.1 * bh))
        c, d = int(min(w, x2 - 0.1 * bw)), int(min(h, y2 - 0.1 * bh))
        if c - a < 4 or d - b < 4:
            continue
        found = cv2.goodFeaturesToTrack(grey[b:d, a:c], per_box, 0.01, 3)
        if found is None or len(found) < 2:
            g = np.stack(np.meshgrid(np.linspace(a, c - 1, 3), np.linspace(b, d - 1, 3)), -1).reshape(-1, 2)
        else:
            g = found.reshape(-1, 2) + np.array([a, b], np.float32)
        pts.append(g.astype(np.float32))
        owner.append(np.full(len(g), i, np.int64))
    if not pts:
        return np.zeros((0, 2), np.float32), np.zeros(0, np.int64)
    return np.concatenate(pts), np.concatenate(owner)


def box_flow(previous: np.ndarray, current: np.ndarray, boxes: np.ndarray, guess: np.ndarray | None = None,
             per_box: int = 12, min_points: int = 2) -> np.ndarray:
    """Each box's shift from ``previous`` to ``current`` by sparse pyramidal Lucas-Kanade flow.

    Args:
        previous, current: grey (H, W) uint8 or BGR images of the same shape.
        boxes: (M, 4) xyxy px where the tracks were in ``previous``.
        guess: optional (M, 2) px initial shifts (the prediction), so that a large shift converges.
        per_box: corner points per box at most.
        min_points: a box needs this many points that passed the forward-backward check.

    Returns:
        (M, 2) float64 median shift of each box's points; NaN rows where the flow failed.
    """
    a, b = _grey(previous), _grey(current)
    if a.shape != b.shape:
        raise ValueError(f"images must have the same shape, got {a.shape} and {b.shape}")
    m = boxes.shape[0]
    out = np.full((m, 2), np.nan)
    pts, owner = _box_points(a, np.asarray(boxes, np.float64).reshape(-1, 4), per_box)
    if pts.shape[0] == 0:
        return out
    flags = 0
    nxt = pts.copy()
    if guess is not None:
        g = np.nan_to_num(np.asarray(guess, np.float64)[owner])
        nxt = (pts + g).astype(np.float32)
        flags = cv2.OPTFLOW_USE_INITIAL_FLOW
    # From a prediction, a shallow pyramid: at coarse levels the window is far larger than a fruit and
    # the (slower) background around it would pull the flow to its own shift.
    lk = _LK if guess is None else {**_LK, "maxLevel": 1}
    nxt, st, _ = cv2.calcOpticalFlowPyrLK(a, b, pts.reshape(-1, 1, 2), nxt.reshape(-1, 1, 2), flags=flags, **lk)
    back, st2, _ = cv2.calcOpticalFlowPyrLK(b, a, nxt, pts.reshape(-1, 1, 2).copy(),
                                            flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk)
    nxt, back = nxt.reshape(-1, 2), back.reshape(-1, 2)
    ok = (st.ravel() == 1) & (st2.ravel() == 1) & (np.linalg.norm(back - pts, axis=1) < _FB_MAX_PX)
    flow = (nxt - pts).astype(np.float64)
    for i in np.unique(owner[ok]):
        sel = ok & (owner == i)
        if sel.sum() >= min_points:
            out[i] = np.median(flow[sel], axis=0)
    return out


# ---------------------------------------------------------------------------------------------- the run's state
class TrackMotion:
    """Predicts each active track's shift for the next frame, for one tracker run.

    Every frame gives a *scene shift* ``g`` (px / frame): the detections' best-supported shift
    (:func:`~pepperq.track.shift.shift_modes`), or, for ``flow`` and ``odometry``, the median of the
    tracks' own measured shifts; without any, the last one (the robot keeps its speed). Each track
    also carries a *parallax factor* ``k`` (its measured horizontal motion over the scene's, since its
    last match): fruit nearer than the rest move faster by the ratio of the depths, and that ratio
    holds while the robot speeds up or stops, where a velocity would lag. A track's shift is, in
    order of preference: its own measured shift (flow, odometry); ``(k * g_x, g_y)`` once ``k`` is
    measured; for a young track, the detection mode (one cluster per depth layer) that lands it on a
    detection best; else ``g``.

    Args:
        source: ``"detections"``, ``"flow"``, ``"odometry"`` or ``"auto"`` (``"phase"`` and
            ``"none"`` are the tracker's own older paths).
        sign: -1 when the scene moves right to left, +1 left to right.
        frame_width: px; bounds the shifts considered.
    """

    SOURCES = ("detections", "flow", "odometry", "auto")

    def __init__(self, source: str, sign: float, frame_width: int) -> None:
        if source not in self.SOURCES:
            raise ValueError(f"TrackMotion source must be one of {self.SOURCES}, got {source!r}")
        self.source = source
        self.sign = float(sign)
        self.frame_width = int(frame_width)
        self.reset()

    def reset(self) -> None:
        self._prev_dets: np.ndarray | None = None
        self._dets_gap = 0  # frames since the last non-empty detections
        self._prev_grey: np.ndarray | None = None
        self._image_gap = 0
        self._prev_camera: CameraMotion | None = None
        self._camera_gap = 0
        self.scene: np.ndarray | None = None  # the last scene shift px / frame
        self._speeds: list[float] = []
        self.last_source = "none"  # which source gave this frame's shift (for tests and logs)

    @property
    def speed_px(self) -> float | None:
        """Median |scene shift along the travel| over the recent frames, px / frame (``None`` before any)."""
        return float(np.median(self._speeds)) if self._speeds else None

    def _modes(self, xyxy: np.ndarray) -> np.ndarray:
        if self._prev_dets is None or xyxy.shape[0] == 0 or self._prev_dets.shape[0] == 0:
            return np.zeros((0, 4))
        gap = max(self._dets_gap, 1)
        modes = shift_modes(self._prev_dets, xyxy, self.sign, 0.6 * self.frame_width * gap)
        modes[:, :2] /= gap
        return modes

    def _scene_mode(self, modes: np.ndarray) -> np.ndarray:
        """The scene shift among the detection modes: the best-supported at first, then, among the
        well-supported ones (at least 40 % of the best's boxes), the one nearest the last scene shift,
        so that the scene follows one depth layer instead of flipping between layers (which would
        make every track's parallax factor wrong by the ratio of the depths)."""
        if self.scene is None or modes.shape[0] == 1:
            return modes[0, :2].copy()
        strong = modes[modes[:, 3] >= max(2.0, STRONG * modes[0, 3])]
        return strong[int(np.argmin(np.abs(strong[:, 0] - self.scene[0])))][:2].copy()

    def _measured(self, boxes: np.ndarray, k: np.ndarray, image: np.ndarray | None,
                  camera: CameraMotion | None) -> tuple[np.ndarray | None, str]:
        """(M, 2) per-track shifts the source measures directly (NaN rows: not measured), and the source."""
        m = boxes.shape[0]
        use_odometry = self.source == "odometry" or (self.source == "auto" and camera is not None
                                                     and camera.depth_m is not None)
        if use_odometry and camera is not None and self._prev_camera is not None and self._camera_gap == 1:
            prev = self._prev_camera
            depth = prev.depth_m if prev.depth_m is not None else camera.depth_m
            if depth is not None and m:
                z = depth_at_boxes(np.asarray(depth), boxes)
                return odometry_shifts(camera.position_m - prev.position_m, camera.focal_px, z, self.sign), "odometry"
        use_flow = self.source == "flow" or (self.source == "auto" and not use_odometry)
        if use_flow and image is not None and self._prev_grey is not None and self._image_gap == 1 and m:
            grey = _grey(image)
            if grey.shape == self._prev_grey.shape:
                guess = None
                if self.scene is not None:
                    guess = np.column_stack([k * self.scene[0], np.full(m, self.scene[1])])
                return box_flow(self._prev_grey, grey, boxes, guess), "flow"
        return None, "detections"

    def predict(self, boxes: np.ndarray, k: np.ndarray, has_k: np.ndarray, xyxy: np.ndarray,
                image: np.ndarray | None = None, camera: CameraMotion | None = None) -> np.ndarray:
        """(M, 2) px shift of each active track into this frame.

        Args:
            boxes: (M, 4) the tracks' boxes as of the last frame.
            k: (M,) their parallax factors; ``has_k`` (M,) bool: measured yet.
            xyxy: (N, 4) this frame's (scored) detections.
            image: this frame's image, for ``flow`` / ``auto``.
            camera: this frame's odometry + depth, for ``odometry`` / ``auto``.
        """
        m = boxes.shape[0]
        modes = self._modes(xyxy)
        measured, used = self._measured(boxes, k, image, camera)
        scene = None
        if measured is not None:
            ok = np.isfinite(measured).all(axis=1)
            if ok.any():
                # The scene shift as a track with k = 1 would see it: each measured track over its own k.
                ratio = np.where(has_k[ok], k[ok], 1.0)
                scene = np.array([np.median(measured[ok, 0] / ratio), np.median(measured[ok, 1])])
        if scene is None and modes.shape[0]:
            scene, used = self._scene_mode(modes), "detections"
        if scene is None:
            used = "held"
        else:
            self.scene = scene
            self._speeds = (self._speeds + [abs(float(scene[0]))])[-30:]
        self.last_source = used
        self._remember(xyxy, image, camera)
        if m == 0 or self.scene is None:
            return np.zeros((m, 2)) if measured is None else np.nan_to_num(measured)
        g = self.scene
        out = np.column_stack([np.where(has_k, k, 1.0) * g[0], np.full(m, g[1])])
        young = ~has_k
        if modes.shape[0] > 1 and xyxy.shape[0] and young.any():
            # A young track (no parallax factor yet) takes the depth layer's shift that lands it on a
            # detection best; a track with a measured factor keeps its own prediction.
            out[young] = _best_mode(boxes[young], modes[:, :2], xyxy, out[young], np.zeros(int(young.sum())))
        if measured is not None:
            ok = np.isfinite(measured).all(axis=1)
            out[ok] = measured[ok]
            if used == "odometry" and ok.sum() >= 3 and xyxy.shape[0] >= 3:
                out += self._residual(boxes + np.concatenate([out, out], axis=1), xyxy)
        return out

    def _residual(self, predicted: np.ndarray, xyxy: np.ndarray) -> np.ndarray:
        """The common shift left between the odometry-predicted boxes and this frame's detections (the
        camera's yaw and pitch shake, which odometry along the row does not see), when at least three
        tracks agree on it; else 0."""
        w = float(np.median(predicted[:, 2] - predicted[:, 0]))
        modes = shift_modes(predicted, xyxy, self.sign, 0.5 * w, 1)
        if modes.shape[0] == 0 or modes[0, 3] < 3:
            return np.zeros(2)
        return modes[0, :2]

    def _remember(self, xyxy: np.ndarray, image: np.ndarray | None, camera: CameraMotion | None) -> None:
        if xyxy.shape[0]:
            self._prev_dets, self._dets_gap = np.asarray(xyxy, np.float64).copy(), 1
        else:
            self._dets_gap += 1
        if image is not None and self.source in ("flow", "auto"):
            self._prev_grey, self._image_gap = _grey(image).copy(), 1
        else:
            self._image_gap += 1
        if camera is not None:
            self._prev_camera, self._camera_gap = camera, 1
        else:
            self._camera_gap += 1


def _best_mode(boxes: np.ndarray, modes: np.ndarray, xyxy: np.ndarray, default: np.ndarray,
               margin: np.ndarray) -> np.ndarray:
    """For each box, the mode (shift) that moves it onto a detection with the highest IoU; the
    ``default`` row is kept unless a mode beats its own IoU by ``margin`` (per box) and reaches 0.3."""
    from pepperq.track.boxes import iou_matrix

    best = default.copy()
    own = iou_matrix(boxes + np.concatenate([default, default], axis=1), xyxy).max(axis=1)
    best_iou = np.maximum(own + margin, 0.3)
    for d in modes:
        moved = boxes + np.array([d[0], d[1], d[0], d[1]])
        iou = iou_matrix(moved, xyxy).max(axis=1)
        better = iou > best_iou
        best[better] = d
        best_iou[better] = iou[better]
    return best
