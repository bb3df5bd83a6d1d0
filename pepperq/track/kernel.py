"""The paper tracker's per-frame association, compiled with Numba.

One call does what the tracker's inner loop needs for a frame: the IoU matrix, the greedy stage-1
pairs (highest IoU first, accepted while > gamma_dt), the update of the matched tracks, the unseen
counters, and the stage-2 test of the left-over detections (IoU > gamma_merge or boundary measure
S = Area(T & D) / Area(D) > gamma_bndry against any active track at its updated box).

Why compiled: with ~30 boxes a frame the arithmetic is tiny and numpy's per-call overhead
(~1-3 us per array operation, ~40 operations a frame) was most of the tracker's time. The numpy
formulation (:func:`~pepperq.track.paper.greedy_match` over :func:`~pepperq.track.boxes.iou_matrix`
and :func:`~pepperq.track.boxes.containment_matrix`) is the reference tests/track/test_kernel.py
compares this with.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["associate"]


@njit(cache=True, nogil=True)
def associate(
    track_boxes: np.ndarray,
    track_areas: np.ndarray,
    track_unseen: np.ndarray,
    xyxy: np.ndarray,
    scores: np.ndarray,
    min_score: float,
    sign: float,
    start_u: float,
    stop_u: float,
    min_match_iou: float,
    merge_iou: float,
    boundary_containment: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Candidate filtering, stage 1 and stage 2 of one frame. Updates the track arrays in place.

    Args:
        track_boxes: (M, 4) float32 active tracks' boxes; matched rows take their detection's box.
        track_areas: (M,) float32 their areas; updated with the boxes.
        track_unseen: (M,) int64 consecutive misses; +1 for every track, then 0 for matched ones.
        xyxy: (N, 4) float32 the frame's detections.
        scores: (N,) their fruit scores; below ``min_score`` a detection takes no part.
        min_score: see above.
        sign, start_u, stop_u: the zones on u = sign * (x1 + x2) (twice the centre x, growing along
            the travel): a detection with u >= stop_u (Z_stop) takes no part; one with
            u <= start_u (Z_start) may match but never starts a track.
        min_match_iou: gamma_dt (a pair is accepted when IoU > it, strictly).
        merge_iou: gamma_merge.
        boundary_containment: gamma_bndry.

    Returns:
        (track_row, det_of_track, born, candidate): (N,) int64 row of the track each detection was matched
        to, or -1; (M,) int64 the detection each track was matched to, or -1; (N,) bool the detection
        starts a new track (a candidate outside Z_start that is unmatched and explained by no track);
        (N,) bool the detection takes part (score at least ``min_score``, outside Z_stop).
    """
    m = track_boxes.shape[0]
    n = xyxy.shape[0]
    track_row = np.empty(n, np.int64)
    det_of_track = np.empty(m, np.int64)
    born = np.empty(n, np.bool_)
    cand = np.empty(n, np.bool_)
    u = np.empty(n, np.float64)
    areas = np.empty(n, np.float32)
    for j in range(n):
        track_row[j] = -1
        born[j] = False
        u[j] = sign * (xyxy[j, 0] + xyxy[j, 2])
        cand[j] = scores[j] >= min_score and u[j] < stop_u
        areas[j] = (xyxy[j, 2] - xyxy[j, 0]) * (xyxy[j, 3] - xyxy[j, 1])
    for i in range(m):
        det_of_track[i] = -1
        track_unseen[i] += 1
    if m > 0 and n > 0:
        # Candidate pairs in row-major order, so that a stable sort breaks ties as the literal
        # loop's row-major argmax does.
        n_pairs = 0
        pr = np.empty(m * n, np.int64)
        pc = np.empty(m * n, np.int64)
        pv = np.empty(m * n, np.float64)
        for i in range(m):
            ax1, ay1, ax2, ay2 = track_boxes[i, 0], track_boxes[i, 1], track_boxes[i, 2], track_boxes[i, 3]
            for j in range(n):
                if not cand[j]:
                    continue
                w = min(ax2, xyxy[j, 2]) - max(ax1, xyxy[j, 0])
                if w <= 0:
                    continue
                h = min(ay2, xyxy[j, 3]) - max(ay1, xyxy[j, 1])
                if h <= 0:
                    continue
                inter = np.float64(w) * np.float64(h)  # float64, as the numpy reference computes IoU
                iou = inter / (np.float64(track_areas[i]) + areas[j] - inter)  # inter > 0: so is the union
                if iou > min_match_iou:
                    pr[n_pairs] = i
                    pc[n_pairs] = j
                    pv[n_pairs] = iou
                    n_pairs += 1
        if n_pairs:
            order = np.argsort(-pv[:n_pairs], kind="mergesort")
            for p in order:
                i = pr[p]
                j = pc[p]
                if det_of_track[i] >= 0 or track_row[j] >= 0:
                    continue
                det_of_track[i] = j
                track_row[j] = i
                for c in range(4):
                    track_boxes[i, c] = xyxy[j, c]
                track_areas[i] = areas[j]
                track_unseen[i] = 0
    for j in range(n):
        if not cand[j] or track_row[j] >= 0 or u[j] <= start_u:
            continue
        explained = False
        bx1, by1, bx2, by2 = xyxy[j, 0], xyxy[j, 1], xyxy[j, 2], xyxy[j, 3]
        for i in range(m):
            w = min(track_boxes[i, 2], bx2) - max(track_boxes[i, 0], bx1)
            if w <= 0:
                continue
            h = min(track_boxes[i, 3], by2) - max(track_boxes[i, 1], by1)
            if h <= 0:
                continue
            inter = np.float64(w) * np.float64(h)
            if (inter / (np.float64(track_areas[i]) + areas[j] - inter) > merge_iou
                    or inter / np.float64(areas[j]) > boundary_containment):
                explained = True
                break
        born[j] = not explained
    return track_row, det_of_track, born, cand
