import datetime as dt
import json

import pytest

from pepperq.capture.manifest import (
    CaptureError,
    find_sub_regions,
    load_manifest,
    manifest_from_json,
    parse_date,
    write_manifest,
)
from pepperq.types import validate_name

from .helpers import make_manifest


def valid_doc():
    return make_manifest(num_frames=3).to_json()


def test_round_trip(tmp_path):
    m = make_manifest(num_frames=3, gt_boxes="ground_truth/boxes.parquet", gt_counts="ground_truth/counts.json")
    write_manifest(tmp_path, m)
    assert load_manifest(tmp_path) == m
    assert not list(tmp_path.glob("*.tmp")), "atomic write leaves no temp file"


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda d: d.pop("frame_rate_hz"), "missing required key 'frame_rate_hz'"),
        (lambda d: d.update(frame_rate_hz=-15), "frame_rate_hz must be in (0, 1000]"),
        (lambda d: d.update(frame_rate_hz="15"), "'frame_rate_hz' must be"),
        (lambda d: d.update(frame_rate_hz=True), "'frame_rate_hz' must be"),
        (lambda d: d.update(direction="up"), "direction must be one of"),
        (lambda d: d.update(frame_size=[640]), "frame_size must be [width, height]"),
        (lambda d: d.update(frame_size=[640.5, 480]), "frame_size must be [width, height]"),
        (lambda d: d.update(start_time="yesterday"), "is not an ISO-8601"),
        (lambda d: d.update(start_time="2026-12-01T22:00:00"), "needs a UTC offset"),
        (lambda d: d.update(start_time="2999-01-01T00:00:00+00:00"), "is in the future"),
        (lambda d: d.update(source={"kind": "frames", "pattern": "../x/{index:06d}.jpg"}), "relative path inside"),
        (lambda d: d.update(source={"kind": "frames", "pattern": "/etc/{index:06d}.jpg"}), "relative path inside"),
        (lambda d: d.update(source={"kind": "frames", "pattern": "frames/a.jpg"}), "must contain"),
        (lambda d: d.update(source={"kind": "stream"}), "source.kind must be"),
        (lambda d: d.update(num_frames=-1), "num_frames must be >= 0"),
        (lambda d: d.update(colour="red"), "unknown key(s) ['colour']"),
        (lambda d: d.update(format_version=7), "format_version 7 is not supported"),
    ],
    ids=[
        "missing-fps", "negative-fps", "string-fps", "bool-fps", "bad-direction", "short-size", "float-size",
        "bad-time", "naive-time", "future-time", "dotdot-pattern", "absolute-pattern", "no-index", "bad-kind",
        "negative-frames", "unknown-key", "bad-version",
    ],
)
def test_invalid_manifest_names_file_and_problem(tmp_path, mutate, message):
    doc = valid_doc()
    mutate(doc)
    (tmp_path / "manifest.json").write_text(json.dumps(doc))
    with pytest.raises(CaptureError) as info:
        load_manifest(tmp_path)
    assert str(tmp_path / "manifest.json") in str(info.value)
    assert message in str(info.value)


def test_missing_and_non_json_manifest(tmp_path):
    with pytest.raises(CaptureError, match="manifest missing"):
        load_manifest(tmp_path)
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(CaptureError, match="not valid JSON"):
        load_manifest(tmp_path)
    (tmp_path / "manifest.json").write_text("[1, 2]")
    with pytest.raises(CaptureError, match="must be a JSON object"):
        load_manifest(tmp_path)


@pytest.mark.parametrize(
    "name",
    ["../etc", "/abs", "row 1", "row;drop", "row'1", 'row"1', "rоw-1", "", ".hidden", "a" * 65, "a..b", "row/1"],
    ids=["dotdot", "absolute", "space", "semicolon", "quote", "dquote", "cyrillic-o", "empty", "dot-start",
         "too-long", "inner-dotdot", "slash"],
)
def test_hostile_names_refused(name):
    with pytest.raises(ValueError, match="is not allowed"):
        validate_name(name, "row")


@pytest.mark.parametrize("name", ["row-01", "R3", "sub_region.2", "a"])
def test_good_names_pass(name):
    assert validate_name(name) == name


def test_find_sub_regions_refuses_bad_names_and_lists_the_rest(tmp_path):
    night = tmp_path / "2026-12-01"
    for rel in ["row-01/sr-1", "row-01/sr-2", "row-02/sr-1", "row 03/sr-1", "row-04/bad;name"]:
        (night / rel).mkdir(parents=True)
    report = find_sub_regions(tmp_path, "2026-12-01")
    assert [r.key for r in report.found] == ["2026-12-01/row-01/sr-1", "2026-12-01/row-01/sr-2", "2026-12-01/row-02/sr-1"]
    refused = sorted(p for p, _ in report.refused)
    assert refused == [str(night / "row 03"), str(night / "row-04" / "bad;name")]
    only = find_sub_regions(tmp_path, "2026-12-01", rows=["row-02"])
    assert [r.row for r in only.found] == ["row-02"]


def test_find_sub_regions_refuses_symlink_escape(tmp_path):
    outside = tmp_path / "outside"
    outside.mkdir()
    (tmp_path / "caps" / "2026-12-01" / "row-01").mkdir(parents=True)
    (tmp_path / "caps" / "2026-12-01" / "row-01" / "sr-1").symlink_to(outside)
    report = find_sub_regions(tmp_path / "caps", "2026-12-01")
    assert report.found == []
    assert "links outside" in report.refused[0][1]


@pytest.mark.parametrize("text", ["2026-13-01", "20261201", "latest", "2026-12-01x", "../2026-12-01"])
def test_bad_date_folder(text):
    with pytest.raises(CaptureError):
        parse_date(text)


def test_far_future_date_refused():
    with pytest.raises(CaptureError, match="future"):
        parse_date((dt.date.today() + dt.timedelta(days=30)).isoformat())
    assert parse_date("2026-01-02") == dt.date(2026, 1, 2)


def test_manifest_from_json_accepts_optional_fields():
    doc = valid_doc()
    doc.update(depth={"pattern": "depth/{index:06d}.png"}, row_offset_m=12.5, length_m=10, qualities=["ripe", "unripe"])
    m = manifest_from_json(doc, "x")
    assert m.depth_pattern == "depth/{index:06d}.png" and m.length_m == 10.0 and m.qualities == ("ripe", "unripe")
