"""The cron deployment's schedule and parameters (built, not served)."""

from __future__ import annotations

from pathlib import Path


def test_deployment_has_a_cron_schedule_in_the_farm_timezone() -> None:
    from flows.deploy import build_deployment

    d = build_deployment("/data/captures", "/data/store", "oracle", cron="30 5 * * *", timezone="Europe/Amsterdam")
    assert d.name == "pepperq-nightly"
    (sched,) = d.schedules
    assert sched.schedule.cron == "30 5 * * *" and sched.schedule.timezone == "Europe/Amsterdam"
    assert d.parameters["captures"] == "/data/captures" and d.parameters["model"] == "oracle"
    assert "date" not in d.parameters  # each run picks last night


def test_a_nightly_run_without_farm_config_runs_the_models_tuned_settings(prefect_harness, tmp_path, monkeypatch) -> None:
    """The flow with the shipped model and no farm config: every run record holds the model's tuned settings."""
    import json
    import tomllib

    from flows.nightly import nightly
    from pepperq import pipeline
    from pepperq.config import TrackerConfig, from_mapping
    from pepperq.store import TrackStore
    from tests.store.captures import make_night

    captures, store = tmp_path / "captures", tmp_path / "store"
    make_night(captures, "2026-12-01", num_frames=40)
    # The oracle stands in for the detector (no torch in this test); the settings are looked up for model None.
    monkeypatch.setattr(pipeline, "make_detector_factory", lambda model, threads=None: pipeline._oracle)
    state = nightly("2026-12-01", str(captures), str(store), None, return_state=True)
    assert state.result(raise_on_failure=False)["sub_regions_ok"] == 3
    farm = Path(__file__).resolve().parents[2] / "configs" / "farm.toml"
    tuned = from_mapping(TrackerConfig, tomllib.loads(farm.read_text())["tracker"])
    for text in TrackStore(store).query("SELECT tracker_params FROM runs").column("tracker_params").to_pylist():
        params = json.loads(text)
        assert "tuned for model parallel_frcnn_pepper" in params.pop("settings_source")
        assert from_mapping(TrackerConfig, params) == tuned != TrackerConfig()
