"""The frame-to-frame shift of the fruit, estimated from the detections alone (robust voting, compiled).

Whole-image phase correlation measures whatever dominates the image (a static gutter, the far
background, near leaves); the tracker needs the shift of *the fruit*. The detections are the fruit:
every pair (box i of the last frame, box j of this one) of similar size in the same row band proposes
a shift ``c_j - c_i``; the true shift is proposed by every fruit seen in both frames, a wrong one only
by chance pairs, so the densest cluster of proposals wins (a Hough vote), and its inliers' median is
the estimate. Pairs against the direction of travel (beyond jitter) are not proposals; the robot
stopping gives a shift near 0, which every fruit proposes too.

With parallax the fruit at other depths form their own clusters: :func:`shift_modes` returns the best
few, so a young track (whose own depth is not measured yet) can try each.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["detection_shift", "shift_modes"]

#: Proposals within this fraction of the median box width (height) of each other vote together.
_TOL_FRAC = 0.25
#: Two boxes pair only if their widths and heights differ by at most this factor.
_SIZE_RATIO = 2.0
#: ... and their centres by at most this fraction of the larger height vertically (camera shake, row band).
_DY_FRAC = 0.6
#: A shift against the direction of travel of more than this fraction of a box width is no proposal.
_BACK_FRAC = 0.3


@njit(cache=True, nogil=True)
def _modes(prev: np.ndarray, cur: np.ndarray, sign: float, max_dx: float, max_modes: int) -> np.ndarray:
    """(K, 4) rows (dx, dy, votes, distinct previous boxes voting), best first; K <= max_modes."""
    n1 = prev.shape[0]
    n2 = cur.shape[0]
    out = np.zeros((0, 4))
    if n1 == 0 or n2 == 0:
        return out
    w1 = prev[:, 2] - prev[:, 0]
    h1 = prev[:, 3] - prev[:, 1]
    w2 = cur[:, 2] - cur[:, 0]
    h2 = cur[:, 3] - cur[:, 1]
    cx1 = 0.5 * (prev[:, 0] + prev[:, 2])
    cy1 = 0.5 * (prev[:, 1] + prev[:, 3])
    cx2 = 0.5 * (cur[:, 0] + cur[:, 2])
    cy2 = 0.5 * (cur[:, 1] + cur[:, 3])
    tx = _TOL_FRAC * max(np.median(w2), 1.0)
    ty = _TOL_FRAC * max(np.median(h2), 1.0)
    pdx = np.empty(n1 * n2)
    pdy = np.empty(n1 * n2)
    pi = np.empty(n1 * n2, np.int64)
    p = 0
    for i in range(n1):
        for j in range(n2):
            if w1[i] <= 0 or h1[i] <= 0 or w2[j] <= 0 or h2[j] <= 0:
                continue
            rw = w2[j] / w1[i]
            rh = h2[j] / h1[i]
            if rw > _SIZE_RATIO or rw < 1.0 / _SIZE_RATIO or rh > _SIZE_RATIO or rh < 1.0 / _SIZE_RATIO:
                continue
            dy = cy2[j] - cy1[i]
            if abs(dy) > _DY_FRAC * max(h1[i], h2[j]):
                continue
            dx = cx2[j] - cx1[i]
            along = sign * dx
            if along < -_BACK_FRAC * max(w1[i], w2[j]) or along > max_dx:
                continue
            pdx[p] = dx
            pdy[p] = dy
            pi[p] = i
            p += 1
    if p == 0:
        return out
    order = np.argsort(pdx[:p])
    sdx = pdx[:p][order]
    sdy = pdy[:p][order]
    spi = pi[:p][order]
    votes = np.zeros(p, np.int64)
    lo = 0
    hi = 0
    for a in range(p):
        while sdx[lo] < sdx[a] - tx:
            lo += 1
        while hi < p and sdx[hi] <= sdx[a] + tx:
            hi += 1
        c = 0
        for b in range(lo, hi):
            if abs(sdy[b] - sdy[a]) <= ty:
                c += 1
        votes[a] = c
    result = np.zeros((max_modes, 4))
    k = 0
    used = np.zeros(p, np.bool_)
    seen = np.zeros(n1, np.bool_)
    while k < max_modes:
        best = -1
        for a in range(p):
            if not used[a] and (best < 0 or votes[a] > votes[best]):
                best = a
        if best < 0 or votes[best] < 2:
            break
        # Refine: the median of the proposals that voted for the winner; they are used up.
        xs = np.empty(p)
        ys = np.empty(p)
        m = 0
        seen[:] = False
        distinct = 0
        for b in range(p):
            if not used[b] and abs(sdx[b] - sdx[best]) <= tx and abs(sdy[b] - sdy[best]) <= ty:
                xs[m] = sdx[b]
                ys[m] = sdy[b]
                m += 1
                used[b] = True
                if not seen[spi[b]]:
                    seen[spi[b]] = True
                    distinct += 1
        if distinct < 2:
            continue
        result[k, 0] = np.median(xs[:m])
        result[k, 1] = np.median(ys[:m])
        result[k, 2] = m
        result[k, 3] = distinct
        k += 1
    return result[:k]


def shift_modes(prev: np.ndarray, cur: np.ndarray, sign: float, max_dx: float, max_modes: int = 3) -> np.ndarray:
    """The best-supported frame-to-frame shifts of the boxes, best first.

    Args:
        prev: (N1, 4) xyxy px of the last frame's detections.
        cur: (N2, 4) xyxy px of this frame's.
        sign: -1 when the scene moves right to left, +1 left to right.
        max_dx: the largest shift along the travel considered, px.
        max_modes: how many clusters to return at most.

    Returns:
        (K, 4) float64 rows ``(dx, dy, votes, distinct boxes)``; K = 0 when no shift is supported by
        at least two boxes of the last frame.
    """
    a = np.ascontiguousarray(prev, np.float64).reshape(-1, 4)
    b = np.ascontiguousarray(cur, np.float64).reshape(-1, 4)
    return _modes(a, b, float(sign), float(max_dx), int(max_modes))


def detection_shift(prev: np.ndarray, cur: np.ndarray, sign: float, max_dx: float) -> np.ndarray | None:
    """The best-supported shift ``(dx, dy)`` px from ``prev`` to ``cur`` boxes, or ``None`` (see :func:`shift_modes`)."""
    modes = shift_modes(prev, cur, sign, max_dx, 1)
    return modes[0, :2].copy() if modes.shape[0] else None
