"""The report's data model: what one night's reports show, as frozen dataclasses.

The model is filled from the track store by :mod:`pepperq.report.queries` (SQL in ``sql/report_*.sql``)
and rendered by pure functions in :mod:`pepperq.report.render`; tests may build it directly.

Counts are always tuples aligned with :attr:`NightReportData.qualities` (the crop's own classes, in
order from least to most ripe); nothing here assumes three classes.
"""

from __future__ import annotations

import datetime as dt
import functools
import re
from collections import defaultdict
from dataclasses import dataclass, field

from pepperq.config import LabourConfig
from pepperq.types import QualityClasses, validate_name

__all__ = [
    "STATUS_FAILED",
    "STATUS_MISSING",
    "STATUS_OK",
    "STATUSES",
    "FruitPosition",
    "HistoryPoint",
    "ModelInfo",
    "NightReportData",
    "RefusedFolder",
    "SubRegionNight",
    "Transition",
    "natural_key",
]

#: A sub-region whose capture was processed and counted (possibly with some skipped frames).
STATUS_OK = "ok"
#: A sub-region whose processing failed: no counts for it tonight.
STATUS_FAILED = "failed"
#: A sub-region expected tonight (seen on earlier nights, or listed by the run) with no capture at all.
STATUS_MISSING = "missing"
STATUSES = (STATUS_OK, STATUS_FAILED, STATUS_MISSING)


def _check_counts(where: str, counts: tuple[int, ...] | None, k: int | None) -> tuple[int, ...] | None:
    if counts is None:
        return None
    out = tuple(int(c) for c in counts)
    if k is not None and len(out) != k:
        raise ValueError(f"{where}: expected {k} counts (one per quality), got {len(out)}")
    if any(c < 0 for c in out):
        raise ValueError(f"{where}: counts must be >= 0, got {out}")
    return out


@dataclass(frozen=True)
class SubRegionNight:
    """One sub-region on the report night.

    Attributes:
        row: row name.
        sub_region: sub-region name.
        status: one of :data:`STATUSES`.
        counts: fruit counted per quality (tracks), ``None`` unless ``status == "ok"``.
        frames_processed: frames the detector and tracker saw.
        frames_skipped: frames that could not be read (corrupt files), not counted.
        frames_missing: frames absent from the capture (gaps in the numbering, a truncated video).
        row_offset_m: where the sub-region starts along the row, metres (``None``: unknown).
        length_m: sub-region length along the row, metres (``None``: unknown).
        message: why a sub-region failed or is missing, in plain words ('' if none).
        true_counts: ground-truth fruit per quality (simulated farms), ``None`` if absent.
        model: detector that produced the counts, as ``name`` (``''`` if unknown).
        processed_at: when the counts were made (aware datetime), ``None`` if unknown.
    """

    row: str
    sub_region: str
    status: str
    counts: tuple[int, ...] | None = None
    frames_processed: int = 0
    frames_skipped: int = 0
    frames_missing: int = 0
    row_offset_m: float | None = None
    length_m: float | None = None
    message: str = ""
    true_counts: tuple[int, ...] | None = None
    model: str = ""
    processed_at: dt.datetime | None = None

    def __post_init__(self) -> None:
        where = f"sub-region {self.row}/{self.sub_region}"
        validate_name(self.row, "row")
        validate_name(self.sub_region, "sub_region")
        if self.status not in STATUSES:
            raise ValueError(f"{where}: status must be one of {STATUSES}, got {self.status!r}")
        if self.status == STATUS_OK and self.counts is None:
            raise ValueError(f"{where}: status 'ok' needs counts")
        if self.status != STATUS_OK and self.counts is not None:
            raise ValueError(f"{where}: status {self.status!r} must not carry counts")
        object.__setattr__(self, "counts", _check_counts(where, self.counts, None))
        object.__setattr__(self, "true_counts", _check_counts(where + " ground truth", self.true_counts, None))
        if min(self.frames_processed, self.frames_skipped, self.frames_missing) < 0:
            raise ValueError(f"{where}: frame numbers must be >= 0")
        if self.length_m is not None and not self.length_m >= 0:
            raise ValueError(f"{where}: length_m must be >= 0, got {self.length_m}")


@dataclass(frozen=True)
class HistoryPoint:
    """Counts of one sub-region on one night (the trend charts and the change since the previous night)."""

    date: dt.date
    row: str
    sub_region: str
    counts: tuple[int, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "counts", _check_counts(f"history {self.date} {self.row}", self.counts, None))


@dataclass(frozen=True)
class FruitPosition:
    """Where one counted fruit (a track) is along its row.

    Attributes:
        row: row name.
        sub_region: sub-region name.
        position_m: distance from the row start, metres.
        quality: quality index into :attr:`NightReportData.qualities`.
        height_frac: height in the picture, 0 = top, 1 = bottom (``None``: unknown).
    """

    row: str
    sub_region: str
    position_m: float
    quality: int
    height_frac: float | None = None


@dataclass(frozen=True)
class Transition:
    """Fruit of one row seen as ``from_quality`` on one night and ``to_quality`` ``days`` later.

    Gathered by matching fruit between consecutive nights by their position along the row; one per row x
    ``days`` x change, summed over the window's pairs of nights that far apart.
    """

    row: str
    from_quality: int
    to_quality: int
    fruit: int
    days: float

    def __post_init__(self) -> None:
        if self.fruit < 0 or not self.days > 0:
            raise ValueError(f"transition {self.row}: fruit must be >= 0 and days > 0, got {self.fruit}, {self.days}")


@dataclass(frozen=True)
class ModelInfo:
    """The detector used tonight and its count error measured on validation data.

    Attributes:
        name: model name as the store records it.
        version: model version ('' if unknown).
        count_error_pct: mean absolute count error in percent of the true count, measured on validation
            data; ``None`` when not measured (the report then says so, never invents a band).
        source: where the number was read (a model-card path, or this farm's hand counts), '' if none.
        basis: ``"farm"`` (this farm's hand counts, for the model version and tracker settings that ran),
            ``"simulated"`` (the model card's figure, measured on simulated farms), ``""`` (not measured).
        validated_sub_regions: hand-counted sub-regions compared for it and tonight's tracker settings.
        interval_pct: with ``basis="farm"``, the 95 % bootstrap interval of the mean error, percent.
        mean_error_pct: with ``basis="farm"``, the mean signed error (> 0: counts too many), percent.
        settings: tonight's tracker settings hashes (:func:`pepperq.config.settings_hash_of_record`).
    """

    name: str
    version: str = ""
    count_error_pct: float | None = None
    source: str = ""
    basis: str = ""
    validated_sub_regions: int = 0
    interval_pct: tuple[float, float] | None = None
    mean_error_pct: float | None = None
    settings: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.count_error_pct is not None and not 0 <= self.count_error_pct < 1000:
            raise ValueError(f"model {self.name}: count_error_pct must be in [0, 1000), got {self.count_error_pct}")


@dataclass(frozen=True)
class RefusedFolder:
    """A capture folder of the night refused at planning: its fruit are in no count.

    Attributes:
        folder: its path inside the night folder, as found (``Row 3``, ``row-01/ряд-01``): data, never a key.
        reason: why it was refused, in plain words.
    """

    folder: str
    reason: str


@dataclass(frozen=True)
class NightReportData:
    """Everything one night's reports show.

    Attributes:
        farm_name: farm name (printed).
        date: the capture night, as the capture folder names it (farm-local date).
        timezone: IANA time zone of the farm, for printed times.
        qualities: the crop's quality classes, least ripe first.
        harvest_ready: index of the harvest-ready class (default: the last, ripest).
        row_length_m: configured row length, metres (used when sub-region lengths are unknown).
        sub_regions: tonight's sub-regions, all statuses.
        history: per-sub-region counts on earlier nights and tonight (the trend window).
        positions: tonight's counted fruit along the rows.
        transitions: quality changes seen between consecutive nights.
        models: detectors used tonight (usually one).
        labour: labour-planning parameters.
        generated_at: when the report was built (aware datetime).
        history_days: length of the trend window, days.
        refused_folders: capture folders refused at planning (not counted).
        tracker_settings: where the tracker settings of tonight's counts came from (usually one).
    """

    farm_name: str
    date: dt.date
    timezone: str
    qualities: QualityClasses
    harvest_ready: int
    row_length_m: float
    sub_regions: tuple[SubRegionNight, ...]
    history: tuple[HistoryPoint, ...] = ()
    positions: tuple[FruitPosition, ...] = ()
    transitions: tuple[Transition, ...] = ()
    models: tuple[ModelInfo, ...] = ()
    labour: LabourConfig = field(default_factory=LabourConfig)
    generated_at: dt.datetime | None = None
    history_days: int = 28
    refused_folders: tuple[RefusedFolder, ...] = ()
    tracker_settings: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        k = len(self.qualities)
        for name in ("sub_regions", "history", "positions", "transitions", "models", "refused_folders",
                     "tracker_settings"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        if not 0 <= self.harvest_ready < k:
            raise ValueError(f"harvest_ready must be a quality index 0..{k - 1}, got {self.harvest_ready}")
        for s in self.sub_regions:
            for what, c in (("counts", s.counts), ("true_counts", s.true_counts)):
                if c is not None and len(c) != k:
                    raise ValueError(
                        f"sub-region {s.row}/{s.sub_region}: {what} has {len(c)} values, expected {k} "
                        f"(qualities {list(self.qualities.names)})"
                    )
        seen = set()
        for s in self.sub_regions:
            key = (s.row, s.sub_region)
            if key in seen:
                raise ValueError(f"sub-region {s.row}/{s.sub_region} appears twice on {self.date}")
            seen.add(key)
        for h in self.history:
            if len(h.counts) != k:
                raise ValueError(f"history {h.date} {h.row}/{h.sub_region}: {len(h.counts)} counts, expected {k}")
        for p in self.positions:
            if not 0 <= p.quality < k:
                raise ValueError(f"position in {p.row}/{p.sub_region}: quality {p.quality} not in 0..{k - 1}")
        for t in self.transitions:
            if not (0 <= t.from_quality < k and 0 <= t.to_quality < k):
                raise ValueError(f"transition in {t.row}: qualities must be in 0..{k - 1}")
        if self.generated_at is not None and self.generated_at.tzinfo is None:
            raise ValueError("generated_at must be timezone-aware")

    def sub_regions_in(self, row: str) -> tuple[SubRegionNight, ...]:
        """Tonight's sub-regions of ``row``, in :attr:`sub_regions` order."""
        return self._by_row[0].get(row, ())

    def history_of(self, row: str) -> tuple[HistoryPoint, ...]:
        """The history points of ``row``'s sub-regions, in :attr:`history` order."""
        return self._by_row[1].get(row, ())

    def positions_in(self, row: str) -> tuple[FruitPosition, ...]:
        """Tonight's counted fruit along ``row``, in :attr:`positions` order."""
        return self._by_row[2].get(row, ())

    @functools.cached_property
    def _by_row(self) -> tuple[dict[str, tuple], dict[str, tuple], dict[str, tuple]]:
        # Grouped once: the pages look up every row, and a farm's night has ~100 rows x ~170 fruit.
        # (cached_property writes the instance __dict__ directly, so it works on a frozen dataclass.)
        def group(items) -> dict[str, tuple]:
            out: dict[str, list] = defaultdict(list)
            for item in items:
                out[item.row].append(item)
            return {row: tuple(v) for row, v in out.items()}

        return group(self.sub_regions), group(self.history), group(self.positions)

    @property
    def rows(self) -> tuple[str, ...]:
        """Row names tonight, sorted naturally (row-2 before row-10)."""
        return tuple(sorted({s.row for s in self.sub_regions}, key=natural_key))

    @property
    def harvest_ready_name(self) -> str:
        return self.qualities.names[self.harvest_ready]


def natural_key(text: str) -> tuple:
    """Sort key that orders embedded numbers numerically: ``row-2 < row-10``."""
    return tuple(int(part) if part.isdigit() else part for part in re.split(r"(\d+)", text))
