"""pepperq.store: the track store (Parquet source of truth + DuckDB views from ``sql/*.sql``).

Public API::

    from pepperq.store import TrackStore
    store = TrackStore("store/")
    with store.open_slice(date, row, sub_region, run_id) as w:   # atomic per (date, row, sub-region)
        w.write_detections(batch); w.write_table("tracks", t); w.write_table("counts", c); w.write_table("runs", r)
    store.record_attempt(date, row, sub_region, run_record)       # history, ok or failed
    store.refresh_views()                                         # publish changed nights, (re)create views
    store.query("SELECT row, sum(count) FROM counts WHERE date = ? GROUP BY row", ["2026-12-01"])

See :mod:`pepperq.store.track_store` for the layout and the atomicity guarantees,
:mod:`pepperq.store.schema` for the versioned table schemas, and :mod:`pepperq.store.sandbox` for how
a query is kept read-only (DuckDB's parser, then DuckDB's sandbox).
"""

from pepperq.store.schema import SCHEMA_VERSION
from pepperq.store.track_store import (
    FileAccessError, QueryRefused, QueryResult, QueryTimeout, SliceKey, SliceWriter, StoreError, TrackStore, new_run_id,
)

__all__ = ["SCHEMA_VERSION", "FileAccessError", "QueryRefused", "QueryResult", "QueryTimeout", "SliceKey",
           "SliceWriter", "StoreError", "TrackStore", "new_run_id"]
