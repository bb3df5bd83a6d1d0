"""iter_ground_truth: the shared walk over nights -> sub-regions -> manifest -> ground truth."""

from __future__ import annotations

import datetime as dt
import logging

import numpy as np
import pyarrow as pa
import pytest

from pepperq.capture.ground_truth import iter_ground_truth, write_ground_truth
from pepperq.capture.manifest import CaptureError, write_manifest

from .helpers import make_manifest, night_start


def _boxes(n_fruit: int) -> pa.Table:
    return pa.table({
        "frame": np.zeros(n_fruit, np.int32), "fruit_id": np.arange(n_fruit, dtype=np.int64),
        "x1": np.full(n_fruit, 1.0, np.float32), "y1": np.full(n_fruit, 1.0, np.float32),
        "x2": np.full(n_fruit, 9.0, np.float32), "y2": np.full(n_fruit, 9.0, np.float32),
        "quality": ["red"] * n_fruit, "visible_fraction": np.ones(n_fruit, np.float32),
        "juvenile": np.zeros(n_fruit, bool),
    })


def add_sub_region(root, date, row, sub, n_fruit=None):
    """A sub-region folder with a manifest, and ground truth of ``n_fruit`` fruit unless None."""
    folder = root / date / row / sub
    folder.mkdir(parents=True)
    gt = {}
    if n_fruit is not None:
        counts = {"counts": {"red": n_fruit}, "fruit": [{"fruit_id": i, "quality": "red"} for i in range(n_fruit)]}
        boxes, counts_path = write_ground_truth(folder, _boxes(n_fruit), counts)
        gt = {"gt_boxes": boxes, "gt_counts": counts_path}
    write_manifest(folder, make_manifest(num_frames=1, start_time=night_start(date), **gt))
    return folder


@pytest.fixture()
def captures(tmp_path):
    add_sub_region(tmp_path, "2026-12-01", "row-02", "sub-01", n_fruit=2)
    add_sub_region(tmp_path, "2026-12-01", "row-01", "sub-02", n_fruit=3)
    add_sub_region(tmp_path, "2026-12-01", "row-01", "sub-01", n_fruit=1)
    add_sub_region(tmp_path, "2026-12-01", "row-01", "sub-03")  # no ground truth
    add_sub_region(tmp_path, "2026-12-02", "row-01", "sub-01", n_fruit=4)
    (tmp_path / "2026-12-02" / "bad row!").mkdir()
    return tmp_path


def keys(items):
    return [ref.key for ref, _, _ in items]


def test_walks_every_night_in_order_and_skips_with_warnings(captures, caplog):
    with caplog.at_level(logging.WARNING, logger="pepperq.capture.ground_truth"):
        items = list(iter_ground_truth(captures))
    assert keys(items) == ["2026-12-01/row-01/sub-01", "2026-12-01/row-01/sub-02", "2026-12-01/row-02/sub-01",
                           "2026-12-02/row-01/sub-01"]
    assert [gt.counts["red"] for _, _, gt in items] == [1, 3, 2, 4]
    assert all(m.num_frames == 1 and len(gt.frame) == gt.counts["red"] for _, m, gt in items)
    assert "row-01/sub-03: no ground truth; skipped" in caplog.text
    assert "bad row!" in caplog.text and "skipped" in caplog.text


@pytest.mark.parametrize(
    "dates, rows, expected",
    [
        (["2026-12-02"], None, ["2026-12-02/row-01/sub-01"]),
        ([dt.date(2026, 12, 2), "2026-12-01"], ["row-02"], ["2026-12-01/row-02/sub-01"]),
        (["2026-12-02", "2026-12-01"], ["row-01"],
         ["2026-12-02/row-01/sub-01", "2026-12-01/row-01/sub-01", "2026-12-01/row-01/sub-02"]),
        ([], None, []),
    ],
    ids=["one-night", "date-and-string-with-row", "nights-in-given-order", "no-nights"],
)
def test_dates_and_rows_select(captures, dates, rows, expected):
    assert keys(iter_ground_truth(captures, dates, rows)) == expected


@pytest.mark.parametrize(
    "where, dates, message",
    [
        ("missing", None, "captures folder not found"),
        ("", ["2026-11-30"], "no captures for 2026-11-30"),
        ("", ["1/12/2026"], "is not a date folder"),
        ("", ["2026-13-01"], "is not a valid date"),
    ],
    ids=["no-captures-folder", "night-without-folder", "malformed-date", "impossible-date"],
)
def test_bad_folders_and_dates_are_capture_errors_naming_the_folder(captures, where, dates, message):
    root = captures / where if where else captures
    with pytest.raises(CaptureError, match=message) as info:
        list(iter_ground_truth(root, dates))
    assert str(root) in str(info.value)


def test_broken_files_name_the_file_and_earlier_sub_regions_still_arrive(captures):
    (captures / "2026-12-02" / "row-01" / "sub-01" / "ground_truth" / "counts.json").unlink()
    walk = iter_ground_truth(captures)
    assert len(keys(next(walk) for _ in range(3))) == 3  # the first night is read before the broken one
    with pytest.raises(CaptureError, match=r"2026-12-02/row-01/sub-01/ground_truth/counts.json: ground-truth counts"):
        next(walk)
    (captures / "2026-12-01" / "row-01" / "sub-01" / "manifest.json").write_text("{not json")
    with pytest.raises(CaptureError, match=r"2026-12-01/row-01/sub-01/manifest.json: not valid JSON"):
        list(iter_ground_truth(captures, ["2026-12-01"]))


def test_empty_night_yields_nothing(tmp_path):
    (tmp_path / "2026-12-01").mkdir()
    assert list(iter_ground_truth(tmp_path)) == []
