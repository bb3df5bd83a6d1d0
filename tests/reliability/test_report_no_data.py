"""``pepperq report`` for a night the store has no data of must say so, not print "0 fruit, crew of 0" (issue 14).

No data = no run and no attempt of that night in the store. The CLI then exits 2 naming the night and the
store unless ``--allow-empty``, which writes a report saying there is no data. A night whose every
sub-region failed has data (its attempts): its report lists what failed. The nightly flow's report step
(:func:`pepperq.pipeline.summarise_night`) still writes a report on a night without data.
"""

from __future__ import annotations

import datetime as dt

import pytest

from pepperq import pipeline
from pepperq.cli import main as pepperq_main
from pepperq.report import build_night_reports
from pepperq.store import TrackStore

from tests.report.sim_store import START, SimFarm, write_captures, write_night

NIGHTS = (START, START + dt.timedelta(days=1))
EMPTY = START + dt.timedelta(days=8)
FARM = dict(rows=("row-01", "row-02"), sub_regions=("sub-01",))
#: What a report of zero counted fruit says; a no-data report must say none of it.
ZERO_REPORT = ("crew of 0", "0 fruit in all", "0 red (harvest-ready)")


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    store = TrackStore(tmp_path_factory.mktemp("no-data") / "store")
    farm = SimFarm(**FARM)
    for day in NIGHTS:
        write_night(store, farm, day)
        farm.advance()
    return store


def _report(store, day, out, *extra):
    return pepperq_main(["report", "--date", day.isoformat(), "--store", str(store.root), "--out", str(out),
                         "--pdf", "none", *extra])


@pytest.mark.parametrize("history", ["28", "1"])
def test_cli_refuses_a_night_without_data(store, tmp_path, capsys, history):
    rc = _report(store, EMPTY, tmp_path / "reports", "--history-days", history)
    err = capsys.readouterr().err
    assert rc == 2
    assert f"no data for night {EMPTY.isoformat()} in {store.root}" in err, err
    assert not (tmp_path / "reports" / EMPTY.isoformat()).exists()


def test_cli_refuses_on_an_empty_store(tmp_path, capsys):
    empty = TrackStore(tmp_path / "store")
    empty.refresh_views()
    assert _report(empty, EMPTY, tmp_path / "reports") == 2
    assert f"no data for night {EMPTY.isoformat()}" in capsys.readouterr().err


def test_cli_names_sub_regions_captured_but_never_processed(store, tmp_path, capsys):
    captures = tmp_path / "captures"
    write_captures(captures, SimFarm(**FARM), EMPTY)
    rc = _report(store, EMPTY, tmp_path / "reports", "--captures", str(captures))
    err = capsys.readouterr().err
    assert rc == 2 and f"no data for night {EMPTY.isoformat()}" in err
    assert "2 sub-regions captured but not processed" in err, err


def test_allow_empty_writes_a_report_that_says_no_data(store, tmp_path):
    assert _report(store, EMPTY, tmp_path / "reports", "--allow-empty") == 0
    folder = tmp_path / "reports" / EMPTY.isoformat()
    for name in ("index.html", "summary.md"):
        text = (folder / name).read_text()
        assert f"No data for night {EMPTY.isoformat()}" in text, name
        assert not any(z in text for z in ZERO_REPORT), (name, text)
    # The sub-regions seen on earlier nights are named as missing tonight.
    assert "row-01/sub-01" in (folder / "summary.md").read_text()


def test_library_default_raises_nothing_and_allow_empty_false_raises(store, tmp_path):
    from pepperq.report.build import NoNightData

    made = build_night_reports(store, EMPTY, tmp_path / "r", pdf_engine="none")
    assert f"No data for night {EMPTY.isoformat()}" in made.markdown
    with pytest.raises(NoNightData, match=f"no data for night {EMPTY.isoformat()}"):
        build_night_reports(store, EMPTY, tmp_path / "r2", pdf_engine="none", allow_empty=False)
    assert not (tmp_path / "r2" / EMPTY.isoformat()).exists()


def test_a_night_whose_every_sub_region_failed_reports_the_failures(tmp_path, capsys):
    store = TrackStore(tmp_path / "store")
    farm = SimFarm(**FARM)
    write_night(store, farm, NIGHTS[0], failed=[(r, s) for r in farm.rows for s in farm.sub_regions])
    assert _report(store, NIGHTS[0], tmp_path / "reports") == 0, capsys.readouterr().err
    folder = tmp_path / "reports" / NIGHTS[0].isoformat()
    assert "No data for night" not in (folder / "index.html").read_text()
    assert "detector ran out of memory" in (folder / "row-row-01.html").read_text()
    summary = pipeline.summarise_night(store.root, NIGHTS[0].isoformat(), "night-x", [],
                                       [{"row": r, "sub_region": "sub-01", "error": "boom"} for r in farm.rows],
                                       tmp_path / "flow-reports")
    assert "report_error" not in summary
    assert "detector ran out of memory" in (tmp_path / "flow-reports" / NIGHTS[0].isoformat() / "row-row-01.html").read_text()


def test_the_nightly_flow_step_still_writes_a_report_on_a_night_without_data(store, tmp_path):
    summary = pipeline.summarise_night(store.root, EMPTY.isoformat(), "night-x", [], [], tmp_path / "flow-reports")
    assert "report_error" not in summary, summary.get("report_error")
    text = (tmp_path / "flow-reports" / EMPTY.isoformat() / "summary.md").read_text()
    assert f"No data for night {EMPTY.isoformat()}" in text
    assert summary["report_markdown"] == text


def test_a_night_whose_every_folder_was_refused_is_not_a_night_without_data(tmp_path, capsys):
    """Only refused folders: the store records them, so the report is the night's, banner and all."""
    from tests.reliability.night import run_night
    from tests.store.captures import make_capture

    captures, store = tmp_path / "captures", tmp_path / "store"
    make_capture(captures / NIGHTS[0].isoformat() / "Row 3" / "s01", ["red", "mixed"], 40)
    run_night(captures, NIGHTS[0].isoformat(), store)
    assert _report(TrackStore(store), NIGHTS[0], tmp_path / "reports") == 0, capsys.readouterr().err
    text = (tmp_path / "reports" / NIGHTS[0].isoformat() / "index.html").read_text()
    assert "No data for night" not in text and "Row 3" in text
