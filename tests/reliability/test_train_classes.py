"""Quality classes against a COCO export's categories, as a user meets them through the ``pepperq`` CLI.

A class with no boxes, or a run with no usable annotation, used to train or evaluate to F1 0.0 and exit 0
(issue 14). Each case here must now end with exit 2 and a message naming the classes on both sides (the
requested or the model's, and the data's categories), or, for names differing only in case, work with a
warning. The category map a model was trained with is stored in it and reused by ``evaluate``/``detect``.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import torch

from pepperq.cli import main
from pepperq.config import DetectorConfig
from pepperq.detect.models import build_model
from pepperq.detect.weights import read_metadata, save_weights
from tests.detect.conftest import write_coco

TINY_ARGS = ["--backbone", "tiny_fpn", "--min-size", "64", "--max-size", "96", "--threads", "1", "--crop", "48",
             "--epochs", "1", "--val-fraction", "0", "--warmup-iters", "1"]


def _renamed(names: dict[str, str]):
    """A write_coco ``extra`` that renames the categories green/mixed/red (ids 1, 2, 3)."""

    def rename(doc: dict) -> None:
        for c in doc["categories"]:
            c["name"] = names.get(c["name"], c["name"])

    return rename


def _data(tmp_path: Path, names: dict[str, str] | None = None) -> tuple[Path, Path]:
    js = write_coco(tmp_path / "data", n_images=4, extra=_renamed(names or {}))
    return js, tmp_path / "data" / "images"


def _train(js: Path, images: Path, out: Path, *extra: str) -> int:
    return main(["train", "--coco", str(js), "--images", str(images), "--out", str(out), *TINY_ARGS, *extra])


def _model_file(tmp_path: Path, qualities: tuple[str, ...]) -> Path:
    """An untrained tiny model of ``qualities`` with no stored category map (as older model files are)."""
    cfg = DetectorConfig(variant="parallel", qualities=qualities, backbone="tiny_fpn", min_size=64, max_size=96)
    torch.manual_seed(0)
    return save_weights(tmp_path / "model.safetensors", build_model(cfg).state_dict(), cfg, {"name": "t"})


# ------------------------------------------------------------------------------------------------ train
def test_train_with_a_misspelt_quality_is_refused_naming_both_sides(tmp_path, capsys):
    js, images = _data(tmp_path)
    run = tmp_path / "run"
    assert _train(js, images, run, "--qualities", "gren,mixed,red") == 2
    err = capsys.readouterr().err
    assert "'gren'" in err and "did you mean 'green'" in err
    assert "['gren', 'mixed', 'red']" in err  # the requested classes
    assert "green (3 annotations)" in err and "mixed (2" in err and "red (3" in err  # the data's categories
    assert not (run / "model.safetensors").exists()


def test_train_on_categories_that_map_to_no_quality_is_refused(tmp_path, capsys):
    js, images = _data(tmp_path, {"green": "Unripe", "mixed": "Turning", "red": "Ripe"})
    run = tmp_path / "run"
    assert _train(js, images, run) == 2
    err = capsys.readouterr().err
    assert "0/8 annotations" in err and "--category-map" in err
    assert "['green', 'mixed', 'red']" in err
    assert "Unripe (3 annotations)" in err and "Ripe (3 annotations)" in err
    assert not (run / "model.safetensors").exists()


def test_category_names_match_qualities_ignoring_case_with_a_warning(tmp_path, caplog):
    js, images = _data(tmp_path, {"green": "Green", "mixed": "MIXED", "red": "Red"})
    run = tmp_path / "run"
    with caplog.at_level(logging.WARNING, logger="pepperq.detect"):
        assert _train(js, images, run) == 0
    assert "category 'Green' taken as quality 'green' (names differ in case only)" in caplog.text
    _, info = read_metadata(run / "model.safetensors")
    assert info["data"]["boxes_per_quality"] == {"green": 3, "mixed": 2, "red": 3}
    assert info["category_map"] == {"Green": "green", "MIXED": "mixed", "Red": "red"}


# --------------------------------------------------------------------------------------------- evaluate
def test_evaluate_and_detect_reuse_the_category_map_stored_in_the_model(tmp_path, capsys):
    js, images = _data(tmp_path, {"green": "Unripe", "mixed": "flower", "red": "Ripe"})
    run = tmp_path / "run"
    assert _train(js, images, run, "--qualities", "ripe,unripe", "--category-map", "Ripe=ripe,Unripe=unripe") == 0
    model = run / "model.safetensors"
    _, info = read_metadata(model)
    assert info["category_map"] == {"Unripe": "unripe", "Ripe": "ripe"}

    out = tmp_path / "eval"  # the same data, no --category-map: the model's map is used
    assert main(["evaluate", "--model", str(model), "--coco", str(js), "--images", str(images), "--out", str(out)]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["num_gt"] == 6 and res["data"]["import"]["boxes_per_quality"] == {"ripe": 3, "unripe": 3}

    det = tmp_path / "det"  # detect --coco gives each quality the COCO file's own category id
    assert main(["detect", "--model", str(model), str(images), "--out", str(det), "--coco", str(js),
                 "--min-score", "0.0", "--no-draw"]) == 0
    results = json.loads((det / "results_coco.json").read_text())
    assert results, "an untrained tiny model with min-score 0 still returns boxes"
    ids = {"unripe": 1, "ripe": 3}  # categories Unripe = 1, flower = 2, Ripe = 3
    assert all(r["category_id"] == ids[r["quality"]] for r in results)


def test_evaluate_with_no_usable_annotation_is_refused_naming_both_sides(tmp_path, capsys):
    js, images = _data(tmp_path, {"green": "Unripe", "mixed": "Turning", "red": "Ripe"})
    model = _model_file(tmp_path, ("green", "mixed", "red"))
    out = tmp_path / "eval"
    rc = main(["evaluate", "--model", str(model), "--coco", str(js), "--images", str(images), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2
    assert "0/8 annotations" in err and "['green', 'mixed', 'red']" in err and "Ripe (3 annotations)" in err
    assert not (out / "results.json").exists()


def test_evaluate_with_a_model_of_other_classes_is_refused(tmp_path, capsys):
    js, images = _data(tmp_path, {"red": "rd"})  # green and mixed match; 'rd' is no class of the model
    model = _model_file(tmp_path, ("green", "mixed", "red"))
    out = tmp_path / "eval"
    rc = main(["evaluate", "--model", str(model), "--coco", str(js), "--images", str(images), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2
    assert "'red'" in err and "did you mean 'rd'" in err and "rd (3 annotations)" in err
    assert not (out / "results.json").exists()
