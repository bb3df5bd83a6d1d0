"""The scheduled deployment and an unconfigured night run the tracker settings tuned for their model.

The paper's ``TrackerConfig()`` defaults over-count with the shipped detector (README: +90 %), so they
run only when asked for (``tracker_settings="paper"``, or a farm config whose ``[tracker]`` table says
so). Precedence: the flow's ``tracker`` parameter > a farm config's ``[tracker]`` > the settings tuned
for the model (recorded in its own config beside its weights). Every run record says which settings
it used, and the report prints them.
"""

from __future__ import annotations

import json
import shutil
import tomllib
from pathlib import Path

import pytest

from flows.parameters import NightParameters
from pepperq import pipeline
from pepperq.config import ConfigError, TrackerConfig, from_mapping
from pepperq.store import TrackStore
from tests.reliability.night import DATE, tiny_night

REPO = Path(__file__).resolve().parents[2]
FARM_TOML = REPO / "configs" / "farm.toml"
MODEL_CARD = REPO / "pepperq" / "models" / "parallel_frcnn_pepper.json"


def _tuned() -> TrackerConfig:
    """The settings configs/farm.toml's [tracker] table holds (tuned for the shipped model)."""
    table = tomllib.loads(FARM_TOML.read_text(encoding="utf-8"))["tracker"]
    return from_mapping(TrackerConfig, table, str(FARM_TOML))


def test_the_shipped_model_records_the_settings_tuned_for_it() -> None:
    card = json.loads(MODEL_CARD.read_text(encoding="utf-8"))
    assert from_mapping(TrackerConfig, card["tracker"], str(MODEL_CARD)) == _tuned()
    assert _tuned() != TrackerConfig()


def test_the_deployment_without_a_farm_config_runs_the_models_tuned_settings() -> None:
    from flows.deploy import build_deployment
    from flows.nightly import tracker_settings_of

    d = build_deployment(params=NightParameters(captures="/data/captures", store="/data/store"))
    settings = tracker_settings_of(d.parameters)
    assert settings.config == _tuned() and settings.config != TrackerConfig()
    assert "tuned for model parallel_frcnn_pepper" in settings.source


def test_the_deployment_stores_the_farm_config_and_runs_its_tracker_table(tmp_path: Path, monkeypatch) -> None:
    from flows.deploy import build_deployment, main
    from flows.nightly import tracker_settings_of

    farm = tmp_path / "farm.toml"
    farm.write_text('timezone = "Europe/Amsterdam"\n[tracker]\nmin_score = 0.6\nmin_track_detections = 4\n')
    d = build_deployment(params=NightParameters(captures="/data/captures", store="/data/store", farm_config=str(farm)))
    assert d.parameters["params"]["farm_config"] == str(farm.absolute())
    (sched,) = d.schedules
    assert sched.schedule.timezone == "Europe/Amsterdam"  # the farm config's
    settings = tracker_settings_of(d.parameters)
    assert settings.config == TrackerConfig(min_score=0.6, min_track_detections=4)
    assert str(farm.absolute()) in settings.source
    # The command line takes --farm-config too (serving is stubbed and the server check skipped: only the
    # deployment is built).
    built = []
    import flows.deploy as deploy

    monkeypatch.setattr(deploy, "serve", built.append)
    monkeypatch.setattr(deploy, "schedule_problem", lambda: None)
    assert main(["--captures", str(tmp_path), "--store", "/s", "--farm-config", str(farm)]) == 0
    assert built[0].parameters["params"]["farm_config"] == str(farm.absolute())


def test_the_paper_settings_run_only_when_asked_for() -> None:
    from flows.deploy import build_deployment
    from flows.nightly import tracker_settings_of

    d = build_deployment(params=NightParameters(captures="/data/captures", store="/data/store", tracker_settings="paper"))
    settings = tracker_settings_of(d.parameters)
    assert settings.config == TrackerConfig() and "paper" in settings.source and "asked for" in settings.source


def test_a_deployment_of_a_model_without_tuned_settings_is_refused(tmp_path: Path) -> None:
    from flows.deploy import build_deployment

    model = tmp_path / "mine.safetensors"
    model.write_bytes(b"not read: the settings are looked up first")
    with pytest.raises(ConfigError, match="mine.json") as info:
        build_deployment(params=NightParameters(captures="/data/captures", store="/data/store", model=str(model)))
    assert "--farm-config" in str(info.value) and "--tracker-settings paper" in str(info.value)
    # Settings recorded beside the weights are used.
    (tmp_path / "mine.json").write_text(json.dumps({"name": "mine", "tracker": {"min_score": 0.7}}))
    d = build_deployment(params=NightParameters(captures="/data/captures", store="/data/store", model=str(model)))
    from flows.nightly import tracker_settings_of

    assert tracker_settings_of(d.parameters).config == TrackerConfig(min_score=0.7)


def test_a_night_without_farm_config_records_the_models_tuned_settings(tmp_path: Path, monkeypatch) -> None:
    """``run_sub_region`` without tracker settings (what an unconfigured night runs) uses the model's."""
    captures, store = tmp_path / "captures", tmp_path / "store"
    tiny_night(captures)
    card = tmp_path / "models" / "tiny.json"
    card.parent.mkdir()
    shutil.copy(MODEL_CARD, card)
    seen: list[TrackerConfig] = []
    real = pipeline.process_sub_region

    def spy(ref, detector, tracker_cfg, *args, **kwargs):
        seen.append(tracker_cfg)
        return real(ref, detector, tracker_cfg, *args, **kwargs)

    monkeypatch.setattr(pipeline, "process_sub_region", spy)
    # The model itself is the oracle here (no torch): only the settings' lookup goes to the card.
    monkeypatch.setattr(pipeline, "SHIPPED_MODEL_CARD", card)
    monkeypatch.setattr(pipeline, "make_detector_factory", lambda model, threads=None, backend="torch": pipeline._oracle)
    pipeline.run_sub_region(captures, DATE, "r01", "s01", store, model=None)
    assert seen == [_tuned()]
    run = TrackStore(store).query("SELECT tracker_params FROM runs").column("tracker_params").to_pylist()[0]
    params = json.loads(run)
    assert "tuned for model parallel_frcnn_pepper" in params.pop("settings_source")
    assert from_mapping(TrackerConfig, params) == _tuned()


def test_the_report_says_which_tracker_settings_ran(tmp_path: Path) -> None:
    from tests.reliability.night import run_night

    captures, store = tmp_path / "captures", tmp_path / "store"
    tiny_night(captures)
    out = run_night(captures, DATE, store, summarise=True)
    text = (Path(out["summary"]["report_dir"]) / "summary.md").read_text(encoding="utf-8")
    assert "Tracker settings: tuned for model 'oracle' on ground-truth boxes" in text, text
    params = TrackStore(store).query("SELECT DISTINCT tracker_params FROM runs").column("tracker_params").to_pylist()
    assert len(params) == 1
    values = json.loads(params[0])
    values.pop("settings_source")
    assert from_mapping(TrackerConfig, values) == from_mapping(TrackerConfig, pipeline.ORACLE_TRACKER) != TrackerConfig()
