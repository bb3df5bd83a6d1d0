"""pepperq models list|promote|rollback: the farm's models table, promotion checked on the farm's held-out frames,
classes checked, broken files refused; and which model and tracker settings counted each run (counted_by)."""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import torch

from pepperq import pipeline
from pepperq.capture.manifest import SubRegionRef
from pepperq.cli import main
from pepperq.config import TrackerConfig
from pepperq.detect.inference import DEFAULT_MODEL_PATH
from pepperq.detect.models import build_model
from pepperq.detect.weights import file_sha256, read_metadata, save_weights
from pepperq.report import load_night_data
from pepperq.simulate import FarmSpec, simulate_farm
from pepperq.simulate.coco import export_coco
from pepperq.store import TrackStore
from pepperq.config import settings_hash, settings_hash_of_record
from pepperq.store.models_registry import ModelRegistry

DATE = "2026-12-01"
TUNED = {"min_score": 0.6, "max_unseen_frames": 4, "min_track_detections": 2}


@pytest.fixture(scope="module")
def farm(tmp_path_factory) -> tuple[Path, Path, Path]:
    """(captures, held-out COCO json, its images folder): one simulated sub-region, 3 labelled frames."""
    root = tmp_path_factory.mktemp("farm")
    spec = FarmSpec(seed=3, start_date=dt.date(2026, 12, 1), days=1, rows=("row-01",), sub_regions_per_row=1,
                    frames_per_sub_region=30, foliage=("sparse",))
    simulate_farm(root / "captures", spec)
    coco = export_coco(root / "captures", root / "heldout", every_nth_frame=10)
    return root / "captures", coco, coco.parent


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> dict[str, Path]:
    """A copy of the shipped model, an untrained model of the same build (worse), one of other classes, junk."""
    d = tmp_path_factory.mktemp("models")
    cfg, _ = read_metadata(DEFAULT_MODEL_PATH)
    shutil.copyfile(DEFAULT_MODEL_PATH, d / "shipped.safetensors")
    torch.manual_seed(0)
    save_weights(d / "untrained.safetensors", build_model(cfg).state_dict(), cfg, {"name": "untrained"})
    tomato = dataclasses.replace(cfg, qualities=("ripe", "unripe"))
    save_weights(d / "tomato.safetensors", build_model(tomato).state_dict(), tomato, {"name": "tomato"})
    (d / "junk.safetensors").write_bytes(b"this is not a model file")
    (d / "tuned.json").write_text(json.dumps({"best_config": TUNED, "score": 0.01}))
    return {k: d / f"{k}.safetensors" for k in ("shipped", "untrained", "tomato", "junk")} | {"tuned": d / "tuned.json"}


def _promote(store, model, *extra) -> list[str]:
    return ["models", "promote", str(model), "--store", str(store), "--threads", "1", *extra]


def test_promote_refuses_a_worse_model_unless_forced_takes_a_better_one_and_rolls_back(farm, models, tmp_path,
                                                                                        capsys):
    _, coco, images = farm
    store = tmp_path / "store"
    held_out = ["--coco", str(coco), "--images", str(images)]
    untrained_sha, shipped_sha = file_sha256(models["untrained"]), file_sha256(models["shipped"])

    # No promoted model yet: the current one is the shipped model, and the untrained one is worse than it.
    assert main(_promote(store, models["untrained"], *held_out)) == 2
    out = capsys.readouterr()
    assert "refused" in out.err and "evaluates worse" in out.err and "--force" in out.err
    assert ModelRegistry(store).current() is None and ModelRegistry(store).history() == []

    assert main(_promote(store, models["untrained"], *held_out, "--force", "--reason", "test force")) == 0
    assert "(forced)" in capsys.readouterr().out
    reg = ModelRegistry(store)
    cur = reg.current()
    assert cur.sha256 == untrained_sha and cur.version == untrained_sha[:12]
    assert file_sha256(store / cur.file) == untrained_sha  # the store's own copy of the file
    assert cur.evaluation["f1"] < cur.evaluation["baseline"]["f1"] and cur.evaluation["images"] == 3
    assert reg.history()[-1]["forced"] is True and reg.history()[-1]["reason"] == "test force"

    # The shipped model beats the current (untrained) one: promoted without --force, with its tuned settings.
    assert main(_promote(store, models["shipped"], *held_out, "--tracker-json", str(models["tuned"]))) == 0
    assert "promoted" in capsys.readouterr().out
    cur = ModelRegistry(store).current()
    assert cur.sha256 == shipped_sha and cur.evaluation["f1"] > cur.evaluation["baseline"]["f1"]
    assert cur.tracker["min_score"] == 0.6 and cur.tracker_settings_id == settings_hash(TrackerConfig(**TUNED))
    card = json.loads((store / cur.file).with_suffix(".json").read_text())
    assert card["tracker"]["max_unseen_frames"] == 4 and card["version"] == shipped_sha[:12]
    # The tuned settings are the model's own: the pipeline resolves them from the store's copy.
    settings = pipeline.resolve_tracker_settings(str(store / cur.file), require_tuned=True)
    assert settings.config.min_score == 0.6 and settings.config.max_unseen_frames == 4 and shipped_sha[:12] in settings.source
    # Promoting the current model again is refused.
    assert main(_promote(store, models["shipped"], "--force")) == 2
    assert "current model already" in capsys.readouterr().err

    table = pq.read_table(store / "models" / "models.parquet").to_pylist()
    assert {r["version"]: r["current"] for r in table} == {untrained_sha[:12]: False, shipped_sha[:12]: True}

    assert main(["models", "list", "--store", str(store)]) == 0
    listing = capsys.readouterr().out
    assert f"* {shipped_sha[:12]}" in listing and f"current: {shipped_sha[:12]}" in listing

    assert main(["models", "rollback", "--store", str(store), "--reason", "back"]) == 0
    assert ModelRegistry(store).current().sha256 == untrained_sha
    assert main(["models", "rollback", "--store", str(store)]) == 0
    assert "none (the flows default model)" in capsys.readouterr().out
    assert ModelRegistry(store).current() is None
    assert main(["models", "rollback", "--store", str(store)]) == 2
    assert "no promoted model to roll back" in capsys.readouterr().err
    assert main(["models", "list", "--store", str(store), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert [e["action"] for e in doc["history"]] == ["promote", "promote", "rollback", "rollback"]
    assert doc["current"] is None and len(doc["models"]) == 2


def test_promote_refuses_a_model_of_other_classes_even_forced(farm, models, tmp_path, capsys):
    store = tmp_path / "store"
    assert main(_promote(store, models["tomato"], "--force")) == 2
    err = capsys.readouterr().err
    assert "['ripe', 'unripe']" in err and "['green', 'mixed', 'red']" in err and "--force does not change" in err
    assert ModelRegistry(store).models() == []
    # The farm's classes can come from its config: a tomato farm takes the tomato model.
    farm_toml = tmp_path / "tomato.toml"
    farm_toml.write_text('[detector]\nqualities = ["ripe", "unripe"]\n')
    assert main(_promote(store, models["tomato"], "--force", "--farm-config", str(farm_toml))) == 0
    assert ModelRegistry(store).current().qualities == ("ripe", "unripe")


def test_promote_names_a_model_file_that_does_not_load_and_changes_nothing(models, tmp_path, capsys):
    store = tmp_path / "store"
    for bad in (models["junk"], tmp_path / "missing.safetensors"):
        assert main(_promote(store, bad, "--force")) == 2
        err = capsys.readouterr().err
        assert str(bad) in err and "does not load" in err
    assert not (store / "models" / "registry.json").exists()


def test_promote_without_held_out_frames_needs_force_and_a_corrupt_registry_is_named(models, tmp_path, capsys):
    store = tmp_path / "store"
    assert main(_promote(store, models["shipped"])) == 2
    assert "no held-out frames" in capsys.readouterr().err
    assert main(_promote(store, models["shipped"], "--coco", "x.json")) == 2
    assert "--coco and --images go together" in capsys.readouterr().err
    (store / "models").mkdir(parents=True)
    (store / "models" / "registry.json").write_text("{not json")
    for argv in (["models", "list", "--store", str(store)], _promote(store, models["shipped"], "--force"),
                 ["models", "rollback", "--store", str(store)]):
        assert main(argv) == 2
        assert "registry.json" in capsys.readouterr().err
    assert (store / "models" / "registry.json").read_text() == "{not json"


def test_runs_record_the_model_and_settings_and_the_report_says_which_counted(farm, tmp_path):
    captures, _, _ = farm
    store = TrackStore(tmp_path / "store")
    ref = SubRegionRef(captures, dt.date.fromisoformat(DATE), "row-01", "sub-01")
    cfg = TrackerConfig(min_score=0.55, max_unseen_frames=2)
    pipeline.process_sub_region(ref, pipeline.make_detector_factory("oracle"), cfg, store, batch_size=8,
                                night_run_id="night-1", tracker_source="tuned for model test")
    store.refresh_views()
    row = store.query("SELECT model_name, model_version, tracker_params, settings_source FROM counted_by").to_pylist()
    assert len(row) == 1
    sid = settings_hash_of_record(row[0]["tracker_params"])
    assert sid == settings_hash(cfg) and sid != settings_hash(TrackerConfig())
    assert row[0]["settings_source"] == "tuned for model test" and row[0]["model_name"] == "ground-truth-oracle"
    data = load_night_data(store, dt.date.fromisoformat(DATE))
    line = " ".join(data.tracker_settings)
    assert "tuned for model test" in line and sid in line
    assert f"ground-truth-oracle {row[0]['model_version']}" in line
