"""The nightly flow end to end on a tiny synthetic night (real Prefect, ephemeral test server)."""

from __future__ import annotations

import datetime as dt
import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from pepperq.store import TrackStore
from tests.store.captures import QUALITIES, break_manifest, make_night

DATE = "2026-12-01"
PER_ROW = "SELECT row, quality_name, sum(count)::INT AS n FROM counts WHERE date = ?::DATE GROUP BY ALL ORDER BY ALL"


def per_row(store: Path) -> dict[str, dict[str, int]]:
    out: dict[str, dict[str, int]] = {}
    for r in TrackStore(store).query(PER_ROW, [DATE]).to_pylist():
        out.setdefault(r["row"], {})[r["quality_name"]] = r["n"]
    return out


def oracle(captures: Path, store: Path, **more):
    """The night parameters of these tests: the ground-truth oracle as the detector."""
    from flows.parameters import NightParameters

    return NightParameters(captures=str(captures), store=str(store), model="oracle", **more)


def row_counts(store: Path) -> dict[str, int]:
    s = TrackStore(store)
    return {t: s.query(f"SELECT count(*) AS n FROM {t}").column("n").to_pylist()[0]
            for t in ("detections", "tracks", "counts", "runs")}


KILL = """
import os, signal, sys, datetime as dt
sys.path.insert(0, {repo!r})
import numpy as np
from pepperq import pipeline
from pepperq.capture.manifest import SubRegionRef
from pepperq.config import TrackerConfig
from pepperq.store import TrackStore
oracle = pipeline.make_detector_factory("oracle")
class Dying:
    def __init__(self, inner): self.inner = inner; self.name = inner.name; self.version = inner.version; self.qualities = inner.qualities
    def detect_batch(self, images, idx):
        if idx[0] >= 24: os.kill(os.getpid(), signal.SIGKILL)
        return self.inner.detect_batch(images, idx)
ref = SubRegionRef(__import__("pathlib").Path({captures!r}), dt.date(2026, 12, 1), "r01", "s01")
pipeline.process_sub_region(ref, lambda f, m: Dying(oracle(f, m)), TrackerConfig(), TrackStore({store!r}), 8)
"""


@pytest.mark.slow
def test_nightly_end_to_end(prefect_harness, tmp_path: Path) -> None:
    from flows.nightly import nightly

    captures, store = tmp_path / "captures", tmp_path / "store"
    expected = make_night(captures, DATE, num_frames=40)
    broken = captures / DATE / "r01" / "s02"
    good_manifest = (broken / "manifest.json").read_text()
    break_manifest(broken)

    # 1. One broken manifest: it fails alone, the night is partial.
    state = nightly(date=DATE, params=oracle(captures, store), return_state=True)
    assert state.is_failed() and state.name == "Partial"
    assert "r01/s02" in state.message
    summary = state.result(raise_on_failure=False)
    assert summary["status"] == "partial" and summary["sub_regions_ok"] == 2
    assert [(f["row"], f["sub_region"]) for f in summary["failures"]] == [("r01", "s02")]
    assert "direction" in summary["failures"][0]["error"]
    without_s02 = {"r01": {"green": 1, "mixed": 0, "red": 2}, "r02": expected["r02"]}
    assert per_row(store) == without_s02
    s = TrackStore(store)
    assert s.query("SELECT sub_region FROM failures").column("sub_region").to_pylist() == ["s02"]
    assert s.query("SELECT status FROM night_runs").column("status").to_pylist() == ["partial"]
    record = json.loads((store / "nights" / DATE / f"{summary['night_run_id']}.json").read_text())
    assert record["status"] == "partial"
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterKey

    with get_client(sync_client=True) as client:
        arts = client.read_artifacts(artifact_filter=ArtifactFilter(key=ArtifactFilterKey(any_=[f"night-{DATE}"])))
    (art,) = [a for a in arts if str(a.flow_run_id) == summary["night_run_id"]]
    assert art.type == "table"
    data = json.loads(art.data) if isinstance(art.data, str) else art.data
    assert {r["row"]: r["total"] for r in data} == {"r01": 3, "r02": 4}

    # 2. Fixed and re-run: complete, and the counts are the capture's truth.
    (broken / "manifest.json").write_text(good_manifest)
    state = nightly(date=DATE, params=oracle(captures, store), return_state=True)
    assert state.is_completed(), state.message
    assert per_row(store) == expected
    before = row_counts(store)
    assert before["runs"] == 3 and before["counts"] == 3 * len(QUALITIES)

    # 3. Re-running the night (and one row) replaces its data, never duplicates it.
    assert nightly(date=DATE, params=oracle(captures, store), return_state=True).is_completed()
    assert nightly(date=DATE, params=oracle(captures, store, rows=["r02"]), return_state=True).is_completed()
    assert row_counts(store) == before and per_row(store) == expected

    # 4. A process killed while re-writing a sub-region loses nothing; a re-run completes it.
    repo = str(Path(__file__).resolve().parents[2])
    proc = subprocess.run([sys.executable, "-c", KILL.format(repo=repo, captures=str(captures), store=str(store))],
                          capture_output=True, text=True)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    assert row_counts(store) == before and per_row(store) == expected
    assert nightly(date=DATE, params=oracle(captures, store), return_state=True).is_completed()
    assert row_counts(store) == before and per_row(store) == expected


@pytest.mark.slow
def test_backfill_runs_each_capture_night(prefect_harness, tmp_path: Path) -> None:
    from flows.nightly import backfill

    captures, store = tmp_path / "captures", tmp_path / "store"
    night = {"r01": {"s01": ["red", "green"]}}
    for d in ("2026-12-01", "2026-12-02", "2026-12-04"):
        make_night(captures, d, night, num_frames=40)
    statuses = backfill(start="2026-12-02", end="2026-12-04", params=oracle(captures, store))
    assert statuses == {"2026-12-02": "complete", "2026-12-04": "complete"}
    dates = TrackStore(store).query("SELECT DISTINCT date FROM counts ORDER BY date").column("date").to_pylist()
    assert dates == [dt.date(2026, 12, 2), dt.date(2026, 12, 4)]


def test_default_night_uses_the_farm_timezone() -> None:
    from flows.nightly import default_night

    # 06:00 in Brisbane (UTC+10) on 2 Dec is 20:00 UTC on 1 Dec: last evening's capture is 1 Dec.
    now = dt.datetime(2026, 12, 1, 20, 0, tzinfo=dt.timezone.utc)
    assert default_night("Australia/Brisbane", now) == "2026-12-01"
    assert default_night("UTC", dt.datetime(2026, 12, 2, 6, 0, tzinfo=dt.timezone.utc)) == "2026-12-01"


class _State:
    def __init__(self, exc: BaseException) -> None:
        self.exc = exc

    def result(self, raise_on_failure: bool = True):
        return self.exc


@pytest.mark.parametrize(
    ("exc", "retried"),
    [(OSError(5, "I/O error"), True), (TimeoutError("share"), True), (FileNotFoundError("gone"), False),
     (ValueError("bad manifest"), False), (RuntimeError("bug"), False)],
    ids=["eio", "timeout", "missing-file", "bad-input", "bug"],
)
def test_only_io_errors_are_retried(exc: BaseException, retried: bool) -> None:
    from flows.nightly import _is_io_error

    assert _is_io_error(None, None, _State(exc)) is retried


@pytest.mark.slow
def test_nightly_reads_capture_limits_from_the_farm_config(prefect_harness, tmp_path: Path) -> None:
    """The farm TOML's ``[capture]`` table reaches every sub-region task (here: following a linked frames folder)."""
    import shutil

    from flows.nightly import nightly

    captures, store = tmp_path / "captures", tmp_path / "store"
    expected = make_night(captures, DATE, num_frames=40)
    linked = captures / DATE / "r01" / "s01"
    shutil.move(linked / "frames", tmp_path / "elsewhere")
    (linked / "frames").symlink_to(tmp_path / "elsewhere")
    farm = tmp_path / "farm.toml"
    farm.write_text("[capture]\nfollow_symlinks = true\n")

    refused = nightly(date=DATE, params=oracle(captures, store), return_state=True)
    assert refused.is_failed() and "r01/s01" in refused.message
    followed = nightly(date=DATE, params=oracle(captures, store, farm_config=str(farm)), return_state=True)
    assert followed.is_completed(), followed.message
    assert per_row(store) == expected
