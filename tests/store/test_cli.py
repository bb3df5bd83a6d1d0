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


@pytest.fixture
def outside_file(tmp_path: Path) -> Path:
    path = tmp_path / "outside" / "secret.csv"
    path.parent.mkdir()
    path.write_text("name,value\nsecret,42\n", encoding="utf-8")
    return path


def test_reading_local_files_is_refused_by_default(store: Path, outside_file: Path, capsys) -> None:
    for sql in (f"SELECT * FROM read_csv('{outside_file}')", f"SELECT * FROM glob('{outside_file.parent}/*')",
                f"WITH x AS (SELECT * FROM read_text('{outside_file}')) SELECT * FROM x",
                f"SELECT * FROM read_csv('{store}/../outside/secret.csv')"):
        assert main(["sql", sql, "--store", str(store)]) == 2, sql
        captured = capsys.readouterr()
        assert "secret" not in captured.out
        assert "other than the store's published files" in captured.err and "--allow-files" in captured.err
        assert str(outside_file.parent) in captured.err or "outside/secret.csv" in captured.err


def test_allow_files_reads_local_files(store: Path, outside_file: Path, capsys) -> None:
    sql = f"SELECT name, value FROM read_csv('{outside_file}')"
    assert main(["sql", sql, "--store", str(store), "--format", "csv", "--allow-files"]) == 0
    assert capsys.readouterr().out.splitlines() == ["name,value", "secret,42"]


def test_the_store_itself_stays_readable_without_allow_files(store: Path, capsys, monkeypatch) -> None:
    sql = f"SELECT count(*) AS n FROM read_parquet('{store}/published/date=2026-12-01/counts.parquet')"
    assert main(["sql", sql, "--store", str(store), "--format", "json"]) == 0
    assert json.loads(capsys.readouterr().out) == [{"n": 6}]
    monkeypatch.chdir(store.parent)  # a relative --store, as in the default ./store
    sql = "SELECT row, sum(count)::INT AS fruit FROM counts GROUP BY row ORDER BY row"
    assert main(["sql", sql, "--store", store.name, "--format", "csv"]) == 0
    assert capsys.readouterr().out.splitlines() == ["row,fruit", "r01,3", "r02,2"]


@pytest.mark.parametrize(
    "sql",
    ["SELECT * FROM counts", "SELECT * FROM detections", "SELECT * FROM tracks", "SELECT * FROM runs",
     "SELECT * FROM attempts", "SELECT * FROM quality_by_row_day", "SELECT * FROM row_day_summary",
     "SELECT * FROM sub_region_summary", "SELECT * FROM night_runs", "SELECT * FROM failures", "DESCRIBE tracks"],
    ids=["counts", "detections", "tracks", "runs", "attempts", "quality-by-row-day", "row-day-summary",
         "sub-region-summary", "night-runs", "failures", "describe"],
)
def test_every_view_reads_the_same_with_file_access_limited(store: Path, sql: str) -> None:
    s = TrackStore(store)
    ordered = sql if sql.startswith("DESCRIBE") else f"SELECT * FROM ({sql}) ORDER BY ALL"
    limited = s.query(ordered, allow_files=False)
    assert limited.equals(s.query(ordered))
    if sql == "SELECT * FROM counts":
        assert limited.num_rows == 6


def test_show_tables_lists_each_view_once_with_file_access_limited(store: Path) -> None:
    s = TrackStore(store)
    names = s.query("SHOW TABLES", allow_files=False).column("name").to_pylist()
    assert len(names) == len(set(names))
    assert sorted(names) == sorted(s.query("SHOW TABLES").column("name").to_pylist())
    assert {"counts", "tracks", "detections", "row_day_summary"} <= set(names)


def test_limited_connection_cannot_switch_file_access_back_on(store: Path, outside_file: Path) -> None:
    import duckdb

    con = TrackStore(store).connect(allow_files=False)
    try:
        with pytest.raises(duckdb.Error, match="locked"):
            con.execute("SET enable_external_access = true")
        with pytest.raises(duckdb.PermissionException):
            con.execute(f"SELECT * FROM read_csv('{outside_file}')")
        assert con.execute("SELECT sum(count)::INT FROM counts").fetchone() == (5,)
    finally:
        con.close()


def test_store_verify_of_a_missing_store_is_a_clear_error(tmp_path: Path, capsys) -> None:
    assert main(["store", "verify", "--store", str(tmp_path / "nope")]) == 2
    assert "not a pepperq store" in capsys.readouterr().err


def test_store_verify_of_a_clean_store_exits_0(store: Path, capsys) -> None:
    assert main(["store", "verify", "--store", str(store), "--check-only"]) == 0
    assert "1 night checked" in capsys.readouterr().out


def test_sql_from_a_file_and_from_stdin(store: Path, tmp_path: Path, capsys, monkeypatch) -> None:
    import io

    sql = "SELECT row, sum(count)::INT AS fruit FROM counts GROUP BY row ORDER BY row"
    path = tmp_path / "q.sql"
    path.write_text(sql + "\n", encoding="utf-8")
    assert main(["sql", "--file", str(path), "--store", str(store), "--format", "csv"]) == 0
    assert capsys.readouterr().out.splitlines() == ["row,fruit", "r01,3", "r02,2"]
    monkeypatch.setattr("sys.stdin", io.StringIO(sql.replace("ORDER BY row", "ORDER BY row DESC")))
    assert main(["sql", "-", "--store", str(store), "--format", "csv"]) == 0
    assert capsys.readouterr().out.splitlines() == ["row,fruit", "r02,2", "r01,3"]


@pytest.mark.parametrize("argv, message", [
    ([], "give the SQL as the argument or with --file"),
    (["SELECT 1", "--file", "x.sql"], "not both"),
    (["--file", "{missing}"], "no such file"),
    (["--file", "{empty}"], "no SQL in it"),
    (["   "], "the query argument: no SQL in it"),
])
def test_sql_source_errors_name_the_source(store: Path, tmp_path: Path, capsys, argv, message) -> None:
    (tmp_path / "empty.sql").write_text("\n  \n", encoding="utf-8")
    argv = [a.format(missing=tmp_path / "missing.sql", empty=tmp_path / "empty.sql") for a in argv]
    assert main(["sql", *argv, "--store", str(store)]) == 2
    err = capsys.readouterr().err
    assert message in err
    if message == "no such file":
        assert "missing.sql" in err


def test_markdown_output_is_a_pipe_table(store: Path, capsys) -> None:
    sql = "SELECT row, sum(count)::INT AS fruit, 'a|b' AS note FROM counts GROUP BY row ORDER BY row"
    assert main(["sql", sql, "--store", str(store), "--format", "markdown"]) == 0
    assert capsys.readouterr().out.splitlines() == [
        "| row | fruit | note |", "| --- | ---: | --- |", "| r01 | 3 | a\\|b |", "| r02 | 2 | a\\|b |"]


def test_per_quality_lists_become_one_column_per_quality(store: Path, capsys) -> None:
    sql = "SELECT row, fruit, by_quality FROM row_day_summary ORDER BY row"
    assert main(["sql", sql, "--store", str(store), "--format", "markdown"]) == 0
    lines = capsys.readouterr().out.splitlines()
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    assert header[:2] == ["row", "fruit"] and "red" in header and "by_quality" not in header
    red = header.index("red")
    cells = [[c.strip() for c in line.strip("|").split("|")] for line in lines[2:]]
    assert [(c[0], c[1], c[red]) for c in cells] == [("r01", "3", "3"), ("r02", "2", "2")]
    # The sum of the quality columns is the row's fruit.
    assert all(sum(int(v) for v in c[2:]) == int(c[1]) for c in cells)
    # JSON keeps the list as it is.
    assert main(["sql", sql, "--store", str(store), "--format", "json"]) == 0
    assert {q["quality"] for q in json.loads(capsys.readouterr().out)[0]["by_quality"]} >= {"red"}
