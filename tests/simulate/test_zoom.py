"""FarmSpec.camera_zoom: a closer camera or a narrower lens per capture, in both renderers, with honest intrinsics."""

from __future__ import annotations

import dataclasses
import datetime as dt
import json

import numpy as np
import pytest

from pepperq.simulate import FarmSpec, iter_frames
from pepperq.simulate.camera import MotionSpec, focal_px
from pepperq.simulate.writer import simulate_farm

SPEC = FarmSpec(seed=5, start_date=dt.date(2026, 11, 2), days=1, rows=("row-01",), sub_regions_per_row=1,
                frames_per_sub_region=90, frame_size=(320, 240), fruit_per_m=30.0, crop="tomato")


def _widths(spec: FarmSpec) -> dict[int, float]:
    """Each fruit's largest box width over the first capture among the frames where its box is wholly inside the
    image (as it crosses the frame it is once wholly in view, unless it hangs across the top or bottom edge)."""
    widest: dict[int, float] = {}
    w, h = spec.frame_size
    for _, _, truth in iter_frames(spec, spec.dates[0], "row-01", 0):
        for fid, (x1, y1, x2, y2) in zip(truth.fruit_id.tolist(), truth.xyxy.tolist()):
            if x1 > 1 and y1 > 1 and x2 < w - 1 and y2 < h - 1:
                widest[fid] = max(widest.get(fid, 0.0), x2 - x1)
    return widest


@pytest.mark.parametrize("motion", [None, MotionSpec(speed_fw_per_frame=0.3)], ids=["renderer1", "renderer2"])
def test_a_zoom_of_two_doubles_the_fruit(motion):
    plain = _widths(dataclasses.replace(SPEC, motion=motion))
    zoomed = _widths(dataclasses.replace(SPEC, motion=motion, camera_zoom=(2.0, 2.0)))
    both = sorted(set(plain) & set(zoomed))
    assert len(both) >= 3 and len(zoomed) < len(plain)  # fewer fruit in view
    assert 1.7 <= np.median([zoomed[k] / plain[k] for k in both]) <= 2.3


def test_the_default_is_no_zoom_and_a_range_draws_one_zoom_per_capture():
    assert SPEC.camera_zoom == (1.0, 1.0) and SPEC.zoom_of("row-01", SPEC.dates[0], 0) == 1.0
    spec = dataclasses.replace(SPEC, camera_zoom=(0.8, 2.2), sub_regions_per_row=8)
    zooms = [spec.zoom_of("row-01", spec.dates[0], i) for i in range(8)]
    assert all(0.8 <= z <= 2.2 for z in zooms) and len(set(zooms)) == 8
    assert zooms == [spec.zoom_of("row-01", spec.dates[0], i) for i in range(8)]  # reproducible


def test_the_manifest_intrinsics_carry_the_captures_focal_length(tmp_path):
    spec = dataclasses.replace(SPEC, frames_per_sub_region=3, camera_zoom=(1.5, 1.5))
    (ref,) = simulate_farm(tmp_path, spec)
    manifest = json.loads((ref.path / "manifest.json").read_text())
    assert manifest["intrinsics"]["fx"] == pytest.approx(1.5 * focal_px(320))
    assert manifest["intrinsics"]["fy"] == pytest.approx(1.5 * focal_px(320))


@pytest.mark.parametrize("bad", [(0.1, 1.0), (2.0, 1.0), (1.0, 5.0), (1.0,), "1,2", (True, 2.0), (1.0, float("nan"))])
def test_a_bad_zoom_is_refused_naming_the_field(bad):
    with pytest.raises(ValueError, match="camera_zoom"):
        dataclasses.replace(SPEC, camera_zoom=bad)
