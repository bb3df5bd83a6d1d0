"""Pure computations behind the pages: row summaries, changes, ripening, forecast and picking work.

Everything here is a function of a :class:`~pepperq.report.model.NightReportData`; no I/O.
"""

from __future__ import annotations

import datetime as dt
import math
from collections import defaultdict
from dataclasses import dataclass

from pepperq.config import PEPPER_DAYS_TO_READY, LabourConfig
from pepperq.report.model import STATUS_FAILED, STATUS_MISSING, STATUS_OK, NightReportData, natural_key
from pepperq.types import QualityClasses

__all__ = [
    "FarmTotals",
    "RipeningEstimate",
    "RowPlan",
    "RowSummary",
    "TrendPoint",
    "count_band",
    "estimate_ripening",
    "farm_totals",
    "forecast_ready",
    "harvest_ready_index",
    "plan_rows",
    "row_summaries",
    "row_trend",
]


def harvest_ready_index(qualities: QualityClasses, labour: LabourConfig) -> int:
    """Index of the harvest-ready class: ``labour.harvest_ready_quality`` or the last (ripest) class.

    Raises:
        ValueError: the configured class is not one of the crop's classes.
    """
    if not labour.harvest_ready_quality:
        return len(qualities) - 1
    try:
        return qualities.index(labour.harvest_ready_quality)
    except KeyError:
        raise ValueError(
            f"labour.harvest_ready_quality = {labour.harvest_ready_quality!r} is not one of the crop's "
            f"quality classes {list(qualities.names)}"
        ) from None


def count_band(count: float, error_pct: float | None) -> tuple[float, float] | None:
    """The range ``count * (1 -/+ error_pct / 100)`` (low clipped at 0), or ``None`` if not measured."""
    if error_pct is None:
        return None
    half = count * error_pct / 100.0
    return max(0.0, count - half), count + half


def _add(a: tuple[int, ...], b: tuple[int, ...]) -> tuple[int, ...]:
    return tuple(x + y for x, y in zip(a, b))


@dataclass(frozen=True)
class RowSummary:
    """One row tonight.

    Attributes:
        row: row name.
        counts: fruit per quality over the sub-regions counted tonight.
        total: sum of ``counts``.
        counted_length_m: length of row covered by counted sub-regions, metres (``None``: unknown).
        fruit_per_m: ``total / counted_length_m`` (``None`` when the length is unknown or 0).
        sub_regions: all sub-region names tonight (natural order).
        ok / failed / missing: sub-region names by status.
        frames_processed: over the row's counted sub-regions; frames_skipped: unreadable or absent frames.
        previous_date: the most recent earlier night with counts for this row (``None``: first night).
        change: tonight minus ``previous_date`` per quality, over sub-regions counted on both nights.
        change_sub_regions: how many sub-regions the change compares.
        true_counts: ground truth per quality when every counted sub-region has it, else ``None``.
    """

    row: str
    counts: tuple[int, ...]
    total: int
    counted_length_m: float | None
    fruit_per_m: float | None
    sub_regions: tuple[str, ...]
    ok: tuple[str, ...]
    failed: tuple[str, ...]
    missing: tuple[str, ...]
    frames_processed: int
    frames_skipped: int
    previous_date: dt.date | None
    change: tuple[int, ...] | None
    change_sub_regions: int
    true_counts: tuple[int, ...] | None

    @property
    def complete(self) -> bool:
        """True when every sub-region was counted."""
        return not self.failed and not self.missing


def row_summaries(data: NightReportData) -> tuple[RowSummary, ...]:
    """Summarise each row tonight, rows in natural order."""
    k = len(data.qualities)
    by_row = defaultdict(list)
    for s in data.sub_regions:
        by_row[s.row].append(s)
    history = defaultdict(dict)  # (row) -> {date: {sub_region: counts}}
    for h in data.history:
        if h.date < data.date:
            history[h.row].setdefault(h.date, {})[h.sub_region] = h.counts
    out = []
    for row in data.rows:
        subs = sorted(by_row[row], key=lambda s: natural_key(s.sub_region))
        ok = [s for s in subs if s.status == STATUS_OK]
        counts = (0,) * k
        for s in ok:
            counts = _add(counts, s.counts)
        lengths = [s.length_m for s in ok]
        if ok and all(length is not None for length in lengths):
            counted_length = float(sum(lengths))
        elif ok and len(ok) == len(subs) and data.row_length_m > 0:
            counted_length = float(data.row_length_m)
        else:
            counted_length = None if ok else 0.0
        per_m = sum(counts) / counted_length if counted_length else None
        prev_date, change, n_common = None, None, 0
        if history[row]:
            prev_date = max(history[row])
            prev = history[row][prev_date]
            common = [s for s in ok if s.sub_region in prev]
            n_common = len(common)
            if common:
                now_c, prev_c = (0,) * k, (0,) * k
                for s in common:
                    now_c = _add(now_c, s.counts)
                    prev_c = _add(prev_c, prev[s.sub_region])
                change = tuple(a - b for a, b in zip(now_c, prev_c))
        truth = None
        if ok and all(s.true_counts is not None for s in ok):
            truth = (0,) * k
            for s in ok:
                truth = _add(truth, s.true_counts)
        out.append(
            RowSummary(
                row=row,
                counts=counts,
                total=sum(counts),
                counted_length_m=counted_length,
                fruit_per_m=per_m,
                sub_regions=tuple(s.sub_region for s in subs),
                ok=tuple(s.sub_region for s in ok),
                failed=tuple(s.sub_region for s in subs if s.status == STATUS_FAILED),
                missing=tuple(s.sub_region for s in subs if s.status == STATUS_MISSING),
                frames_processed=sum(s.frames_processed for s in ok),
                frames_skipped=sum(s.frames_skipped + s.frames_missing for s in subs),
                previous_date=prev_date,
                change=change,
                change_sub_regions=n_common,
                true_counts=truth,
            )
        )
    return tuple(out)


@dataclass(frozen=True)
class FarmTotals:
    """The whole farm tonight (sums of :class:`RowSummary`)."""

    counts: tuple[int, ...]
    total: int
    rows: int
    sub_regions: int
    ok: int
    failed: int
    missing: int
    frames_processed: int
    frames_skipped: int
    change: tuple[int, ...] | None
    true_counts: tuple[int, ...] | None


def farm_totals(rows: tuple[RowSummary, ...], k: int) -> FarmTotals:
    """Sum the row summaries; ``change`` and ``true_counts`` only over rows that have them."""
    counts = (0,) * k
    change = None
    truth = (0,) * k
    for r in rows:
        counts = _add(counts, r.counts)
        if r.change is not None:
            change = _add(change or (0,) * k, r.change)
    with_truth = [r for r in rows if r.ok]
    if with_truth and all(r.true_counts is not None for r in with_truth):
        for r in with_truth:
            truth = _add(truth, r.true_counts)
    else:
        truth = None
    return FarmTotals(
        counts=counts,
        total=sum(counts),
        rows=len(rows),
        sub_regions=sum(len(r.sub_regions) for r in rows),
        ok=sum(len(r.ok) for r in rows),
        failed=sum(len(r.failed) for r in rows),
        missing=sum(len(r.missing) for r in rows),
        frames_processed=sum(r.frames_processed for r in rows),
        frames_skipped=sum(r.frames_skipped for r in rows),
        change=change,
        true_counts=truth,
    )


@dataclass(frozen=True)
class TrendPoint:
    """A row's (or the farm's) counts on one night of the trend window."""

    date: dt.date
    counts: tuple[int, ...]
    sub_regions: int


def row_trend(data: NightReportData, row: str | None = None) -> tuple[TrendPoint, ...]:
    """Counts per night over the history window, oldest first; ``row=None`` sums the farm.

    Tonight's point is taken from the history if present, else from tonight's sub-regions.
    """
    k = len(data.qualities)
    nights: dict[dt.date, list] = defaultdict(list)
    for h in data.history if row is None else data.history_of(row):
        if h.date <= data.date:
            nights[h.date].append(h.counts)
    if data.date not in nights:
        subs = data.sub_regions if row is None else data.sub_regions_in(row)
        tonight = [s.counts for s in subs if s.status == STATUS_OK]
        if tonight:
            nights[data.date] = tonight
    out = []
    for day in sorted(nights):
        c = (0,) * k
        for counts in nights[day]:
            c = _add(c, counts)
        out.append(TrendPoint(day, c, len(nights[day])))
    return tuple(out)


@dataclass(frozen=True)
class RipeningEstimate:
    """Days a fruit spends in each class before moving to the next riper one.

    Attributes:
        configured_days: residence time from the farm config per class, ``None`` for the ready class
            and any class without a configured time (and for classes riper than harvest-ready).
        days: refined residence time (configured blended with what was seen), same alignment.
        observed_fruit: fruit matched between nights that started in each class.
        observed_moved: of those, how many were in a riper class on the later night.
        days_to_ready: configured days from entering each class to harvest-ready (ready class: 0).
        missing: class names with no configured ripening time.
        unknown_keys: ``labour.days_to_ready`` names that are not classes of this crop (likely typos).
    """

    configured_days: tuple[float | None, ...]
    days: tuple[float | None, ...]
    observed_fruit: tuple[int, ...]
    observed_moved: tuple[int, ...]
    days_to_ready: tuple[float | None, ...]
    missing: tuple[str, ...]
    unknown_keys: tuple[str, ...] = ()


def _configured_days_to_ready(qualities: QualityClasses, ready: int, labour: LabourConfig) -> list[float | None]:
    named = labour.days_to_ready
    out: list[float | None] = []
    for i, name in enumerate(qualities.names):
        if i >= ready:
            out.append(0.0)
        else:
            out.append(named.get(name))
    return out


def estimate_ripening(data: NightReportData) -> RipeningEstimate:
    """Residence time per class from the farm config, refined by the transitions seen between nights.

    A fruit in class ``k`` leaves it at rate ``1 / R_k`` per day (``R_k`` = configured days from entering
    ``k`` to ready minus the same for ``k + 1``). Matched fruit give ``moved`` leavers out of ``n`` fruit
    watched for ``days`` each; the refined rate is the Gamma-Poisson posterior mean
    ``(w / R_k + moved) / (w + n * days)``, ``w = labour.ripening_prior_fruit_days``. Fruit matched into a
    *less* ripe class (a grading disagreement) count as not moved.
    """
    q, ready, labour = data.qualities, data.harvest_ready, data.labour
    k = len(q)
    to_ready = _configured_days_to_ready(q, ready, labour)
    n_obs = [0] * k
    moved = [0] * k
    exposure = [0.0] * k
    for t in data.transitions:
        n_obs[t.from_quality] += t.fruit
        exposure[t.from_quality] += t.fruit * t.days
        if t.to_quality > t.from_quality:
            moved[t.from_quality] += t.fruit
    configured: list[float | None] = []
    refined: list[float | None] = []
    for i in range(k):
        if i >= ready or to_ready[i] is None or (i + 1 < k and to_ready[i + 1] is None):
            configured.append(None)
            refined.append(None)
            continue
        res = max(float(to_ready[i]) - float(to_ready[i + 1] if i + 1 <= ready else 0.0), 0.0)
        configured.append(res)
        w = labour.ripening_prior_fruit_days
        prior_rate = 1.0 / res if res > 0 else math.inf
        if math.isinf(prior_rate) or (w == 0 and exposure[i] == 0):
            refined.append(res)
            continue
        rate = (w * prior_rate + moved[i]) / (w + exposure[i])
        refined.append(1.0 / rate if rate > 0 else math.inf)
    missing = tuple(q.names[i] for i in range(ready) if to_ready[i] is None)
    return RipeningEstimate(
        configured_days=tuple(configured),
        days=tuple(refined),
        observed_fruit=tuple(n_obs),
        observed_moved=tuple(moved),
        days_to_ready=tuple(to_ready),
        missing=missing,
        # The default (a pepper's green / mixed) is no typo of a crop with other classes.
        unknown_keys=() if labour.days_to_ready == PEPPER_DAYS_TO_READY else tuple(
            sorted(set(labour.days_to_ready) - set(q.names))),
    )


def _prob_ready_by(day: float, k: int, ready: int, residence: tuple[float | None, ...]) -> float | None:
    """P(a fruit now in class ``k`` is ready within ``day`` days).

    A fruit seen in class ``k`` has spent a uniform share of its residence ``R_k`` there, then spends
    ``R_j`` in each riper class before the ready class: time to ready ~ U(0, R_k) + sum_{j>k} R_j.
    """
    if k >= ready:
        return 1.0
    rs = residence[k:ready]
    if any(r is None for r in rs):
        return None
    rest = sum(rs[1:])
    r_k = rs[0]
    if math.isinf(r_k) or math.isinf(rest):
        return 0.0
    if r_k <= 0:
        return 1.0 if day >= rest else 0.0
    return min(max((day - rest) / r_k, 0.0), 1.0)


def forecast_ready(
    counts: tuple[int, ...], ready: int, residence: tuple[float | None, ...], days: int
) -> tuple[float, ...] | None:
    """Expected harvest-ready fruit on each of the next ``days`` days if nothing is picked.

    Args:
        counts: fruit per quality now.
        ready: harvest-ready class index; classes riper than it count as ready.
        residence: days spent in each class (:attr:`RipeningEstimate.days`).
        days: forecast horizon, days.

    Returns:
        ``days`` values (day 1 .. ``days``), or ``None`` when a class with fruit has no ripening time.
    """
    out = []
    for d in range(1, days + 1):
        total = 0.0
        for k, c in enumerate(counts):
            if c == 0:
                continue
            p = _prob_ready_by(float(d), k, ready, residence)
            if p is None:
                return None
            total += c * p
        out.append(total)
    return tuple(out)


@dataclass(frozen=True)
class RowPlan:
    """Picking plan for one row.

    Attributes:
        row: row name.
        ready_now: harvest-ready fruit counted tonight.
        ready_band: (low, high) from the model's measured count error, ``None`` if not measured.
        yield_kg: ``ready_now * mean_fruit_mass_kg``.
        worker_hours: ``ready_now / picking_rate_fruit_per_worker_hour``.
        workers: workers needed to pick the row within one shift (``ceil(worker_hours / shift_hours)``).
        forecast: expected ready fruit on days 1..N if nothing is picked (``None``: not computable).
        order: suggested picking order, 1 = first.
        complete: every sub-region of the row was counted tonight.
    """

    row: str
    ready_now: int
    ready_band: tuple[float, float] | None
    yield_kg: float
    worker_hours: float
    workers: int
    forecast: tuple[float, ...] | None
    order: int
    complete: bool


def plan_rows(
    rows: tuple[RowSummary, ...], data: NightReportData, ripening: RipeningEstimate, error_pct: float | None
) -> tuple[RowPlan, ...]:
    """Picking work per row, most harvest-ready fruit first (ties: row name); ``order`` follows that."""
    labour, ready = data.labour, data.harvest_ready
    plans = []
    for r in rows:
        n = sum(r.counts[ready:])
        hours = n / labour.picking_rate_fruit_per_worker_hour
        plans.append(
            dict(
                row=r.row,
                ready_now=n,
                ready_band=count_band(n, error_pct),
                yield_kg=n * labour.mean_fruit_mass_kg,
                worker_hours=hours,
                workers=math.ceil(hours / labour.shift_hours - 1e-9) if n else 0,
                forecast=forecast_ready(r.counts, ready, ripening.days, labour.forecast_days),
                complete=r.complete,
            )
        )
    plans.sort(key=lambda p: (-p["ready_now"], natural_key(p["row"])))
    return tuple(RowPlan(order=i + 1, **p) for i, p in enumerate(plans))
