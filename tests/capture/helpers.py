"""Small capture folders for tests."""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import cv2
import numpy as np

from pepperq.capture.manifest import Manifest, write_manifest

W, H = 32, 24


def night_start(date: str | dt.date = "2026-12-01") -> dt.datetime:
    """22:00 (+10:00) on the evening of ``date``: a start time in that date folder's night."""
    day = dt.date.fromisoformat(date) if isinstance(date, str) else date
    return dt.datetime.combine(day, dt.time(22, 0), tzinfo=dt.timezone(dt.timedelta(hours=10)))


def make_manifest(**overrides) -> Manifest:
    kw = dict(
        frame_rate_hz=15.0,
        frame_size=(W, H),
        direction="right_to_left",
        start_time=dt.datetime(2026, 12, 1, 22, 0, tzinfo=dt.timezone(dt.timedelta(hours=10))),
        source_kind="frames",
        source_path="frames/{index:06d}.jpg",
    )
    kw.update(overrides)
    return Manifest(**kw)


def frame_image(i: int, w: int = W, h: int = H) -> np.ndarray:
    img = np.zeros((h, w, 3), np.uint8)
    img[:, :, 2] = (i * 37) % 256
    img[: h // 2, : w // 2, 1] = 200
    return img


def make_frames_capture(folder: Path, n: int = 5, ext: str = "jpg", **manifest_kw) -> Manifest:
    (folder / "frames").mkdir(parents=True, exist_ok=True)
    for i in range(n):
        cv2.imwrite(str(folder / "frames" / f"{i:06d}.{ext}"), frame_image(i))
    m = make_manifest(source_path=f"frames/{{index:06d}}.{ext}", num_frames=n, **manifest_kw)
    write_manifest(folder, m)
    return m


def make_video_capture(folder: Path, n: int = 20, w: int = W, h: int = H) -> Manifest:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "video.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 15.0, (w, h))
    for i in range(n):
        writer.write(frame_image(i, w, h))
    writer.release()
    m = make_manifest(source_kind="video", source_path="video.avi", num_frames=n, frame_size=(w, h))
    write_manifest(folder, m)
    return m
