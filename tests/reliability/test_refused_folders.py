"""Capture folders refused at planning are recorded failures, never a silent under-count.

A row or sub-region folder whose name is not allowed (``Row 3``, ``ряд-01``, an SQL-looking name) or a
sub-region symlinked outside the captures is refused before it reaches a path or a query (tested in
test_bad_input_night.py). Here: each refusal is also in the log, the ``failures`` and
``refused_folders`` views, the night summary and the report's banner, and a report never claims that
every sub-region was counted when a folder was refused. A backfill over a date folder that is not a
date (``2026-02-30``) warns and records it instead of skipping that night silently.
"""

from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path

import pytest
from prefect.logging import disable_run_logger

from flows import nightly as flow_module  # imported first: Prefect sets up its logging on import
from pepperq import pipeline
from pepperq.store import TrackStore
from tests.reliability.night import DATE, per_slice, run_night, store_problems
from tests.store.captures import make_capture

#: The refused folders, relative to the night folder, and a word their reason must hold.
HOSTILE = {
    "Row 3": "is not allowed",
    "ряд-01": "is not allowed",
    "row'; DROP TABLE tracks;--": "is not allowed",
    "r01/s09": "links outside the capture folder",
}


@pytest.fixture
def hostile_night(tmp_path: Path) -> tuple[Path, Path]:
    """One good sub-region (3 fruit) and the hostile folders, each holding a valid capture of 2 fruit."""
    captures, store = tmp_path / "captures", tmp_path / "store"
    night = captures / DATE
    make_capture(night / "r01" / "s01", ["red", "green", "red"], 40)
    for row in ("Row 3", "ряд-01", "row'; DROP TABLE tracks;--"):
        make_capture(night / row / "s01", ["red", "mixed"], 40)
    outside = tmp_path / "elsewhere" / "s09"
    make_capture(outside, ["red", "mixed"], 40)
    os.symlink(outside, night / "r01" / "s09")
    return captures, store


def _failures(store: Path) -> dict[str, str]:
    rows = TrackStore(store).query("SELECT folder, error FROM failures WHERE date = ?::DATE", [DATE]).to_pylist()
    return {r["folder"]: r["error"] for r in rows}


def test_refused_folders_are_recorded_failures_named_in_the_report(hostile_night, caplog) -> None:
    captures, store = hostile_night
    with caplog.at_level(logging.WARNING, logger="pepperq.pipeline"):
        out = run_night(captures, DATE, store, summarise=True)
    assert per_slice(store) == {("r01", "s01"): 3}  # the good one is counted, nothing else
    # The log: one warning per refused folder, naming it and the reason.
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    for folder, word in HOSTILE.items():
        assert any(folder in m and word in m for m in warned), (folder, warned)
    # The failures view: one line per refused folder with its reason; the refused_folders view the same.
    fails = _failures(store)
    assert sorted(fails) == sorted(HOSTILE)
    for folder, word in HOSTILE.items():
        assert word in fails[folder], (folder, fails[folder])
    refused = TrackStore(store).query("SELECT folder, reason FROM refused_folders WHERE date = ?::DATE",
                                      [DATE]).to_pylist()
    assert sorted(r["folder"] for r in refused) == sorted(HOSTILE)
    # The night summary: partial, every refused folder listed with its reason.
    summary = out["summary"]
    assert summary["status"] == "partial" and summary["folders_refused"] == 4
    assert sorted(r["folder"] for r in summary["refused"]) == sorted(HOSTILE)
    assert all(r["reason"] for r in summary["refused"])
    assert "Refused folders" in summary["summary_markdown"]
    # The report's banner names them and never says everything was counted.
    report = Path(summary["report_dir"])
    text = (report / "summary.md").read_text(encoding="utf-8")
    assert "4 folders were refused" in text and "not counted" in text, text
    for folder in HOSTILE:
        assert folder in text, (folder, text)
    html = (report / "index.html").read_text(encoding="utf-8")
    assert "4 folders were refused" in html and "Not everything was counted" in html
    assert "All 1 sub-regions" not in text and "All 1 sub-regions" not in html
    row_page = (report / "row-r01.html").read_text(encoding="utf-8")  # the row holding the refused link
    assert "Not everything was counted" in row_page and "r01/s09" in row_page and "All 1 sub-regions" not in row_page
    # The store stays consistent; the SQL-looking name stayed data (tracks is still there).
    assert store_problems(store) == []
    assert TrackStore(store).query("SELECT count(*)::INT AS n FROM tracks").column("n").to_pylist() == [3]


def test_a_refusal_is_cleared_once_the_folder_is_fixed(hostile_night) -> None:
    captures, store = hostile_night
    run_night(captures, DATE, store)
    assert len(_failures(store)) == 4
    night = captures / DATE
    for name in ("Row 3", "ряд-01", "row'; DROP TABLE tracks;--"):
        shutil.rmtree(night / name)
    os.unlink(night / "r01" / "s09")
    out = run_night(captures, DATE, store, summarise=True)
    assert _failures(store) == {} and out["summary"]["status"] == "complete"
    assert out["summary"]["folders_refused"] == 0
    text = (Path(out["summary"]["report_dir"]) / "summary.md").read_text(encoding="utf-8")
    assert "All 1 sub-regions of 1 rows were counted." in text and "refused" not in text
    assert store_problems(store) == []


def test_a_run_of_some_rows_still_records_every_refused_folder(hostile_night) -> None:
    captures, store = hostile_night
    run_night(captures, DATE, store, rows=["r01"])
    assert sorted(_failures(store)) == sorted(HOSTILE)
    assert TrackStore(store).query("SELECT status, refused_folders FROM night_runs").to_pylist() == [
        {"status": "partial", "refused_folders": 4}]


# ------------------------------------------------------------------------------------------------ backfill
def test_backfill_nights_name_date_folders_that_are_not_dates(tmp_path: Path) -> None:
    for name in ("2026-02-27", "2026-02-28", "2026-02-30", "2026-02-31.bak", "2026-2-29", "20260229",
                 "2026-03-01", "2026-04-31", "latest"):
        (tmp_path / name).mkdir()
    found = pipeline.find_nights(tmp_path, "2026-02-01", "2026-03-31")
    assert [d.isoformat() for d in found["nights"]] == ["2026-02-27", "2026-02-28", "2026-03-01"]
    refused = {r["folder"]: r["reason"] for r in found["refused"]}
    assert sorted(refused) == ["2026-02-30", "2026-02-31.bak", "2026-2-29", "20260229"]  # April's is out of range
    assert "day is out of range" in refused["2026-02-30"] and "YYYY-MM-DD" in refused["20260229"]


def test_a_backfill_over_a_folder_that_is_not_a_date_warns_and_records_it(tmp_path: Path, caplog) -> None:
    captures = tmp_path / "captures"
    make_capture(captures / "2026-11-30" / "r01" / "s01", ["red"], 40)
    make_capture(captures / "2026-02-30" / "r01" / "s01", ["red"], 40)
    ran: list[str] = []

    class State:
        def result(self, raise_on_failure=False):
            return {"status": "complete"}

    def fake_nightly(*, date, params, **kwargs):
        ran.append(date)
        return State()

    with disable_run_logger(), caplog.at_level(logging.WARNING):
        original = flow_module.nightly
        flow_module.nightly = fake_nightly
        try:
            params = flow_module.NightParameters(captures=str(captures), store=str(tmp_path / "store"), model="oracle")
            state = flow_module.backfill.fn(start="2026-02-01", end="2026-12-01", params=params)
        finally:
            flow_module.nightly = original
    assert ran == ["2026-11-30"]
    assert state.name == "Partial" and "2026-02-30" in state.message
    statuses = state.data
    assert statuses["2026-11-30"] == "complete"
    assert statuses["2026-02-30"].startswith("refused: ") and "day is out of range" in statuses["2026-02-30"]
    assert any("2026-02-30" in r.getMessage() for r in caplog.records if r.levelno == logging.WARNING)
