"""The statement check and the limited runner of ``pepperq.store.sandbox`` (the whole command: tests/reliability)."""

from __future__ import annotations

import duckdb
import pytest

from pepperq.store.errors import QueryRefused, QueryTimeout
from pepperq.store.sandbox import lock_down, read_only_statement, run_limited


@pytest.fixture
def con():
    c = duckdb.connect(":memory:")
    c.execute("CREATE TEMP MACRO store_macro(n) AS TABLE SELECT * FROM range(n)")
    yield c
    c.close()


@pytest.mark.parametrize(
    ("sql", "runs"),
    [("SELECT 1", "SELECT 1"), ("EXPLAIN SELECT 1", "EXPLAIN SELECT 1"),
     ("/* why */ EXPLAIN   SELECT ? AS a", "EXPLAIN SELECT ? AS a"), ("FROM range(3)", "FROM range(3)"),
     ("SELECT * FROM store_macro(2)", "SELECT * FROM store_macro(2)")],
    ids=["select", "explain", "explain-with-comment-and-parameter", "from-first", "store-macro"],
)
def test_what_runs_is_the_parsers_text_of_the_checked_query(con, sql: str, runs: str) -> None:
    assert read_only_statement(con, sql) == runs


def test_a_pragma_that_is_a_query_runs_as_its_query(con) -> None:
    text = read_only_statement(con, "PRAGMA show_tables")
    assert "duckdb_tables" in text and "PRAGMA" not in text


@pytest.mark.parametrize(
    ("sql", "says"),
    [("EXPLAIN ANALYZE SELECT 1", "EXPLAIN is followed by 'ANALYZE SELECT 1'"),
     ("EXPLAIN (FORMAT json) SELECT 1", "EXPLAIN options are refused"),
     ("SELECT * FROM query('SELECT 1')", "['query']"),
     ("WITH a AS (SELECT * FROM enable_profiling()) SELECT 1", "['enable_profiling']"),
     ("SELECT (SELECT count(*) FROM checkpoint())", "['checkpoint']"),
     ("SELECT 1; SELECT 2", "exactly one SQL statement, got 2"),
     ("SET threads = 1", "got a SET statement"),
     ("SELEC 1", "does not parse")],
    ids=["explain-analyze", "explain-options", "query-function", "function-in-a-cte", "function-in-a-subquery",
         "two-statements", "set", "syntax-error"],
)
def test_refusals_say_what_is_wrong(con, sql: str, says: str) -> None:
    with pytest.raises(QueryRefused) as info:
        read_only_statement(con, sql)
    assert says in str(info.value)


def test_run_limited_cuts_the_result_and_says_so(con) -> None:
    table, truncated = run_limited(con, "SELECT * FROM range(10)", None, 10, 4)
    assert table.column(0).to_pylist() == [0, 1, 2, 3] and truncated
    table, truncated = run_limited(con, "SELECT * FROM range(?)", [4], 10, 4)
    assert table.num_rows == 4 and not truncated
    table, truncated = run_limited(con, "SELECT 1 AS x WHERE false", None, 10, 4)
    assert table.num_rows == 0 and table.column_names == ["x"] and not truncated


def test_run_limited_interrupts_at_the_time_limit(con) -> None:
    with pytest.raises(QueryTimeout, match="interrupted after 0.5 s"):
        run_limited(con, "SELECT count(*) FROM range(100000000000)", None, 0.5, None)


def test_lock_down_keeps_listed_files_readable_and_everything_else_closed(con, tmp_path) -> None:
    ok, other = tmp_path / "ok.csv", tmp_path / "other.csv"
    ok.write_text("a\n1\n")
    other.write_text("a\n2\n")
    lock_down(con, [str(ok)])
    assert con.execute(f"SELECT a FROM read_csv('{ok}')").fetchall() == [(1,)]
    with pytest.raises(duckdb.PermissionException):
        con.execute(f"SELECT a FROM read_csv('{other}')")
    with pytest.raises(duckdb.Error, match="locked"):
        con.execute("SET enable_external_access = true")
