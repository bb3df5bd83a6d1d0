"""The nightly cron deployment, in the farm config's timezone: served by this process, or on a work pool.

A schedule needs a running Prefect server: Prefect's ephemeral mode (no ``PREFECT_API_URL``) starts a
temporary server that runs no scheduler, so a schedule there would never create a run. This command
refuses that case in one line (exit 2) and says what to start::

    prefect server start                                   # terminal 1 (UI on http://127.0.0.1:4200)
    prefect config set PREFECT_API_URL=http://127.0.0.1:4200/api
    python -m flows.deploy --captures /data/captures --store /data/store --farm-config /data/farm.toml   # terminal 2

That registers the ``pepperq-nightly`` deployment with a cron schedule (default 06:00 every day, farm
time, after the robot's night capture) and serves it: it keeps running and starts each scheduled run
in-process. With ``--work-pool NAME`` it registers the deployment on that work pool instead and exits;
``prefect worker start --pool NAME`` then runs the scheduled nights (the same as ``prefect deploy``
with the repository's ``prefect.yaml``). Trigger a run by hand with
``prefect deployment run 'nightly/pepperq-nightly' -p date=2026-12-01``.

The schedule's timezone is the farm config's ``timezone`` (``--farm-config``; without one,
:class:`pepperq.config.FarmConfig`'s default), the same one the runs use to pick last night. The
deployment stores the night's :class:`~flows.parameters.NightParameters` (its ``params`` parameter;
the flags are the same as ``python -m flows.nightly``'s), with the paths made absolute. The tracker
settings every scheduled run will use are resolved when the deployment is built (and printed).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from prefect import serve
from prefect.schedules import Cron

from flows.api import API_UNREACHABLE_EXIT, schedule_problem
from flows.checks import ArgumentError, check_night_arguments, farm_timezone
from flows.nightly import nightly, tracker_settings_of
from flows.parameters import NightParameters, add_arguments, from_arguments, validation_message

log = logging.getLogger(__name__)

__all__ = ["build_deployment", "build_parser", "main", "ENTRYPOINT", "DEPLOYMENT_NAME"]

#: The nightly flow as Prefect names it in a deployment (``prefect.yaml`` holds the same).
ENTRYPOINT = "flows/nightly.py:nightly"
DEPLOYMENT_NAME = "pepperq-nightly"
#: The folder ``ENTRYPOINT`` is relative to (a worker's runs start there).
PROJECT_DIR = Path(__file__).resolve().parents[1]
DESCRIPTION = "Process last night's captures: detect, track, count, store, report."


def _schedule_and_parameters(params: NightParameters, cron: str) -> tuple[Cron, dict, str]:
    params = params.absolute()
    settings = tracker_settings_of(params)
    schedule = Cron(cron, timezone=farm_timezone(params))
    return schedule, {"params": params.model_dump()}, settings.source


def build_deployment(*, params: NightParameters, cron: str = "0 6 * * *", name: str = DEPLOYMENT_NAME):
    """A deployment of :func:`flows.nightly.nightly` on a cron schedule in the farm config's timezone.

    The ``date`` parameter is left unset so each run processes the night before it
    (:func:`flows.checks.default_night` in the same timezone). The tracker settings the runs will use
    are resolved here, so a bad farm config or a model without tuned settings fails now, not at 06:00.

    Args:
        params: the night's parameters, stored with the paths made absolute.
        cron: schedule, e.g. ``"0 6 * * *"`` = 06:00 every day in the farm's timezone.
        name: deployment name.

    Raises:
        ConfigError: tracker settings that cannot be resolved (see :func:`flows.nightly.tracker_settings_of`).
        ArgumentError: a farm config that cannot be loaded.
    """
    schedule, parameters, source = _schedule_and_parameters(params, cron)
    log.info("deployment %s: tracker settings %s", name, source)
    return nightly.to_deployment(name=name, schedules=[schedule], parameters=parameters,
                                 description=f"{DESCRIPTION} Tracker settings: {source}.", tags=["pepperq", "nightly"])


def deploy_to_work_pool(*, params: NightParameters, work_pool: str, cron: str = "0 6 * * *",
                        name: str = DEPLOYMENT_NAME):
    """Register the deployment on ``work_pool`` (a ``process`` pool: its worker runs each night in this folder).

    Returns:
        The deployment's id.
    """
    schedule, parameters, source = _schedule_and_parameters(params, cron)
    flow = nightly.from_source(source=str(PROJECT_DIR), entrypoint=ENTRYPOINT)
    return flow.deploy(name=name, work_pool_name=work_pool, schedules=[schedule], parameters=parameters,
                       description=f"{DESCRIPTION} Tracker settings: {source}.", tags=["pepperq", "nightly"],
                       print_next_steps=False, ignore_warnings=True)


def build_parser() -> argparse.ArgumentParser:
    """``python -m flows.deploy``'s parser: ``--cron``, ``--name``, ``--work-pool`` and one flag per night parameter."""
    p = argparse.ArgumentParser(prog="python -m flows.deploy", description=__doc__.split("\n\n")[0])
    p.add_argument("--cron", default="0 6 * * *",
                   help="schedule in the farm config's timezone (default: 0 6 * * *, 06:00 every day)")
    p.add_argument("--name", default=DEPLOYMENT_NAME, help=f"deployment name (default: {DEPLOYMENT_NAME})")
    p.add_argument("--work-pool", default=None,
                   help="register the deployment on this work pool and exit (run it with prefect worker start "
                        "--pool NAME) instead of serving it from this process")
    add_arguments(p, required=("captures", "store"))
    return p


def main(argv: list[str] | None = None) -> int:
    """Check the arguments and the server (one line and exit 2 or 3 when they cannot work), then deploy."""
    p = build_parser()
    args = p.parse_args(argv)
    try:
        params = from_arguments(args)
        check_night_arguments(params, need_night_folder=False)
        Cron(args.cron)
    except ArgumentError as exc:
        return _error(p, str(exc), 2)
    except ValueError as exc:  # pydantic's ValidationError (a NightParameters value), or a bad cron
        return _error(p, validation_message(exc) if hasattr(exc, "errors") else f"--cron {args.cron!r}: {exc}", 2)
    problem = schedule_problem()
    if problem is not None:
        return _error(p, problem, 2 if "needs a Prefect server" in problem else API_UNREACHABLE_EXIT)
    if args.work_pool:
        try:
            deployment_id = deploy_to_work_pool(params=params, work_pool=args.work_pool, cron=args.cron,
                                                name=args.name)
        except ValueError as exc:  # Prefect: "Could not find work pool 'x'. Please create it before deploying..."
            if "Could not find work pool" not in str(exc):
                raise
            return _error(p, f"--work-pool {args.work_pool}: no such work pool on the Prefect server; create it once "
                             f"with `prefect work-pool create {args.work_pool} --type process`", 2)
        print(f"deployment nightly/{args.name} ({deployment_id}) on work pool {args.work_pool!r}, schedule "
              f"{args.cron!r} in {farm_timezone(params)}; start its worker: prefect worker start --pool {args.work_pool}")
        return 0
    deployment = build_deployment(params=params, cron=args.cron, name=args.name)
    print(f"deployment nightly/{args.name}: schedule {args.cron!r} in {farm_timezone(params)}; tracker settings: "
          f"{tracker_settings_of(deployment.parameters).source}", flush=True)
    serve(deployment)
    return 0


def _error(parser: argparse.ArgumentParser, message: str, code: int) -> int:
    print(f"{parser.prog}: error: {message}", file=sys.stderr)
    return code


if __name__ == "__main__":
    sys.exit(main())
