"""Count evaluation as the paper did it: estimated vs ground-truth counts per quality, per sub-region,
per day and combined, with percent errors (the paper's Table of tracking results); tracker tuning
by grid search on a train split; frame-rate sweeps and tracker comparisons.

The library takes per-sub-region detection sequences from any source: the ground-truth oracle
(:func:`gt_detections`), degraded ground truth as a detector stand-in (:func:`degrade_detections`, the
noise model of :mod:`pepperq.evaluate.oracle`, re-exported here),
or a real detector's saved detections — wrap each as a :class:`SubRegionSequence`.

Which ground-truth count: the simulator's ``counts.json`` (``GroundTruth.counts``, the fruit in
``counted_ids`` under its visibility rule ``GroundTruth.rule``); the GT total is the sum of the
per-quality counts. Percent error is ``100 * |estimated - gt| / gt`` (``None`` when gt = 0 and the
estimate is not 0; 0 when both are 0); the signed error is kept beside it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence

import numpy as np

from pepperq.capture.camera_motion import CameraFactory, camera_motions
from pepperq.capture.ground_truth import GroundTruth, iter_ground_truth
from pepperq.capture.manifest import (MANIFEST_NAME, CaptureError, Manifest, SubRegionRef, find_sub_regions, iter_dates,
                                      load_manifest)
from pepperq.config import LIMIT_TWINS, TrackerConfig
from pepperq.evaluate.grids import DEFAULT_GRID
from pepperq.evaluate.oracle import DetectionNoise, degrade_detections, scene_shift_from_gt
from pepperq.track.boxes import centres_x
from pepperq.track.count_rule import count_by_quality
from pepperq.track.registry import make_tracker
from pepperq.track.sequence import track_sequence
from pepperq.track.tracks import Track
from pepperq.capture.sources import batched, open_frames
from pepperq.types import Detections, FrameDetector, QualityClasses

__all__ = [
    "CountRow",
    "CountTable",
    "DetectionNoise",
    "SubRegionSequence",
    "capture_qualities",
    "count_error_objective",
    "degrade_detections",
    "evaluate_counts",
    "gt_detections",
    "load_sequences",
    "load_sub_regions",
    "percent_error",
    "run_tracker",
    "scene_shift_from_gt",
    "select_sequences",
    "tune_mean_score_per_quality",
    "tune_tracker",
]

log = logging.getLogger(__name__)

#: An image source for motion compensation: a factory giving ``(frame_index, BGR image)`` in order.
ImageFactory = Callable[[], Iterable[tuple[int, np.ndarray]]]


@dataclass(frozen=True)
class SubRegionSequence:
    """One sub-region's detections beside its ground truth.

    Attributes:
        ref: where it is (date, row, sub-region).
        manifest: its manifest (frame size, direction, frame rate).
        ground_truth: its ground truth.
        detections: one :class:`Detections` per frame, frame 0 first.
        images: optional factory of ``(frame_index, image)`` pairs; used only by motion compensation.
        cameras: optional frame index -> :class:`~pepperq.types.CameraMotion` (odometry + depth), for
            ``motion = "odometry"`` / ``"auto"``; ``None`` when the capture has no odometry.
    """

    ref: SubRegionRef
    manifest: Manifest
    ground_truth: GroundTruth
    detections: Sequence[Detections]
    images: ImageFactory | None = None
    cameras: CameraFactory | None = None


def _frame_count(gt: GroundTruth, manifest: Manifest) -> int:
    if manifest.num_frames is not None:
        return int(manifest.num_frames)
    return int(gt.frame.max()) + 1 if gt.frame.size else 0


def _quality_indices(names: np.ndarray, qualities: QualityClasses, where: str) -> np.ndarray:
    uniq, inv = np.unique(names.astype(str), return_inverse=True)
    try:
        lut = np.array([qualities.index(u) for u in uniq], np.int64)
    except KeyError as exc:
        raise CaptureError(f"{where}: ground truth has {exc.args[0]}") from None
    return lut[inv] if uniq.size else np.zeros(0, np.int64)


def gt_detections(
    gt: GroundTruth, manifest: Manifest, qualities: QualityClasses, min_visible_fraction: float = 0.0,
    where: str = "ground truth",
) -> list[Detections]:
    """Ground-truth boxes as detections (score 1, one-hot quality), one per frame.

    Args:
        gt: the sub-region's ground truth.
        manifest: its manifest (for the number of frames).
        qualities: the quality classes (GT names are mapped to their indices).
        min_visible_fraction: drop boxes of fruit less visible than this.
        where: names the source in errors.

    Returns:
        list of ``num_frames`` :class:`Detections` (empty for frames without fruit).

    Raises:
        CaptureError: a GT quality name is not one of ``qualities``.
    """
    n = _frame_count(gt, manifest)
    q = _quality_indices(gt.quality, qualities, where)
    keep = gt.visible_fraction >= min_visible_fraction
    frame, xyxy, q = gt.frame[keep], gt.xyxy[keep], q[keep]
    bounds = np.searchsorted(frame, np.arange(n + 1))
    k = len(qualities)
    return [Detections.from_labels(xyxy[bounds[f]:bounds[f + 1]], q[bounds[f]:bounds[f + 1]], k) for f in range(n)]


def load_sub_regions(captures: str | Path, dates: Sequence[str] | None = None) -> list[tuple[SubRegionRef, Manifest, GroundTruth]]:
    """Every sub-region with ground truth under ``captures`` (optionally only some dates).

    Sub-regions without ground truth are skipped with a warning.

    Raises:
        CaptureError: a manifest or ground-truth file is invalid (the message names it), or no
            sub-region with ground truth was found.
    """
    out = list(iter_ground_truth(captures, dates or None))
    if not out:
        raise CaptureError(f"{captures}: no sub-region with ground truth found")
    return out


def capture_qualities(captures: Sequence[str | Path]) -> QualityClasses:
    """The quality classes the captures' manifests name (their ``qualities``: the crop's classes).

    Every manifest that names qualities must name the same ones; when none does, the default
    (pepper) classes (:class:`~pepperq.types.QualityClasses`), as the oracle assumes.

    Raises:
        CaptureError: two manifests name different qualities (the message names both folders).
    """
    found: tuple[str, ...] | None = None
    where = ""
    for folder in captures:
        for day in iter_dates(folder):
            for ref in find_sub_regions(folder, day).found:
                names = load_manifest(ref.path).qualities
                if names is None:
                    continue
                if found is not None and tuple(names) != found:
                    raise CaptureError(f"{ref.path}: qualities {list(names)} differ from {list(found)} of {where}")
                found, where = tuple(names), str(ref.path)
    return QualityClasses(found) if found else QualityClasses()


def _image_factory(ref: SubRegionRef, manifest: Manifest) -> ImageFactory:
    def frames() -> Iterator[tuple[int, np.ndarray]]:
        from pepperq.capture.sources import open_frames

        for frame in open_frames(ref.path, manifest):
            yield frame.index, frame.image

    return frames


def capture_fingerprint(ref: SubRegionRef) -> str:
    """Identifies one capture for the detections cache: its absolute folder and its manifest file's
    bytes and modification time (a capture re-written in place gets a new one)."""
    manifest = ref.path / MANIFEST_NAME
    st = manifest.stat()
    digest = hashlib.sha256(manifest.read_bytes()).hexdigest()[:16]
    return f"{ref.path.resolve()}|{digest}|{st.st_mtime_ns}"


def model_detections(
    ref: SubRegionRef, manifest: Manifest, detector: FrameDetector, num_frames: int, batch_size: int = 8,
    min_score: float = 0.0, cache_dir: str | Path | None = None,
) -> list[Detections]:
    """A real detector's detections for every frame of a sub-region (empty for skipped frames).

    Args:
        ref / manifest: the sub-region.
        detector: any :class:`~pepperq.types.FrameDetector` (e.g. ``pepperq.detect.load_detector(path)``).
        num_frames: length of the returned list (frames beyond the source stay empty).
        batch_size: frames per detector call.
        min_score: drop detections scored below this (the tracker applies its own ``min_score`` too).
        cache_dir: if given, detections are kept in ``<cache_dir>/<detector version>/<date>/<row>/<sub>.npz``
            and read back on the next call (tuning runs the tracker many times on the same detections).
            A cached file is used only if it was made from this very capture (its folder and manifest,
            see :func:`capture_fingerprint`): two farms with the same dates and rows share cache paths.
    """
    k = len(detector.qualities)
    cache = source = None
    if cache_dir is not None:
        source = capture_fingerprint(ref)
        cache = Path(cache_dir) / detector.version / ref.date.isoformat() / ref.row / f"{ref.sub_region}.npz"
        if cache.is_file():
            with np.load(cache) as z:
                bounds, xyxy, scores, probs = z["bounds"], z["xyxy"], z["scores"], z["probs"]
                cached_source = str(z["source"]) if "source" in z.files else None
            if len(bounds) == num_frames + 1 and cached_source == source:
                return [Detections(xyxy[a:b], scores[a:b], probs[a:b]) for a, b in zip(bounds[:-1], bounds[1:])]
            log.info("%s: cached detections in %s are from another capture; recomputing", ref.key, cache)
    out = [Detections.empty(k) for _ in range(num_frames)]
    for batch in batched(open_frames(ref.path, manifest), batch_size):
        for frame, dets in zip(batch, detector.detect_batch([f.image for f in batch], [f.index for f in batch])):
            if frame.index < num_frames:
                out[frame.index] = dets.filter(min_score)
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        tmp = cache.with_suffix(".tmp.npz")
        np.savez(tmp, source=np.array(source), bounds=np.cumsum([0] + [len(d) for d in out]),
                 xyxy=np.concatenate([d.xyxy for d in out]) if out else np.zeros((0, 4), np.float32),
                 scores=np.concatenate([d.scores for d in out]) if out else np.zeros(0, np.float32),
                 probs=np.concatenate([d.quality_probs for d in out]) if out else np.zeros((0, k), np.float32))
        tmp.replace(cache)
    return out


def load_sequences(
    captures: str | Path,
    qualities: QualityClasses,
    detections: str = "gt",
    dates: Sequence[str] | None = None,
    noise: DetectionNoise = DetectionNoise(),
    seed: int = 0,
    with_images: bool = False,
    min_visible_fraction: float = 0.3,
    detector: FrameDetector | None = None,
    detections_cache: str | Path | None = None,
    with_cameras: bool = False,
) -> list[SubRegionSequence]:
    """Sub-region sequences with detections from the ground-truth oracle, its degraded copy, or a model.

    Args:
        captures: the captures folder.
        qualities: the quality classes.
        detections: ``"gt"`` (ground-truth boxes), ``"gt-noisy"`` (:func:`degrade_detections`) or
            ``"model"`` (``detector`` run on the frames, :func:`model_detections`).
        dates: only these ``YYYY-MM-DD`` dates (default: all).
        noise: the degradation for ``"gt-noisy"``.
        seed: base seed for the degradation (each sub-region gets its own stream).
        with_images: attach an image factory (needed for image-based motion compensation).
        with_cameras: attach the odometry + depth of captures that have them (``motion = "odometry"``).
        min_visible_fraction: ground-truth boxes of fruit less visible than this are not turned
            into detections (default 0.3, the simulator's counting rule: a fruit never that visible
            is not counted, and a detector is not expected to find it).

    Raises:
        ValueError: unknown ``detections`` source, or ``"model"`` without a detector.
    """
    if detections not in ("gt", "gt-noisy", "model"):
        raise ValueError(f"detections must be 'gt', 'gt-noisy' or 'model', got {detections!r}")
    if detections == "model" and detector is None:
        raise ValueError("detections='model' needs a detector")
    out = []
    for i, (ref, manifest, gt) in enumerate(load_sub_regions(captures, dates)):
        dets = gt_detections(gt, manifest, qualities, min_visible_fraction, where=str(ref.path))
        if detections == "model":
            dets = model_detections(ref, manifest, detector, len(dets), cache_dir=detections_cache)
        elif detections == "gt-noisy":
            dets = degrade_detections(dets, manifest.frame_size, noise, seed=seed * 1_000_003 + i,
                                      scene_shift_px=scene_shift_from_gt(gt))
        cams = camera_motions(ref.path, manifest) if with_cameras else None
        out.append(SubRegionSequence(ref, manifest, gt, dets, _image_factory(ref, manifest) if with_images else None,
                                     cams))
    return out


def run_tracker(
    seq: SubRegionSequence, cfg: TrackerConfig, qualities: QualityClasses, tracker: str = "paper", frame_step: int = 1,
) -> list[Track]:
    """Track one sub-region, optionally at a reduced frame rate (the loop of the nightly run:
    :func:`pepperq.track.sequence.track_sequence`).

    Args:
        seq: the sequence.
        cfg: tracker configuration.
        qualities: the quality classes (K).
        tracker: a registered tracker name (:func:`pepperq.track.registry.tracker_names`).
        frame_step: keep every ``frame_step``-th frame (1 = full rate, 4 = a quarter of it).

    Returns:
        the tracks; their frame indices count the *kept* frames (frame f is original f * step).

    Raises:
        ValueError: ``frame_step`` < 1 or an unknown tracker.
    """
    if frame_step < 1:
        raise ValueError(f"frame_step must be >= 1, got {frame_step}")
    t = make_tracker(tracker, cfg, seq.manifest.frame_size, seq.manifest.direction, len(qualities),
                     frame_rate_hz=seq.manifest.frame_rate_hz / frame_step)
    use_images = (cfg.motion_needs_images or getattr(t, "wants_images", False)) and seq.images is not None
    kept = range(0, len(seq.detections), frame_step)
    cams = seq.cameras if cfg.needs_odometry else None  # the baselines use them only to count
    return track_sequence(_kept_frames(seq, kept, use_images, cams), t, len(qualities), use_images=use_images,
                          num_frames=len(kept))


def _kept_frames(seq: SubRegionSequence, kept: range, use_images: bool,
                 cameras: CameraFactory | None = None) -> Iterator[tuple]:
    """``(kept frame number, detections, image or None, camera or None)`` of the kept frames ``kept``."""
    it = iter(seq.images()) if use_images else None
    pending: tuple[int, np.ndarray] | None = None
    for n, f in enumerate(kept):
        image = None
        if it is not None:
            # Advance the image stream to frame f (frames may have been skipped as corrupt).
            while pending is None or pending[0] < f:
                pending = next(it, (10**12, None))
            if pending[0] == f:
                image = pending[1]
        yield n, seq.detections[f], image, (cameras(f) if cameras is not None else None)


def percent_error(estimated: int, gt: int) -> float | None:
    """``100 * |estimated - gt| / gt``; 0 when both are 0; ``None`` when only gt is 0."""
    if gt == 0:
        return 0.0 if estimated == 0 else None
    return 100.0 * abs(estimated - gt) / gt


@dataclass(frozen=True)
class CountRow:
    """Estimated vs ground-truth counts of one group (a sub-region, a day, or all combined)."""

    level: str  # "sub_region" | "day" | "combined"
    key: str  # "2026-12-01/row-01/sub-01", "2026-12-01" or "combined"
    estimated: dict[str, int]
    ground_truth: dict[str, int]

    @property
    def error_pct(self) -> dict[str, float | None]:
        return {k: percent_error(self.estimated[k], self.ground_truth[k]) for k in self.estimated}

    @property
    def signed_error(self) -> dict[str, int]:
        return {k: self.estimated[k] - self.ground_truth[k] for k in self.estimated}

    def to_json(self) -> dict[str, Any]:
        return {"level": self.level, "key": self.key, "estimated": self.estimated, "ground_truth": self.ground_truth,
                "error_pct": self.error_pct, "signed_error": self.signed_error}


@dataclass(frozen=True)
class CountTable:
    """The tracking-results table, with the settings that produced it."""

    qualities: tuple[str, ...]
    rows: tuple[CountRow, ...]
    settings: dict[str, Any] = field(default_factory=dict)
    mot: dict[str, dict[str, float]] | None = None

    @property
    def combined(self) -> CountRow:
        return next(r for r in self.rows if r.level == "combined")

    def summary(self) -> dict[str, Any]:
        """Headline figures: combined total / per-quality % error, worst quality, per-sub-region mean |error|."""
        comb = self.combined
        subs = [r for r in self.rows if r.level == "sub_region"]
        sub_err = [r.error_pct["total"] for r in subs if r.error_pct["total"] is not None]
        q_err = [comb.error_pct[q] for q in self.qualities]
        out = {
            "total_error_pct": comb.error_pct["total"],
            "quality_error_pct": dict(zip(self.qualities, q_err)),
            "max_quality_error_pct": None if any(e is None for e in q_err) else max(q_err, default=0.0),
            "mean_abs_sub_region_total_error_pct": float(np.mean(sub_err)) if sub_err else None,
            "estimated_total": comb.estimated["total"],
            "gt_total": comb.ground_truth["total"],
        }
        if self.mot and "COMBINED" in self.mot:
            out["HOTA"] = self.mot["COMBINED"]["HOTA"]
            out["MOTA"] = self.mot["COMBINED"]["MOTA"]
            out["IDF1"] = self.mot["COMBINED"]["IDF1"]
        return out

    def to_json(self) -> dict[str, Any]:
        return {"qualities": list(self.qualities), "settings": self.settings, "summary": self.summary(),
                "rows": [r.to_json() for r in self.rows], "mot": self.mot}

    def to_text(self, levels: Sequence[str] = ("sub_region", "day", "combined")) -> str:
        """The table as the paper lays it out: Estimated / GT / Percent error lines per group."""
        cols = list(self.qualities) + ["total"]
        width = max([len(r.key) for r in self.rows] + [10]) + 14
        head = f"{'group':<{width}}" + "".join(f"{c:>9}" for c in cols)
        lines = [head, "-" * len(head)]

        def fmt_err(v: float | None) -> str:
            return "n/a" if v is None else f"{v:.1f}%"

        for r in self.rows:
            if r.level not in levels:
                continue
            lines.append(f"{r.key + ' (Estimated)':<{width}}" + "".join(f"{r.estimated[c]:>9d}" for c in cols))
            lines.append(f"{r.key + ' (GT)':<{width}}" + "".join(f"{r.ground_truth[c]:>9d}" for c in cols))
            err = r.error_pct
            lines.append(f"{r.key + ' (% error)':<{width}}" + "".join(f"{fmt_err(err[c]):>9}" for c in cols))
            lines.append("")
        return "\n".join(lines).rstrip() + "\n"


def _gt_counts(gt: GroundTruth, qualities: QualityClasses, where: str) -> dict[str, int]:
    unknown = sorted(set(gt.counts) - set(qualities.names))
    if unknown:
        raise CaptureError(f"{where}: ground-truth counts name unknown qualities {unknown}")
    counts = {q: int(gt.counts.get(q, 0)) for q in qualities.names}
    counts["total"] = sum(counts.values())
    return counts


def _add(a: dict[str, int], b: dict[str, int]) -> dict[str, int]:
    return {k: a.get(k, 0) + b[k] for k in b}


def _mot_rows(seq: SubRegionSequence, tracks: Sequence[Track], cfg: TrackerConfig, frame_step: int,
              min_visible_fraction: float):
    """GT and tracker MOT rows restricted to the counting region (outside Z_start and Z_stop)."""
    from pepperq.evaluate.mot import gt_to_mot, tracks_to_mot

    gt_rows = gt_to_mot(seq.ground_truth, min_visible_fraction=min_visible_fraction)
    gt_rows = gt_rows[(gt_rows[:, 0] - 1) % frame_step == 0]
    gt_rows[:, 0] = (gt_rows[:, 0] - 1) // frame_step + 1
    trk_rows = tracks_to_mot(tracks)
    width = float(seq.manifest.frame_size[0])
    lo = cfg.stop_zone_frac if seq.manifest.direction == "right_to_left" else cfg.start_zone_frac
    hi = 1.0 - (cfg.start_zone_frac if seq.manifest.direction == "right_to_left" else cfg.stop_zone_frac)

    def inside(rows: np.ndarray) -> np.ndarray:
        cx = centres_x(np.column_stack([rows[:, 2:4], rows[:, 2:4] + rows[:, 4:6]]))
        return (cx > lo * width) & (cx < hi * width)

    return gt_rows[inside(gt_rows)], trk_rows[inside(trk_rows)]


def evaluate_counts(
    sequences: Sequence[SubRegionSequence],
    cfg: TrackerConfig,
    qualities: QualityClasses,
    tracker: str = "paper",
    frame_step: int = 1,
    with_mot: bool = False,
    settings: Mapping[str, Any] | None = None,
    mot_min_visible_fraction: float = 0.3,
    mot_export_dir: str | Path | None = None,
) -> CountTable:
    """Track every sub-region and tabulate estimated vs ground-truth counts.

    Args:
        sequences: the sub-regions (any detection source).
        cfg: tracker configuration.
        qualities: the quality classes.
        tracker: a registered tracker name (:func:`pepperq.track.registry.tracker_names`).
        frame_step: evaluate at 1/frame_step of the frame rate.
        with_mot: also compute HOTA / MOTA / IDF1 per sub-region and combined, on the counting
            region (box centres outside Z_start and Z_stop, for ground truth and tracks alike).
        settings: recorded in the table (e.g. the detection source).
        mot_min_visible_fraction: for the MOT metrics, ground-truth boxes of fruit less visible
            than this are ignored (neither a miss nor a match), as the detections leave them out.
        mot_export_dir: with ``with_mot``, also write the MOTChallenge files TrackEval reads:
            ``gt/<seq>/gt/gt.txt`` + ``seqinfo.ini`` and ``trackers/<tracker>/data/<seq>.txt``, where
            ``<seq>`` is the sub-region key with ``/`` replaced by ``_``.

    Returns:
        CountTable with one row per sub-region (sorted), per day and one combined row.
    """
    if not sequences:
        raise ValueError("evaluate_counts needs at least one sub-region sequence")
    sub_rows: list[CountRow] = []
    per_day: dict[str, tuple[dict, dict]] = {}
    total: tuple[dict, dict] = ({}, {})
    mot_in: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    tracking_s = 0.0
    frames = 0
    for seq in sorted(sequences, key=lambda s: s.ref.key):
        t0 = time.perf_counter()
        tracks = run_tracker(seq, cfg, qualities, tracker=tracker, frame_step=frame_step)
        tracking_s += time.perf_counter() - t0
        frames += len(range(0, len(seq.detections), frame_step))
        est = count_by_quality(tracks, qualities)
        gt = _gt_counts(seq.ground_truth, qualities, str(seq.ref.path))
        sub_rows.append(CountRow("sub_region", seq.ref.key, est, gt))
        day = seq.ref.date.isoformat()
        e0, g0 = per_day.get(day, ({}, {}))
        per_day[day] = (_add(e0, est), _add(g0, gt))
        total = (_add(total[0], est), _add(total[1], gt))
        if with_mot:
            mot_in[seq.ref.key] = _mot_rows(seq, tracks, cfg, frame_step, mot_min_visible_fraction)
        log.debug("%s: estimated %s, gt %s", seq.ref.key, est, gt)
    rows = sub_rows + [CountRow("day", d, e, g) for d, (e, g) in sorted(per_day.items())]
    rows.append(CountRow("combined", "combined", *total))
    mot = None
    if with_mot and mot_export_dir is not None:
        _export_mot(Path(mot_export_dir), tracker, mot_in, {q.ref.key: q for q in sequences}, frame_step)
    if with_mot:
        from pepperq.evaluate.mot import mot_metrics

        mot = mot_metrics(mot_in)
        if len(mot_in) == 1:
            mot["COMBINED"] = next(iter(mot.values()))
    s = {"tracker": tracker, "frame_step": frame_step, "tracker_config": dataclasses.asdict(cfg),
         "frames": frames, "tracking_s": tracking_s}
    s.update(settings or {})
    return CountTable(tuple(qualities.names), tuple(rows), s, mot)


def _export_mot(root: Path, tracker: str, mot_in: Mapping[str, tuple[np.ndarray, np.ndarray]],
                seqs: Mapping[str, SubRegionSequence], frame_step: int) -> None:
    from pepperq.evaluate.mot import write_mot_txt

    for key, (gt_rows, trk_rows) in mot_in.items():
        name = key.replace("/", "_")
        m = seqs[key].manifest
        write_mot_txt(root / "gt" / name / "gt" / "gt.txt", gt_rows)
        n = len(range(0, len(seqs[key].detections), frame_step))
        (root / "gt" / name / "seqinfo.ini").write_text(
            f"[Sequence]\nname={name}\nseqLength={n}\nimWidth={m.frame_size[0]}\nimHeight={m.frame_size[1]}\n"
            f"frameRate={m.frame_rate_hz / frame_step:g}\nimDir=frames\nimExt=.jpg\n", encoding="utf-8")
        write_mot_txt(root / "trackers" / tracker / "data" / f"{name}.txt", trk_rows)
    log.info("wrote MOTChallenge files of %d sequences under %s", len(mot_in), root)


def count_error_objective(table: CountTable) -> tuple[float, float]:
    """The tuning objective (lower is better): (sum over sub-regions of |total error|, sum of
    per-quality |errors|) — the first is minimised, the second breaks ties."""
    subs = [r for r in table.rows if r.level == "sub_region"]
    total = float(sum(abs(r.signed_error["total"]) for r in subs))
    per_q = float(sum(abs(r.signed_error[q]) for r in subs for q in table.qualities))
    return total, per_q


_TUNE_STATE: tuple = ()


def _tune_init(train: Sequence[SubRegionSequence], base: TrackerConfig, qualities: QualityClasses) -> None:
    global _TUNE_STATE
    _TUNE_STATE = (train, base, qualities)


def _tune_worker_init(train: Sequence[SubRegionSequence], base: TrackerConfig, qualities: QualityClasses) -> None:
    import sys

    if "torch" in sys.modules:  # a forked child must not enter the parent's OpenMP thread pool
        sys.modules["torch"].set_num_threads(1)
    _tune_init(train, base, qualities)


def _tune_point(params: dict[str, Any]) -> dict[str, Any]:
    train, base, qualities = _TUNE_STATE
    table = evaluate_counts(train, dataclasses.replace(base, **params), qualities)
    return {"params": params, "objective": count_error_objective(table), "summary": table.summary()}


def _base_for_grid(base: TrackerConfig, names: Sequence[str]) -> TrackerConfig:
    """``base`` with the twin of every track limit the grid searches turned off (:data:`LIMIT_TWINS`).

    A grid over ``min_track_detections`` on a base with the speed-free ``min_track_visible_frac`` (or the
    other way round) searches the grid's form of the limit: the base's twin is set to its off value, and the
    log says so. A grid over both forms of one limit is refused.
    """
    for frac, frames, off in LIMIT_TWINS:
        if frac in names and frames in names:
            raise ValueError(f"grid searches both {frac} and {frames}: they are one limit (speed-free and in "
                             "frames); search one of them")
        if frames in names and getattr(base, frac) > 0:
            log.info("tuning: the grid searches %s, so the base's %s = %s is turned off", frames, frac,
                     getattr(base, frac))
            base = dataclasses.replace(base, **{frac: 0.0})
        elif frac in names and getattr(base, frames) != off:
            log.info("tuning: the grid searches %s, so the base's %s = %s is turned off (%s)", frac, frames,
                     getattr(base, frames), off)
            base = dataclasses.replace(base, **{frames: off})
    return base


def tune_tracker(
    train: Sequence[SubRegionSequence],
    base: TrackerConfig,
    qualities: QualityClasses,
    grid: Mapping[str, Sequence[float]] = DEFAULT_GRID,
    workers: int = 1,
) -> tuple[TrackerConfig, list[dict[str, Any]]]:
    """Grid search of tracker thresholds on the train split, minimising count error.

    Args:
        train: the train sub-regions (never the eval split).
        base: the configuration whose other fields are kept.
        qualities: the quality classes.
        grid: field name -> values to try (every combination).
        workers: processes evaluating grid points in parallel (forked; the result is the same for any number).

    Returns:
        (best configuration, one result per grid point sorted best first: params, objective, summary).

    A grid over one form of a track limit (``min_track_detections`` or the speed-free
    ``min_track_visible_frac``, :data:`~pepperq.config.LIMIT_TWINS`) turns the base's other form off.

    Raises:
        ValueError: empty train split, a grid key that is not a TrackerConfig field, or a grid over both forms
            of one track limit.
    """
    if not train:
        raise ValueError("tune_tracker needs at least one train sub-region")
    names = list(grid)
    valid = {f.name for f in dataclasses.fields(TrackerConfig)}
    bad = sorted(set(names) - valid)
    if bad:
        raise ValueError(f"grid keys {bad} are not TrackerConfig fields")
    base = _base_for_grid(base, names)
    points = [dict(zip(names, values)) for values in itertools.product(*(grid[n] for n in names))]
    if workers > 1 and len(points) > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        # Forked workers share the sequences copy-on-write; each evaluates whole grid points.
        ctx = multiprocessing.get_context("fork")
        with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_tune_worker_init,
                                 initargs=(train, base, qualities)) as pool:
            results = list(pool.map(_tune_point, points, chunksize=max(1, len(points) // (8 * workers))))
    else:
        _tune_init(train, base, qualities)
        results = [_tune_point(params) for params in points]
    # Ties keep grid order after the paper's values sort first (stable sort, paper defaults win ties).
    paper = {n: getattr(TrackerConfig(), n) for n in names}
    results.sort(key=lambda r: (r["objective"], r["params"] != paper))
    best = dataclasses.replace(base, **results[0]["params"])
    log.info("tuning: best %s objective %s over %d points", results[0]["params"], results[0]["objective"], len(results))
    return best, results


#: The tie-break level of each per-quality objective level (``tune_mean_score_per_quality``).
_TIE_LEVEL = {"day": "sub_region", "sub_region": "combined", "combined": "day"}

#: Candidate per-quality track mean-score limits (``tune_mean_score_per_quality``).
DEFAULT_MEAN_SCORE_VALUES: tuple[float, ...] = (0.0, 0.5, 0.6, 0.65, 0.7, 0.75, 0.8, 0.85, 0.9, 0.95)


def tune_mean_score_per_quality(
    train: Sequence[SubRegionSequence],
    base: TrackerConfig,
    qualities: QualityClasses,
    values: Sequence[float] = DEFAULT_MEAN_SCORE_VALUES,
    level: str = "day",
) -> tuple[TrackerConfig, list[dict[str, Any]]]:
    """Choose one track mean-score limit per quality class on the train split (after the grid search).

    The limit is applied last, to each finished track by its fused quality, so a quality's counts
    depend only on its own limit: one tracker run per candidate value gives every quality's counts at
    that value, and each quality takes the value that minimises its own error - exactly, with
    ``len(values)`` runs instead of ``len(values) ** K``.

    Args:
        train: the train sub-regions (never the eval split).
        base: the configuration to start from (e.g. :func:`tune_tracker`'s best); its other fields are kept.
        qualities: the quality classes.
        values: candidate limits in [0, 1].
        level: what a quality's error is summed over (the objective, lower is better): ``"day"`` (default:
            |error| of each night's total, summed over nights; a limit must hold on every night, dense
            or sparse foliage, not only cancel out over the split), ``"sub_region"`` (|error| per
            sub-region, which also punishes errors that cancel within a night) or ``"combined"`` (the
            split's one total). Ties are broken by the next level in that cycle: a day objective by the
            sub-region sum, a sub-region one by the combined error, a combined one by the day sum.

    Returns:
        (``base`` with ``min_track_mean_score_per_quality`` set, one result per value: value and, per
        quality, its objective and error %). Ties left take the value nearest ``base``'s own limit,
        then the smaller.

    Raises:
        ValueError: empty train split, no values, or an unknown level.
    """
    if not train:
        raise ValueError("tune_mean_score_per_quality needs at least one train sub-region")
    if not values:
        raise ValueError("tune_mean_score_per_quality needs at least one candidate value")
    if level not in _TIE_LEVEL:
        raise ValueError(f"level must be 'day', 'sub_region' or 'combined', got {level!r}")
    results = []
    for v in values:
        cfg = dataclasses.replace(base, min_track_mean_score=float(v), min_track_mean_score_per_quality=())
        table = evaluate_counts(train, cfg, qualities)
        combined = next(r for r in table.rows if r.level == "combined")

        def err(q: str, lvl: str) -> float:
            return float(sum(abs(r.signed_error[q]) for r in table.rows if r.level == lvl))

        per_q = {q: {"objective": (err(q, level), err(q, _TIE_LEVEL[level])),
                     "error_pct": combined.error_pct[q], "signed_error": combined.signed_error[q]}
                 for q in qualities.names}
        results.append({"value": float(v), "per_quality": per_q, "summary": table.summary()})
    current = base.min_track_mean_score
    chosen = tuple(
        min(results, key=lambda r: (r["per_quality"][q]["objective"], abs(r["value"] - current), r["value"]))["value"]
        for q in qualities.names)
    log.info("per-quality mean-score limits %s over %d values", dict(zip(qualities.names, chosen)), len(values))
    return dataclasses.replace(base, min_track_mean_score_per_quality=chosen), results


def select_sequences(sequences: Sequence[SubRegionSequence], selectors: Sequence[str] | None) -> list[SubRegionSequence]:
    """The sequences a split names.

    Args:
        sequences: all sub-regions.
        selectors: each a date (``2026-12-10``), a row name (``row-01``), or a key prefix
            (``2026-12-10/row-01`` or ``2026-12-10/row-01/sub-02``); ``None`` or empty selects all.

    Returns:
        the matching sequences, in their original order.

    Raises:
        ValueError: a selector matches no sequence (a typo would otherwise silently shrink a split).
    """
    if not selectors:
        return list(sequences)
    out = []
    for seq in sequences:
        key = seq.ref.key
        if any(sel == seq.ref.row or sel == key or key.startswith(sel.rstrip("/") + "/") for sel in selectors):
            out.append(seq)
    for sel in selectors:
        if not any(sel == q.ref.row or sel == q.ref.key or q.ref.key.startswith(sel.rstrip("/") + "/")
                   for q in sequences):
            raise ValueError(f"split selector {sel!r} matches no sub-region (have e.g. {sequences[0].ref.key!r})")
    return out
