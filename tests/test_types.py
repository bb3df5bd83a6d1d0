import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from pepperq.types import Detections, QualityClasses, xywh_to_xyxy, xyxy_to_xywh


def test_empty_is_a_normal_value():
    d = Detections.empty(3)
    assert len(d) == 0 and d.num_qualities == 3
    assert d.quality.shape == (0,) and d.filter(0.5).xyxy.shape == (0, 4)
    assert len(Detections.concatenate([], num_qualities=2)) == 0


@pytest.mark.parametrize(
    "xyxy, scores, probs, message",
    [
        (np.zeros((2, 3)), np.zeros(2), np.zeros((2, 3)), "xyxy must be (N, 4), got (2, 3)"),
        (np.zeros((2, 4)), np.zeros(3), np.zeros((2, 3)), "scores must be (2,), got (3,)"),
        (np.zeros((2, 4)), np.zeros(2), np.zeros((1, 3)), "quality_probs must be (2, K)"),
        (np.array([[5, 0, 1, 1.0]]), np.zeros(1), np.ones((1, 1)), "x1 <= x2"),
        (np.array([[np.nan, 0, 1, 1.0]]), np.zeros(1), np.ones((1, 1)), "NaN"),
    ],
    ids=["box-shape", "score-shape", "prob-shape", "inverted", "nan"],
)
def test_validation_says_expected_vs_got(xyxy, scores, probs, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        Detections(xyxy, scores, probs)


def test_arrays_are_read_only_and_indexing_keeps_rows_aligned():
    d = Detections.from_labels(np.array([[0, 0, 10, 10], [5, 5, 20, 30]]), [2, 0], 3, scores=np.array([0.9, 0.2]))
    with pytest.raises(ValueError):
        d.xyxy[0, 0] = 1
    kept = d.filter(0.5)
    assert len(kept) == 1 and kept.quality.tolist() == [2] and kept.scores.tolist() == pytest.approx([0.9])
    assert d[np.array([False, True])].area.tolist() == [15 * 25]


def test_from_labels_checks_range():
    with pytest.raises(ValueError, match="quality labels must be in 0..2"):
        Detections.from_labels(np.zeros((1, 4)), [3], 3)


def test_quality_classes():
    q = QualityClasses(("ripe", "unripe"))
    assert len(q) == 2 and q.index("unripe") == 1 and q.name(0) == "ripe"
    with pytest.raises(KeyError, match="unknown quality 'red'"):
        q.index("red")
    with pytest.raises(ValueError, match="unique"):
        QualityClasses(("a", "a"))
    with pytest.raises(ValueError, match="lower-case"):
        QualityClasses(("Red Ripe",))


boxes = st.lists(
    st.tuples(*[st.floats(0, 1000, allow_nan=False, allow_subnormal=False)] * 2, *[st.floats(0, 500, allow_nan=False, allow_subnormal=False)] * 2), max_size=20
)


@given(boxes)
def test_box_format_round_trip(rows):
    xywh = np.array(rows, np.float32).reshape(-1, 4)
    back = xyxy_to_xywh(xywh_to_xyxy(xywh))
    np.testing.assert_allclose(back, xywh, rtol=1e-5, atol=1e-3)


def test_directions_are_defined_once() -> None:
    from typing import get_args

    from pepperq.capture import manifest
    from pepperq.simulate import spec
    from pepperq.track import paper
    from pepperq.types import DIRECTIONS, Direction

    assert DIRECTIONS == get_args(Direction) == ("right_to_left", "left_to_right")
    assert manifest.DIRECTIONS is DIRECTIONS and paper.DIRECTIONS is DIRECTIONS and spec.DIRECTIONS is DIRECTIONS
