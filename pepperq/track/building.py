"""Track building: per-(frame, track) rows of a tracker's log grouped into :class:`Track` objects.

Shared by the paper tracker, the offline re-linking and the baseline adapters, so every tracker's
tracks are built, filtered and marked for counting the same way.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from pepperq.track.count_rule import _crosses_line, mark_centre_line_crossings
from pepperq.track.tracks import Track, fuse_quality

__all__ = ["filter_tracks", "tracks_from_log"]


def filter_tracks(tracks: Sequence[Track], min_detections: int = 1,
                  min_mean_score: float | Sequence[float] = 0.0) -> list[Track]:
    """Tracks matched in at least ``min_detections`` frames with a mean score of at least ``min_mean_score``.

    ``min_mean_score`` is one limit, or one per quality index (a track is held to its fused quality's).
    """
    limits = np.asarray(min_mean_score, np.float64)

    def passes(t: Track) -> bool:
        limit = float(limits[t.quality] if limits.ndim else limits)
        return t.num_detections >= min_detections and (limit <= 0 or t.mean_score >= limit)

    return [t for t in tracks if passes(t)]


def tracks_from_log(
    frame: np.ndarray,
    track_id: np.ndarray,
    xyxy: np.ndarray,
    scores: np.ndarray,
    probs: np.ndarray,
    detected: np.ndarray,
    fusion: str = "majority",
    min_detections: int = 1,
    min_mean_score: float | Sequence[float] = 0.0,
    count_line_x: float | None = None,
    num_frames: int = 0,
) -> list[Track]:
    """Group per-(frame, track) rows into :class:`Track` objects.

    Rows of one track must have distinct frames. Trailing (and leading) undetected rows are dropped;
    a track with no detected row is dropped. Frames inside a track that have no row at all (e.g.
    from a baseline tracker that does not report misses) are filled with ``detected = False`` and
    the previous box.

    Args:
        frame: (R,) int64 frame per row.
        track_id: (R,) int64.
        xyxy: (R, 4) float32 px.
        scores: (R,) float32.
        probs: (R, K) float32.
        detected: (R,) bool.
        fusion: quality fusion method (see :func:`fuse_quality`).
        min_detections, min_mean_score: keep only tracks that pass :func:`filter_tracks` (the
            mean-score limit may be one per quality index).
        count_line_x: when given, set ``counted`` by :func:`mark_centre_line_crossings` with
            ``num_frames`` (over the kept tracks).
        num_frames: frames of the run (for ``count_line_x``).

    Returns:
        list[Track] sorted by track_id.
    """
    if frame.size == 0:
        return []
    order = np.lexsort((frame, track_id))
    frame, track_id, xyxy = frame[order], track_id[order], xyxy[order]
    scores, probs, detected = scores[order], probs[order], np.asarray(detected, bool)[order]
    probs = np.where(detected[:, None], probs, 0.0).astype(np.float32)
    n = track_id.size
    starts = np.flatnonzero(np.r_[True, track_id[1:] != track_id[:-1]])
    ends = np.r_[starts[1:], n]
    # Trim leading / trailing undetected rows of every track (vectorised over tracks).
    idx = np.arange(n)
    last_hit = np.maximum.reduceat(np.where(detected, idx, -1), starts)
    first_hit = -np.maximum.reduceat(np.where(detected, -idx, -(n + 1)), starts)
    ok = last_hit >= 0
    starts, ends, first_hit, last_hit = starts[ok], ends[ok], first_hit[ok], last_hit[ok] + 1
    if starts.size == 0:
        return []
    same_track = track_id[1:] == track_id[:-1]
    if np.any(same_track & (frame[1:] == frame[:-1])):  # sorted: duplicates are adjacent
        raise ValueError("a track has two rows for one frame")
    contiguous = bool(np.all((frame[1:] - frame[:-1] == 1) | ~same_track))
    if not contiguous:
        tracks = _tracks_with_gaps(frame, track_id, xyxy, scores, probs, detected, first_hit, last_hit, fusion)
        tracks = filter_tracks(tracks, min_detections, min_mean_score)
        if count_line_x is not None:
            tracks = mark_centre_line_crossings(tracks, num_frames, count_line_x)
        return tracks
    # Fuse every track's quality at once: votes per (track, class) and summed probabilities.
    k = probs.shape[1]
    lengths = last_hit - first_hit
    inside = np.cumsum(np.bincount(first_hit, minlength=n + 1) - np.bincount(last_hit, minlength=n + 1))[:-1] > 0
    rows = np.flatnonzero(inside)
    seg_start = np.cumsum(lengths) - lengths  # each track's first position in `rows`
    num = first_hit.size
    seg_of = np.repeat(np.arange(num), lengths)
    det_rows = detected[rows]
    votes = np.bincount(seg_of[det_rows] * k + probs[rows[det_rows]].argmax(axis=1),
                        minlength=num * k).reshape(num, k).astype(np.int64)
    summed = np.add.reduceat(probs[rows].astype(np.float64), seg_start, axis=0)
    n_det = votes.sum(axis=1)
    if fusion == "majority":
        quality = np.argmax(votes + summed / (n_det[:, None] + 1.0), axis=1)
    elif fusion == "mean_probs":
        quality = np.argmax(summed, axis=1)
    else:
        raise ValueError(f"quality fusion must be 'majority' or 'mean_probs', got {fusion!r}")
    keep = n_det >= min_detections
    limit = np.asarray(min_mean_score, np.float64)
    if limit.ndim:  # one limit per quality: each track is held to its fused quality's
        limit = limit[quality]
    if np.any(limit > 0):
        score_sum = np.add.reduceat(scores[rows].astype(np.float64), seg_start)
        keep &= (limit <= 0) | (score_sum / n_det >= limit)
    counted = np.ones(num, bool)
    if count_line_x is not None and keep.any():
        # The kept tracks' detected rows, grouped by track, for the centre-line rule.
        det_pos = rows[det_rows]
        det_seg = seg_of[det_rows]
        sel = keep[det_seg]
        det_pos, det_seg = det_pos[sel], det_seg[sel]
        kept_n = n_det[keep]
        d_ends = np.cumsum(kept_n)
        cx = 0.5 * (xyxy[det_pos, 0] + xyxy[det_pos, 2]).astype(np.float64)
        counted[keep] = _crosses_line(frame[det_pos], cx, d_ends - kept_n, d_ends, num_frames, count_line_x)
    first_l, last_l, quality_l, counted_l = first_hit.tolist(), last_hit.tolist(), quality.tolist(), counted.tolist()
    xyxy = np.ascontiguousarray(xyxy, np.float32)
    scores = np.ascontiguousarray(scores, np.float32)
    # Every track's detected rows, gathered once (grouped by track): the counting rules read them per track.
    all_det = rows[det_rows]
    det_frames, det_xyxy = frame[all_det], xyxy[all_det]
    det_end = np.cumsum(n_det).tolist()
    n_det_l = n_det.tolist()
    # Python ints gathered once (a numpy scalar per track and field was a tenth of this function's time).
    id_l, first_f, last_f = track_id[first_hit].tolist(), frame[first_hit].tolist(), frame[last_hit - 1].tolist()
    return [
        Track._trusted(
            num_detections=n_det_l[i],
            detected_frames=det_frames[det_end[i] - n_det_l[i]:det_end[i]],
            detected_xyxy=det_xyxy[det_end[i] - n_det_l[i]:det_end[i]],
            track_id=id_l[i],
            first_frame=first_f[i],
            last_frame=last_f[i],
            frames=frame[first_l[i]:last_l[i]],
            xyxy=xyxy[first_l[i]:last_l[i]],
            detected=detected[first_l[i]:last_l[i]],
            scores=scores[first_l[i]:last_l[i]],
            quality_probs=probs[first_l[i]:last_l[i]],
            quality=quality_l[i],
            quality_votes=votes[i],
            counted=counted_l[i],
        )
        for i in np.flatnonzero(keep).tolist()
    ]


def _tracks_with_gaps(frame, track_id, xyxy, scores, probs, detected, first_hit, last_hit, fusion) -> list[Track]:
    """:func:`tracks_from_log` for rows with missing frames inside a track (filled, track by track)."""
    tracks: list[Track] = []
    for s, e in zip(first_hit.tolist(), last_hit.tolist()):
        f = frame[s:e]
        first, last = int(f[0]), int(f[-1])
        if f.size != last - first + 1:
            full = np.arange(first, last + 1)
            pos = np.searchsorted(f, full, side="right") - 1  # previous row for gaps
            exact = f[pos] == full
            box = xyxy[s:e][pos]
            sc = np.where(exact, scores[s:e][pos], 0.0).astype(np.float32)
            pr = np.where(exact[:, None], probs[s:e][pos], 0.0).astype(np.float32)
            dt = np.where(exact, detected[s:e][pos], False)
            f = full
        else:
            box, sc, pr, dt = xyxy[s:e], scores[s:e], probs[s:e], detected[s:e]
        quality, votes = fuse_quality(pr, dt, fusion)
        tracks.append(
            Track(
                track_id=int(track_id[s]),
                first_frame=first,
                last_frame=last,
                frames=f.astype(np.int64),
                xyxy=np.ascontiguousarray(box, np.float32),
                detected=np.ascontiguousarray(dt, bool),
                scores=np.ascontiguousarray(sc, np.float32),
                quality_probs=np.ascontiguousarray(pr, np.float32),
                quality=quality,
                quality_votes=votes,
            )
        )
    return tracks
