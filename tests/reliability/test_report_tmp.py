"""A report writer killed mid-write leaves a hidden ``reports/.<date>.tmp-*`` folder: the next write of the
reports removes it, never the folder of a writer still alive (issue 14).

A report writer holds an ``flock`` on ``reports/.lock`` from its temp folder's creation to the swap (see
:mod:`pepperq.report.build`): under it every temp folder of its night is a dead writer's; another night's
is removed only when older than an hour.
"""

from __future__ import annotations

import datetime as dt
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pepperq.report import build_night_reports
from pepperq.store import TrackStore

from tests.report.sim_store import START, SimFarm, write_night

REPO = Path(__file__).resolve().parents[2]
DAY = START.isoformat()
HOURS_AGO = time.time() - 2 * 3600
NOW = dt.datetime(2026, 12, 2, 7, 0, tzinfo=dt.timezone.utc)

#: Run in a child: write the night's reports, dying by SIGKILL at a chosen point.
KILLED_WRITER = """
import os, signal, sys
sys.path.insert(0, sys.argv[4])
import pepperq.report.build as build
from pepperq.store import TrackStore

def die(*args, **kwargs):
    os.kill(os.getpid(), signal.SIGKILL)

real_replace = os.replace
def replace(src, dst):
    real_replace(src, dst)
    if ".old-" in os.path.basename(dst):
        die()  # the earlier report moved aside, the new one not yet in place

if sys.argv[3] == "pdf":
    build.html_to_pdf = die  # every page and table written into the temp folder
else:
    build.os.replace = replace
build.build_night_reports(TrackStore(sys.argv[1]), "%s", sys.argv[2], pdf_engine="none")
""" % DAY


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    store = TrackStore(tmp_path_factory.mktemp("report-tmp") / "store")
    write_night(store, SimFarm(rows=("row-01", "row-02"), sub_regions=("sub-01",)), START)
    return store


@pytest.fixture(scope="module")
def reference(store, tmp_path_factory):
    """Every file of an undisturbed report of the night: relative path -> bytes."""
    made = _write(store, tmp_path_factory.mktemp("ref"))
    return _files(made.out_dir)


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _leftover(root: Path, name: str, mtime: float | None = None) -> Path:
    folder = root / name
    (folder / "csv").mkdir(parents=True)
    (folder / "index.html").write_text("<html>half written")
    if mtime is not None:
        os.utime(folder, (mtime, mtime))
    return folder


def _hidden(root: Path) -> list[str]:
    return sorted(p.name for p in root.iterdir() if p.name.startswith(".") and p.name != ".lock")


def _write(store, root: Path):
    return build_night_reports(store, DAY, root, pdf_engine="none", now=NOW)


def _assert_complete(root: Path, reference: dict[str, bytes]) -> None:
    """The night's report is there, byte for byte the undisturbed one (pages, tables, summary)."""
    assert _files(root / DAY) == reference


def test_stale_temp_folders_of_the_night_are_removed(store, reference, tmp_path):
    root = tmp_path / "reports"
    _write(store, root)
    _leftover(root, f".{DAY}.tmp-killed1", HOURS_AGO)
    _leftover(root, f".{DAY}.tmp-killed2")  # killed a second ago: no live writer holds the night's lock
    _leftover(root, f".{DAY}.old-123-1700000000")
    _write(store, root)
    assert _hidden(root) == []
    _assert_complete(root, reference)


def test_other_nights_temp_folders_go_only_when_old_and_unlocked(store, tmp_path):
    root = tmp_path / "reports"
    _leftover(root, ".2026-11-20.tmp-old", HOURS_AGO)
    _leftover(root, ".2026-11-20.old-9-1700000000", HOURS_AGO)
    fresh = _leftover(root, ".2026-11-21.tmp-fresh")
    other = _leftover(root, ".notes-2026-11-20.tmp-x", HOURS_AGO)  # not a report temp name: never touched
    _write(store, root)
    assert _hidden(root) == sorted([fresh.name, other.name])


def test_a_live_writer_of_the_same_night_is_waited_for_not_removed(store, tmp_path, monkeypatch):
    import pepperq.report.build as build

    root = tmp_path / "reports"
    live = _leftover(root, f".{DAY}.tmp-live", HOURS_AGO)
    monkeypatch.setattr(build, "LOCK_WAIT_S", 0.5, raising=False)
    with _holding_lock(root):
        with pytest.raises(TimeoutError, match="another process is writing a report"):
            _write(store, root)
        assert live.is_dir() and not (root / DAY).exists()
    _write(store, root)  # the holder is gone: its folder is stale
    assert _hidden(root) == [] and (root / DAY / "index.html").is_file()


@pytest.mark.parametrize("point", ["pdf", "swap"], ids=["mid-write", "between-renames"])
def test_kill_9_during_report_writing_then_next_write_cleans_up(store, reference, tmp_path, point):
    root = tmp_path / "reports"
    _write(store, root)
    proc = subprocess.run([sys.executable, "-c", KILLED_WRITER, str(store.root), str(root), point, str(REPO)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == -9, proc.stderr
    left = _hidden(root)
    assert any(n.startswith(f".{DAY}.tmp-") or n.startswith(f".{DAY}.old-") for n in left), left
    _write(store, root)
    assert _hidden(root) == []
    _assert_complete(root, reference)


class _holding_lock:
    """A child process holding the reports folder's lock file, as a live writer does, until the block ends."""

    def __init__(self, root: Path) -> None:
        self.path = root / ".lock"

    def __enter__(self):
        code = ("import fcntl, os, sys, time; fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT); "
                "fcntl.flock(fd, fcntl.LOCK_EX); print('locked', flush=True); time.sleep(120)")
        self.proc = subprocess.Popen([sys.executable, "-c", code, str(self.path)], stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout.readline().strip() == "locked"
        return self

    def __exit__(self, *exc) -> None:
        self.proc.kill()
        self.proc.wait()
