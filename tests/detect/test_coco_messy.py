"""Real exports are messy: string numbers, black padding, Roboflow's category 0, unused categories, big frames."""

import json

import cv2
import numpy as np
import pytest
import torch
from torchvision.ops import box_iou

from pepperq.config import DetectorConfig
from pepperq.detect.data import DetectionDataset, content_box, load_coco
from pepperq.detect.inference import TorchDetector
from pepperq.detect.models import build_model
from pepperq.types import QualityClasses

from .conftest import make_image, write_coco

Q = QualityClasses()


def test_numbers_stored_as_strings_are_coerced(tmp_path):
    def stringify(doc):
        for im in doc["images"]:
            im["id"], im["width"], im["height"] = str(im["id"]), str(im["width"]), f"{im['height']}.0"
        for c in doc["categories"]:
            c["id"] = str(c["id"])
        for a in doc["annotations"]:
            a["image_id"], a["category_id"] = str(a["image_id"]), str(a["category_id"])
            a["bbox"] = [f" {v}.5" if i == 0 else str(v) for i, v in enumerate(a["bbox"])]
            a["iscrowd"] = "0"  # bool("0") is True: must not turn every box into an ignore region

    js = write_coco(tmp_path, extra=stringify)
    samples, rep = load_coco(js, tmp_path / "images", Q)
    assert rep.annotations_used == 8 and rep.annotations_ignore_regions == 0
    assert not rep.skipped_annotations and not rep.skipped_images
    s = [s for s in samples if s.image_id == 1][0]
    np.testing.assert_allclose(s.xyxy[0], [8.5, 10, 36.5, 42])  # x " 8.5", y "10", w "28", h "32"
    assert s.quality.tolist() == [0, 2]


@pytest.mark.parametrize(
    "field, value, expect",
    [
        ("bbox", [5, "abc", 10, 10], "bbox value is 'abc', not an unambiguous number"),
        ("bbox", ["1,5", 5, 10, 10], "bbox value is '1,5', not an unambiguous number"),
        ("bbox", "[5, 5, 10, 10]", "bbox is '[5, 5, 10, 10]', expected [x, y, width, height]"),
        ("bbox", [5, 5, True, 10], "bbox value is True, not a number"),
        ("image_id", "1.5", "image_id is '1.5', not a whole number"),
        ("category_id", "", "category_id is '', not an unambiguous number"),
        ("iscrowd", "maybe", "iscrowd is 'maybe', not an unambiguous number"),
    ],
    ids=["letters", "decimal-comma", "bbox-string", "bool", "fractional-id", "empty-id", "crowd-word"],
)
def test_ambiguous_numbers_are_refused_naming_the_annotation(tmp_path, field, value, expect):
    def add(doc):
        ann = {"id": 777, "image_id": 1, "category_id": 1, "bbox": [5, 5, 10, 10], "iscrowd": 0}
        ann[field] = value
        doc["annotations"].append(ann)

    js = write_coco(tmp_path, extra=add)
    samples, rep = load_coco(js, tmp_path / "images", Q)
    assert len(rep.skipped_annotations) == 1, rep.skipped_annotations
    msg = rep.skipped_annotations[0]
    assert "annotation 777" in msg and expect in msg, msg
    assert rep.annotations_used == 8  # the others are unaffected


def test_ambiguous_image_size_is_refused_naming_the_image(tmp_path):
    def bad_size(doc):
        doc["images"][0]["width"] = "96px"

    js = write_coco(tmp_path, extra=bad_size)
    samples, rep = load_coco(js, tmp_path / "images", Q)
    assert len(samples) == 3 and len(rep.skipped_images) == 1
    assert "img_000.png" in rep.skipped_images[0] and "width is '96px'" in rep.skipped_images[0]


def test_content_box_finds_letterbox_and_pillarbox():
    img = np.full((60, 100, 3), 120, np.uint8)
    img[:8] = 0
    img[52:] = 3  # JPEG-ish near-black
    img[:, 90:] = 0
    assert content_box(img) == (0, 8, 90, 52)
    assert content_box(np.full((10, 10, 3), 50, np.uint8)) == (0, 0, 10, 10)
    assert content_box(np.zeros((10, 10, 3), np.uint8)) == (0, 0, 10, 10)  # all dark: nothing to tell apart
    one_px = np.full((10, 10, 3), 50, np.uint8)
    one_px[0] = 0
    assert content_box(one_px) == (0, 0, 10, 10)  # a 1 px dark edge is not padding


def test_black_padding_boxes_inside_it_ignored_others_clipped(tmp_path):
    rng = np.random.default_rng(0)
    (tmp_path / "images").mkdir()
    # A 96x64 frame letterboxed into 96x96: 16 px black bars at top and bottom.
    frame = make_image(rng, 96, 64, [(8, 10, 36, 42)], ["green"])
    padded = np.zeros((96, 96, 3), np.uint8)
    padded[16:80] = frame
    cv2.imwrite(str(tmp_path / "images" / "p.jpg"), padded)
    anns = [
        {"id": 1, "image_id": 1, "category_id": 1, "bbox": [8, 26, 28, 32]},  # the fruit
        {"id": 2, "image_id": 1, "category_id": 1, "bbox": [40, 2, 20, 10]},  # wholly in the top bar
        {"id": 3, "image_id": 1, "category_id": 3, "bbox": [50, 70, 20, 20]},  # half in the bottom bar
    ]
    doc = {"images": [{"id": 1, "file_name": "p.jpg", "width": 96, "height": 96}], "annotations": anns,
           "categories": [{"id": 1, "name": "green"}, {"id": 3, "name": "red"}]}
    (tmp_path / "c.json").write_text(json.dumps(doc))
    samples, rep = load_coco(tmp_path / "c.json", tmp_path / "images", Q)
    assert rep.images_padded == 1 and rep.annotations_in_padding == 1 and rep.annotations_used == 2
    assert any("annotation 2" in m and "padding" in m for m in rep.skipped_annotations)
    np.testing.assert_allclose(samples[0].xyxy, [[8, 26, 36, 58], [50, 70, 70, 80]])
    assert rep.annotations_clipped == 1


def test_roboflow_category_zero_and_unused_categories_are_ignored_and_counted(tmp_path):
    def roboflow(doc):
        doc["categories"] = [{"id": 0, "name": "peppers", "supercategory": "none"}] + [
            dict(c, supercategory="peppers") for c in doc["categories"]
        ] + [{"id": 4, "name": "leaf", "supercategory": "peppers"}]
        doc["annotations"] += [
            {"id": 900, "image_id": 1, "category_id": 0, "bbox": [1, 1, 10, 10]},
            {"id": 901, "image_id": 1, "category_id": 4, "bbox": [1, 1, 10, 10]},
            {"id": 902, "image_id": 2, "category_id": 4, "bbox": [1, 1, 10, 10]},
        ]

    js = write_coco(tmp_path, extra=roboflow)
    samples, rep = load_coco(js, tmp_path / "images", Q)
    assert rep.super_categories == ["peppers"]
    assert rep.ignored_categories == {"peppers": 1, "leaf": 2}
    assert rep.annotations_used == 8 and not rep.skipped_annotations
    assert rep.to_dict()["super_categories"] == ["peppers"]


def test_category_zero_that_is_a_real_class_is_kept(tmp_path):
    def zero_based(doc):
        for c in doc["categories"]:
            c["id"] -= 1
        for a in doc["annotations"]:
            a["category_id"] -= 1

    js = write_coco(tmp_path, extra=zero_based)
    samples, rep = load_coco(js, tmp_path / "images", Q)
    assert rep.super_categories == [] and rep.annotations_used == 8
    assert rep.boxes_per_quality == {"green": 3, "mixed": 2, "red": 3}


@pytest.mark.parametrize("size", [(1280, 720), (1920, 1080)], ids=["1280x720", "1920x1080"])
def test_large_frames_import_and_crop_train(tmp_path, size):
    w, h = size
    rng = np.random.default_rng(1)
    (tmp_path / "images").mkdir()
    box = (w // 2, h // 2, w // 2 + w // 12, h // 2 + w // 12)
    cv2.imwrite(str(tmp_path / "images" / "big.jpg"), make_image(rng, w, h, [box], ["red"]))
    doc = {"images": [{"id": 1, "file_name": "big.jpg", "width": w, "height": h}],
           "annotations": [{"id": 1, "image_id": 1, "category_id": 3,
                            "bbox": [box[0], box[1], box[2] - box[0], box[3] - box[1]]}],
           "categories": [{"id": 3, "name": "red"}]}
    (tmp_path / "c.json").write_text(json.dumps(doc))
    samples, rep = load_coco(tmp_path / "c.json", tmp_path / "images", Q)
    assert (samples[0].width, samples[0].height) == (w, h)
    cfg = DetectorConfig(variant="parallel", backbone="tiny_fpn", min_size=64, max_size=96)
    model = build_model(cfg)
    # Crop training must show fruit at the scale the R-CNN transform gives the whole frame at inference
    # (16:9 frames hit max_size first: 1920x1080 -> 96x54 here, not 114x64).
    full = torch.from_numpy(cv2.imread(str(samples[0].path))[:, :, ::-1].copy()).permute(2, 0, 1).float() / 255
    model.eval()
    inference_scale = model.transform([full])[0].image_sizes[0][1] / w
    ds = DetectionDataset(samples, "parallel", crop_px=128, network_min_size=64, network_max_size=96)
    img, target = ds[0]  # no augmentation: no scale jitter; a 128 px crop holds the whole scaled frame
    assert img.shape == (3, 128, 128)
    np.testing.assert_allclose(target["boxes"].numpy(), [np.array(box) * inference_scale], atol=0.6)
    ds = DetectionDataset(samples, "parallel", crop_px=48, network_min_size=64, network_max_size=96)
    img, target = ds[0]
    model = build_model(cfg)
    model.transform.min_size, model.transform.max_size = (48,), 48
    model.train()
    losses = model([img], [target])
    assert all(torch.isfinite(v) for v in losses.values())


def test_boxes_scale_back_to_large_frames():
    """The R-CNN transform resizes the input; detections must come back in the frame's own pixels."""
    cfg = DetectorConfig(variant="parallel", backbone="tiny_fpn", min_size=64, max_size=128, score_threshold=0.0)
    torch.manual_seed(0)
    det = TorchDetector(build_model(cfg), cfg, "t", "0", num_threads=1)
    rng = np.random.default_rng(0)
    small = make_image(rng, 128, 72, [(40, 20, 70, 50)], ["red"])
    big = cv2.resize(small, (1280, 720), interpolation=cv2.INTER_NEAREST)  # 10x, same network input
    d_small, d_big = det.detect_batch([small, big])
    assert len(d_small) > 0 and len(d_small) == len(d_big)
    # An untrained model's near-tied low scores may reorder the tail (the 100-box cap cuts it):
    # match each of the 10 best scaled boxes to its twin.
    top = torch.from_numpy(d_small.xyxy[:10].copy())
    iou = box_iou(top * 10, torch.from_numpy(d_big.xyxy.copy())).max(dim=1).values
    assert (iou > 0.97).all(), iou
    unscaled = box_iou(top, torch.from_numpy(d_big.xyxy.copy())).max(dim=1).values
    assert (unscaled < 0.5).float().mean() > 0.5  # not scaled back, they would sit at the small frame's pixels
    assert d_big.xyxy[:, [0, 2]].max() <= 1280 and d_big.xyxy[:, [1, 3]].max() <= 720
