"""COCO detection import (CVAT, Roboflow, Label Studio exports) and the training dataset.

Quality comes from the category *name* through a mapping (e.g. ``ripe -> red``, or the identity
when category names are already quality names). Categories that map to nothing (e.g. ``flower``)
are ignored and counted. Bad input — a missing or unreadable image, a box of zero area or outside
its image, an annotation naming an unknown image or category — is skipped with a message naming the
file and the annotation, and every skip is counted in the :class:`ImportReport`; nothing is dropped
silently.

Messy real exports:

- Numbers stored as strings (``"12.5"``, ``"3"``, ``"0"`` for ``iscrowd``) are coerced when they hold
  exactly one plain decimal number; anything ambiguous (``"abc"``, ``"1,5"``, ``"3.5"`` as an id, a bool,
  a bbox given as one string) is refused: that annotation (or image) is skipped with a message naming
  its id, field and value.
- Black padding (letterbox/pillarbox bars, see :func:`content_box`, found when images are decoded):
  images are kept as they are (inference sees the same bars), an annotation lying wholly in the
  padding is skipped and counted (``annotations_in_padding``), and others are clipped to the content.
- Roboflow's category 0, the super-category of the real ones, is ignored (``super_categories``);
  annotations of categories that map to no quality are ignored and counted per name.
- Any image size works: boxes stay in the file's own pixels; the detector's transform and the crop
  training (see :class:`DetectionDataset`) scale to the network's input size.
"""

from __future__ import annotations

import json
import logging
import math
import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import cv2
import numpy as np
import torch

from pepperq.config import DetectorVariant
from pepperq.detect.classes import resolve_category
from pepperq.types import QualityClasses

__all__ = [
    "CocoImportError",
    "ImportReport",
    "Sample",
    "load_coco",
    "parse_category_map",
    "split_samples",
    "DetectionDataset",
    "AugmentSettings",
    "sanitize_boxes",
    "collate",
]

log = logging.getLogger(__name__)

#: Each skip is logged at WARNING up to this many times per import; all are kept in the report.
_MAX_LOGGED = 20


class CocoImportError(ValueError):
    """The COCO file itself cannot be used (missing, not JSON, missing sections, no usable images)."""


@dataclass(frozen=True)
class Sample:
    """One image with its fruit boxes.

    Attributes:
        path: image file.
        image_id: the COCO image id.
        width, height: image size in px (the file's real size).
        xyxy: (N, 4) float32 boxes, px.
        quality: (N,) int64 quality index per box.
        juvenile: (N,) bool, from an annotation key (or CVAT attribute) ``juvenile`` when present.
        ignore_xyxy: (G, 4) float32 ignore regions: annotations with ``iscrowd: 1`` or ``ignore: true``
            (e.g. fruit too hidden to annotate). Not training targets; evaluation neither rewards nor
            penalises detections on them.
    """

    path: Path
    image_id: int
    width: int
    height: int
    xyxy: np.ndarray
    quality: np.ndarray
    juvenile: np.ndarray
    ignore_xyxy: np.ndarray = field(default_factory=lambda: np.zeros((0, 4), np.float32))


@dataclass
class ImportReport:
    """What an import used and what it skipped, and why."""

    images_total: int = 0
    images_used: int = 0
    annotations_total: int = 0
    annotations_used: int = 0
    annotations_clipped: int = 0
    annotations_ignore_regions: int = 0
    images_resized: int = 0
    #: images with a solid black border (letterbox padding) and annotations lying wholly inside one.
    images_padded: int = 0
    annotations_in_padding: int = 0
    #: category names ignored as Roboflow's category-0 super-category.
    super_categories: list[str] = field(default_factory=list)
    #: category name -> number of annotations ignored because it maps to no quality.
    ignored_categories: dict[str, int] = field(default_factory=dict)
    #: quality name -> number of boxes used.
    boxes_per_quality: dict[str, int] = field(default_factory=dict)
    #: the data's category names (super-category aside) -> number of annotations naming them.
    categories: dict[str, int] = field(default_factory=dict)
    #: category name -> the quality it was taken as (by the map or by name), for categories that map.
    category_map: dict[str, str] = field(default_factory=dict)
    skipped_images: list[str] = field(default_factory=list)
    skipped_annotations: list[str] = field(default_factory=list)

    def summary(self) -> str:
        ignored = sum(self.ignored_categories.values())
        return (
            f"{self.images_used}/{self.images_total} images, {self.annotations_used}/{self.annotations_total} "
            f"annotations used; skipped {len(self.skipped_images)} images and {len(self.skipped_annotations)} "
            f"annotations; ignored {ignored} annotations of unmapped categories {self.ignored_categories}; "
            f"clipped {self.annotations_clipped} boxes to their image; {self.annotations_ignore_regions} ignore "
            f"regions (iscrowd/ignore); boxes per quality {self.boxes_per_quality}"
        )

    def to_dict(self) -> dict:
        return {
            "images_total": self.images_total,
            "images_used": self.images_used,
            "annotations_total": self.annotations_total,
            "annotations_used": self.annotations_used,
            "annotations_clipped": self.annotations_clipped,
            "annotations_ignore_regions": self.annotations_ignore_regions,
            "images_resized": self.images_resized,
            "images_padded": self.images_padded,
            "annotations_in_padding": self.annotations_in_padding,
            "super_categories": list(self.super_categories),
            "ignored_categories": dict(self.ignored_categories),
            "boxes_per_quality": dict(self.boxes_per_quality),
            "categories": dict(self.categories),
            "category_map": dict(self.category_map),
            "skipped_images": list(self.skipped_images),
            "skipped_annotations": list(self.skipped_annotations),
        }


def parse_category_map(text: str | None) -> dict[str, str]:
    """Parse ``"ripe=red,unripe=green"`` into ``{"ripe": "red", "unripe": "green"}``.

    Raises:
        ValueError: an item is not ``category=quality``.
    """
    out: dict[str, str] = {}
    if not text:
        return out
    for item in text.split(","):
        item = item.strip()
        if not item:
            continue
        if item.count("=") != 1:
            raise ValueError(f"category map item {item!r} must look like category=quality")
        cat, q = (s.strip() for s in item.split("="))
        if not cat or not q:
            raise ValueError(f"category map item {item!r} must look like category=quality")
        out[cat] = q
    return out


def _skip(report_list: list[str], message: str) -> None:
    if len(report_list) < _MAX_LOGGED:
        log.warning("%s", message)
    elif len(report_list) == _MAX_LOGGED:
        log.warning("further skip messages are not logged; see the import report")
    report_list.append(message)


def content_box(bgr: np.ndarray, max_level: int = 10, min_pad_px: int = 2) -> tuple[int, int, int, int]:
    """The image content inside a solid black border (letterbox/pillarbox padding added by exporters).

    A border row/column is padding when every pixel in it is at most ``max_level`` in all channels
    (JPEG keeps black bars at 0-few). Borders thinner than ``min_pad_px`` are not padding.

    Args:
        bgr: (H, W, 3) uint8 image.

    Returns:
        (x0, y0, x1, y1) px, the content rectangle; the whole image when there is no padding or the
        image is entirely dark (nothing to tell padding from content).
    """
    h, w = bgr.shape[:2]
    dark = bgr.max(axis=2) <= max_level if bgr.ndim == 3 else bgr <= max_level
    rows, cols = dark.all(axis=1), dark.all(axis=0)
    if rows.all():
        return 0, 0, w, h
    y0, y1 = int(np.argmin(rows)), h - int(np.argmin(rows[::-1]))
    x0, x1 = int(np.argmin(cols)), w - int(np.argmin(cols[::-1]))
    y0, x0 = (y0 if y0 >= min_pad_px else 0), (x0 if x0 >= min_pad_px else 0)
    y1, x1 = (y1 if h - y1 >= min_pad_px else h), (x1 if w - x1 >= min_pad_px else w)
    return x0, y0, x1, y1


class _BadNumber(ValueError):
    """A COCO field that is not unambiguously a number (the message says which field and its value)."""


#: A plain decimal number, as exporters write numbers they stored as strings ("12.5", "3", "-1e2").
_NUMBER_RE = re.compile(r"[+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?")


def _number(value: object, what: str) -> float:
    """A COCO number: int/float, or a string holding exactly one plain decimal number.

    Refused (ambiguous): bools, ``"1,5"`` (decimal comma or two numbers?), ``"abc"``, ``""``, lists.

    Raises:
        _BadNumber: naming ``what`` and the value.
    """
    if isinstance(value, bool):
        raise _BadNumber(f"{what} is {value!r}, not a number")
    if isinstance(value, (int, float)):
        return float(value)
    if isinstance(value, str) and _NUMBER_RE.fullmatch(value.strip()):
        return float(value)
    raise _BadNumber(f"{what} is {value!r}, not an unambiguous number")


def _integer(value: object, what: str) -> int:
    """A COCO id or size: a whole number (``3``, ``3.0``, ``"3"``); ``3.5`` or ``"3.5"`` is refused."""
    v = _number(value, what)
    if not v.is_integer():
        raise _BadNumber(f"{what} is {value!r}, not a whole number")
    return int(v)


def _flag(value: object, what: str) -> bool:
    """A COCO 0/1 flag (``iscrowd``, ``ignore``): 0/1, true/false, or those as strings (``"0"`` is False)."""
    if isinstance(value, str) and value.strip().lower() in ("true", "false"):
        return value.strip().lower() == "true"
    if isinstance(value, bool):
        return value
    v = _number(value, what)
    if v not in (0.0, 1.0):
        raise _BadNumber(f"{what} is {value!r}, expected 0 or 1")
    return v == 1.0


def load_coco(
    json_path: str | Path,
    images_dir: str | Path,
    qualities: QualityClasses,
    category_map: Mapping[str, str] | None = None,
    check_images: bool = True,
) -> tuple[list[Sample], ImportReport]:
    """Read a COCO detection file into :class:`Sample` s with quality labels.

    Args:
        json_path: the COCO json (``images``, ``annotations``, ``categories``).
        images_dir: folder the images' ``file_name`` s are relative to.
        qualities: the quality classes.
        category_map: category name -> quality name. Categories not in the map whose name is a
            quality name map to themselves; all others are ignored (and counted). Names differing
            from a map key or a quality only in case match, with a warning (see
            :func:`pepperq.detect.classes.resolve_category`).
        check_images: decode every image to detect unreadable files and real sizes (slower, safer).

    Returns:
        (samples, report): one sample per usable image (images with no fruit are kept as negatives).

    Raises:
        CocoImportError: the json is missing or malformed, the map names an unknown quality, or no
            image is usable.
    """
    json_path, images_dir = Path(json_path), Path(images_dir)
    doc = _read_coco(json_path, images_dir)
    cats = _categories(doc["categories"], json_path, qualities, dict(category_map or {}))
    report = ImportReport(images_total=len(doc["images"]), annotations_total=len(doc["annotations"]),
                          super_categories=cats.super_categories)
    images: dict[int, dict] = {}
    for entry in doc["images"]:
        image = _image_entry(entry, json_path, images_dir, check_images, report, images)
        if image is not None:
            images[image["id"]] = image
    counts = _add_annotations(doc, images, cats, qualities, json_path, report)
    samples = [_sample(iid, im) for iid, im in images.items()]
    _finish_report(report, samples, counts, cats, qualities)
    if counts.ignored:
        log.info("ignored annotations of categories that map to no quality: %s", dict(counts.ignored))
    if not samples:
        raise CocoImportError(f"{json_path}: no usable image ({len(report.skipped_images)} skipped)")
    log.info("%s: %s", json_path, report.summary())
    return samples, report


def _read_coco(json_path: Path, images_dir: Path) -> dict:
    """The COCO document, checked for its three list sections (and the image folder for existence).

    Raises:
        CocoImportError: the file is missing or not JSON, a section is missing, or the folder is.
    """
    try:
        doc = json.loads(json_path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CocoImportError(f"{json_path}: COCO file not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CocoImportError(f"{json_path}: not valid JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise CocoImportError(f"{json_path}: expected a JSON object with images/annotations/categories")
    for key in ("images", "annotations", "categories"):
        if not isinstance(doc.get(key), list):
            raise CocoImportError(f"{json_path}: missing or non-list '{key}' section")
    if not images_dir.is_dir():
        raise CocoImportError(f"{images_dir}: image folder not found")
    return doc


@dataclass
class _Categories:
    """The COCO categories resolved: quality index (``None``: ignored) and name per id, and the real ones."""

    quality: dict[int, int | None]
    name: dict[int, str]
    #: Category ids that label fruit or other things, i.e. all but a Roboflow super-category 0.
    real: dict[int, str]
    super_categories: list[str]


def _categories(categories: list, json_path: Path, qualities: QualityClasses, cmap: dict[str, str]) -> _Categories:
    """Map every category to a quality (``cmap`` first, then the quality names) and find a super-category 0.

    Raises:
        CocoImportError: the map names an unknown quality, or a category is malformed.
    """
    bad = sorted({q for q in cmap.values() if q not in qualities.names})
    if bad:
        raise CocoImportError(f"category map names unknown quality {bad}; expected some of {list(qualities.names)}")
    cat_quality: dict[int, int | None] = {}
    cat_name: dict[int, str] = {}
    for c in categories:
        try:
            cid, name = _integer(c["id"], "category id"), str(c["name"])
        except (KeyError, TypeError, ValueError) as exc:
            raise CocoImportError(f"{json_path}: malformed category {c!r}: {exc}") from None
        cat_name[cid] = name
        q = resolve_category(name, cmap, qualities.names, str(json_path))
        cat_quality[cid] = None if q is None else qualities.index(q)
    # Roboflow adds a category 0 that is the super-category of the real ones; it labels no fruit.
    parents = {str(c.get("supercategory")) for c in categories if isinstance(c, dict) and c.get("supercategory")}
    super_categories = [cat_name[0]] if 0 in cat_name and cat_name[0] in parents and cat_name[0] not in cmap else []
    if super_categories:
        cat_quality[0] = None
        log.info("%s: category 0 %r is the super-category of the others; ignored", json_path, cat_name[0])
    real = {cid: n for cid, n in cat_name.items() if not (super_categories and cid == 0)}
    return _Categories(cat_quality, cat_name, real, super_categories)


def _image_path(images_dir: Path, fname: str) -> Path | None:
    """The image file of a ``file_name``, or ``None`` when missing."""
    path = images_dir / fname
    if path.is_file():
        return path
    # Roboflow and Label Studio sometimes keep a folder prefix in file_name; try the bare name.
    alt = images_dir / Path(fname).name
    return alt if alt.is_file() else None


def _image_entry(im: object, json_path: Path, images_dir: Path, check_images: bool, report: ImportReport,
                 images: dict[int, dict]) -> dict | None:
    """One COCO image entry as the import's working record, or ``None`` (skipped, with the reason in ``report``).

    The record holds its file, real size, the json-to-file scale, the content box inside black padding,
    and empty lists the annotations fill.
    """
    try:
        iid, fname = _integer(im["id"], "id"), str(im["file_name"])
        w, h = _integer(im.get("width", 0) or 0, "width"), _integer(im.get("height", 0) or 0, "height")
    except _BadNumber as exc:
        _skip(report.skipped_images, f"{json_path}: image {im.get('file_name', '?')}: {exc}")
        return None
    except (KeyError, TypeError, ValueError, AttributeError):
        _skip(report.skipped_images, f"{json_path}: malformed image entry {im!r}")
        return None
    if iid in images:
        _skip(report.skipped_images, f"{json_path}: duplicate image id {iid} ({fname})")
        return None
    path = _image_path(images_dir, fname)
    if path is None:
        _skip(report.skipped_images, f"{images_dir / fname}: image file missing (image id {iid})")
        return None
    real_wh = (w, h)
    content = None
    if check_images:
        arr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if arr is None:
            _skip(report.skipped_images, f"{path}: image unreadable (image id {iid})")
            return None
        real_wh = (arr.shape[1], arr.shape[0])
        content = content_box(arr)
        if content != (0, 0, *real_wh):
            report.images_padded += 1
            log.info("%s: black padding around the content %s; boxes are clipped to it", path, content)
    if real_wh[0] <= 0 or real_wh[1] <= 0:
        _skip(report.skipped_images, f"{path}: image size unknown (no width/height, image id {iid})")
        return None
    scale = (1.0, 1.0)
    if w > 0 and h > 0 and (w, h) != real_wh:
        report.images_resized += 1
        log.warning("%s: json says %dx%d but the file is %dx%d; boxes are rescaled", path, w, h, *real_wh)
        scale = (real_wh[0] / w, real_wh[1] / h)
    return {"id": iid, "path": path, "wh": real_wh, "scale": scale, "content": content or (0, 0, *real_wh),
            "boxes": [], "quality": [], "juvenile": [], "ignore": []}


@dataclass
class _AnnotationCounts:
    """Per-name tallies of the annotations read: ignored categories, used boxes per quality, every category."""

    ignored: Counter = field(default_factory=Counter)
    per_quality: Counter = field(default_factory=Counter)
    categories: Counter = field(default_factory=Counter)


def _annotation_fields(ann: object, where: str, report: ImportReport):
    """An annotation's ``(image id, category id, (x, y, w, h), crowd)``, or ``None`` (skipped, reason in ``report``)."""
    try:
        iid, cid = _integer(ann["image_id"], "image_id"), _integer(ann["category_id"], "category_id")
        if not isinstance(ann["bbox"], (list, tuple)) or len(ann["bbox"]) != 4:
            raise _BadNumber(f"bbox is {ann['bbox']!r}, expected [x, y, width, height]")
        x, y, bw, bh = (_number(v, "bbox value") for v in ann["bbox"])
        crowd = _flag(ann.get("iscrowd", 0), "iscrowd") or _flag(ann.get("ignore", False), "ignore")
    except _BadNumber as exc:
        _skip(report.skipped_annotations, f"{where}: {exc}; annotation not used")
        return None
    except (KeyError, TypeError, ValueError):
        _skip(report.skipped_annotations, f"{where}: malformed (needs image_id, category_id, bbox [x,y,w,h])")
        return None
    return iid, cid, (x, y, bw, bh), crowd


def _clip_box(xywh: tuple[float, float, float, float], im: dict, where: str,
              report: ImportReport) -> tuple[float, float, float, float] | None:
    """A COCO box scaled to the image file and clipped to the image and its content, as ``xyxy`` px.

    Returns ``None`` (skipped, reason in ``report``) for a box of zero area, outside the image, or in
    the black padding.
    """
    x, y, bw, bh = xywh
    if not all(math.isfinite(v) for v in (x, y, bw, bh)) or bw <= 0 or bh <= 0:
        _skip(report.skipped_annotations, f"{where} in {im['path'].name}: box {[x, y, bw, bh]} has zero area")
        return None
    sx, sy = im["scale"]
    x1, y1, x2, y2 = x * sx, y * sy, (x + bw) * sx, (y + bh) * sy
    w, h = im["wh"]
    cx1, cy1, cx2, cy2 = max(x1, 0.0), max(y1, 0.0), min(x2, float(w)), min(y2, float(h))
    if cx2 - cx1 < 1.0 or cy2 - cy1 < 1.0:
        _skip(report.skipped_annotations, f"{where} in {im['path'].name}: box {[x, y, bw, bh]} is outside the {w}x{h} image")
        return None
    px1, py1, px2, py2 = im["content"]
    if min(cx2, px2) - max(cx1, px1) < 1.0 or min(cy2, py2) - max(cy1, py1) < 1.0:
        report.annotations_in_padding += 1
        _skip(report.skipped_annotations, f"{where} in {im['path'].name}: box {[x, y, bw, bh]} lies in the black "
              f"padding, outside the image content {list(im['content'])}")
        return None
    clipped = (max(cx1, px1), max(cy1, py1), min(cx2, px2), min(cy2, py2))
    if clipped != (x1, y1, x2, y2):
        report.annotations_clipped += 1
    return clipped


def _add_annotations(doc: dict, images: dict[int, dict], cats: _Categories, qualities: QualityClasses,
                     json_path: Path, report: ImportReport) -> _AnnotationCounts:
    """Add every usable annotation to its image's record (a box with its quality, or an ignore region)."""
    counts = _AnnotationCounts(categories=Counter({n: 0 for n in cats.real.values()}))
    seen_ids: set[str] = set()
    for ann in doc["annotations"]:
        aid = ann.get("id", "?") if isinstance(ann, dict) else "?"
        where = f"{json_path}: annotation {aid}"
        # A repeated annotation id is a duplicated export row: using both would count the fruit twice.
        if aid != "?":
            key = str(aid).strip()
            if key in seen_ids:
                _skip(report.skipped_annotations, f"{where}: duplicate annotation id {key}; the first one is used")
                continue
            seen_ids.add(key)
        fields = _annotation_fields(ann, where, report)
        if fields is None:
            continue
        iid, cid, xywh, crowd = fields
        if cid not in cats.quality:
            _skip(report.skipped_annotations, f"{where}: unknown category id {cid}")
            continue
        if cid in cats.real:
            counts.categories[cats.real[cid]] += 1
        if cats.quality[cid] is None:
            counts.ignored[cats.name[cid]] += 1
            continue
        if iid not in images:
            known = any(str(im.get("id")).strip() == str(iid) for im in doc["images"] if isinstance(im, dict))
            reason = "its image was skipped" if known else f"unknown image id {iid}"
            _skip(report.skipped_annotations, f"{where}: {reason}")
            continue
        im = images[iid]
        box = _clip_box(xywh, im, where, report)
        if box is None:
            continue
        if crowd:
            im["ignore"].append(box)
            report.annotations_ignore_regions += 1
            continue
        attrs = ann.get("attributes") if isinstance(ann.get("attributes"), dict) else {}
        im["boxes"].append(box)
        im["quality"].append(cats.quality[cid])
        im["juvenile"].append(bool(ann.get("juvenile", attrs.get("juvenile", False))))
        counts.per_quality[qualities.name(cats.quality[cid])] += 1
        report.annotations_used += 1
    return counts


def _sample(iid: int, im: dict) -> Sample:
    """The :class:`Sample` of one image record."""
    return Sample(
        path=im["path"],
        image_id=iid,
        width=im["wh"][0],
        height=im["wh"][1],
        xyxy=np.asarray(im["boxes"], np.float32).reshape(-1, 4),
        quality=np.asarray(im["quality"], np.int64),
        juvenile=np.asarray(im["juvenile"], bool),
        ignore_xyxy=np.asarray(im["ignore"], np.float32).reshape(-1, 4),
    )


def _finish_report(report: ImportReport, samples: list[Sample], counts: _AnnotationCounts, cats: _Categories,
                   qualities: QualityClasses) -> None:
    """Fill the report's totals: images used, ignored categories, boxes per quality, the category map used."""
    report.images_used = len(samples)
    report.ignored_categories = dict(counts.ignored)
    report.boxes_per_quality = {q: counts.per_quality.get(q, 0) for q in qualities.names}
    report.categories = dict(counts.categories)
    report.category_map = {cats.real[cid]: qualities.name(q) for cid, q in cats.quality.items()
                           if q is not None and cid in cats.real}


def split_samples(samples: Sequence[Sample], val_fraction: float, seed: int) -> tuple[list[Sample], list[Sample]]:
    """Split samples into (train, val) reproducibly; ``val_fraction`` 0 gives an empty val set.

    Raises:
        ValueError: ``val_fraction`` outside [0, 0.9].
    """
    if not 0.0 <= val_fraction <= 0.9:
        raise ValueError(f"val_fraction must be in [0, 0.9], got {val_fraction}")
    order = np.random.default_rng(seed).permutation(len(samples))
    n_val = int(round(len(samples) * val_fraction))
    if val_fraction > 0 and len(samples) > 1:
        n_val = max(n_val, 1)
    val = [samples[i] for i in sorted(order[:n_val])]
    train = [samples[i] for i in sorted(order[n_val:])]
    return train, val


def sanitize_boxes(
    xyxy: np.ndarray, quality: np.ndarray, original_area: np.ndarray, min_visible: float, min_side_px: float
) -> np.ndarray:
    """Boolean keep-mask over boxes after an augmentation cropped them.

    The same mask must index boxes, labels *and* qualities (the trap a prototype hit: dropping boxes
    but not qualities puts them out of step).

    Args:
        xyxy: (N, 4) boxes after cropping/clipping, px.
        quality: (N,) quality labels (only its length is checked).
        original_area: (N,) areas before the crop, px^2.
        min_visible: keep a box whose remaining area is at least this fraction of the original.
        min_side_px: and whose sides are at least this long.

    Returns:
        (N,) bool mask.
    """
    if len(quality) != len(xyxy) or len(original_area) != len(xyxy):
        raise ValueError(f"boxes ({len(xyxy)}), qualities ({len(quality)}) and areas ({len(original_area)}) differ")
    w = xyxy[:, 2] - xyxy[:, 0]
    h = xyxy[:, 3] - xyxy[:, 1]
    area = np.clip(w, 0, None) * np.clip(h, 0, None)
    return (w >= min_side_px) & (h >= min_side_px) & (area >= min_visible * np.maximum(original_area, 1e-6))


@dataclass(frozen=True)
class AugmentSettings:
    """Quality-safe augmentation: geometry and brightness/contrast only — no hue shift (colour *is* the quality).

    Attributes:
        hflip_prob: probability of a horizontal flip.
        crop_prob: probability of a random crop (a scale jitter: the network input size is fixed,
            so a crop of ``crop_scale`` of each side zooms in).
        crop_scale: (min, max) kept fraction of each side.
        zoom_out_prob: probability of shrinking the image onto a padded canvas (zoom out).
        zoom_out_max: largest canvas/image side ratio.
        brightness: max absolute brightness change (fraction of 255).
        contrast: max relative contrast change.
        min_visible: a cropped box is kept if at least this fraction of it remains.
        scale_jitter: (min, max) extra scale factor in crop training (see :class:`DetectionDataset`).
        vflip_prob: probability of a vertical flip (fruit hang every way up in a photo; off by default).
        saturation: max relative saturation change (real cameras and light differ; 0 = off).
        hue_deg: max hue shift, degrees of the 360 degree wheel. Kept small (a few degrees) because
            colour *is* the quality: green, orange-ish mixed and red sit 30-90 degrees apart.
        white_balance: max relative gain per colour channel (a camera's white balance; 0 = off).
        blur_prob: probability of a Gaussian blur (sigma 0.5-1.5 px: focus and motion).
        noise_std: max sensor-noise standard deviation, fraction of 255 (0 = off).

    The photometric options after ``contrast`` default to off and draw random numbers only when on,
    so earlier settings give the same augmented images as before.
    """

    hflip_prob: float = 0.5
    crop_prob: float = 0.5
    crop_scale: tuple[float, float] = (0.6, 1.0)
    zoom_out_prob: float = 0.2
    zoom_out_max: float = 1.5
    brightness: float = 0.15
    contrast: float = 0.25
    min_visible: float = 0.5
    scale_jitter: tuple[float, float] = (0.8, 1.25)
    vflip_prob: float = 0.0
    saturation: float = 0.0
    hue_deg: float = 0.0
    white_balance: float = 0.0
    blur_prob: float = 0.0
    noise_std: float = 0.0


class DetectionDataset(torch.utils.data.Dataset):
    """Images and targets for torchvision detection models.

    Item: ``(image, target)`` with image a float32 (3, H, W) RGB tensor in [0, 1] and target
    ``{"boxes": (N, 4) float32, "labels": (N,) int64, "quality": (N,) int64}``. ``labels`` is 1 for
    Parallel-FRCNN and quality + 1 for MultiClass-FRCNN.

    Args:
        samples: from :func:`load_coco`.
        variant: "parallel" or "multiclass".
        augment: settings, or ``None`` for none (validation).
        seed: base seed; item ``i`` of epoch ``e`` draws from ``(seed, e, i)`` (set :attr:`epoch`).
        crop_px: crop training: each item is the image scaled to the network's input scale
            (shorter side ``network_min_size``, times a random ``scale_jitter``) and then a random
            ``crop_px`` x ``crop_px`` window of it. The detector is fully convolutional, so a crop
            costs a fraction of a full frame while fruit keep the scale they have at inference.
            The model's transform must then not resize (see ``pepperq.detect.train``).
        network_min_size: the model's ``min_size`` (px), used with ``crop_px``.
        network_max_size: the model's ``max_size`` (px): as in the R-CNN transform, the scale is
            also capped so the longer side fits it (a 1920x1080 frame runs at 512x288, not 683x384,
            with 384/512), so crops teach the fruit scale seen at inference. ``None``: no cap.
    """

    def __init__(
        self,
        samples: Sequence[Sample],
        variant: DetectorVariant,
        augment: AugmentSettings | None = None,
        seed: int = 0,
        crop_px: int | None = None,
        network_min_size: int | None = None,
        network_max_size: int | None = None,
    ):
        if variant not in ("parallel", "multiclass"):
            raise ValueError(f"variant must be 'parallel' or 'multiclass', got {variant!r}")
        if crop_px is not None and (network_min_size is None or crop_px < 32):
            raise ValueError(f"crop_px needs network_min_size and must be >= 32, got {crop_px}, {network_min_size}")
        self.crop_px = crop_px
        self.network_min_size = network_min_size
        self.network_max_size = network_max_size
        self.samples = list(samples)
        self.variant = variant
        self.augment = augment
        self.seed = int(seed)
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.samples)

    def load_bgr(self, index: int) -> np.ndarray:
        s = self.samples[index]
        img = cv2.imread(str(s.path), cv2.IMREAD_COLOR)
        if img is None:
            raise OSError(f"{s.path}: image unreadable")
        if (img.shape[1], img.shape[0]) != (s.width, s.height):
            img = cv2.resize(img, (s.width, s.height), interpolation=cv2.INTER_LINEAR)
        return img

    def __getitem__(self, index: int):
        s = self.samples[index]
        img = self.load_bgr(index)
        xyxy, quality = s.xyxy.copy(), s.quality.copy()
        if self.crop_px is not None:
            rng = np.random.default_rng([self.seed, self.epoch, index])
            img, xyxy, quality = _scale_crop(img, xyxy, quality, self.crop_px,
                                             self.network_min_size, self.network_max_size,
                                             self.augment or AugmentSettings(scale_jitter=(1.0, 1.0)), rng)
            if self.augment is not None:
                img, xyxy, quality = _augment(img, xyxy, quality,
                                              AugmentSettings(**{**self.augment.__dict__, "crop_prob": 0.0,
                                                                 "zoom_out_prob": 0.0}), rng)
        elif self.augment is not None:
            rng = np.random.default_rng([self.seed, self.epoch, index])
            img, xyxy, quality = _augment(img, xyxy, quality, self.augment, rng)
        rgb = np.ascontiguousarray(img[:, :, ::-1])
        tensor = torch.from_numpy(rgb).permute(2, 0, 1).float().div_(255.0)
        q = torch.from_numpy(quality.astype(np.int64))
        labels = torch.ones_like(q) if self.variant == "parallel" else q + 1
        return tensor, {"boxes": torch.from_numpy(xyxy.astype(np.float32)).reshape(-1, 4), "labels": labels, "quality": q}


def _scale_crop(img, xyxy, quality, crop_px: int, min_size: int, max_size: int | None, a: AugmentSettings,
                rng: np.random.Generator):
    """Scale to the network's input scale (x jitter), then take a random crop_px square (padded if smaller)."""
    h, w = img.shape[:2]
    base = min_size / min(h, w) if max_size is None else min(min_size / min(h, w), max_size / max(h, w))
    scale = base * rng.uniform(*a.scale_jitter)
    nw, nh = max(1, int(round(w * scale))), max(1, int(round(h * scale)))
    img = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    xyxy = xyxy * np.float32(scale)
    area = (xyxy[:, 2] - xyxy[:, 0]) * (xyxy[:, 3] - xyxy[:, 1])
    x0 = int(rng.integers(0, max(nw - crop_px, 0) + 1))
    y0 = int(rng.integers(0, max(nh - crop_px, 0) + 1))
    out = np.empty((crop_px, crop_px, 3), np.uint8)
    out[:] = img.reshape(-1, 3).mean(axis=0).astype(np.uint8)
    patch = img[y0 : y0 + crop_px, x0 : x0 + crop_px]
    out[: patch.shape[0], : patch.shape[1]] = patch
    xyxy = xyxy - np.array([x0, y0, x0, y0], np.float32)
    lim_x, lim_y = min(crop_px, nw - x0), min(crop_px, nh - y0)
    xyxy[:, [0, 2]] = np.clip(xyxy[:, [0, 2]], 0, lim_x)
    xyxy[:, [1, 3]] = np.clip(xyxy[:, [1, 3]], 0, lim_y)
    keep = sanitize_boxes(xyxy, quality, area, a.min_visible, 2.0)
    return out, xyxy[keep], quality[keep]


def _augment(img: np.ndarray, xyxy: np.ndarray, quality: np.ndarray, a: AugmentSettings, rng: np.random.Generator):
    h, w = img.shape[:2]
    if rng.random() < a.crop_prob and len(xyxy) >= 0:
        fx, fy = rng.uniform(*a.crop_scale, size=2)
        cw, ch = max(int(w * fx), 16), max(int(h * fy), 16)
        x0, y0 = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
        img = img[y0 : y0 + ch, x0 : x0 + cw]
        area = (xyxy[:, 2] - xyxy[:, 0]) * (xyxy[:, 3] - xyxy[:, 1])
        xyxy = xyxy - np.array([x0, y0, x0, y0], np.float32)
        xyxy[:, [0, 2]] = np.clip(xyxy[:, [0, 2]], 0, cw)
        xyxy[:, [1, 3]] = np.clip(xyxy[:, [1, 3]], 0, ch)
        keep = sanitize_boxes(xyxy, quality, area, a.min_visible, 2.0)
        xyxy, quality = xyxy[keep], quality[keep]
        # Back to the original size, so the crop is a zoom-in (scale jitter) at the same input size.
        img = cv2.resize(img, (w, h), interpolation=cv2.INTER_LINEAR)
        xyxy = xyxy * np.array([w / cw, h / ch, w / cw, h / ch], np.float32)
    elif rng.random() < a.zoom_out_prob:
        r = rng.uniform(1.0, a.zoom_out_max)
        nw, nh = int(w / r), int(h / r)
        small = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA)
        canvas = np.empty_like(img)
        canvas[:] = img.reshape(-1, 3).mean(axis=0).astype(np.uint8)
        x0, y0 = int(rng.integers(0, w - nw + 1)), int(rng.integers(0, h - nh + 1))
        canvas[y0 : y0 + nh, x0 : x0 + nw] = small
        img = canvas
        xyxy = xyxy * np.array([nw / w, nh / h, nw / w, nh / h], np.float32) + np.array([x0, y0, x0, y0], np.float32)
    if rng.random() < a.hflip_prob:
        img = img[:, ::-1]
        xyxy = np.stack([w - xyxy[:, 2], xyxy[:, 1], w - xyxy[:, 0], xyxy[:, 3]], axis=1).astype(np.float32)
    if a.brightness > 0 or a.contrast > 0:
        c = 1.0 + rng.uniform(-a.contrast, a.contrast)
        b = rng.uniform(-a.brightness, a.brightness) * 255.0
        mean = img.mean()
        img = np.clip((img.astype(np.float32) - mean) * c + mean + b, 0, 255).astype(np.uint8)
    if a.vflip_prob > 0 and rng.random() < a.vflip_prob:
        img = img[::-1]
        xyxy = np.stack([xyxy[:, 0], h - xyxy[:, 3], xyxy[:, 2], h - xyxy[:, 1]], axis=1).astype(np.float32)
    img = _photometric(np.ascontiguousarray(img), a, rng)
    return np.ascontiguousarray(img), xyxy.astype(np.float32).reshape(-1, 4), quality


def _photometric(img: np.ndarray, a: AugmentSettings, rng: np.random.Generator) -> np.ndarray:
    """What a real camera varies: saturation, a small hue shift, white balance, blur, sensor noise (BGR uint8)."""
    if a.saturation > 0 or a.hue_deg > 0:
        hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV).astype(np.float32)
        if a.hue_deg > 0:  # OpenCV's 8-bit hue is degrees / 2
            hsv[..., 0] = np.mod(hsv[..., 0] + rng.uniform(-a.hue_deg, a.hue_deg) / 2.0, 180.0)
        if a.saturation > 0:
            hsv[..., 1] *= 1.0 + rng.uniform(-a.saturation, a.saturation)
        img = cv2.cvtColor(np.clip(hsv, 0, 255).astype(np.uint8), cv2.COLOR_HSV2BGR)
    if a.white_balance > 0:
        gains = 1.0 + rng.uniform(-a.white_balance, a.white_balance, size=3)
        img = np.clip(img.astype(np.float32) * gains.astype(np.float32), 0, 255).astype(np.uint8)
    if a.blur_prob > 0 and rng.random() < a.blur_prob:
        img = cv2.GaussianBlur(img, (0, 0), float(rng.uniform(0.5, 1.5)))
    if a.noise_std > 0:
        sigma = rng.uniform(0.0, a.noise_std) * 255.0
        noise = rng.normal(0.0, sigma, size=img.shape).astype(np.float32)
        img = np.clip(img.astype(np.float32) + noise, 0, 255).astype(np.uint8)
    return img


def collate(batch):
    """Detection collate: lists of images and targets (sizes may differ)."""
    images, targets = zip(*batch)
    return list(images), list(targets)
