"""Bad capture input inside a whole night: each kind named clearly, the rest of the night processed, store consistent.

Every case first runs a clean night (the baseline), then spoils sub-region ``r01/s02`` in one way and
runs the night again through the nightly flow's library path (:func:`tests.reliability.night.run_night`).
Then: the problem is reported naming the file and what is wrong (in the run record's skip list, or the
night's failures and the ``failures`` view); the other sub-regions carry their exact true counts; a
sub-region that fails keeps its previous published data (nothing lost); and :func:`store_problems` finds
nothing wrong. The per-file checks of each stage live in tests/capture (sources, manifest); this suite
tries them the way a night meets them.
"""

from __future__ import annotations

import datetime as dt
import json
import shutil
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import pytest

from pepperq.capture.manifest import CaptureError
from pepperq.store import TrackStore
from tests.store.captures import make_capture
from tests.reliability.night import DATE, clone, per_slice, run_night, store_problems, tiny_night

BAD = ("r01", "s02")
#: The spoilt sub-region is filmed at half speed (3 px/frame on 16 px fruit) so the paper's tracker
#: (IoU >= 0.3) bridges a one-frame gap, as it does on real captures (8 px/frame on ~80 px fruit).
BAD_FRAMES = 70
#: True fruit per sub-region of the tiny night (tests.store.captures.NIGHT).
TRUTH = {("r01", "s01"): 3, ("r01", "s02"): 2, ("r02", "s01"): 4}


def _frames(folder: Path) -> Path:
    return folder / "frames"


def _rewrite_manifest(folder: Path, **changes) -> None:
    path = folder / "manifest.json"
    doc = json.loads(path.read_text())
    doc.update(changes)
    path.write_text(json.dumps(doc))


def to_png(folder: Path) -> None:
    """Re-encode a capture's frames as PNG (and point the manifest at them)."""
    for jpg in sorted(_frames(folder).glob("*.jpg")):
        cv2.imwrite(str(jpg.with_suffix(".png")), cv2.imread(str(jpg)))
        jpg.unlink()
    _rewrite_manifest(folder, source={"kind": "frames", "pattern": "frames/{index:06d}.png"})


def to_video(folder: Path) -> Path:
    """Re-encode a capture's frames as one MJPG video (and point the manifest at it)."""
    paths = sorted(_frames(folder).glob("*.jpg"))
    first = cv2.imread(str(paths[0]))
    video = folder / "video.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 15.0, (first.shape[1], first.shape[0]))
    for p in paths:
        writer.write(cv2.imread(str(p)))
    writer.release()
    shutil.rmtree(_frames(folder))
    _rewrite_manifest(folder, source={"kind": "video", "path": "video.avi"})
    return video


# ------------------------------------------------------------------------------------ frames that are skipped
def zero_byte(f: Path) -> str:
    (_frames(f) / "000010.jpg").write_bytes(b"")
    return "000010.jpg"


def truncated_jpeg(f: Path) -> str:
    p = _frames(f) / "000010.jpg"
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    return "000010.jpg"


def truncated_png(f: Path) -> str:
    to_png(f)
    p = _frames(f) / "000010.png"
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    return "000010.png"


def other_size(f: Path) -> str:
    cv2.imwrite(str(_frames(f) / "000010.jpg"), np.zeros((60, 80, 3), np.uint8))
    return "000010.jpg"


def non_image_file(f: Path) -> str:
    (_frames(f) / "notes.txt").write_text("operator: lens was fogged at frame 10\n")
    return "notes.txt"


def text_named_as_frame(f: Path) -> str:
    (_frames(f) / "000010.jpg").write_text("this is not a jpeg\n")
    return "000010.jpg"


def duplicate_index(f: Path) -> str:
    shutil.copy(_frames(f) / "000010.jpg", _frames(f) / "0000010.jpg")
    return "0000010.jpg"


SKIPPED = {
    "zero-byte-frame": (zero_byte, "empty"),
    "truncated-jpeg": (truncated_jpeg, "truncated"),
    "truncated-png": (truncated_png, "truncated"),
    "frame-of-another-size": (other_size, "wrong size"),
    "non-image-file-among-frames": (non_image_file, "ignored"),
    "text-file-named-as-frame": (text_named_as_frame, "not a JPEG"),
    "duplicate-frame-index": (duplicate_index, "duplicate"),
}


@pytest.fixture(scope="module")
def night_template(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("template")
    captures, store = root / "captures", root / "store"
    tiny_night(captures)
    shutil.rmtree(bad_folder(captures))
    make_capture(bad_folder(captures), ["mixed", "red"], BAD_FRAMES, speed_px=3.0, row_offset_m=5.0)
    out = run_night(captures, DATE, store)
    assert not out["failures"] and per_slice(store) == TRUTH and store_problems(store) == []
    return root


@pytest.fixture
def night(night_template: Path, tmp_path: Path):
    """A tiny night already run once cleanly (a copy of one prepared per module): (captures, store)."""
    root = clone(night_template, tmp_path / "night")
    return root / "captures", root / "store"


def bad_folder(captures: Path) -> Path:
    return captures / DATE / BAD[0] / BAD[1]


def the_run(store: Path, row: str, sr: str) -> dict:
    rows = TrackStore(store).query(
        "SELECT status, frames_read, frames_skipped, frames_missing, skip_reasons, skipped_frames, night_run_id "
        "FROM runs WHERE row = ? AND sub_region = ?", [row, sr]).to_pylist()
    assert len(rows) == 1, rows
    return rows[0]


@pytest.mark.parametrize("spoil, reason", list(SKIPPED.values()), ids=list(SKIPPED))
def test_a_bad_frame_is_skipped_named_and_the_night_counts_right(night, spoil: Callable, reason: str) -> None:
    captures, store = night
    name = spoil(bad_folder(captures))
    out = run_night(captures, DATE, store)
    assert out["failures"] == []
    run = the_run(store, *BAD)
    assert run["night_run_id"] == out["night_run_id"] and run["status"] == "ok"
    assert run["frames_skipped"] == 1
    listed = json.loads(run["skipped_frames"])
    assert len(listed) == 1 and reason in listed[0]["reason"]
    assert listed[0]["path"].endswith(f"frames/{name}") or name in listed[0]["reason"], listed  # a duplicate names both
    # One frame short: the tracker bridges it (max_unseen_frames = 3), every count stays the truth.
    assert per_slice(store) == TRUTH
    assert store_problems(store) == []


def test_tracks_keep_the_capture_frame_index_across_skipped_frames(night) -> None:
    captures, store = night
    for i in (10, 11, 12):
        (_frames(bad_folder(captures)) / f"{i:06d}.jpg").write_bytes(b"")
    out = run_night(captures, DATE, store)
    assert out["failures"] == [] and per_slice(store) == TRUTH
    got = TrackStore(store).query(
        "SELECT t.track_id, t.first_frame, t.last_frame, min(d.frame) AS lo, max(d.frame) AS hi "
        "FROM tracks t JOIN detections d USING (date, row, sub_region, track_id) "
        "WHERE row = ? AND sub_region = ? GROUP BY ALL", list(BAD)).to_pylist()
    assert got and all((r["first_frame"], r["last_frame"]) == (r["lo"], r["hi"]) for r in got), got


def test_numbering_gaps_are_counted_as_missing(night) -> None:
    captures, store = night
    for i in (10, 11):
        (_frames(bad_folder(captures)) / f"{i:06d}.jpg").unlink()
    (_frames(bad_folder(captures)) / f"{BAD_FRAMES - 1:06d}.jpg").unlink()  # the last one: only the manifest knows
    out = run_night(captures, DATE, store)
    assert out["failures"] == []
    run = the_run(store, *BAD)
    assert run["frames_missing"] == 3 and run["frames_read"] == BAD_FRAMES - 3
    assert per_slice(store) == TRUTH and store_problems(store) == []


def test_a_truncated_video_reads_what_it_can_and_records_the_loss(night) -> None:
    captures, store = night
    video = to_video(bad_folder(captures))
    full = run_night(captures, DATE, store)
    assert full["failures"] == [] and the_run(store, *BAD)["frames_read"] == BAD_FRAMES
    video.write_bytes(video.read_bytes()[: int(video.stat().st_size * 0.6)])
    out = run_night(captures, DATE, store)
    assert out["failures"] == []
    run = the_run(store, *BAD)
    assert 0 < run["frames_read"] < BAD_FRAMES and run["frames_missing"] == BAD_FRAMES - run["frames_read"]
    counts = per_slice(store)
    assert {k: v for k, v in counts.items() if k != BAD} == {k: v for k, v in TRUTH.items() if k != BAD}
    assert store_problems(store) == []


# ------------------------------------------------------------------------------------ sub-regions that fail
def unreadable_video(f: Path) -> None:
    to_video(f).write_bytes(b"RIFF\x00\x00\x00\x00AVI garbage, not a video" * 10)


def zero_byte_video(f: Path) -> None:
    to_video(f).write_bytes(b"")


def empty_frames_folder(f: Path) -> None:
    for p in _frames(f).iterdir():
        p.unlink()


def all_frames_corrupt(f: Path) -> None:
    for p in _frames(f).iterdir():
        p.write_bytes(b"")


def no_frames_folder(f: Path) -> None:
    shutil.rmtree(_frames(f))


def manifest_missing(f: Path) -> None:
    (f / "manifest.json").unlink()


def manifest_not_json(f: Path) -> None:
    (f / "manifest.json").write_text('{"format_version": 1, "frame_rate_hz": 15,')


def manifest_wrong_types(f: Path) -> None:
    _rewrite_manifest(f, frame_size="160x120")


def unknown_direction(f: Path) -> None:
    _rewrite_manifest(f, direction="top_to_bottom")


def negative_frame_rate(f: Path) -> None:
    _rewrite_manifest(f, frame_rate_hz=-15.0)


def far_future_start(f: Path) -> None:
    _rewrite_manifest(f, start_time="2999-12-01T22:00:00+10:00")


def frames_outside_the_folder(f: Path) -> None:
    _rewrite_manifest(f, source={"kind": "frames", "pattern": "../s01/frames/{index:06d}.jpg"})


def ground_truth_missing(f: Path) -> None:
    (f / "ground_truth" / "boxes.parquet").unlink()


FAILING = {
    "unreadable-video": (unreadable_video, ["video.avi", "cannot be opened"]),
    "zero-byte-video": (zero_byte_video, ["video.avi", "empty"]),
    "manifest-missing": (manifest_missing, ["manifest.json", "manifest missing"]),
    "manifest-not-json": (manifest_not_json, ["manifest.json", "not valid JSON"]),
    "manifest-wrong-types": (manifest_wrong_types, ["manifest.json", "'frame_size' must be list"]),
    "manifest-unknown-direction": (unknown_direction, ["manifest.json", "direction must be one of"]),
    "manifest-negative-frame-rate": (negative_frame_rate, ["manifest.json", "frame_rate_hz must be in (0, 1000]"]),
    "manifest-far-future-start": (far_future_start, ["manifest.json", "is in the future"]),
    "manifest-path-escapes-folder": (frames_outside_the_folder, ["manifest.json", "relative path inside"]),
    "no-frames-folder": (no_frames_folder, ["frames", "frames folder missing"]),
    "ground-truth-missing": (ground_truth_missing, ["boxes.parquet", "cannot read ground-truth boxes"]),
}


def _check_failed_alone(captures: Path, store: Path, out: dict, words: list[str]) -> None:
    assert [(f["row"], f["sub_region"]) for f in out["failures"]] == [BAD], out["failures"]
    error = out["failures"][0]["error"]
    assert str(bad_folder(captures)) in error, error  # names the file (under the sub-region folder)
    for w in words:
        assert w in error, (w, error)
    s = TrackStore(store)
    fails = s.query("SELECT row, sub_region, error FROM failures WHERE date = ?::DATE", [DATE]).to_pylist()
    assert [(f["row"], f["sub_region"]) for f in fails] == [BAD] and words[-1] in fails[0]["error"]
    assert s.query("SELECT status FROM night_runs WHERE night_run_id = ?", [out["night_run_id"]]).column(
        "status").to_pylist() == ["partial"]
    # The rest of the night is processed by this run; the failed one keeps the earlier published result.
    runs = {(r["row"], r["sub_region"]): r["night_run_id"]
            for r in s.query("SELECT row, sub_region, night_run_id FROM runs").to_pylist()}
    assert runs[("r01", "s01")] == runs[("r02", "s01")] == out["night_run_id"] != runs[BAD]
    assert per_slice(store) == TRUTH
    assert store_problems(store) == []


@pytest.mark.parametrize("spoil, words", list(FAILING.values()), ids=list(FAILING))
def test_a_bad_sub_region_fails_alone_named_and_keeps_its_previous_data(night, spoil: Callable, words) -> None:
    captures, store = night
    spoil(bad_folder(captures))
    out = run_night(captures, DATE, store)
    _check_failed_alone(captures, store, out, words)


def video_of_another_size(f: Path) -> None:
    to_video(f)
    _rewrite_manifest(f, frame_size=[320, 240])  # the camera was set to another resolution


NO_FRAMES = {"empty-sub-region": empty_frames_folder, "every-frame-corrupt": all_frames_corrupt,
             "video-of-another-size": video_of_another_size}


@pytest.mark.parametrize("spoil", list(NO_FRAMES.values()), ids=list(NO_FRAMES))
def test_a_sub_region_without_readable_frames_fails_instead_of_counting_zero(night, spoil: Callable) -> None:
    captures, store = night
    spoil(bad_folder(captures))
    out = run_night(captures, DATE, store)
    _check_failed_alone(captures, store, out, ["no readable frame"])


def test_an_empty_sub_region_folder_is_a_named_failure(night) -> None:
    captures, store = night
    folder = bad_folder(captures)
    shutil.rmtree(folder)
    folder.mkdir()
    out = run_night(captures, DATE, store)
    _check_failed_alone(captures, store, out, ["manifest missing"])


# ------------------------------------------------------------------------------------ names and dates
HOSTILE_NAMES = {
    "space": "row 03", "semicolon": "row;DROP TABLE counts", "quote": "row'03", "double-quote": 'row"03',
    "cyrillic-look-alike": "rоw-03", "dot-start": ".row03", "dollar-subshell": "$(touch pwned)",
    "fullwidth-digit": "row-０3",
}


def test_hostile_folder_names_are_refused_and_the_rest_is_processed(night) -> None:
    captures, store = night
    src = captures / DATE / "r02" / "s01"
    planted = []
    for name in HOSTILE_NAMES.values():
        shutil.copytree(src, captures / DATE / name / "s01")  # as a row
        shutil.copytree(src, captures / DATE / "r02" / name)  # as a sub-region
        planted += [captures / DATE / name, captures / DATE / "r02" / name]
    out = run_night(captures, DATE, store)
    refused = {r["path"]: r["reason"] for r in out["plan"]["refused"]}
    assert sorted(refused) == sorted(str(p) for p in planted)
    for path, reason in refused.items():
        assert "is not allowed" in reason and repr(Path(path).name) in reason, (path, reason)
    assert out["failures"] == [] and per_slice(store) == TRUTH
    names = list(HOSTILE_NAMES.values())
    s = TrackStore(store)
    hostile = "SELECT count(*)::INT AS n FROM attempts WHERE list_contains(?, row) OR list_contains(?, sub_region)"
    assert s.query(hostile, [names, names]).column("n").to_pylist() == [0]
    assert not [p for p in store.rglob("*") if any(n in str(p) for n in names)]
    assert not (Path.cwd() / "pwned").exists()
    assert store_problems(store) == []


@pytest.fixture(scope="module")
def untouched_night(tmp_path_factory):
    """A clean night for tests that must leave the store as it is (shared by them)."""
    root = tmp_path_factory.mktemp("untouched")
    tiny_night(root / "captures")
    assert run_night(root / "captures", DATE, root / "store")["failures"] == []
    return root / "captures", root / "store"


HOSTILE_PARAMS = {
    "dotdot": "../../etc", "absolute": "/etc/passwd", "semicolon": "s01; DROP VIEW counts", "quote": "s01'--",
    "space": "s 01", "cyrillic-look-alike": "ѕ01", "empty": "", "inner-dotdot": "s..01",
}


@pytest.mark.parametrize("value", list(HOSTILE_PARAMS.values()), ids=list(HOSTILE_PARAMS))
def test_hostile_names_given_as_parameters_touch_nothing(untouched_night, value: str) -> None:
    from pepperq import pipeline

    captures, store = untouched_night
    before = sorted(str(p) for p in store.rglob("*"))
    for call in (
        lambda: pipeline.run_sub_region(captures, DATE, value, "s01", store, model="oracle"),
        lambda: pipeline.run_sub_region(captures, DATE, "r01", value, store, model="oracle"),
        lambda: pipeline.plan_night(captures, DATE, store, rows=[value]),
        lambda: TrackStore(store).delete_sub_region(DATE, "r01", value),
        lambda: TrackStore(store).named_query(value),
    ):
        with pytest.raises(ValueError, match="is not allowed"):
            call()
    assert sorted(str(p) for p in store.rglob("*")) == before
    # A hostile value bound to a query parameter is data, never SQL.
    got = TrackStore(store).query("SELECT count(*)::INT AS n FROM counts WHERE row = ?", [value])
    assert got.column("n").to_pylist() == [0] and per_slice(store) == TRUTH


@pytest.mark.parametrize("date", ["2026-13-01", "latest", "20261201", "../2026-12-01", "2026-12-01;rm"],
                         ids=["month-13", "word", "no-dashes", "dotdot", "semicolon"])
def test_a_date_that_is_not_a_date_is_refused_naming_it(untouched_night, date: str) -> None:
    captures, store = untouched_night
    with pytest.raises(CaptureError, match="date"):
        run_night(captures, date, store)
    assert per_slice(store) == {('r01', 's01'): 3, ('r01', 's02'): 2, ('r02', 's01'): 4}
    assert store_problems(store) == []


def test_a_far_future_night_is_refused(tmp_path: Path) -> None:
    future = (dt.date.today() + dt.timedelta(days=400)).isoformat()
    (tmp_path / "captures" / future / "r01" / "s01").mkdir(parents=True)
    with pytest.raises(CaptureError, match="in the future"):
        run_night(tmp_path / "captures", future, tmp_path / "store")
    assert not (tmp_path / "store" / "data").exists()


def test_non_date_folders_among_nights_are_skipped_by_the_backfill(tmp_path: Path) -> None:
    from pepperq.capture.manifest import iter_dates

    for name in ("2026-11-30", "2026-12-01", "latest", "2026-13-01", "2026-12-01.bak", "tmp"):
        (tmp_path / name).mkdir()
    (tmp_path / "2026-12-02").write_text("a file, not a folder")
    assert [d.isoformat() for d in iter_dates(tmp_path)] == ["2026-11-30", "2026-12-01"]
