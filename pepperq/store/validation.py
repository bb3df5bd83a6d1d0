"""The farm's own validation: hand counts against the estimates, summarised per model and tracker settings.

Two things the report and the counting commands share:

- :func:`tracker_settings_id`: a short hash of the tracker settings a run recorded (``runs.tracker_params``),
  so a measured error is tied to the settings that produced it, not only to the model's name and version
  (:func:`pepperq.config.settings_hash_of_record`, the one hash pepperq uses for tracker settings).
- :func:`summarise_validation`: per-sub-region relative errors of the total count, their mean absolute
  value (the report's band, defined as the model card's ``count_error_pct``), a bootstrap interval of that
  mean, and the mean signed error (bias) with a t-interval.

:data:`MIN_VALIDATED_SUB_REGIONS` is how many hand-counted sub-regions the farm's figure needs before the
report uses it instead of the model card's simulated one. Why 10: the per-sub-region error spreads widely
(on the simulated validation farms its standard deviation is about as large as its mean, ~8 %), so the
95 % interval of the mean is about +-t(n-1) * sd / sqrt(n): at n = 10, +-0.72 sd (~6 points), at n = 5,
+-1.24 sd (~10 points, wider than the band itself), while each further 10 sub-regions narrow it far less.
Ten sub-regions is also about an hour of a scout's time (one sub-region of ~12 m holds 10-30 fruit).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Iterable, Mapping

import numpy as np

from pepperq.config import settings_hash_of_record

__all__ = ["MIN_VALIDATED_SUB_REGIONS", "ValidationSummary", "summarise_validation", "tracker_settings_id"]

MIN_VALIDATED_SUB_REGIONS = 10
#: Bootstrap resamples of the interval (seeded: the same rows give the same interval in every report).
BOOTSTRAP_RESAMPLES = 4000


def tracker_settings_id(tracker_params: str | Mapping[str, Any] | None) -> str:
    """The id of the tracker settings a run recorded: :func:`pepperq.config.settings_hash_of_record`."""
    return settings_hash_of_record(tracker_params)


@dataclass(frozen=True)
class ValidationSummary:
    """Hand counts against the estimates over ``n`` sub-regions (each a sub-region of one night).

    Attributes:
        n: sub-regions compared (hand total > 0 and an estimate).
        mean_abs_error_pct: mean of |estimated - hand| / hand over them, percent (the band's half-width).
        abs_interval_pct: 95 % bootstrap percentile interval of that mean, percent.
        mean_error_pct: mean signed error (bias; > 0: the estimates count too many), percent.
        mean_interval_pct: 95 % t-interval of the mean signed error, percent (``None`` when n < 2).
        total_error_pct: (sum estimated - sum hand) / sum hand over the n sub-regions, percent.
        hand_total, estimated_total: the fruit counted by hand and estimated over them.
    """

    n: int
    mean_abs_error_pct: float
    abs_interval_pct: tuple[float, float]
    mean_error_pct: float
    mean_interval_pct: tuple[float, float] | None
    total_error_pct: float
    hand_total: int
    estimated_total: int

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def summarise_validation(pairs: Iterable[tuple[int, int]], seed: int = 0) -> ValidationSummary | None:
    """Summarise (estimated total, hand total) pairs, one per hand-counted sub-region and night.

    Pairs with a hand total of 0 carry no relative error and are left out. Returns ``None`` when none is left.
    """
    kept = [(int(e), int(h)) for e, h in pairs if h is not None and e is not None and int(h) > 0]
    if not kept:
        return None
    est = np.array([e for e, _ in kept], float)
    hand = np.array([h for _, h in kept], float)
    rel = 100.0 * (est - hand) / hand
    n = len(rel)
    rng = np.random.default_rng(seed)
    means = np.abs(rel)[rng.integers(0, n, size=(BOOTSTRAP_RESAMPLES, n))].mean(axis=1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    interval = None
    if n >= 2:
        from scipy import stats

        half = float(stats.t.ppf(0.975, n - 1) * rel.std(ddof=1) / math.sqrt(n))
        interval = (float(rel.mean() - half), float(rel.mean() + half))
    return ValidationSummary(
        n=n, mean_abs_error_pct=float(np.abs(rel).mean()), abs_interval_pct=(float(lo), float(hi)),
        mean_error_pct=float(rel.mean()), mean_interval_pct=interval,
        total_error_pct=float(100.0 * (est.sum() - hand.sum()) / hand.sum()),
        hand_total=int(hand.sum()), estimated_total=int(est.sum()))
