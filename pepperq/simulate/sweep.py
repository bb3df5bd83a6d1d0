"""A motion farm for the tracker sweep: the same plants filmed at each speed (fruit widths per frame) x frame rate.

Each (speed, fps) cell is its own captures folder in the ordinary capture layout (manifest with intrinsics,
frames, depth PNGs, odometry.csv, ground truth), rendered with renderer 2 (:mod:`pepperq.simulate.depth_scene`).
Every cell uses the same seed and the same sub-region length in metres, so the cells film the same fruit and
differ only in how the camera moves: ``frames = sub_region_m / (speed_fw * FRUIT_WIDTH_M)``.
``index.json`` at the top lists the cells::

    {"cells": [{"name": "s0.20_fps30", "speed_fw_per_frame": 0.2, "fps": 30.0, "speed_m_s": 0.462,
                "frames_per_sub_region": 195, "captures": "s0.20_fps30", "true_total": 61}, ...],
     "spec": {...the shared settings...}}
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
import logging
from pathlib import Path
from typing import Sequence

from pepperq.simulate.camera import FRUIT_WIDTH_M, MotionSpec
from pepperq.simulate.spec import FarmSpec
from pepperq.simulate.writer import read_counts, replace_farm

__all__ = ["INDEX_NAME", "cell_name", "motion_cell_spec", "write_motion_farm"]

log = logging.getLogger(__name__)

INDEX_NAME = "index.json"


def cell_name(speed_fw: float, fps: float) -> str:
    """Folder name of a cell: ``s0.20_fps30``, ``s1.50_fps7.5``."""
    return f"s{speed_fw:.2f}_fps{fps:g}"


def motion_cell_spec(base: FarmSpec, speed_fw: float, fps: float, sub_region_m: float) -> FarmSpec:
    """``base`` filmed at ``speed_fw`` fruit widths per frame and ``fps``, each sub-region ``sub_region_m`` long.

    ``base.motion`` gives the other motion settings (speed changes, stops, drops, shake); None = the defaults.

    Raises:
        ValueError: a speed, frame rate or length out of range (the message names it).
    """
    if not sub_region_m > 0:
        raise ValueError(f"sub_region_m must be > 0 m, got {sub_region_m}")
    motion = dataclasses.replace(base.motion or MotionSpec(), speed_fw_per_frame=speed_fw)
    frames = max(1, int(round(sub_region_m / (motion.speed_fw_per_frame * FRUIT_WIDTH_M))))
    return dataclasses.replace(base, frame_rate_hz=float(fps), frames_per_sub_region=frames, motion=motion)


def write_motion_farm(
    out_dir: str | Path,
    base: FarmSpec,
    speeds_fw: Sequence[float],
    fps: Sequence[float],
    sub_region_m: float = 3.0,
) -> dict:
    """Render every (speed, fps) cell into ``out_dir/<cell_name>/`` and write ``out_dir/index.json``.

    A cell folder is replaced whole when it is rendered again; other cells in ``out_dir`` are kept.

    Returns:
        The index document.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    specs = [(s, f, motion_cell_spec(base, s, f, sub_region_m)) for s in speeds_fw for f in fps]  # validate first
    cells = []
    for s, f, spec in specs:
        name = cell_name(s, f)
        refs = replace_farm(out / name, spec)
        total = sum(read_counts(ref)["total"] for ref in refs)
        cells.append({"name": name, "speed_fw_per_frame": float(s), "fps": float(f),
                      "speed_m_s": round(spec.speed_m_s, 6),
                      "frames_per_sub_region": spec.frames_per_sub_region, "captures": name, "true_total": total})
        log.info("%s: %d captures, %d frames each, %d fruit", name, len(refs), spec.frames_per_sub_region, total)
    shared = {k: v for k, v in dataclasses.asdict(base).items() if k not in ("frame_rate_hz", "frames_per_sub_region",
                                                                             "speed_m_s")}
    shared["sub_region_m"] = sub_region_m
    shared["fruit_width_m"] = FRUIT_WIDTH_M
    doc = {"cells": cells, "spec": json.loads(json.dumps(shared, default=_json_default))}
    (out / INDEX_NAME).write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    return doc


def _json_default(value: object) -> object:
    if isinstance(value, dt.date):
        return value.isoformat()
    if isinstance(value, tuple):
        return list(value)
    raise TypeError(f"not JSON: {value!r}")
