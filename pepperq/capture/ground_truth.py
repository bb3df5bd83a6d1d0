"""Ground truth stored beside a capture (simulated, or annotated by hand).

``ground_truth/boxes.parquet``: one row per (frame, fruit) where the fruit is at least partly visible::

    frame int32, fruit_id int64, x1 y1 x2 y2 float32 (visible part, xyxy px),
    quality string (class name), visible_fraction float32 in (0, 1], juvenile bool

``ground_truth/counts.json``: the true number of fruit per quality in the sub-region::

    {"qualities": ["green", "mixed", "red"], "counts": {"green": 12, ...}, "total": 30,
     "rule": "<the visibility rule used>", "fruit": [{"fruit_id": 7, "quality": "red"}, ...]}
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pepperq.capture.manifest import (
    CaptureError, Manifest, SubRegionRef, find_sub_regions, iter_dates, load_manifest, parse_date,
)

__all__ = ["GT_SCHEMA", "GroundTruth", "iter_ground_truth", "load_ground_truth", "write_ground_truth"]

log = logging.getLogger(__name__)

GT_SCHEMA = pa.schema(
    [
        ("frame", pa.int32()),
        ("fruit_id", pa.int64()),
        ("x1", pa.float32()),
        ("y1", pa.float32()),
        ("x2", pa.float32()),
        ("y2", pa.float32()),
        ("quality", pa.string()),
        ("visible_fraction", pa.float32()),
        ("juvenile", pa.bool_()),
    ]
)


@dataclass(frozen=True)
class GroundTruth:
    """A sub-region's ground truth: per-frame boxes (columnar numpy) and the true counts."""

    frame: np.ndarray  # (M,) int32
    fruit_id: np.ndarray  # (M,) int64
    xyxy: np.ndarray  # (M, 4) float32
    quality: np.ndarray  # (M,) object (class names)
    visible_fraction: np.ndarray  # (M,) float32
    juvenile: np.ndarray  # (M,) bool
    counts: dict[str, int]
    counted_ids: frozenset[int]
    rule: str = ""

    def frame_rows(self, index: int) -> np.ndarray:
        """Row indices of frame ``index`` (rows are sorted by frame)."""
        lo, hi = np.searchsorted(self.frame, [index, index + 1])
        return np.arange(lo, hi)


def write_ground_truth(folder: str | Path, table: pa.Table, counts: dict) -> tuple[str, str]:
    """Write ``boxes.parquet`` and ``counts.json`` under ``folder/ground_truth`` atomically.

    Returns the two paths relative to ``folder`` (for the manifest).
    """
    gt_dir = Path(folder) / "ground_truth"
    gt_dir.mkdir(parents=True, exist_ok=True)
    table = table.cast(GT_SCHEMA).sort_by([("frame", "ascending"), ("fruit_id", "ascending")])
    fd, tmp = tempfile.mkstemp(suffix=".tmp", dir=gt_dir)
    os.close(fd)
    pq.write_table(table, tmp)
    os.replace(tmp, gt_dir / "boxes.parquet")
    fd, tmp = tempfile.mkstemp(suffix=".tmp", dir=gt_dir)
    with os.fdopen(fd, "w", encoding="utf-8") as fh:
        json.dump(counts, fh, indent=2)
    os.replace(tmp, gt_dir / "counts.json")
    return "ground_truth/boxes.parquet", "ground_truth/counts.json"


def load_ground_truth(folder: str | Path, manifest: Manifest) -> GroundTruth | None:
    """Load the ground truth a manifest points to, or ``None`` when it has none.

    Raises:
        CaptureError: a ground-truth file is missing or malformed; the message names it.
    """
    folder = Path(folder)
    if not manifest.gt_boxes or not manifest.gt_counts:
        return None
    boxes_path = folder / manifest.gt_boxes
    counts_path = folder / manifest.gt_counts
    try:
        table = pq.read_table(boxes_path)
    except (OSError, pa.ArrowInvalid) as exc:
        raise CaptureError(f"{boxes_path}: cannot read ground-truth boxes: {exc}") from None
    missing = [n for n in GT_SCHEMA.names if n not in table.column_names]
    if missing:
        raise CaptureError(f"{boxes_path}: missing column(s) {missing}")
    table = table.select(GT_SCHEMA.names).cast(GT_SCHEMA).sort_by([("frame", "ascending"), ("fruit_id", "ascending")])
    try:
        counts_doc = json.loads(counts_path.read_text(encoding="utf-8"))
        counts = {str(k): int(v) for k, v in counts_doc["counts"].items()}
        counted = frozenset(int(f["fruit_id"]) for f in counts_doc.get("fruit", []))
    except FileNotFoundError:
        raise CaptureError(f"{counts_path}: ground-truth counts missing") from None
    except (ValueError, KeyError, TypeError) as exc:
        raise CaptureError(f"{counts_path}: malformed ground-truth counts: {exc}") from None
    col = lambda n: table.column(n).to_numpy(zero_copy_only=False)  # noqa: E731
    return GroundTruth(
        frame=col("frame").astype(np.int32),
        fruit_id=col("fruit_id").astype(np.int64),
        xyxy=np.stack([col("x1"), col("y1"), col("x2"), col("y2")], axis=1).astype(np.float32).reshape(-1, 4),
        quality=col("quality").astype(object),
        visible_fraction=col("visible_fraction").astype(np.float32),
        juvenile=col("juvenile").astype(bool),
        counts=counts,
        counted_ids=counted,
        rule=str(counts_doc.get("rule", "")),
    )


def iter_ground_truth(
    captures: str | Path,
    dates: Iterable[dt.date | str] | None = None,
    rows: Iterable[str] | None = None,
) -> Iterator[tuple[SubRegionRef, Manifest, GroundTruth]]:
    """Walk the captures night by night and yield every sub-region that has ground truth.

    Nights are taken in the order given (default: every date folder, oldest first); within a night,
    sub-regions come sorted by row then name (:func:`~pepperq.capture.manifest.find_sub_regions`).
    Folders refused by discovery (bad names, links leaving the tree) and sub-regions without ground
    truth are skipped with a warning. Files are read lazily, one sub-region at a time.

    Args:
        captures: the captures folder (``<date>/<row>/<sub_region>/``).
        dates: only these nights (``datetime.date`` or ``YYYY-MM-DD``); ``None`` = every date folder.
            A named night without a folder is an error.
        rows: only these rows; ``None`` = all.

    Yields:
        ``(ref, manifest, ground_truth)`` per sub-region with ground truth.

    Raises:
        CaptureError: the captures folder or a named night is missing, a date is malformed, or a
            manifest / ground-truth file is invalid; the message names the folder or file.
    """
    captures = Path(captures)
    if not captures.is_dir():
        raise CaptureError(f"{captures}: captures folder not found")
    days = list(iter_dates(captures)) if dates is None else [
        d if isinstance(d, dt.date) else parse_date(d, str(captures / str(d))) for d in dates]
    wanted_rows = None if rows is None else list(rows)
    for day in days:
        report = find_sub_regions(captures, day, wanted_rows)
        for path, reason in report.refused:
            log.warning("skipped %s: %s", path, reason)
        for ref in report.found:
            manifest = load_manifest(ref.path)
            gt = load_ground_truth(ref.path, manifest)
            if gt is None:
                log.warning("%s: no ground truth; skipped", ref.path)
                continue
            yield ref, manifest, gt
