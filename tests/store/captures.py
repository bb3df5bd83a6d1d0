"""Tiny synthetic captures with exact ground truth, for the store, pipeline and flow tests.

Each fruit is a 16x16 px box that enters at the right edge and moves left at ``speed_px`` per
frame at its own height, so the ground-truth oracle and the paper tracker count every fruit
exactly once and the expected counts are known.
"""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa

from pepperq.capture.ground_truth import write_ground_truth
from pepperq.capture.manifest import Manifest, write_manifest

W, H = 160, 120
BOX = 16
QUALITIES = ("green", "mixed", "red")
_COLOURS = {"green": (40, 200, 40), "mixed": (40, 140, 220), "red": (40, 40, 220)}


def fruit_plan(qualities: list[str], num_frames: int, speed_px: float = 6.0) -> list[dict]:
    """Fruit placed on 5 lanes, entering every few frames, all fully crossing within ``num_frames``."""
    lanes = [8, 30, 52, 74, 96]
    plan = []
    cross = (W + BOX) / speed_px
    for i, q in enumerate(qualities):
        enter = 2 + (i // len(lanes)) * 9 + (i % len(lanes)) * 2
        if enter + cross >= num_frames:
            raise ValueError(f"fruit {i} would not cross within {num_frames} frames")
        plan.append({"fruit_id": i + 1, "quality": q, "y": lanes[i % len(lanes)], "enter": enter})
    return plan


def _night(folder: Path) -> dt.date:
    """The date folder of ``<captures>/<date>/<row>/<sub>`` (the start time must lie in its night)."""
    try:
        return dt.date.fromisoformat(folder.parent.parent.name)
    except ValueError:
        return dt.date(2026, 12, 1)


def make_capture(folder: Path, qualities: list[str], num_frames: int = 60, speed_px: float = 6.0,
                 row_offset_m: float = 0.0, length_m: float = 5.0) -> Manifest:
    """Write frames, manifest and ground truth for one sub-region; returns the manifest."""
    plan = fruit_plan(qualities, num_frames, speed_px)
    frames_dir = folder / "frames"
    frames_dir.mkdir(parents=True, exist_ok=True)
    rows = {n: [] for n in ("frame", "fruit_id", "x1", "y1", "x2", "y2", "quality", "visible_fraction", "juvenile")}
    for f in range(num_frames):
        img = np.full((H, W, 3), 30, np.uint8)
        for fr in plan:
            x1 = W - speed_px * (f - fr["enter"])
            x2 = x1 + BOX
            vx1, vx2 = max(x1, 0.0), min(x2, float(W))
            if f < fr["enter"] or vx2 - vx1 < 2:
                continue
            y1, y2 = fr["y"], fr["y"] + BOX
            cv2.rectangle(img, (int(vx1), y1), (int(vx2) - 1, y2 - 1), _COLOURS.get(fr["quality"], (200, 200, 200)), -1)
            for k, v in (("frame", f), ("fruit_id", fr["fruit_id"]), ("x1", vx1), ("y1", y1), ("x2", vx2), ("y2", y2),
                         ("quality", fr["quality"]), ("visible_fraction", (vx2 - vx1) / BOX), ("juvenile", False)):
                rows[k].append(v)
        cv2.imwrite(str(frames_dir / f"{f:06d}.jpg"), img)
    counts = {q: sum(1 for fr in plan if fr["quality"] == q) for q in QUALITIES}
    doc = {"qualities": list(QUALITIES), "counts": counts, "total": len(plan), "rule": "every fruit crosses",
           "fruit": [{"fruit_id": fr["fruit_id"], "quality": fr["quality"]} for fr in plan]}
    gt_boxes, gt_counts = write_ground_truth(folder, pa.table(rows), doc)
    m = Manifest(
        frame_rate_hz=15.0, frame_size=(W, H), direction="right_to_left",
        start_time=dt.datetime.combine(_night(folder), dt.time(22, 0), tzinfo=dt.timezone(dt.timedelta(hours=10))),
        source_kind="frames", source_path="frames/{index:06d}.jpg", num_frames=num_frames,
        gt_boxes=gt_boxes, gt_counts=gt_counts, row_offset_m=row_offset_m, length_m=length_m,
        qualities=QUALITIES,
    )
    write_manifest(folder, m)
    return m


#: A tiny night: row -> sub-region -> fruit qualities.
NIGHT = {
    "r01": {"s01": ["red", "green", "red"], "s02": ["mixed", "red"]},
    "r02": {"s01": ["green", "green", "mixed", "red"]},
}


def make_night(captures: Path, date: str = "2026-12-01", night: dict | None = None, num_frames: int = 60) -> dict:
    """Write a night of captures; returns the expected per-row counts ``{row: {quality: n}}``."""
    night = night or NIGHT
    expected: dict[str, dict[str, int]] = {}
    for row, srs in night.items():
        for i, (sr, quals) in enumerate(srs.items()):
            make_capture(captures / date / row / sr, quals, num_frames, row_offset_m=5.0 * i)
            for q in quals:
                expected.setdefault(row, {n: 0 for n in QUALITIES})[q] += 1
    return expected


def break_manifest(folder: Path) -> None:
    """Make a sub-region's manifest invalid (a bad direction)."""
    path = folder / "manifest.json"
    doc = json.loads(path.read_text())
    doc["direction"] = "upwards"
    path.write_text(json.dumps(doc))
