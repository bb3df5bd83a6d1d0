"""Vectorised box geometry for the tracker: IoU and containment matrices (numpy, xyxy px).

numpy broadcasting rather than ``torchvision.ops.box_iou``: for the tens of boxes a frame holds the
torch call overhead (tensor creation, dispatch) is several times the arithmetic.
"""

from __future__ import annotations

import numpy as np

__all__ = ["box_areas", "centres_2d", "centres_x", "containment_matrix", "intersection_matrix", "iou_matrix"]


def box_areas(xyxy: np.ndarray) -> np.ndarray:
    """(N, 4) xyxy -> (N,) areas in px^2 (negative widths clip to 0)."""
    return np.clip(xyxy[:, 2] - xyxy[:, 0], 0, None) * np.clip(xyxy[:, 3] - xyxy[:, 1], 0, None)


def centres_2d(xyxy: np.ndarray) -> np.ndarray:
    """(N, 4) xyxy -> (N, 2) box centres px."""
    return 0.5 * (xyxy[:, :2] + xyxy[:, 2:])


def centres_x(xyxy: np.ndarray) -> np.ndarray:
    """(N, 4) xyxy -> (N,) box centre x in px."""
    return 0.5 * (xyxy[:, 0] + xyxy[:, 2])


def intersection_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise intersection areas.

    Args:
        a: (M, 4) xyxy px.
        b: (K, 4) xyxy px.

    Returns:
        (M, K) intersection areas in px^2, in the inputs' float dtype (float32 for Detections).
    """
    a = np.asarray(a).reshape(-1, 4)
    b = np.asarray(b).reshape(-1, 4)
    ax1, ay1, ax2, ay2 = a.T[:, :, None]  # (M, 1) each: broadcasting keeps the inner loop K long
    bx1, by1, bx2, by2 = b.T  # (K,) each
    w = np.minimum(ax2, bx2) - np.maximum(ax1, bx1)
    h = np.minimum(ay2, by2) - np.maximum(ay1, by1)
    np.maximum(w, 0, out=w)
    np.maximum(h, 0, out=h)
    w *= h
    return w


def iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise intersection over union (the paper's Equation 1).

    Args:
        a: (M, 4) xyxy px, e.g. active tracks.
        b: (K, 4) xyxy px, e.g. a frame's detections.

    Returns:
        (M, K) float64 IoU in [0, 1]; 0 where both boxes are empty.
    """
    a = np.asarray(a, np.float64).reshape(-1, 4)
    b = np.asarray(b, np.float64).reshape(-1, 4)
    inter = intersection_matrix(a, b)
    union = box_areas(a)[:, None] + box_areas(b)[None, :] - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


def containment_matrix(tracks: np.ndarray, dets: np.ndarray) -> np.ndarray:
    """The paper's boundary measure S(T_m, D_j) = Area(T_m & D_j) / Area(D_j), pairwise.

    Args:
        tracks: (M, 4) xyxy px.
        dets: (K, 4) xyxy px.

    Returns:
        (M, K) float64 in [0, 1]: how much of each detection lies inside each track; 0 for an
        empty detection.
    """
    tracks = np.asarray(tracks, np.float64).reshape(-1, 4)
    dets = np.asarray(dets, np.float64).reshape(-1, 4)
    inter = intersection_matrix(tracks, dets)
    area = np.broadcast_to(box_areas(dets)[None, :], inter.shape)
    return np.divide(inter, area, out=np.zeros_like(inter), where=area > 0)
