"""Faults: kill -9 at many points of a night, disk full / permission errors, readers during writes, two flows at once.

The kills run the night in a subprocess (tests/reliability/killer.py arms a SIGKILL at a chosen
point by monkeypatching in that process only), then the test re-runs the night and compares the
store with an uninterrupted run's: every sub-region exactly once, the same counts and table sizes,
no temp files, the earlier night untouched. Disk-full and permission errors are injected by
monkeypatching the writers to raise ``OSError(ENOSPC)`` / ``PermissionError`` mid-write (the tests run
as root, so a read-only chmod would not stop them).
"""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from pepperq.store import TrackStore
from tests.reliability.night import (DATE, clone, per_slice, run_night, store_problems, table_sizes, temp_files,
                                     tiny_night)

REPO = Path(__file__).resolve().parents[2]
KILLER = Path(__file__).with_name("killer.py")
EARLIER = "2026-11-30"
EARLIER_NIGHT = {"r01": {"s01": ["green", "red"]}}
TRUTH = {("r01", "s01"): 3, ("r01", "s02"): 2, ("r02", "s01"): 4}


@pytest.fixture(scope="module")
def captures(tmp_path_factory) -> Path:
    """Two nights of captures (read-only for the tests): the tiny night and a smaller one before it."""
    root = tmp_path_factory.mktemp("captures")
    tiny_night(root)
    tiny_night(root, EARLIER, EARLIER_NIGHT)
    return root


@pytest.fixture(scope="module")
def stores(captures: Path, tmp_path_factory) -> dict[str, Path]:
    """Prepared stores to copy: ``earlier`` (only the night before) and ``both`` (both nights run)."""
    root = tmp_path_factory.mktemp("stores")
    run_night(captures, EARLIER, root / "earlier")
    clone(root / "earlier", root / "both")
    run_night(captures, DATE, root / "both")
    assert store_problems(root / "both") == []
    return {"earlier": root / "earlier", "both": root / "both"}


@pytest.fixture(scope="module")
def uninterrupted(stores: dict[str, Path]) -> dict:
    """What an uninterrupted run of both nights gives: per-slice counts and table sizes."""
    store = stores["both"]
    return {"slices": per_slice(store), "earlier": per_slice(store, EARLIER), "sizes": table_sizes(store)}


def killed_run(captures: Path, store: Path, point: str, after: int, mode: str = "library",
               timeout: float = 240, extra: list[str] | None = None) -> subprocess.CompletedProcess:
    """Run the night in a child process that SIGKILLs itself at ``point``; then kill its process group.

    Output goes to files, not pipes: a grandchild that outlives the kill (Prefect's ephemeral API server)
    would keep a pipe open. The group is the child's own session, so only what it started is killed.
    """
    env = dict(os.environ, PYTHONPATH=str(REPO))
    logs = Path(tempfile.mkdtemp(prefix="killer-"))
    with open(logs / "out", "w") as out, open(logs / "err", "w") as err:
        proc = subprocess.Popen([sys.executable, str(KILLER), "--point", point, "--after", str(after), "--mode", mode,
                                 "--captures", str(captures), "--store", str(store), "--date", DATE, *(extra or [])],
                                cwd=REPO, env=env, stdout=out, stderr=err, start_new_session=True)
        try:
            proc.wait(timeout=timeout)
        finally:
            _kill_group(proc)
    return subprocess.CompletedProcess(proc.args, proc.returncode, (logs / "out").read_text(),
                                       (logs / "err").read_text())


def _kill_group(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait()


def readable_and_unmixed(store: Path) -> list[str]:
    """After a kill, before any repair: what the views show must still be whole slices of single runs.

    (Temp files, a WAL and slices committed but not yet published are expected until the re-run.)
    """
    return [p for p in store_problems(store) if " in runs " in p or " mixes runs " in p or ", runs says " in p]


#: (point, after): the after-th time the night reaches the point. 5 detector batches per sub-region
#: (40 frames / 8), so detect 7 is in r01/s02; the 2nd slice write / commit / attempt is r01/s02's.
KILL_POINTS = [
    pytest.param("detect", 7, id="during-detection"),
    pytest.param("parquet-detections", 2, id="mid-detections-parquet"),
    pytest.param("parquet-tracks", 2, id="torn-tracks-parquet"),
    pytest.param("commit-gen", 2, id="after-generation-rename"),
    pytest.param("commit-link", 2, id="before-slice-symlink-swap"),
    pytest.param("attempt", 2, id="mid-attempt-record"),
    pytest.param("publish", 1, id="mid-night-publish"),
    pytest.param("publish-link", 1, id="before-night-symlink-swap"),
    pytest.param("views", 3, id="mid-view-refresh"),
    pytest.param("checkpoint", 1, id="before-view-checkpoint"),
]


@pytest.mark.parametrize("point, after", KILL_POINTS)
def test_kill_9_during_a_rerun_loses_nothing_and_a_rerun_repairs_everything(
        captures: Path, stores: dict, uninterrupted: dict, tmp_path: Path, point: str, after: int) -> None:
    store = clone(stores["both"], tmp_path / "store")
    proc = killed_run(captures, store, point, after)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    # Killed mid re-run: readers still see the complete earlier result of every sub-region.
    assert readable_and_unmixed(store) == []
    assert per_slice(store) == uninterrupted["slices"] and per_slice(store, EARLIER) == uninterrupted["earlier"]
    out = run_night(captures, DATE, store)
    assert out["failures"] == []
    assert per_slice(store) == uninterrupted["slices"] and per_slice(store, EARLIER) == uninterrupted["earlier"]
    assert table_sizes(store) == uninterrupted["sizes"]
    assert store_problems(store) == []


@pytest.mark.parametrize("point, after", [
    pytest.param("detect", 7, id="during-detection"),
    pytest.param("commit-link", 2, id="before-slice-symlink-swap"),
    pytest.param("views", 3, id="mid-view-refresh"),
])
def test_kill_9_of_a_first_run_then_a_rerun_gives_the_uninterrupted_store(
        captures: Path, stores: dict, uninterrupted: dict, tmp_path: Path, point: str, after: int) -> None:
    store = clone(stores["earlier"], tmp_path / "store")
    proc = killed_run(captures, store, point, after)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    assert readable_and_unmixed(store) == []
    shown = per_slice(store)
    assert all(TRUTH[k] == v for k, v in shown.items())  # what is shown is complete, right slices
    assert run_night(captures, DATE, store)["failures"] == []
    assert per_slice(store) == uninterrupted["slices"] and table_sizes(store) == uninterrupted["sizes"]
    assert store_problems(store) == []


@pytest.mark.slow
@pytest.mark.parametrize("point, after", [
    pytest.param("detect", 7, id="during-detection"),
    pytest.param("parquet-tracks", 2, id="torn-tracks-parquet"),
    pytest.param("views", 3, id="mid-view-refresh"),
])
def test_kill_9_of_the_prefect_flow_then_rerun(captures: Path, stores: dict, uninterrupted: dict, tmp_path: Path,
                                               point: str, after: int) -> None:
    """The real flow process (Prefect, ephemeral server, one sub-region at a time) killed; the re-run is the
    library night (the same steps and lock; one Prefect start per test is enough)."""
    store = clone(stores["both"], tmp_path / "store")
    proc = killed_run(captures, store, point, after, mode="flow")
    assert proc.returncode == -signal.SIGKILL, proc.stdout[-2000:] + proc.stderr[-3000:]
    assert readable_and_unmixed(store) == []
    assert per_slice(store) == uninterrupted["slices"] and per_slice(store, EARLIER) == uninterrupted["earlier"]
    assert run_night(captures, DATE, store)["failures"] == []
    assert per_slice(store) == uninterrupted["slices"] and table_sizes(store) == uninterrupted["sizes"]
    assert store_problems(store) == []


# ------------------------------------------------------------------------------------------ disk full, permissions
def enospc(path) -> OSError:
    return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))


def _fail_writes_of(monkeypatch, marker: str, table: str, exc=enospc) -> None:
    """Make Parquet writes of ``table`` whose path contains ``marker`` write half a file, then raise."""
    import pepperq.store.track_store as ts

    real_write, real_writer = pq.write_table, pq.ParquetWriter

    def write_table(t, where, *a, **kw):
        if marker in str(where) and Path(str(where)).name.startswith(table):
            Path(str(where)).write_bytes(b"PAR1" + b"\0" * 100)
            raise exc(where)
        return real_write(t, where, *a, **kw)

    class ParquetWriter(real_writer):
        def write_table(self, t, *a, **kw):
            if marker in str(self.where) and table == "detections":
                raise exc(self.where)
            return super().write_table(t, *a, **kw)

    monkeypatch.setattr(ts.pq, "write_table", write_table)
    monkeypatch.setattr(ts.pq, "ParquetWriter", ParquetWriter)


@pytest.fixture
def done_night(stores: dict, tmp_path: Path) -> Path:
    """A store holding both nights, run cleanly (a copy)."""
    return clone(stores["both"], tmp_path / "store")


def _failed_alone_cleanly(store: Path, out: dict, words: list[str]) -> None:
    assert [(f["row"], f["sub_region"]) for f in out["failures"]] == [("r01", "s02")], out["failures"]
    for w in words:
        assert w in out["failures"][0]["error"], out["failures"][0]["error"]
    s = TrackStore(store)
    fails = s.query("SELECT row, sub_region, error FROM failures WHERE date = ?::DATE", [DATE]).to_pylist()
    assert [(f["row"], f["sub_region"]) for f in fails] == [("r01", "s02")] and words[0] in fails[0]["error"]
    assert per_slice(store) == TRUTH  # the failed sub-region keeps its earlier data
    runs = {(r["row"], r["sub_region"]): r["night_run_id"] for r in s.query(
        "SELECT row, sub_region, night_run_id FROM runs WHERE date = ?::DATE", [DATE]).to_pylist()}
    assert runs[("r01", "s01")] == runs[("r02", "s01")] == out["night_run_id"] != runs[("r01", "s02")]
    assert store_problems(store) == []


@pytest.mark.parametrize("table", ["detections", "tracks", "runs"])
def test_disk_full_while_writing_a_slice_fails_that_sub_region_cleanly(done_night: Path, captures: Path,
                                                                       monkeypatch, table: str) -> None:
    _fail_writes_of(monkeypatch, "~s02~", table)
    out = run_night(captures, DATE, done_night)
    _failed_alone_cleanly(done_night, out, ["No space left on device", f"{table}.parquet"])


def test_disk_full_while_finishing_the_detections_file_fails_cleanly(done_night: Path, captures: Path,
                                                                     monkeypatch) -> None:
    import pepperq.store.track_store as ts

    class ParquetWriter(pq.ParquetWriter):
        def close(self):
            super().close()
            if "~s02~" in str(self.where):
                raise enospc(self.where)  # the footer did not fit

    monkeypatch.setattr(ts.pq, "ParquetWriter", ParquetWriter)
    out = run_night(captures, DATE, done_night)
    _failed_alone_cleanly(done_night, out, ["No space left on device", "detections.parquet"])


def test_permission_denied_creating_a_slice_fails_that_sub_region_cleanly(done_night: Path, captures: Path,
                                                                          monkeypatch) -> None:
    real_mkdir = Path.mkdir

    def mkdir(self, *a, **kw):
        if "~s02~" in self.name and self.parent.name == "row=r01":
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(self))
        return real_mkdir(self, *a, **kw)

    monkeypatch.setattr(Path, "mkdir", mkdir)
    out = run_night(captures, DATE, done_night)
    _failed_alone_cleanly(done_night, out, ["Permission denied", "row=r01"])


def test_disk_full_while_recording_the_attempt_fails_cleanly(done_night: Path, captures: Path, monkeypatch) -> None:
    import pepperq.store.track_store as ts

    real_write = pq.write_table
    marker = os.sep + "sub_region=s02" + os.sep

    def write_table(t, where, *a, **kw):
        if "attempts" in str(where) and marker in str(where):
            Path(str(where)).write_bytes(b"PAR1")
            raise enospc(where)
        return real_write(t, where, *a, **kw)

    monkeypatch.setattr(ts.pq, "write_table", write_table)
    out = run_night(captures, DATE, done_night)
    assert [(f["row"], f["sub_region"]) for f in out["failures"]] == [("r01", "s02")]
    assert "No space left on device" in out["failures"][0]["error"]
    s = TrackStore(done_night)
    runs = {(r["row"], r["sub_region"]): r["night_run_id"] for r in s.query(
        "SELECT row, sub_region, night_run_id FROM runs WHERE date = ?::DATE", [DATE]).to_pylist()}
    assert runs[("r01", "s02")] != out["night_run_id"], "a sub-region reported failed must not replace its data"
    assert temp_files(done_night) == []


def test_disk_full_while_publishing_keeps_the_old_night_for_readers(done_night: Path, captures: Path,
                                                                   monkeypatch) -> None:
    import pepperq.store.track_store as ts

    before = table_sizes(done_night)
    real_write = pq.write_table

    def write_table(t, where, *a, **kw):
        if ".night~" in str(where) and Path(str(where)).name == "tracks.parquet":
            raise enospc(where)
        return real_write(t, where, *a, **kw)

    monkeypatch.setattr(ts.pq, "write_table", write_table)
    with pytest.raises(OSError, match="No space left on device"):
        run_night(captures, DATE, done_night)
    assert table_sizes(done_night) == before and per_slice(done_night) == TRUTH
    assert not [p for p in temp_files(done_night) if ".night~" in p]
    monkeypatch.undo()
    assert run_night(captures, DATE, done_night)["failures"] == []
    assert store_problems(done_night) == []


# ------------------------------------------------------------------------------------------ readers during writes
OTHER_NIGHT = {"r01": {"s01": ["red"], "s02": ["green", "green", "mixed"]}, "r02": {"s01": ["red", "red"]}}

READER = r"""
import contextlib, io, json, sys, time
sys.path.insert(0, {repo!r})
from pepperq.cli import main
sql = ("SELECT sum(c.count)::INT AS fruit, count(DISTINCT r.night_run_id)::INT AS nights, "
       "count(DISTINCT r.sub_region || r.row)::INT AS slices "
       "FROM counts c JOIN runs r USING (date, row, sub_region) WHERE c.date = ?::DATE")
seen, errors, deadline = [], [], time.monotonic() + {seconds}
while time.monotonic() < deadline:
    buf, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(err):
        rc = main(["sql", sql, "--store", {store!r}, "--format", "json", "--param", {date!r}])
    if rc == 0:
        row = json.loads(buf.getvalue())[0]
        seen.append([row["fruit"], row["nights"], row["slices"]])
    else:
        errors.append(err.getvalue().strip())
print(json.dumps({{"seen": seen, "errors": errors}}))
"""


def test_a_sql_reader_sees_the_old_or_the_new_night_never_a_mix(tmp_path: Path) -> None:
    caps_a, caps_b, store = tmp_path / "a", tmp_path / "b", tmp_path / "store"
    tiny_night(caps_a)
    tiny_night(caps_b, night=OTHER_NIGHT)
    run_night(caps_a, DATE, store)
    reader = subprocess.Popen([sys.executable, "-c", READER.format(repo=str(REPO), seconds=5, store=str(store),
                                                                   date=DATE)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    writes = 0
    deadline = time.monotonic() + 4
    while time.monotonic() < deadline:
        run_night(caps_b if writes % 2 == 0 else caps_a, DATE, store)
        writes += 1
    out, err = reader.communicate(timeout=60)
    assert reader.returncode == 0, err[-2000:]
    result = json.loads(out.strip().splitlines()[-1])
    seen = {tuple(s) for s in result["seen"]}
    assert writes >= 2 and len(result["seen"]) >= 5, (writes, len(result["seen"]))
    assert seen <= {(9, 1, 3), (6, 1, 3)}, seen  # night A: 9 fruit, night B: 6; one night run, 3 sub-regions
    assert result["errors"] == []


def test_a_report_reads_one_night_even_when_it_is_republished_between_its_queries(tmp_path: Path) -> None:
    """A report runs several queries; a night re-published between them must not mix two runs in one report."""
    import datetime as dt

    from pepperq.report.queries import load_night_data

    caps_a, caps_b, store_root = tmp_path / "a", tmp_path / "b", tmp_path / "store"
    tiny_night(caps_a)
    tiny_night(caps_b, night=OTHER_NIGHT)
    run_night(caps_a, DATE, store_root)
    store = TrackStore(store_root)
    finished = "SELECT row, sub_region, finished_at FROM runs"
    before = {(r["row"], r["sub_region"]): r["finished_at"] for r in store.query(finished).to_pylist()}
    raced = []

    class Racing:
        """The store, but another run re-writes the night between the report's first and second query."""

        def connect(self, **kwargs):
            con = store.connect(**kwargs)

            class Con:
                def execute(self, sql, *a, **kw):
                    if "FROM report_counts(" in sql and not raced:
                        # Between the report's first and second query, another process re-writes the night
                        # (this one holds a read-only connection, so that run publishes without the views).
                        raced.append(killed_run(caps_b, store_root, "none", 1, timeout=120))
                    return con.execute(sql, *a, **kw)

                def __getattr__(self, name):
                    return getattr(con, name)

            return Con()

    data = load_night_data(Racing(), dt.date.fromisoformat(DATE))
    after = {(r["row"], r["sub_region"]): r["finished_at"] for r in store.query(finished).to_pylist()}
    assert raced and raced[0].returncode == 0, raced[0].stderr[-2000:]
    assert before != after
    shown = {(s.row, s.sub_region): (s.processed_at, sum(s.counts or ())) for s in data.sub_regions}
    old = {k: (before[k], n) for k, n in TRUTH.items()}
    new = {k: (after[k], n) for k, n in {("r01", "s01"): 1, ("r01", "s02"): 3, ("r02", "s01"): 2}.items()}
    assert shown in (old, new), shown


# ------------------------------------------------------------------------------------------ two flows at once
@pytest.mark.slow
def test_two_flows_for_the_same_night_never_mix(captures: Path, tmp_path: Path) -> None:
    store = tmp_path / "store"
    ready, go = tmp_path / "ready", tmp_path / "go"
    results: dict[str, subprocess.CompletedProcess] = {}

    def first() -> None:
        results["first"] = killed_run(captures, store, "pause", 1, mode="flow", timeout=300,
                                      extra=["--ready", str(ready), "--go", str(go)])

    t = threading.Thread(target=first)
    t.start()
    try:
        deadline = time.monotonic() + 180
        while not ready.exists() and time.monotonic() < deadline and t.is_alive():
            time.sleep(0.1)
        assert ready.exists(), "the first flow never finished its first sub-region"
        # The second flow starts while the first holds the night. Refusing at once is allowed; so is
        # waiting for the first (then it is still running when we let the first go on after 60 s).
        second: dict[str, subprocess.CompletedProcess] = {}
        t2 = threading.Thread(target=lambda: second.update(r=killed_run(captures, store, "none", 1, mode="flow",
                                                                          timeout=300)))
        t2.start()
        t2.join(timeout=60)
    finally:
        go.touch()
        t.join()
    t2.join()
    one, two = results["first"], second["r"]
    assert one.returncode == 0, one.stdout[-2000:] + one.stderr[-3000:]
    s = TrackStore(store)
    nights = s.query("SELECT list(DISTINCT night_run_id) AS ids FROM runs").column("ids").to_pylist()[0]
    assert len(nights) == 1, f"published sub-regions come from {len(nights)} flow runs: {nights}"
    if two.returncode != 0:
        assert "is being processed" in two.stdout + two.stderr, two.stderr[-3000:]
    assert per_slice(store) == TRUTH and store_problems(store) == []


def test_a_snapshot_connection_reads_one_night_across_queries(tmp_path: Path) -> None:
    """``TrackStore.connect(snapshot=True)`` (for readers that run several queries): a night re-published
    between two queries is not seen by the second; a new connection sees it."""
    caps_a, caps_b, store_root = tmp_path / "a", tmp_path / "b", tmp_path / "store"
    tiny_night(caps_a)
    tiny_night(caps_b, night=OTHER_NIGHT)
    run_night(caps_a, DATE, store_root)
    store = TrackStore(store_root)
    total = "SELECT sum(fruit)::INT FROM row_day_summary WHERE date = ?::DATE"  # a summary view over the pins
    con = store.connect(snapshot=True)
    try:
        assert con.execute(total, [DATE]).fetchone()[0] == 9
        rerun = killed_run(caps_b, store_root, "none", 1, timeout=120)  # another process re-writes the night
        assert rerun.returncode == 0, rerun.stderr[-2000:]
        assert con.execute(total, [DATE]).fetchone()[0] == 9
        assert con.execute("SELECT count(DISTINCT run_id)::INT FROM counts").fetchone()[0] == 3
    finally:
        con.close()
    assert store.query(total, [DATE]).column(0).to_pylist() == [6]
