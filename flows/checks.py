"""What ``python -m flows.nightly`` and ``python -m flows.deploy`` check before Prefect starts.

A typo on the command line (``--date 01-12-2026``, ``--model orcale``, a missing captures folder or
farm config) must cost the user one line and nothing else: not the ~15 s Prefect takes to start its
temporary server, not a new store folder with a placeholder in it, not a failed night recorded for
every sub-region. So every argument that can be checked without Prefect is checked here first, and
the commands print :class:`ArgumentError`'s one line and exit 2 before anything is written.

The flows themselves still validate what they are given (a deployment's stored parameters reach them
without these checks); this module only moves the same refusals to the front.

Nothing here imports Prefect (so the checks run, and fail, before Prefect is even imported).
"""

from __future__ import annotations

import datetime as dt
import difflib
import re
import zoneinfo
from pathlib import Path

from flows.parameters import NightParameters
from pepperq import pipeline
from pepperq.config import ConfigError, load_farm_config
from pepperq.track.registry import tracker_names
from pepperq.types import validate_name

__all__ = ["ArgumentError", "check_date", "check_model", "check_night_arguments", "farm_timezone", "default_night"]

_ISO_DATE = re.compile(r"^\d{4}-\d{2}-\d{2}$")


class ArgumentError(ValueError):
    """A command-line argument that cannot work; its message names the flag and what is wrong."""


def farm_timezone(params: NightParameters) -> str:
    """The farm's timezone: its farm config's ``timezone`` (without a farm config, :class:`FarmConfig`'s default).

    Raises:
        ArgumentError: the farm config cannot be loaded.
    """
    try:
        timezone = load_farm_config(params.farm_config).timezone
    except ConfigError as exc:
        raise ArgumentError(f"--farm-config: {exc}") from None
    try:
        zoneinfo.ZoneInfo(timezone)
    except (zoneinfo.ZoneInfoNotFoundError, ValueError) as exc:
        raise ArgumentError(f"--farm-config {params.farm_config}: timezone {timezone!r} is not an IANA time zone "
                            f"(e.g. 'Australia/Brisbane', 'Europe/Amsterdam', 'UTC'): {exc}") from None
    return timezone


def default_night(timezone: str, now: dt.datetime | None = None) -> str:
    """The capture night to process: the farm-local date 12 hours ago (a 06:00 run picks last evening)."""
    now = now or dt.datetime.now(dt.timezone.utc)
    local = now.astimezone(zoneinfo.ZoneInfo(timezone))
    return (local - dt.timedelta(hours=12)).date().isoformat()


def _farm_today(timezone: str, now: dt.datetime | None = None) -> dt.date:
    return (now or dt.datetime.now(dt.timezone.utc)).astimezone(zoneinfo.ZoneInfo(timezone)).date()


def check_date(text: str, flag: str, timezone: str, now: dt.datetime | None = None) -> dt.date:
    """``text`` as a capture night: ``YYYY-MM-DD``, a real date, not after today on the farm.

    Raises:
        ArgumentError: naming ``flag``, e.g. ``--date '01-12-2026' is not a date YYYY-MM-DD``.
    """
    if not _ISO_DATE.match(text):
        raise ArgumentError(f"{flag} {text!r} is not a date YYYY-MM-DD (e.g. 2026-12-01)")
    try:
        day = dt.date.fromisoformat(text)
    except ValueError as exc:
        raise ArgumentError(f"{flag} {text!r} is not a date: {exc}") from None
    today = _farm_today(timezone, now)
    if day > today:
        raise ArgumentError(f"{flag} {text} is in the future (today is {today} in the farm's timezone {timezone})")
    return day


def check_model(model: str | None) -> None:
    """``model`` is the shipped model (``None``), ``oracle`` or an existing ``.safetensors`` file.

    A misspelling gets the closest names it could have meant (``orcale``: did you mean 'oracle'?),
    from ``oracle`` and the ``.safetensors`` files beside the path given.

    Raises:
        ArgumentError: naming ``--model``.
    """
    if model is None or model == pipeline.ORACLE_MODEL:
        return
    path = Path(model)
    if path.is_file():
        if path.suffix != ".safetensors":
            raise ArgumentError(f"--model {model}: not a .safetensors weights file (from pepperq train)")
        return
    if path.exists():
        raise ArgumentError(f"--model {model}: is a folder, not a .safetensors weights file")
    near = [pipeline.ORACLE_MODEL]
    if path.parent.is_dir():
        near += [str(path.parent / p.name) if str(path.parent) != "." else p.name
                 for p in path.parent.glob("*.safetensors")]
    close = difflib.get_close_matches(model, near, n=3, cutoff=0.6)
    hint = f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
    raise ArgumentError(f"--model {model!r}: not 'oracle' and no such weights file{hint} "
                        "(omit --model for the shipped model)")


def _check_tracker_name(name: str) -> None:
    try:
        pipeline.check_tracker_name(name)
    except ValueError as exc:
        close = difflib.get_close_matches(name, tracker_names(), n=2, cutoff=0.6)
        hint = f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
        raise ArgumentError(f"--tracker-name: {exc}{hint}") from None


def _check_folder(path: str | None, flag: str, must_exist: bool) -> None:
    if path is None:
        return
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise ArgumentError(f"{flag} {path}: is a file, not a folder")
    if must_exist and not p.is_dir():
        raise ArgumentError(f"{flag} {path}: no such folder")


def check_night_arguments(params: NightParameters, dates: tuple[str | None, str | None] = (None, None),
                          need_night_folder: bool = True, now: dt.datetime | None = None) -> list[str]:
    """Check a night's (or a backfill's) arguments as far as that can be done without Prefect or writing.

    Args:
        params: the night parameters from the command line.
        dates: ``(--date, --end)``; ``--date`` ``None`` means last night on the farm.
        need_night_folder: one night (not a backfill, not a deployment): its capture folder must exist.
        now: the time (tests).

    Returns:
        The checked dates as ``YYYY-MM-DD`` (one for a night, two for a backfill, none for a deployment).

    Raises:
        ArgumentError: the first argument that cannot work, as one line naming its flag.
    """
    timezone = farm_timezone(params)  # the farm config first: the dates are checked in its timezone
    start, end = dates
    checked = []
    if start is not None:
        checked.append(check_date(start, "--date", timezone, now).isoformat())
    elif need_night_folder:
        checked.append(default_night(timezone, now))
    if end is not None:
        if start is None:
            raise ArgumentError("--end needs --date (a backfill runs from --date to --end)")
        checked.append(check_date(end, "--end", timezone, now).isoformat())
        if checked[1] < checked[0]:
            raise ArgumentError(f"--end {end} is before --date {start}")
    check_model(params.model)
    _check_folder(params.captures, "--captures", must_exist=True)
    if need_night_folder and end is None and checked:
        night = Path(params.captures) / checked[0]
        if not night.is_dir():
            raise ArgumentError(f"--captures {params.captures}: no capture folder for the night {checked[0]} "
                                f"({night} does not exist)")
    _check_folder(params.store, "--store", must_exist=False)
    _check_folder(params.reports_dir, "--reports-dir", must_exist=False)
    for row in params.rows or []:
        try:
            validate_name(row, "row")
        except ValueError as exc:
            raise ArgumentError(f"--rows: {exc}") from None
    _check_tracker_name(params.tracker_name)
    try:
        pipeline.resolve_tracker_settings(params.model, params.farm_config, params.tracker, params.tracker_settings,
                                          require_tuned=True)
    except (ConfigError, ValueError) as exc:
        raise ArgumentError(str(exc)) from None
    return checked
