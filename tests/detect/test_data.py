"""COCO import: category mapping, Roboflow quirks, and every kind of bad input is named and counted."""

import json

import cv2
import numpy as np
import pytest

from pepperq.detect.data import (
    AugmentSettings,
    CocoImportError,
    DetectionDataset,
    load_coco,
    parse_category_map,
    sanitize_boxes,
    split_samples,
)
from pepperq.types import QualityClasses

from .conftest import write_coco

Q = QualityClasses()


def test_clean_import(tiny_coco):
    js, img = tiny_coco
    samples, rep = load_coco(js, img, Q)
    assert len(samples) == 4 and rep.annotations_used == 8
    assert rep.boxes_per_quality == {"green": 3, "mixed": 2, "red": 3}
    s = samples[0]
    np.testing.assert_allclose(s.xyxy[0], [8, 10, 36, 42])
    assert s.quality.tolist() == [0, 2]
    assert not rep.skipped_annotations and not rep.skipped_images


def test_category_map_for_another_crop_and_ignored_categories(tmp_path):
    def tomato(doc):
        doc["categories"] = [{"id": 1, "name": "unripe"}, {"id": 2, "name": "flower"}, {"id": 3, "name": "ripe"}]

    js = write_coco(tmp_path, extra=tomato)
    q = QualityClasses(("ripe", "unripe"))
    samples, rep = load_coco(js, tmp_path / "images", q, parse_category_map("ripe=ripe, unripe=unripe"))
    assert rep.ignored_categories == {"flower": 2}
    assert rep.boxes_per_quality == {"ripe": 3, "unripe": 3}
    assert set(np.concatenate([s.quality for s in samples]).tolist()) == {0, 1}


def test_roboflow_dummy_supercategory_and_other_sizes(tmp_path):
    def roboflow(doc):
        doc["categories"] = [{"id": 0, "name": "peppers", "supercategory": "none"}] + [
            dict(c, supercategory="peppers") for c in doc["categories"]
        ]
        doc["images"][1]["width"], doc["images"][1]["height"] = 192, 128  # json says 2x the file's size

    js = write_coco(tmp_path, extra=roboflow)
    samples, rep = load_coco(js, tmp_path / "images", Q)
    assert rep.images_resized == 1 and rep.ignored_categories == {}
    s = [s for s in samples if s.image_id == 2][0]
    assert (s.width, s.height) == (96, 64)
    np.testing.assert_allclose(s.xyxy[0], np.array([12, 10, 40, 42]) / 2, atol=1e-4)


@pytest.mark.parametrize(
    "mutate, expect",
    [
        (lambda d: d["images"].append({"id": 99, "file_name": "nope.png", "width": 96, "height": 64}), "nope.png: image file missing"),
        (lambda d: d["annotations"].append({"id": 501, "image_id": 1, "category_id": 1, "bbox": [5, 5, 0, 10]}), "annotation 501 in img_000.png: box"),
        (lambda d: d["annotations"].append({"id": 502, "image_id": 1, "category_id": 1, "bbox": [200, 200, 10, 10]}), "annotation 502 in img_000.png: box [200.0, 200.0, 10.0, 10.0] is outside"),
        (lambda d: d["annotations"].append({"id": 503, "image_id": 77, "category_id": 1, "bbox": [5, 5, 10, 10]}), "annotation 503: unknown image id 77"),
        (lambda d: d["annotations"].append({"id": 504, "image_id": 1, "category_id": 9, "bbox": [5, 5, 10, 10]}), "annotation 504: unknown category id 9"),
        (lambda d: d["annotations"].append({"id": 505, "image_id": 1, "category_id": 1}), "annotation 505: malformed"),
    ],
    ids=["missing-image", "zero-area", "outside", "unknown-image-id", "unknown-category", "no-bbox"],
)
def test_bad_input_is_named_and_counted(tmp_path, mutate, expect):
    js = write_coco(tmp_path, extra=mutate)
    samples, rep = load_coco(js, tmp_path / "images", Q)
    msgs = rep.skipped_images + rep.skipped_annotations
    assert len(msgs) == 1 and expect in msgs[0], msgs
    assert len(samples) == 4 and rep.annotations_used == 8
    assert "skipped" in rep.summary()


def test_unreadable_image_and_clipping(tmp_path):
    def clip(doc):
        doc["annotations"][0]["bbox"] = [-5, 10, 30, 20]  # partly outside -> clipped, kept

    js = write_coco(tmp_path, extra=clip)
    (tmp_path / "images" / "img_002.png").write_bytes(b"not a png")
    samples, rep = load_coco(js, tmp_path / "images", Q)
    assert len(samples) == 3 and rep.annotations_clipped == 1
    assert any("img_002.png: image unreadable" in m for m in rep.skipped_images)
    assert sum("its image was skipped" in m for m in rep.skipped_annotations) == 2
    np.testing.assert_allclose(samples[0].xyxy[0], [0, 10, 25, 30])


@pytest.mark.parametrize("content, match", [("{", "not valid JSON"), ('{"images": []}', "annotations")],
                         ids=["bad-json", "missing-section"])
def test_unusable_file(tmp_path, content, match):
    (tmp_path / "c.json").write_text(content)
    with pytest.raises(CocoImportError, match=match):
        load_coco(tmp_path / "c.json", tmp_path, Q)


def test_category_map_to_unknown_quality(tiny_coco):
    with pytest.raises(CocoImportError, match="purple"):
        load_coco(*tiny_coco, Q, {"red": "purple"})
    with pytest.raises(ValueError, match="category=quality"):
        parse_category_map("ripe")


def test_split_is_reproducible_and_disjoint(tiny_coco):
    samples, _ = load_coco(*tiny_coco, Q)
    a = split_samples(samples, 0.25, seed=3)
    b = split_samples(samples, 0.25, seed=3)
    assert [s.image_id for s in a[1]] == [s.image_id for s in b[1]]
    assert len(a[1]) == 1 and not {s.image_id for s in a[0]} & {s.image_id for s in a[1]}


def test_sanitize_keeps_boxes_and_qualities_in_step():
    xyxy = np.array([[0, 0, 10, 10], [0, 0, 2, 10], [5, 5, 9, 9]], np.float32)
    quality = np.array([0, 1, 2])
    keep = sanitize_boxes(xyxy, quality, np.array([100, 100, 16.0]), 0.5, 2.0)
    assert keep.tolist() == [True, False, True]
    with pytest.raises(ValueError):
        sanitize_boxes(xyxy, quality[:2], np.ones(3), 0.5, 2.0)


def test_augmentation_keeps_quality_with_its_box(tiny_coco):
    """After crops/flips every remaining box still covers its own colour (quality travels with the box)."""
    samples, _ = load_coco(*tiny_coco, Q)
    aug = AugmentSettings(crop_prob=1.0, crop_scale=(0.5, 0.8), hflip_prob=0.5, brightness=0.0, contrast=0.0,
                          zoom_out_prob=0.0)
    ds = DetectionDataset(samples, "parallel", aug, seed=1)
    colours = {0: np.array([40, 170, 40]), 1: np.array([30, 140, 200]), 2: np.array([30, 30, 210])}
    n_dropped = 0
    for epoch in range(4):
        ds.epoch = epoch
        for i in range(len(ds)):
            img, t = ds[i]
            bgr = (img.permute(1, 2, 0).numpy()[:, :, ::-1] * 255)
            assert len(t["boxes"]) == len(t["quality"]) == len(t["labels"])
            n_dropped += 2 - len(t["boxes"])
            for box, q in zip(t["boxes"].numpy(), t["quality"].numpy()):
                cx, cy = int((box[0] + box[2]) / 2), int((box[1] + box[3]) / 2)
                assert np.abs(bgr[cy, cx] - colours[int(q)]).max() < 25
    assert n_dropped > 0  # crops did drop boxes, and the qualities followed


def test_multiclass_labels_are_quality_plus_one(tiny_coco):
    samples, _ = load_coco(*tiny_coco, Q)
    _, t = DetectionDataset(samples, "multiclass")[0]
    assert t["labels"].tolist() == [1, 3]
    _, t = DetectionDataset(samples, "parallel")[0]
    assert t["labels"].tolist() == [1, 1] and t["quality"].tolist() == [0, 2]


def test_crop_training_items_are_at_network_scale(tiny_coco):
    """Crop mode: a crop_px square of the frame scaled to the network's min_size; boxes keep their colour."""
    samples, _ = load_coco(*tiny_coco, Q)
    aug = AugmentSettings(scale_jitter=(1.0, 1.0), brightness=0.0, contrast=0.0, hflip_prob=0.5)
    ds = DetectionDataset(samples, "parallel", aug, seed=2, crop_px=48, network_min_size=128)  # 2x upscale
    colours = {0: np.array([40, 170, 40]), 1: np.array([30, 140, 200]), 2: np.array([30, 30, 210])}
    seen = 0
    for epoch in range(3):
        ds.epoch = epoch
        for i in range(len(ds)):
            img, t = ds[i]
            assert img.shape == (3, 48, 48)
            bgr = img.permute(1, 2, 0).numpy()[:, :, ::-1] * 255
            for box, q in zip(t["boxes"].numpy(), t["quality"].numpy()):
                assert box[2] <= 48 and box[3] <= 48
                cx, cy = int((box[0] + box[2]) / 2), int((box[1] + box[3]) / 2)
                assert np.abs(bgr[cy, cx] - colours[int(q)]).max() < 30
                seen += 1
    assert seen > 0
    with pytest.raises(ValueError, match="network_min_size"):
        DetectionDataset(samples, "parallel", crop_px=48)


def test_iscrowd_and_ignore_annotations_become_ignore_regions(tmp_path):
    def crowd(doc):
        doc["annotations"].append({"id": 900, "image_id": 1, "category_id": 1, "bbox": [60, 2, 10, 8], "iscrowd": 1})
        doc["annotations"].append({"id": 901, "image_id": 1, "category_id": 3, "bbox": [70, 2, 10, 8], "ignore": True})

    js = write_coco(tmp_path, extra=crowd)
    samples, rep = load_coco(js, tmp_path / "images", Q)
    s = [x for x in samples if x.image_id == 1][0]
    assert len(s.xyxy) == 2 and rep.annotations_ignore_regions == 2
    np.testing.assert_allclose(s.ignore_xyxy, [[60, 2, 70, 10], [70, 2, 80, 10]])
