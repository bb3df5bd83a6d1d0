"""fruit_errors: a counted track is matched to the fruit its boxes overlap most, and the errors split by kind."""

from __future__ import annotations

import numpy as np

from pepperq.capture.ground_truth import GroundTruth
from pepperq.evaluate.fruit_errors import FruitErrors, fruit_errors, track_fruit
from pepperq.track.tracks import Track


def truth(boxes: dict[int, list[tuple[int, tuple[float, float, float, float]]]], counted: set[int]) -> GroundTruth:
    """Fruit id -> [(frame, box)], rows sorted by frame as GroundTruth wants."""
    rows = sorted((f, fid, box) for fid, seen in boxes.items() for f, box in seen)
    m = len(rows)
    return GroundTruth(
        frame=np.array([r[0] for r in rows], np.int32), fruit_id=np.array([r[1] for r in rows], np.int64),
        xyxy=np.array([r[2] for r in rows], np.float32).reshape(m, 4), quality=np.array(["red"] * m, object),
        visible_fraction=np.ones(m, np.float32), juvenile=np.zeros(m, bool), counts={"red": len(counted)},
        counted_ids=frozenset(counted))


def track(tid: int, first: int, boxes: list[tuple[float, float, float, float]], detected=None, counted=True) -> Track:
    n = len(boxes)
    frames = np.arange(first, first + n)
    return Track(tid, first, first + n - 1, frames, np.array(boxes, np.float32), np.ones(n, bool) if detected is None
                 else np.array(detected, bool), np.ones(n, np.float32), np.ones((n, 1), np.float32), 0,
                 np.array([n]), counted)


def moving(x0: float, n: int, y: float = 100.0, step: float = 10.0) -> list[tuple[float, float, float, float]]:
    return [(x0 + i * step, y, x0 + i * step + 40, y + 40) for i in range(n)]


def test_each_kind_of_error_is_counted_and_the_totals_agree():
    # Fruit 1 and 2 counted by the truth; fruit 3 seen but not counted here.
    gt = truth({1: list(enumerate(moving(0, 6))), 2: list(enumerate(moving(0, 6, y=300))),
                3: list(enumerate(moving(400, 6)))}, counted={1, 2})
    tracks = [
        track(10, 0, moving(0, 3)),               # fruit 1, first half
        track(11, 3, moving(30, 3)),              # fruit 1 again: a duplicate
        track(12, 0, moving(400, 6)),             # fruit 3: counted but not counted by the truth
        track(13, 0, moving(0, 6, y=300), counted=False),  # fruit 2's only track is not counted: missed
        track(14, 0, [(600, 400, 630, 430)] * 2),  # no fruit there
    ]
    assert track_fruit(gt, tracks) == [1, 1, 3, 2, None]
    e = fruit_errors(gt, tracks)
    assert (e.counted, e.truth, e.duplicates, e.missed, e.other, e.wrong) == (4, 2, 1, 1, 2, 4)
    assert e.counted - e.truth == e.duplicates + e.other - e.missed


def test_majority_of_detected_frames_decides_and_undetected_frames_do_not_vote():
    gt = truth({1: list(enumerate(moving(0, 5))), 2: list(enumerate(moving(200, 5)))}, counted={1, 2})
    # Held (undetected) boxes over fruit 2 in three frames; detected over fruit 1 in two: fruit 1.
    boxes = moving(0, 2) + moving(220, 3)[:3]
    t = track(1, 0, boxes, detected=[True, True, False, False, False])
    assert track_fruit(gt, [t]) == [1]
    t = track(1, 0, boxes, detected=[True, True, True, True, True])
    assert track_fruit(gt, [t]) == [2]
    # A box overlapping at IoU 0.3 or less does not vote.
    assert track_fruit(gt, [track(2, 0, [(25, 100, 65, 140)])]) == [None]


def test_perfect_counting_and_empty_inputs():
    gt = truth({1: list(enumerate(moving(0, 4))), 2: list(enumerate(moving(0, 4, y=300)))}, counted={1, 2})
    e = fruit_errors(gt, [track(1, 0, moving(0, 4)), track(2, 0, moving(0, 4, y=300))])
    assert e == FruitErrors(counted=2, truth=2) and e.wrong == 0
    assert fruit_errors(gt, []) == FruitErrors(counted=0, truth=2, missed=2)
    assert (fruit_errors(gt, []) + e).as_dict() == {"counted": 2, "truth": 4, "duplicates": 0, "missed": 2,
                                                     "other": 0, "wrong": 2}


def test_a_tie_goes_to_the_fruit_overlapped_first():
    gt = truth({1: list(enumerate(moving(0, 4))), 2: list(enumerate(moving(200, 4)))}, counted={1, 2})
    # Frames 0-1 over fruit 2, frames 2-3 over fruit 1: two votes each.
    boxes = moving(200, 2) + moving(20, 2)
    assert track_fruit(gt, [track(1, 0, boxes)]) == [2]
    boxes = moving(0, 2) + moving(220, 2)
    assert track_fruit(gt, [track(1, 0, boxes)]) == [1]
