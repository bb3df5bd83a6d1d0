"""The report's data model and pure computations: summaries, changes, ripening, forecast and labour."""

import datetime as dt
import math

import pytest

from pepperq.config import ConfigError, LabourConfig
from pepperq.report.model import FruitPosition, HistoryPoint, NightReportData, SubRegionNight, Transition
from pepperq.report.plan import (
    count_band,
    estimate_ripening,
    farm_totals,
    forecast_ready,
    harvest_ready_index,
    plan_rows,
    row_summaries,
    row_trend,
)
from pepperq.types import QualityClasses

D = dt.date(2026, 12, 3)
Q3 = QualityClasses()


def ok(row, sr, counts, **kw):
    return SubRegionNight(row=row, sub_region=sr, status="ok", counts=counts, frames_processed=100, **kw)


def data(subs, history=(), transitions=(), labour=None, qualities=Q3, ready=None, **kw):
    labour = labour or LabourConfig()
    return NightReportData(
        farm_name="f", date=D, timezone="Australia/Brisbane", qualities=qualities,
        harvest_ready=len(qualities) - 1 if ready is None else ready, row_length_m=10.0, sub_regions=tuple(subs),
        history=tuple(history), transitions=tuple(transitions), labour=labour, **kw,
    )


def test_model_refuses_inconsistent_values():
    with pytest.raises(ValueError, match="status 'ok' needs counts"):
        SubRegionNight(row="r1", sub_region="s1", status="ok")
    with pytest.raises(ValueError, match="must not carry counts"):
        SubRegionNight(row="r1", sub_region="s1", status="failed", counts=(1, 2, 3))
    with pytest.raises(ValueError, match="status must be one of"):
        SubRegionNight(row="r1", sub_region="s1", status="weird")
    with pytest.raises(ValueError, match="not allowed"):
        SubRegionNight(row="../x", sub_region="s1", status="missing")
    with pytest.raises(ValueError, match="expected 3"):
        data([ok("r1", "s1", (1, 2))])
    with pytest.raises(ValueError, match="appears twice"):
        data([ok("r1", "s1", (1, 2, 3)), ok("r1", "s1", (1, 2, 3))])


def test_row_summary_sums_ok_sub_regions_and_lists_the_rest():
    subs = [
        ok("row-1", "s1", (1, 2, 3), length_m=5.0, frames_skipped=2),
        SubRegionNight(row="row-1", sub_region="s2", status="failed", message="boom", length_m=5.0, frames_missing=4),
        SubRegionNight(row="row-1", sub_region="s3", status="missing"),
        ok("row-2", "s1", (0, 0, 10), length_m=4.0),
    ]
    rows = row_summaries(data(subs))
    r1, r2 = rows
    assert r1.counts == (1, 2, 3) and r1.total == 6
    assert r1.ok == ("s1",) and r1.failed == ("s2",) and r1.missing == ("s3",) and not r1.complete
    assert r1.counted_length_m == 5.0 and r1.fruit_per_m == pytest.approx(6 / 5)
    assert r1.frames_skipped == 6
    assert r2.complete and r2.fruit_per_m == pytest.approx(2.5)
    assert r1.previous_date is None and r1.change is None
    t = farm_totals(rows, 3)
    assert t.counts == (1, 2, 13) and (t.ok, t.failed, t.missing, t.sub_regions) == (2, 1, 1, 4)


def test_fruit_per_metre_uses_row_length_only_when_the_row_is_complete_and_lengths_unknown():
    complete = row_summaries(data([ok("r", "a", (1, 1, 2)), ok("r", "b", (1, 1, 4))]))[0]
    assert complete.counted_length_m == 10.0 and complete.fruit_per_m == pytest.approx(1.0)
    partial = row_summaries(data([ok("r", "a", (1, 1, 2)), SubRegionNight(row="r", sub_region="b", status="failed")]))[0]
    assert partial.counted_length_m is None and partial.fruit_per_m is None


def test_change_compares_only_sub_regions_counted_on_both_nights():
    prev = D - dt.timedelta(days=2)
    history = [
        HistoryPoint(prev, "r", "a", (5, 5, 5)),
        HistoryPoint(prev, "r", "b", (100, 0, 0)),  # not counted tonight: must not enter the change
        HistoryPoint(D - dt.timedelta(days=5), "r", "a", (9, 9, 9)),
    ]
    subs = [ok("r", "a", (3, 5, 9)), SubRegionNight(row="r", sub_region="b", status="failed")]
    r = row_summaries(data(subs, history))[0]
    assert r.previous_date == prev
    assert r.change == (-2, 0, 4) and r.change_sub_regions == 1


def test_trend_adds_tonight_and_sums_sub_regions():
    history = [HistoryPoint(D - dt.timedelta(days=1), "r", "a", (1, 0, 0)),
               HistoryPoint(D - dt.timedelta(days=1), "r", "b", (2, 0, 0))]
    trend = row_trend(data([ok("r", "a", (0, 1, 1))], history), "r")
    assert [(p.date, p.counts, p.sub_regions) for p in trend] == [
        (D - dt.timedelta(days=1), (3, 0, 0), 2), (D, (0, 1, 1), 1)]


def test_per_row_lookups_give_each_rows_own_items_in_order():
    y = D - dt.timedelta(days=1)
    subs = [ok("r2", "a", (1, 0, 0)), ok("r1", "b", (0, 1, 0)), ok("r2", "b", (0, 0, 1))]
    history = [HistoryPoint(y, "r1", "b", (1, 1, 1)), HistoryPoint(y, "r2", "a", (2, 0, 0)),
               HistoryPoint(y, "r2", "b", (0, 2, 0))]
    positions = [FruitPosition("r2", "b", 3.0, 2), FruitPosition("r1", "b", 1.0, 0), FruitPosition("r2", "a", 0.5, 1)]
    d = data(subs, history, positions=tuple(positions))
    assert d.sub_regions_in("r2") == (subs[0], subs[2]) and d.sub_regions_in("r1") == (subs[1],)
    assert d.history_of("r2") == (history[1], history[2]) and d.history_of("r1") == (history[0],)
    assert d.positions_in("r2") == (positions[0], positions[2]) and d.positions_in("r1") == (positions[1],)
    assert d.sub_regions_in("r3") == d.history_of("r3") == d.positions_in("r3") == ()
    # the row's trend sums only its own sub-regions
    assert [p.counts for p in row_trend(d, "r2")] == [(2, 2, 0), (1, 0, 1)]
    assert [p.counts for p in row_trend(d, None)] == [(3, 3, 1), (1, 1, 1)]


def test_forecast_spreads_ripening_uniformly_over_each_class():
    # mixed: ready within 0..4 days; green: within 4..14 days (configured 4 and 14 days to red).
    rip = estimate_ripening(data([ok("r", "a", (10, 8, 5))]))
    assert rip.configured_days == (10.0, 4.0, None) and rip.days == (10.0, 4.0, None)
    fc = forecast_ready((10, 8, 5), 2, rip.days, 14)
    assert fc[0] == pytest.approx(5 + 8 * 0.25)
    assert fc[3] == pytest.approx(5 + 8)  # day 4: every mixed fruit is ready, no green yet
    assert fc[8] == pytest.approx(13 + 10 * 0.5)
    assert fc[13] == pytest.approx(23)
    assert all(b >= a for a, b in zip(fc, fc[1:]))


def test_transitions_refine_ripening_towards_what_was_seen():
    # 100 mixed fruit watched for a day, 50 turned red: a 2-day pace, against 4 configured.
    seen = [Transition("r", 1, 2, 50, 1.0), Transition("r", 1, 1, 50, 1.0), Transition("r", 1, 0, 7, 1.0)]
    weak = estimate_ripening(data([ok("r", "a", (1, 1, 1))], transitions=seen,
                                  labour=LabourConfig(ripening_prior_fruit_days=1e6)))
    strong = estimate_ripening(data([ok("r", "a", (1, 1, 1))], transitions=seen,
                                    labour=LabourConfig(ripening_prior_fruit_days=0.0)))
    assert weak.days[1] == pytest.approx(4.0, rel=1e-3)
    assert strong.days[1] == pytest.approx(107 / 50)  # 107 fruit-days exposure, 50 moved (7 graded back)
    assert strong.observed_fruit[1] == 107 and strong.observed_moved[1] == 50
    mid = estimate_ripening(data([ok("r", "a", (1, 1, 1))], transitions=seen))
    assert strong.days[1] < mid.days[1] < 4.0


def test_crop_with_its_own_classes_and_configured_ripening():
    q = QualityClasses(("unripe", "turning", "ripe", "overripe"))
    lab = LabourConfig(days_to_ready={"unripe": 9, "turning": 3}, harvest_ready_quality="ripe")
    assert harvest_ready_index(q, lab) == 2
    d = data([ok("r", "a", (4, 2, 6, 1))], labour=lab, qualities=q, ready=2)
    rip = estimate_ripening(d)
    assert rip.configured_days == (6.0, 3.0, None, None) and rip.missing == ()
    plans = plan_rows(row_summaries(d), d, rip, None)
    assert plans[0].ready_now == 7  # ripe + overripe are both picked
    missing = estimate_ripening(data([ok("r", "a", (4, 2, 6, 1))], labour=LabourConfig(harvest_ready_quality="ripe"),
                                     qualities=q, ready=2))
    assert missing.missing == ("unripe", "turning")
    assert forecast_ready((4, 2, 6, 1), 2, missing.days, 3) is None
    with pytest.raises(ValueError, match="not one of the crop's quality classes"):
        harvest_ready_index(q, LabourConfig(harvest_ready_quality="red"))
    # The default days (a pepper's green / mixed) are no typo for this crop; a given table's strangers are.
    assert missing.unknown_keys == ()
    typo = estimate_ripening(data([ok("r", "a", (4, 2, 6, 1))], qualities=q, ready=2,
                                  labour=LabourConfig(harvest_ready_quality="ripe", days_to_ready={"unrpe": 9})))
    assert typo.unknown_keys == ("unrpe",) and typo.missing == ("unripe", "turning")


def test_days_to_ready_default_is_a_peppers_and_a_given_table_replaces_it():
    assert dict(LabourConfig().days_to_ready) == {"green": 14.0, "mixed": 4.0}
    rip = estimate_ripening(data([ok("r", "a", (1, 1, 1))], labour=LabourConfig(days_to_ready={"mixed": 5})))
    assert rip.days_to_ready == (None, 5.0, 0.0) and rip.missing == ("green",)


def test_farm_toml_with_a_replaced_labour_key_names_the_file_and_the_new_key(tmp_path):
    from pepperq.config import load_farm_config

    path = tmp_path / "farm.toml"
    path.write_text("[labour]\ndays_green_to_red = 12\n")
    with pytest.raises(ConfigError, match=r"farm\.toml.*days_green_to_red.*was replaced: use days_to_ready"):
        load_farm_config(path)
    # Only in the table it was in: elsewhere it is an unknown key like any other.
    path.write_text("[tracker]\ndays_green_to_red = 12\n")
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['days_green_to_red'\]"):
        load_farm_config(path)


def test_labour_config_refuses_bad_ripening_tables():
    with pytest.raises(ConfigError, match="days_to_ready.unripe"):
        LabourConfig(days_to_ready={"unripe": "soon"})
    with pytest.raises(ConfigError, match="forecast_days"):
        LabourConfig(forecast_days=0)


def test_plan_orders_rows_by_ready_fruit_and_sizes_the_crew():
    lab = LabourConfig(picking_rate_fruit_per_worker_hour=100.0, mean_fruit_mass_kg=0.25, shift_hours=4.0)
    subs = [ok("row-2", "a", (0, 0, 900)), ok("row-10", "a", (50, 0, 1000)), ok("row-1", "a", (0, 0, 900)),
            ok("row-3", "a", (7, 7, 0))]
    d = data(subs, labour=lab)
    plans = plan_rows(row_summaries(d), d, estimate_ripening(d), 10.0)
    assert [p.row for p in plans] == ["row-10", "row-1", "row-2", "row-3"]
    assert [p.order for p in plans] == [1, 2, 3, 4]
    top = plans[0]
    assert top.ready_now == 1000 and top.yield_kg == pytest.approx(250.0)
    assert top.worker_hours == pytest.approx(10.0) and top.workers == 3  # ceil(10 h / 4 h shift)
    assert top.ready_band == pytest.approx((900.0, 1100.0))
    assert plans[-1].workers == 0 and plans[-1].worker_hours == 0


@pytest.mark.parametrize("count,pct,expected", [(100, 10.0, (90.0, 110.0)), (5, 200.0, (0.0, 15.0)),
                                                (100, None, None)], ids=["band", "clipped", "not-measured"])
def test_count_band(count, pct, expected):
    got = count_band(count, pct)
    assert got == (pytest.approx(expected) if expected else None)


def test_empty_night_summarises_to_nothing():
    d = data([SubRegionNight(row="r", sub_region="a", status="missing")])
    rows = row_summaries(d)
    assert rows[0].total == 0 and rows[0].fruit_per_m is None
    plans = plan_rows(rows, d, estimate_ripening(d), None)
    assert plans[0].ready_now == 0 and plans[0].workers == 0
    assert not math.isnan(plans[0].worker_hours)
