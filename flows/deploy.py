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

The tracker settings every scheduled run will use are resolved when the deployment is built (and
printed): the farm config's ``[tracker]`` table, else the settings tuned for the model; the paper's
defaults only with ``--tracker-settings paper``. A model that records no tuned settings is refused.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any

from prefect import serve
from prefect.schedules import Cron

from flows.nightly import DEFAULT_TIMEZONE, nightly, tracker_settings_of
from pepperq.config import ConfigError, load_farm_config
from pepperq.pipeline import TRACKER_SETTINGS

log = logging.getLogger(__name__)

__all__ = ["build_deployment", "main"]


def build_deployment(
    captures: str,
    store: str,
    model: str | None = None,
    cron: str = "0 6 * * *",
    timezone: str | None = None,
    name: str = "pepperq-nightly",
    max_parallel: int = 2,
    dask_address: str | None = None,
    extra_parameters: dict[str, Any] | None = None,
    farm_config: str | None = None,
    tracker_settings: str = "auto",
):
    """A deployment of :func:`flows.nightly.nightly` on a cron schedule in ``timezone``.

    The ``date`` parameter is left unset so each run processes the night before it
    (:func:`flows.nightly.default_night` in the same timezone). The tracker settings the runs will use
    are resolved here, so a bad farm config or a model without tuned settings fails now, not at 06:00.

    Args:
        captures, store, model: the flow's parameters.
        cron: schedule, e.g. ``"0 6 * * *"`` = 06:00 every day in ``timezone``.
        timezone: IANA timezone of the farm, e.g. ``"Australia/Brisbane"`` (default: the farm config's,
            else :data:`flows.nightly.DEFAULT_TIMEZONE`).
        name: deployment name.
        max_parallel: sub-regions at once on the serving machine.
        dask_address: run the sub-region tasks on this Dask scheduler instead.
        extra_parameters: more flow parameters (``rows``, ``tracker``, ``batch_size``...).
        farm_config: the farm TOML file (stored as an absolute path): tracker settings, timezone, labour.
        tracker_settings: ``"auto"`` or ``"paper"`` (see :func:`pepperq.pipeline.resolve_tracker_settings`).

    Raises:
        ConfigError: a bad farm config, or tracker settings that cannot be resolved (see
            :func:`flows.nightly.tracker_settings_of`).
    """
    farm_path = str(Path(farm_config).absolute()) if farm_config else None
    timezone = timezone or (load_farm_config(farm_path).timezone if farm_path else DEFAULT_TIMEZONE)
    params: dict[str, Any] = {"captures": captures, "store": store, "model": model, "timezone": timezone,
                              "max_parallel": max_parallel, "dask_address": dask_address, "farm_config": farm_path,
                              "tracker_settings": tracker_settings}
    params.update(extra_parameters or {})
    settings = tracker_settings_of(params)
    log.info("deployment %s: tracker settings %s", name, settings.source)
    return nightly.to_deployment(
        name=name,
        schedules=[Cron(cron, timezone=timezone)],
        parameters=params,
        description="Process last night's captures: detect, track, count, store, report. "
                    f"Tracker settings: {settings.source}.",
        tags=["pepperq", "nightly"],
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m flows.deploy", description="Serve the nightly cron deployment.")
    p.add_argument("--captures", required=True)
    p.add_argument("--store", required=True)
    p.add_argument("--model", default=None)
    p.add_argument("--farm-config", default=None,
                   help="farm TOML file ([tracker], timezone, [labour]), stored in the deployment; without a "
                        "[tracker] table the runs use the settings tuned for the model")
    p.add_argument("--tracker-settings", choices=TRACKER_SETTINGS, default="auto",
                   help="auto (default): the farm config's [tracker], else the model's tuned settings; "
                        "paper: the paper's defaults")
    p.add_argument("--cron", default="0 6 * * *")
    p.add_argument("--timezone", default=None, help=f"farm timezone (default: the farm config's, else {DEFAULT_TIMEZONE})")
    p.add_argument("--name", default="pepperq-nightly")
    p.add_argument("--max-parallel", type=int, default=2)
    p.add_argument("--dask-address", default=None)
    args = p.parse_args(argv)
    try:
        deployment = build_deployment(args.captures, args.store, args.model, args.cron, args.timezone, args.name,
                                      args.max_parallel, args.dask_address, farm_config=args.farm_config,
                                      tracker_settings=args.tracker_settings)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"deployment {args.name}: tracker settings: {tracker_settings_of(deployment.parameters).source}")
    serve(deployment)
    return 0


if __name__ == "__main__":
    sys.exit(main())
