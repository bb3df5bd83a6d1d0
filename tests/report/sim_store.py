"""A small simulated track store for the report tests, written through the store's own write API.

Fruit hang at fixed places along each row; between nights they ripen one quality step with a fixed
probability and ripe fruit are picked with another. Every night's tracks, counts and run records are
written as the pipeline would, so the report's SQL runs against real Parquet and views.
"""

from __future__ import annotations

import datetime as dt
import json
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa

from pepperq.capture.manifest import Manifest, write_manifest
from pepperq.store import TrackStore, new_run_id
from pepperq.store.schema import COUNTS, DETECTIONS, RUNS, TRACKS

QUALITIES = ("green", "mixed", "red")
START = dt.date(2026, 12, 1)


@dataclass
class Fruit:
    row: str
    sub_region: str
    position_m: float
    cy_px: float
    quality: int


@dataclass
class SimFarm:
    """Fruit state per row; ``nights`` writes consecutive nights into a store."""

    rows: tuple[str, ...] = ("row-01", "row-02", "row-10")
    sub_regions: tuple[str, ...] = ("sub-01", "sub-02")
    sub_region_length_m: float = 5.0
    fruit_per_sub_region: int = 24
    ripen_prob: float = 0.25
    pick_prob: float = 0.0
    seed: int = 0
    qualities: tuple[str, ...] = QUALITIES
    fruit: list[Fruit] = field(default_factory=list)

    def __post_init__(self) -> None:
        rng = np.random.default_rng(self.seed)
        k = len(self.qualities)
        for r_i, row in enumerate(self.rows):
            for s_i, sr in enumerate(self.sub_regions):
                n = self.fruit_per_sub_region + 4 * r_i
                pos = np.sort(rng.uniform(0.05, self.sub_region_length_m - 0.05, n))
                for p in pos:
                    q = int(rng.choice(k, p=self._mix(k)))
                    self.fruit.append(Fruit(row, sr, s_i * self.sub_region_length_m + float(p),
                                            float(rng.uniform(60, 420)), q))
        self._rng = rng

    @staticmethod
    def _mix(k: int) -> list[float]:
        w = np.linspace(1.0, 2.0, k)
        return list(w / w.sum())

    def advance(self) -> None:
        """One day: ripe fruit may be picked, the others may ripen one step."""
        k = len(self.qualities)
        keep = []
        for f in self.fruit:
            if f.quality == k - 1 and self._rng.random() < self.pick_prob:
                continue
            if f.quality < k - 1 and self._rng.random() < self.ripen_prob:
                f.quality += 1
            keep.append(f)
        self.fruit = keep

    def counts(self, row: str, sub_region: str) -> tuple[int, ...]:
        c = [0] * len(self.qualities)
        for f in self.fruit:
            if f.row == row and f.sub_region == sub_region:
                c[f.quality] += 1
        return tuple(c)


def _run_table(run_id: str, status: str, qualities, num_tracks: int, *, frames_read=120, frames_skipped=0,
               frames_missing=0, error=None, model="sim-model", version="v1", started=None,
               tracker_params="{}") -> pa.Table:
    started = started or dt.datetime(2026, 12, 1, 12, 0, tzinfo=dt.timezone.utc)
    values = {
        "run_id": run_id, "night_run_id": "night-" + run_id[:8], "status": status,
        "error_type": "RuntimeError" if error else None, "error": error,
        "model_name": model, "model_version": version, "tracker_params": tracker_params,
        "qualities": list(qualities), "batch_size": 4, "frames_expected": frames_read + frames_skipped + frames_missing,
        "frames_read": frames_read, "frames_skipped": frames_skipped, "frames_missing": frames_missing,
        "skip_reasons": json.dumps({"corrupt": frames_skipped} if frames_skipped else {}),
        "skipped_frames": "[]", "num_detections": num_tracks * 10, "num_tracks": num_tracks,
        "num_counted": num_tracks, "read_s": 1.0, "detect_s": 1.0, "track_s": 0.1, "write_s": 0.1,
        "total_s": 2.2, "started_at": started, "finished_at": started + dt.timedelta(minutes=2),
        "schema_version": 1, "pepperq_version": "test", "host": "test",
    }
    return pa.table({n: [values.get(n)] for n in RUNS.names}, schema=RUNS)


def write_night(store: TrackStore, farm: SimFarm, date: dt.date, *, failed=(), skip=(), frames_skipped=None,
                model="sim-model", version="v1", extra_uncounted: int = 1, positions=None,
                tracker_params: str = "{}") -> dict:
    """Write one night of ``farm`` into ``store``.

    Args:
        failed: (row, sub_region) whose processing fails tonight (attempt recorded, nothing published).
        skip: (row, sub_region) not captured tonight (nothing written at all).
        frames_skipped: {(row, sub_region): n} corrupt frames.
        extra_uncounted: tracks per sub-region stored with ``counted = false`` (must not be counted).
        positions: {(row, sub_region): value} stored as every track's ``position_m`` of that slice instead
            of the fruit's place (``None``: unknown; NaN or Infinity: a poisoned manifest written as is).
        tracker_params: the run records' tracker settings (JSON).

    Returns:
        {(row, sub_region): counts tuple} of what was published.
    """
    q = farm.qualities
    published = {}
    frames_skipped = frames_skipped or {}
    started = dt.datetime.combine(date, dt.time(12, 0), tzinfo=dt.timezone.utc)
    for row in farm.rows:
        for sr in farm.sub_regions:
            key = (row, sr)
            if key in skip:
                continue
            run_id = new_run_id(started)
            if key in failed:
                store.record_attempt(date, row, sr, _run_table(run_id, "failed", q, 0, frames_read=0,
                                                                error="detector ran out of memory",
                                                                model=model, version=version, started=started))
                continue
            fruit = [f for f in farm.fruit if f.row == row and f.sub_region == sr]
            rows = {n: [] for n in TRACKS.names}
            all_tracks = [(f, True) for f in fruit] + [(fruit[0] if fruit else None, False)] * extra_uncounted
            for tid, (f, counted) in enumerate(all_tracks, start=1):
                if f is None:
                    continue
                votes = [0] * len(q)
                votes[f.quality] = 5
                vals = {
                    "run_id": run_id, "track_id": tid, "first_frame": 0, "last_frame": 9, "num_frames": 10,
                    "num_detections": 10 if counted else 1, "counted": counted,
                    "first_cx_px": 600.0, "first_cy_px": f.cy_px, "last_cx_px": 40.0, "last_cy_px": f.cy_px,
                    "mean_width_px": 40.0, "mean_height_px": 50.0, "max_width_px": 45.0, "max_height_px": 55.0,
                    "mean_score": 0.9, "max_score": 0.95, "quality_votes": votes, "quality": f.quality,
                    "quality_name": q[f.quality], "position_m": f.position_m + (0.0 if counted else 0.3),
                }
                if positions is not None and key in positions:
                    vals["position_m"] = positions[key]
                for n, v in vals.items():
                    rows[n].append(v)
            tracks = pa.table(rows, schema=TRACKS)
            c = farm.counts(row, sr)
            counts = pa.table({"run_id": [run_id] * len(q), "quality": list(range(len(q))),
                               "quality_name": list(q), "count": list(c)}, schema=COUNTS)
            run = _run_table(run_id, "ok", q, len(fruit), frames_skipped=frames_skipped.get(key, 0),
                             model=model, version=version, started=started, tracker_params=tracker_params)
            store.write_sub_region(date, row, sr, detections=DETECTIONS.empty_table(), tracks=tracks,
                                   counts=counts, run=run)
            published[key] = c
    store.refresh_views()
    return published


def write_captures(captures, farm: SimFarm, date: dt.date, truth_offset: int = 0) -> None:
    """Manifests (with row offset, length and ground-truth counts) for every sub-region of ``farm``."""
    from pathlib import Path

    for row in farm.rows:
        for s_i, sr in enumerate(farm.sub_regions):
            folder = Path(captures) / date.isoformat() / row / sr
            (folder / "ground_truth").mkdir(parents=True, exist_ok=True)
            c = farm.counts(row, sr)
            true = {name: c[i] + (truth_offset if i == 0 else 0) for i, name in enumerate(farm.qualities)}
            (folder / "ground_truth" / "counts.json").write_text(json.dumps(
                {"qualities": list(farm.qualities), "counts": true, "total": sum(true.values())}))
            (folder / "ground_truth" / "boxes.parquet").write_bytes(b"")
            m = Manifest(frame_rate_hz=15.0, frame_size=(640, 480), direction="right_to_left",
                         start_time=dt.datetime.combine(date, dt.time(22, 0), tzinfo=dt.timezone.utc),
                         source_kind="frames", source_path="frames/{index:06d}.jpg", num_frames=120,
                         gt_boxes="ground_truth/boxes.parquet", gt_counts="ground_truth/counts.json",
                         row_offset_m=s_i * farm.sub_region_length_m, length_m=farm.sub_region_length_m)
            write_manifest(folder, m)
