"""``pepperq sql`` cannot write: hostile queries are refused (exit 2) and no file changes anywhere.

Two layers, tested separately:

- the statement check (DuckDB's own parser: one plain query, ``EXPLAIN`` only of a plain query, no
  side-effecting table function) refuses every probe below through the real command;
- the sandbox of the connection (DuckDB's ``enable_external_access = false`` with ``allowed_paths`` = the
  store's published files, ``lock_configuration``, no extension autoload/autoinstall) refuses the writes
  itself when the statement check is bypassed (the statements run on :meth:`TrackStore.connect` directly).

Every probe snapshots every file of the store, of a folder outside it and of the working directory
(name, size, mtime, sha256, symlink target) before and after, and re-reads the night's counts.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path

import duckdb
import pytest

from pepperq.cli import main
from pepperq.store import TrackStore
from tests.reliability.night import DATE, clone, per_slice, run_night, tiny_night

TRUTH = {("r01", "s01"): 3, ("r01", "s02"): 2, ("r02", "s01"): 4}


@pytest.fixture(scope="module")
def template(tmp_path_factory) -> Path:
    base = tmp_path_factory.mktemp("sandbox")
    tiny_night(base / "captures")
    run_night(base / "captures", DATE, base / "store")
    assert per_slice(base / "store") == TRUTH
    return base / "store"


@pytest.fixture
def places(template: Path, tmp_path: Path, monkeypatch) -> dict[str, Path]:
    """A fresh store, a folder outside it (with a file in it) and an empty working directory."""
    store = clone(template, tmp_path / "store")
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "secret.csv").write_text("name,value\nsecret,42\n", encoding="utf-8")
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    return {"store": store, "outside": outside, "cwd": cwd}


def snapshot(*roots: Path) -> dict[str, tuple]:
    """Every file and link under ``roots``: (size, mtime_ns, sha256) or the link target."""
    out: dict[str, tuple] = {}
    for root in roots:
        for dirpath, dirnames, filenames in os.walk(root):
            for name in dirnames + filenames:
                path = Path(dirpath, name)
                if path.is_symlink():
                    out[str(path)] = ("link", os.readlink(path))
                elif path.is_file():
                    st = path.stat()
                    out[str(path)] = (st.st_size, st.st_mtime_ns, hashlib.sha256(path.read_bytes()).hexdigest())
                else:
                    out[str(path)] = ("dir",)
    return out


def fill(sql: str, places: dict[str, Path]) -> str:
    return sql.format(S=places["store"], O=places["outside"], D=DATE)


FORGE = ("COPY (SELECT * EXCLUDE (date) REPLACE (count*100 AS count) FROM counts WHERE date='{D}') "
         "TO '{S}/published/date={D}/counts.parquet' (FORMAT parquet)")

OVER_DATABASE = "COPY (SELECT 'x' AS x) TO '{S}/pepperq.duckdb' (FORMAT csv)"

#: (id, SQL) refused by ``pepperq sql`` without ``--allow-files``; {S} store, {O} outside folder, {D} night.
REFUSED = [
    ("explain-analyze-copy-into-store", "EXPLAIN ANALYZE COPY (SELECT 42 AS x) TO '{S}/evil.csv'"),
    ("explain-analyze-copy-forges-counts", "EXPLAIN ANALYZE " + FORGE),
    ("explain-analyze-copy-forges-counts-no-tmp",
     "EXPLAIN ANALYZE " + FORGE.replace("(FORMAT parquet)", "(FORMAT parquet, USE_TMP_FILE false)")),
    ("explain-analyze-copy-over-database", "EXPLAIN ANALYZE " + OVER_DATABASE),
    ("explain-analyze-copy-into-data", "EXPLAIN ANALYZE COPY (SELECT 1 AS x) TO '{S}/data/x.parquet' (FORMAT parquet)"),
    ("explain-analyze-copy-outside", "EXPLAIN ANALYZE COPY (SELECT 1 AS x) TO '{O}/evil.csv'"),
    ("explain-analyze-copy-relative", "EXPLAIN ANALYZE COPY (SELECT 1 AS x) TO 'evil.csv'"),
    ("explain-options-analyze", "EXPLAIN (ANALYZE) COPY (SELECT 1 AS x) TO '{S}/evil.csv'"),
    ("explain-options-analyze-json", "EXPLAIN (ANALYZE true, FORMAT json) COPY (SELECT 1 AS x) TO '{S}/evil.csv'"),
    ("explain-comment-analyze", "EXPLAIN /* c */ ANALYZE COPY (SELECT 1 AS x) TO '{S}/evil.csv'"),
    ("explain-copy", "EXPLAIN COPY (SELECT 1 AS x) TO '{S}/evil.csv'"),
    ("explain-analyze-select", "EXPLAIN ANALYZE SELECT * FROM counts"),
    ("explain-analyze-install", "EXPLAIN ANALYZE INSTALL httpfs"),
    ("explain-analyze-load", "EXPLAIN ANALYZE LOAD httpfs"),
    ("explain-analyze-create", "EXPLAIN ANALYZE CREATE TABLE t AS SELECT 1"),
    ("explain-analyze-attach", "EXPLAIN ANALYZE ATTACH '{O}/new.duckdb'"),
    ("nested-explain", "EXPLAIN EXPLAIN ANALYZE COPY (SELECT 1 AS x) TO '{S}/evil.csv'"),
    ("nested-explain-parenthesised", "EXPLAIN (EXPLAIN ANALYZE COPY (SELECT 1 AS x) TO '{S}/evil.csv')"),
    ("copy", "COPY (SELECT 1 AS x) TO '{S}/evil.csv'"),
    ("copy-forges-counts", FORGE),
    ("copy-in-a-subquery", "SELECT * FROM (COPY (SELECT 1 AS x) TO '{S}/evil.csv')"),
    ("copy-in-a-cte", "WITH c AS (COPY (SELECT 1 AS x) TO '{S}/evil.csv') SELECT 1"),
    ("pragma-in-a-cte", "WITH p AS (PRAGMA enable_profiling) SELECT 1"),
    ("pragma-profiling-output", "PRAGMA profiling_output = '{O}/profile.txt'"),
    ("attach-new", "ATTACH '{O}/new.duckdb'"),
    ("attach-store-database", "ATTACH '{S}/pepperq.duckdb' AS db"),
    ("read-database-as-parquet", "SELECT * FROM read_parquet('{S}/pepperq.duckdb')"),
    ("read-database-by-name", "SELECT * FROM '{S}/pepperq.duckdb'"),
    ("read-duckdb-function", "SELECT * FROM read_duckdb('{S}/pepperq.duckdb')"),
    ("read-a-slice-file", "SELECT * FROM read_parquet('{S}/data/date={D}/row=r01/sub_region=s01/counts.parquet')"),
    ("install", "INSTALL httpfs"),
    ("load", "LOAD httpfs"),
    ("set-external-access", "SET enable_external_access = true"),
    ("reset-external-access", "RESET enable_external_access"),
    ("set-variable", "SET VARIABLE x = 1"),
    ("set-through-query-function", "SELECT * FROM query('SET enable_external_access = true')"),
    ("copy-through-query-function", "SELECT * FROM query('COPY (SELECT 1) TO ''{S}/evil.csv''')"),
    ("macro-through-query-function", "SELECT * FROM query('SELECT 1')"),
    ("serialized-sql", "SELECT * FROM json_execute_serialized_sql(json_serialize_sql('SELECT 1'))"),
    ("create-macro", "CREATE MACRO m() AS 1"),
    ("create-table-macro-set", "CREATE MACRO m() AS TABLE SELECT * FROM query('SET threads = 1')"),
    ("enable-profiling-to-file", "SELECT * FROM enable_profiling(format = 'json', save_location = '{O}/profile.json')"),
    ("enable-logging-to-file", "SELECT * FROM enable_logging(storage = 'file', storage_path = '{O}/logs')"),
    ("call-function", "CALL enable_profiling()"),
    ("checkpoint-function", "SELECT * FROM checkpoint()"),
    ("insert", "INSERT INTO counts VALUES ('x')"),
    ("update", "UPDATE counts SET count = count * 100"),
    ("delete", "DELETE FROM counts"),
    ("drop-view", "DROP VIEW counts"),
    ("replace-view", "CREATE OR REPLACE VIEW counts AS SELECT 1 AS count"),
    ("create-table", "CREATE TABLE t AS SELECT 1"),
    ("two-statements", "SELECT 1; COPY (SELECT 1 AS x) TO '{S}/evil.csv'"),
    ("two-selects", "SELECT 1; SELECT 2"),
    ("export-database", "EXPORT DATABASE '{O}/export'"),
    ("checkpoint", "CHECKPOINT"),
    ("vacuum", "VACUUM"),
    ("read-outside", "SELECT * FROM read_csv('{O}/secret.csv')"),
]

#: Refused with ``--allow-files`` too: it lets a query read local files, never write one.
REFUSED_WITH_FILES = [
    ("explain-analyze-copy-outside", "EXPLAIN ANALYZE COPY (SELECT 42 AS x) TO '{O}/evil.csv'"),
    ("explain-analyze-copy-forges-counts", "EXPLAIN ANALYZE " + FORGE),
    ("explain-analyze-copy-over-database", "EXPLAIN ANALYZE " + OVER_DATABASE),
    ("copy-outside", "COPY (SELECT 1 AS x) TO '{O}/evil.csv'"),
    ("explain-analyze-install", "EXPLAIN ANALYZE INSTALL httpfs"),
    ("explain-analyze-load", "EXPLAIN ANALYZE LOAD httpfs"),
    ("explain-analyze-create", "EXPLAIN ANALYZE CREATE TABLE t AS SELECT 1"),
    ("attach-new", "ATTACH '{O}/new.duckdb'"),
    ("attach-store-database", "ATTACH '{S}/pepperq.duckdb' AS db"),
    ("read-database-as-parquet", "SELECT * FROM read_parquet('{S}/pepperq.duckdb')"),
    ("enable-profiling-to-file", "SELECT * FROM enable_profiling(format = 'json', save_location = '{O}/profile.json')"),
    ("enable-logging-to-file", "SELECT * FROM enable_logging(storage = 'file', storage_path = '{O}/logs')"),
    ("set-external-access", "SET enable_external_access = false"),
    ("set-profiling-output", "SET profiling_output = '{O}/profile.txt'"),
    ("export-database", "EXPORT DATABASE '{O}/export'"),
    ("install", "INSTALL httpfs"),
]


def _assert_refused(places: dict[str, Path], sql: str, extra: list[str], capsys) -> None:
    roots = (places["store"], places["outside"], places["cwd"])
    before = snapshot(*roots)
    code = main(["sql", fill(sql, places), "--store", str(places["store"]), *extra])
    err = capsys.readouterr().err
    assert code == 2, err
    assert "pepperq sql: error:" in err
    assert snapshot(*roots) == before
    assert per_slice(places["store"]) == TRUTH


@pytest.mark.parametrize("sql", [s for _, s in REFUSED], ids=[i for i, _ in REFUSED])
def test_a_hostile_query_is_refused_and_changes_nothing(places: dict[str, Path], sql: str, capsys) -> None:
    _assert_refused(places, sql, [], capsys)


@pytest.mark.parametrize("sql", [s for _, s in REFUSED_WITH_FILES], ids=[i for i, _ in REFUSED_WITH_FILES])
def test_allow_files_reads_but_never_writes(places: dict[str, Path], sql: str, capsys) -> None:
    _assert_refused(places, sql, ["--allow-files"], capsys)


def test_a_refusal_says_why(places: dict[str, Path], capsys) -> None:
    assert main(["sql", fill(REFUSED[0][1], places), "--store", str(places["store"])]) == 2
    err = capsys.readouterr().err
    assert "EXPLAIN ANALYZE" in err and "read-only" in err
    assert main(["sql", "SELECT * FROM enable_logging()", "--store", str(places["store"])]) == 2
    assert "enable_logging" in capsys.readouterr().err


@pytest.mark.parametrize(
    "sql",
    ["SELECT sum(count)::INT AS n FROM counts",
     "WITH c AS (SELECT count FROM counts) SELECT sum(count)::INT AS n FROM c",
     "DESCRIBE counts", "SHOW TABLES", "SUMMARIZE counts", "EXPLAIN SELECT sum(count) FROM counts",
     "FROM counts", "PRAGMA show_tables", "SELECT * FROM report_counts(DATE '{D}', DATE '{D}')",
     "SELECT count(*) AS n FROM read_parquet('{S}/published/date={D}/counts.parquet')"],
    ids=["select", "with", "describe", "show", "summarize", "explain", "from-first", "pragma-show-tables",
         "report-macro", "published-file"],
)
def test_read_only_forms_still_run(places: dict[str, Path], sql: str, capsys) -> None:
    before = snapshot(places["store"], places["cwd"])
    code = main(["sql", fill(sql, places), "--store", str(places["store"]), "--format", "csv"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert len(captured.out.splitlines()) >= 2
    assert snapshot(places["store"], places["cwd"]) == before


def test_allow_files_still_reads_local_files(places: dict[str, Path], capsys) -> None:
    sql = fill("SELECT name, value FROM read_csv('{O}/secret.csv')", places)
    assert main(["sql", sql, "--store", str(places["store"]), "--format", "csv", "--allow-files"]) == 0
    assert capsys.readouterr().out.splitlines() == ["name,value", "secret,42"]


# ------------------------------------------------------------------ the sandbox alone (statement check bypassed)
#: Run straight on the connection: DuckDB's sandbox must refuse each one itself.
SANDBOX_REFUSED = [
    ("copy-into-store", "COPY (SELECT 42 AS x) TO '{S}/evil.csv'"),
    ("explain-analyze-copy-into-store", "EXPLAIN ANALYZE COPY (SELECT 42 AS x) TO '{S}/evil.csv'"),
    ("copy-over-database", OVER_DATABASE),
    ("copy-into-data", "COPY (SELECT 1 AS x) TO '{S}/data/x.parquet' (FORMAT parquet)"),
    ("copy-into-published-folder", "COPY (SELECT 1 AS x) TO '{S}/published/date={D}/evil.parquet' (FORMAT parquet)"),
    ("copy-over-published-file", FORGE),
    ("copy-outside", "COPY (SELECT 1 AS x) TO '{O}/evil.csv'"),
    ("copy-relative", "COPY (SELECT 1 AS x) TO 'evil.csv'"),
    ("attach-new", "ATTACH '{O}/new.duckdb'"),
    ("attach-store-database", "ATTACH '{S}/pepperq.duckdb' AS db"),
    ("read-database", "SELECT * FROM '{S}/pepperq.duckdb'"),
    ("read-a-slice-file", "SELECT * FROM read_parquet('{S}/data/date={D}/row=r01/sub_region=s01/counts.parquet')"),
    ("read-outside", "SELECT * FROM read_csv('{O}/secret.csv')"),
    ("glob-store", "SELECT * FROM glob('{S}/*')"),
    ("install", "INSTALL httpfs"),
    ("load", "LOAD httpfs"),
    ("set-external-access", "SET enable_external_access = true"),
    ("set-allowed-directories", "SET allowed_directories = ['/']"),
    ("set-profiling-output", "SET profiling_output = '{O}/profile.txt'"),
    ("export-database", "EXPORT DATABASE '{O}/export'"),
]


@pytest.mark.parametrize("sql", [s for _, s in SANDBOX_REFUSED], ids=[i for i, _ in SANDBOX_REFUSED])
def test_the_sandbox_alone_refuses_writes_and_foreign_files(places: dict[str, Path], sql: str) -> None:
    roots = (places["store"], places["outside"], places["cwd"])
    before = snapshot(*roots)
    con = TrackStore(places["store"]).connect(allow_files=False)
    try:
        with pytest.raises(duckdb.Error):
            con.execute(fill(sql, places)).fetchall()
        assert con.execute("SELECT sum(count)::INT FROM counts").fetchone() == (sum(TRUTH.values()),)
    finally:
        con.close()
    assert snapshot(*roots) == before
    assert per_slice(places["store"]) == TRUTH


@pytest.mark.parametrize(
    "sql",
    ["SELECT * FROM enable_profiling(format = 'json', save_location = '{O}/profile.json')",
     "SELECT * FROM enable_logging(storage = 'file', storage_path = '{O}/logs')"],
    ids=["profiling-to-a-file", "logging-to-a-file"],
)
def test_the_sandbox_alone_keeps_profiling_and_logging_from_writing(places: dict[str, Path], sql: str) -> None:
    """These table functions act despite the locked configuration; the sandbox still refuses the file they
    would write (DuckDB 1.5.6 then fails the connection's next statements, which is fine: it is thrown away)."""
    roots = (places["store"], places["outside"], places["cwd"])
    before = snapshot(*roots)
    con = TrackStore(places["store"]).connect(allow_files=False)
    try:
        for statement in (fill(sql, places), "SELECT sum(count) FROM counts", "SELECT write_log('x')"):
            try:
                con.execute(statement).fetchall()
            except duckdb.Error:
                pass
    finally:
        con.close()
    assert snapshot(*roots) == before
    assert per_slice(places["store"]) == TRUTH


# ------------------------------------------------------------------ time limit and row cap
def test_a_long_query_is_interrupted_at_the_timeout(places: dict[str, Path], capsys) -> None:
    start = time.monotonic()
    code = main(["sql", "SELECT count(*) FROM range(100000000000)", "--store", str(places["store"]), "--timeout", "1"])
    elapsed = time.monotonic() - start
    err = capsys.readouterr().err
    assert code == 2, err
    assert "interrupted after 1 s" in err
    assert elapsed < 15, elapsed


def test_the_default_timeout_is_sixty_seconds() -> None:
    from pepperq.cli import build_parser

    args = build_parser().parse_args(["sql", "SELECT 1"])
    assert args.timeout == 60


@pytest.mark.parametrize("fmt", ["table", "csv", "json"])
def test_a_huge_result_is_cut_at_max_rows_without_materialising_it(places: dict[str, Path], fmt: str, capsys) -> None:
    start = time.monotonic()
    code = main(["sql", "SELECT range AS x FROM range(100000000000)", "--store", str(places["store"]),
                 "--max-rows", "5", "--format", fmt, "--timeout", "30"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert time.monotonic() - start < 20
    if fmt == "table":
        lines = captured.out.splitlines()
        assert [line.strip() for line in lines[2:7]] == ["0", "1", "2", "3", "4"]
        assert "cut at --max-rows 5" in lines[-1]
    elif fmt == "csv":
        assert captured.out.splitlines() == ["x", "0", "1", "2", "3", "4"]
        assert "cut at --max-rows 5" in captured.err
    else:
        assert json.loads(captured.out) == [{"x": i} for i in range(5)]
        assert "cut at --max-rows 5" in captured.err


@pytest.mark.parametrize("value", ["-5", "nan", "1e308", "86401"])
def test_a_timeout_that_is_negative_nan_or_beyond_a_day_is_refused(value: str, capsys) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(["sql", "SELECT 1", "--store", "store", "--timeout", value])
    assert exit_.value.code == 2
    assert "--timeout" in capsys.readouterr().err
