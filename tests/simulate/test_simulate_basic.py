"""End-to-end checks of the simulator on tiny farms: files, determinism, ground-truth consistency."""

from __future__ import annotations

import datetime as dt
import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from pepperq.capture.ground_truth import load_ground_truth
from pepperq.capture.manifest import load_manifest
from pepperq.simulate import (
    COUNT_MIN_VISIBLE_FRACTION,
    FarmSpec,
    export_coco,
    iter_frames,
    render_preview,
    simulate_farm,
)

TINY = dict(
    seed=3,
    start_date=dt.date(2026, 11, 2),
    days=2,
    rows=("row-01", "row-02"),
    sub_regions_per_row=2,
    frames_per_sub_region=24,
    frame_rate_hz=15.0,
    speed_m_s=0.2,
    foliage=("dense", "sparse"),
    frame_size=(160, 120),
    fruit_per_m=30.0,
)


def _digest(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def farm(tmp_path_factory):
    out = tmp_path_factory.mktemp("farm")
    spec = FarmSpec(**TINY)
    refs = simulate_farm(out, spec)
    return spec, out, refs


def test_layout_and_manifest(farm):
    spec, out, refs = farm
    assert len(refs) == spec.days * len(spec.rows) * spec.sub_regions_per_row
    for ref in refs:
        m = load_manifest(ref.path)
        assert m.num_frames == spec.frames_per_sub_region
        assert m.frame_size == spec.frame_size
        frames = sorted((ref.path / "frames").glob("*.jpg"))
        assert len(frames) == spec.frames_per_sub_region
        assert cv2.imread(str(frames[0])).shape == (120, 160, 3)
        assert m.length_m == pytest.approx(spec.sub_region_length_m)
        assert m.row_offset_m == pytest.approx(spec.sub_regions.index(ref.sub_region) * spec.sub_region_length_m)


def test_same_spec_gives_identical_files(farm, tmp_path):
    spec, out, refs = farm
    simulate_farm(tmp_path, spec)
    a, b = _digest(out), _digest(tmp_path)
    assert a == b
    other = FarmSpec(**{**TINY, "seed": 4, "days": 1, "rows": ("row-01",), "sub_regions_per_row": 1})
    simulate_farm(tmp_path / "other", other)
    key = "2026-11-02/row-01/sub-01/ground_truth/boxes.parquet"
    assert _digest(tmp_path / "other")[key] != a[key]


def test_ground_truth_consistent(farm):
    spec, out, refs = farm
    W, H = spec.frame_size
    for ref in refs:
        m = load_manifest(ref.path)
        gt = load_ground_truth(ref.path, m)
        assert gt is not None
        if len(gt.frame):
            assert (gt.xyxy[:, 0] >= 0).all() and (gt.xyxy[:, 1] >= 0).all()
            assert (gt.xyxy[:, 2] <= W).all() and (gt.xyxy[:, 3] <= H).all()
            assert (gt.xyxy[:, 2] > gt.xyxy[:, 0]).all() and (gt.xyxy[:, 3] > gt.xyxy[:, 1]).all()
            assert ((gt.visible_fraction > 0) & (gt.visible_fraction <= 1)).all()
        # A fruit keeps one quality within a night and appears at most once per frame.
        pairs = set(zip(gt.frame.tolist(), gt.fruit_id.tolist()))
        assert len(pairs) == len(gt.frame)
        for fid in np.unique(gt.fruit_id):
            assert len(set(gt.quality[gt.fruit_id == fid])) == 1
        doc = json.loads((ref.path / "ground_truth" / "counts.json").read_text())
        best = {}
        for fid, vf in zip(gt.fruit_id.tolist(), gt.visible_fraction.tolist()):
            best[fid] = max(best.get(fid, 0.0), vf)
        lo = m.row_offset_m
        owned = {f["fruit_id"] for f in doc["fruit"]}
        assert owned == set(gt.counted_ids)
        for f in doc["fruit"]:
            assert lo <= f["x_m"] < lo + m.length_m
            assert best[f["fruit_id"]] >= COUNT_MIN_VISIBLE_FRACTION
        assert doc["total"] == len(gt.counted_ids) == sum(gt.counts.values())
        assert doc["rule"]


def test_iter_frames_matches_files(farm):
    spec, out, refs = farm
    ref = refs[0]
    gt = load_ground_truth(ref.path, load_manifest(ref.path))
    for index, img, truth in iter_frames(spec, ref.date, ref.row, ref.sub_region):
        disk = cv2.imread(str(ref.path / "frames" / f"{index:06d}.jpg"))
        assert np.array_equal(disk, img)
        rows = gt.frame_rows(index)
        assert np.array_equal(gt.fruit_id[rows], np.sort(truth.fruit_id))
        if index > 4:
            break


def test_coco_and_preview(farm, tmp_path):
    spec, out, refs = farm
    path = export_coco(out, tmp_path / "coco", rows=["row-01"], every_nth_frame=6, min_visible_fraction=0.25)
    doc = json.loads(path.read_text())
    assert {c["name"] for c in doc["categories"]} == {"green", "mixed", "red"}
    assert {i["row"] for i in doc["images"]} == {"row-01"}
    assert len(doc["images"]) == 2 * 2 * 4
    for a in doc["annotations"]:
        assert a["visible_fraction"] >= 0.25 and a["iscrowd"] == 0
        x, y, w, h = a["bbox"]
        assert w > 0 and h > 0 and a["area"] == pytest.approx(w * h)
    for i in doc["images"]:
        assert (tmp_path / "coco" / i["file_name"]).is_file()
    png = render_preview(out, tmp_path / "p.png", frames_per_capture=2, max_captures=2)
    sheet = cv2.imread(str(png))
    assert sheet is not None and sheet.shape[0] > 100


def test_coco_rejects_bad_arguments(farm, tmp_path):
    spec, out, refs = farm
    with pytest.raises(ValueError, match="no capture"):
        export_coco(out, tmp_path / "c1", rows=["row-77"])
    with pytest.raises(ValueError, match="every_nth_frame"):
        export_coco(out, tmp_path / "c2", every_nth_frame=0)
    with pytest.raises(FileNotFoundError):
        export_coco(tmp_path / "missing", tmp_path / "c3")
