"""Explicit, versioned pyarrow schemas of the track store's Parquet tables.

Every file of one table has exactly the schema below (the store refuses to write another), so the
SQL views read them without ``union_by_name``. The partition columns ``date``, ``row`` and
``sub_region`` live in the hive paths, never inside the files.

Bump :data:`SCHEMA_VERSION` when a schema changes; a store written with another version is refused
by :class:`pepperq.store.TrackStore` with a message saying so (rebuild or migrate it).
"""

from __future__ import annotations

import pyarrow as pa

__all__ = [
    "SCHEMA_VERSION",
    "DETECTIONS",
    "TRACKS",
    "COUNTS",
    "RUNS",
    "TABLES",
    "SLICE_TABLES",
    "RUN_STATUSES",
    "PUBLISHED",
    "HAND_COUNTS",
]

#: Version of the schemas below; stored in ``store.json``, in every run record and in file metadata.
SCHEMA_VERSION = 1

#: Status values of a run record.
RUN_STATUSES = ("ok", "failed")

_TS = pa.timestamp("us", tz="UTC")

#: One row per detection per frame. ``track_id`` is -1 when the tracker did not assign it
#: (below the score threshold, in the start zone, merged, ...).
DETECTIONS = pa.schema(
    [
        ("run_id", pa.string()),
        ("frame", pa.int32()),
        ("det_index", pa.int32()),  # position within the frame's detections
        ("track_id", pa.int64()),
        ("x1", pa.float32()),  # xyxy, absolute px
        ("y1", pa.float32()),
        ("x2", pa.float32()),
        ("y2", pa.float32()),
        ("score", pa.float32()),
        ("quality", pa.int16()),  # argmax of quality_probs
        ("quality_probs", pa.list_(pa.float32())),  # (K,)
    ]
)

#: One row per tracked fruit.
TRACKS = pa.schema(
    [
        ("run_id", pa.string()),
        ("track_id", pa.int64()),
        ("first_frame", pa.int32()),
        ("last_frame", pa.int32()),
        ("num_frames", pa.int32()),  # last - first + 1
        ("num_detections", pa.int32()),  # frames matched to a detection
        ("counted", pa.bool_()),  # counted in ``counts`` (enough detections)
        # Box history summary, px (centres of the first and last detected boxes, mean / max size).
        ("first_cx_px", pa.float32()),
        ("first_cy_px", pa.float32()),
        ("last_cx_px", pa.float32()),
        ("last_cy_px", pa.float32()),
        ("mean_width_px", pa.float32()),
        ("mean_height_px", pa.float32()),
        ("max_width_px", pa.float32()),
        ("max_height_px", pa.float32()),
        ("mean_score", pa.float32()),
        ("max_score", pa.float32()),
        ("quality_votes", pa.list_(pa.int64())),  # (K,) detected frames per argmax quality
        ("quality", pa.int16()),  # fused final quality index
        ("quality_name", pa.string()),
        # Approximate position along the row, m (NULL when the manifest has no row_offset_m / length_m).
        ("position_m", pa.float64()),
    ]
)

#: One row per quality class per sub-region (zeros included), the fruit count.
COUNTS = pa.schema(
    [
        ("run_id", pa.string()),
        ("quality", pa.int16()),
        ("quality_name", pa.string()),
        ("count", pa.int64()),
    ]
)

#: One row per processing attempt of a sub-region (the committed one in ``runs``, every one in ``attempts``).
RUNS = pa.schema(
    [
        ("run_id", pa.string()),
        ("night_run_id", pa.string()),  # the nightly flow run that made it, or NULL
        ("status", pa.string()),  # "ok" | "failed"
        ("error_type", pa.string()),
        ("error", pa.string()),
        ("model_name", pa.string()),
        ("model_version", pa.string()),  # weights hash or oracle digest
        ("tracker_params", pa.string()),  # JSON of TrackerConfig
        ("qualities", pa.list_(pa.string())),
        ("batch_size", pa.int32()),
        ("frames_expected", pa.int32()),  # manifest num_frames, or NULL
        ("frames_read", pa.int32()),
        ("frames_skipped", pa.int32()),
        ("frames_missing", pa.int32()),  # gaps in the numbering / truncated video
        ("skip_reasons", pa.string()),  # JSON {"reason category": count, ...}
        ("skipped_frames", pa.string()),  # JSON [{"index": i, "path": p, "reason": r}, ...] (first 1000)
        ("num_detections", pa.int64()),
        ("num_tracks", pa.int32()),
        ("num_counted", pa.int32()),
        ("read_s", pa.float64()),
        ("detect_s", pa.float64()),
        ("track_s", pa.float64()),
        ("write_s", pa.float64()),
        ("total_s", pa.float64()),
        ("started_at", _TS),
        ("finished_at", _TS),
        ("schema_version", pa.int16()),
        ("pepperq_version", pa.string()),
        ("host", pa.string()),  # "<hostname>:<pid>" of the worker process
    ]
)

#: One row per quality class per hand-counted sub-region of a night (``pepperq hand-counts import``): what a scout
#: counted by hand, to validate and tune the estimates on (:mod:`pepperq.store.hand_counts`). Stored per night
#: under ``hand_counts/date=<date>/`` and published with the night, so it is pinned, sandboxed and verified alike.
HAND_COUNTS = pa.schema(
    [
        ("row", pa.string()),
        ("sub_region", pa.string()),
        ("quality", pa.int16()),  # index in the night's quality classes (runs.qualities)
        ("quality_name", pa.string()),
        ("count", pa.int64()),
        ("who", pa.string()),  # the scout
        ("note", pa.string()),
        ("source_file", pa.string()),  # the CSV's file name and line of this count
        ("source_line", pa.int32()),
        ("imported_at", _TS),
    ]
)

#: Table name -> schema, for the tables the store writes.
TABLES: dict[str, pa.Schema] = {"detections": DETECTIONS, "tracks": TRACKS, "counts": COUNTS, "runs": RUNS}

#: File names inside one committed (date, row, sub-region) slice.
SLICE_TABLES = ("detections", "tracks", "counts", "runs")

_KEYS = [pa.field("row", pa.string()), pa.field("sub_region", pa.string())]

#: A published night (``published/date=<date>/<table>.parquet``): every slice's rows with their keys,
#: and ``attempts`` = every attempt record of the night. This is what the SQL views read.
PUBLISHED: dict[str, pa.Schema] = {
    **{name: pa.schema(_KEYS + list(TABLES[name])) for name in SLICE_TABLES},
    "attempts": pa.schema(_KEYS + list(RUNS)),
    "hand_counts": HAND_COUNTS,
}
