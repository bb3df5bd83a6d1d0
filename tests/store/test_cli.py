"""``pepperq sql``."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pepperq.cli import main
from pepperq.store import TrackStore
from tests.store.test_track_store import write


@pytest.fixture
def store(tmp_path: Path) -> Path:
    s = TrackStore(tmp_path / "store")
    write(s, "2026-12-01", "r01", "s01", 3)
    write(s, "2026-12-01", "r02", "s01", 2)
    s.refresh_views()
    return s.root


def test_table_output(store: Path, capsys) -> None:
    code = main(["sql", "SELECT row, sum(count)::INT AS fruit FROM counts GROUP BY row ORDER BY row",
                 "--store", str(store)])
    out = capsys.readouterr().out.splitlines()
    assert code == 0
    assert out[0].split() == ["row", "fruit"]
    assert [line.split() for line in out[2:4]] == [["r01", "3"], ["r02", "2"]]
    assert out[-1] == "(2 rows)"


def test_csv_and_json_with_a_bound_parameter(store: Path, capsys) -> None:
    sql = "SELECT row, date, count FROM counts WHERE row = ? AND quality_name = 'red'"
    assert main(["sql", sql, "--store", str(store), "--format", "csv", "--param", "r02"]) == 0
    assert capsys.readouterr().out.splitlines() == ["row,date,count", "r02,2026-12-01,2"]
    assert main(["sql", sql, "--store", str(store), "--format", "json", "--param", "r01"]) == 0
    assert json.loads(capsys.readouterr().out) == [{"row": "r01", "date": "2026-12-01", "count": 3}]


def test_writes_are_refused(store: Path, capsys) -> None:
    assert main(["sql", "DROP VIEW counts", "--store", str(store)]) == 2
    assert "only read-only queries" in capsys.readouterr().err
    assert TrackStore(store).query("SELECT count(*) AS n FROM counts").column("n").to_pylist() == [6]


def test_missing_store_is_a_clear_error(tmp_path: Path, capsys) -> None:
    assert main(["sql", "SELECT 1", "--store", str(tmp_path / "nope")]) == 2
    assert "not a pepperq store" in capsys.readouterr().err
