"""Fill a :class:`~pepperq.report.model.NightReportData` from the track store.

The SQL lives in ``sql/report_*.sql``: each file defines one TEMP table macro named after the file,
defined here on the store's read-only connection and called with bound parameters (never formatted
into the SQL text). Optionally, the night's capture folder adds what the store does not keep:
sub-region lengths and offsets along the row, ground-truth counts, and sub-regions captured but never
processed.
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import math
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from pepperq.capture.manifest import CaptureError, find_sub_regions, load_manifest
from pepperq.config import FarmConfig
from pepperq.report.model import (
    STATUS_FAILED,
    STATUS_MISSING,
    STATUS_OK,
    FruitPosition,
    HistoryPoint,
    NightReportData,
    RefusedFolder,
    SubRegionNight,
    Transition,
)
from pepperq.report.model_card import model_info
from pepperq.report.plan import harvest_ready_index
from pepperq.report.transitions import match_transitions
from pepperq.resources import sql_dir
from pepperq.types import QualityClasses, validate_name

__all__ = ["REPORT_QUERIES", "load_night_data", "report_columns", "report_sql_dir", "report_transitions",
           "run_report_query"]

log = logging.getLogger(__name__)

#: The report's query macros, one per ``sql/<name>.sql`` file.
REPORT_QUERIES = ("report_sub_regions", "report_counts", "report_expected", "report_positions", "report_transitions",
                  "report_transition_fruit", "report_unusable", "report_refused", "report_tracker")

#: The message of a sub-region found in the captures but with no run or attempt in the store.
CAPTURED_NOT_PROCESSED = "captured but not processed"

#: Largest usable distance along a row, metres: a larger, NaN or infinite position or manifest length
#: is a corrupt number, left out and named in the report (the same limit as ``sql/report_unusable.sql``).
MAX_USABLE_M = 1e6


def report_sql_dir() -> Path:
    """The folder holding ``report_*.sql`` (:func:`pepperq.resources.sql_dir`)."""
    return sql_dir()


def _define_macros(con, sql_dir: Path, *, missing_only: bool = False) -> None:
    """Define the report macros from ``sql_dir`` (``missing_only``: those the connection does not have yet;
    a store's reader connection has the ones of the store's ``sql/``, see :meth:`TrackStore.connect`)."""
    have: set[str] = set()
    if missing_only:
        have = {r[0] for r in con.execute(
            "SELECT DISTINCT function_name FROM duckdb_functions() WHERE function_type = 'table_macro' "
            "AND list_contains(?, function_name)", [list(REPORT_QUERIES)]).fetchall()}
    for name in REPORT_QUERIES:
        if name in have:
            continue
        path = sql_dir / f"{name}.sql"
        try:
            con.execute(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise FileNotFoundError(f"{path}: report query file missing") from None
        except Exception as exc:  # duckdb.Error subclasses; name the file
            raise ValueError(f"{path}: report query does not bind against the store: {exc}") from None


def _call(con, name: str, params: list[Any]):
    if name not in REPORT_QUERIES:
        raise ValueError(f"unknown report query {name!r}; expected one of {REPORT_QUERIES}")
    placeholders = ", ".join("?" for _ in params)
    return con.execute(f"SELECT * FROM {name}({placeholders})", params)  # name is from the fixed list above


def run_report_query(con, name: str, params: list[Any]) -> list[dict[str, Any]]:
    """Call report macro ``name`` with bound ``params``; returns the rows as dicts.

    Raises:
        ValueError: ``name`` is not one of :data:`REPORT_QUERIES`.
    """
    cur = _call(con, name, params)
    cols = [d[0] for d in cur.description]
    return [dict(zip(cols, r)) for r in cur.fetchall()]


def report_columns(con, name: str, params: list[Any], columns: tuple[str, ...]) -> dict[str, list[Any]]:
    """Call report macro ``name`` with bound ``params``; returns ``columns`` as Python lists (through Arrow:
    several times cheaper than a dict per row for the report's ~17 k fruit and counts)."""
    table = _call(con, name, params).to_arrow_table()
    return {c: table.column(c).to_pylist() for c in columns}


def report_transitions(con, start: dt.date, night: dt.date, tolerance_m: float,
                       per_night: bool = True) -> list[dict[str, Any]]:
    """The rows of ``sql/report_transitions.sql`` for the window, matched in numpy from ``report_transition_fruit``
    (:func:`pepperq.report.transitions.match_transitions`: the same rows, several times faster on a season's
    window; ``per_night=False``: summed over a row's nights with the same gap, with ``days``)."""
    return match_transitions(_call(con, "report_transition_fruit", [start, night]).to_arrow_table(), tolerance_m,
                             per_night=per_night)


def _qualities_from_runs(runs: list[dict[str, Any]], farm: FarmConfig) -> QualityClasses:
    seen = [tuple(r["qualities"]) for r in runs if r.get("qualities")]
    if not seen:
        return QualityClasses(tuple(farm.detector.qualities))
    first = seen[0]
    if any(s != first for s in seen):
        raise ValueError(f"runs of one night use different quality classes: {sorted(set(seen))}")
    if tuple(farm.detector.qualities) != first:
        log.warning("store qualities %s differ from the farm config's %s; using the store's",
                    list(first), list(farm.detector.qualities))
    return QualityClasses(first)


def _aware(ts: dt.datetime | None) -> dt.datetime | None:
    if ts is None:
        return None
    return ts if ts.tzinfo is not None else ts.replace(tzinfo=dt.timezone.utc)


def _skip_message(run: dict[str, Any]) -> str:
    reasons = run.get("skip_reasons")
    if not reasons:
        return ""
    try:
        doc = json.loads(reasons)
    except (TypeError, ValueError):
        return ""
    if not isinstance(doc, dict) or not doc:
        return ""
    return "skipped frames: " + ", ".join(f"{k} {v}" for k, v in sorted(doc.items(), key=lambda kv: -int(kv[1])))


def _usable_m(value: float | None) -> bool:
    return value is None or (math.isfinite(value) and abs(value) <= MAX_USABLE_M)


def _geometry(m) -> dict[str, Any]:
    """The manifest's row offset and length, or a note naming the unusable one (then both are left out)."""
    bad = [f"{name} {value!r}" for name, value in (("row_offset_m", m.row_offset_m), ("length_m", m.length_m))
           if not _usable_m(value)]
    if bad:
        return {"note": f"manifest {' and '.join(bad)} unusable (NaN, Infinity or beyond {MAX_USABLE_M:,.0f} m); "
                        "length and offset left out"}
    return {"row_offset_m": m.row_offset_m, "length_m": m.length_m}


def _unusable_notes(rows: list[dict[str, Any]]) -> dict[tuple[str, str], str]:
    """Per sub-region, a note naming the stored values :func:`report_unusable` found unusable."""
    notes: dict[tuple[str, str], list[str]] = defaultdict(list)
    for r in rows:
        notes[(r["row"], r["sub_region"])].append(
            f"{r['field']} of {r['n_values']} fruit unusable ({r['example']}; NaN, Infinity or beyond "
            f"{MAX_USABLE_M:,.0f} m, from the manifest's row_offset_m / length_m): left out of positions and ripening")
    return {k: "; ".join(v) for k, v in notes.items()}


def _capture_info(captures: Path, date: dt.date, qualities: QualityClasses) -> dict[tuple[str, str], dict]:
    """Per captured sub-region: row offset and length (m), ground-truth counts, from the manifests.

    An unreadable manifest, or one whose offset or length is unusable, gives a ``note`` instead of them.
    """
    out: dict[tuple[str, str], dict] = {}
    try:
        report = find_sub_regions(captures, date)
    except (CaptureError, FileNotFoundError) as exc:
        log.warning("captures %s for %s unreadable, lengths and ground truth left out: %s", captures, date, exc)
        return out
    for ref in report.found:
        info: dict[str, Any] = {}
        try:
            m = load_manifest(ref.path)
        except CaptureError as exc:
            log.warning("%s: manifest unreadable: %s", ref.key, exc)
            out[(ref.row, ref.sub_region)] = {"note": f"manifest unreadable, length and offset left out: {exc}"}
            continue
        info.update(_geometry(m))
        if m.gt_counts:
            path = ref.path / m.gt_counts
            try:
                doc = json.loads(path.read_text(encoding="utf-8"))
                counts = {str(k): int(v) for k, v in doc["counts"].items()}
            except FileNotFoundError:
                counts = None
            except (ValueError, KeyError, TypeError, AttributeError) as exc:
                raise ValueError(f"{path}: malformed ground-truth counts: {exc}") from None
            if counts is not None:
                unknown = sorted(set(counts) - set(qualities.names))
                if unknown:
                    raise ValueError(f"{path}: ground-truth qualities {unknown} are not the crop's {list(qualities.names)}")
                info["true_counts"] = tuple(counts.get(q, 0) for q in qualities.names)
        out[(ref.row, ref.sub_region)] = info
    return out


def load_night_data(
    store,
    date: dt.date,
    farm: FarmConfig | None = None,
    *,
    captures: str | Path | None = None,
    models_dir: str | Path | None = None,
    history_days: int = 28,
    now: dt.datetime | None = None,
) -> NightReportData:
    """Query the store (and optionally the captures) for one night's report data.

    Args:
        store: a :class:`pepperq.store.TrackStore` (anything with ``connect()`` giving a DuckDB connection
            with the store's views).
        date: the capture night.
        farm: farm configuration (defaults when ``None``).
        captures: the captures root (``<captures>/<date>/<row>/<sub_region>/manifest.json``), optional.
        models_dir: folder of model cards (default ``pepperq/models``).
        history_days: trend window, days before ``date`` included.
        now: report time (default: now, UTC).

    Returns:
        The filled :class:`NightReportData`.

    Raises:
        ValueError: bad date or window, inconsistent quality classes, or a malformed query file / model card.
    """
    farm = farm or FarmConfig()
    if not isinstance(date, dt.date):
        raise ValueError(f"date must be a datetime.date, got {date!r}")
    if not 1 <= history_days <= 3660:
        raise ValueError(f"history_days must be in 1..3660, got {history_days}")
    rows = _query_night(store, date, date - dt.timedelta(days=history_days), farm.labour.ripening_match_tolerance_m)
    qualities = _qualities_from_runs(rows.runs, farm)
    qi = _quality_index(qualities)
    per_slice = _counts_per_slice(rows.counts, qualities, qi)
    capture_info = _capture_info(Path(captures), date, qualities) if captures is not None else {}
    subs = [_sub_region_night(r, per_slice.get((date, r["row"], r["sub_region"]), [0] * len(qualities)),
                              rows.unusable.get((r["row"], r["sub_region"]), ""),
                              capture_info.get((r["row"], r["sub_region"]), {}))
            for r in rows.runs]
    subs += _missing_sub_regions(capture_info, rows.expected, {(r["row"], r["sub_region"]) for r in rows.runs})
    return NightReportData(
        farm_name=farm.name,
        date=date,
        timezone=farm.timezone,
        qualities=qualities,
        harvest_ready=harvest_ready_index(qualities, farm.labour),
        row_length_m=farm.row_length_m,
        sub_regions=tuple(subs),
        history=tuple(HistoryPoint(day, row, sr, tuple(c)) for (day, row, sr), c in sorted(per_slice.items())),
        positions=_positions(rows.positions, qi),
        transitions=tuple(
            Transition(row=t["row"], from_quality=qi(t["from_quality"], "tracks"),
                       to_quality=qi(t["to_quality"], "tracks"), fruit=int(t["fruit"]), days=float(t["days"]))
            for t in rows.transitions
        ),
        models=_with_farm_validation(store, date, _models_of(rows.runs, models_dir)),
        labour=farm.labour,
        generated_at=now or dt.datetime.now(dt.timezone.utc),
        history_days=history_days,
        refused_folders=rows.refused,
        tracker_settings=rows.tracker_sources,
    )


@dataclass(frozen=True)
class _NightRows:
    """What the report's queries return for one night (rows as dicts, see ``sql/report_*.sql``)."""

    runs: list[dict[str, Any]]
    counts: dict[str, list[Any]]  # columns
    expected: list[dict[str, Any]]
    positions: dict[str, list[Any]]  # columns
    transitions: list[dict[str, Any]]
    unusable: dict[tuple[str, str], str]
    refused: tuple[RefusedFolder, ...]
    tracker_sources: tuple[str, ...]


def _query_night(store, date: dt.date, start: dt.date, tolerance_m: float) -> _NightRows:
    """Run every report query on one snapshot of the store (the history window is ``start`` .. ``date``)."""
    # One snapshot for all of the report's queries: a night re-published while they run must not mix two runs.
    # Every query reads only the window's nights, so only those are pinned (a season's other files stay shut).
    con = store.connect(snapshot=True, nights=(start, date))
    try:
        _define_macros(con, report_sql_dir(), missing_only=True)
        return _NightRows(
            runs=run_report_query(con, "report_sub_regions", [date]),
            counts=report_columns(con, "report_counts", [start, date],
                                  ("date", "row", "sub_region", "quality_name", "count")),
            expected=run_report_query(con, "report_expected", [start, date]),
            positions=report_columns(con, "report_positions", [date],
                                     ("row", "sub_region", "position_m", "quality_name")),
            # The ripening estimate needs fruit per row x gap x change, not per night (~30x fewer objects).
            transitions=report_transitions(con, start, date, float(tolerance_m), per_night=False),
            unusable=_unusable_notes(run_report_query(con, "report_unusable", [date])),
            refused=tuple(RefusedFolder(r["folder"], r["reason"])
                          for r in run_report_query(con, "report_refused", [date])),
            tracker_sources=tuple(_counted_by(r) for r in run_report_query(con, "report_tracker", [date])),
        )
    finally:
        con.close()


def _counted_by(r: dict[str, Any]) -> str:
    """One ``report_tracker`` line in words: the settings' source, their id (settings_hash_of_record), the models."""
    from pepperq.config import settings_hash_of_record

    models = r["models"] or []
    named = ", ".join(models) if len(models) <= 3 else f"{len(models)} model versions"
    ids = sorted({settings_hash_of_record(p) for p in (r["settings"] or []) if p})
    return f"{r['source']} (settings {', '.join(ids) or 'not recorded'}; model {named or 'unknown'})"


def _quality_index(qualities: QualityClasses) -> Callable[[str, str], int]:
    """A function giving a stored quality name's index; it raises ``ValueError`` naming the table for a stranger."""
    q_index = {name: i for i, name in enumerate(qualities.names)}

    def qi(name: str, where: str) -> int:
        if name not in q_index:
            raise ValueError(f"store {where}: quality {name!r} is not one of the crop's {list(qualities.names)}")
        return q_index[name]

    return qi


def _indices(names: list[str], qi: Callable[[str, str], int], where: str) -> list[int]:
    """``qi`` of every name, looked up once per distinct name."""
    index = {name: qi(name, where) for name in set(names)}
    return [index[n] for n in names]


def _counts_per_slice(counts: dict[str, list[Any]], qualities: QualityClasses,
                      qi: Callable[[str, str], int]) -> dict[tuple[dt.date, str, str], list[int]]:
    """The per-quality counts of every (date, row, sub-region) in the history window."""
    k = len(qualities)
    per_slice: dict[tuple[dt.date, str, str], list[int]] = defaultdict(lambda: [0] * k)
    for day, row, sr, q, n in zip(counts["date"], counts["row"], counts["sub_region"],
                                  _indices(counts["quality_name"], qi, "counts"), counts["count"]):
        per_slice[(day, row, sr)][q] += int(n)
    return per_slice


def _positions(columns: dict[str, list[Any]], qi: Callable[[str, str], int]) -> tuple[FruitPosition, ...]:
    return tuple(FruitPosition(row=row, sub_region=sr, position_m=float(x), quality=q)
                 for row, sr, x, q in zip(columns["row"], columns["sub_region"], columns["position_m"],
                                          _indices(columns["quality_name"], qi, "tracks")))


def _sub_region_night(r: dict[str, Any], counts: list[int], unusable_note: str, info: dict) -> SubRegionNight:
    """One processed sub-region's line: its counts and notes when its published run is ok, else why it failed."""
    common = dict(row=r["row"], sub_region=r["sub_region"], frames_processed=int(r["frames_read"] or 0),
                  frames_skipped=int(r["frames_skipped"] or 0), frames_missing=int(r["frames_missing"] or 0),
                  row_offset_m=info.get("row_offset_m"), length_m=info.get("length_m"), model=r["model_name"] or "",
                  processed_at=_aware(r["finished_at"]))
    if not (r["published"] and r["status"] == STATUS_OK):
        reason = r["error"] or r["error_type"] or "no reason recorded"
        return SubRegionNight(**common, status=STATUS_FAILED, message=f"processing failed: {reason}")
    notes = [_skip_message(r), unusable_note, info.get("note", "")]
    if r["latest_status"] == STATUS_FAILED:
        notes.append(f"a later re-run failed ({r['latest_error'] or 'no reason given'}); these are the earlier counts")
    return SubRegionNight(**common, status=STATUS_OK, counts=tuple(counts),
                          message="; ".join(n for n in notes if n), true_counts=info.get("true_counts"))


def _missing_sub_regions(capture_info: dict[tuple[str, str], dict], expected: list[dict[str, Any]],
                         processed: set[tuple[str, str]]) -> list[SubRegionNight]:
    """Sub-regions captured but not processed, then those seen on earlier nights but not captured tonight."""
    seen = set(processed)
    subs: list[SubRegionNight] = []
    for (row, sr), info in sorted(capture_info.items()):
        if (row, sr) not in seen:
            seen.add((row, sr))
            subs.append(SubRegionNight(row=row, sub_region=sr, status=STATUS_MISSING,
                                       row_offset_m=info.get("row_offset_m"), length_m=info.get("length_m"),
                                       message=CAPTURED_NOT_PROCESSED))
    for e in expected:
        key = (e["row"], e["sub_region"])
        if key not in seen:
            seen.add(key)
            subs.append(SubRegionNight(row=validate_name(e["row"], "row"), sub_region=e["sub_region"],
                                       status=STATUS_MISSING,
                                       message=f"no capture tonight (last seen {e['last_seen'].isoformat()})"))
    return subs


def _with_farm_validation(store, date: dt.date, models: tuple) -> tuple:
    """The models' count error from this farm's hand counts where it has enough (:mod:`.farm_validation`).

    On its own connection: the hand counts of every night count, not only the report's window.
    """
    from pepperq.report.farm_validation import farm_validation, with_farm_validation

    con = store.connect()
    try:
        found = farm_validation(con, date)
    finally:
        con.close()
    return tuple(with_farm_validation(m, found.get(m.name)) for m in models)


def _models_of(runs: list[dict[str, Any]], models_dir: str | Path | None) -> tuple:
    """The model cards of the models behind the night's ok counts, one per model name."""
    # One entry per model name: the ground-truth oracle, for one, has a version per capture.
    versions: dict[str, set[str]] = defaultdict(set)
    for r in runs:
        if r["published"] and r["status"] == STATUS_OK:
            versions[r["model_name"] or ""].add(r["model_version"] or "")
    return tuple(
        model_info(name, next(iter(v)) if len(v) == 1 else "", models_dir) for name, v in sorted(versions.items())
    )
