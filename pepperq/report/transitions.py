"""Quality changes between consecutive nights of a row: ``sql/report_transitions.sql``, computed in numpy.

The SQL macro is the definition (and what a user runs); this gives the same rows from the fruit
``sql/report_transition_fruit.sql`` returns, several times faster on a season-sized window (~0.5 M fruit
over 28 nights: a hash join and two window sorts in DuckDB, two searchsorted and two lexsorts here).
``tests/report/test_transitions.py`` checks both give the same rows, ties and NaN included.

Matching, as in the SQL: a fruit of a row's night and one of its previous night are candidates when at
most ``tolerance_m`` apart along the row and at most one fruit height (the larger of the two, at least
1 px) apart vertically; cost = distance / tolerance + vertical distance / height. A pair is the same fruit
when each is the other's cheapest candidate (ties to the lower sub-region, then track id). DuckDB's float
rules are kept: ``cy_px`` and heights are FLOAT, a NaN is larger than every number (so ``x <= NaN``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

__all__ = ["match_transitions"]

#: Added to each night's positions so one sorted array holds every night (usable positions are within
#: 1e6 m of 0, see ``sql/report_transition_fruit.sql``): a night's fruit never reach the next night's.
_NIGHT_SPAN_M = 4e6


def _le(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """DuckDB's ``x <= y`` on floats (NaN is the largest value and equals itself)."""
    return np.where(np.isnan(y), True, np.where(np.isnan(x), False, x <= y))


def _codes(column: pa.ChunkedArray) -> tuple[np.ndarray, list]:
    """Integer codes of a string column whose order is the names' (NULL last, as DuckDB's ORDER BY), and the names."""
    encoded = pc.dictionary_encode(column, null_encoding="encode").combine_chunks()
    names = encoded.dictionary.to_pylist()
    rank = sorted(range(len(names)), key=lambda i: (names[i] is None, names[i] or ""))
    recode = np.empty(len(names), dtype=np.int64)
    recode[rank] = np.arange(len(names))
    return recode[encoded.indices.to_numpy(zero_copy_only=False)], [names[i] for i in rank]


def _floats(table: pa.Table, name: str, dtype: type, null: float | None) -> np.ndarray:
    column = table.column(name).cast(pa.float32() if dtype is np.float32 else pa.float64())
    return (column if null is None else pc.fill_null(column, null)).to_numpy().astype(dtype, copy=False)


def match_transitions(fruit: pa.Table, tolerance_m: float, per_night: bool = True) -> list[dict[str, Any]]:
    """The rows of ``report_transitions`` from the rows of ``report_transition_fruit`` (in any order).

    Args:
        per_night: ``False`` sums the nights of a row whose gap (``days``) is the same: one row per row x
            days x quality change, all the report's ripening estimate needs (~30 times fewer on a 28-night window).

    Returns:
        ``{row, prev_date, date, from_quality, to_quality, fruit}`` per row x night x quality change,
        ordered by row, date, from_quality, to_quality; without ``per_night``, ``{row, days, from_quality,
        to_quality, fruit}`` ordered by row, days, from_quality, to_quality.
    """
    if fruit.num_rows == 0:
        return []
    # Fruit in tie-break order, (row, date, sub_region, track_id): s orders the first three. The scan gives
    # runs of one sub-region's fruit, which a stable (merge) sort of one integer key takes as they are.
    slice_no = fruit.column("s").to_numpy().astype(np.int64)
    track_id = pc.fill_null(fruit.column("track_id"), np.iinfo(np.int64).max).to_numpy()  # NULLS LAST, as DuckDB
    if track_id.min() >= 0 and track_id.max() < 2**31 and slice_no.max() < 2**31:
        order = np.argsort((slice_no << 32) | track_id, kind="stable")
    else:
        order = np.lexsort((track_id, slice_no))
    pos = _floats(fruit, "position_m", np.float64, None)[order]
    # A NULL centre never matches (DuckDB: NULL <= x is not true); greatest() skips a NULL height.
    cy_known = fruit.column("cy_px").is_valid().to_numpy(zero_copy_only=False)[order]
    cy = _floats(fruit, "cy_px", np.float32, 0.0)[order]
    height = _floats(fruit, "mean_height_px", np.float32, -np.inf)[order]
    quality, quality_names = _codes(fruit.column("quality_name"))
    row, row_names = _codes(fruit.column("row"))
    quality, row = quality[order], row[order]
    date = fruit.column("date").cast(pa.int32()).to_numpy()[order]
    # Nights with fruit, numbered k in (row, date) order; night k's previous night is k - 1 if of the same row.
    new_night = np.concatenate(([True], (row[1:] != row[:-1]) | (date[1:] != date[:-1])))
    starts = np.flatnonzero(new_night)
    k = np.cumsum(new_night) - 1
    night_has_prev = np.concatenate(([False], row[starts[1:]] == row[starts[:-1]]))
    has_prev = night_has_prev[k]

    # Every fruit in one array sorted by (night, position); a fruit of night k looks in night k - 1.
    key = pos + k * _NIGHT_SPAN_M
    by_key = np.argsort(key, kind="stable")
    sorted_key = key[by_key]
    margin = 16 * float(np.spacing(np.abs(sorted_key).max())) + 1e-9  # the exact test below decides
    b = by_key[has_prev[by_key]]  # queries in key order: searchsorted walks the array once
    centre = pos[b] + (k[b] - 1) * _NIGHT_SPAN_M
    lo = np.searchsorted(sorted_key, centre - tolerance_m - margin, side="left")
    hi = np.searchsorted(sorted_key, centre + tolerance_m + margin, side="right")
    per_b = hi - lo
    total = int(per_b.sum())
    if total == 0:
        return []
    pair_b = np.repeat(b, per_b)
    offsets = np.repeat(lo - np.concatenate(([0], np.cumsum(per_b)[:-1])), per_b)
    pair_a = by_key[offsets + np.arange(total)]

    keep = (k[pair_a] == k[pair_b] - 1) & cy_known[pair_a] & cy_known[pair_b]
    keep &= np.abs(pos[pair_a] - pos[pair_b]) <= tolerance_m
    dy = np.abs(cy[pair_a] - cy[pair_b])
    limit = np.maximum(np.maximum(height[pair_a], height[pair_b]), np.float32(1))
    keep &= _le(dy, limit)
    pair_a, pair_b, dy, limit = pair_a[keep], pair_b[keep], dy[keep], limit[keep]
    if not len(pair_a):
        return []
    cost = np.abs(pos[pair_a] - pos[pair_b]) / tolerance_m + (dy / limit).astype(np.float64)

    # Mutual cheapest: first of each a's candidates by (cost, b), first of each b's by (cost, a).
    chosen = _cheapest(pair_a, pair_b, cost, len(pos)) & _cheapest(pair_b, pair_a, cost, len(pos))
    a, bb = pair_a[chosen], pair_b[chosen]

    nq = max(len(quality_names), 1)
    night_days = date[starts].astype(np.int64)
    if per_night:
        group = k[bb]
    else:  # (row, days since the previous night)
        days = night_days[k[bb]] - night_days[k[bb] - 1]
        group = row[bb] * (int(days.max()) + 1) + days
    groups, fruit_n = np.unique((group * nq + quality[a]) * nq + quality[bb], return_counts=True)
    group, from_q, to_q = groups // (nq * nq), (groups // nq) % nq, groups % nq
    from_names = [quality_names[f] for f in from_q.tolist()]
    to_names = [quality_names[t] for t in to_q.tolist()]
    if not per_night:
        span = int(days.max()) + 1
        return [{"row": row_names[g // span], "days": g % span, "from_quality": f, "to_quality": t, "fruit": c}
                for g, f, t, c in zip(group.tolist(), from_names, to_names, fruit_n.tolist())]
    night_dates = pa.array(date[starts], pa.int32()).cast(pa.date32()).to_pylist()
    night_rows = [row_names[r] for r in row[starts].tolist()]
    out = [{"row": night_rows[i], "prev_date": night_dates[i - 1], "date": night_dates[i],  # i - 1: the same row
            "from_quality": f, "to_quality": t, "fruit": c}
           for i, f, t, c in zip(group.tolist(), from_names, to_names, fruit_n.tolist())]
    return out  # in (k, from, to) order, that is ORDER BY row, date, from_quality, to_quality


def _cheapest(group: np.ndarray, other: np.ndarray, cost: np.ndarray, n: int) -> np.ndarray:
    """Per candidate pair: is it its ``group`` fruit's cheapest (by cost, then ``other``, as ORDER BY cost, other)?

    Fruit with one candidate (most of them) need no sort.
    """
    size = np.bincount(group, minlength=n)
    best = size[group] == 1
    many = np.flatnonzero(~best)
    if len(many):
        order = many[np.lexsort((other[many], cost[many], group[many]))]
        g = group[order]
        best[order[np.concatenate(([True], g[1:] != g[:-1]))]] = True
    return best
