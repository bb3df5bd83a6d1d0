"""The track store: atomic, idempotent slice writes; views; read-only queries."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import pyarrow as pa
import pytest

from pepperq.store import SCHEMA_VERSION, StoreError, TrackStore, new_run_id
from pepperq.store.schema import COUNTS, DETECTIONS, RUNS, TRACKS

QUALS = ["green", "mixed", "red"]


def slice_tables(run_id: str, n_tracks: int, n_dets: int = 4) -> dict[str, pa.Table]:
    """Tables for one slice with ``n_tracks`` tracks (all red) and ``n_dets`` detections."""
    dets = pa.table({
        "run_id": [run_id] * n_dets, "frame": list(range(n_dets)), "det_index": [0] * n_dets,
        "track_id": [1] * n_dets, "x1": [1.0] * n_dets, "y1": [1.0] * n_dets, "x2": [5.0] * n_dets,
        "y2": [5.0] * n_dets, "score": [0.9] * n_dets, "quality": [2] * n_dets,
        "quality_probs": [[0.0, 0.0, 1.0]] * n_dets,
    }).cast(DETECTIONS)
    tracks = {n: [None] * n_tracks for n in TRACKS.names}
    tracks.update(run_id=[run_id] * n_tracks, track_id=list(range(1, n_tracks + 1)), first_frame=[0] * n_tracks,
                  last_frame=[3] * n_tracks, num_frames=[4] * n_tracks, num_detections=[4] * n_tracks,
                  counted=[True] * n_tracks, quality=[2] * n_tracks, quality_name=["red"] * n_tracks,
                  quality_votes=[[0, 0, 4]] * n_tracks)
    counts = pa.table({"run_id": [run_id] * 3, "quality": [0, 1, 2], "quality_name": QUALS,
                       "count": [0, 0, n_tracks]}).cast(COUNTS)
    run = {n: [None] for n in RUNS.names}
    run.update(run_id=[run_id], status=["ok"], model_name=["fake"], model_version=["0"], frames_read=[n_dets], num_detections=[n_dets],
               num_tracks=[n_tracks], schema_version=[SCHEMA_VERSION])
    return {"detections": dets, "tracks": pa.table(tracks, schema=TRACKS), "counts": counts,
            "run": pa.table(run, schema=RUNS)}


def write(store: TrackStore, date: str, row: str, sr: str, n_tracks: int) -> str:
    run_id = new_run_id()
    store.write_sub_region(date, row, sr, **slice_tables(run_id, n_tracks))
    return run_id


@pytest.fixture
def store(tmp_path: Path) -> TrackStore:
    return TrackStore(tmp_path / "store")


def test_views_bind_on_an_empty_store(store: TrackStore) -> None:
    views = store.refresh_views()
    assert {"detections", "tracks", "counts", "runs", "attempts", "quality_by_row_day", "row_day_summary",
            "night_runs", "failures"} <= set(views)
    for v in ("detections", "tracks", "counts", "row_day_summary", "night_runs"):
        assert store.query(f"SELECT count(*) AS n FROM {v}").column("n").to_pylist() == [0]


def test_write_then_query_counts_per_row(store: TrackStore) -> None:
    write(store, "2026-12-01", "r01", "s01", 3)
    write(store, "2026-12-01", "r01", "s02", 2)
    write(store, "2026-12-01", "r02", "s01", 5)
    store.refresh_views()
    rows = store.query("SELECT row, sum(count)::INT AS n FROM counts WHERE date = ?::DATE GROUP BY row "
                       "ORDER BY row", ["2026-12-01"]).to_pylist()
    assert rows == [{"row": "r01", "n": 5}, {"row": "r02", "n": 5}]
    summary = store.query("SELECT row, sub_regions, fruit, detections FROM row_day_summary ORDER BY row").to_pylist()
    assert summary == [{"row": "r01", "sub_regions": 2, "fruit": 5, "detections": 8},
                       {"row": "r02", "sub_regions": 1, "fruit": 5, "detections": 4}]
    share = store.query("SELECT share FROM quality_by_row_day WHERE row = 'r01' AND quality_name = 'red'")
    assert share.column("share").to_pylist() == [1.0]


def test_rewrite_replaces_and_never_duplicates(store: TrackStore) -> None:
    write(store, "2026-12-01", "r01", "s01", 3)
    last = None
    for n in (4, 4, 2):
        last = write(store, "2026-12-01", "r01", "s01", n)
    store.refresh_views()
    got = store.query("SELECT count(*) AS n, count(DISTINCT run_id) AS runs, min(run_id) AS id FROM tracks").to_pylist()
    assert got == [{"n": 2, "runs": 1, "id": last}]
    assert store.query("SELECT count(*) AS n FROM runs").column("n").to_pylist() == [1]
    assert store.query("SELECT count(*) AS n FROM attempts").column("n").to_pylist() == [4]
    # Only the committed generation and the one before it are kept on disk.
    gens = sorted(p.name for p in store.row_dir("2026-12-01", "r01").glob(".gen~s01~*"))
    assert len(gens) == 2 and gens[-1].endswith(last)


def test_a_failed_write_leaves_the_previous_slice(store: TrackStore) -> None:
    first = write(store, "2026-12-01", "r01", "s01", 3)
    with pytest.raises(RuntimeError, match="boom"):
        with store.open_slice("2026-12-01", "r01", "s01", new_run_id()) as w:
            w.write_detections(slice_tables("x", 9)["detections"])
            raise RuntimeError("boom")
    with pytest.raises(ValueError, match=r"table\(s\) \['tracks', 'counts', 'runs'\] not written"):
        with store.open_slice("2026-12-01", "r01", "s01", new_run_id()) as w:
            w.write_detections(slice_tables("x", 9)["detections"])
    store.refresh_views()
    assert store.query("SELECT DISTINCT run_id FROM tracks").column("run_id").to_pylist() == [first]
    assert not list(store.row_dir("2026-12-01", "r01").glob(".tmp~*"))


def test_missing_columns_are_named(store: TrackStore) -> None:
    t = slice_tables("a", 1)
    t["tracks"] = t["tracks"].drop_columns(["quality_name"])
    with pytest.raises(ValueError, match=r"tracks: missing column\(s\) \['quality_name'\]"):
        store.write_sub_region("2026-12-01", "r01", "s01", **t)


@pytest.mark.parametrize("row", ["../etc", "a/b", "r 1", "", "_schema"], ids=["dotdot", "slash", "space", "empty",
                                                                           "seed"])
def test_unsafe_names_are_refused(store: TrackStore, row: str) -> None:
    with pytest.raises(ValueError, match="not allowed"):
        write(store, "2026-12-01", row, "s01", 1)


def test_other_schema_version_is_refused(store: TrackStore) -> None:
    store.init()
    (store.root / "store.json").write_text(json.dumps({"schema_version": SCHEMA_VERSION + 1}))
    with pytest.raises(StoreError, match="schema_version"):
        TrackStore(store.root)


def test_delete_sub_region(store: TrackStore) -> None:
    write(store, "2026-12-01", "r01", "s01", 3)
    write(store, "2026-12-01", "r01", "s02", 1)
    assert store.delete_sub_region("2026-12-01", "r01", "s01")
    assert [str(k) for k in store.slices()] == ["2026-12-01/r01/s02"]
    assert not store.delete_sub_region("2026-12-01", "r01", "s01")


@pytest.mark.parametrize(
    "sql",
    ["CREATE TABLE x (a INT)", "COPY (SELECT 1) TO 'x.csv'", "INSERT INTO counts VALUES (1)", "SELECT 1; SELECT 2",
     "SET threads = 1", "ATTACH 'other.duckdb'"],
    ids=["create", "copy", "insert", "two-statements", "set", "attach"],
)
def test_query_refuses_anything_but_reads(store: TrackStore, sql: str) -> None:
    store.refresh_views()
    with pytest.raises(StoreError):
        store.query(sql)
    assert not (Path.cwd() / "x.csv").exists()


def test_query_works_without_the_database_file(store: TrackStore) -> None:
    write(store, "2026-12-01", "r01", "s01", 3)
    assert not store.db_path.exists()
    assert store.query("SELECT sum(count)::INT AS n FROM counts").column("n").to_pylist() == [3]
    assert not store.db_path.exists()


def test_view_sql_runs_from_any_duckdb_client_in_the_store_folder(store: TrackStore) -> None:
    write(store, "2026-12-01", "r01", "s01", 3)
    store.refresh_views()
    script = textwrap.dedent("""
        import duckdb, pathlib
        con = duckdb.connect()
        for f in sorted(pathlib.Path("sql").glob("0*.sql")):
            con.execute(f.read_text())
        print(con.execute("SELECT sum(count) FROM counts").fetchone()[0])
        ro = duckdb.connect("pepperq.duckdb", read_only=True)
        print(ro.execute("SELECT count(*) FROM tracks").fetchone()[0])
    """)
    out = subprocess.run([sys.executable, "-c", script], cwd=store.root, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["3", "3"]


def test_readers_never_see_a_mix_during_rewrites(store: TrackStore) -> None:
    write(store, "2026-12-01", "r01", "s01", 3)
    store.refresh_views()
    seen: list[tuple] = []
    stop = threading.Event()

    def reader() -> None:
        while not stop.is_set():
            r = store.query("SELECT count(*) AS n, count(DISTINCT run_id) AS k FROM tracks").to_pylist()[0]
            seen.append((r["n"], r["k"]))

    t = threading.Thread(target=reader)
    t.start()
    try:
        for i in range(12):
            write(store, "2026-12-01", "r01", "s01", 3 if i % 2 else 7)
    finally:
        stop.set()
        t.join()
    assert seen and set(seen) <= {(3, 1), (7, 1)}


KILL_SCRIPT = """
import os, signal, sys
sys.path.insert(0, {repo!r})
from tests.store.test_track_store import slice_tables
from pepperq.store import TrackStore
store = TrackStore({root!r})
stage = {stage!r}
t = slice_tables("killed-run", 50)
with store.open_slice("2026-12-01", "r01", "s01", "killed-run") as w:
    w.write_detections(t["detections"])
    if stage == "detections":
        os.kill(os.getpid(), signal.SIGKILL)
    w.write_table("tracks", t["tracks"]); w.write_table("counts", t["counts"])
    if stage == "before-runs":
        os.kill(os.getpid(), signal.SIGKILL)
    w.write_table("runs", t["run"])
    import pepperq.store.track_store as ts
    real = ts.os.replace
    def replace(src, dst):
        real(src, dst)
        if stage == "after-gen-rename" and str(dst).rsplit("/", 1)[-1].startswith(".gen"):
            os.kill(os.getpid(), signal.SIGKILL)
    ts.os.replace = replace
"""


@pytest.mark.parametrize("stage", ["detections", "before-runs", "after-gen-rename"])
def test_kill_during_a_write_keeps_the_old_data_and_a_rerun_completes(store: TrackStore, stage: str) -> None:
    first = write(store, "2026-12-01", "r01", "s01", 3)
    repo = str(Path(__file__).resolve().parents[2])
    script = KILL_SCRIPT.format(repo=repo, root=str(store.root), stage=stage)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    store.refresh_views()
    assert store.query("SELECT DISTINCT run_id FROM tracks").column("run_id").to_pylist() == [first]
    assert store.query("SELECT sum(count)::INT AS n FROM counts").column("n").to_pylist() == [3]
    second = write(store, "2026-12-01", "r01", "s01", 5)
    assert store.query("SELECT DISTINCT run_id FROM tracks").column("run_id").to_pylist() == [second]
    assert store.query("SELECT count(*) AS n FROM tracks").column("n").to_pylist() == [5]


def test_published_nights_follow_the_slices(store: TrackStore) -> None:
    write(store, "2026-12-01", "r01", "s01", 3)
    write(store, "2026-12-02", "r01", "s01", 2)
    assert not store.publish_night("2026-12-01")  # unchanged: nothing to rebuild
    # The published copy is derived: delete it and a refresh rebuilds it.
    import shutil

    shutil.rmtree(store.root / "published")
    store.refresh_views()
    got = store.query("SELECT date::VARCHAR AS d, sum(count)::INT AS n FROM counts GROUP BY d ORDER BY d").to_pylist()
    assert got == [{"d": "2026-12-01", "n": 3}, {"d": "2026-12-02", "n": 2}]
    # Deleting a night's last slice keeps its attempt history but no counts.
    store.delete_sub_region("2026-12-02", "r01", "s01")
    assert store.query("SELECT count(*) AS n FROM counts WHERE date = '2026-12-02'").column("n").to_pylist() == [0]
    assert store.query("SELECT count(*) AS n FROM attempts WHERE date = '2026-12-02'").column("n").to_pylist() == [1]


def test_a_stale_concurrent_publish_is_repaired(store: TrackStore) -> None:
    write(store, "2026-12-01", "r01", "s01", 3)
    stale = store._night_sources("2026-12-01")
    write(store, "2026-12-01", "r01", "s02", 4)
    # A publisher that listed the night before s02 landed swaps in last (a race between two tasks).
    store._build_night("2026-12-01", stale, store.published_dir("2026-12-01"))
    assert store.query("SELECT sum(count)::INT AS n FROM counts").column("n").to_pylist() == [3]
    assert store.publish_night("2026-12-01")  # its sources differ from the slices: rebuilt
    assert store.query("SELECT sum(count)::INT AS n FROM counts").column("n").to_pylist() == [7]


def test_a_snapshot_of_a_window_pins_only_its_nights(store: TrackStore) -> None:
    for day, n in (("2026-12-01", 1), ("2026-12-02", 2), ("2026-12-03", 4)):
        write(store, day, "r01", "s01", n)
    store.refresh_views()
    per_night = "SELECT date::VARCHAR AS d, sum(count)::INT AS n FROM counts GROUP BY d ORDER BY d"
    con = store.connect(snapshot=True, nights=("2026-12-02", "2026-12-03"))
    try:
        assert con.execute(per_night).fetchall() == [("2026-12-02", 2), ("2026-12-03", 4)]
        assert con.execute("SELECT count(*) FROM row_day_summary").fetchone() == (2,)  # the summaries follow
    finally:
        con.close()
    empty = store.connect(snapshot=True, nights=("2027-01-01", "2027-01-31"))
    try:  # no night in the window: the seed night keeps the views bound, with no rows
        assert empty.execute(per_night).fetchall() == []
    finally:
        empty.close()
    whole = store.connect(snapshot=True)
    try:
        assert [n for _, n in whole.execute(per_night).fetchall()] == [1, 2, 4]
    finally:
        whole.close()
