"""Pre-labels in the import formats of the labelling tools: COCO, CVAT for images 1.1, Label Studio.

Boxes are ``xyxy`` float pixels everywhere in pepperq; each writer converts once, and each reader (used to
check a written file, and to read a tool's file back) converts back:

- **COCO detection JSON** (``annotations.json``): ``bbox = [x, y, width, height]`` in pixels, categories
  ``1..K`` named by quality; a pre-label carries its ``score``. CVAT imports it too ("COCO 1.0"), as do
  Roboflow and Label Studio's converters. :func:`pepperq.detect.data.load_coco` reads it.
- **CVAT for images 1.1 XML** (``cvat_annotations.xml``): ``<annotations><version>1.1</version><meta>``
  with the task's labels, then one ``<image id name width height>`` per frame holding
  ``<box label xtl ytl xbr ybr occluded z_order source>`` (pixels, top-left / bottom-right), as
  https://docs.cvat.ai/docs/other/xml_format documents it (labels of ``<type>bbox</type>``, image ids in
  lexical order of the names). ``name`` is the image's file name as uploaded to the task.
- **Label Studio JSON tasks** (``label_studio_tasks.json``): a list of ``{"data": {"image": URL},
  "predictions": [{"model_version", "score", "result": [...]}]}``; each result is a ``rectanglelabels``
  region whose ``value`` has ``x, y, width, height`` in **percent** of ``original_width`` /
  ``original_height`` and ``rectanglelabels: [quality]``, with ``from_name`` / ``to_name`` matching the
  labelling config written beside it (``label_studio_config.xml``), as https://labelstud.io/guide/predictions
  documents pre-annotations.
"""

from __future__ import annotations

import json
import os
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = ["LabelledImage", "coco_document", "cvat_xml", "label_studio_tasks", "label_studio_config",
           "read_coco_boxes", "read_cvat_boxes", "read_label_studio_boxes", "atomic_write_text"]

#: The control and object names of the Label Studio labelling config the tasks refer to.
LS_FROM_NAME, LS_TO_NAME = "label", "image"


@dataclass(frozen=True)
class LabelledImage:
    """One image and its pre-labels: ``xyxy`` (N, 4) float px, ``quality`` (N,) int, ``score`` (N,) float."""

    file_name: str  # relative to the output folder, e.g. images/<name>.jpg
    width: int
    height: int
    xyxy: np.ndarray
    quality: np.ndarray
    score: np.ndarray
    extra: dict  # date, row, sub_region, frame, ...


def coco_document(images: Sequence[LabelledImage], qualities: Sequence[str], info: dict) -> dict:
    """A COCO detection document of the images and their pre-labels (category ids 1..K by quality)."""
    cats = [{"id": i + 1, "name": q, "supercategory": "fruit"} for i, q in enumerate(qualities)]
    out_images, anns = [], []
    for image_id, im in enumerate(images, start=1):
        out_images.append({"id": image_id, "file_name": im.file_name, "width": im.width, "height": im.height,
                           **im.extra})
        for (x1, y1, x2, y2), q, s in zip(im.xyxy.tolist(), im.quality.tolist(), im.score.tolist()):
            w, h = x2 - x1, y2 - y1
            anns.append({"id": len(anns) + 1, "image_id": image_id, "category_id": int(q) + 1,
                         "bbox": [round(x1, 2), round(y1, 2), round(w, 2), round(h, 2)],
                         "area": round(w * h, 2), "iscrowd": 0, "score": round(float(s), 4)})
    return {"info": info, "images": out_images, "annotations": anns, "categories": cats}


def cvat_xml(images: Sequence[LabelledImage], qualities: Sequence[str], task_name: str) -> str:
    """CVAT for images 1.1 XML of the images and their pre-labels (``source="auto"``)."""
    root = ET.Element("annotations")
    ET.SubElement(root, "version").text = "1.1"
    task = ET.SubElement(ET.SubElement(root, "meta"), "task")
    ET.SubElement(task, "name").text = task_name
    ET.SubElement(task, "size").text = str(len(images))
    ET.SubElement(task, "mode").text = "annotation"
    labels = ET.SubElement(task, "labels")
    for q in qualities:
        label = ET.SubElement(labels, "label")
        ET.SubElement(label, "name").text = q
        ET.SubElement(label, "type").text = "bbox"  # the documented label types: any, bbox, polygon, ...
        ET.SubElement(label, "attributes")
    # The documented image id is "the index in lexical order of images" (CVAT matches by name, then by id).
    for i, im in enumerate(sorted(images, key=lambda im: Path(im.file_name).name)):
        node = ET.SubElement(root, "image", id=str(i), name=Path(im.file_name).name, width=str(im.width),
                             height=str(im.height))
        for (x1, y1, x2, y2), q in zip(im.xyxy.tolist(), im.quality.tolist()):
            ET.SubElement(node, "box", label=qualities[int(q)], source="auto", occluded="0", z_order="0",
                          xtl=f"{x1:.2f}", ytl=f"{y1:.2f}", xbr=f"{x2:.2f}", ybr=f"{y2:.2f}")
    ET.indent(root)
    return '<?xml version="1.0" encoding="utf-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def label_studio_tasks(images: Sequence[LabelledImage], qualities: Sequence[str], url_prefix: str,
                       model_version: str) -> list[dict]:
    """Label Studio tasks: one per image, its pre-labels as one prediction of ``rectanglelabels`` in percent."""
    tasks = []
    for im in images:
        result = []
        for k, ((x1, y1, x2, y2), q, s) in enumerate(zip(im.xyxy.tolist(), im.quality.tolist(), im.score.tolist())):
            result.append({
                "id": f"p{k}", "type": "rectanglelabels", "from_name": LS_FROM_NAME, "to_name": LS_TO_NAME,
                "original_width": im.width, "original_height": im.height, "image_rotation": 0,
                "score": round(float(s), 4),
                "value": {"x": 100.0 * x1 / im.width, "y": 100.0 * y1 / im.height,
                          "width": 100.0 * (x2 - x1) / im.width, "height": 100.0 * (y2 - y1) / im.height,
                          "rotation": 0, "rectanglelabels": [qualities[int(q)]]},
            })
        score = float(np.mean(im.score)) if len(im.score) else 0.0
        tasks.append({"data": {"image": url_prefix + im.file_name, **{k: v for k, v in im.extra.items()}},
                      "predictions": [{"model_version": model_version, "score": round(score, 4), "result": result}]})
    return tasks


def label_studio_config(qualities: Sequence[str]) -> str:
    """The labelling config (XML) whose names the tasks' results use."""
    labels = "\n".join(f'    <Label value="{q}"/>' for q in qualities)
    return (f'<View>\n  <Image name="{LS_TO_NAME}" value="$image"/>\n'
            f'  <RectangleLabels name="{LS_FROM_NAME}" toName="{LS_TO_NAME}">\n{labels}\n  </RectangleLabels>\n</View>\n')


# ------------------------------------------------------------------------------------------------ readers
def read_coco_boxes(doc: dict) -> dict[str, list[tuple[str, tuple[float, float, float, float]]]]:
    """file name -> [(category name, xyxy px)] of a COCO document."""
    cats = {c["id"]: c["name"] for c in doc["categories"]}
    names = {im["id"]: Path(im["file_name"]).name for im in doc["images"]}
    out: dict[str, list] = {n: [] for n in names.values()}
    for a in doc["annotations"]:
        x, y, w, h = a["bbox"]
        out[names[a["image_id"]]].append((cats[a["category_id"]], (x, y, x + w, y + h)))
    return out


def read_cvat_boxes(text: str) -> dict[str, list[tuple[str, tuple[float, float, float, float]]]]:
    """file name -> [(label, xyxy px)] of a CVAT for images 1.1 XML document.

    Raises:
        ValueError: not a CVAT 1.1 annotations document.
    """
    root = ET.fromstring(text)
    if root.tag != "annotations" or root.findtext("version") != "1.1":
        raise ValueError("not a CVAT for images 1.1 document (<annotations><version>1.1</version>...)")
    return {im.get("name"): [(b.get("label"), tuple(float(b.get(k)) for k in ("xtl", "ytl", "xbr", "ybr")))
                             for b in im.findall("box")]
            for im in root.findall("image")}


def read_label_studio_boxes(tasks: list[dict], key: str = "predictions") -> dict[str, list[tuple[str, tuple]]]:
    """file name -> [(label, xyxy px)] of Label Studio tasks (their ``predictions``, or ``annotations``)."""
    out: dict[str, list] = {}
    for t in tasks:
        name = Path(str(t["data"]["image"]).split("?d=")[-1]).name
        boxes = out.setdefault(name, [])
        for block in t.get(key, []):
            for r in block["result"]:
                if r.get("type") != "rectanglelabels":
                    continue
                v, w, h = r["value"], r["original_width"], r["original_height"]
                x1, y1 = v["x"] * w / 100.0, v["y"] * h / 100.0
                boxes.append((v["rectanglelabels"][0], (x1, y1, x1 + v["width"] * w / 100.0,
                                                        y1 + v["height"] * h / 100.0)))
    return out


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temp file and a rename (never a half-written file)."""
    fd, tmp = tempfile.mkstemp(suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_json(path: Path, doc) -> None:
    atomic_write_text(path, json.dumps(doc, indent=1))
