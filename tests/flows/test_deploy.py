"""The cron deployment: its schedule, the parameters it stores, the tracker settings its runs resolve."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pytest

from flows.parameters import NightParameters
from pepperq.config import ConfigError, FarmConfig, TrackerConfig, from_mapping

DATE = "2026-12-01"


@pytest.fixture
def served(monkeypatch) -> list:
    """``flows.deploy.main`` with a server that answers (none is started) and serving stubbed: what it would serve."""
    import flows.deploy as deploy

    out: list = []
    monkeypatch.setattr(deploy, "serve", out.append)
    monkeypatch.setattr(deploy, "schedule_problem", lambda: None)
    return out


def test_the_deployment_stores_what_was_asked_for(tmp_path: Path, monkeypatch) -> None:
    from flows.deploy import build_deployment
    from flows.nightly import tracker_settings_of

    monkeypatch.chdir(tmp_path)
    asked = NightParameters(captures="captures", store="/data/store", model="oracle", rows=["r02"], batch_size=4,
                            tracker={"min_score": 0.6, "min_track_detections": 5},
                            max_parallel=3, lock_wait_s=30, reports_dir="reports")
    d = build_deployment(params=asked, cron="30 5 * * *", name="farm-a")
    assert d.name == "farm-a"
    (sched,) = d.schedules
    # No farm config: FarmConfig's default timezone, the one the runs pick last night in.
    assert (sched.schedule.cron, sched.schedule.timezone) == ("30 5 * * *", FarmConfig().timezone)
    assert set(d.parameters) == {"params"}  # "date" unset: each run picks last night
    stored = NightParameters.model_validate(d.parameters["params"])  # what the server hands each run
    assert stored == asked.model_copy(update={"captures": str(tmp_path / "captures"),
                                              "reports_dir": str(tmp_path / "reports")})
    json.dumps(d.parameters)  # storable as it is
    settings = tracker_settings_of(d.parameters)
    assert settings.config == TrackerConfig(min_score=0.6, min_track_detections=5)
    assert settings.source in d.description


def test_the_farm_config_gives_the_schedule_timezone_and_tracker_settings(tmp_path: Path) -> None:
    from flows.deploy import build_deployment
    from flows.nightly import tracker_settings_of

    farm = tmp_path / "farm.toml"
    farm.write_text('timezone = "America/Lima"\n[tracker]\nmin_score = 0.65\n')
    d = build_deployment(params=NightParameters(captures="/c", store="/s", model="oracle", farm_config=str(farm)))
    (sched,) = d.schedules
    assert sched.schedule.timezone == "America/Lima"
    assert d.parameters["params"]["farm_config"] == str(farm)  # each run reads the same timezone from it
    assert "timezone" not in d.parameters["params"]  # one source: the farm config
    assert tracker_settings_of(d.parameters).config == TrackerConfig(min_score=0.65)


def test_the_command_line_builds_the_same_deployment(tmp_path: Path, served: list, capsys) -> None:
    import flows.deploy as deploy

    captures = tmp_path / "c"
    captures.mkdir()
    farm = tmp_path / "farm.toml"
    farm.write_text('timezone = "UTC"\n')
    argv = ["--captures", str(captures), "--store", "/s", "--model", "oracle", "--cron", "0 7 * * *",
            "--farm-config", str(farm), "--tracker", '{"min_score": 0.7}', "--tracker-name", "bytetrack",
            "--lock-wait-s", "12", "--dask-address", "tcp://head:8786", "--rows", "r01", "r03"]
    assert deploy.main(argv) == 0
    (d,) = served
    want = deploy.build_deployment(params=NightParameters(
        captures=str(captures), store="/s", model="oracle", farm_config=str(farm), tracker={"min_score": 0.7},
        tracker_name="bytetrack", lock_wait_s=12, dask_address="tcp://head:8786", rows=["r01", "r03"]),
        cron="0 7 * * *")
    assert d.parameters == want.parameters and d.schedules[0].schedule.cron == "0 7 * * *"
    assert d.schedules[0].schedule.timezone == "UTC"
    from flows.nightly import tracker_settings_of

    out = capsys.readouterr().out
    assert f"tracker settings: {tracker_settings_of(want.parameters).source}" in out and "in UTC" in out
    with pytest.raises(SystemExit):
        deploy.main(["--captures", "/c"])  # --store is required for a deployment


def test_a_bad_tracker_table_is_refused_when_deploying(tmp_path: Path, served: list, capsys) -> None:
    import flows.deploy as deploy

    farm = tmp_path / "farm.toml"
    farm.write_text("[tracker]\nmin_scor = 0.6\n")
    with pytest.raises(ConfigError, match="min_scor"):
        deploy.build_deployment(params=NightParameters(captures="/c", store="/s", model="oracle",
                                                       farm_config=str(farm)))
    assert deploy.main(["--captures", str(tmp_path), "--store", "/s", "--model", "oracle",
                        "--farm-config", str(farm)]) == 2
    err = capsys.readouterr().err
    assert "min_scor" in err and len(err.strip().splitlines()) == 1
    assert served == []


@pytest.mark.slow
def test_a_run_of_the_deployment_uses_its_stored_parameters(prefect_harness, tmp_path: Path) -> None:
    """The stored ``params`` mapping, validated by Prefect as a run gets it, drives the night."""
    from flows.deploy import build_deployment
    from flows.nightly import nightly
    from pepperq.store import TrackStore
    from tests.store.captures import make_night

    captures, store, reports = tmp_path / "captures", tmp_path / "store", tmp_path / "reports"
    make_night(captures, DATE, num_frames=40)
    farm = tmp_path / "farm.toml"
    farm.write_text("[tracker]\nmin_score = 0.55\n")
    d = build_deployment(params=NightParameters(captures=str(captures), store=str(store), model="oracle",
                                                farm_config=str(farm), batch_size=5, reports_dir=str(reports)))
    state = nightly(date=DATE, params=d.parameters["params"], return_state=True)
    assert state.result(raise_on_failure=False)["sub_regions_ok"] == 3
    runs = TrackStore(store).query("SELECT batch_size, tracker_params FROM runs").to_pylist()
    assert {r["batch_size"] for r in runs} == {5}
    for r in runs:
        params = json.loads(r["tracker_params"])
        assert str(farm) in params.pop("settings_source")
        assert from_mapping(TrackerConfig, params) == TrackerConfig(min_score=0.55)
    assert (reports / DATE).is_dir()


def test_a_nightly_run_without_farm_config_runs_the_models_tuned_settings(prefect_harness, tmp_path, monkeypatch) -> None:
    """The flow with the shipped model and no farm config: every run record holds the model's tuned settings."""
    from flows.nightly import nightly
    from pepperq import pipeline
    from pepperq.store import TrackStore
    from tests.store.captures import make_night

    captures, store = tmp_path / "captures", tmp_path / "store"
    make_night(captures, DATE, num_frames=40)
    # The oracle stands in for the detector (no torch in this test); the settings are looked up for model None.
    monkeypatch.setattr(pipeline, "make_detector_factory", lambda model, threads=None, backend="torch": pipeline._oracle)
    state = nightly(date=DATE, params=NightParameters(captures=str(captures), store=str(store)), return_state=True)
    assert state.result(raise_on_failure=False)["sub_regions_ok"] == 3
    farm = Path(__file__).resolve().parents[2] / "configs" / "farm.toml"
    tuned = from_mapping(TrackerConfig, tomllib.loads(farm.read_text())["tracker"])
    for text in TrackStore(store).query("SELECT tracker_params FROM runs").column("tracker_params").to_pylist():
        params = json.loads(text)
        assert "tuned for model parallel_frcnn_pepper" in params.pop("settings_source")
        assert from_mapping(TrackerConfig, params) == tuned != TrackerConfig()
