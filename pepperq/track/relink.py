"""Offline re-linking of fragmented tracks (beyond the paper).

The online tracker splits a fruit into two tracks when it misses it for ``max_unseen_frames``
frames (occlusion by a leaf) and the fruit then re-appears outside the merge / boundary tests.
After the run the whole history is known, so a track that ended can be joined to one that started
a little later where the first one was heading: gap closing by predicted position (constant
velocity, from the track itself or from the median motion of all tracks), size and quality.
"""

from __future__ import annotations

import logging
from typing import Sequence

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from pepperq.config import TrackerConfig
from pepperq.track.boxes import centres_2d
from pepperq.track.building import tracks_from_log
from pepperq.track.tracks import Track
from pepperq.types import Direction

__all__ = ["join_chains", "merge_forward_backward", "relink_tracks", "track_velocities"]

log = logging.getLogger(__name__)

#: A track needs this many detections for its own velocity; shorter ones use the median of all.
_MIN_DETECTIONS_FOR_OWN_VELOCITY = 3
#: Cost added when the two fragments' fused qualities differ (distance costs are in [0, 1]).
_QUALITY_MISMATCH_COST = 0.5
#: Relative error allowed on the distance a fragment travelled through the gap (velocity error).
_VELOCITY_ERROR = 0.15


def track_velocities(tracks: Sequence[Track]) -> np.ndarray:
    """(T, 2) px/frame centre velocity per track (its own, or the median of the others).

    Args:
        tracks: the tracks.

    Returns:
        (T, 2) float64; a track with fewer than 3 detections gets the median velocity of the tracks
        that have enough (all fruit move with the camera), or 0 when none has.
    """
    own = np.zeros((len(tracks), 2))
    ok = np.zeros(len(tracks), bool)
    for i, t in enumerate(tracks):
        hit = np.flatnonzero(t.detected)
        if hit.size >= _MIN_DETECTIONS_FOR_OWN_VELOCITY:
            c = centres_2d(t.xyxy[hit])
            span = float(t.frames[hit[-1]] - t.frames[hit[0]])
            own[i] = (c[-1] - c[0]) / span
            ok[i] = True
    fallback = np.median(own[ok], axis=0) if ok.any() else np.zeros(2)
    own[~ok] = fallback
    return own


def relink_tracks(tracks: Sequence[Track], cfg: TrackerConfig, direction: Direction = "right_to_left") -> list[Track]:
    """Join fragments of one fruit: the tail of track A to the head of a later track B.

    A pair is a candidate when B starts 1..``cfg.relink_max_gap_frames`` frames after A's last
    frame, B's first box centre lies within ``cfg.relink_max_distance`` box sizes (the square root
    of the area, averaged over the two boxes) plus 15 % of the distance travelled of where A's
    last box was heading at A's velocity, and their areas differ by at most
    ``cfg.relink_max_area_ratio``. With ``cfg.relink_max_overlap_frames`` = K, B may also start
    during A's last K detected frames (A started earlier and B outlives it); B's first box is then
    compared with A's box in that same frame. Candidates are taken greedily by cost = distance /
    allowed distance (+0.5 when the fused qualities differ); each tail and each head is used once,
    so chains A-B-C form. The joined track keeps A's id, one row per frame (where both have one, the
    detected row with the higher score); its quality is re-fused over all its frames with
    ``cfg.quality_fusion``.

    Args:
        tracks: one run's tracks.
        cfg: the tracker configuration (re-linking fields).
        direction: unused by the gap test itself (velocities are measured), kept for callers that
            log per direction.

    Returns:
        list[Track] sorted by track_id (fewer or equal in number).
    """
    del direction
    tracks = sorted(tracks, key=lambda t: t.track_id)
    n = len(tracks)
    if n < 2 or (cfg.relink_max_gap_frames <= 0 and cfg.relink_max_overlap_frames <= 0):
        return list(tracks)
    first = np.array([t.first_frame for t in tracks])
    last = np.array([t.last_frame for t in tracks])
    head = np.stack([t.xyxy[0] for t in tracks]).astype(np.float64)
    tail = np.stack([t.xyxy[-1] for t in tracks]).astype(np.float64)
    quality = np.array([t.quality for t in tracks])
    vel = track_velocities(tracks)

    gap = first[None, :] - last[:, None]  # (A, B)
    cand = (gap >= 1) & (gap <= cfg.relink_max_gap_frames)
    if cfg.relink_max_overlap_frames > 0:
        # B starts in A's last K detected frames, after A started, and outlives A.
        cand |= ((gap >= 1 - cfg.relink_max_overlap_frames) & (gap <= 0) & (first[None, :] > first[:, None])
                 & (last[None, :] > last[:, None]))
    ai, bi = np.nonzero(cand)
    if ai.size == 0:
        return list(tracks)
    g = np.maximum(gap[ai, bi], 0).astype(np.float64)
    move = vel[ai] * g[:, None]
    pred = tail[ai] + np.concatenate([move, move], axis=1)
    for j in np.flatnonzero(gap[ai, bi] <= 0):  # overlapping: A's own box in B's first frame
        a = tracks[ai[j]]
        pred[j] = a.xyxy[first[bi[j]] - a.first_frame]
    tgt = head[bi]
    size_p = np.sqrt(np.clip((pred[:, 2] - pred[:, 0]) * (pred[:, 3] - pred[:, 1]), 0, None))
    size_t = np.sqrt(np.clip((tgt[:, 2] - tgt[:, 0]) * (tgt[:, 3] - tgt[:, 1]), 0, None))
    dist = np.hypot(*(centres_2d(pred) - centres_2d(tgt)).T)
    allowed = cfg.relink_max_distance * 0.5 * (size_p + size_t) + _VELOCITY_ERROR * np.hypot(*move.T)
    ratio = np.divide(np.maximum(size_p, size_t) ** 2, np.minimum(size_p, size_t) ** 2,
                      out=np.full_like(dist, np.inf), where=np.minimum(size_p, size_t) > 0)
    ok = (dist <= allowed) & (ratio <= cfg.relink_max_area_ratio)
    ai, bi = ai[ok], bi[ok]
    cost = dist[ok] / np.maximum(allowed[ok], 1e-9) + _QUALITY_MISMATCH_COST * (quality[ai] != quality[bi])

    next_of = np.full(n, -1)
    tail_used = np.zeros(n, bool)
    head_used = np.zeros(n, bool)
    for j in np.argsort(cost, kind="stable"):
        a, b = ai[j], bi[j]
        if tail_used[a] or head_used[b]:
            continue
        tail_used[a] = head_used[b] = True
        next_of[a] = b
    if not tail_used.any():
        return list(tracks)

    joined = np.flatnonzero(tail_used)
    linked = join_chains(tracks, next_of, cfg.quality_fusion, overlapping=bool(np.any(gap[joined, next_of[joined]] <= 0)))
    log.debug("re-linking joined %d fragments: %d -> %d tracks", int(tail_used.sum()), n, len(linked))
    return linked


def join_chains(tracks: Sequence[Track], next_of: np.ndarray, fusion: str, overlapping: bool = False) -> list[Track]:
    """Join chains of tracks into one track each: ``next_of[i]`` is the track joined after ``tracks[i]``
    (-1: none; each track at most once as a successor). Every chain gets its first track's id and one
    history; its quality is re-fused over all its frames with ``fusion``. ``overlapping``: some joined
    tracks share frames (one row per frame is kept, see :func:`one_row_per_frame`).

    Returns:
        list[Track] sorted by track_id.
    """
    heads = np.ones(len(tracks), bool)
    heads[next_of[next_of >= 0]] = False
    rows_frame, rows_id, rows_box, rows_score, rows_probs, rows_det = [], [], [], [], [], []
    for start in np.flatnonzero(heads):
        i = start
        new_id = tracks[start].track_id
        while i != -1:
            t = tracks[i]
            rows_frame.append(t.frames)
            rows_id.append(np.full(t.frames.size, new_id, np.int64))
            rows_box.append(t.xyxy)
            rows_score.append(t.scores)
            rows_probs.append(t.quality_probs)
            rows_det.append(t.detected)
            i = next_of[i]
    rows = (np.concatenate(rows_frame), np.concatenate(rows_id), np.concatenate(rows_box),
            np.concatenate(rows_score), np.concatenate(rows_probs), np.concatenate(rows_det))
    if overlapping:
        rows = one_row_per_frame(*rows)
    return tracks_from_log(*rows, fusion=fusion)


def merge_forward_backward(
    forward: tuple[np.ndarray, ...], backward: tuple[np.ndarray, np.ndarray, np.ndarray], min_shared: int
) -> tuple[np.ndarray, ...]:
    """Join forward tracks that one backward track connects (the backward pass of the tracker).

    Forward and backward tracks are the nodes of a graph; a forward and a backward track are joined
    when they took at least ``min_shared`` of the same detections. Each connected component is one
    fruit: a fruit the forward pass split into two tracks (a leaf hid it for longer than the tracker
    waits, then it re-appeared outside the merge tests) is usually a single backward track, which
    joins the two. A component keeps its smallest forward id and is built from its forward rows
    only: a backward track that shares nothing with a forward track adds nothing (it is typically a
    duplicate detection the forward pass suppressed, and counting it would double-count the fruit).
    Where a component has two rows in one frame the detected one with the higher score is kept.

    Args:
        forward: the forward pass's rows, one per (frame, track): (frame, track id, box, score,
            quality probs, detected, detection row), the detection row being the detection's index
            in its frame's Detections or -1 (:meth:`PaperTracker._flat_log`).
        backward: the backward pass's (frame, track id, detection row), frames numbered forward.
        min_shared: detections two tracks must share to be joined (>= 1).

    Returns:
        (frame, track id, box, score, quality probs, detected) rows of the merged forward tracks,
        ready for :func:`pepperq.track.building.tracks_from_log`.

    Raises:
        ValueError: ``min_shared`` < 1.
    """
    if min_shared < 1:
        raise ValueError(f"min_shared must be >= 1, got {min_shared}")
    frame, ids, boxes, scores, probs, detected, f_row = forward
    b_frame, b_ids, b_row = backward
    b_det = b_row >= 0
    if ids.size == 0 or b_ids.size == 0:
        return frame, ids, boxes, scores, probs, detected
    # A detection is (frame, row in that frame): one integer key for both passes.
    width = int(max(f_row.max(), b_row.max())) + 1
    f_key = frame * width + f_row
    b_key = b_frame * width + b_row
    f_uniq, f_node = np.unique(ids, return_inverse=True)
    b_uniq, b_node = np.unique(b_ids, return_inverse=True)
    n_f, n_b = f_uniq.size, b_uniq.size
    n_det = int(max(frame.max(), b_frame.max()) + 1) * width
    fwd_of = np.full(n_det, -1, np.int64)
    bwd_of = np.full(n_det, -1, np.int64)
    fwd_of[f_key[detected]] = f_node[detected]
    bwd_of[b_key[b_det]] = b_node[b_det]
    both = (fwd_of >= 0) & (bwd_of >= 0)
    pair, shared = np.unique(fwd_of[both] * n_b + bwd_of[both], return_counts=True)
    pair = pair[shared >= min_shared]
    graph = coo_matrix((np.ones(pair.size), (pair // n_b, n_f + pair % n_b)), shape=(n_f + n_b, n_f + n_b))
    n_comp, comp = connected_components(graph, directed=False)
    comp_id = np.full(n_comp, np.iinfo(np.int64).max, np.int64)
    np.minimum.at(comp_id, comp[:n_f], f_uniq)
    ids = comp_id[comp[f_node]]
    log.debug("forward-backward pass: %d forward tracks -> %d", n_f, np.unique(ids).size)
    return one_row_per_frame(frame, ids, boxes, scores, probs, detected)


def one_row_per_frame(frame: np.ndarray, ids: np.ndarray, boxes: np.ndarray, scores: np.ndarray,
                      probs: np.ndarray, detected: np.ndarray) -> tuple[np.ndarray, ...]:
    """Keep one row per (track id, frame) of merged tracks: a detected row first, then the higher score."""
    if ids.size == 0:
        return frame, ids, boxes, scores, probs, detected
    order = np.lexsort((-scores, ~detected, frame, ids))
    first = np.r_[True, (ids[order][1:] != ids[order][:-1]) | (frame[order][1:] != frame[order][:-1])]
    keep = order[first]
    return frame[keep], ids[keep], boxes[keep], scores[keep], probs[keep], detected[keep]
