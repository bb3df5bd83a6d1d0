"""Frames worth labelling from one night, written with the current model's boxes as pre-labels.

A person corrects boxes much faster than they draw them, and a few well-chosen frames of the farm's own
look are worth more than many alike ones (consecutive frames of a row are nearly the same image). So
:func:`select_frames`:

1. takes every ``stride``-th frame of every sub-region of the night as a candidate and runs the model;
2. scores each candidate's *uncertainty*: detections whose score lies near the counting threshold
   (``1 - |score - threshold| / margin`` each) plus the quality entropy (normalised to [0, 1]) of the
   detections above it: frames where the model hesitates about a fruit or its grade;
3. describes each candidate cheaply: a 16x12 grey thumbnail (zero mean, unit norm) for near-duplicates,
   and its foliage cover (share of green-dominant pixels) binned into the night's terciles;
4. picks greedily: the next frame comes from the (row, sub-region) with the fewest picks so far, prefers
   the foliage bin with the fewest picks, and within that the most uncertain candidate that is at least
   ``min_gap_frames`` from a pick of its sub-region and whose thumbnail is farther than
   ``duplicate_distance`` from every pick. A small jitter from ``seed`` breaks ties: the same night,
   model and seed give the same frames.

:func:`write_selection` writes the frames and the pre-labels in three import formats (COCO detection
JSON, CVAT for images 1.1 XML, Label Studio JSON tasks with ``predictions``); see
:mod:`pepperq.evaluate.label_formats`. The corrected COCO export comes back through
``pepperq train --init`` and ``pepperq evaluate``.
"""

from __future__ import annotations

import datetime as dt
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from pepperq.capture.manifest import CaptureError, SubRegionRef, find_sub_regions, load_manifest, parse_date
from pepperq.capture.sources import batched, open_frames
from pepperq.types import Detections, FrameDetector

__all__ = ["Candidate", "SelectionSettings", "describe_frame", "frame_uncertainty", "night_candidates", "pick_frames",
           "select_frames", "write_selection"]

log = logging.getLogger(__name__)

THUMB_SIZE = (16, 12)


@dataclass(frozen=True)
class SelectionSettings:
    """How frames are picked (see the module doc); validated at construction."""

    n: int = 25
    #: every stride-th frame of a sub-region is a candidate (consecutive frames are near-duplicates anyway).
    stride: int = 5
    #: picks of one sub-region are at least this many frames apart.
    min_gap_frames: int = 15
    #: thumbnails closer than this (L2 of unit-norm grey 16x12 thumbnails, 0..2) are near-duplicates.
    duplicate_distance: float = 0.25
    #: the score above which a detection counts (the tracker's ``min_score``); uncertainty is measured around it.
    threshold: float = 0.5
    #: detections within this of the threshold are borderline.
    margin: float = 0.25
    seed: int = 0
    batch_size: int = 4

    def __post_init__(self) -> None:
        checks = (("n", self.n >= 1, "an int >= 1"), ("stride", self.stride >= 1, "an int >= 1"),
                  ("min_gap_frames", self.min_gap_frames >= 0, "an int >= 0"),
                  ("duplicate_distance", 0 <= self.duplicate_distance <= 2, "in [0, 2]"),
                  ("threshold", 0 < self.threshold < 1, "in (0, 1)"), ("margin", 0 < self.margin <= 1, "in (0, 1]"),
                  ("batch_size", self.batch_size >= 1, "an int >= 1"))
        for key, ok, expected in checks:
            if not ok:
                raise ValueError(f"select-frames: {key} must be {expected}, got {getattr(self, key)!r}")


@dataclass
class Candidate:
    """One candidate frame: where it is, what the model saw, how unsure it was, what it looks like."""

    ref: SubRegionRef
    frame: int
    image_path: Path | None
    size: tuple[int, int]  # (width, height)
    detections: Detections
    uncertainty: float
    thumb: np.ndarray
    foliage: float
    foliage_bin: int = 0
    image: np.ndarray | None = field(default=None, repr=False)  # kept only for video sources

    @property
    def stratum(self) -> tuple[str, str]:
        return (self.ref.row, self.ref.sub_region)

    @property
    def name(self) -> str:
        return f"{self.ref.date.isoformat()}_{self.ref.row}_{self.ref.sub_region}_{self.frame:06d}.jpg"


def frame_uncertainty(dets: Detections, threshold: float, margin: float) -> float:
    """How unsure the model is on a frame: borderline scores plus the quality entropy of kept detections.

    Args:
        dets: the frame's detections.
        threshold: the counting score threshold.
        margin: half-width of the borderline band around it.

    Returns:
        A number >= 0 (0 for an empty frame or one where every fruit is sure and its grade clear).
    """
    if len(dets) == 0:
        return 0.0
    closeness = np.clip(1.0 - np.abs(dets.scores - threshold) / margin, 0.0, None)
    kept = dets.scores >= threshold
    k = dets.quality_probs.shape[1]
    entropy = 0.0
    if kept.any() and k > 1:
        p = np.clip(dets.quality_probs[kept], 1e-9, 1.0)
        entropy = float((-(p * np.log(p)).sum(axis=1) / math.log(k)).sum())
    return float(closeness.sum()) + entropy


def describe_frame(image: np.ndarray) -> tuple[np.ndarray, float]:
    """A cheap descriptor of a BGR frame: (unit-norm zero-mean 16x12 grey thumbnail, foliage cover 0..1).

    Foliage cover is the share of pixels whose green channel leads red and blue by 10 levels: dense
    and de-leafed rows differ clearly in it, so it stands in for the foliage level a real capture does
    not record.
    """
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    thumb = cv2.resize(grey, THUMB_SIZE, interpolation=cv2.INTER_AREA).astype(np.float32).ravel()
    thumb -= thumb.mean()
    norm = float(np.linalg.norm(thumb))
    thumb = thumb / norm if norm > 1e-6 else thumb
    small = cv2.resize(image, (80, 60), interpolation=cv2.INTER_AREA).astype(np.int16)
    b, g, r = small[..., 0], small[..., 1], small[..., 2]
    foliage = float(((g > r + 10) & (g > b + 10)).mean())
    return thumb, foliage


def _candidates(ref: SubRegionRef, detector: FrameDetector, s: SelectionSettings) -> list[Candidate]:
    manifest = load_manifest(ref.path)
    source = open_frames(ref.path, manifest, root=ref.captures)
    frames = (f for f in source if f.index % s.stride == 0)
    out: list[Candidate] = []
    for batch in batched(frames, s.batch_size):
        dets = detector.detect_batch([f.image for f in batch], [f.index for f in batch])
        for f, d in zip(batch, dets):
            thumb, foliage = describe_frame(f.image)
            path = ref.path / manifest.source_path.format(index=f.index) if manifest.source_kind == "frames" else None
            h, w = f.image.shape[:2]
            out.append(Candidate(ref, f.index, path, (w, h), d, frame_uncertainty(d, s.threshold, s.margin),
                                 thumb, foliage, image=None if path is not None else f.image))
    if source.skips.num_skipped:
        log.warning("%s: %d frame(s) unreadable, not candidates", ref.path, source.skips.num_skipped)
    return out


def _bin_foliage(cands: list[Candidate]) -> None:
    """Foliage bins 0..2 at the night's terciles (all 0 when the night's cover hardly varies)."""
    cover = np.array([c.foliage for c in cands])
    if len(cover) < 3 or cover.max() - cover.min() < 0.02:
        return
    edges = np.quantile(cover, [1 / 3, 2 / 3])
    for c in cands:
        c.foliage_bin = int(np.searchsorted(edges, c.foliage, side="right"))


def pick_frames(cands: Sequence[Candidate], s: SelectionSettings) -> list[Candidate]:
    """Pick up to ``s.n`` candidates: spread over strata and foliage, no near-duplicates, unsure first.

    Returns:
        The picks in the order picked (fewer than ``n`` when the night has too few distinct frames).
    """
    rng = np.random.default_rng(s.seed)
    cands = list(cands)
    if not cands:
        return []
    top = max(c.uncertainty for c in cands) or 1.0
    jitter = rng.uniform(0, 1e-3, len(cands))
    value = np.array([c.uncertainty / top for c in cands]) + jitter
    strata = sorted({c.stratum for c in cands})
    rank = dict(zip(strata, rng.permutation(len(strata)).tolist()))  # the seed orders tied strata
    per_stratum = {st: 0 for st in strata}
    per_bin: dict[int, int] = {}
    picked: list[int] = []
    alive = np.ones(len(cands), bool)
    thumbs = np.stack([c.thumb for c in cands])
    while len(picked) < s.n and alive.any():
        open_strata = {cands[i].stratum for i in np.flatnonzero(alive)}
        stratum = min(open_strata, key=lambda st: (per_stratum[st], rank[st]))
        idx = [i for i in np.flatnonzero(alive) if cands[i].stratum == stratum]
        fewest = min(per_bin.get(cands[i].foliage_bin, 0) for i in idx)
        idx = [i for i in idx if per_bin.get(cands[i].foliage_bin, 0) == fewest]
        best = max(idx, key=lambda i: value[i])
        picked.append(best)
        per_stratum[stratum] += 1
        per_bin[cands[best].foliage_bin] = per_bin.get(cands[best].foliage_bin, 0) + 1
        b = cands[best]
        near = np.linalg.norm(thumbs - thumbs[best], axis=1) <= s.duplicate_distance
        same = np.array([c.ref == b.ref and abs(c.frame - b.frame) < s.min_gap_frames for c in cands])
        alive &= ~(near | same)
        alive[best] = False
    return [cands[i] for i in picked]


def night_candidates(captures: str | Path, date: str | dt.date, detector: FrameDetector, settings: SelectionSettings,
                     rows: Sequence[str] | None = None) -> list[Candidate]:
    """Every candidate frame of one night (every ``stride``-th frame), scored by ``detector``, foliage binned.

    Raises:
        CaptureError: no captures for that night, an unknown row, or no readable frame in the night.
    """
    captures = Path(captures)
    day = parse_date(str(date), f"--date {date}") if not isinstance(date, dt.date) else date
    found = find_sub_regions(captures, day, list(rows) if rows else None)
    for path, reason in found.refused:
        log.warning("skipped %s: %s", path, reason)
    if rows:
        have = {r.row for r in found.found}
        unknown = [r for r in rows if r not in have]
        if unknown:
            raise CaptureError(f"{captures / day.isoformat()}: no row(s) {unknown} in that night "
                               f"(rows: {sorted({p.name for p in (captures / day.isoformat()).iterdir() if p.is_dir()})})")
    cands: list[Candidate] = []
    for ref in found.found:
        try:
            cands += _candidates(ref, detector, settings)
        except CaptureError as exc:
            log.warning("%s: skipped: %s", ref.path, exc)
    if not cands:
        raise CaptureError(f"{captures / day.isoformat()}: no readable frame in {len(found.found)} sub-region(s)")
    _bin_foliage(cands)
    return cands


def select_frames(captures: str | Path, date: str | dt.date, detector: FrameDetector, settings: SelectionSettings,
                  rows: Sequence[str] | None = None) -> tuple[list[Candidate], int]:
    """Pick frames worth labelling from one night (see the module doc).

    Args:
        captures: the capture root (``<captures>/<date>/<row>/<sub_region>/``).
        date: the night, ``YYYY-MM-DD``.
        detector: the current model (its boxes become the pre-labels).
        settings: how to pick.
        rows: only these rows (default all).

    Returns:
        (the picks, the number of candidates looked at).

    Raises:
        CaptureError: no captures for that night, an unknown row, or no readable frame in the night.
    """
    cands = night_candidates(captures, date, detector, settings, rows)
    picks = pick_frames(cands, settings)
    log.info("night %s: %d of %d candidate frames picked", date, len(picks), len(cands))
    return picks, len(cands)


def _prelabels(c: Candidate, threshold: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    keep = c.detections.scores >= threshold
    d = c.detections
    return d.xyxy[keep].astype(np.float64), d.quality[keep], d.scores[keep]


def write_selection(picks: Sequence[Candidate], out: str | Path, qualities: Sequence[str], settings: SelectionSettings,
                    model: str, candidates: int, url_prefix: str = "/data/local-files/?d=") -> dict[str, Path]:
    """Write the picked frames and their pre-labels (detections scoring >= the threshold) into ``out``.

    Files: ``images/<date>_<row>_<sub_region>_<frame>.jpg``, ``annotations.json`` (COCO),
    ``cvat_annotations.xml`` (CVAT for images 1.1), ``label_studio_tasks.json`` + ``label_studio_config.xml``,
    ``selection.json`` (why each frame was picked). Every file is written through a temp file and a rename.

    Returns:
        Format name -> file written.
    """
    import shutil

    from pepperq.evaluate.label_formats import (
        LabelledImage, atomic_write_text, coco_document, cvat_xml, label_studio_config, label_studio_tasks, write_json,
    )

    out = Path(out)
    images_dir = out / "images"
    images_dir.mkdir(parents=True, exist_ok=True)
    labelled, why = [], []
    for c in picks:
        target = images_dir / c.name
        if c.image_path is not None and c.image_path.suffix.lower() in (".jpg", ".jpeg"):
            shutil.copyfile(c.image_path, target)
        else:
            image = c.image if c.image is not None else cv2.imread(str(c.image_path), cv2.IMREAD_COLOR)
            cv2.imwrite(str(target), image, [cv2.IMWRITE_JPEG_QUALITY, 95])
        xyxy, quality, score = _prelabels(c, settings.threshold)
        extra = {"date": c.ref.date.isoformat(), "row": c.ref.row, "sub_region": c.ref.sub_region, "frame": c.frame}
        labelled.append(LabelledImage(f"images/{c.name}", c.size[0], c.size[1], xyxy, quality, score, extra))
        why.append({**extra, "file_name": f"images/{c.name}", "uncertainty": round(c.uncertainty, 4),
                    "foliage_cover": round(c.foliage, 4), "foliage_bin": c.foliage_bin, "prelabels": len(score)})
    info = {"description": "pepperq select-frames: pre-labels from the current model; correct them, then export COCO",
            "model": model, "score_threshold": settings.threshold, "candidates": candidates,
            "settings": {k: getattr(settings, k) for k in settings.__dataclass_fields__}}
    files = {"coco": out / "annotations.json", "cvat": out / "cvat_annotations.xml",
             "label_studio": out / "label_studio_tasks.json", "label_studio_config": out / "label_studio_config.xml",
             "selection": out / "selection.json"}
    write_json(files["coco"], coco_document(labelled, qualities, info))
    atomic_write_text(files["cvat"], cvat_xml(labelled, qualities, f"pepperq select-frames {out.name}"))
    write_json(files["label_studio"], label_studio_tasks(labelled, qualities, url_prefix, model))
    atomic_write_text(files["label_studio_config"], label_studio_config(qualities))
    write_json(files["selection"], {"info": info, "frames": why})
    return files
