"""The nightly cron deployment, in the farm's timezone.

With a real Prefect server (so runs, logs and artifacts persist and show in the UI)::

    prefect server start                                   # terminal 1 (UI on http://127.0.0.1:4200)
    prefect config set PREFECT_API_URL=http://127.0.0.1:4200/api
    python -m flows.deploy --captures /data/captures --store /data/store --model oracle   # terminal 2

The second command registers the ``pepperq-nightly`` deployment with a cron schedule (default
06:00 every day, farm time, after the robot's night capture) and serves it: it keeps running and
starts each scheduled run in-process. Trigger one by hand with
``prefect deployment run 'nightly/pepperq-nightly' -p date=2026-12-01``.

Without ``PREFECT_API_URL`` Prefect starts a temporary local server for as long as this process lives.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from prefect import serve
from prefect.schedules import Cron

from flows.nightly import DEFAULT_TIMEZONE, nightly

__all__ = ["build_deployment", "main"]


def build_deployment(
    captures: str,
    store: str,
    model: str | None = None,
    cron: str = "0 6 * * *",
    timezone: str = DEFAULT_TIMEZONE,
    name: str = "pepperq-nightly",
    max_parallel: int = 2,
    dask_address: str | None = None,
    extra_parameters: dict[str, Any] | None = None,
):
    """A deployment of :func:`flows.nightly.nightly` on a cron schedule in ``timezone``.

    The ``date`` parameter is left unset so each run processes the night before it
    (:func:`flows.nightly.default_night` in the same timezone).

    Args:
        captures, store, model: the flow's parameters.
        cron: schedule, e.g. ``"0 6 * * *"`` = 06:00 every day in ``timezone``.
        timezone: IANA timezone of the farm, e.g. ``"Australia/Brisbane"``.
        name: deployment name.
        max_parallel: sub-regions at once on the serving machine.
        dask_address: run the sub-region tasks on this Dask scheduler instead.
        extra_parameters: more flow parameters (``rows``, ``tracker``, ``batch_size``...).
    """
    params: dict[str, Any] = {"captures": captures, "store": store, "model": model, "timezone": timezone,
                              "max_parallel": max_parallel, "dask_address": dask_address}
    params.update(extra_parameters or {})
    return nightly.to_deployment(
        name=name,
        schedules=[Cron(cron, timezone=timezone)],
        parameters=params,
        description="Process last night's captures: detect, track, count, store, report.",
        tags=["pepperq", "nightly"],
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m flows.deploy", description="Serve the nightly cron deployment.")
    p.add_argument("--captures", required=True)
    p.add_argument("--store", required=True)
    p.add_argument("--model", default=None)
    p.add_argument("--cron", default="0 6 * * *")
    p.add_argument("--timezone", default=DEFAULT_TIMEZONE)
    p.add_argument("--name", default="pepperq-nightly")
    p.add_argument("--max-parallel", type=int, default=2)
    p.add_argument("--dask-address", default=None)
    args = p.parse_args(argv)
    deployment = build_deployment(args.captures, args.store, args.model, args.cron, args.timezone, args.name,
                                  args.max_parallel, args.dask_address)
    serve(deployment)
    return 0


if __name__ == "__main__":
    sys.exit(main())
