"""The compiled per-frame association against the numpy reference (IoU / containment matrices + the literal greedy loop)."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from pepperq.track.boxes import box_areas, containment_matrix, iou_matrix
from pepperq.track.kernel import associate
from pepperq.track.paper import greedy_match

W = 640.0


def _reference(tracks, dets, scores, min_score, sign, start_u, stop_u, g_dt, g_merge, g_bndry):
    """The tracker's stage 1 + 2 written out with the numpy building blocks."""
    u = sign * (dets[:, 0] + dets[:, 2])
    cand = np.flatnonzero((scores >= min_score) & (u < stop_u))
    tracks = tracks.copy()
    track_row = np.full(len(dets), -1)
    if len(tracks) and cand.size:
        rows, cols = greedy_match(iou_matrix(tracks, dets[cand]), g_dt)
        track_row[cand[cols]] = rows
        tracks[rows] = dets[cand[cols]]
    born = np.zeros(len(dets), bool)
    rest = np.array([j for j in cand if track_row[j] < 0 and u[j] > start_u], np.int64)
    if rest.size:
        if len(tracks):
            explained = (iou_matrix(tracks, dets[rest]) > g_merge) | (containment_matrix(tracks, dets[rest]) > g_bndry)
            born[rest[~explained.any(axis=0)]] = True
        else:
            born[rest] = True
    return track_row, born, tracks


def _boxes(draw, n, grid):
    # Boxes on a coarse grid make exact IoU ties (and so the tie-break order) common.
    x = draw(st.lists(st.integers(0, 12), min_size=n, max_size=n))
    y = draw(st.lists(st.integers(0, 4), min_size=n, max_size=n))
    w = draw(st.lists(st.integers(1, 4), min_size=n, max_size=n))
    h = draw(st.lists(st.integers(1, 4), min_size=n, max_size=n))
    b = np.array([[xi, yi, xi + wi, yi + hi] for xi, yi, wi, hi in zip(x, y, w, h)], np.float32).reshape(-1, 4)
    return b * grid


@st.composite
def frames(draw):
    m, n = draw(st.integers(0, 9)), draw(st.integers(0, 9))
    tracks = _boxes(draw, m, 40.0)
    dets = _boxes(draw, n, 40.0)
    scores = np.array(draw(st.lists(st.sampled_from([0.1, 0.5, 0.9]), min_size=n, max_size=n)), np.float32)
    return tracks, dets, scores


@settings(max_examples=300, deadline=None)
@given(frame=frames(), direction=st.sampled_from([-1.0, 1.0]),
       g_dt=st.sampled_from([0.0, 0.1, 0.3, 0.5]), g_merge=st.sampled_from([0.2, 0.4]),
       g_bndry=st.sampled_from([0.3, 0.5, 0.9]))
def test_associate_equals_the_numpy_reference(frame, direction, g_dt, g_merge, g_bndry):
    tracks, dets, scores = frame
    if direction < 0:  # right_to_left: Z_start on the right, Z_stop on the left
        start_u, stop_u = -2 * W * 0.8, -2 * W * 0.15
    else:
        start_u, stop_u = 2 * W * 0.2, 2 * W * 0.85
    want_row, want_born, want_tracks = _reference(tracks, dets, scores, 0.3, direction, start_u, stop_u,
                                                  g_dt, g_merge, g_bndry)
    t_boxes, t_areas = tracks.copy(), box_areas(tracks).astype(np.float32)
    unseen = np.arange(len(tracks), dtype=np.int64)
    row, det_of_track, born, candidate = associate(t_boxes, t_areas, unseen, dets, scores, 0.3, direction, start_u,
                                                   stop_u, g_dt, g_merge, g_bndry)
    np.testing.assert_array_equal(candidate, (scores >= 0.3) & (direction * (dets[:, 0] + dets[:, 2]) < stop_u))
    np.testing.assert_array_equal(row, want_row)
    np.testing.assert_array_equal(born, want_born)
    np.testing.assert_array_equal(t_boxes, want_tracks)
    np.testing.assert_allclose(t_areas, box_areas(want_tracks), rtol=1e-6)
    matched = row >= 0
    np.testing.assert_array_equal(det_of_track[row[matched]], np.flatnonzero(matched))
    assert (det_of_track >= 0).sum() == matched.sum()
    expect_unseen = np.arange(len(tracks)) + 1
    expect_unseen[row[matched]] = 0
    np.testing.assert_array_equal(unseen, expect_unseen)


def test_empty_frame_and_no_tracks():
    empty4 = np.zeros((0, 4), np.float32)
    unseen = np.array([0, 2], np.int64)
    tracks = np.array([[0, 0, 10, 10], [20, 0, 30, 10]], np.float32)
    row, det_of_track, born, _ = associate(tracks, box_areas(tracks), unseen, empty4, np.zeros(0, np.float32),
                                        0.0, -1.0, -1e9, 1e9, 0.3, 0.4, 0.5)
    assert row.size == 0 and born.size == 0 and det_of_track.tolist() == [-1, -1] and unseen.tolist() == [1, 3]
    dets = np.array([[100, 0, 110, 10]], np.float32)
    row, det_of_track, born, _ = associate(empty4.copy(), np.zeros(0, np.float32), np.zeros(0, np.int64), dets,
                                        np.ones(1, np.float32), 0.0, -1.0, -1e9, 1e9, 0.3, 0.4, 0.5)
    assert row.tolist() == [-1] and born.tolist() == [True] and det_of_track.size == 0
