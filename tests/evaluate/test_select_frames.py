"""select-frames: what it picks (spread, no near-duplicates, unsure first, deterministic) and what it writes
(COCO that load_coco reads, CVAT for images 1.1, Label Studio tasks), boxes round-tripping to pixels."""

from __future__ import annotations

import datetime as dt
import json
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from pepperq.capture.manifest import SubRegionRef
from pepperq.cli import main
from pepperq.detect.data import load_coco
from pepperq.evaluate.label_formats import read_coco_boxes, read_cvat_boxes, read_label_studio_boxes
from pepperq.evaluate.select_frames import (
    Candidate, SelectionSettings, describe_frame, frame_uncertainty, pick_frames, select_frames, write_selection,
)
from pepperq.simulate import FarmSpec, simulate_farm
from pepperq.types import Detections, QualityClasses

DATE = "2026-12-01"


def _dets(scores, probs=None) -> Detections:
    n = len(scores)
    boxes = np.array([[10 + 30 * i, 20, 40 + 30 * i, 60] for i in range(n)], np.float32).reshape(-1, 4)
    if probs is None:
        probs = np.tile([[0.98, 0.01, 0.01]], (n, 1))
    return Detections(boxes, np.asarray(scores, np.float32), np.asarray(probs, np.float32).reshape(-1, 3))


class ScoreByFrame:
    """A stand-in detector: three boxes per frame, one of them borderline on frames divisible by 10."""

    name, version, qualities = "stub", "0" * 12, QualityClasses()

    def detect_batch(self, images, frame_indices):
        return [_dets([0.95, 0.9, 0.52 if i % 10 == 0 else 0.99]) for i in frame_indices]


def test_uncertainty_is_zero_on_an_empty_frame_and_grows_with_borderline_scores_and_unsure_grades():
    assert frame_uncertainty(Detections.empty(3), 0.5, 0.25) == 0.0
    sure = frame_uncertainty(_dets([0.99, 0.98]), 0.5, 0.25)
    borderline = frame_uncertainty(_dets([0.99, 0.52]), 0.5, 0.25)
    unsure_grade = frame_uncertainty(_dets([0.99, 0.98], [[0.4, 0.3, 0.3], [0.98, 0.01, 0.01]]), 0.5, 0.25)
    assert sure < borderline and sure < unsure_grade
    assert borderline - sure == pytest.approx(1 - 0.02 / 0.25, abs=0.05)


def _cand(sr: str, frame: int, u: float, thumb_seed: int, foliage: float = 0.3) -> Candidate:
    thumb = np.random.default_rng(thumb_seed).normal(size=192).astype(np.float32)
    thumb /= np.linalg.norm(thumb)
    ref = SubRegionRef(Path("/nowhere"), dt.date(2026, 12, 1), "row-01", sr)
    return Candidate(ref, frame, None, (64, 48), Detections.empty(3), u, thumb, foliage)


def test_pick_spreads_over_sub_regions_skips_near_duplicates_and_close_frames_and_prefers_unsure():
    cands = [_cand("sub-01", 0, 5.0, 1), _cand("sub-01", 5, 4.9, 1),  # same image as frame 0
             _cand("sub-01", 10, 4.8, 2),  # another image but within min_gap of frame 0
             _cand("sub-01", 40, 1.0, 3), _cand("sub-01", 80, 0.5, 4),
             _cand("sub-02", 0, 0.1, 5), _cand("sub-02", 50, 0.2, 6)]
    picks = pick_frames(cands, SelectionSettings(n=4, min_gap_frames=15, duplicate_distance=0.1))
    got = [(c.ref.sub_region, c.frame) for c in picks]
    assert got[0] == ("sub-01", 0)  # the most unsure frame first
    assert ("sub-02", 50) in got  # the other sub-region gets its share, its more unsure frame
    assert ("sub-01", 5) not in got and ("sub-01", 10) not in got
    assert sorted(got) == [("sub-01", 0), ("sub-01", 40), ("sub-02", 0), ("sub-02", 50)]
    # Fewer distinct frames than asked for: fewer picks, never a duplicate.
    assert len(pick_frames(cands[:3], SelectionSettings(n=5, min_gap_frames=15, duplicate_distance=0.1))) == 1
    assert pick_frames([], SelectionSettings()) == []


def test_pick_balances_foliage_bins_within_a_sub_region():
    cands = [_cand("sub-01", 20 * i, 5.0 - 0.1 * i, i, foliage=0.1) for i in range(4)] + \
            [_cand("sub-01", 200, 0.1, 99, foliage=0.6)]
    for c in cands:
        c.foliage_bin = 0 if c.foliage < 0.5 else 2
    picks = pick_frames(cands, SelectionSettings(n=2, min_gap_frames=5))
    assert {c.foliage_bin for c in picks} == {0, 2}


def test_describe_frame_tells_leafy_from_bare_and_thumbnails_are_unit_norm():
    green = np.zeros((48, 64, 3), np.uint8)
    green[..., 1] = 150
    green[:, :32, 1] = 90
    grey = np.full((48, 64, 3), 120, np.uint8)
    grey[:, :32] = 60
    t_green, f_green = describe_frame(green)
    _, f_grey = describe_frame(grey)
    assert f_green == pytest.approx(1.0) and f_grey == 0.0
    assert np.linalg.norm(t_green) == pytest.approx(1.0, abs=1e-5)
    assert describe_frame(np.zeros((48, 64, 3), np.uint8))[1] == 0.0  # a black frame: no division by zero


@pytest.fixture(scope="module")
def farm(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("farm") / "captures"
    spec = FarmSpec(seed=5, start_date=dt.date(2026, 12, 1), days=1, rows=("row-01", "row-02"),
                    sub_regions_per_row=2, frames_per_sub_region=40, foliage=("sparse",))
    simulate_farm(root, spec)
    return root


def test_selection_is_deterministic_given_the_seed_and_spread_over_the_night(farm):
    s = SelectionSettings(n=8, stride=5, min_gap_frames=10)
    a, seen = select_frames(farm, DATE, ScoreByFrame(), s)
    b, _ = select_frames(farm, DATE, ScoreByFrame(), s)
    assert seen == 4 * 8 and len(a) == 8
    assert [(c.stratum, c.frame) for c in a] == [(c.stratum, c.frame) for c in b]
    per = {}
    for c in a:
        per[c.stratum] = per.get(c.stratum, 0) + 1
    assert sorted(per.values()) == [2, 2, 2, 2]
    # The unsure frames (a borderline box on every 10th frame) come first in each sub-region.
    assert all(c.frame % 10 == 0 for c in a[:4])
    for st in per:
        frames = sorted(c.frame for c in a if c.stratum == st)
        assert frames[1] - frames[0] >= 10


def test_written_formats_round_trip_to_the_same_pixel_boxes_and_coco_loads(farm, tmp_path):
    s = SelectionSettings(n=5)
    picks, seen = select_frames(farm, DATE, ScoreByFrame(), s)
    files = write_selection(picks, tmp_path / "sel", ("green", "mixed", "red"), s, "stub@0", seen)
    expected = {}
    for c in picks:
        keep = c.detections.scores >= s.threshold
        expected[c.name] = sorted(("green", tuple(b)) for b in c.detections.xyxy[keep].tolist())
    coco = json.loads(files["coco"].read_text())
    cvat = read_cvat_boxes(files["cvat"].read_text())
    ls = read_label_studio_boxes(json.loads(files["label_studio"].read_text()))
    for got in (read_coco_boxes(coco), cvat, ls):
        assert set(got) == set(expected)
        for name, boxes in got.items():
            assert len(boxes) == len(expected[name])
            for (label, box), (want_label, want) in zip(sorted(boxes), expected[name]):
                assert label == want_label
                assert box == pytest.approx(want, abs=0.02)
    # CVAT: the task's labels are the qualities, each image names its uploaded file and its size.
    root = ET.fromstring(files["cvat"].read_text())
    assert [n.text for n in root.iter("name") if n.text in ("green", "mixed", "red")] == ["green", "mixed", "red"]
    assert {im.get("width") for im in root.iter("image")} == {"640"}
    # Label Studio: percent coordinates, names matching the labelling config written beside the tasks.
    task = json.loads(files["label_studio"].read_text())[0]
    r = task["predictions"][0]["result"][0]
    assert 0 <= r["value"]["x"] <= 100 and r["value"]["width"] < 100
    config = ET.fromstring(files["label_studio_config"].read_text())
    assert config.find("RectangleLabels").get("name") == r["from_name"]
    assert config.find("Image").get("name") == r["to_name"]
    assert task["data"]["image"].startswith("/data/local-files/?d=images/")
    # The COCO export is what pepperq train --init / evaluate read.
    samples, report = load_coco(files["coco"], files["coco"].parent, QualityClasses())
    assert len(samples) == len(picks) == report.images_used
    assert report.annotations_used == sum(len(v) for v in expected.values())
    by_name = {s_.path.name: s_ for s_ in samples}
    for name, boxes in expected.items():
        np.testing.assert_allclose(np.sort(by_name[name].xyxy, axis=0), np.sort(np.array([b for _, b in boxes]), axis=0),
                                   atol=0.02)
    assert all((tmp_path / "sel" / "images" / n).is_file() for n in expected)


def test_cli_picks_with_the_shipped_model_and_writes_every_format(farm, tmp_path, capsys):
    out = tmp_path / "sel"
    assert main(["select-frames", "--captures", str(farm), "--date", DATE, "--n", "3", "--out", str(out),
                 "--threads", "1", "--stride", "10"]) == 0
    text = capsys.readouterr().out
    assert "3 of 16 candidate frames picked" in text and "parallel_frcnn_pepper@" in text
    for name in ("annotations.json", "cvat_annotations.xml", "label_studio_tasks.json", "label_studio_config.xml",
                 "selection.json"):
        assert (out / name).is_file()
    doc = json.loads((out / "annotations.json").read_text())
    assert len(doc["images"]) == 3 and doc["annotations"] and all(a["score"] >= 0.5 for a in doc["annotations"])


@pytest.mark.parametrize("argv, message", [
    (["--date", "2026-11-30"], "no captures for 2026-11-30"),
    (["--date", "2026-13-01"], "2026-13-01"),
    (["--date", DATE, "--rows", "row-09"], "no row(s) ['row-09']"),
    (["--date", DATE, "--n", "0"], "n must be an int >= 1"),
], ids=["unknown-date", "bad-date", "unknown-row", "zero-frames"])
def test_cli_errors_name_what_is_wrong(farm, tmp_path, capsys, argv, message):
    assert main(["select-frames", "--captures", str(farm), "--out", str(tmp_path / "o"), "--threads", "1"]
                + argv) == 2
    assert message in capsys.readouterr().err


def test_cli_refuses_a_model_file_that_does_not_load_and_a_full_out_folder(farm, tmp_path, capsys):
    bad = tmp_path / "broken.safetensors"
    bad.write_bytes(b"not a model at all")
    assert main(["select-frames", "--captures", str(farm), "--date", DATE, "--out", str(tmp_path / "o"),
                 "--model", str(bad)]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "does not load" in err
    full = tmp_path / "full"
    full.mkdir()
    (full / "keep.txt").write_text("earlier work")
    assert main(["select-frames", "--captures", str(farm), "--date", DATE, "--out", str(full)]) == 2
    assert "holds files already" in capsys.readouterr().err
    assert (full / "keep.txt").read_text() == "earlier work"


# The three import formats, each checked against the structure its tool documents:
# COCO (cocodataset.org #format-data), CVAT for images 1.1 (docs.cvat.ai/docs/other/xml_format, "Annotation"),
# Label Studio pre-annotations (labelstud.io/guide/predictions, rectanglelabels in percent).
def _check_coco(doc: dict, n_images: int) -> None:
    assert {"images", "annotations", "categories"} <= set(doc)
    cats = {c["id"]: c["name"] for c in doc["categories"]}
    assert len(cats) == len(doc["categories"]) and all(isinstance(i, int) for i in cats)
    ids = [im["id"] for im in doc["images"]]
    assert len(set(ids)) == len(ids) == n_images
    sizes = {im["id"]: (im["width"], im["height"]) for im in doc["images"]}
    assert all(isinstance(im["file_name"], str) for im in doc["images"])
    assert len({a["id"] for a in doc["annotations"]}) == len(doc["annotations"])
    for a in doc["annotations"]:
        assert a["image_id"] in sizes and a["category_id"] in cats and a["iscrowd"] == 0
        x, y, w, h = a["bbox"]
        iw, ih = sizes[a["image_id"]]
        assert 0 <= x and 0 <= y and w > 0 and h > 0 and x + w <= iw + 0.01 and y + h <= ih + 0.01
        assert a["area"] == pytest.approx(w * h, rel=1e-3)


def _check_cvat(text: str, qualities) -> None:
    assert text.startswith('<?xml version="1.0" encoding="utf-8"?>')
    root = ET.fromstring(text)
    assert root.tag == "annotations" and root.findtext("version") == "1.1"
    task = root.find("meta/task")
    assert task.findtext("mode") == "annotation"
    labels = task.findall("labels/label")
    assert [lb.findtext("name") for lb in labels] == list(qualities)
    assert all(lb.findtext("type") in ("any", "bbox") for lb in labels)
    images = root.findall("image")
    assert int(task.findtext("size")) == len(images)
    assert [int(im.get("id")) for im in images] == list(range(len(images)))
    assert [im.get("name") for im in images] == sorted(im.get("name") for im in images)  # ids in lexical order
    for im in images:
        w, h = int(im.get("width")), int(im.get("height"))
        for b in im:
            assert b.tag == "box" and b.get("label") in qualities
            assert b.get("occluded") in ("0", "1") and int(b.get("z_order")) == 0 and b.get("source") in ("manual", "auto")
            xtl, ytl, xbr, ybr = (float(b.get(k)) for k in ("xtl", "ytl", "xbr", "ybr"))
            assert 0 <= xtl < xbr <= w + 0.01 and 0 <= ytl < ybr <= h + 0.01


def _check_label_studio(tasks: list, config_text: str, qualities) -> None:
    config = ET.fromstring(config_text)
    image_tag, rect = config.find("Image"), config.find("RectangleLabels")
    assert image_tag.get("value") == "$image" and rect.get("toName") == image_tag.get("name")
    assert [lb.get("value") for lb in rect.findall("Label")] == list(qualities)
    assert isinstance(tasks, list) and tasks
    for t in tasks:
        assert isinstance(t["data"]["image"], str)
        (pred,) = t["predictions"]
        assert isinstance(pred["model_version"], str) and 0 <= pred["score"] <= 1
        for r in pred["result"]:
            assert r["type"] == "rectanglelabels" and isinstance(r["id"], str)
            assert r["from_name"] == rect.get("name") and r["to_name"] == image_tag.get("name")
            assert isinstance(r["original_width"], int) and isinstance(r["original_height"], int)
            v = r["value"]
            assert len(v["rectanglelabels"]) == 1 and v["rectanglelabels"][0] in qualities
            assert 0 <= v["x"] and 0 <= v["y"] and v["width"] > 0 and v["height"] > 0
            assert v["x"] + v["width"] <= 100.001 and v["y"] + v["height"] <= 100.001
        assert len({r["id"] for r in pred["result"]}) == len(pred["result"])


def test_written_files_follow_each_tools_documented_import_format(farm, tmp_path):
    qualities = ("green", "mixed", "red")
    s = SelectionSettings(n=6)
    picks, seen = select_frames(farm, DATE, ScoreByFrame(), s)
    files = write_selection(picks, tmp_path / "sel", qualities, s, "stub@0", seen)
    _check_coco(json.loads(files["coco"].read_text()), len(picks))
    _check_cvat(files["cvat"].read_text(), qualities)
    _check_label_studio(json.loads(files["label_studio"].read_text()), files["label_studio_config"].read_text(),
                        qualities)
    # The checks catch a wrong file: pixel boxes where Label Studio wants percent.
    tasks = json.loads(files["label_studio"].read_text())
    r = next(r for t in tasks for r in t["predictions"][0]["result"])
    r["value"]["x"], r["value"]["width"] = 600.0, 40.0
    with pytest.raises(AssertionError):
        _check_label_studio(tasks, files["label_studio_config"].read_text(), qualities)


def test_an_empty_night_frame_set_writes_valid_empty_files(tmp_path):
    qualities = ("green", "mixed", "red")
    files = write_selection([], tmp_path / "sel", qualities, SelectionSettings(), "stub@0", 0)
    _check_coco(json.loads(files["coco"].read_text()), 0)
    _check_cvat(files["cvat"].read_text(), qualities)
    assert json.loads(files["label_studio"].read_text()) == []
