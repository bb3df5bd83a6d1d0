"""Shared helpers of the reliability suite: a tiny night, the night run without Prefect, store invariants.

:func:`run_night` is the library path of ``flows.nightly.nightly`` step for step (plan -> each
sub-region -> prune -> refresh views -> optional summary), without the Prefect server, so a whole
night costs about a second. :func:`store_problems` lists every way a store can be inconsistent;
the tests assert it is empty after each fault or bad input.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from pepperq import pipeline
from pepperq.store import TrackStore
from pepperq.store.track_store import new_run_id
from tests.store.captures import make_night

DATE = "2026-12-01"
#: Frames per sub-region of the tiny test nights (160x120 px, fruit cross in ~30 frames).
FRAMES = 40


def tiny_night(captures: Path, date: str = DATE, night: dict | None = None, frames: int = FRAMES) -> dict:
    """Write a tiny night (3 sub-regions on 2 rows by default); returns the true ``{row: {quality: n}}``."""
    return make_night(captures, date, night, num_frames=frames)


def run_night(captures: str | Path, date: str, store: str | Path, *, rows: list[str] | None = None,
              model: str | None = "oracle", night_run_id: str | None = None, summarise: bool = False,
              batch_size: int = 8) -> dict[str, Any]:
    """One night through the library functions the nightly flow's tasks call, in the flow's order,
    holding the night's lock as the flow does.

    Returns:
        ``{"night_run_id", "plan", "results", "failures", "removed", "views", "summary"}``; a sub-region
        that raises is a failure (``{"row", "sub_region", "error"}``), never an exception.
    """
    night_run_id = night_run_id or new_run_id()
    captures, store = str(Path(captures).absolute()), str(Path(store).absolute())
    with pipeline.night_lock(store, date):
        return _run_locked(captures, date, store, rows, model, night_run_id, summarise, batch_size)


def _run_locked(captures: str, date: str, store: str, rows, model, night_run_id: str, summarise: bool,
                batch_size: int) -> dict[str, Any]:
    plan = pipeline.plan_night(captures, date, store, rows, night_run_id)
    results, failures = [], [dict(i) for i in plan["invalid"]]
    for item in plan["valid"]:
        try:
            results.append(pipeline.run_sub_region(captures, date, item["row"], item["sub_region"], store,
                                                   model=model, night_run_id=night_run_id, publish=False,
                                                   batch_size=batch_size))
        except Exception as exc:  # noqa: BLE001 - the flow turns a failed task into a failure entry too
            failures.append({"row": item["row"], "sub_region": item["sub_region"],
                             "error": f"{type(exc).__name__}: {exc}"})
    processed_rows = sorted({i["row"] for i in plan["valid"]} | {i["row"] for i in plan["invalid"]})
    removed = pipeline.prune_removed(store, captures, date, processed_rows)
    views = pipeline.refresh_store(store)
    summary = (pipeline.summarise_night(store, date, night_run_id, results, failures, None, captures)
               if summarise else None)
    return {"night_run_id": night_run_id, "plan": plan, "results": results, "failures": failures,
            "removed": removed, "views": views, "summary": summary}


def per_row(store: str | Path, date: str = DATE) -> dict[str, dict[str, int]]:
    """``{row: {quality: n}}`` of one night, from the SQL views."""
    out: dict[str, dict[str, int]] = {}
    sql = ("SELECT row, quality_name, sum(count)::INT AS n FROM counts WHERE date = ?::DATE "
           "GROUP BY ALL ORDER BY ALL")
    for r in TrackStore(store).query(sql, [date]).to_pylist():
        out.setdefault(r["row"], {})[r["quality_name"]] = r["n"]
    return out


def per_slice(store: str | Path, date: str = DATE) -> dict[tuple[str, str], int]:
    """``{(row, sub_region): fruit}`` of one night, from the SQL views."""
    sql = "SELECT row, sub_region, sum(count)::INT AS n FROM counts WHERE date = ?::DATE GROUP BY ALL"
    return {(r["row"], r["sub_region"]): r["n"] for r in TrackStore(store).query(sql, [date]).to_pylist()}


def table_sizes(store: str | Path) -> dict[str, int]:
    s = TrackStore(store)
    return {t: s.query(f"SELECT count(*)::INT AS n FROM {t}").column("n").to_pylist()[0]
            for t in ("detections", "tracks", "counts", "runs")}


#: Name fragments of files a writer leaves only while it runs (temp files, half-made links and folders).
TEMP_MARKERS = (".tmp~", ".lnk~")


def temp_files(root: str | Path) -> list[str]:
    """Temp files and folders under a store: ``.tmp~`` / ``.lnk~`` entries and ``*.tmp`` names."""
    found = []
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            if any(m in name for m in TEMP_MARKERS) or name.endswith(".tmp"):
                found.append(str(Path(dirpath, name).relative_to(root)))
    return sorted(found)


def store_problems(root: str | Path) -> list[str]:
    """Every inconsistency found in a store; ``[]`` when it is consistent.

    Checked: no temp files; each published (date, row, sub-region) once in ``runs``; every table of a
    slice carries that slice's one run id; at most two generations of a slice kept (current and
    previous, by design); each published night built from the slices and attempts now on disk; the
    views' counts equal the slices' own files; no DuckDB WAL left.
    """
    root = Path(root)
    store = TrackStore(root)
    problems = [f"temp file left: {p}" for p in temp_files(root)]
    if (root / "pepperq.duckdb.wal").exists():
        problems.append("DuckDB WAL left: the database was not checkpointed")
    keys = store.slices()
    q = store.query
    dup = q("SELECT date::VARCHAR AS d, row, sub_region, count(*)::INT AS n FROM runs GROUP BY ALL HAVING n <> 1")
    problems += [f"slice {r['d']}/{r['row']}/{r['sub_region']} in runs {r['n']} times" for r in dup.to_pylist()]
    published = {(r["d"], r["row"], r["sub_region"]): r["run_id"] for r in q(
        "SELECT date::VARCHAR AS d, row, sub_region, run_id FROM runs").to_pylist()}
    on_disk = {(k.date, k.row, k.sub_region) for k in keys}
    if set(published) != on_disk:
        problems.append(f"views show slices {sorted(published)} but the data folder holds {sorted(on_disk)}")
    for table in ("detections", "tracks", "counts"):
        mixed = q(f"SELECT date::VARCHAR AS d, row, sub_region, list(DISTINCT run_id) AS ids FROM {table} "
                  "GROUP BY ALL HAVING count(DISTINCT run_id) > 1")
        problems += [f"{table} of {r['d']}/{r['row']}/{r['sub_region']} mixes runs {r['ids']}"
                     for r in mixed.to_pylist()]
        for r in q(f"SELECT date::VARCHAR AS d, row, sub_region, any_value(run_id) AS id FROM {table} "
                   "GROUP BY ALL").to_pylist():
            want = published.get((r["d"], r["row"], r["sub_region"]))
            if want != r["id"]:
                problems.append(f"{table} of {r['d']}/{r['row']}/{r['sub_region']} is run {r['id']}, runs says {want}")
    for k in keys:
        gens = list(store.row_dir(k.date, k.row).glob(f".gen~{k.sub_region}~*"))
        if len(gens) > 2:
            problems.append(f"slice {k}: {len(gens)} generations kept (expected at most 2)")
        own = store.read_slice(k, "counts")
        view = q("SELECT sum(count)::INT AS n FROM counts WHERE date = ?::DATE AND row = ? AND sub_region = ?",
                 [k.date, k.row, k.sub_region]).column("n").to_pylist()[0]
        if int(sum(own.column("count").to_pylist())) != (view or 0):
            problems.append(f"slice {k}: the views count {view}, its own file {sum(own.column('count').to_pylist())}")
    days = {p.name[5:] for sub in ("data", "attempts") for p in (root / sub).glob("date=*")}
    for day in sorted(days):
        src = store.published_dir(day) / "sources.json"
        wanted = store._night_sources(day)
        have = json.loads(src.read_text()) if src.is_file() else {"slices": {}, "attempts": []}
        if have != wanted:
            problems.append(f"night {day}: published copy is stale (built from {have}, disk has {wanted})")
    return problems


def clone(template: Path, dest: Path) -> Path:
    """Copy a prepared captures/store folder (symlinks kept: the store's links are relative)."""
    import shutil

    shutil.copytree(template, dest, symlinks=True)
    return dest
