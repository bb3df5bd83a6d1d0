"""``pepperq train --out`` never overwrites an earlier run silently (issue 14).

A second ``train`` into a folder holding a run used to replace its ``best.safetensors`` (a 0.931 model by one
at F1 0.0) and append to its history. Now a new run goes to a numbered folder beside it (``out2``, ``out3``,
as common training CLIs do), and the folder used is printed; ``--exist-ok`` trains into the folder itself
(replacing the run's files, with a fresh history) and ``--resume`` continues the run there.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest

from pepperq.cli import main
from pepperq.config import DetectorConfig
from pepperq.detect.data import load_coco
from pepperq.detect.train import TrainSettings, train_detector
from pepperq.types import QualityClasses
from tests.detect.conftest import write_coco

TINY_ARGS = ["--backbone", "tiny_fpn", "--min-size", "64", "--max-size", "96", "--threads", "1", "--crop", "48",
             "--epochs", "1", "--batch-size", "2", "--val-fraction", "0.34", "--warmup-iters", "1"]
RUN_FILES = ("best.safetensors", "last.safetensors", "model.safetensors", "state.pt", "history.jsonl",
             "import_report.json")


@pytest.fixture
def train_args(tmp_path):
    js = write_coco(tmp_path / "data", n_images=6)

    def args(out: Path, *extra: str) -> list[str]:
        return ["train", "--coco", str(js), "--images", str(tmp_path / "data" / "images"), "--out", str(out),
                *TINY_ARGS, *extra]

    return args


def _digests(run: Path) -> dict[str, str]:
    return {n: hashlib.sha256((run / n).read_bytes()).hexdigest() for n in RUN_FILES}


def test_a_second_train_into_the_same_out_leaves_the_first_run_untouched(tmp_path, train_args, capsys):
    run = tmp_path / "run"
    assert main(train_args(run)) == 0
    before = _digests(run)
    capsys.readouterr()
    assert main(train_args(run, "--seed", "1")) == 0
    assert _digests(run) == before  # best.safetensors, history, ... byte for byte
    assert "run folder " + str(tmp_path / "run2") in capsys.readouterr().err
    assert (tmp_path / "run2" / "model.safetensors").is_file()
    (tmp_path / "run3").mkdir()
    (tmp_path / "run3" / "notes.txt").write_text("mine")  # a folder in the way is skipped, not used
    assert main(train_args(run)) == 0
    assert (tmp_path / "run4" / "model.safetensors").is_file()
    assert (tmp_path / "run3" / "notes.txt").read_text() == "mine" and _digests(run) == before


def test_exist_ok_trains_into_the_folder_with_a_fresh_history(tmp_path, train_args):
    run = tmp_path / "run"
    assert main(train_args(run)) == 0
    old_history = (run / "history.jsonl").read_text()
    assert main(train_args(run, "--exist-ok")) == 0
    assert not (tmp_path / "run2").exists()
    history = [json.loads(x) for x in (run / "history.jsonl").read_text().splitlines()]
    assert len([h for h in history if h["type"] == "val"]) == 1  # not appended to the first run's
    assert old_history.count('"val"') == 1


def test_train_detector_refuses_a_folder_holding_a_run_unless_told_to_overwrite(tmp_path):
    js = write_coco(tmp_path / "data", n_images=2)
    samples, _ = load_coco(js, tmp_path / "data" / "images", QualityClasses())
    cfg = DetectorConfig(variant="parallel", backbone="tiny_fpn", min_size=64, max_size=96)
    settings = TrainSettings(epochs=1, batch_size=2, warmup_iters=1, num_threads=1, crop_px=48)
    run = tmp_path / "run"
    train_detector(samples[:1], samples[1:], cfg, settings, run)
    best = (run / "best.safetensors").read_bytes()
    with pytest.raises(ValueError, match="holds a training run"):
        train_detector(samples[:1], samples[1:], cfg, settings, run)
    assert (run / "best.safetensors").read_bytes() == best
    train_detector(samples[:1], samples[1:], cfg, settings, run, overwrite=True)
