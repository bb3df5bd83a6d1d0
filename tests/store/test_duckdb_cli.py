"""A stock DuckDB client (PyPI's ``duckdb-cli``, a test dependency) opens ``<store>/pepperq.duckdb`` from any folder."""

from __future__ import annotations

import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from pepperq.cli import main
from pepperq.store import TrackStore
from pepperq.store.queries import rooted_sql
from tests.store.test_track_store import write

FRUIT_PER_ROW = "SELECT row, sum(count)::INT AS fruit FROM counts GROUP BY row ORDER BY row"


def duckdb_cli() -> str:
    """The ``duckdb`` executable of this environment (``pip install -e '.[test]'`` installs it)."""
    beside = Path(sys.executable).parent / "duckdb"
    found = str(beside) if beside.is_file() else shutil.which("duckdb")
    if found is None:
        pytest.fail("the duckdb CLI is not installed: pip install -e '.[test]' (package duckdb-cli)")
    return found


def run_cli(db: Path, sql: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([duckdb_cli(), "-readonly", "-csv", str(db), "-c", sql], cwd=cwd, capture_output=True,
                          text=True, timeout=120)


@pytest.fixture
def store(tmp_path: Path) -> TrackStore:
    s = TrackStore(tmp_path / "farm" / "store")
    write(s, "2026-12-01", "r01", "s01", 3)
    write(s, "2026-12-01", "r02", "s01", 2)
    s.refresh_views()
    return s


@pytest.fixture
def elsewhere(tmp_path: Path) -> Path:
    folder = tmp_path / "somewhere" / "else"
    folder.mkdir(parents=True)
    return folder


def test_the_cli_version_matches_the_library() -> None:
    import duckdb

    out = subprocess.run([duckdb_cli(), "--version"], capture_output=True, text=True, check=True).stdout
    assert out.split()[0] == f"v{duckdb.__version__}"


def test_the_database_opens_from_another_folder(store: TrackStore, elsewhere: Path) -> None:
    out = run_cli(store.db_path, FRUIT_PER_ROW, cwd=elsewhere)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["row,fruit", "r01,3", "r02,2"]
    summary = run_cli(store.db_path, "SELECT row, fruit FROM row_day_summary ORDER BY row", cwd=elsewhere)
    assert summary.stdout.split() == ["row,fruit", "r01,3", "r02,2"], summary.stderr
    assert store.database_root() == store.root


def test_a_moved_store_is_rehomed(store: TrackStore, tmp_path: Path, elsewhere: Path, capsys, caplog) -> None:
    moved = tmp_path / "moved" / "store"
    moved.parent.mkdir()
    os.rename(store.root, moved)
    before = run_cli(moved / "pepperq.duckdb", FRUIT_PER_ROW, cwd=elsewhere)
    assert before.returncode != 0 and "No files found" in before.stderr  # still names the old folder
    # pepperq itself notices and reads the moved store's own files meanwhile
    with caplog.at_level(logging.WARNING, logger="pepperq.store.track_store"):
        con = TrackStore(moved).connect()
        try:
            assert con.execute(FRUIT_PER_ROW).fetchall() == [("r01", 3), ("r02", 2)]
        finally:
            con.close()
    assert "store rehome" in caplog.text and str(store.root / "published") in caplog.text

    assert main(["store", "rehome", "--store", str(moved)]) == 0
    said = capsys.readouterr().out
    assert str(moved) in said and f"they read {store.root} before" in said
    after = run_cli(moved / "pepperq.duckdb", FRUIT_PER_ROW, cwd=elsewhere)
    assert after.returncode == 0, after.stderr
    assert after.stdout.split() == ["row,fruit", "r01,3", "r02,2"]
    assert TrackStore(moved).database_root() == moved


def test_a_copy_reads_its_own_files_after_rehome(store: TrackStore, tmp_path: Path, elsewhere: Path) -> None:
    copy_root = tmp_path / "copy"
    shutil.copytree(store.root, copy_root, symlinks=True)
    copy = TrackStore(copy_root)
    write(copy, "2026-12-01", "r03", "s01", 7)
    copy.publish_all()  # publish without refreshing the views: the database still names the original
    assert run_cli(copy.db_path, FRUIT_PER_ROW, cwd=elsewhere).stdout.split() == ["row,fruit", "r01,3", "r02,2"]
    assert copy.query(FRUIT_PER_ROW).column("fruit").to_pylist() == [3, 2, 7]  # pepperq sql reads the copy
    copy.rehome()
    assert run_cli(copy.db_path, FRUIT_PER_ROW, cwd=elsewhere).stdout.split() == [
        "row,fruit", "r01,3", "r02,2", "r03,7"]
    assert run_cli(store.db_path, FRUIT_PER_ROW, cwd=elsewhere).stdout.split() == ["row,fruit", "r01,3", "r02,2"]


def test_rehome_of_a_folder_that_is_not_a_store_exits_2(tmp_path: Path, capsys) -> None:
    assert main(["store", "rehome", "--store", str(tmp_path / "nope")]) == 2
    assert "not a pepperq store" in capsys.readouterr().err
    assert not (tmp_path / "nope").exists()


def test_paths_are_made_absolute_unless_the_root_is_a_pattern(tmp_path: Path) -> None:
    sql = "FROM read_parquet('published/date=*/counts.parquet') -- the store's published/ files"
    assert rooted_sql(sql, tmp_path / "it's") == (
        f"FROM read_parquet('{tmp_path}/it''s/published/date=*/counts.parquet') -- the store's published/ files")
    assert rooted_sql(sql, tmp_path / "farm[1]") == sql


def test_the_database_file_is_of_a_storage_version_duckdb_1_5_reads(store: TrackStore) -> None:
    """A newer library writing a newer storage version (DuckDB 2.0 files) would lock out the 1.5 CLI."""
    import duckdb

    con = duckdb.connect(str(store.db_path), read_only=True)
    try:
        tags = con.execute("SELECT tags FROM duckdb_databases() WHERE path = ?", [str(store.db_path)]).fetchone()[0]
    finally:
        con.close()
    assert tags["storage_version"] == "v1.0.0+"
    out = run_cli(store.db_path, "SELECT library_version FROM pragma_version()", cwd=store.root)
    assert out.returncode == 0 and out.stdout.split()[1].startswith("v1.5."), out
