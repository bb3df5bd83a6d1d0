"""Prefect flows for the nightly pipeline: ``nightly`` (one night) and ``backfill`` (a date range).

Thin by design: every task calls one :mod:`pepperq.pipeline` function with paths, ids and counts
and returns a small dict; frames and tensors never cross a task boundary (heavy data goes through
the track store). Sub-regions run in parallel on a thread pool (``max_parallel``, default 2 for
this 2-core machine) or on a Dask cluster through ``prefect-dask`` (``dask_address`` of a running
scheduler, or ``dask_workers`` for a local cluster). Every Dask task writes its own Parquet
partition slice to the shared store path, so the store folder must be on storage every worker
can reach (NFS / a shared volume) at the same path.

Run one night without a server (Prefect's ephemeral mode)::

    python -m flows.nightly --date 2026-12-01 --captures captures --store store --model oracle

A sub-region that fails (after ``io_retries`` retries for I/O errors) fails alone: the others
finish, its failed attempt is recorded in the store (``attempts`` / ``failures`` views) and in the
night's summary, and the flow ends in a ``Failed`` state named ``Partial``. So does a night with
capture folders refused at planning (a name that is not allowed, a link leaving the captures).

Tracker settings: the ``tracker`` parameter, else the farm config's ``[tracker]`` table, else the
settings tuned for the model (recorded in its own config beside its weights); the paper's defaults
only with ``tracker_settings="paper"`` (see :func:`pepperq.pipeline.resolve_tracker_settings`). A
model that records no tuned settings is refused unless one of those is given.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import json
import logging
import os
import sys
import zoneinfo
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger, task
from prefect.artifacts import create_markdown_artifact, create_table_artifact
from prefect.states import Completed, Failed
from prefect.task_runners import ThreadPoolTaskRunner

from pepperq import pipeline
from pepperq.config import load_farm_config
from pepperq.store.track_store import new_run_id

__all__ = ["nightly", "backfill", "process_sub_regions", "make_task_runner", "default_night", "tracker_settings_of",
           "main"]

#: The farm's timezone when none is given (the paper's farm is in Queensland).
DEFAULT_TIMEZONE = "Australia/Brisbane"


def default_night(timezone: str = DEFAULT_TIMEZONE, now: dt.datetime | None = None) -> str:
    """The capture night to process: the farm-local date 12 hours ago (a 06:00 run picks last evening)."""
    now = now or dt.datetime.now(dt.timezone.utc)
    local = now.astimezone(zoneinfo.ZoneInfo(timezone))
    return (local - dt.timedelta(hours=12)).date().isoformat()


def tracker_settings_of(parameters: dict[str, Any]) -> pipeline.TrackerSettings:
    """The tracker settings a :func:`nightly` run with these parameters uses (a deployment's, say).

    Raises:
        ConfigError: bad settings, or a model without tuned settings and none given.
    """
    return pipeline.resolve_tracker_settings(
        parameters.get("model"), parameters.get("farm_config"), parameters.get("tracker"),
        parameters.get("tracker_settings") or "auto", require_tuned=True)


def _is_io_error(task, task_run, state) -> bool:
    """Retry only I/O errors (a flaky share, a locked file); bad input fails at once."""
    try:
        exc = state.result(raise_on_failure=False)
    except Exception:  # noqa: BLE001 - result unavailable: do not retry blindly
        return False
    return isinstance(exc, OSError) and not isinstance(exc, (FileNotFoundError, NotADirectoryError))


@task(name="plan-night", retries=2, retry_delay_seconds=2, retry_condition_fn=_is_io_error)
def plan_task(captures: str, date: str, store: str, rows: list[str] | None, night_run_id: str) -> dict:
    return pipeline.plan_night(captures, date, store, rows, night_run_id)


@task(name="process-sub-region", task_run_name="{row}/{sub_region}", retries=2, retry_delay_seconds=[2, 10],
      retry_condition_fn=_is_io_error)
def process_task(captures: str, date: str, row: str, sub_region: str, store: str, model: str | None,
                 tracker: dict | None, batch_size: int, night_run_id: str, detector_threads: int | None,
                 tracker_source: str | None = None, capture: dict | None = None) -> dict:
    logger = get_run_logger()
    marks = {25, 50, 75}

    def progress(done: int, total: int | None) -> None:
        if total:
            pct = 100 * done // total
            hit = [m for m in sorted(marks) if pct >= m]
            if hit:
                marks.difference_update(hit)
                logger.info("%s/%s: %d/%d frames (%d%%)", row, sub_region, done, total, hit[-1])

    result = pipeline.run_sub_region(captures, date, row, sub_region, store, model=model, tracker=tracker,
                                     batch_size=batch_size, night_run_id=night_run_id, progress=progress,
                                     detector_threads=detector_threads, publish=False,
                                     tracker_source=tracker_source, capture=capture)
    c = result["counts"]
    logger.info("%s/%s done: %d frames (%d skipped), %d tracks, %d fruit (%s) in %.2f s", row, sub_region,
                result["frames_read"], result["frames_skipped"], result["num_tracks"], c["total"],
                ", ".join(f"{k} {v}" for k, v in c.items() if k != "total"), result["durations_s"]["total_s"])
    return result


@task(name="prune-removed")
def prune_task(store: str, captures: str, date: str, rows: list[str]) -> list[str]:
    return pipeline.prune_removed(store, captures, date, rows)


@task(name="refresh-views", retries=2, retry_delay_seconds=2, retry_condition_fn=_is_io_error)
def refresh_task(store: str) -> list[str]:
    return pipeline.refresh_store(store)


@task(name="night-report")
def report_task(store: str, date: str, night_run_id: str, results: list[dict], failures: list[dict],
                reports_dir: str | None, captures: str, farm_config: str | None = None) -> dict:
    return pipeline.summarise_night(store, date, night_run_id, results, failures, reports_dir, captures, farm_config)


def make_task_runner(max_parallel: int = 2, dask_address: str | None = None, dask_workers: int | None = None):
    """The task runner for the sub-region tasks.

    Args:
        max_parallel: threads when running locally without Dask (>= 1).
        dask_address: address of a running Dask scheduler (``tcp://host:8786``): tasks run on its workers.
        dask_workers: start a local ``dask.distributed`` cluster of this many single-threaded worker processes.
    """
    if dask_address or dask_workers:
        from prefect_dask import DaskTaskRunner

        if dask_address:
            return DaskTaskRunner(address=dask_address)
        return DaskTaskRunner(cluster_kwargs={"n_workers": int(dask_workers), "threads_per_worker": 1,
                                              "processes": True, "dashboard_address": None})
    if max_parallel < 1:
        raise ValueError(f"max_parallel must be >= 1, got {max_parallel}")
    return ThreadPoolTaskRunner(max_workers=max_parallel)


@flow(name="process-sub-regions")
def process_sub_regions(captures: str, date: str, items: list[dict], store: str, model: str | None,
                        tracker: dict | None, batch_size: int, night_run_id: str,
                        detector_threads: int | None = None, tracker_source: str | None = None,
                        capture: dict | None = None) -> list[dict]:
    """Run every sub-region task on this flow's task runner; a failure is returned, not raised.

    ``capture``: CaptureConfig values (the farm config's ``[capture]`` table: frame-size limit, symlinks).
    """
    futures = [
        process_task.submit(captures, date, it["row"], it["sub_region"], store, model, tracker, batch_size,
                            night_run_id, detector_threads, tracker_source, capture=capture)
        for it in items
    ]
    outcomes = []
    for it, fut in zip(items, futures):
        fut.wait()
        value = fut.result(raise_on_failure=False)
        if fut.state.is_completed():
            outcomes.append({"ok": True, "result": value})
        else:
            error = f"{type(value).__name__}: {value}" if isinstance(value, BaseException) else str(fut.state.message)
            outcomes.append({"ok": False, "row": it["row"], "sub_region": it["sub_region"], "error": error})
    return outcomes


@flow(name="nightly")
def nightly(
    date: str | None = None,
    captures: str = "captures",
    store: str = "store",
    model: str | None = None,
    rows: list[str] | None = None,
    max_parallel: int = 2,
    batch_size: int = 8,
    tracker: dict[str, Any] | None = None,
    dask_address: str | None = None,
    dask_workers: int | None = None,
    reports_dir: str | None = None,
    timezone: str | None = None,
    farm_config: str | None = None,
    lock_wait_s: float = 0.0,
    tracker_settings: str = "auto",
):
    """Process one capture night: plan -> detect/track/write per sub-region -> views -> reports.

    Args:
        date: ``YYYY-MM-DD`` capture night (default: :func:`default_night` in ``timezone``).
        captures: capture root (``<captures>/<date>/<row>/<sub_region>/manifest.json``).
        store: track store folder (shared by all workers).
        model: ``"oracle"``, a weights file, or ``None`` for the shipped model.
        rows: only these rows (default: all); their slices are replaced, others untouched.
        max_parallel: sub-regions processed at once on the local thread pool.
        batch_size: frames per detector call.
        tracker: TrackerConfig values (keys not given: the paper's defaults); overrides everything else.
        dask_address / dask_workers: run the sub-region tasks on Dask (see :func:`make_task_runner`).
        reports_dir: reports root (default ``<store>/reports``); the night's go to ``<reports_dir>/<date>``.
        timezone: the farm's timezone, for the default date (default: the farm config's, else Brisbane).
        farm_config: the farm TOML file: its ``[tracker]`` table is used when ``tracker`` is not given, its
            timezone and labour parameters by the reports. Without one (or without a ``[tracker]``
            table), the tracker runs the settings tuned for the model.
        lock_wait_s: how long to wait when another run holds the same night (0: refuse at once).
            One run per night at a time (:func:`pepperq.pipeline.night_lock`): a second is
            refused, never mixed in.
        tracker_settings: ``"auto"`` (the precedence above) or ``"paper"``: the paper's defaults.

    Returns:
        The night's summary dict (:func:`pepperq.pipeline.summarise_night`) in a ``Completed`` state,
        or a ``Failed`` state named ``Partial`` (some sub-regions failed) carrying the same summary.
    """
    logger = get_run_logger()
    farm = load_farm_config(farm_config)
    settings = tracker_settings_of({"model": model, "farm_config": farm_config, "tracker": tracker,
                                    "tracker_settings": tracker_settings})
    tracker = dataclasses.asdict(settings.config)
    date = date or default_night(timezone or farm.timezone)
    from prefect.runtime import flow_run

    night_run_id = str(flow_run.id or new_run_id())
    captures, store = str(Path(captures).absolute()), str(Path(store).absolute())
    with pipeline.night_lock(store, date, wait_s=lock_wait_s):
        plan = plan_task(captures, date, store, rows, night_run_id)
        logger.info("night %s: %d sub-region(s) to process, %d invalid manifest(s), %d folder(s) refused; "
                    "tracker settings: %s", date, len(plan["valid"]), len(plan["invalid"]), len(plan["refused"]),
                    settings.source)
        for r in plan["refused"]:
            logger.warning("night %s: folder %s refused, not counted: %s", date, r["folder"], r["reason"])
        parallel = max_parallel if not (dask_address or dask_workers) else (dask_workers or max_parallel)
        detector_threads = max(1, (os.cpu_count() or 1) // max(1, parallel))
        outcomes = []
        if plan["valid"]:
            runner = make_task_runner(max_parallel, dask_address, dask_workers)
            outcomes = process_sub_regions.with_options(task_runner=runner)(
                captures, date, plan["valid"], store, model, tracker, batch_size, night_run_id, detector_threads,
                settings.source, capture=dataclasses.asdict(farm.capture))
        results = [o["result"] for o in outcomes if o["ok"]]
        failures = [{k: v for k, v in i.items()} for i in plan["invalid"]] + [
            {"row": o["row"], "sub_region": o["sub_region"], "error": o["error"]} for o in outcomes if not o["ok"]]
        processed_rows = sorted({i["row"] for i in plan["valid"]} | {i["row"] for i in plan["invalid"]})
        removed = prune_task(store, captures, date, processed_rows)
        if removed:
            logger.info("removed %d slice(s) whose captures are gone: %s", len(removed), ", ".join(removed))
        refresh_task(store)
        summary = report_task(store, date, night_run_id, results, failures, reports_dir, captures,
                              str(Path(farm_config).absolute()) if farm_config else None)
        _publish(summary)
        logger.info("night %s %s; store %s; reports %s\n%s", date, summary["status"], store, summary["report_dir"],
                    summary["summary_markdown"])
        if summary.get("report_error"):
            logger.warning("night %s: reports failed (%s); wrote the summary table instead", date,
                           summary["report_error"])
        if summary["status"] in ("partial", "failed"):
            name = "Partial" if summary["status"] == "partial" else "Failed"
            return Failed(name=name, message=_not_counted(date, failures, summary["refused"]), data=summary)
        return Completed(message=f"night {date}: {summary['sub_regions_ok']} sub-region(s) processed", data=summary)


def _not_counted(date: str, failures: list[dict], refused: list[dict]) -> str:
    """The state message of a night that did not count everything."""
    parts = []
    if failures:
        parts.append(f"{len(failures)} sub-region(s) failed: " + ", ".join(f"{f['row']}/{f['sub_region']}"
                                                                           for f in failures))
    if refused:
        parts.append(f"{len(refused)} folder(s) refused: " + ", ".join(repr(r["folder"]) for r in refused))
    return f"night {date}: " + "; ".join(parts)


def _publish(summary: dict) -> None:
    """The night's summary as Prefect artifacts (a per-row table and the Markdown summary)."""
    key = f"night-{summary['date']}"
    table = summary["rows"] or [{"row": "(none)", "total": 0}]
    create_table_artifact(table=table, key=key, description=f"Fruit per row and quality, night {summary['date']}")
    markdown = summary["summary_markdown"]
    if summary.get("report_markdown"):
        markdown += "\n---\n\n" + summary["report_markdown"]
    create_markdown_artifact(markdown=markdown, key=f"{key}-summary",
                             description=f"Night {summary['date']}: {summary['status']}")


@flow(name="backfill")
def backfill(
    start: str,
    end: str,
    captures: str = "captures",
    store: str = "store",
    model: str | None = None,
    rows: list[str] | None = None,
    max_parallel: int = 2,
    batch_size: int = 8,
    tracker: dict[str, Any] | None = None,
    dask_address: str | None = None,
    dask_workers: int | None = None,
    farm_config: str | None = None,
    tracker_settings: str = "auto",
) -> dict[str, str]:
    """Run :func:`nightly` for every capture night from ``start`` to ``end`` (inclusive).

    Nights without a capture folder are skipped. A folder in the range that looks like a date but is
    not one (``2026-02-30``, ``2026-2-28``, ``20260228``, ``2026-02-28.bak``) is not run: it is logged
    as a warning and returned as ``refused: <reason>``. A partial night does not stop the others.

    Returns:
        ``{date: status}`` for the nights run (``complete``, ``partial``, ``failed``) and ``{folder:
        "refused: <reason>"}`` for the refused folders; a ``Failed`` state named ``Partial`` carries it
        when any night is not complete or any folder was refused.
    """
    logger = get_run_logger()
    found = pipeline.find_nights(captures, start, end)
    logger.info("backfill %s..%s: %d capture night(s), %d date folder(s) refused", start, end, len(found["nights"]),
                len(found["refused"]))
    statuses: dict[str, str] = {}
    for r in found["refused"]:
        logger.warning("backfill: folder %s skipped, not a capture night: %s", r["folder"], r["reason"])
        statuses[r["folder"]] = f"refused: {r['reason']}"
    for d in found["nights"]:
        state = nightly(d.isoformat(), captures, store, model, rows, max_parallel, batch_size, tracker,
                        dask_address, dask_workers, farm_config=farm_config, tracker_settings=tracker_settings,
                        return_state=True)
        try:
            statuses[d.isoformat()] = state.result(raise_on_failure=False)["status"]
        except Exception:  # noqa: BLE001 - the night failed before producing a summary
            statuses[d.isoformat()] = "failed"
    bad = sorted(k for k, s in statuses.items() if s != "complete")
    if bad:
        return Failed(name="Partial", message=f"backfill: {len(bad)} night(s) or folder(s) not complete: {bad}",
                      data=statuses)
    return statuses


def main(argv: list[str] | None = None) -> int:
    """``python -m flows.nightly``: run one night, or a range with ``--end``."""
    p = argparse.ArgumentParser(prog="python -m flows.nightly", description=__doc__.split("\n\n")[0])
    p.add_argument("--date", help="capture night YYYY-MM-DD (default: last night in --timezone)")
    p.add_argument("--end", help="with --date: backfill every night from --date to --end")
    p.add_argument("--captures", default="captures")
    p.add_argument("--store", default="store")
    p.add_argument("--model", default=None, help="'oracle', a .safetensors file, or omitted for the shipped model")
    p.add_argument("--rows", nargs="*", default=None, help="only these rows")
    p.add_argument("--max-parallel", type=int, default=2)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--dask-address", default=None, help="Dask scheduler address, e.g. tcp://10.0.0.5:8786")
    p.add_argument("--dask-workers", type=int, default=None, help="start a local Dask cluster of N workers")
    p.add_argument("--timezone", default=None, help=f"farm timezone (default: the farm config's, else {DEFAULT_TIMEZONE})")
    p.add_argument("--farm-config", default=None, help="farm TOML file ([tracker], timezone, [labour]); without "
                   "a [tracker] table the tracker runs the settings tuned for the model")
    p.add_argument("--tracker-settings", choices=pipeline.TRACKER_SETTINGS, default="auto",
                   help="auto: the farm config's [tracker] table, else the settings tuned for the model (default); "
                        "paper: the paper's defaults")
    p.add_argument("--lock-wait-s", type=float, default=0.0,
                   help="wait this long for another run of the same night to finish (default: refuse at once)")
    args = p.parse_args(argv)
    if args.end:
        if not args.date:
            p.error("--end needs --date")
        state = backfill(args.date, args.end, args.captures, args.store, args.model, args.rows, args.max_parallel,
                         args.batch_size, None, args.dask_address, args.dask_workers, farm_config=args.farm_config,
                         tracker_settings=args.tracker_settings, return_state=True)
    else:
        state = nightly(args.date, args.captures, args.store, args.model, args.rows, args.max_parallel,
                        args.batch_size, None, args.dask_address, args.dask_workers, None, args.timezone,
                        farm_config=args.farm_config, lock_wait_s=args.lock_wait_s,
                        tracker_settings=args.tracker_settings, return_state=True)
    value = state.result(raise_on_failure=False)
    if isinstance(value, dict):
        print(json.dumps({k: v for k, v in value.items() if k != "summary_markdown"}, indent=2, default=str))
    print(f"final state: {state.name}: {state.message or ''}")
    return 0 if state.is_completed() else 1


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO)
    sys.exit(main())
