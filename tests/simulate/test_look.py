"""Another farm's look (pepperq.simulate.look) and labels of picked frames from the truth (evaluate.farm_loop)."""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from pepperq.evaluate.farm_loop import truth_coco
from pepperq.simulate import FarmSpec, simulate_farm
from pepperq.simulate.coco import export_coco
from pepperq.simulate.look import NEW_FARM_LOOK, FarmLook, apply_look, restyle_captures


def _leafy() -> np.ndarray:
    img = np.zeros((48, 64, 3), np.uint8)
    img[:, :32] = (40, 160, 60)  # BGR green leaf
    img[:, 32:] = (30, 30, 200)  # red fruit
    return img


def test_identity_look_keeps_the_image_and_the_new_look_moves_leaf_hue_and_darkens():
    img = _leafy()
    same = apply_look(img, FarmLook())
    assert same.shape == img.shape and same.dtype == np.uint8
    assert np.abs(same.astype(int) - img.astype(int)).mean() < 2.0
    hue = lambda im: cv2.cvtColor(im, cv2.COLOR_BGR2HSV)[..., 0].astype(float)
    leaves = apply_look(img, FarmLook(foliage_hue_shift=14))
    assert hue(leaves)[:, :32].mean() == pytest.approx(hue(img)[:, :32].mean() + 14, abs=1.5)  # leaves only
    assert np.abs(leaves[:, 32:].astype(int) - img[:, 32:].astype(int)).max() <= 2
    fruit = apply_look(img, FarmLook(fruit_hue_shift=5))
    assert hue(fruit)[:, 32:].mean() == pytest.approx(hue(img)[:, 32:].mean() + 5, abs=1.5)  # toward orange
    new = apply_look(img, NEW_FARM_LOOK, np.random.default_rng(0))
    assert new.mean() < 0.8 * img.mean()  # a dimmer lamp
    assert not np.array_equal(apply_look(img, NEW_FARM_LOOK, np.random.default_rng(1)), new)  # noise is seeded


@pytest.mark.parametrize("kwargs, key", [({"gamma": 0.0}, "gamma"), ({"cast": (1.0, 1.0)}, "cast"),
                                         ({"motion_blur_px": -1}, "motion_blur_px")])
def test_bad_look_values_are_named(kwargs, key):
    with pytest.raises(ValueError, match=f"FarmLook.{key}"):
        FarmLook(**kwargs)
    with pytest.raises(ValueError, match="BGR uint8"):
        apply_look(np.zeros((4, 4), np.uint8), FarmLook())


@pytest.fixture(scope="module")
def captures(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("look") / "captures"
    simulate_farm(root, FarmSpec(seed=2, start_date=dt.date(2026, 12, 1), days=1, rows=("row-01",),
                                 sub_regions_per_row=1, frames_per_sub_region=20, foliage=("sparse",)))
    return root


def test_restyle_rewrites_every_frame_and_leaves_the_truth(captures, tmp_path):
    folder = captures / "2026-12-01" / "row-01" / "sub-01"
    truth = (folder / "ground_truth" / "counts.json").read_bytes()
    first = cv2.imread(str(sorted(folder.rglob("*.jpg"))[0]))
    before = export_coco(captures, tmp_path / "a", every_nth_frame=5)
    assert restyle_captures(captures, NEW_FARM_LOOK) == 20
    assert (folder / "ground_truth" / "counts.json").read_bytes() == truth
    again = cv2.imread(str(sorted(folder.rglob("*.jpg"))[0]))
    assert again.shape == first.shape and np.abs(again.astype(int) - first.astype(int)).mean() > 10
    after = export_coco(captures, tmp_path / "b", every_nth_frame=5)
    assert json.loads(before.read_text())["annotations"] == json.loads(after.read_text())["annotations"]


def test_truth_coco_keeps_exactly_the_named_frames_and_their_boxes(captures, tmp_path):
    full = json.loads(export_coco(captures, tmp_path / "full", every_nth_frame=5).read_text())
    names = ["2026-12-01_row-01_sub-01_000005.jpg", "2026-12-01_row-01_sub-01_000015.jpg"]
    doc = json.loads(truth_coco(captures, names, tmp_path / "picked", stride=5).read_text())
    assert sorted(Path(im["file_name"]).name for im in doc["images"]) == names
    ids = {im["id"] for im in full["images"] if Path(im["file_name"]).name in names}
    assert doc["annotations"] == [a for a in full["annotations"] if a["image_id"] in ids]
    assert all((tmp_path / "picked" / im["file_name"]).is_file() for im in doc["images"])
    with pytest.raises(ValueError, match="not in the truth export"):
        truth_coco(captures, ["2026-12-01_row-01_sub-01_000003.jpg"], tmp_path / "bad", stride=5)
