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

Parameters: ``nightly(date=..., params=NightParameters(...))`` and ``backfill(start=..., end=...,
params=...)`` take the same :class:`~flows.parameters.NightParameters`, and the command-line flags are
built from its fields, so the flows, the deployment and both CLIs cannot drift apart.

A sub-region that fails (after two retries for I/O errors) fails alone: the others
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
import json
import logging
import os
import sys
from collections.abc import Mapping
from typing import Any

from prefect import flow, get_run_logger, task
from prefect.artifacts import create_markdown_artifact, create_table_artifact
from prefect.states import Completed, Failed
from prefect.task_runners import ThreadPoolTaskRunner

from flows.api import API_UNREACHABLE_EXIT, api_problem, ephemeral_timeout_message
from flows.checks import ArgumentError, check_date, check_night_arguments, default_night
from flows.parameters import (DEFAULT_TRACKER_NAME, NightParameters, SubRegionJob, add_arguments, from_arguments,
                              validation_message)
from pepperq import pipeline
from pepperq.config import load_farm_config
from pepperq.store.track_store import new_run_id

__all__ = ["nightly", "backfill", "process_sub_regions", "make_task_runner", "default_night", "tracker_settings_of",
           "detector_threads_here", "NightParameters", "build_parser", "main", "with_promoted_model"]

def tracker_settings_of(params: NightParameters | Mapping[str, Any]) -> pipeline.TrackerSettings:
    """The tracker settings a :func:`nightly` run with these parameters uses.

    Args:
        params: the night's parameters, their mapping, or a deployment's stored parameters
            (``{"params": {...}}``).

    Raises:
        ConfigError: bad settings, or a model without tuned settings and none given.
    """
    if not isinstance(params, NightParameters):
        params = NightParameters.model_validate(params["params"] if "params" in params else params)
    params = with_promoted_model(params)
    return pipeline.resolve_tracker_settings(params.model, params.farm_config, params.tracker,
                                             params.tracker_settings, require_tuned=True)


def with_promoted_model(params: NightParameters) -> NightParameters:
    """The parameters with the store's promoted model (``pepperq models promote``) when none is given.

    An explicit ``model`` wins. The promoted model's copy in the store has its tuned tracker settings beside
    it (``<store>/models/<sha>/model.json``), so they become the model's tuned settings (the usual precedence
    then applies: ``tracker`` > the farm config's ``[tracker]`` > the model's).
    """
    if params.model is not None:
        return params
    from pepperq.store.models_registry import ModelRegistry

    path = ModelRegistry(params.store).current_model_path()
    return params if path is None else params.model_copy(update={"model": str(path)})


def _is_io_error(task, task_run, state) -> bool:
    """Retry only I/O errors (a flaky share, a locked file); bad input fails at once."""
    try:
        exc = state.result(raise_on_failure=False)
    except Exception:  # noqa: BLE001 - result unavailable: do not retry blindly
        return False
    return isinstance(exc, OSError) and not isinstance(exc, (FileNotFoundError, NotADirectoryError))


def detector_threads_here(max_parallel: int) -> int:
    """Torch threads for one sub-region task, decided where the task runs.

    On a Dask worker: one per task (Dask's convention, as its nanny sets ``OMP_NUM_THREADS=1``: the
    cores are used by worker processes, ``dask worker --nworkers <cores> --nthreads 1``; more torch
    threads per task only oversubscribe them). Elsewhere: this machine's cores shared by the
    ``max_parallel`` tasks of the local thread pool.
    """
    if _in_dask_worker():
        return 1
    return max(1, (os.cpu_count() or 1) // max_parallel)


def _in_dask_worker() -> bool:
    try:
        from distributed import get_worker

        get_worker()
    except (ImportError, ValueError):
        return False
    return True


@task(name="plan-night", retries=2, retry_delay_seconds=2, retry_condition_fn=_is_io_error)
def plan_task(*, captures: str, date: str, store: str, rows: list[str] | None, night_run_id: str) -> dict:
    return pipeline.plan_night(captures, date, store, rows, night_run_id)


def _progress_logger(row: str, sub_region: str):
    """A ``progress(done, total)`` callback logging 25/50/75 % once each."""
    logger = get_run_logger()
    marks = {25, 50, 75}

    def progress(done: int, total: int | None) -> None:
        if total:
            hit = [m for m in sorted(marks) if 100 * done // total >= m]
            if hit:
                marks.difference_update(hit)
                logger.info("%s/%s: %d/%d frames (%d%%)", row, sub_region, done, total, hit[-1])

    return progress


@task(name="process-sub-region", task_run_name="{job.row}/{job.sub_region}", retries=2,
      retry_delay_seconds=[2, 10], retry_condition_fn=_is_io_error)
def process_task(*, job: SubRegionJob) -> dict:
    # Only a tracker other than the default is named, so this runs on a pipeline without tracker_name too.
    named = {"tracker_name": job.tracker_name} if job.tracker_name != DEFAULT_TRACKER_NAME else {}
    result = pipeline.run_sub_region(
        captures=job.captures, date=job.date, row=job.row, sub_region=job.sub_region, store_root=job.store,
        model=job.model, detector_backend=job.detector_backend, tracker=job.tracker, batch_size=job.batch_size,
        night_run_id=job.night_run_id,
        progress=_progress_logger(job.row, job.sub_region), detector_threads=detector_threads_here(job.max_parallel),
        publish=False, tracker_source=job.tracker_source, capture=job.capture, **named)
    c = result["counts"]
    get_run_logger().info(
        "%s/%s done: %d frames (%d skipped), %d tracks, %d fruit (%s) in %.2f s", job.row, job.sub_region,
        result["frames_read"], result["frames_skipped"], result["num_tracks"], c["total"],
        ", ".join(f"{k} {v}" for k, v in c.items() if k != "total"), result["durations_s"]["total_s"])
    return result


@task(name="prune-removed")
def prune_task(*, store: str, captures: str, date: str, rows: list[str]) -> list[str]:
    return pipeline.prune_removed(store, captures, date, rows)


@task(name="refresh-views", retries=2, retry_delay_seconds=2, retry_condition_fn=_is_io_error)
def refresh_task(*, store: str) -> list[str]:
    return pipeline.refresh_store(store)


@task(name="night-report")
def report_task(*, params: NightParameters, date: str, night_run_id: str, results: list[dict],
                failures: list[dict]) -> dict:
    return pipeline.summarise_night(params.store, date, night_run_id, results, failures, params.reports_dir,
                                    params.captures, params.farm_config)


def make_task_runner(params: NightParameters):
    """The task runner for the sub-region tasks.

    ``params.dask_address``: tasks run on that Dask scheduler's workers (their environment must hold
    ``PREFECT_API_URL`` of a real server: flows/README, "Scale-out on Dask"). ``params.dask_workers``:
    a local ``dask.distributed`` cluster of that many single-threaded worker processes, told this
    flow's API address, so a worker does not start its own temporary Prefect server (~20 s each).
    Otherwise a thread pool of ``params.max_parallel``.
    """
    if params.dask_address or params.dask_workers:
        from prefect_dask import DaskTaskRunner

        if params.dask_address:
            return DaskTaskRunner(address=params.dask_address)
        env = {"PREFECT_API_URL": api} if (api := _flow_api_url()) else {}
        return DaskTaskRunner(cluster_kwargs={"n_workers": params.dask_workers, "threads_per_worker": 1,
                                              "processes": True, "dashboard_address": None, "env": env})
    return ThreadPoolTaskRunner(max_workers=params.max_parallel)


def _flow_api_url() -> str | None:
    """The Prefect API this flow run reports to (a temporary server's too), or ``None`` outside a run."""
    from prefect.context import FlowRunContext

    ctx = FlowRunContext.get()
    client = getattr(ctx, "client", None)
    return str(client.api_url).rstrip("/") if client is not None else None


@flow(name="process-sub-regions")
def process_sub_regions(*, jobs: list[SubRegionJob]) -> list[dict]:
    """Run every sub-region task on this flow's task runner; a failure is returned, not raised."""
    futures = [process_task.submit(job=job) for job in jobs]
    outcomes = []
    for job, fut in zip(jobs, futures):
        fut.wait()
        value = fut.result(raise_on_failure=False)
        if fut.state.is_completed():
            outcomes.append({"ok": True, "result": value})
        else:
            error = f"{type(value).__name__}: {value}" if isinstance(value, BaseException) else str(fut.state.message)
            outcomes.append({"ok": False, "row": job.row, "sub_region": job.sub_region, "error": error})
    return outcomes


def _jobs(params: NightParameters, date: str, items: list[dict], night_run_id: str,
          settings: pipeline.TrackerSettings, capture: dict[str, Any]) -> list[SubRegionJob]:
    """One :class:`SubRegionJob` per planned sub-region."""
    return [SubRegionJob(captures=params.captures, date=date, row=it["row"], sub_region=it["sub_region"],
                         store=params.store, model=params.model, detector_backend=params.detector_backend,
                         tracker=dataclasses.asdict(settings.config),
                         tracker_source=settings.source, tracker_name=params.tracker_name,
                         batch_size=params.batch_size, night_run_id=night_run_id, capture=capture,
                         max_parallel=params.max_parallel)
            for it in items]


@flow(name="nightly")
def nightly(*, date: str | None = None, params: NightParameters = NightParameters()):
    """Process one capture night: plan -> detect/track/write per sub-region -> views -> reports.

    Args:
        date: ``YYYY-MM-DD`` capture night (default: :func:`default_night` in the farm config's
            ``timezone``: last night on the farm).
        params: how to process it (:class:`~flows.parameters.NightParameters`): captures, store, model,
            tracker settings (``tracker`` > the farm config's ``[tracker]`` > the settings tuned for the
            model; the paper's with ``tracker_settings="paper"``), parallelism, reports folder, lock wait.
            One run per night at a time (:func:`pepperq.pipeline.night_lock`): a second waits up to
            ``lock_wait_s``, then is refused, never mixed in.

    Returns:
        The night's summary dict (:func:`pepperq.pipeline.summarise_night`) in a ``Completed`` state,
        or a ``Failed`` state named ``Partial`` (some sub-regions failed) carrying the same summary.
    """
    logger = get_run_logger()
    params = with_promoted_model(params.absolute())
    farm = load_farm_config(params.farm_config)
    settings = tracker_settings_of(params)
    # A bad date fails here, before the night lock creates the store (a deployment's run is not checked by main()).
    date = check_date(date, "date", farm.timezone).isoformat() if date else default_night(farm.timezone)
    from prefect.runtime import flow_run

    night_run_id = str(flow_run.id or new_run_id())
    with pipeline.night_lock(params.store, date, wait_s=params.lock_wait_s):
        plan = plan_task(captures=params.captures, date=date, store=params.store, rows=params.rows,
                         night_run_id=night_run_id)
        logger.info("night %s: %d sub-region(s) to process, %d invalid manifest(s), %d folder(s) refused; "
                    "tracker settings: %s", date, len(plan["valid"]), len(plan["invalid"]), len(plan["refused"]),
                    settings.source)
        for r in plan["refused"]:
            logger.warning("night %s: folder %s refused, not counted: %s", date, r["folder"], r["reason"])
        outcomes = []
        if plan["valid"]:
            jobs = _jobs(params, date, plan["valid"], night_run_id, settings, dataclasses.asdict(farm.capture))
            outcomes = process_sub_regions.with_options(task_runner=make_task_runner(params))(jobs=jobs)
        results = [o["result"] for o in outcomes if o["ok"]]
        failures = [dict(i) for i in plan["invalid"]] + [
            {"row": o["row"], "sub_region": o["sub_region"], "error": o["error"]} for o in outcomes if not o["ok"]]
        processed_rows = sorted({i["row"] for i in plan["valid"]} | {i["row"] for i in plan["invalid"]})
        removed = prune_task(store=params.store, captures=params.captures, date=date, rows=processed_rows)
        if removed:
            logger.info("removed %d slice(s) whose captures are gone: %s", len(removed), ", ".join(removed))
        refresh_task(store=params.store)
        summary = report_task(params=params, date=date, night_run_id=night_run_id, results=results,
                              failures=failures)
        _publish(summary)
        logger.info("night %s %s; store %s; reports %s\n%s", date, summary["status"], params.store,
                    summary["report_dir"], summary["summary_markdown"])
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
def backfill(*, start: str, end: str, params: NightParameters = NightParameters()) -> dict[str, str]:
    """Run :func:`nightly` with the same ``params`` for every capture night from ``start`` to ``end`` (inclusive).

    Nights without a capture folder are skipped. A folder in the range that looks like a date but is
    not one (``2026-02-30``, ``2026-2-28``, ``20260228``, ``2026-02-28.bak``) is not run: it is logged
    as a warning and returned as ``refused: <reason>``. A partial night does not stop the others.

    Returns:
        ``{date: status}`` for the nights run (``complete``, ``partial``, ``failed``) and ``{folder:
        "refused: <reason>"}`` for the refused folders; a ``Failed`` state named ``Partial`` carries it
        when any night is not complete or any folder was refused.
    """
    logger = get_run_logger()
    found = pipeline.find_nights(params.captures, start, end)
    logger.info("backfill %s..%s: %d capture night(s), %d date folder(s) refused", start, end, len(found["nights"]),
                len(found["refused"]))
    statuses: dict[str, str] = {}
    for r in found["refused"]:
        logger.warning("backfill: folder %s skipped, not a capture night: %s", r["folder"], r["reason"])
        statuses[r["folder"]] = f"refused: {r['reason']}"
    for d in found["nights"]:
        state = nightly(date=d.isoformat(), params=params, return_state=True)
        try:
            statuses[d.isoformat()] = state.result(raise_on_failure=False)["status"]
        except Exception:  # noqa: BLE001 - the night failed before producing a summary
            statuses[d.isoformat()] = "failed"
    bad = sorted(k for k, s in statuses.items() if s != "complete")
    if bad:
        return Failed(name="Partial", message=f"backfill: {len(bad)} night(s) or folder(s) not complete: {bad}",
                      data=statuses)
    return statuses


def build_parser() -> argparse.ArgumentParser:
    """``python -m flows.nightly``'s parser: ``--date``, ``--end`` and one flag per night parameter."""
    p = argparse.ArgumentParser(prog="python -m flows.nightly", description=__doc__.split("\n\n")[0],
                                epilog="Exit codes: 0 the night (every night) complete; 1 partial or failed; "
                                       "2 bad arguments, nothing started or written; 3 the configured Prefect API "
                                       "does not answer.")
    p.add_argument("--date", help="capture night YYYY-MM-DD (default: last night in the farm config's timezone)")
    p.add_argument("--end", help="with --date: backfill every night from --date to --end")
    add_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    """``python -m flows.nightly``: run one night, or a range with ``--end``.

    Every argument is checked first (:mod:`flows.checks`) and the configured Prefect API asked
    (:func:`flows.api.api_problem`): a problem is one line on stderr, before Prefect starts or
    anything is written.
    """
    p = build_parser()
    args = p.parse_args(argv)
    try:
        params = from_arguments(args)
        dates = check_night_arguments(params, (args.date, args.end))
    except ArgumentError as exc:
        return _error(p, str(exc), 2)
    except ValueError as exc:  # pydantic's ValidationError: a value out of range, named by its flag
        return _error(p, validation_message(exc), 2)
    problem = api_problem()
    if problem is not None:
        return _error(p, problem, API_UNREACHABLE_EXIT)
    try:
        if args.end:
            state = backfill(start=dates[0], end=dates[1], params=params, return_state=True)
        else:
            state = nightly(date=dates[0], params=params, return_state=True)
    except Exception as exc:  # the server went away after the check above: one line, not Prefect's traceback
        if _is_ephemeral_timeout(exc):
            return _error(p, ephemeral_timeout_message(), API_UNREACHABLE_EXIT)
        if not _is_api_lost(exc):
            raise
        return _error(p, f"lost the Prefect API during the run: {type(exc).__name__}: {exc}", API_UNREACHABLE_EXIT)
    value = state.result(raise_on_failure=False)
    if isinstance(value, dict):
        print(json.dumps({k: v for k, v in value.items() if k != "summary_markdown"}, indent=2, default=str))
    print(f"final state: {state.name}: {state.message or ''}")
    return 0 if state.is_completed() else 1


def _is_ephemeral_timeout(exc: BaseException) -> bool:
    return isinstance(exc, RuntimeError) and "connect to ephemeral Prefect API server" in str(exc)


def _is_api_lost(exc: BaseException) -> bool:
    import httpx

    return isinstance(exc, httpx.TransportError) or "Failed to reach API" in str(exc)


def _error(parser: argparse.ArgumentParser, message: str, code: int) -> int:
    print(f"{parser.prog}: error: {message}", file=sys.stderr)
    return code


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO)
    sys.exit(main())
