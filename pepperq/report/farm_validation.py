"""The report's count error from this farm's own hand counts, when it has enough of them (issue 17).

For each model behind tonight's counts, the hand-counted sub-regions (any night of the store) whose estimate
was made by that model *and* one of the tracker settings tonight ran with (the same model version and
:func:`pepperq.config.settings_hash_of_record` of the run's ``tracker_params``) are compared with their hand
counts (:func:`pepperq.store.validation.summarise_validation`). With at least
:data:`~pepperq.store.validation.MIN_VALIDATED_SUB_REGIONS` of them the report's band is their mean
absolute error; otherwise the model card's figure, measured on simulated farms, labelled as simulated.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
from collections import defaultdict
from typing import Any

from pepperq.config import settings_hash_of_record
from pepperq.report.model import ModelInfo
from pepperq.store.validation import MIN_VALIDATED_SUB_REGIONS, ValidationSummary, summarise_validation

__all__ = ["FarmValidation", "farm_validation", "with_farm_validation"]


@dataclasses.dataclass(frozen=True)
class FarmValidation:
    """One model's validation on this farm, for the model versions and tracker settings that ran tonight."""

    model_name: str
    settings: tuple[str, ...]  # tonight's tracker settings hashes
    summary: ValidationSummary | None  # None: no hand-counted sub-region with an estimate by them


_TONIGHT = ("SELECT DISTINCT model_name, model_version, tracker_params FROM runs "
            "WHERE date = ?::DATE AND status = 'ok'")
# One line per hand-counted sub-region and night with an estimate: the totals and who estimated them.
_VALIDATED = ("SELECT date, row, sub_region, model_name, model_version, tracker_params, "
              "sum(hand_count)::BIGINT AS hand, sum(estimated)::BIGINT AS estimated "
              "FROM count_validation GROUP BY ALL HAVING count(estimated) = count(*)")

_ANY_HAND_COUNT = "SELECT 1 FROM hand_counts LIMIT 1"
_VIEWS = "SELECT view_name FROM duckdb_views() WHERE list_contains(['hand_counts', 'count_validation'], view_name)"


def _rows(con, sql: str, params: list[Any] | None = None) -> list[dict[str, Any]]:
    cur = con.execute(sql, params or [])
    cols = [d[0] for d in cur.description]
    return [dict(zip(cols, r)) for r in cur.fetchall()]


def farm_validation(con, date: dt.date) -> dict[str, FarmValidation]:
    """Model name -> its validation on the farm's hand counts, for tonight's versions and tracker settings.

    ``con``: a DuckDB connection with the store's views (a store without the ``count_validation`` view, made
    before hand counts existed, gives no validation).
    """
    tonight: dict[str, set[tuple[str, str]]] = defaultdict(set)
    for r in _rows(con, _TONIGHT, [date]):
        tonight[r["model_name"] or ""].add((r["model_version"] or "", settings_hash_of_record(r["tracker_params"])))
    if not tonight:
        return {}
    # A store refreshed before sql/03_hand_counts.sql existed has neither view; most stores have no hand counts
    # yet: in both cases the join over the season's estimates is not run.
    has_views = len(con.execute(_VIEWS).fetchall()) == 2
    validated = _rows(con, _VALIDATED) if has_views and con.execute(_ANY_HAND_COUNT).fetchone() else []
    pairs: dict[str, list[tuple[int, int]]] = defaultdict(list)
    for r in validated:
        name = r["model_name"] or ""
        if (r["model_version"] or "", settings_hash_of_record(r["tracker_params"])) in tonight.get(name, ()):
            pairs[name].append((int(r["estimated"]), int(r["hand"])))
    return {name: FarmValidation(name, tuple(sorted({s for _, s in keys})), summarise_validation(pairs[name]))
            for name, keys in tonight.items()}


def with_farm_validation(info: ModelInfo, validation: FarmValidation | None,
                         min_sub_regions: int = MIN_VALIDATED_SUB_REGIONS) -> ModelInfo:
    """``info`` (the model card's figure) replaced by the farm's when enough sub-regions were hand-counted.

    The card's figure, if any, is labelled ``basis="simulated"`` (model cards are measured on simulated farms);
    the farm's is ``basis="farm"`` with its n and interval. Either way the number of hand-counted sub-regions
    compared so far and tonight's tracker settings hashes are kept for the report's sentence.
    """
    s = validation.summary if validation is not None else None
    settings = validation.settings if validation is not None else ()
    n = s.n if s is not None else 0
    if s is not None and n >= min_sub_regions:
        return dataclasses.replace(
            info, count_error_pct=s.mean_abs_error_pct, basis="farm", validated_sub_regions=n,
            interval_pct=s.abs_interval_pct, mean_error_pct=s.mean_error_pct, settings=settings,
            source=f"this farm's hand counts: {n} sub-regions, model {info.name} {info.version}, tracker settings "
                   f"{', '.join(settings)}")
    return dataclasses.replace(info, basis="simulated" if info.count_error_pct is not None else "",
                               validated_sub_regions=n, settings=settings)
