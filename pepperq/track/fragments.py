"""Predicted-position gating and fragment absorption, compiled (beyond the paper).

The two association steps that follow the paper's stage 1 / stage 2 (:mod:`pepperq.track.kernel`)
when ``TrackerConfig.gate_distance`` / ``absorb_fragments`` are set; see
:meth:`pepperq.track.PaperTracker._second_chance_reference` and ``_absorb_reference`` for the numpy
formulation tests/track/test_motion_sources.py compares these with. Compiled for the same reason as
the kernel: a few boxes a frame, where numpy's per-call overhead was most of the tracker's time.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["absorb_parts", "merge_new_parts", "second_chance"]


@njit(cache=True, nogil=True)
def second_chance(track_boxes, track_areas, track_unseen, det_of_track, track_row, born, xyxy, free_det, gate):
    """Unmatched tracks take the nearest free detection (``free_det``) whose centre is within ``gate``
    track sizes of the track's (predicted) centre, within half its height vertically, of 0.5-2x its
    height; nearest pairs first. Updates every array in place."""
    m = track_boxes.shape[0]
    n = xyxy.shape[0]
    cap = m * n
    pd = np.empty(cap)
    pr = np.empty(cap, np.int64)
    pc = np.empty(cap, np.int64)
    k = 0
    for i in range(m):
        if det_of_track[i] >= 0:
            continue
        tx = 0.5 * (track_boxes[i, 0] + track_boxes[i, 2])
        ty = 0.5 * (track_boxes[i, 1] + track_boxes[i, 3])
        th = track_boxes[i, 3] - track_boxes[i, 1]
        ts = max(track_boxes[i, 2] - track_boxes[i, 0], th)
        for j in range(n):
            if not free_det[j] or track_row[j] >= 0:
                continue
            dx = 0.5 * (xyxy[j, 0] + xyxy[j, 2]) - tx
            dy = 0.5 * (xyxy[j, 1] + xyxy[j, 3]) - ty
            dh = xyxy[j, 3] - xyxy[j, 1]
            d = np.sqrt(dx * dx + dy * dy) / ts
            if d < gate and abs(dy) < 0.5 * th and dh < 2.0 * th and dh > 0.5 * th:
                pd[k] = d
                pr[k] = i
                pc[k] = j
                k += 1
    if k == 0:
        return
    order = np.argsort(pd[:k], kind="mergesort")
    for p in order:
        i = pr[p]
        j = pc[p]
        if det_of_track[i] >= 0 or track_row[j] >= 0:
            continue
        det_of_track[i] = j
        track_row[j] = i
        born[j] = False
        for c in range(4):
            track_boxes[i, c] = xyxy[j, c]
        track_areas[i] = (xyxy[j, 2] - xyxy[j, 0]) * (xyxy[j, 3] - xyxy[j, 1])
        track_unseen[i] = 0


@njit(cache=True, nogil=True)
def absorb_parts(track_boxes, track_areas, predicted, det_of_track, born, xyxy, threshold):
    """Fragment absorption (``TrackerConfig.absorb_fragments``), in place.

    1. A matched track whose detection is a part of its predicted box (the same height within 20 %,
       narrower than 80 % of it, overlapping it by 70 % of the part's width) keeps the predicted
       width, aligned on the part's nearer vertical edge (a leaf hides the other side).
    2. A would-be new track inside a matched track's box (more than ``threshold`` of its area, or
       beside it: the same top and bottom within 15 % of the height, the union at most 1.25x the
       box's width, overlapping 20 %) is another part of that fruit: no new track, the box becomes
       the union.
    """
    m = track_boxes.shape[0]
    for i in range(m):
        j = det_of_track[i]
        if j < 0:
            continue
        p0, p1, p2, p3 = predicted[i, 0], predicted[i, 1], predicted[i, 2], predicted[i, 3]
        pw = p2 - p0
        ph = p3 - p1
        dw = xyxy[j, 2] - xyxy[j, 0]
        dh = xyxy[j, 3] - xyxy[j, 1]
        ov = max(min(p2, xyxy[j, 2]) - max(p0, xyxy[j, 0]), 0.0)
        if dw < 0.8 * pw and abs(dh - ph) < 0.2 * ph and ov > 0.7 * dw:
            left = xyxy[j, 0] - p0
            right = xyxy[j, 2] - p2
            dx = left if abs(left) < abs(right) else right
            track_boxes[i, 0] = p0 + dx
            track_boxes[i, 1] = xyxy[j, 1]
            track_boxes[i, 2] = p2 + dx
            track_boxes[i, 3] = xyxy[j, 3]
            track_areas[i] = pw * dh
    n = xyxy.shape[0]
    after = track_boxes.copy()
    for j in range(n):
        if not born[j]:
            continue
        c0, c1, c2, c3 = xyxy[j, 0], xyxy[j, 1], xyxy[j, 2], xyxy[j, 3]
        area = max((c2 - c0) * (c3 - c1), 1e-9)
        best = -1
        best_v = -1.0
        # The boxes as they were after step 1 (a union made for one part does not move the next's test).
        for i in range(m):
            if det_of_track[i] < 0:
                continue
            t0, t1, t2, t3 = after[i, 0], after[i, 1], after[i, 2], after[i, 3]
            w = max(min(t2, c2) - max(t0, c0), 0.0)
            h = max(min(t3, c3) - max(t1, c1), 0.0)
            v = w * h / area
            th = t3 - t1
            if (abs(t1 - c1) < 0.15 * th and abs(t3 - c3) < 0.15 * th
                    and max(t2, c2) - min(t0, c0) <= 1.25 * (t2 - t0) and v > 0.2):
                v = max(v, 1.0)
            if v > best_v:
                best_v = v
                best = i
        if best < 0 or best_v <= threshold:
            continue
        born[j] = False
        track_boxes[best, 0] = min(track_boxes[best, 0], c0)
        track_boxes[best, 1] = min(track_boxes[best, 1], c1)
        track_boxes[best, 2] = max(track_boxes[best, 2], c2)
        track_boxes[best, 3] = max(track_boxes[best, 3], c3)
        track_areas[best] = (track_boxes[best, 2] - track_boxes[best, 0]) * (track_boxes[best, 3] - track_boxes[best, 1])


@njit(cache=True, nogil=True)
def merge_new_parts(rows, boxes, all_widths):
    """New tracks of one frame that are parts of one fruit start one track, with the union box: side by side,
    the same vertical extent (top and bottom within 15 % of the taller), each narrower than 0.75 of the fruit
    width and together at most 1.3 of it (a leaf across the fruit). The wider part keeps its row. The fruit
    width is the median of ``all_widths`` (the frame's detection widths).

    Returns:
        (rows kept, their boxes as float32).
    """
    fruit_width = np.median(all_widths)
    boxes = boxes.astype(np.float32)
    n = rows.size
    keep = np.ones(n, np.bool_)
    w = boxes[:, 2] - boxes[:, 0]
    h = boxes[:, 3] - boxes[:, 1]
    small = np.flatnonzero(w < 0.75 * fruit_width)
    for a in small:
        if not keep[a]:
            continue
        for b in small:
            if b == a or not keep[b]:
                continue
            hh = max(h[a], h[b])
            if abs(boxes[a, 1] - boxes[b, 1]) > 0.15 * hh or abs(boxes[a, 3] - boxes[b, 3]) > 0.15 * hh:
                continue
            x1 = min(boxes[a, 0], boxes[b, 0])
            x2 = max(boxes[a, 2], boxes[b, 2])
            if x2 - x1 > 1.3 * fruit_width:
                continue
            big, other = (a, b) if w[a] >= w[b] else (b, a)
            y1 = min(boxes[a, 1], boxes[b, 1])
            y2 = max(boxes[a, 3], boxes[b, 3])
            boxes[big, 0] = x1
            boxes[big, 1] = y1
            boxes[big, 2] = x2
            boxes[big, 3] = y2
            w[big] = x2 - x1
            keep[other] = False
            if big != a:
                break
    return rows[keep], boxes[keep]
