"""A video cut short, as a power loss leaves it: the simulator's own ``--video`` output, cut in half.

An MP4 keeps its index (the ``moov`` atom) at the end, so a cut MP4 opens in no reader: the sub-region fails,
and the error now says why and what to record instead. The simulator writes MKV by default (the same mp4v
frames, in a container whose frames stay readable up to a cut): the frames before the cut are counted and
the rest is in ``frames_missing``.
"""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import pytest

from pepperq import pipeline
from pepperq.capture.manifest import CaptureError, load_manifest
from pepperq.cli import main
from pepperq.store import TrackStore

DATE = "2026-11-01"
FRAMES = 60


def _simulate(out: Path, *extra: str) -> Path:
    assert main(["simulate", "--out", str(out), "--start-date", DATE, "--days", "1", "--rows", "1",
                 "--sub-regions", "1", "--frames", str(FRAMES), "--size", "160x120", "--video", *extra]) == 0
    return out / DATE / "row-01" / "sub-01"


def _cut_in_half(video: Path) -> None:
    video.write_bytes(video.read_bytes()[: video.stat().st_size // 2])


def _run(captures: Path, store: Path) -> dict:
    return pipeline.run_sub_region(captures, DATE, "row-01", "sub-01", store, model="oracle")


def test_the_simulators_video_is_mkv_by_default_and_survives_a_cut_in_half(tmp_path: Path) -> None:
    folder = _simulate(tmp_path / "cap")
    assert load_manifest(folder).source_path == "video.mkv"
    _cut_in_half(folder / "video.mkv")
    res = _run(tmp_path / "cap", tmp_path / "store")
    # Measured: 24 of 60 frames (160x120) and 60 of 120 (640x480) survive a cut at half the bytes.
    assert FRAMES * 0.4 <= res["frames_read"] < FRAMES / 2 + 1, res
    assert res["frames_missing"] == FRAMES - res["frames_read"]
    run = TrackStore(tmp_path / "store").query("SELECT status, frames_read, frames_missing FROM runs").to_pylist()
    assert run == [{"status": "ok", "frames_read": res["frames_read"], "frames_missing": res["frames_missing"]}]


def test_the_same_seed_gives_the_same_video_frames_in_either_container(tmp_path: Path) -> None:
    import cv2

    def frames(video: Path) -> list:
        cap, out = cv2.VideoCapture(str(video)), []
        while (got := cap.read())[0]:
            out.append(got[1])
        return out

    mkv = frames(_simulate(tmp_path / "a", "--seed", "7") / "video.mkv")
    again = frames(_simulate(tmp_path / "b", "--seed", "7") / "video.mkv")
    mp4 = frames(_simulate(tmp_path / "c", "--seed", "7", "--video-container", "mp4") / "video.mp4")
    assert len(mkv) == len(mp4) == FRAMES
    assert all((a == b).all() and (a == c).all() for a, b, c in zip(mkv, again, mp4))


def test_a_cut_mp4_fails_naming_the_lost_index_and_the_remedy(tmp_path: Path) -> None:
    folder = _simulate(tmp_path / "cap", "--video-container", "mp4")
    video = folder / "video.mp4"
    _cut_in_half(video)
    with pytest.raises(CaptureError) as err:
        _run(tmp_path / "cap", tmp_path / "store")
    text = str(err.value)
    assert text.startswith(f"{video}: cannot open video; an MP4 cut short (power loss) loses its index (moov atom)")
    assert "MKV or fragmented MP4" in text


def test_an_mp4_that_is_corrupt_otherwise_keeps_the_generic_error(tmp_path: Path) -> None:
    folder = _simulate(tmp_path / "cap", "--video-container", "mp4")
    video = folder / "video.mp4"
    video.write_bytes(b"\x00\x00\x00\x08junk" * 100)
    with pytest.raises(CaptureError, match="video cannot be opened") as err:
        _run(tmp_path / "cap", tmp_path / "store")
    assert "moov" not in str(err.value)


def test_the_simulator_refuses_an_unknown_container(tmp_path: Path, capsys) -> None:
    with pytest.raises(SystemExit):
        main(["simulate", "--out", str(tmp_path / "x"), "--video", "--video-container", "avi"])
    assert "video-container" in capsys.readouterr().err


def test_farm_spec_refuses_a_frame_rate_the_manifest_would_refuse() -> None:
    from pepperq.simulate import FarmSpec

    with pytest.raises(ValueError, match="frame_rate_hz must be a number in"):
        FarmSpec(start_date=dt.date(2026, 11, 1), frame_rate_hz=1e-300)
