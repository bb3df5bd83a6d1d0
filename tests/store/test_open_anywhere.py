"""``<store>/pepperq.duckdb`` opens in a stock DuckDB client from any folder; a moved store is re-homed."""

from __future__ import annotations

import logging
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from pepperq.cli import main
from pepperq.store import TrackStore
from pepperq.store.queries import rooted_sql
from tests.store.test_track_store import write

STOCK_CLIENT = textwrap.dedent("""
    import sys, duckdb
    con = duckdb.connect(sys.argv[1], read_only=True)
    print(con.execute("SELECT sum(count)::INT FROM counts").fetchone()[0])
""")


def _stock_count(db: Path, cwd: Path) -> str:
    """The fruit count a plain ``duckdb`` Python client (no pepperq) reads from ``db``, started in ``cwd``."""
    out = subprocess.run([sys.executable, "-c", STOCK_CLIENT, str(db)], cwd=cwd, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


@pytest.fixture
def store(tmp_path: Path) -> TrackStore:
    s = TrackStore(tmp_path / "farm" / "store")
    write(s, "2026-12-01", "r01", "s01", 3)
    s.refresh_views()
    return s


def test_a_stock_client_opens_the_database_from_another_folder(store: TrackStore, tmp_path: Path) -> None:
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    assert _stock_count(store.db_path, elsewhere) == "3"
    assert _stock_count(store.db_path, store.root) == "3"
    # The store's own sql/ copy stays relative (it documents the views, runnable from the store folder).
    assert "'published/" in (store.root / "sql" / "01_tables.sql").read_text()


def test_the_duckdb_cli_opens_it_from_another_folder(store: TrackStore, tmp_path: Path) -> None:
    cli_pkg = pytest.importorskip("duckdb_cli", reason="the duckdb-cli package (test extra) is not installed")
    binary = Path(cli_pkg.__file__).parent / "duckdb"
    out = subprocess.run([str(binary), str(store.db_path), "-readonly", "-csv", "-noheader", "-c",
                          "SELECT sum(count)::INT FROM counts"], cwd=tmp_path, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "3"


def test_a_copied_store_reads_its_own_files_and_rehome_points_the_database_at_it(
        store: TrackStore, tmp_path: Path, capsys, caplog) -> None:
    copy_root = tmp_path / "moved" / "store"
    shutil.copytree(store.root, copy_root, symlinks=True)
    copy = TrackStore(copy_root)
    write(copy, "2026-12-01", "r02", "s01", 5)  # only the copy has this sub-region
    copy.publish_all()
    assert copy.query("SELECT sum(count)::INT AS n FROM counts").column("n").to_pylist() == [8]  # sandboxed views
    with caplog.at_level(logging.WARNING):
        con = copy.connect()  # the database file's views, unless they read another folder
        assert con.execute("SELECT sum(count)::INT FROM counts").fetchone()[0] == 8
        con.close()
    assert "not this store (moved or copied?)" in caplog.text and "pepperq store rehome" in caplog.text
    assert _stock_count(copy.db_path, tmp_path) == "3"  # the database still reads the original store
    assert main(["store", "rehome", "--store", str(copy_root)]) == 0
    assert str(copy_root) in capsys.readouterr().out
    assert _stock_count(copy.db_path, tmp_path) == "8"
    assert _stock_count(store.db_path, tmp_path) == "3"  # the original is untouched
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        con = copy.connect()
        assert con.execute("SELECT sum(count)::INT FROM counts").fetchone()[0] == 8
        con.close()
    assert "moved or copied" not in caplog.text


def test_rehome_refuses_a_folder_that_is_not_a_store(tmp_path: Path, capsys) -> None:
    assert main(["store", "rehome", "--store", str(tmp_path)]) == 2
    assert "not a pepperq store" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # nothing written


def test_rooted_sql_quotes_the_root_and_leaves_glob_roots_relative() -> None:
    sql = "FROM read_parquet('published/date=*/counts.parquet')"
    assert rooted_sql(sql, Path("/data/o'brien/store")) == "FROM read_parquet('/data/o''brien/store/published/date=*/counts.parquet')"
    assert rooted_sql(sql, Path("/data/[farm]/store")) == sql
