"""The motion farm for the sweep: one capture folder per speed x fps, the same plants in every cell."""

from __future__ import annotations

import datetime as dt
import json

import numpy as np
import pytest

from pepperq.capture.manifest import load_manifest
from pepperq.capture.odometry import load_odometry
from pepperq.simulate import FarmSpec
from pepperq.simulate.camera import FRUIT_WIDTH_M, MotionSpec
from pepperq.simulate.sweep import cell_name, motion_cell_spec, write_motion_farm

BASE = FarmSpec(seed=9, start_date=dt.date(2026, 11, 1), days=1, rows=("row-01",), sub_regions_per_row=1,
                foliage=("sparse",), frame_size=(80, 60), fruit_per_m=30.0,
                motion=MotionSpec(stops_per_capture=0, drop_rate=0, speed_variation=0))


def test_cell_spec_frames_cover_the_same_length():
    for s, fps in ((0.2, 30), (1.5, 5), (1.0, 10)):
        spec = motion_cell_spec(BASE, s, fps, 1.5)
        assert spec.motion.speed_fw_per_frame == s and spec.frame_rate_hz == fps
        assert spec.speed_m_s == pytest.approx(s * FRUIT_WIDTH_M * fps)
        assert spec.sub_region_length_m == pytest.approx(1.5, abs=s * FRUIT_WIDTH_M / 2 + 1e-9)
    with pytest.raises(ValueError, match="sub_region_m must be > 0"):
        motion_cell_spec(BASE, 1.0, 10, 0)
    with pytest.raises(ValueError, match="speed_fw_per_frame"):
        motion_cell_spec(BASE, 5.0, 10, 1.0)
    assert cell_name(0.2, 30.0) == "s0.20_fps30" and cell_name(1.5, 7.5) == "s1.50_fps7.5"


def test_write_motion_farm_cells_and_index(tmp_path):
    doc = write_motion_farm(tmp_path, BASE, [0.5, 1.5], [15, 5], sub_region_m=0.693)  # 18 and 6 frames exactly
    index = json.loads((tmp_path / "index.json").read_text())
    assert index == doc and [c["name"] for c in doc["cells"]] == ["s0.50_fps15", "s0.50_fps5", "s1.50_fps15",
                                                                    "s1.50_fps5"]
    owned = set()
    for c in doc["cells"]:
        sub = tmp_path / c["captures"] / "2026-11-01" / "row-01" / "sub-01"
        m = load_manifest(sub)
        assert m.num_frames == c["frames_per_sub_region"] and m.frame_rate_hz == c["fps"]
        odo = load_odometry(sub, m)
        step = np.diff(odo.x_m).mean()
        assert step == pytest.approx(c["speed_fw_per_frame"] * FRUIT_WIDTH_M, rel=0.02)
        assert np.diff(odo.timestamp_s).mean() == pytest.approx(1 / c["fps"], rel=0.02)
        counts = json.loads((sub / "ground_truth" / "counts.json").read_text())
        assert counts["total"] == c["true_total"]
        owned.add(counts["total"] + sum(counts["hidden"].values()))
    assert {c["frames_per_sub_region"] for c in doc["cells"]} == {18, 6}
    # Same plants in every cell: the fruit the 0.693 m sub-region owns do not depend on the motion (whether each
    # is seen well enough to count can: a fast camera samples fewer views).
    assert len(owned) == 1
