"""Bad files beside the captures: COCO exports, model files (truncated, foreign, pickled code), farm configs.

Each is tried where the system meets it: COCO through ``load_coco`` with every problem in one file (the
single-problem cases are in tests/detect/test_data.py), model files through ``load_detector`` and through a
whole night (``model=<file>``), configs through the tracker overrides of a night and the ``pepperq`` CLI.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from pepperq.config import ConfigError, DetectorConfig, load_farm_config
from pepperq.store import TrackStore
from pepperq.types import QualityClasses
from tests.detect.conftest import write_coco
from tests.reliability.night import DATE, per_slice, run_night, store_problems, tiny_night

TRUTH = {("r01", "s01"): 3, ("r01", "s02"): 2, ("r02", "s01"): 4}
TINY = dict(backbone="tiny_fpn", min_size=64, max_size=96, score_threshold=0.0)


# ------------------------------------------------------------------------------------------------ COCO
def test_a_coco_file_with_every_problem_at_once_names_and_counts_each(tmp_path: Path) -> None:
    from pepperq.detect.data import load_coco

    def spoil(doc: dict) -> None:
        doc["images"].append({"id": 50, "file_name": "gone.png", "width": 96, "height": 64})  # missing image
        doc["images"].append(dict(doc["images"][0], file_name="img_001.png"))  # duplicate image id 1
        a = lambda i, **kw: {"id": i, "image_id": 1, "category_id": 1, "bbox": [5, 5, 10, 10], **kw}  # noqa: E731
        doc["annotations"] += [
            a(900, bbox=[500, 500, 10, 10]),  # outside the image
            a(901, bbox=[5, 5, 0, 12]),  # zero area
            a(902, bbox=[5, 5, 10, float("nan")]),  # not a number
            a(903, category_id=42),  # unknown category
            a(904, image_id=50),  # its image is missing
            a(905, image_id=777),  # unknown image id
        ]

    js = write_coco(tmp_path, extra=spoil)
    samples, rep = load_coco(js, tmp_path / "images", QualityClasses())
    assert len(samples) == 4 and rep.annotations_used == 8 and rep.images_total == 6
    msgs = rep.skipped_images + rep.skipped_annotations
    for expected in ("gone.png: image file missing", "duplicate image id 1", "annotation 900 in img_000.png",
                     "annotation 901 in img_000.png", "annotation 902", "annotation 903: unknown category id 42",
                     "annotation 904: its image was skipped", "annotation 905: unknown image id 777"):
        assert sum(expected in m for m in msgs) == 1, (expected, msgs)
    assert len(rep.skipped_images) == 2 and len(rep.skipped_annotations) == 6
    assert all(str(js) in m or "gone.png" in m for m in msgs)  # each names the file


def test_duplicate_annotation_ids_are_skipped_and_named(tmp_path: Path) -> None:
    from pepperq.detect.data import load_coco

    js = write_coco(tmp_path, extra=lambda d: d["annotations"].append(dict(d["annotations"][0])))
    samples, rep = load_coco(js, tmp_path / "images", QualityClasses())
    assert rep.annotations_used == 8
    assert any("duplicate annotation id 1" in m for m in rep.skipped_annotations), rep.skipped_annotations


# ------------------------------------------------------------------------------------------------ model files
def _tiny_model(path: Path, **cfg) -> Path:
    from pepperq.detect.models import build_model
    from pepperq.detect.weights import save_weights

    config = DetectorConfig(**{**TINY, **cfg})
    return save_weights(path, build_model(config).state_dict(), config, {"name": "tiny"})


class _Payload:
    """Unpickling this object creates the marker file: the code a hostile model file would run."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


@pytest.fixture
def pickled_code(tmp_path: Path) -> tuple[list[Path], Path]:
    marker = tmp_path / "PWNED"
    files = []
    for name in ("evil.safetensors", "evil.pt"):
        torch.save({"model": _Payload(marker), "w": torch.zeros(2)}, tmp_path / name)
        files.append(tmp_path / name)
    torch.load(files[1], weights_only=False)  # the payload is real: a plain unpickle runs it ...
    assert marker.exists()
    marker.unlink()  # ... so the tests below can tell whether anything unpickled it
    return files, marker


def test_a_model_file_carrying_pickled_code_is_refused_and_never_runs(pickled_code) -> None:
    from pepperq.detect.inference import load_detector

    files, marker = pickled_code
    for f in files:
        with pytest.raises(ValueError, match="not a safetensors model file") as info:
            load_detector(f)
        assert str(f) in str(info.value)
    assert not marker.exists()


def test_a_truncated_model_file_is_refused_naming_it(tmp_path: Path) -> None:
    from pepperq.detect.inference import load_detector

    path = _tiny_model(tmp_path / "m.safetensors")
    data = path.read_bytes()
    for n in (len(data) // 2, 100, 7, 0):
        path.write_bytes(data[:n])
        with pytest.raises(ValueError, match="not a safetensors model file") as info:
            load_detector(path)
        assert str(path) in str(info.value)


def test_a_model_of_another_variant_or_class_list_is_refused_naming_it(tmp_path: Path) -> None:
    from pepperq.detect.models import build_model
    from pepperq.detect.weights import save_weights
    from pepperq.detect.inference import load_detector

    parallel = build_model(DetectorConfig(**TINY)).state_dict()
    for cfg in (dict(variant="multiclass"), dict(qualities=("ripe", "unripe")), dict(backbone="convnet_fpn")):
        path = save_weights(tmp_path / f"{'-'.join(map(str, cfg.values()))}.safetensors", parallel,
                            DetectorConfig(**{**TINY, **cfg}))
        with pytest.raises(ValueError, match="weights do not fit") as info:
            load_detector(path)
        assert str(path) in str(info.value)


@pytest.fixture
def night(tmp_path: Path):
    captures, store = tmp_path / "captures", tmp_path / "store"
    tiny_night(captures)
    assert run_night(captures, DATE, store)["failures"] == []
    return captures, store


def _every_sub_region_failed(store: Path, out: dict, words: list[str]) -> None:
    assert len(out["failures"]) == 3, out["failures"]
    for f in out["failures"]:
        for w in words:
            assert w in f["error"], (w, f["error"])
    assert per_slice(store) == TRUTH  # the earlier counts stay
    failed = TrackStore(store).query("SELECT count(*)::INT AS n FROM failures").column("n").to_pylist()
    assert failed == [3] and store_problems(store) == []


def test_a_night_with_a_pickled_code_model_fails_clearly_and_runs_nothing(night, pickled_code) -> None:
    captures, store = night
    files, marker = pickled_code
    out = run_night(captures, DATE, store, model=str(files[1]))
    _every_sub_region_failed(store, out, [str(files[1]), "not a safetensors model file"])
    assert not marker.exists()


def test_a_night_with_a_model_of_another_class_list_fails_naming_both_lists(night, tmp_path: Path) -> None:
    captures, store = night
    model = _tiny_model(tmp_path / "tomato.safetensors", qualities=("ripe", "unripe"))
    out = run_night(captures, DATE, store, model=str(model))
    _every_sub_region_failed(store, out, ["manifest.json", "['green', 'mixed', 'red']", "['ripe', 'unripe']"])


def test_a_night_with_a_missing_model_file_fails_naming_it(night, tmp_path: Path) -> None:
    captures, store = night
    out = run_night(captures, DATE, store, model=str(tmp_path / "nope.safetensors"))
    _every_sub_region_failed(store, out, ["FileNotFoundError", "nope.safetensors"])


# ------------------------------------------------------------------------------------------------ configs
@pytest.mark.parametrize("overrides, words", [
    ({"min_scroe": 0.5}, ["tracker", "unknown key(s) ['min_scroe']"]),
    ({"min_score": 1.5}, ["min_score = 1.5 is out of range"]),
    ({"min_match_iou": -0.1}, ["min_match_iou = -0.1 is out of range"]),
    ({"max_unseen_frames": 0}, ["max_unseen_frames = 0 is out of range"]),
    ({"start_zone_frac": 0.9}, ["start_zone_frac = 0.9 is out of range"]),
    ({"count_rule": "everything"}, ["count_rule must be"]),
    ({"min_score": "high"}, ["tracker.min_score: expected a number"]),
], ids=["unknown-key", "score-above-1", "negative-iou", "zero-unseen", "zone-too-wide", "unknown-rule", "string"])
def test_bad_tracker_settings_refuse_the_sub_region_before_anything_is_written(night, overrides, words) -> None:
    from pepperq import pipeline

    captures, store = night
    before = sorted(str(p) for p in store.rglob("*"))
    with pytest.raises(ConfigError) as info:
        pipeline.run_sub_region(captures, DATE, "r01", "s01", store, model="oracle", tracker=overrides)
    for w in words:
        assert w in str(info.value), str(info.value)
    assert sorted(str(p) for p in store.rglob("*")) == before


BAD_TOML = {
    "unknown-top-key": ("colour = 'red'\n", "unknown key(s) ['colour']"),
    "unknown-detector-key": ("[detector]\nthreshold = 0.5\n", "detector: unknown key(s) ['threshold']"),
    "unknown-table": ("[trackr]\nmin_score = 0.5\n", "unknown key(s) ['trackr']"),
    "score-threshold-negative": ("[detector]\nscore_threshold = -0.1\n", "score_threshold = -0.1 is out of range"),
    "min-score-above-1": ("[tracker]\nmin_score = 1.01\n", "min_score = 1.01 is out of range"),
    "stop-zone-too-wide": ("[tracker]\nstop_zone_frac = 0.75\n", "stop_zone_frac = 0.75 is out of range"),
    "forecast-days-zero": ("[labour]\nforecast_days = 0\n", "forecast_days = 0 is out of range"),
    "negative-ripening-days": ("[labour]\ndays_to_ready = {unripe = -3}\n", "days_to_ready.unripe = -3.0 is out"),
    "bool-for-number": ("[labour]\nshift_hours = true\n", "shift_hours: expected a number"),
    "not-toml": ("[tracker\nmin_score = 0.5\n", "not valid TOML"),
}


@pytest.mark.parametrize("text, message", list(BAD_TOML.values()), ids=list(BAD_TOML))
def test_a_bad_farm_config_is_refused_naming_the_file_and_key(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "farm.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_farm_config(path)
    assert str(path) in str(info.value) and message in str(info.value), str(info.value)


def test_the_report_command_refuses_a_bad_farm_config_with_exit_2(night, tmp_path: Path, capsys) -> None:
    from pepperq.cli import main

    _, store = night
    path = tmp_path / "farm.toml"
    path.write_text("[tracker]\nmin_score = 7\n")
    rc = main(["report", "--date", DATE, "--store", str(store), "--out", str(tmp_path / "reports"),
               "--farm-config", str(path), "--pdf", "none"])
    err = capsys.readouterr().err
    assert rc == 2 and str(path) in err and "min_score = 7.0 is out of range" in err, err
    assert not (tmp_path / "reports").exists()
