"""A real full disk: the store on a small tmpfs, filled up, then a night re-run on it.

Skipped where a tmpfs cannot be mounted (not root, or no CAP_SYS_ADMIN in a container). The monkeypatched
ENOSPC cases in test_faults.py pin each write point; this one lets the kernel pick where the night runs
out of space.
"""

from __future__ import annotations

import errno
import os
import shutil
import subprocess
from pathlib import Path

import pytest

from pepperq.store import StoreError
from tests.reliability.night import DATE, per_slice, run_night, store_problems, tiny_night

TRUTH = {("r01", "s01"): 3, ("r01", "s02"): 2, ("r02", "s01"): 4}


@pytest.fixture
def small_disk(tmp_path: Path):
    mount = tmp_path / "disk"
    mount.mkdir()
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(mount)], capture_output=True,
                          text=True)
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {proc.stderr.strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)


def fill(folder: Path, leave_bytes: int) -> Path:
    """Fill the file system of ``folder`` until about ``leave_bytes`` are free (unbuffered writes)."""
    filler = folder / "filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        for chunk in (1 << 16, 1 << 12):
            block = b"\0" * chunk
            try:
                while True:
                    os.write(fd, block)
            except OSError as exc:
                assert exc.errno == errno.ENOSPC, exc
        os.ftruncate(fd, max(0, os.fstat(fd).st_size - leave_bytes))
    finally:
        os.close(fd)
    return filler


#: Free space left on the full disk, kB: from nothing (the views cannot even be re-created) to enough for
#: most of the night (the store of the tiny night takes about 500 kB).
FREE_KB = (0, 24, 48, 72, 96, 120, 144, 168, 192)


def test_a_night_rerun_on_a_full_disk_loses_nothing_and_a_rerun_with_space_repairs_it(
        small_disk: Path, tmp_path: Path) -> None:
    captures = tmp_path / "captures"
    tiny_night(captures)
    outcomes = {}
    for free_kb in FREE_KB:
        store = small_disk / "store"
        assert run_night(captures, DATE, store)["failures"] == []
        filler = fill(small_disk, free_kb * 1024)
        try:
            out = run_night(captures, DATE, store)
            outcomes[free_kb] = [f["error"] for f in out["failures"]]
            assert all("No space left on device" in e for e in outcomes[free_kb]), outcomes[free_kb]
        except OSError as exc:  # the night's refresh ran out of space: the flow's refresh task fails
            assert exc.errno == errno.ENOSPC or "No space left" in str(exc), exc
            outcomes[free_kb] = [str(exc)]
        except StoreError as exc:  # DuckDB could not re-create the views on the full disk
            assert "view definition failed" in str(exc), exc
            outcomes[free_kb] = [str(exc)]
        # Readers still see a complete night (the earlier run's, or this one's where it fit).
        assert per_slice(store) == TRUTH, free_kb
        filler.unlink()
        assert run_night(captures, DATE, store)["failures"] == [], free_kb
        assert per_slice(store) == TRUTH and store_problems(store) == [], free_kb
        shutil.rmtree(store)
    assert sum(bool(v) for v in outcomes.values()) >= len(FREE_KB) // 2, outcomes  # the disk really was full
