"""Tiny synthetic COCO datasets (coloured rectangles) for the detector tests."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

#: BGR colours of the three pepper qualities in the synthetic images.
COLOURS = {"green": (40, 170, 40), "mixed": (30, 140, 200), "red": (30, 30, 210)}


def make_image(rng: np.random.Generator, w: int, h: int, boxes, names) -> np.ndarray:
    img = np.full((h, w, 3), (60, 90, 60), np.uint8)
    img = np.clip(img + rng.normal(0, 6, img.shape), 0, 255).astype(np.uint8)
    for (x1, y1, x2, y2), n in zip(boxes, names):
        cv2.rectangle(img, (int(x1), int(y1)), (int(x2) - 1, int(y2) - 1), COLOURS[n], -1)
    return img


def write_coco(folder: Path, n_images: int = 4, w: int = 96, h: int = 64, seed: int = 0, extra=None) -> Path:
    """Write ``folder/images/*.png`` and ``folder/coco.json``; returns the json path."""
    rng = np.random.default_rng(seed)
    (folder / "images").mkdir(parents=True, exist_ok=True)
    cats = [{"id": 1, "name": "green"}, {"id": 2, "name": "mixed"}, {"id": 3, "name": "red"}]
    images, anns = [], []
    for i in range(n_images):
        names = [["green", "red"], ["mixed", "red"], ["green", "mixed"], ["red", "green"]][i % 4]
        boxes = [(8 + 4 * (i % 3), 10, 36 + 4 * (i % 3), 42), (54, 18 + 2 * (i % 4), 84, 52 + 2 * (i % 4))]
        img = make_image(rng, w, h, boxes, names)
        fname = f"img_{i:03d}.png"
        cv2.imwrite(str(folder / "images" / fname), img)
        images.append({"id": i + 1, "file_name": fname, "width": w, "height": h})
        for b, n in zip(boxes, names):
            anns.append({"id": len(anns) + 1, "image_id": i + 1, "category_id": [c["id"] for c in cats if c["name"] == n][0],
                         "bbox": [b[0], b[1], b[2] - b[0], b[3] - b[1]], "area": (b[2] - b[0]) * (b[3] - b[1]),
                         "iscrowd": 0})
    doc = {"images": images, "annotations": anns, "categories": cats}
    if extra:
        extra(doc)
    path = folder / "coco.json"
    path.write_text(json.dumps(doc))
    return path


@pytest.fixture
def tiny_coco(tmp_path) -> tuple[Path, Path]:
    return write_coco(tmp_path), tmp_path / "images"


@pytest.fixture(autouse=True)
def _torch_settings():
    torch.set_flush_denormal(True)
    torch.manual_seed(0)
    yield
