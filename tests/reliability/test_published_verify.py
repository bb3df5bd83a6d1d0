"""Published data is verifiable: a published file changed behind the store's back is found, named and repaired.

Each published night folder carries a manifest (size, mtime and sha256 of every file). A view refresh
(every nightly run) compares size and mtime and hashes a file whose mtime moved; ``pepperq store verify``
hashes every file. Both republish a wrong night from its slices (``data/``, the source of truth).
"""

from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path

import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from pepperq.cli import main
from pepperq.store import TrackStore
from tests.reliability.night import DATE, clone, per_slice, run_night, store_problems, tiny_night

TRUTH = {("r01", "s01"): 3, ("r01", "s02"): 2, ("r02", "s01"): 4}
COUNTS = f"published/date={DATE}/counts.parquet"


@pytest.fixture(scope="module")
def template(tmp_path_factory) -> Path:
    base = tmp_path_factory.mktemp("verify")
    tiny_night(base / "captures")
    run_night(base / "captures", DATE, base / "store")
    return base / "store"


@pytest.fixture
def store(template: Path, tmp_path: Path) -> Path:
    return clone(template, tmp_path / "store")


def forge_counts(store: Path, factor: int = 100) -> None:
    """Rewrite the published counts of the night with ``factor`` x the fruit, as a hostile writer would."""
    path = store / COUNTS
    table = pq.read_table(path)
    i = table.schema.get_field_index("count")
    pq.write_table(table.set_column(i, "count", pc.multiply(table.column("count"), factor)), path)
    assert per_slice(store) == {k: v * factor for k, v in TRUTH.items()}  # the forgery reaches every reader


def test_a_clean_store_verifies(store: Path, capsys) -> None:
    assert main(["store", "verify", "--store", str(store)]) == 0
    assert "every published file matches" in capsys.readouterr().out


def test_refresh_finds_a_forged_counts_file_names_it_and_republishes_the_night(store: Path, caplog) -> None:
    forge_counts(store)
    with caplog.at_level(logging.WARNING, logger="pepperq.store.track_store"):
        TrackStore(store).refresh_views()
    warned = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert any(f"night {DATE}" in m and COUNTS in m and "behind the store's back" in m for m in warned), warned
    assert per_slice(store) == TRUTH
    assert store_problems(store) == []


def test_store_verify_reports_then_repairs_a_forgery(store: Path, capsys) -> None:
    forge_counts(store)
    assert main(["store", "verify", "--store", str(store), "--check-only"]) == 1
    out = capsys.readouterr().out
    assert f"night {DATE}: {COUNTS}" in out and "nothing changed" in out
    assert per_slice(store) == {k: v * 100 for k, v in TRUTH.items()}  # --check-only changes nothing
    assert main(["store", "verify", "--store", str(store)]) == 1
    out = capsys.readouterr().out
    assert f"night {DATE}: {COUNTS}" in out and f"night {DATE}: republished from its slices" in out
    assert per_slice(store) == TRUTH
    assert main(["store", "verify", "--store", str(store)]) == 0
    assert store_problems(store) == []


def test_verify_finds_a_change_that_kept_the_size_and_the_mtime(store: Path, capsys) -> None:
    path = (store / COUNTS).resolve()
    st = path.stat()
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert path.stat().st_size == st.st_size and path.stat().st_mtime_ns == st.st_mtime_ns
    assert main(["store", "verify", "--store", str(store)]) == 1
    assert f"{COUNTS}: sha256" in capsys.readouterr().out
    assert per_slice(store) == TRUTH
    assert main(["store", "verify", "--store", str(store)]) == 0


def test_a_write_through_the_sandbox_gap_is_caught(store: Path, capsys) -> None:
    """DuckDB's sandbox lets an allowed (published) file be overwritten with USE_TMP_FILE false; only the
    statement check keeps ``pepperq sql`` from it. Bypassing that check, the manifest still catches the write."""
    con = TrackStore(store).connect(allow_files=False)
    try:
        con.execute(f"CREATE TABLE forged AS SELECT * EXCLUDE (date) REPLACE (count * 100 AS count) FROM counts "
                    f"WHERE date = '{DATE}'")
        con.execute(f"COPY forged TO '{store / COUNTS}' (FORMAT parquet, USE_TMP_FILE false)")
    finally:
        con.close()
    assert per_slice(store) == {k: v * 100 for k, v in TRUTH.items()}
    assert main(["store", "verify", "--store", str(store)]) == 1
    assert f"night {DATE}: {COUNTS}" in capsys.readouterr().out
    assert per_slice(store) == TRUTH


def test_a_night_folder_the_store_did_not_make_is_removed(store: Path, capsys) -> None:
    fake = store / "published" / "date=2026-12-02"
    fake.mkdir()
    for name in ("detections", "tracks", "counts", "runs", "attempts"):
        shutil.copy(store / f"published/date={DATE}/{name}.parquet", fake / f"{name}.parquet")
    assert per_slice(store, "2026-12-02") == TRUTH  # the views read it
    assert main(["store", "verify", "--store", str(store)]) == 1
    assert "published/date=2026-12-02: a real folder" in capsys.readouterr().out
    assert not fake.exists() and per_slice(store, "2026-12-02") == {}
    assert per_slice(store) == TRUTH


def test_rows_forged_into_the_empty_seed_night_are_found(store: Path, capsys) -> None:
    seed = store / "published" / "date=1970-01-01" / "counts.parquet"
    pq.write_table(pq.read_table(store / COUNTS), seed)
    assert sum(per_slice(store, "1970-01-01").values()) == sum(TRUTH.values())
    TrackStore(store).refresh_views()
    assert per_slice(store, "1970-01-01") == {}
    pq.write_table(pq.read_table(store / COUNTS), seed)
    assert main(["store", "verify", "--store", str(store)]) == 1
    assert "published/date=1970-01-01/counts.parquet" in capsys.readouterr().out
    assert per_slice(store, "1970-01-01") == {}


def test_a_removed_manifest_gets_the_night_republished(store: Path) -> None:
    (store / f"published/date={DATE}/manifest.json").unlink()
    forge_counts(store, factor=3)
    assert TrackStore(store).publish_all() == [DATE]
    assert per_slice(store) == TRUTH
    assert (store / f"published/date={DATE}/manifest.json").is_file()


def test_a_database_file_overwritten_with_text_is_made_again(store: Path, caplog, capsys) -> None:
    """What ``EXPLAIN ANALYZE COPY ... TO 'pepperq.duckdb'`` did before pepperq sql was sandboxed: every later
    nightly run failed at refresh-views. The file holds only views, so refresh and verify make it again."""
    import duckdb

    db = store / "pepperq.duckdb"
    db.write_text("x\nx\n")
    with caplog.at_level(logging.WARNING, logger="pepperq.store.track_store"):
        TrackStore(store).refresh_views()
    assert any("pepperq.duckdb" in r.getMessage() and "not a valid DuckDB database file" in r.getMessage()
               for r in caplog.records)
    assert len(list(store.glob("pepperq.duckdb.broken-*"))) == 1  # kept for a look, never read
    con = duckdb.connect(str(db), read_only=True)
    try:
        assert "counts" in {r[0] for r in con.execute("SELECT view_name FROM duckdb_views()").fetchall()}
    finally:
        con.close()
    db.write_text("x\nx\n")
    assert main(["store", "verify", "--store", str(store)]) == 1
    out = capsys.readouterr().out
    assert "database: pepperq.duckdb: not a valid DuckDB database file" in out and "made again" in out
    assert main(["store", "verify", "--store", str(store)]) == 0
    assert per_slice(store) == TRUTH
