"""Which Prefect API a command will talk to, and a one-line refusal when it cannot work.

Prefect runs in one of two modes:

- **ephemeral** (no ``PREFECT_API_URL``): each process starts a temporary server of its own. Enough
  for one night or a backfill, but that server runs no scheduler service (Prefect 3.9:
  ``prefect.server.services.scheduler`` is not ``run_in_ephemeral``), so a cron schedule never
  creates a run. :func:`schedule_problem` refuses a schedule there.
- **a server** (``PREFECT_API_URL`` set, usually persistently with ``prefect config set``): when it
  is down, every Prefect call fails with a 100-line traceback ending "Failed to reach API".
  :func:`api_problem` asks its ``/health`` endpoint first and says in one line what to start or how
  to go back to the ephemeral mode.
"""

from __future__ import annotations

import os

__all__ = ["api_url", "api_source", "api_problem", "schedule_problem", "ephemeral_timeout_message",
           "API_UNREACHABLE_EXIT"]

#: Exit code of ``python -m flows.nightly`` / ``flows.deploy`` when the configured Prefect API does not answer.
API_UNREACHABLE_EXIT = 3

_EPHEMERAL_HOW = "prefect config unset PREFECT_API_URL"


def api_url() -> str | None:
    """The configured Prefect API URL (environment, profile or prefect.toml), or ``None`` (ephemeral mode)."""
    from prefect.settings import get_current_settings

    url = get_current_settings().api.url
    return str(url).rstrip("/") if url else None


def api_source() -> str:
    """Where ``PREFECT_API_URL`` comes from, in words a user can act on."""
    if os.environ.get("PREFECT_API_URL"):
        return "from the environment variable PREFECT_API_URL"
    from prefect.context import get_settings_context

    profile = get_settings_context().profile.name
    return f"set by `prefect config set` in the Prefect profile {profile!r}, where it stays until unset"


def api_problem(timeout_s: float = 10.0) -> str | None:
    """``None`` when the configured API answers (or none is configured), else the one-line reason it cannot be used.

    Any HTTP answer counts as reachable (Prefect Cloud may answer ``/health`` with an error code); only a
    connection that cannot be made, or no answer within ``timeout_s``, is a problem.
    """
    url = api_url()
    if url is None:
        return None
    import httpx

    try:
        httpx.get(f"{url}/health", timeout=timeout_s)
    except httpx.HTTPError as exc:
        reason = type(exc).__name__ if not str(exc) else f"{type(exc).__name__}: {exc}"
        how = ("`unset PREFECT_API_URL` in this shell (and `prefect config unset PREFECT_API_URL` if a profile sets "
               "it too)" if os.environ.get("PREFECT_API_URL") else f"`{_EPHEMERAL_HOW}`")
        return (f"the Prefect API {url} ({api_source()}) does not answer ({reason}); start the server "
                f"(`prefect server start`, or its service: flows/README.md) or, to run without a server in "
                f"Prefect's ephemeral mode, {how}")
    return None


def schedule_problem() -> str | None:
    """Why a schedule cannot fire here, in one line, or ``None`` when it can (a server that answers)."""
    if api_url() is None:
        return ("a schedule needs a Prefect server: without PREFECT_API_URL Prefect runs a temporary server "
                "that creates no scheduled runs. Start one (`prefect server start`) and point at it "
                "(`prefect config set PREFECT_API_URL=http://127.0.0.1:4200/api`), then run this again; "
                "for a single night use `python -m flows.nightly`")
    return api_problem()


def ephemeral_timeout_message() -> str:
    """The one line for Prefect's temporary server not answering within its start-up limit (a busy machine)."""
    from prefect.settings import get_current_settings

    limit = get_current_settings().server.ephemeral.startup_timeout_seconds
    return (f"Prefect's temporary server did not start within {limit} s (a busy machine?); nothing was written. "
            "Allow it longer, e.g. `export PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS=120`, or run a server "
            "(`prefect server start` and `prefect config set PREFECT_API_URL=http://127.0.0.1:4200/api`)")
