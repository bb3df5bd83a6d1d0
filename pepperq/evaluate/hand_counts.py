"""Counting evaluated and tuned on the farm's own hand counts (no boxes: the counts are the only supervision).

- :func:`validation_table`: the paper's table of tracking results (Table II: Estimated / counted / % error per
  quality, per sub-region, per night and combined) from the store's ``count_validation`` view, the hand
  counts standing where the paper had its human count of the rows.
- :func:`hand_count_sequences`: the hand-counted sub-regions' captures as :class:`SubRegionSequence` whose
  "ground truth" holds the hand counts only (no boxes), with detections from a model (run once per
  sub-region and cached, :func:`pepperq.evaluate.counting.model_detections`) or, for tests and simulations,
  from the captures' ground-truth boxes.
- :func:`tune_on_hand_counts`: the tracker grid search of :func:`~pepperq.evaluate.counting.tune_tracker` on
  part of them, checked on the rest (sub-regions or nights left out), so a setting that only memorises the
  train sub-regions shows as a held-out error no better than before.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import logging
import math
from collections import defaultdict
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from pepperq.capture.ground_truth import GroundTruth, load_ground_truth
from pepperq.capture.manifest import CaptureError, SubRegionRef, load_manifest
from pepperq.config import TrackerConfig
from pepperq.evaluate.counting import (CountRow, CountTable, SubRegionSequence, count_error_objective,
                                       degrade_detections, evaluate_counts, gt_detections, model_detections,
                                       scene_shift_from_gt, tune_mean_score_per_quality, tune_tracker)
from pepperq.evaluate.oracle import DetectionNoise
from pepperq.store.validation import ValidationSummary, summarise_validation, tracker_settings_id
from pepperq.types import FrameDetector, QualityClasses

__all__ = ["HOLD_OUT_MODES", "ValidationGroup", "hand_count_sequences", "hand_counts_of_store", "split_hold_out",
           "tune_on_hand_counts", "validation_table"]

log = logging.getLogger(__name__)

HOLD_OUT_MODES = ("sub-region", "night")


# ------------------------------------------------------------------------------------------------ validation table
@dataclasses.dataclass(frozen=True)
class ValidationGroup:
    """The hand-counted sub-regions whose estimates one model and one tracker setting made, summarised."""

    model_name: str
    model_version: str
    tracker_settings_id: str
    keys: tuple[str, ...]
    summary: ValidationSummary | None


def validation_table(store, dates: Sequence[str] | None = None
                     ) -> tuple[CountTable, list[ValidationGroup], list[str]]:
    """The paper's table from the store's hand counts and the estimates of the same night and sub-region.

    Args:
        store: a :class:`~pepperq.store.TrackStore`.
        dates: only these nights (``YYYY-MM-DD``; default all).

    Returns:
        ``(table, groups, unmatched)``: the :class:`CountTable` (its "ground truth" is the hand counts), the
        sub-regions grouped by the model and tracker settings that estimated them, each summarised, and
        the hand-counted sub-regions without a published estimate (``date/row/sub_region``).

    Raises:
        ValueError: the store has no hand counts (of those nights), or nights with different quality classes.
    """
    rows = store.query(
        "SELECT date::VARCHAR AS date, row, sub_region, quality, quality_name, hand_count, estimated, "
        "model_name, model_version, tracker_params FROM count_validation ORDER BY date, row, sub_region, quality"
    ).to_pylist()
    if dates:
        wanted = {dt.date.fromisoformat(d).isoformat() for d in dates}
        rows = [r for r in rows if r["date"] in wanted]
    if not rows:
        raise ValueError(f"{store.root}: no hand counts" + (f" for {', '.join(dates)}" if dates else "")
                         + "; import some with: pepperq hand-counts import FILE.csv --store STORE")
    by_key: dict[tuple[str, str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        by_key[(r["date"], r["row"], r["sub_region"])].append(r)
    qualities = _one_class_list(by_key)
    sub_rows, unmatched = [], []
    groups: dict[tuple[str, str, str], list[tuple[str, int, int]]] = defaultdict(list)
    for key, rs in sorted(by_key.items()):
        name = "/".join(key)
        if any(r["estimated"] is None for r in rs):
            unmatched.append(name)
            continue
        est = {r["quality_name"]: int(r["estimated"]) for r in rs}
        hand = {r["quality_name"]: int(r["hand_count"]) for r in rs}
        est["total"], hand["total"] = sum(est.values()), sum(hand.values())
        sub_rows.append(CountRow("sub_region", name, est, hand))
        g = (rs[0]["model_name"] or "", rs[0]["model_version"] or "", tracker_settings_id(rs[0]["tracker_params"]))
        groups[g].append((name, est["total"], hand["total"]))
    if not sub_rows:
        raise ValueError(f"{store.root}: no hand-counted sub-region has a published estimate "
                         f"({len(unmatched)} without: {', '.join(unmatched[:5])})")
    table = CountTable(qualities, tuple(sub_rows + _totals(sub_rows)), {"source": "hand counts", "store": str(store.root)})
    summaries = [ValidationGroup(m, v, s, tuple(k for k, _, _ in items),
                                 summarise_validation((e, h) for _, e, h in items))
                 for (m, v, s), items in sorted(groups.items())]
    return table, summaries, unmatched


def _one_class_list(by_key: Mapping[tuple[str, str, str], list[dict[str, Any]]]) -> tuple[str, ...]:
    lists = {tuple(r["quality_name"] for r in sorted(rs, key=lambda r: r["quality"])) for rs in by_key.values()}
    if len(lists) != 1:
        raise ValueError(f"hand counts of different nights use different quality classes: {sorted(lists)}; "
                         "choose nights of one crop with --dates")
    return lists.pop()


def _totals(sub_rows: Sequence[CountRow]) -> list[CountRow]:
    """The per-night and combined rows of the paper's table."""
    per_day: dict[str, tuple[dict[str, int], dict[str, int]]] = {}
    total: tuple[dict[str, int], dict[str, int]] = ({}, {})

    def add(a: dict[str, int], b: dict[str, int]) -> dict[str, int]:
        return {k: a.get(k, 0) + v for k, v in b.items()}

    for r in sub_rows:
        day = r.key.split("/", 1)[0]
        e, h = per_day.get(day, ({}, {}))
        per_day[day] = (add(e, r.estimated), add(h, r.ground_truth))
        total = (add(total[0], r.estimated), add(total[1], r.ground_truth))
    return [CountRow("day", d, e, h) for d, (e, h) in sorted(per_day.items())] + [CountRow("combined", "combined", *total)]


# ------------------------------------------------------------------------------------------------ sequences
def hand_counts_of_store(store, dates: Sequence[str] | None = None) -> dict[tuple[str, str, str], dict[str, int]]:
    """``(date, row, sub_region) -> {quality: count}`` of the store's hand counts (optionally some nights)."""
    rows = store.query("SELECT date::VARCHAR AS date, row, sub_region, quality_name, count FROM hand_counts "
                       "ORDER BY date, row, sub_region, quality").to_pylist()
    wanted = {dt.date.fromisoformat(d).isoformat() for d in dates} if dates else None
    out: dict[tuple[str, str, str], dict[str, int]] = defaultdict(dict)
    for r in rows:
        if wanted is None or r["date"] in wanted:
            out[(r["date"], r["row"], r["sub_region"])][r["quality_name"]] = int(r["count"])
    return dict(out)


def _counts_only(hand: Mapping[str, int], qualities: QualityClasses, where: str) -> GroundTruth:
    unknown = sorted(set(hand) - set(qualities.names))
    if unknown:
        raise ValueError(f"{where}: hand counts name qualities {unknown}, the model's are {list(qualities.names)}")
    return GroundTruth(frame=np.zeros(0, np.int32), fruit_id=np.zeros(0, np.int64), xyxy=np.zeros((0, 4), np.float32),
                       quality=np.zeros(0, object), visible_fraction=np.zeros(0, np.float32),
                       juvenile=np.zeros(0, bool), counts={q: int(hand.get(q, 0)) for q in qualities.names},
                       counted_ids=frozenset(), rule="hand count")


def _num_frames(ref: SubRegionRef, manifest) -> int:
    """The sub-region's frame count: the manifest's, else the last frame index found + 1 (one pass over them)."""
    if manifest.num_frames is not None:
        return int(manifest.num_frames)
    from pepperq.capture.sources import open_frames

    last = -1
    for frame in open_frames(ref.path, manifest):
        last = max(last, frame.index)
    return last + 1


def hand_count_sequences(
    hand_counts: Mapping[tuple[str, str, str], Mapping[str, int]],
    captures: str | Path,
    qualities: QualityClasses,
    detections: str = "model",
    detector: FrameDetector | None = None,
    detections_cache: str | Path | None = None,
    noise: DetectionNoise = DetectionNoise(),
    seed: int = 0,
    min_visible_fraction: float = 0.3,
) -> list[SubRegionSequence]:
    """The hand-counted sub-regions' captures as sequences whose only truth is the hand count.

    Args:
        hand_counts: ``(date, row, sub_region) -> {quality: count}`` (:func:`hand_counts_of_store`).
        captures: the captures folder (``<date>/<row>/<sub_region>/``) the store's nights were run on.
        qualities: the model's quality classes.
        detections: ``"model"`` (``detector`` on the frames, once per sub-region, kept in ``detections_cache``
            when given), or ``"gt"`` / ``"gt-noisy"``: the captures' ground-truth boxes stand in for a
            detector (simulated farms, tests); their true counts are never used.
        detector: the model, for ``"model"``.

    Raises:
        CaptureError: a hand-counted sub-region has no capture (or, for ``gt``, no ground-truth boxes).
        ValueError: hand counts name other qualities than the model's; ``"model"`` without a detector.
    """
    if detections not in ("gt", "gt-noisy", "model"):
        raise ValueError(f"detections must be 'gt', 'gt-noisy' or 'model', got {detections!r}")
    if detections == "model" and detector is None:
        raise ValueError("detections='model' needs a detector")
    out = []
    for i, ((day, row, sub), hand) in enumerate(sorted(hand_counts.items())):
        ref = SubRegionRef(Path(captures), dt.date.fromisoformat(day), row, sub)
        if not ref.path.is_dir():
            raise CaptureError(f"{ref.path}: the hand-counted sub-region {ref.key} has no capture under {captures}")
        manifest = load_manifest(ref.path)
        truth = _counts_only(hand, qualities, ref.key)
        if detections == "model":
            dets = model_detections(ref, manifest, detector, _num_frames(ref, manifest), cache_dir=detections_cache)
        else:
            gt = load_ground_truth(ref.path, manifest)
            if gt is None:
                raise CaptureError(f"{ref.path}: --detections {detections} needs ground-truth boxes; this capture "
                                   "has none (use --detections model)")
            dets = gt_detections(gt, manifest, qualities, min_visible_fraction, where=str(ref.path))
            if detections == "gt-noisy":
                dets = degrade_detections(dets, manifest.frame_size, noise, seed=seed * 1_000_003 + i,
                                          scene_shift_px=scene_shift_from_gt(gt))
        out.append(SubRegionSequence(ref, manifest, truth, dets))
    return out


# ------------------------------------------------------------------------------------------------ tuning
def split_hold_out(sequences: Sequence[SubRegionSequence], mode: str = "sub-region", fraction: float = 0.3,
                   seed: int = 0) -> tuple[list[SubRegionSequence], list[SubRegionSequence]]:
    """Split into (train, held out): whole places (row/sub-region, every night of it) or whole nights left out.

    ``"sub-region"``: a seeded random ``fraction`` of the places (at least one, and at least one left to train
    on); ``"night"``: the last ``fraction`` of the nights (at least one).

    Raises:
        ValueError: unknown mode, a fraction outside (0, 1), or too few places / nights to leave one out.
    """
    if mode not in HOLD_OUT_MODES:
        raise ValueError(f"--hold-out must be one of {HOLD_OUT_MODES}, got {mode!r}")
    if not 0 < fraction < 1:
        raise ValueError(f"--held-out-fraction must be in (0, 1), got {fraction}")
    if mode == "night":
        nights = sorted({s.ref.date for s in sequences})
        if len(nights) < 2:
            raise ValueError(f"--hold-out night needs hand counts of at least 2 nights, got {len(nights)} "
                             f"({', '.join(n.isoformat() for n in nights)}); use --hold-out sub-region")
        k = min(len(nights) - 1, max(1, round(fraction * len(nights))))
        held = set(nights[-k:])
        return ([s for s in sequences if s.ref.date not in held], [s for s in sequences if s.ref.date in held])
    places = sorted({(s.ref.row, s.ref.sub_region) for s in sequences})
    if len(places) < 2:
        raise ValueError(f"--hold-out sub-region needs at least 2 hand-counted sub-regions, got {len(places)}")
    k = min(len(places) - 1, max(1, round(fraction * len(places))))
    order = np.random.default_rng(seed).permutation(len(places))
    held = {places[i] for i in order[:k]}
    return ([s for s in sequences if (s.ref.row, s.ref.sub_region) not in held],
            [s for s in sequences if (s.ref.row, s.ref.sub_region) in held])


def _score(table: CountTable) -> dict[str, Any]:
    s = table.summary()
    total_objective, _ = count_error_objective(table)
    n = sum(1 for r in table.rows if r.level == "sub_region")
    signed = (100.0 * (s["estimated_total"] - s["gt_total"]) / s["gt_total"]) if s["gt_total"] else None
    return {"sub_regions": n, "total_error_pct": s["total_error_pct"], "total_signed_error_pct": signed,
            "quality_error_pct": s["quality_error_pct"],
            "mean_abs_sub_region_total_error_pct": s["mean_abs_sub_region_total_error_pct"],
            "sum_abs_sub_region_error": total_objective, "estimated_total": s["estimated_total"],
            "hand_total": s["gt_total"]}


def tune_on_hand_counts(
    sequences: Sequence[SubRegionSequence],
    base: TrackerConfig,
    qualities: QualityClasses,
    grid: Mapping[str, Sequence[float]],
    *,
    hold_out: str = "sub-region",
    held_out_fraction: float = 0.3,
    seed: int = 0,
    per_quality_values: Sequence[float] | None = None,
    per_quality_level: str = "day",
    workers: int = 1,
) -> dict[str, Any]:
    """Tune the tracker on the hand counts of some sub-regions, and check it on the others.

    Args:
        sequences: the hand-counted sub-regions (:func:`hand_count_sequences`).
        base: the settings that ran (the "before"); the grid changes only its ``grid`` fields.
        qualities: the model's classes.
        grid: field -> values (:data:`pepperq.evaluate.grids.TUNING_GRIDS`).
        hold_out, held_out_fraction, seed: see :func:`split_hold_out`.
        per_quality_values: then also a track mean-score limit per quality from these values
            (:func:`~pepperq.evaluate.counting.tune_mean_score_per_quality`); ``None``: not.
        workers: processes for the grid.

    Returns:
        ``{"train": [keys], "held_out": [keys], "before": {"train": score, "held_out": score}, "after": {...},
        "best_config", "recommended_config", "recommendation", "results"}``; a score holds the total and
        per-quality % errors and the mean |sub-region error| (the report's band). ``recommended_config`` is
        the tuned one only if its held-out objective (sum of |sub-region total error|) is not worse than
        before's; else the base, since the tuning did not carry over to sub-regions it had not seen.
    """
    train, held = split_hold_out(sequences, hold_out, held_out_fraction, seed)
    start = base
    if "min_track_mean_score" in grid and base.min_track_mean_score_per_quality:
        # Per-quality limits override the one limit the grid searches; they are re-tuned after it if asked.
        start = dataclasses.replace(base, min_track_mean_score_per_quality=())
    best, results = tune_tracker(train, start, qualities, grid, workers=workers)
    per_quality = None
    if per_quality_values is not None:
        best, per_quality = tune_mean_score_per_quality(train, best, qualities, per_quality_values,
                                                        level=per_quality_level)
    before = {"train": _score(evaluate_counts(train, base, qualities)),
              "held_out": _score(evaluate_counts(held, base, qualities))}
    after = {"train": _score(evaluate_counts(train, best, qualities)),
             "held_out": _score(evaluate_counts(held, best, qualities))}
    better = after["held_out"]["sum_abs_sub_region_error"] <= before["held_out"]["sum_abs_sub_region_error"]
    recommendation = ("tuned: the held-out sub-regions' error is no worse than before" if better else
                      "keep the settings that ran: tuned on the train sub-regions, the held-out ones got worse "
                      "(the tuning memorised the train split rather than learning the farm)")
    return {"hold_out": hold_out, "held_out_fraction": held_out_fraction, "seed": seed,
            "train": [s.ref.key for s in train], "held_out": [s.ref.key for s in held],
            "grid": {k: list(v) for k, v in grid.items()}, "base_config": dataclasses.asdict(base),
            "best_config": dataclasses.asdict(best),
            "recommended_config": dataclasses.asdict(best if better else base), "recommendation": recommendation,
            "before": before, "after": after, "results": results[:20], "grid_points": len(results),
            "per_quality_mean_score": per_quality}


def pct(value: float | None) -> str:
    """A percentage for the console, ``n/a`` when undefined."""
    return "n/a" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:+.2f} %"
