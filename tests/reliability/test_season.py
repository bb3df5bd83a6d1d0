"""A small season built from generated tracks (the generator of benchmarks/bench_season.py): the documented
views and report queries give the numbers that were written, and one more night changes only that night.

The timings at season size (100 nights x 20 rows x 4 sub-regions) are in benchmarks/bench_season.py.
"""

from __future__ import annotations

import datetime as dt
import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from pepperq.store import TrackStore
from tests.reliability.night import store_problems

REPO = Path(__file__).resolve().parents[2]
NIGHTS, ROWS, SUB_REGIONS = 6, 3, 2


def _bench():
    sys.path.insert(0, str(REPO / "benchmarks"))
    spec = importlib.util.spec_from_file_location("bench_season", REPO / "benchmarks" / "bench_season.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def season(tmp_path_factory):
    bench = _bench()
    store = TrackStore(tmp_path_factory.mktemp("season") / "store")
    rng = np.random.default_rng(1)
    for d in range(NIGHTS):
        bench.write_night(store, rng, bench.START + dt.timedelta(days=d), ROWS, SUB_REGIONS, 12)
    return bench, store


def _written_counts(store: TrackStore) -> dict:
    """Fruit per (date, row, quality) read back from each slice's own counts file (the source of truth)."""
    out: dict = {}
    for key in store.slices():
        for r in store.read_slice(key, "counts").to_pylist():
            k = (key.date, key.row, r["quality_name"])
            out[k] = out.get(k, 0) + r["count"]
    return out


def test_views_and_report_queries_give_what_was_written(season) -> None:
    bench, store = season
    written = _written_counts(store)
    got = {(r["d"], r["row"], r["quality_name"]): r["count"] for r in store.query(
        "SELECT date::VARCHAR AS d, row, quality_name, count FROM quality_by_row_day").to_pylist()}
    assert got == written and len({k[0] for k in got}) == NIGHTS
    summary = store.query("SELECT sub_regions, fruit, frames_read FROM row_day_summary").to_pylist()
    assert len(summary) == NIGHTS * ROWS and all(r["sub_regions"] == SUB_REGIONS for r in summary)
    assert sum(r["fruit"] for r in summary) == sum(written.values())
    nights = store.query("SELECT sub_regions, status FROM night_runs").to_pylist()
    assert len(nights) == NIGHTS and all(r == {"sub_regions": ROWS * SUB_REGIONS, "status": "complete"} for r in nights)
    last = (bench.START + dt.timedelta(days=NIGHTS - 1)).isoformat()
    per_row = store.query(store.named_query("night_counts_by_row"), [last]).to_pylist()
    assert {(r["row"], r["quality_name"]): r["n"] for r in per_row} == {
        (row, q): n for (d, row, q), n in written.items() if d == last}
    con = store.connect()
    try:
        for f in sorted(store.sql_dir.glob("report_*.sql")):
            con.execute(f.read_text(encoding="utf-8"))
        rows = con.execute("SELECT * FROM report_counts(?::DATE, ?::DATE)", [bench.START, last]).fetchall()
        assert sum(r[-1] for r in rows) == sum(written.values())
        subs = con.execute("SELECT * FROM report_sub_regions(?::DATE)", [last]).fetchall()
        assert len(subs) == ROWS * SUB_REGIONS
    finally:
        con.close()
    assert store_problems(store.root) == []


def test_one_more_night_changes_only_that_night(season) -> None:
    bench, store = season
    before = _written_counts(store)
    day = bench.START + dt.timedelta(days=NIGHTS)
    timing = bench.write_night(store, np.random.default_rng(2), day, ROWS, SUB_REGIONS, 12)
    assert set(timing) == {"date", "write_s", "refresh_s", "total_s", "write_cpu_s", "refresh_cpu_s", "load_average_1m"}
    assert 0 < timing["write_cpu_s"] and 0 < timing["refresh_cpu_s"]
    after = _written_counts(store)
    assert {k: v for k, v in after.items() if k[0] != day.isoformat()} == before
    shown = store.query("SELECT count(DISTINCT date)::INT AS n FROM counts").column("n").to_pylist()
    assert shown == [NIGHTS + 1] and store_problems(store.root) == []
