"""The cron deployment's schedule and parameters (built, not served)."""

from __future__ import annotations


def test_deployment_has_a_cron_schedule_in_the_farm_timezone() -> None:
    from flows.deploy import build_deployment

    d = build_deployment("/data/captures", "/data/store", "oracle", cron="30 5 * * *", timezone="Europe/Amsterdam")
    assert d.name == "pepperq-nightly"
    (sched,) = d.schedules
    assert sched.schedule.cron == "30 5 * * *" and sched.schedule.timezone == "Europe/Amsterdam"
    assert d.parameters["captures"] == "/data/captures" and d.parameters["model"] == "oracle"
    assert "date" not in d.parameters  # each run picks last night
