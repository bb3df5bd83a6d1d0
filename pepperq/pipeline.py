"""The per-sub-region pipeline: frames -> detector -> tracker -> track store, plus the night's plan and summary.

Everything heavy lives here so orchestration (``flows/``) stays thin: a flow task calls one of
:func:`plan_night`, :func:`run_sub_region`, :func:`refresh_store` or :func:`summarise_night`
with paths, ids and counts, and gets back a small JSON-able dict. pepperq never imports Prefect.

Memory is bounded in the sequence length: frames are decoded in batches, detections are streamed
to Parquet in row groups, and only the tracker's compact per-track log grows with the run.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import functools
import json
import logging
import re
import time
import traceback
from pathlib import Path
from typing import Any, Callable, Iterable, Protocol, Sequence

import numpy as np
import pyarrow as pa

from pepperq.capture.manifest import CaptureError, Manifest, SubRegionRef, find_sub_regions, load_manifest, parse_date
from pepperq.capture.sources import batched, open_frames
from pepperq.capture.camera_motion import camera_motions
from pepperq.config import CaptureConfig, ConfigError, TrackerConfig, farm_tracker, from_mapping, load_farm_config
from pepperq.report import build_night_reports
from pepperq.store.schema import COUNTS, DETECTIONS, RUNS, SCHEMA_VERSION, TRACKS
from pepperq.store.track_store import ATTEMPTS_DIR, StoreError, TrackStore, host_name, new_run_id
from pepperq.track.count_rule import count_by_quality
from pepperq.track.registry import make_tracker, tracker_names
from pepperq.track.sequence import SequenceRun
from pepperq.types import Detections, FrameDetector, QualityClasses, validate_name

__all__ = [
    "DEFAULT_TRACKER",
    "DetectorFactory",
    "ORACLE_MODEL",
    "ORACLE_TRACKER",
    "REFUSED_KEY",
    "TRACKER_SETTINGS",
    "TrackerSettings",
    "check_tracker_name",
    "find_nights",
    "make_detector_factory",
    "model_tracker_settings",
    "night_lock",
    "plan_night",
    "process_sub_region",
    "refresh_store",
    "resolve_tracker_settings",
    "run_sub_region",
    "summarise_night",
    "tracks_table",
]

log = logging.getLogger(__name__)

#: ``model`` value selecting the ground-truth oracle (needs ground truth beside each capture).
ORACLE_MODEL = "oracle"
#: The oracle reports a fruit only when at least this fraction of it is visible: the simulator's counting
#: rule uses 0.3 (``pepperq.simulate.COUNT_MIN_VISIBLE_FRACTION``); slivers seen through leaves otherwise
#: break into many short tracks (3x over-count on a dense night).
ORACLE_MIN_VISIBLE_FRACTION = 0.3
#: The tracker settings of the oracle (its own "model config": it has no file): tuned on the ground truth of
#: farms 2, 6 and 7 (``pepperq tune-tracker --detections gt --grid extended``, then ``--grid relink``;
#: benchmarks/results/tracker_tuning/gt_relink_farms267.json, README: 0.30 % pooled on five
#: unseen farms). The paper's defaults over-count ground-truth boxes too (fragments of half-hidden fruit):
#: on ``pepperq simulate --seed 32 --days 2 --rows 2 --sub-regions 4 --start-date 2026-12-07`` (138 fruit)
#: ``pepperq evaluate-counts --detections gt`` gave +22.5 % with them, -10.9 % with the shipped detector's
#: configs/farm.toml and -2.9 % with these.
ORACLE_TRACKER = {"min_match_iou": 0.2, "boundary_containment": 0.9, "start_zone_frac": 0.1, "stop_zone_frac": 0.1,
                  "relink_max_gap_frames": 60, "relink_max_area_ratio": 3.0}
#: Detection rows buffered before a Parquet row group is written.
DETECTION_FLUSH_ROWS = 65536
#: At most this many skipped frames are listed one by one in the run record (all are counted).
MAX_LISTED_SKIPS = 1000

#: The shipped model's own config (its model card, beside its weights): names it, holds its measured
#: count error and, under ``"tracker"``, the tracker settings tuned for it (read without importing torch).
SHIPPED_MODEL_CARD = Path(__file__).resolve().parent / "models" / "parallel_frcnn_pepper.json"
#: The store key (row, sub-region) of a night's record of capture folders refused at planning: a refused
#: name is never a key itself, so one attempt record per planning lists them all in ``skipped_frames``
#: (``[{"path": <folder inside the night>, "reason"}]``); status ``failed`` while any is refused, ``ok`` once
#: none is. The views ``refused_folders`` and ``failures`` read it (sql/02_summaries.sql); the sub-region
#: views and the report's sub-region queries leave it out.
REFUSED_KEY = ("refused-folders", "planning")
#: The tracker a night runs unless asked for another (``tracker_name``; see pepperq.track.registry).
DEFAULT_TRACKER = "paper"
#: ``tracker_settings`` choices: "auto" (the precedence of :func:`resolve_tracker_settings`) or "paper".
TRACKER_SETTINGS = ("auto", "paper")

ProgressFn = Callable[[int, "int | None"], None]


class DetectorFactory(Protocol):
    """Builds the detector for one sub-region (a model is shared; the oracle reads that capture's truth)."""

    def __call__(self, folder: Path, manifest: Manifest) -> FrameDetector: ...


# --------------------------------------------------------------------------------------------- detectors
@functools.lru_cache(maxsize=4)
def _load_model(model: str | None, num_threads: int | None = None, backend: str = "torch") -> FrameDetector:
    # torch lives in pepperq.detect; import it only when a model is used.
    from pepperq.detect import load_detector

    return load_detector(model, num_threads=num_threads, backend=backend)


def _oracle(folder: Path, manifest: Manifest) -> FrameDetector:
    from pepperq.capture.ground_truth import load_ground_truth
    from pepperq.evaluate.oracle import GroundTruthDetector

    gt = load_ground_truth(folder, manifest)
    if gt is None:
        raise CaptureError(f"{folder / 'manifest.json'}: model 'oracle' needs ground truth, the manifest has none")
    qualities = QualityClasses(manifest.qualities) if manifest.qualities else QualityClasses()
    return GroundTruthDetector(gt, qualities, min_visible_fraction=ORACLE_MIN_VISIBLE_FRACTION)


def make_detector_factory(model: str | None, num_threads: int | None = None,
                          backend: str = "torch") -> DetectorFactory:
    """The detector factory for a flow's ``model`` parameter.

    Args:
        model: ``"oracle"`` (ground truth beside each capture), a path to trained weights, or
            ``None`` for the shipped default model (``pepperq.detect.load_detector(None)``).
            A model is loaded once per process and shared by its sub-regions.
        num_threads: torch intra-op threads of a model (``None``: torch's default).
        backend: what runs a model's backbone, ``"torch"`` or ``"onnxruntime"`` (``pepperq.detect.BACKENDS``;
            ignored by the oracle).
    """
    if model == ORACLE_MODEL:
        return _oracle
    return lambda folder, manifest: _load_model(model, num_threads, backend)


# --------------------------------------------------------------------------------------------- tracker settings
@dataclasses.dataclass(frozen=True)
class TrackerSettings:
    """The tracker settings a run uses and where they came from (both go into every run record)."""

    config: TrackerConfig
    #: In plain words, e.g. "tuned for model parallel_frcnn_pepper 250e52d3bf99 (<card path>)".
    source: str
    #: The tracker that ran (:func:`pepperq.track.registry.tracker_names`).
    tracker_name: str = DEFAULT_TRACKER

    def record(self) -> str:
        """The run record's ``tracker_params``: the settings' values plus ``settings_source``, as JSON,
        and ``tracker_name`` when it is not the paper's tracker (the paper's records stay as they always
        were, so the ``tracker_settings`` view groups a store's old and new nights together)."""
        named = {} if self.tracker_name == DEFAULT_TRACKER else {"tracker_name": self.tracker_name}
        return json.dumps({"settings_source": self.source, **named, **dataclasses.asdict(self.config)},
                          sort_keys=True)


def _model_card(model: str | None) -> Path:
    """The model's own config file: the shipped model's card, or ``<weights>.json`` beside a weights file."""
    return SHIPPED_MODEL_CARD if model is None else Path(model).with_suffix(".json")


def model_tracker_settings(model: str | None) -> TrackerSettings | None:
    """The tracker settings tuned for ``model``, recorded under ``"tracker"`` in its own config file.

    Args:
        model: ``None`` (the shipped model) or a weights file; its config is ``<weights>.json``.

    Returns:
        The settings, or ``None`` when the model's config file is missing or has no ``"tracker"`` table.

    Raises:
        ConfigError: the config file is not JSON, or its tracker table has unknown keys or bad values.
    """
    card = _model_card(model)
    if not card.is_file():
        return None
    try:
        doc = json.loads(card.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{card}: model config unreadable: {exc}") from None
    if not isinstance(doc, dict) or "tracker" not in doc:
        return None
    config = from_mapping(TrackerConfig, doc["tracker"], f"{card}: tracker")
    name = " ".join(str(doc[k]) for k in ("name", "version") if doc.get(k)) or card.stem
    return TrackerSettings(config, f"tuned for model {name} ({card})")


def resolve_tracker_settings(
    model: str | None,
    farm_config: str | Path | None = None,
    tracker: dict[str, Any] | None = None,
    tracker_settings: str = "auto",
    require_tuned: bool = False,
) -> TrackerSettings:
    """The tracker settings a night runs, and their source.

    Precedence: ``tracker`` (explicit values) > ``tracker_settings="paper"`` > the farm config's
    ``[tracker]`` table > the settings tuned for ``model`` (its own config, see
    :func:`model_tracker_settings`; the oracle's: :data:`ORACLE_TRACKER`). The paper's defaults
    (``TrackerConfig()``) only when asked for. Explicit values and a ``[tracker]`` table take the
    paper's defaults for keys they do not give.

    Args:
        model: the flow's ``model`` (``"oracle"``, a weights file, or ``None`` for the shipped model).
        farm_config: the farm TOML file, or ``None``.
        tracker: explicit TrackerConfig values (the flow's ``tracker`` parameter), or ``None``.
        tracker_settings: ``"auto"`` or ``"paper"`` (see :data:`TRACKER_SETTINGS`).
        require_tuned: refuse a model that records no tuned settings (the flows); otherwise such a
            model runs the paper's defaults with a warning.

    Raises:
        ConfigError: a bad choice, farm config or model config, or (``require_tuned``) a model without
            tuned settings and nothing else given.
    """
    if tracker_settings not in TRACKER_SETTINGS:
        raise ConfigError(f"tracker_settings must be one of {TRACKER_SETTINGS}, got {tracker_settings!r}")
    if tracker is not None:
        if tracker_settings == "paper":
            raise ConfigError("give either tracker values or tracker_settings='paper', not both")
        return TrackerSettings(from_mapping(TrackerConfig, tracker, "tracker"),
                               "the tracker values given to the run (keys not given: the paper's defaults)")
    if tracker_settings == "paper":
        return TrackerSettings(TrackerConfig(), "the paper's defaults (asked for)")
    if farm_config is not None:
        table = farm_tracker(farm_config)
        if table is not None:
            return TrackerSettings(table, f"farm config {Path(farm_config).absolute()} [tracker] "
                                          "(keys not given: the paper's defaults)")
    if model == ORACLE_MODEL:
        return TrackerSettings(from_mapping(TrackerConfig, ORACLE_TRACKER, "ORACLE_TRACKER"),
                               "tuned for model 'oracle' on ground-truth boxes (pepperq.pipeline.ORACLE_TRACKER)")
    tuned = model_tracker_settings(model)
    if tuned is not None:
        return tuned
    card = _model_card(model)
    if require_tuned:
        raise ConfigError(
            f"model {model}: no tracker settings tuned for it (no \"tracker\" table in {card}); give a farm "
            "config whose [tracker] table was tuned for it (--farm-config, see pepperq tune-tracker), record them "
            f"in {card}, or ask for the paper's defaults (--tracker-settings paper)")
    log.warning("model %s: no tracker settings tuned for it (no \"tracker\" table in %s): running the paper's "
                "defaults", model, card)
    return TrackerSettings(TrackerConfig(), f"the paper's defaults (model {model} records no tuned settings)")


def check_tracker_name(name: str) -> str:
    """``name`` if it is a registered tracker.

    Raises:
        ValueError: it is not; the message lists the registered names.
    """
    if name not in tracker_names():
        raise ValueError(f"unknown tracker {name!r}; registered trackers: {', '.join(tracker_names())}")
    return name


# --------------------------------------------------------------------------------------------- tables
def _detections_batch(run_id: str, frames: Sequence[int], dets: Sequence[Detections],
                      ids: Sequence[np.ndarray]) -> dict[str, np.ndarray] | None:
    sizes = np.array([len(d) for d in dets], np.int64)
    n = int(sizes.sum())
    if n == 0:
        return None
    xyxy = np.concatenate([d.xyxy for d in dets])
    probs = np.concatenate([d.quality_probs for d in dets])
    return {
        "frame": np.repeat(np.asarray(frames, np.int32), sizes),
        "det_index": np.concatenate([np.arange(s, dtype=np.int32) for s in sizes]),
        "track_id": np.concatenate([np.asarray(i, np.int64) for i in ids]),
        "xyxy": xyxy,
        "score": np.concatenate([d.scores for d in dets]),
        "quality": probs.argmax(axis=1).astype(np.int16),
        "probs": probs,
    }


def _detections_table(run_id: str, parts: list[dict[str, np.ndarray]]) -> pa.Table:
    if not parts:
        return DETECTIONS.empty_table()
    col = lambda k: np.concatenate([p[k] for p in parts])  # noqa: E731
    xyxy, probs = col("xyxy"), col("probs")
    n, k = probs.shape
    return pa.table(
        {
            "run_id": pa.array([run_id] * n, pa.string()),
            "frame": col("frame"),
            "det_index": col("det_index"),
            "track_id": col("track_id"),
            "x1": xyxy[:, 0], "y1": xyxy[:, 1], "x2": xyxy[:, 2], "y2": xyxy[:, 3],
            "score": col("score"),
            "quality": col("quality"),
            "quality_probs": pa.FixedSizeListArray.from_arrays(pa.array(probs.reshape(-1), pa.float32()), k)
            .cast(pa.list_(pa.float32())),
        },
        schema=DETECTIONS,
    )


def tracks_table(tracks: Sequence, qualities: QualityClasses, run_id: str, manifest: Manifest,
                 num_frames: int, min_detections: int = 1) -> pa.Table:
    """One row per track (schema :data:`pepperq.store.schema.TRACKS`).

    ``position_m`` is the track's place on the row from odometry + depth when the tracker placed it
    (``count_rule = "row_position"``: ``Track.row_x_m``, to a few cm); else the row offset plus the frame
    in which the box centre is closest to the image centre times metres per frame (``length_m /
    num_frames``; the manifest has no speed), accurate to about half the camera's field of view, and
    NULL when the manifest lacks ``row_offset_m`` or ``length_m``.

    Args:
        tracks: :class:`pepperq.track.Track` objects.
        qualities: the quality classes (names of ``quality``).
        run_id: the attempt id put on every row.
        manifest: the sub-region's manifest (frame size, row offset, length).
        num_frames: frames in the sequence (for metres per frame).
        min_detections: tracks with fewer detected frames are stored but not ``counted``.
    """
    k = len(qualities)
    cx_mid = manifest.frame_size[0] / 2.0
    m_per_frame = None
    if manifest.row_offset_m is not None and manifest.length_m is not None and num_frames > 0:
        m_per_frame = manifest.length_m / num_frames
    rows: dict[str, list] = {name: [] for name in TRACKS.names}
    for t in tracks:
        det = np.asarray(t.detected, bool)
        boxes = np.asarray(t.xyxy, np.float32)
        seen = boxes[det] if det.any() else boxes
        cx = (seen[:, 0] + seen[:, 2]) / 2.0
        cy = (seen[:, 1] + seen[:, 3]) / 2.0
        wh = seen[:, 2:] - seen[:, :2]
        scores = np.asarray(t.scores, np.float32)[det] if det.any() else np.zeros(1, np.float32)
        frames_seen = np.asarray(t.frames)[det] if det.any() else np.asarray(t.frames)
        if getattr(t, "row_x_m", None) is not None:  # placed by odometry + depth (count_rule "row_position")
            position = float(t.row_x_m)
        elif m_per_frame is not None:
            centre_frame = int(frames_seen[int(np.argmin(np.abs(cx - cx_mid)))])
            position = float(manifest.row_offset_m + centre_frame * m_per_frame)
        else:
            position = None
        votes = np.asarray(t.quality_votes, np.int64).reshape(-1)
        if votes.shape != (k,):
            raise ValueError(f"track {t.track_id}: quality_votes must be ({k},), got {votes.shape}")
        values = {
            "run_id": run_id,
            "track_id": int(t.track_id),
            "first_frame": int(t.first_frame),
            "last_frame": int(t.last_frame),
            "num_frames": int(t.last_frame - t.first_frame + 1),
            "num_detections": int(det.sum()),
            "counted": bool(getattr(t, "counted", True) and det.sum() >= min_detections),
            "first_cx_px": float(cx[0]), "first_cy_px": float(cy[0]),
            "last_cx_px": float(cx[-1]), "last_cy_px": float(cy[-1]),
            "mean_width_px": float(wh[:, 0].mean()), "mean_height_px": float(wh[:, 1].mean()),
            "max_width_px": float(wh[:, 0].max()), "max_height_px": float(wh[:, 1].max()),
            "mean_score": float(scores.mean()), "max_score": float(scores.max()),
            "quality_votes": votes.tolist(),
            "quality": int(t.quality),
            "quality_name": qualities.name(int(t.quality)),
            "position_m": position,
        }
        for name, v in values.items():
            rows[name].append(v)
    return pa.table(rows, schema=TRACKS)


def _counts_table(counts: dict[str, int], qualities: QualityClasses, run_id: str) -> pa.Table:
    return pa.table(
        {
            "run_id": [run_id] * len(qualities),
            "quality": list(range(len(qualities))),
            "quality_name": list(qualities.names),
            "count": [int(counts.get(n, 0)) for n in qualities.names],
        },
        schema=COUNTS,
    )


def _run_record(values: dict[str, Any]) -> pa.Table:
    row = {name: [values.get(name)] for name in RUNS.names}
    return pa.table(row, schema=RUNS)


def _pepperq_version() -> str:
    try:
        from importlib.metadata import version

        return version("pepperq")
    except Exception:  # noqa: BLE001 - metadata missing in a source checkout
        return "unknown"


def _utcnow() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc)


# --------------------------------------------------------------------------------------------- one sub-region
def process_sub_region(
    ref: SubRegionRef,
    detector: FrameDetector | DetectorFactory,
    tracker_cfg: TrackerConfig,
    store: TrackStore,
    batch_size: int = 8,
    *,
    night_run_id: str | None = None,
    run_id: str | None = None,
    progress: ProgressFn | None = None,
    min_detections: int = 1,
    capture: CaptureConfig | None = None,
    publish: bool = True,
    tracker_source: str = "a TrackerConfig given by the caller",
    tracker_name: str = DEFAULT_TRACKER,
) -> dict[str, Any]:
    """Detect, track and count one sub-region and replace its slice in the store atomically.

    On any error the attempt is recorded in the store's ``attempts`` (status ``failed``, with
    the error) and the error is re-raised; the previously published slice stays intact.

    Args:
        ref: the sub-region (``<captures>/<date>/<row>/<sub_region>``).
        detector: a :class:`~pepperq.types.FrameDetector`, or a factory ``(folder, manifest) -> detector``.
        tracker_cfg: the tracker's parameters (recorded in the run record).
        store: the track store.
        batch_size: frames per ``detect_batch`` call (>= 1).
        night_run_id: the nightly run this attempt belongs to (recorded; groups ``night_runs``).
        run_id: this attempt's id (default: a new one).
        progress: called as ``progress(frames_done, frames_expected_or_None)`` after every batch.
        min_detections: tracks detected in fewer frames are stored but not counted.
        capture: how the capture files are read (pixel limit, symlinks leaving ``ref.captures``);
            default :class:`~pepperq.config.CaptureConfig`.
        publish: re-publish the night for the SQL views at the end (a flow leaves it to its
            refresh step, once for the whole night).
        tracker_source: where ``tracker_cfg`` came from, in plain words (recorded with its values in
            the run record's ``tracker_params``; see :class:`TrackerSettings`).
        tracker_name: the tracker to run, one of :func:`pepperq.track.registry.tracker_names`
            (``"paper"``, ``"sort"``, ``"bytetrack"``, ...; any but ``"paper"`` is recorded in
            ``tracker_params`` as ``tracker_name``).

    Returns:
        ``{"key", "run_id", "status": "ok", "frames_read", "frames_skipped", "frames_missing",
        "skip_reasons", "num_detections", "num_tracks", "counts": {quality: n, "total": n},
        "durations_s": {...}}``.

    Raises:
        CaptureError: the manifest or frames cannot be read at all.
        ValueError: ``batch_size`` < 1, an unknown ``tracker_name`` (before anything is recorded), or
            the detector's qualities disagree with the manifest.
        OSError: the store cannot be written.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    check_tracker_name(tracker_name)
    run_id = run_id or new_run_id()
    started = _utcnow()
    t_start = time.perf_counter()
    durations = {"read_s": 0.0, "detect_s": 0.0, "track_s": 0.0, "write_s": 0.0}
    info: dict[str, Any] = {"run_id": run_id, "night_run_id": night_run_id, "batch_size": batch_size,
                            "tracker_params": TrackerSettings(tracker_cfg, tracker_source, tracker_name).record(),
                            "started_at": started, "schema_version": SCHEMA_VERSION,
                            "pepperq_version": _pepperq_version(), "host": host_name()}
    try:
        manifest = load_manifest(ref.path)
        info["frames_expected"] = manifest.num_frames
        det = detector(ref.path, manifest) if not hasattr(detector, "detect_batch") else detector
        info.update(model_name=det.name, model_version=det.version, qualities=list(det.qualities.names))
        qualities: QualityClasses = det.qualities
        if manifest.qualities is not None and tuple(manifest.qualities) != tuple(qualities.names):
            raise ValueError(
                f"{ref.path / 'manifest.json'}: qualities {list(manifest.qualities)} differ from the "
                f"detector's {list(qualities.names)}"
            )
        tracker = make_tracker(tracker_name, tracker_cfg, manifest.frame_size, manifest.direction, len(qualities),
                               frame_rate_hz=manifest.frame_rate_hz)
        run = SequenceRun(tracker, len(qualities), use_images=tracker_cfg.motion_needs_images)
        # Odometry + depth for motion = "odometry" / "auto" and the row-position counting rule (None: the
        # capture has none; the tracker falls back).
        cameras = camera_motions(ref.path, manifest) if tracker_cfg.needs_odometry else None
        source = open_frames(ref.path, manifest, config=capture, root=ref.captures)
        frames_iter = iter(source)
        pending: list[dict[str, np.ndarray]] = []
        pending_rows = 0
        frames_done = 0
        with store.open_slice(ref.date, ref.row, ref.sub_region, run_id) as writer:
            batches = batched(frames_iter, batch_size)
            while True:
                t0 = time.perf_counter()
                batch = next(batches, None)
                durations["read_s"] += time.perf_counter() - t0
                if batch is None:
                    break
                indices = [f.index for f in batch]
                t0 = time.perf_counter()
                dets = det.detect_batch([f.image for f in batch], indices)
                durations["detect_s"] += time.perf_counter() - t0
                if len(dets) != len(batch):
                    raise ValueError(f"detector {det.name} returned {len(dets)} results for {len(batch)} frames")
                t0 = time.perf_counter()
                ids = [run.step(f.index, d, f.image, cameras(f.index) if cameras is not None else None)
                       for d, f in zip(dets, batch)]
                durations["track_s"] += time.perf_counter() - t0
                part = _detections_batch(run_id, indices, dets, ids)
                if part is not None:
                    pending.append(part)
                    pending_rows += len(part["frame"])
                if pending_rows >= DETECTION_FLUSH_ROWS:
                    t0 = time.perf_counter()
                    writer.write_detections(_detections_table(run_id, pending))
                    durations["write_s"] += time.perf_counter() - t0
                    pending, pending_rows = [], 0
                frames_done += len(batch)
                if progress is not None:
                    progress(frames_done, manifest.num_frames)
            if frames_done == 0:
                skips = source.skips
                raise CaptureError(
                    f"{ref.path}: no readable frame ({skips.num_skipped} skipped, {len(skips.missing)} missing "
                    f"of {manifest.num_frames if manifest.num_frames is not None else 'unknown'} expected); "
                    "the sub-region's earlier result, if any, is kept"
                )
            t0 = time.perf_counter()
            # Frames missing at the end are frames in which nothing was seen, as the evaluation counts them.
            num_frames = max(manifest.num_frames or 0, run.frames_fed)
            tracks = run.finish(num_frames)
            durations["track_s"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            writer.write_detections(_detections_table(run_id, pending))
            counts = count_by_quality(tracks, qualities, min_detections=min_detections)
            writer.write_table("tracks", tracks_table(tracks, qualities, run_id, manifest, num_frames, min_detections))
            writer.write_table("counts", _counts_table(counts, qualities, run_id))
            skips = source.skips
            info.update(
                status="ok", frames_read=frames_done, frames_skipped=skips.num_skipped,
                frames_missing=len(skips.missing), skip_reasons=json.dumps(skips.reasons(), sort_keys=True),
                skipped_frames=json.dumps([{"index": s.index, "path": s.path, "reason": s.reason}
                                           for s in skips.skipped[:MAX_LISTED_SKIPS]]),
                num_detections=writer.num_detections, num_tracks=len(tracks), num_counted=counts["total"],
            )
            durations["write_s"] += time.perf_counter() - t0
            info.update(durations, total_s=time.perf_counter() - t_start, finished_at=_utcnow())
            record = _run_record(info)
            writer.write_table("runs", record)
            # Recorded before the commit: if the record cannot be written (a full disk), the slice is
            # aborted and the previous one stays, so a sub-region reported failed never replaces its data.
            store.record_attempt(ref.date, ref.row, ref.sub_region, record)
        if publish:
            store.publish_night(ref.date)
    except BaseException as exc:
        info.update(durations, status="failed", error_type=type(exc).__name__, error=_error_text(exc),
                    total_s=time.perf_counter() - t_start, finished_at=_utcnow())
        try:
            store.record_attempt(ref.date, ref.row, ref.sub_region, _run_record(info))
            if publish:
                store.publish_night(ref.date)
        except Exception:  # noqa: BLE001 - never hide the original error behind a bookkeeping one
            log.exception("%s: could not record the failed attempt", ref.key)
        log.error("%s: failed: %s: %s", ref.key, type(exc).__name__, exc)
        raise
    result = {
        "key": ref.key, "date": ref.date.isoformat(), "row": ref.row, "sub_region": ref.sub_region,
        "run_id": run_id, "status": "ok", "frames_read": frames_done, "frames_skipped": info["frames_skipped"],
        "frames_missing": info["frames_missing"], "skip_reasons": skips.reasons(),
        "num_detections": info["num_detections"], "num_tracks": len(tracks), "counts": counts,
        "durations_s": {k: round(v, 4) for k, v in durations.items()} | {"total_s": round(info["total_s"], 4)},
    }
    log.info("%s: %d frames (%d skipped), %d tracks, %d fruit in %.2f s", ref.key, frames_done,
             info["frames_skipped"], len(tracks), counts["total"], info["total_s"])
    return result


def _error_text(exc: BaseException) -> str:
    text = f"{type(exc).__name__}: {exc}"
    tb = traceback.extract_tb(exc.__traceback__)
    if tb:
        last = tb[-1]
        text += f" (at {Path(last.filename).name}:{last.lineno})"
    return text[:2000]


def run_sub_region(
    captures: str | Path,
    date: str,
    row: str,
    sub_region: str,
    store_root: str | Path,
    model: str | None = None,
    tracker: dict[str, Any] | None = None,
    batch_size: int = 8,
    night_run_id: str | None = None,
    progress: ProgressFn | None = None,
    detector_threads: int | None = None,
    detector_backend: str = "torch",
    capture: dict[str, Any] | None = None,
    publish: bool = True,
    tracker_source: str | None = None,
    tracker_name: str = DEFAULT_TRACKER,
) -> dict[str, Any]:
    """:func:`process_sub_region` from plain values (what a flow task calls).

    Args:
        captures: the capture root; the sub-region is ``<captures>/<date>/<row>/<sub_region>``.
        date: ``YYYY-MM-DD``.
        row, sub_region: names (validated).
        store_root: the track store folder.
        model: see :func:`make_detector_factory`.
        tracker: TrackerConfig values (e.g. ``{"min_score": 0.6}``; keys not given: the paper's defaults);
            ``None``: the settings tuned for ``model`` (:func:`resolve_tracker_settings`).
        batch_size, night_run_id, progress, publish: as for :func:`process_sub_region`.
        detector_threads: torch threads of a model detector (share the cores between parallel tasks).
        detector_backend: what runs a model's backbone (see :func:`make_detector_factory`).
        capture: CaptureConfig values, e.g. ``{"follow_symlinks": True}`` (the flows' ``--follow-symlinks``).
        tracker_source: where ``tracker`` came from (recorded; the flow passes its resolved source).
        tracker_name: the tracker to run (``"paper"``, or e.g. ``"bytetrack"`` for a comparison night;
            :func:`pepperq.track.registry.tracker_names`).

    Returns:
        :func:`process_sub_region`'s result dict.

    Raises:
        ValueError: an unknown ``tracker_name`` (the message lists the registered ones).
    """
    check_tracker_name(tracker_name)
    settings = resolve_tracker_settings(model, tracker=tracker)
    ref = SubRegionRef(Path(captures), parse_date(date, f"{captures}/{date}"), row, sub_region)
    capture_cfg = from_mapping(CaptureConfig, capture or {}, "capture")
    return process_sub_region(ref, make_detector_factory(model, detector_threads, detector_backend),
                              settings.config,
                              TrackStore(store_root), batch_size, night_run_id=night_run_id, progress=progress,
                              capture=capture_cfg, publish=publish, tracker_source=tracker_source or settings.source,
                              tracker_name=tracker_name)


# --------------------------------------------------------------------------------------------- the night
def night_lock(store_root: str | Path, date: str, wait_s: float = 0.0):
    """The night's exclusive lock (:meth:`TrackStore.night_lock`): hold it around a whole nightly run.

    A second run of the same night waits up to ``wait_s`` seconds, then is refused with a
    :class:`~pepperq.store.track_store.StoreError` naming the holder. Entering it removes the temp
    files of that night's writers that were killed.
    """
    return TrackStore(store_root).night_lock(parse_date(str(date), f"{store_root}: night"), wait_s=wait_s)


def plan_night(
    captures: str | Path,
    date: str,
    store_root: str | Path,
    rows: Sequence[str] | None = None,
    night_run_id: str | None = None,
) -> dict[str, Any]:
    """Find a night's sub-regions and validate their manifests.

    Invalid manifests are recorded as failed attempts in the store (so the night's record says
    what failed and why) and left out of ``valid``. Folders refused by discovery (a name that is not
    allowed, a sub-region linked outside the captures), of every row even when ``rows`` is given, are
    logged as warnings and recorded in the store under :data:`REFUSED_KEY` (views ``refused_folders``
    and ``failures``); the record is replaced at every planning, so a fixed folder drops out.

    Returns:
        ``{"date", "valid": [{"row", "sub_region", "num_frames"}], "invalid": [{"row", "sub_region",
        "error"}], "refused": [{"folder", "path", "reason"}]}`` (``folder``: the path inside the night folder).

    Raises:
        CaptureError: there is no capture folder for ``date``.
        ValueError: a name in ``rows`` is not allowed.
    """
    wanted = None if rows is None else {validate_name(r, "row") for r in rows}
    found = find_sub_regions(captures, date)
    store = TrackStore(store_root)
    night = Path(captures) / str(date)
    refused = [{"folder": str(Path(p).relative_to(night)), "path": p, "reason": r} for p, r in found.refused]
    plan: dict[str, Any] = {"date": str(date), "valid": [], "invalid": [], "refused": refused}
    for r in refused:
        log.warning("%s: capture folder %s refused, not counted: %s", date, r["folder"], r["reason"])
    _record_refused(store, str(date), refused, night_run_id)
    for ref in found.found:
        if wanted is not None and ref.row not in wanted:
            continue
        try:
            manifest = load_manifest(ref.path)
        except CaptureError as exc:
            now = _utcnow()
            store.record_attempt(ref.date, ref.row, ref.sub_region, _run_record({
                "run_id": new_run_id(), "night_run_id": night_run_id, "status": "failed",
                "error_type": type(exc).__name__, "error": str(exc)[:2000], "started_at": now, "finished_at": now,
                "schema_version": SCHEMA_VERSION, "pepperq_version": _pepperq_version(), "host": host_name()}))
            plan["invalid"].append({"row": ref.row, "sub_region": ref.sub_region, "error": str(exc)})
            log.error("%s: invalid manifest: %s", ref.key, exc)
            continue
        plan["valid"].append({"row": ref.row, "sub_region": ref.sub_region, "num_frames": manifest.num_frames})
    log.info("%s: %d sub-region(s) to process, %d invalid, %d refused", date, len(plan["valid"]),
             len(plan["invalid"]), len(plan["refused"]))
    return plan


def _record_refused(store: TrackStore, date: str, refused: list[dict[str, str]], night_run_id: str | None) -> None:
    """Record the night's refused folders under :data:`REFUSED_KEY` (status ``failed``; ``ok`` when none)."""
    row, sub_region = REFUSED_KEY
    if not refused and not (store.root / ATTEMPTS_DIR / f"date={date}" / f"row={row}" / f"sub_region={sub_region}").is_dir():
        return  # nothing refused tonight or earlier: no record needed
    now = _utcnow()
    listed = "; ".join(f"{r['folder']!r}: {r['reason']}" for r in refused)
    store.record_attempt(date, row, sub_region, _run_record({
        "run_id": new_run_id(), "night_run_id": night_run_id, "status": "failed" if refused else "ok",
        "error_type": "RefusedFolder" if refused else None,
        "error": f"{len(refused)} capture folder(s) refused at planning, not counted: {listed}"[:2000] if refused else None,
        "skipped_frames": json.dumps([{"path": r["folder"], "reason": r["reason"]} for r in refused]),
        "started_at": now, "finished_at": now, "schema_version": SCHEMA_VERSION,
        "pepperq_version": _pepperq_version(), "host": host_name()}))


#: A folder name that looks like a date (year, month, day; dashes optional), valid or not.
_DATE_LIKE = re.compile(r"^(\d{4})-?(\d{1,2})-?(\d{1,2})")


def find_nights(captures: str | Path, start: str, end: str) -> dict[str, Any]:
    """The capture nights from ``start`` to ``end`` (inclusive), and the folders that look like dates
    in that range but are not capture nights (``2026-02-30``, ``2026-2-28``, ``20260228``, ``2026-02-28.bak``).

    Each refused folder is logged as a warning. Folders that do not look like dates (``latest``,
    ``tmp``) are not nights and are left alone.

    Returns:
        ``{"nights": [date, ...] oldest first, "refused": [{"folder", "path", "reason"}]}``.

    Raises:
        ValueError: ``start`` or ``end`` is not ``YYYY-MM-DD``, or ``end`` is before ``start``.
        CaptureError: ``captures`` is not a folder.
    """
    lo, hi = dt.date.fromisoformat(start), dt.date.fromisoformat(end)
    if hi < lo:
        raise ValueError(f"backfill: end {end} is before start {start}")
    root = Path(captures)
    if not root.is_dir():
        raise CaptureError(f"{root}: the captures folder does not exist")
    found: dict[str, Any] = {"nights": [], "refused": []}
    for p in sorted(root.iterdir()):
        m = _DATE_LIKE.match(p.name)
        if m is None or not (lo.timetuple()[:3] <= tuple(int(g) for g in m.groups()) <= hi.timetuple()[:3]):
            continue
        try:
            day = parse_date(p.name, str(p))
            if not p.is_dir():
                raise CaptureError(f"{p}: is not a folder")
        except CaptureError as exc:
            found["refused"].append({"folder": p.name, "path": str(p), "reason": str(exc)})
            log.warning("%s: not a capture night, skipped: %s", p, exc)
            continue
        found["nights"].append(day)
    return found


def refresh_store(store_root: str | Path) -> list[str]:
    """Publish the store's changed nights and re-create its SQL views; returns the view names.

    When readers keep the database file locked, the nights are still published (the views read
    them through globs, so the new data shows) and only the view re-creation is skipped with a
    warning (returns ``[]``), unless the file does not exist yet.
    """
    store = TrackStore(store_root)
    try:
        return store.refresh_views()
    except StoreError as exc:
        if "locked" not in str(exc) or not store.db_path.is_file():
            raise
        store.publish_all()
        log.warning("%s: views not refreshed, the database is in use: %s", store.db_path, exc)
        return []


def prune_removed(store_root: str | Path, captures: str | Path, date: str, rows: Iterable[str]) -> list[str]:
    """Remove published slices of ``rows`` on ``date`` whose capture folder no longer exists.

    A re-run of a night then leaves exactly the sub-regions that are on disk; a sub-region that
    exists but failed keeps its previous data.

    Returns:
        The removed slice keys.
    """
    store = TrackStore(store_root)
    removed = []
    for row in rows:
        for key in store.slices(date, row):
            if not (Path(captures) / key.date / key.row / key.sub_region).is_dir():
                store.delete_sub_region(key.date, key.row, key.sub_region)
                removed.append(str(key))
    return removed


def summarise_night(
    store_root: str | Path,
    date: str,
    night_run_id: str,
    results: Sequence[dict[str, Any]],
    failures: Sequence[dict[str, Any]],
    out_dir: str | Path | None = None,
    captures: str | Path | None = None,
    farm_config: str | Path | None = None,
) -> dict[str, Any]:
    """The night's summary: per-row counts from SQL, failures, and the reports.

    Builds the night's reports with ``pepperq.report.build_night_reports(store, date, out_dir,
    captures=captures)`` (into ``<out_dir>/<date>/``); if that fails, the error is kept in the
    summary and a Markdown summary table (``summary.md``) is written there instead. Also writes the
    summary as JSON to ``<store>/nights/<date>/<night_run_id>.json``.

    Args:
        store_root: the track store.
        date: ``YYYY-MM-DD``.
        night_run_id: the nightly run's id.
        results: :func:`process_sub_region` result dicts of the sub-regions that succeeded.
        failures: ``{"row", "sub_region", "error"}`` of those that failed.
        out_dir: reports root (default ``<store>/reports``); the night's go to ``<out_dir>/<date>``.
        captures: the capture root, passed to the report (sub-region lengths, ground truth).
        farm_config: the farm TOML file (timezone, row length, labour parameters); ``None`` = defaults.

    Returns:
        ``{"date", "night_run_id", "status": "complete" | "partial" | "failed" | "empty", "rows": [...],
        "qualities", "failures", "frames_read", "sub_regions_ok", "sub_regions_failed", "folders_refused",
        "refused": [{"folder", "reason"}] (capture folders refused at planning: the night is then
        ``partial``), "tracker_settings": [{"source", "tracker_params", "sub_regions"}], "reports": [...],
        "report_dir", "summary_markdown", "report_markdown" (when the report stage made one),
        "report_error" (when it failed: the summary table is written instead)}``.
    """
    store = TrackStore(store_root)
    day = str(date)
    reports_root = Path(out_dir) if out_dir is not None else store.root / "reports"
    table = store.query(store.named_query("night_counts_by_row"), [day]).to_pylist()
    qualities: list[str] = []
    per_row: dict[str, dict[str, int]] = {}
    for r in table:
        if r["quality_name"] not in qualities:
            qualities.append(r["quality_name"])
        per_row.setdefault(r["row"], {})[r["quality_name"]] = int(r["n"])
    rows = [{"row": row, **c, "total": sum(c.values())} for row, c in per_row.items()]
    refused, settings = _night_notes(store, day)
    n_ok, n_failed = len(results), len(failures)
    summary: dict[str, Any] = {
        "date": day, "night_run_id": night_run_id, "status": _night_status(n_ok, n_failed, len(refused)),
        "qualities": qualities, "rows": rows,
        "sub_regions_ok": n_ok, "sub_regions_failed": n_failed, "failures": list(failures),
        "folders_refused": len(refused), "refused": refused, "tracker_settings": settings,
        "frames_read": int(sum(r.get("frames_read", 0) for r in results)),
        "frames_skipped": int(sum(r.get("frames_skipped", 0) for r in results)),
        "processing_s": round(float(sum(r.get("durations_s", {}).get("total_s", 0.0) for r in results)), 3),
    }
    summary["summary_markdown"] = night_markdown(summary)
    made = None
    try:
        made = build_night_reports(store, day, reports_root, captures=captures, farm=load_farm_config(farm_config))
    except Exception as exc:  # noqa: BLE001 - the counts are stored; a report bug must not lose the night
        log.exception("%s: building the night's reports failed; writing the summary table instead", day)
        summary["report_error"] = f"{type(exc).__name__}: {exc}"[:2000]
    if made is not None:
        report_dir = Path(made.out_dir)
        reports = [str(p) for p in (made.index_html, made.markdown_path, made.pdf_path) if p]
        if made.markdown:
            summary["report_markdown"] = made.markdown
    else:
        report_dir = reports_root / day
        report_dir.mkdir(parents=True, exist_ok=True)
        path = report_dir / "summary.md"
        path.write_text(summary["summary_markdown"], encoding="utf-8")
        reports = [str(path)]
    summary["report_dir"] = str(report_dir)
    summary["reports"] = reports
    record_dir = store.night_record_dir(day)
    record_dir.mkdir(parents=True, exist_ok=True)
    (record_dir / f"{night_run_id}.json").write_text(json.dumps(summary, indent=2, default=str), encoding="utf-8")
    return summary


def _night_notes(store: TrackStore, day: str) -> tuple[list[dict], list[dict]]:
    """The night's refused folders and tracker-settings sources, from the store's views.

    Read from the published attempts themselves when the views are older than this pepperq (a reader
    held the database when they were to be refreshed), so a refused folder is never left out.
    """
    refused_sql = "SELECT folder, reason FROM refused_folders WHERE date = ?::DATE ORDER BY folder"
    settings_sql = ("SELECT source, tracker_params, sub_regions FROM tracker_settings WHERE date = ?::DATE "
                    "ORDER BY sub_regions DESC, source")
    try:
        return store.query(refused_sql, [day]).to_pylist(), store.query(settings_sql, [day]).to_pylist()
    except StoreError as exc:
        log.warning("%s: the store's views are out of date (%s); reading a snapshot", day, exc)
    con = store.connect(snapshot=True)
    try:
        return _rows(con.execute(refused_sql, [day])), _rows(con.execute(settings_sql, [day]))
    finally:
        con.close()


def _rows(cur) -> list[dict]:
    names = [d[0] for d in cur.description]
    return [dict(zip(names, r)) for r in cur.fetchall()]


def _night_status(n_ok: int, n_failed: int, n_refused: int) -> str:
    """``empty``, ``complete``, ``failed`` (nothing counted) or ``partial`` (failed sub-regions or refused folders)."""
    if n_ok + n_failed + n_refused == 0:
        return "empty"
    if n_failed + n_refused == 0:
        return "complete"
    return "failed" if n_ok == 0 else "partial"


def night_markdown(summary: dict[str, Any]) -> str:
    """A Markdown table of a night summary's per-row counts and its failures."""
    q = summary["qualities"]
    lines = [f"# Night {summary['date']} — {summary['status']}", "",
             f"{summary['sub_regions_ok']} sub-region(s) processed, {summary['sub_regions_failed']} failed; "
             f"{summary['frames_read']} frames read, {summary['frames_skipped']} skipped.", ""]
    if summary["rows"]:
        lines += ["| row | " + " | ".join(q) + " | total |", "|---" * (len(q) + 2) + "|"]
        for r in summary["rows"]:
            lines.append(f"| {r['row']} | " + " | ".join(str(r.get(n, 0)) for n in q) + f" | {r['total']} |")
    else:
        lines.append("No counts stored for this night.")
    if summary["failures"]:
        lines += ["", "## Failed sub-regions", "", "| row | sub-region | error |", "|---|---|---|"]
        for f in summary["failures"]:
            err = str(f.get("error", "")).replace("|", "\\|").replace("\n", " ")[:300]
            lines.append(f"| {f['row']} | {f['sub_region']} | {err} |")
    if summary.get("refused"):
        lines += ["", "## Refused folders (not counted)", "", "| folder | reason |", "|---|---|"]
        for r in summary["refused"]:
            cells = [str(r[k]).replace("|", "\\|").replace("\n", " ")[:300] for k in ("folder", "reason")]
            lines.append(f"| {cells[0]} | {cells[1]} |")
    for t in summary.get("tracker_settings", []):
        lines += ["", f"Tracker settings: {t['source']} ({t['sub_regions']} sub-region(s))."]
    return "\n".join(lines) + "\n"
