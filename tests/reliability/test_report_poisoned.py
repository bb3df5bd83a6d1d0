"""A poisoned number already in the store (NaN, Infinity, 1e308 from a manifest that got past validation)
must not break that night's report nor any later night's (issue 14).

The manifest's ``row_offset_m`` and ``length_m`` reach the store as every track's ``position_m``
(:func:`pepperq.pipeline.tracks_table`); these tests write such values straight through the store API,
bypassing capture validation, as a store made before validation existed holds them.
"""

from __future__ import annotations

import copy
import datetime as dt
import json
import math

import pytest

from pepperq.cli import main as pepperq_main
from pepperq.report import build_night_reports, load_night_data
from pepperq.store import TrackStore

from tests.report.sim_store import START, SimFarm, write_captures, write_night

NIGHTS = tuple(START + dt.timedelta(days=i) for i in range(3))
POISONED = ("row-01", "sub-01")
NOW = dt.datetime(2026, 12, 10, 8, 0, tzinfo=dt.timezone.utc)
BAD = {"nan": math.nan, "inf": math.inf, "-inf": -math.inf, "1e308": 1e308}


def _season(root, first_night_positions=None, *, skip_first=False) -> TrackStore:
    """Three nights of one farm; the first night's POISONED slice gets ``first_night_positions``."""
    store = TrackStore(root / "store")
    farm = SimFarm(rows=("row-01", "row-02"), sub_regions=("sub-01", "sub-02"), ripen_prob=0.4)
    for i, day in enumerate(NIGHTS):
        if not (i == 0 and skip_first):
            positions = {POISONED: first_night_positions} if i == 0 and first_night_positions != "keep" else None
            write_night(store, copy.deepcopy(farm), day, positions=positions)
        farm.advance()
    return store


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    """One poisoned store per bad value, and the references: the first night's positions unknown
    (NULL: what "treated as missing" must equal), and no first night at all."""
    root = tmp_path_factory.mktemp("poisoned")
    out = {name: _season(root / name, value) for name, value in BAD.items()}
    out["unknown"] = _season(root / "unknown", None)
    out["without"] = _season(root / "without", skip_first=True)
    out["clean"] = _season(root / "clean", "keep")
    return out


def _data(store, day, history_days=28):
    return load_night_data(store, day, history_days=history_days, now=NOW)


@pytest.mark.parametrize("bad", list(BAD), ids=list(BAD))
@pytest.mark.parametrize("history_days", [28, 1], ids=["28-days", "1-day"])
def test_later_nights_report_as_if_the_values_were_unknown(stores, bad, history_days):
    """Later nights: the same report data as a store whose poisoned positions are NULL."""
    for day in NIGHTS[1:]:
        got, want = _data(stores[bad], day, history_days), _data(stores["unknown"], day, history_days)
        assert got == want, f"{bad}, night {day}"


@pytest.mark.parametrize("bad", list(BAD), ids=list(BAD))
def test_later_night_has_tonights_numbers_of_a_store_without_the_poisoned_night(stores, bad, tmp_path):
    got = _data(stores[bad], NIGHTS[2])
    want = _data(stores["without"], NIGHTS[2])
    assert got.sub_regions == want.sub_regions
    assert got.positions == want.positions and got.positions
    # The night 2 -> 3 changes (a one-day window) do not involve the poisoned night.
    changes = _data(stores[bad], NIGHTS[2], 1).transitions
    assert changes and changes == _data(stores["without"], NIGHTS[2], 1).transitions
    made = build_night_reports(stores[bad], NIGHTS[2], tmp_path / "reports", pdf_engine="none", now=NOW)
    ref = build_night_reports(stores["without"], NIGHTS[2], tmp_path / "ref", pdf_engine="none", now=NOW)
    for name in ("sub_regions.csv", "positions.csv"):
        assert (made.out_dir / "csv" / name).read_text() == (ref.out_dir / "csv" / name).read_text(), name


@pytest.mark.parametrize("bad", list(BAD), ids=list(BAD))
def test_cli_report_of_a_later_night_succeeds(stores, bad, tmp_path, capsys):
    store = stores[bad]
    for day in NIGHTS[1:]:
        for history in ("28", "1"):
            rc = pepperq_main(["report", "--date", day.isoformat(), "--store", str(store.root),
                               "--out", str(tmp_path / "r"), "--pdf", "none", "--history-days", history])
            assert rc == 0, capsys.readouterr().err
            assert (tmp_path / "r" / day.isoformat() / "index.html").is_file()


@pytest.mark.parametrize("bad", list(BAD), ids=list(BAD))
def test_the_poisoned_night_reports_and_names_the_unusable_values(stores, bad, tmp_path):
    store = stores[bad]
    data = _data(store, NIGHTS[0])
    clean = _data(stores["clean"], NIGHTS[0])
    by_key = {(s.row, s.sub_region): s for s in data.sub_regions}
    poisoned = by_key[POISONED]
    assert "position_m" in poisoned.message and "unusable" in poisoned.message, poisoned.message
    # Counts are unaffected; only the poisoned slice's positions are left out.
    assert [s.counts for s in data.sub_regions] == [s.counts for s in clean.sub_regions]
    assert all(math.isfinite(p.position_m) for p in data.positions)
    assert {(p.row, p.sub_region) for p in data.positions} == \
        {(p.row, p.sub_region) for p in clean.positions} - {POISONED}
    assert all(not s.message for k, s in by_key.items() if k != POISONED)
    made = build_night_reports(store, NIGHTS[0], tmp_path / "reports", pdf_engine="none", now=NOW)
    page = (made.out_dir / "row-row-01.html").read_text()
    assert "position_m" in page


@pytest.mark.parametrize("field", ["length_m", "row_offset_m"])
@pytest.mark.parametrize("bad", ["NaN", "Infinity", "1e308"])
def test_a_poisoned_manifest_in_the_captures_is_left_out_and_named(stores, tmp_path, field, bad):
    """``--captures`` reads lengths and offsets from the night's manifests: a bad one is named, not used."""
    captures = tmp_path / "captures"
    farm = SimFarm(rows=("row-01", "row-02"), sub_regions=("sub-01", "sub-02"), ripen_prob=0.4)
    write_captures(captures, farm, NIGHTS[2])
    path = captures / NIGHTS[2].isoformat() / POISONED[0] / POISONED[1] / "manifest.json"
    doc = json.loads(path.read_text())
    doc[field] = "@BAD@"
    path.write_text(json.dumps(doc).replace('"@BAD@"', bad))  # raw JSON, as a broken capture writes it
    made = build_night_reports(stores["clean"], NIGHTS[2], tmp_path / "reports", captures=captures,
                               pdf_engine="none", now=NOW)
    subs = {(s.row, s.sub_region): s for s in made.data.sub_regions}
    assert subs[POISONED].length_m is None and subs[POISONED].row_offset_m is None
    assert field in subs[POISONED].message, subs[POISONED].message
    others = [s for k, s in subs.items() if k != POISONED]
    assert all(s.length_m == farm.sub_region_length_m for s in others)
