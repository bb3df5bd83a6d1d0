"""The nightly cron deployment, in the farm's timezone.

With a real Prefect server (so runs, logs and artifacts persist and show in the UI)::

    prefect server start                                   # terminal 1 (UI on http://127.0.0.1:4200)
    prefect config set PREFECT_API_URL=http://127.0.0.1:4200/api
    python -m flows.deploy --captures /data/captures --store /data/store --farm-config /data/farm.toml   # terminal 2

The second command registers the ``pepperq-nightly`` deployment with a cron schedule (default
06:00 every day, farm time, after the robot's night capture) and serves it: it keeps running and
starts each scheduled run in-process. Trigger one by hand with
``prefect deployment run 'nightly/pepperq-nightly' -p date=2026-12-01``.

Without ``PREFECT_API_URL`` Prefect starts a temporary local server for as long as this process lives.

The deployment stores the night's :class:`~flows.parameters.NightParameters` (its ``params``
parameter; the flags are the same as ``python -m flows.nightly``'s). The tracker settings every
scheduled run will use are resolved when the deployment is built (and printed): the farm config's
``[tracker]`` table, else the settings tuned for the model; the paper's defaults only with
``--tracker-settings paper``. A model that records no tuned settings is refused.
"""

from __future__ import annotations

import argparse
import logging
import sys

from prefect import serve
from prefect.schedules import Cron

from flows.nightly import DEFAULT_TIMEZONE, nightly, tracker_settings_of
from flows.parameters import NightParameters, add_arguments, from_arguments
from pepperq.config import ConfigError, load_farm_config

log = logging.getLogger(__name__)

__all__ = ["build_deployment", "build_parser", "main"]


def build_deployment(*, params: NightParameters, cron: str = "0 6 * * *", name: str = "pepperq-nightly"):
    """A deployment of :func:`flows.nightly.nightly` on a cron schedule in the farm's timezone.

    The ``date`` parameter is left unset so each run processes the night before it
    (:func:`flows.nightly.default_night` in the same timezone). The tracker settings the runs will use
    are resolved here, so a bad farm config or a model without tuned settings fails now, not at 06:00.

    Args:
        params: the night's parameters, stored with the paths made absolute; its ``timezone`` (default:
            the farm config's, else :data:`flows.nightly.DEFAULT_TIMEZONE`) is the schedule's and is
            stored too, so the runs pick the same night the schedule means.
        cron: schedule, e.g. ``"0 6 * * *"`` = 06:00 every day in the farm's timezone.
        name: deployment name.

    Raises:
        ConfigError: a bad farm config, or tracker settings that cannot be resolved (see
            :func:`flows.nightly.tracker_settings_of`).
    """
    params = params.absolute()
    timezone = params.timezone or (load_farm_config(params.farm_config).timezone if params.farm_config
                                   else DEFAULT_TIMEZONE)
    params = params.model_copy(update={"timezone": timezone})
    settings = tracker_settings_of(params)
    log.info("deployment %s: tracker settings %s", name, settings.source)
    return nightly.to_deployment(
        name=name,
        schedules=[Cron(cron, timezone=timezone)],
        parameters={"params": params.model_dump()},
        description="Process last night's captures: detect, track, count, store, report. "
                    f"Tracker settings: {settings.source}.",
        tags=["pepperq", "nightly"],
    )


def build_parser() -> argparse.ArgumentParser:
    """``python -m flows.deploy``'s parser: ``--cron``, ``--name`` and one flag per night parameter."""
    p = argparse.ArgumentParser(prog="python -m flows.deploy", description="Serve the nightly cron deployment.")
    p.add_argument("--cron", default="0 6 * * *", help="schedule in the farm's timezone (default: 0 6 * * *)")
    p.add_argument("--name", default="pepperq-nightly")
    add_arguments(p, required=("captures", "store"))
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        deployment = build_deployment(params=from_arguments(args), cron=args.cron, name=args.name)
    except (ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"deployment {args.name}: tracker settings: {tracker_settings_of(deployment.parameters).source}")
    serve(deployment)
    return 0


if __name__ == "__main__":
    sys.exit(main())
