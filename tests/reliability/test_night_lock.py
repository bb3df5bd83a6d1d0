"""The night lock: one nightly run per night; a killed holder leaves no lock; the holder cleans dead temp files."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from pepperq import pipeline
from pepperq.store import StoreError, TrackStore
from tests.reliability.night import DATE, temp_files


def test_a_second_run_of_the_night_is_refused_naming_the_holder(tmp_path: Path) -> None:
    with pipeline.night_lock(tmp_path / "store", DATE):
        with pytest.raises(StoreError, match=r"night 2026-12-01 is being processed by .*:\d+ since "):
            with pipeline.night_lock(tmp_path / "store", DATE):
                pass
        with pipeline.night_lock(tmp_path / "store", "2026-11-30"):  # another night is free
            pass
    with pipeline.night_lock(tmp_path / "store", DATE):  # released on exit
        pass


def test_a_second_run_may_wait_for_the_first(tmp_path: Path) -> None:
    store = tmp_path / "store"
    held, release = threading.Event(), threading.Event()

    def first() -> None:
        with pipeline.night_lock(store, DATE):
            held.set()
            release.wait(10)

    t = threading.Thread(target=first)
    t.start()
    held.wait(10)
    threading.Timer(0.5, release.set).start()
    t0 = time.monotonic()
    with pipeline.night_lock(store, DATE, wait_s=10):
        waited = time.monotonic() - t0
    t.join()
    assert 0.3 < waited < 10


def test_a_killed_holder_leaves_no_lock_and_its_temp_files_are_removed(tmp_path: Path) -> None:
    store = TrackStore(tmp_path / "store")
    store.init()
    dead = [store.row_dir(DATE, "r01") / ".tmp~s01~run-1", store.row_dir(DATE, "r01") / ".lnk~s01~run-1",
            store.root / "attempts" / f"date={DATE}" / "row=r01" / "sub_region=s01" / ".run-1.parquet.ab12.tmp",
            store.root / "published" / f".night~{DATE}~run-1.tmp"]
    other_night = store.row_dir("2026-11-30", "r01") / ".tmp~s01~run-2"
    for p in dead + [other_night]:
        p.parent.mkdir(parents=True, exist_ok=True)
        p.mkdir() if "night~" in p.name or ".tmp~" in p.name else p.write_text("x")
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sys, time; sys.path.insert(0, {repo!r}); from pepperq import pipeline\n"
        "with pipeline.night_lock({store!r}, {date!r}):\n    print('held', flush=True); time.sleep(60)"
    ).format(repo=str(Path(__file__).resolve().parents[2]), store=str(store.root), date=DATE)],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(StoreError, match="is being processed"):
            with pipeline.night_lock(store.root, DATE):
                pass
        holder.send_signal(signal.SIGKILL)
        holder.wait(10)
    finally:
        if holder.poll() is None:
            holder.kill()
            holder.wait()
    with pipeline.night_lock(store.root, DATE):
        left = temp_files(store.root)
    assert left == [str(other_night.relative_to(store.root))]  # only another night's, which is not ours to judge
    assert os.path.isfile(store.root / "locks" / f"date={DATE}.lock")
