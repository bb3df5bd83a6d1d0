"""The report's numpy matching of fruit between nights gives the rows of ``sql/report_transitions.sql``."""

from __future__ import annotations

import datetime as dt
from collections import Counter

import duckdb
import numpy as np
import pyarrow as pa
import pytest

from pepperq.report.queries import report_transitions
from pepperq.report.transitions import match_transitions
from pepperq.resources import sql_dir

START, NIGHT = dt.date(2026, 3, 1), dt.date(2026, 3, 12)


def _tables(seed: int) -> tuple[pa.Table, pa.Table]:
    """Fruit of 3 rows x 2 sub-regions over 12 nights (some skipped, one failed), with ties, NaN and NULL."""
    rng = np.random.default_rng(seed)
    tracks, runs = [], []
    for day in range(12):
        date = START + dt.timedelta(days=day)
        for row in ("row-10", "row-2", "row-3"):
            if rng.random() < 0.15:
                continue  # no capture of that row tonight
            for sr in ("s1", "s2"):
                runs.append({"date": date, "row": row, "sub_region": sr,
                             "status": "failed" if rng.random() < 0.05 else "ok"})
                n = int(rng.integers(0, 25))
                ids = rng.permutation(60)[:n]  # a slice's track ids are unique, in no order
                # Positions on a coarse grid (ties in position and cost), a few fruit nearly at one place.
                pos = np.round(rng.uniform(0, 3, n) / 0.025) * 0.025 + (1.5 if sr == "s2" else 0.0)
                for i in range(n):
                    cy = float(rng.choice([100.0, 110.0, 130.0, np.nan])) if rng.random() < 0.5 else float(rng.uniform(80, 200))
                    tracks.append({
                        "date": date, "row": row, "sub_region": sr, "track_id": int(ids[i]),
                        "counted": bool(rng.random() < 0.9),
                        "position_m": float(rng.choice([pos[i], np.nan, np.inf, 2e6])) if rng.random() < 0.05 else float(pos[i]),
                        "quality_name": str(rng.choice(["green", "mixed", "red"])),
                        "first_cy_px": None if rng.random() < 0.03 else cy, "last_cy_px": cy,
                        "mean_height_px": None if rng.random() < 0.03 else float(rng.choice([0.5, 20.0, 30.0, np.nan])),
                    })
    schema = pa.schema([("date", pa.date32()), ("row", pa.string()), ("sub_region", pa.string()),
                        ("track_id", pa.int64()), ("counted", pa.bool_()), ("position_m", pa.float64()),
                        ("quality_name", pa.string()), ("first_cy_px", pa.float32()), ("last_cy_px", pa.float32()),
                        ("mean_height_px", pa.float32())])
    return pa.Table.from_pylist(tracks, schema), pa.Table.from_pylist(runs)


def _connection(tracks: pa.Table, runs: pa.Table) -> duckdb.DuckDBPyConnection:
    con = duckdb.connect(":memory:")
    con.register("tracks_in", tracks)
    con.register("runs_in", runs)
    con.execute("CREATE TABLE tracks AS FROM tracks_in")
    con.execute("CREATE TABLE runs AS FROM runs_in")
    for name in ("report_transitions", "report_transition_fruit"):
        con.execute((sql_dir() / f"{name}.sql").read_text(encoding="utf-8"))
    return con


def _sql_rows(con, tolerance_m: float) -> list[dict]:
    cur = con.execute("SELECT * FROM report_transitions(?, ?, ?)", [START, NIGHT, tolerance_m])
    cols = [d[0] for d in cur.description]
    return [dict(zip(cols, r)) for r in cur.fetchall()]


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("tolerance_m", [0.025, 0.05, 0.4])
def test_numpy_matching_gives_the_sql_rows(seed: int, tolerance_m: float) -> None:
    con = _connection(*_tables(seed))
    want = _sql_rows(con, tolerance_m)
    assert want  # the case matches fruit at all
    assert report_transitions(con, START, NIGHT, tolerance_m) == want
    # Per row x gap x change: the SQL rows summed.
    summed = Counter()
    for r in want:
        summed[(r["row"], (r["date"] - r["prev_date"]).days, r["from_quality"], r["to_quality"])] += r["fruit"]
    got = report_transitions(con, START, NIGHT, tolerance_m, per_night=False)
    assert {(r["row"], r["days"], r["from_quality"], r["to_quality"]): r["fruit"] for r in got} == summed
    assert [(r["row"], r["days"], r["from_quality"], r["to_quality"]) for r in got] == sorted(summed)


def test_a_tie_goes_to_the_lower_sub_region_then_track_id() -> None:
    # One fruit on night 1, two equally near on night 2 (s2 track 1, s1 track 7): s1/7 is the match.
    rows = [(START, "s1", 3, 1.0, "green"), (START + dt.timedelta(days=1), "s2", 1, 1.25, "red"),
            (START + dt.timedelta(days=1), "s1", 7, 0.75, "mixed")]
    tracks = pa.Table.from_pylist([
        {"date": d, "row": "r", "sub_region": sr, "track_id": tid, "counted": True, "position_m": p,
         "quality_name": q, "first_cy_px": 100.0, "last_cy_px": 100.0, "mean_height_px": 20.0}
        for d, sr, tid, p, q in rows])
    runs = pa.Table.from_pylist([{"date": d, "row": "r", "sub_region": sr, "status": "ok"}
                                 for d, sr in {(d, sr) for d, sr, *_ in rows}])
    con = _connection(tracks, runs)
    want = [{"row": "r", "prev_date": START, "date": START + dt.timedelta(days=1), "from_quality": "green",
             "to_quality": "mixed", "fruit": 1}]
    assert _sql_rows(con, 0.5) == want
    assert report_transitions(con, START, NIGHT, 0.5) == want


def test_no_fruit_no_transitions() -> None:
    tracks, runs = _tables(0)
    con = _connection(tracks.slice(0, 0), runs)
    assert report_transitions(con, START, NIGHT, 0.05) == [] == _sql_rows(con, 0.05)
    assert match_transitions(tracks.slice(0, 0), 0.05) == []
