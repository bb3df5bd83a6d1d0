"""The scheduled flow counts with the store's promoted model (pepperq models promote) and its tuned settings."""

from __future__ import annotations

from pathlib import Path

from flows.nightly import tracker_settings_of, with_promoted_model
from flows.parameters import NightParameters
from pepperq.config import TrackerConfig
from pepperq.detect.inference import DEFAULT_MODEL_PATH
from pepperq.detect.weights import file_sha256
from pepperq.store.models_registry import ModelRegistry

TUNED = {"min_score": 0.65, "max_unseen_frames": 5}


def _promote(store: Path, tracker: dict | None) -> str:
    sha = file_sha256(DEFAULT_MODEL_PATH)
    reg = ModelRegistry(store)
    reg.register(DEFAULT_MODEL_PATH, sha256=sha, name="farm-model", qualities=("green", "mixed", "red"),
                 variant="parallel", backbone="convnet_fpn", tracker=tracker)
    reg.promote(sha, forced=True, reason="test")
    return sha


def test_without_a_promoted_model_the_flow_runs_the_shipped_model_and_its_settings(tmp_path: Path) -> None:
    params = NightParameters(captures=str(tmp_path / "c"), store=str(tmp_path / "s")).absolute()
    assert with_promoted_model(params).model is None
    assert "tuned for model parallel_frcnn_pepper" in tracker_settings_of(params).source


def test_the_flow_runs_the_promoted_model_with_its_tuned_settings_and_an_explicit_model_wins(tmp_path: Path) -> None:
    store = tmp_path / "store"
    sha = _promote(store, TUNED)
    params = NightParameters(captures=str(tmp_path / "c"), store=str(store)).absolute()
    chosen = with_promoted_model(params)
    assert chosen.model == str(store / "models" / sha[:16] / "model.safetensors")
    assert file_sha256(chosen.model) == sha
    settings = tracker_settings_of(params)
    assert settings.config == TrackerConfig(**TUNED)
    assert f"farm-model {sha[:12]}" in settings.source
    # A deployment's stored mapping takes the same path.
    assert tracker_settings_of({"params": params.model_dump()}).config == TrackerConfig(**TUNED)
    # An explicit model is not replaced; a farm config's [tracker] still beats the model's settings.
    assert with_promoted_model(params.model_copy(update={"model": "oracle"})).model == "oracle"
    farm = tmp_path / "farm.toml"
    farm.write_text("[tracker]\nmin_score = 0.4\n")
    assert tracker_settings_of(params.model_copy(update={"farm_config": str(farm)})).config.min_score == 0.4
    # Rolled back: the shipped model again.
    ModelRegistry(store).rollback()
    assert with_promoted_model(params).model is None


def test_a_promoted_model_without_tuned_settings_is_refused_by_the_flow_with_a_clear_error(tmp_path: Path) -> None:
    import pytest

    from pepperq.config import ConfigError

    store = tmp_path / "store"
    _promote(store, None)
    params = NightParameters(captures=str(tmp_path / "c"), store=str(store)).absolute()
    with pytest.raises(ConfigError, match="no tracker settings tuned for it"):
        tracker_settings_of(params)
