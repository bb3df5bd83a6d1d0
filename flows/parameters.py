"""The parameters of a night: one type shared by ``nightly``, ``backfill``, the deployment and both CLIs.

:class:`NightParameters` holds everything about *how* a night is processed (where the captures and
the store are, which model and tracker, how parallel); the flows add only *which* night(s):
``nightly(date=..., params=...)``, ``backfill(start=..., end=..., params=...)``. The deployment
stores it as its ``params`` parameter, and :func:`add_arguments` / :func:`from_arguments` build the
command-line flags from its fields, so a new parameter is one field here and reaches every entry point.

:class:`SubRegionJob` is what one sub-region task gets: the night's resolved values and its sub-region.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import types
import typing
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from pepperq.detect.backends import BACKENDS

__all__ = ["NightParameters", "SubRegionJob", "add_arguments", "from_arguments", "validation_message",
           "DEFAULT_TRACKER_NAME"]

#: The tracker ``pipeline.run_sub_region`` runs when none is named (the paper's tracking-via-detection).
DEFAULT_TRACKER_NAME = "paper"


class NightParameters(BaseModel):
    """How a night is processed (every flow parameter but the date); validated, frozen.

    Prefect validates a deployment's stored ``params`` mapping into this type at each run; an unknown
    key is refused (``extra="forbid"``), so a misspelt parameter fails the run instead of being ignored.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    captures: str = Field("captures", description="capture root (<captures>/<date>/<row>/<sub_region>/manifest.json)")
    store: str = Field("store", description="track store folder (shared by all workers)")
    model: str | None = Field(None, description="'oracle', a .safetensors file, or omitted for the shipped model")
    detector_backend: Literal[BACKENDS] = Field(
        "torch", description="what runs the model's backbone: torch, or onnxruntime (1.4x faster on one core for "
                             "the shipped model; exported once per model file and checked against torch)")
    rows: list[str] | None = Field(None, description="only these rows (default: all); their slices are replaced")
    farm_config: str | None = Field(
        None, description="farm TOML file ([tracker], [capture], timezone, [labour]); without a [tracker] table "
                          "the tracker runs the settings tuned for the model")
    tracker: dict[str, Any] | None = Field(
        None, description="TrackerConfig values as JSON, e.g. '{\"min_score\": 0.6}'; overrides the farm config's")
    tracker_settings: Literal["auto", "paper"] = Field(
        "auto", description="auto: the farm config's [tracker] table, else the settings tuned for the model; "
                            "paper: the paper's defaults")
    tracker_name: str = Field(DEFAULT_TRACKER_NAME, description="which tracker counts (e.g. bytetrack for a "
                                                                "comparison night)")
    reports_dir: str | None = Field(None, description="reports root; a night's reports go to <reports_dir>/<date>/ "
                                                      "(default: <store>/reports)")
    lock_wait_s: float = Field(0.0, ge=0, description="wait this long for another run of the same night "
                                                      "(default: refuse at once)")
    batch_size: int = Field(8, ge=1, description="frames per detector call")
    max_parallel: int = Field(2, ge=1, description="sub-regions at once on the local thread pool")
    dask_address: str | None = Field(None, description="Dask scheduler address, e.g. tcp://10.0.0.5:8786: the "
                                                       "sub-region tasks run on its workers")
    dask_workers: int | None = Field(None, ge=1, description="start a local Dask cluster of N single-threaded "
                                                             "worker processes")

    def absolute(self) -> NightParameters:
        """The same parameters with the paths absolute (what workers on other machines must get)."""
        paths = {k: str(Path(v).absolute()) for k in ("captures", "store", "farm_config", "reports_dir")
                 if (v := getattr(self, k)) is not None}
        return self.model_copy(update=paths)


@dataclasses.dataclass(frozen=True)
class SubRegionJob:
    """One sub-region task's input: plain values only (it is pickled to a Dask worker)."""

    captures: str
    date: str
    row: str
    sub_region: str
    store: str
    model: str | None
    detector_backend: str
    tracker: dict[str, Any]
    tracker_source: str
    tracker_name: str
    batch_size: int
    night_run_id: str
    capture: dict[str, Any]
    #: sub-regions run at once on the local thread pool (a Dask worker uses its own thread count).
    max_parallel: int


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _argument(field: Any) -> dict[str, Any]:
    """argparse keywords for one :class:`NightParameters` field, from its type and description."""
    kw: dict[str, Any] = {"default": None, "help": field.description}
    base = field.annotation
    if typing.get_origin(base) in (typing.Union, types.UnionType):  # X | None
        (base,) = [a for a in typing.get_args(base) if a is not type(None)]
    origin = typing.get_origin(base)
    if origin is Literal:
        kw["choices"] = typing.get_args(base)
    elif origin is list:
        kw["nargs"] = "*"
    elif origin is dict:
        kw["type"] = json.loads
    elif base in (int, float):
        kw["type"] = base
    if field.default is not None and "(default" not in field.description:
        kw["help"] = f"{field.description} (default: {field.default})"
    return kw


def add_arguments(parser: argparse.ArgumentParser, required: tuple[str, ...] = ()) -> None:
    """Add one flag per :class:`NightParameters` field (``--max-parallel`` for ``max_parallel``...).

    Args:
        parser: the command's parser.
        required: fields that must be given on this command line (the deployment's captures and store).
    """
    group = parser.add_argument_group("night parameters")
    for name, field in NightParameters.model_fields.items():
        group.add_argument(_flag(name), dest=name, required=name in required, **_argument(field))


def from_arguments(args: argparse.Namespace) -> NightParameters:
    """The :class:`NightParameters` of parsed flags (flags not given keep the field's default)."""
    given = {k: getattr(args, k) for k in NightParameters.model_fields if getattr(args, k, None) is not None}
    return NightParameters(**given)


def validation_message(exc: Exception) -> str:
    """A pydantic ``ValidationError`` of :class:`NightParameters` as one line naming the flags, e.g.
    ``--batch-size: Input should be greater than or equal to 1 (got 0)``."""
    errors = getattr(exc, "errors", None)
    if errors is None:
        return str(exc)
    return "; ".join(f"{_flag(str(e['loc'][0])) if e.get('loc') else 'parameters'}: {e['msg']} (got {e.get('input')!r})"
                     for e in errors())
