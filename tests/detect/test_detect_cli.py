"""`pepperq detect`: flags range-checked and inputs checked before a model loads; capture folders; --model oracle."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from pepperq.cli import main
from pepperq.detect.inputs import plan_inputs


@pytest.fixture(scope="module")
def farm(tmp_path_factory):
    """A one-night, one-row, two-sub-region simulated farm with small JPEG frames and ground truth."""
    root = tmp_path_factory.mktemp("farm") / "captures"
    assert main(["simulate", "--out", str(root), "--days", "1", "--rows", "1", "--sub-regions", "2",
                 "--frames", "5", "--size", "160x120"]) == 0
    return root


@pytest.mark.parametrize("flag, value, message", [
    ("--min-score", "5", "argument --min-score: expected a number from 0 to 1, got '5'"),
    ("--min-score", "-0.1", "argument --min-score: expected a number from 0 to 1"),
    ("--min-score", "nan", "argument --min-score: expected a number from 0 to 1"),
    ("--batch-size", "0", "argument --batch-size: expected a whole number >= 1, got '0'"),
    ("--threads", "-2", "argument --threads: expected a whole number >= 1"),
    ("--input-size", "16", "argument --input-size: expected a whole number from 32 to 4096, got '16'"),
    ("--input-size", "320.5", "argument --input-size: expected a whole number from 32 to 4096, got '320.5'"),
    ("--proposals", "0", "argument --proposals: expected a whole number from 1 to 10000, got '0'"),
])
def test_out_of_range_flags_exit_2_naming_the_flag(tmp_path, capsys, flag, value, message):
    img = tmp_path / "a.png"
    cv2.imwrite(str(img), np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(SystemExit) as exit_:
        main(["detect", str(img), "--out", str(tmp_path / "out"), flag, value])
    assert exit_.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_a_text_file_or_an_empty_folder_is_refused_naming_it_before_any_model_loads(tmp_path, capsys):
    notes = tmp_path / "notes.txt"
    notes.write_text("not an image")
    out = tmp_path / "out"
    # A model path that does not exist: the input check must come first, or this would fail on the model.
    assert main(["detect", str(notes), "--out", str(out), "--model", str(tmp_path / "missing.safetensors")]) == 2
    err = capsys.readouterr().err
    assert f"{notes}: not an image" in err and "capture folder" in err
    (tmp_path / "empty").mkdir()
    assert main(["detect", str(tmp_path / "empty"), "--out", str(out)]) == 2
    assert "no images" in capsys.readouterr().err
    assert main(["detect", str(tmp_path / "nope.jpg"), "--out", str(out)]) == 2
    assert "nope.jpg: no such file or folder" in capsys.readouterr().err
    assert not out.exists()


def test_a_corrupt_image_alone_writes_nothing_and_exits_2(tmp_path, capsys):
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"not a jpeg")
    assert main(["detect", str(bad), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert f"skipped {bad}: unreadable image" in err and "nothing written" in err
    assert not (tmp_path / "out").exists()


def test_capture_folders_are_found_at_every_level(farm):
    night = next(farm.iterdir())
    row = next(night.iterdir())
    subs = sorted(row.iterdir())
    for given in (farm, night, row):
        items = plan_inputs([str(given)])
        assert [i.kind for i in items] == ["capture", "capture"] and [i.path for i in items] == subs
    one = plan_inputs([str(subs[0] / "manifest.json")])
    assert one[0].path == subs[0] and one[0].prefix == f"{night.name}_{row.name}_{subs[0].name}"


def test_detect_on_a_capture_folder_with_the_oracle(farm, tmp_path, capsys):
    out = tmp_path / "det"
    assert main(["detect", str(farm), "--out", str(out), "--model", "oracle", "--batch-size", "3"]) == 0
    doc = json.loads((out / "detections.json").read_text())
    assert len(doc["images"]) == 10  # 2 sub-regions x 5 frames, batches never mixing the two
    names = [im["file_name"] for im in doc["images"]]
    assert names[0].endswith("_sub-01_000000.jpg") and names[-1].endswith("_sub-02_000004.jpg")
    assert len(list(out.glob("*_det.jpg"))) == 10
    # The oracle's boxes are the ground truth's: every drawn detection is a GT box of that frame.
    assert doc["annotations"] and all(a["score"] == 1.0 for a in doc["annotations"])
    # A second run does not overwrite the first: it goes to det2, and says so.
    assert main(["detect", str(farm), "--out", str(out), "--model", "oracle", "--no-draw"]) == 0
    assert "output folder" in capsys.readouterr().err and (tmp_path / "det2" / "detections.json").is_file()
    assert len(list(out.glob("*_det.jpg"))) == 10
    # --exist-ok writes into the folder asked for.
    assert main(["detect", str(farm), "--out", str(out), "--model", "oracle", "--no-draw", "--exist-ok"]) == 0
    assert not (tmp_path / "det3").exists()


def test_oracle_on_plain_images_is_refused_saying_why(tmp_path, capsys):
    img = tmp_path / "a.png"
    cv2.imwrite(str(img), np.zeros((8, 8, 3), np.uint8))
    assert main(["detect", str(img), "--out", str(tmp_path / "out"), "--model", "oracle"]) == 2
    err = capsys.readouterr().err
    assert "--model oracle reads the ground truth of capture folders" in err and str(img) in err
    assert not (tmp_path / "out").exists()


def test_a_video_file_and_an_image_folder_with_the_shipped_model(tmp_path, capsys):
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 5, (96, 64))
    for i in range(3):
        writer.write(np.full((64, 96, 3), 40 * i, np.uint8))
    writer.release()
    folder = tmp_path / "frames"
    folder.mkdir()
    cv2.imwrite(str(folder / "a.png"), np.zeros((64, 96, 3), np.uint8))
    (folder / "notes.txt").write_text("beside the frames: not read, not an error")
    out = tmp_path / "det"
    assert main(["detect", str(video), str(folder), "--out", str(out), "--no-draw", "--threads", "1",
                 "--input-size", "320"]) == 0
    doc = json.loads((out / "detections.json").read_text())
    assert [im["file_name"] for im in doc["images"]] == ["clip_000000.jpg", "clip_000001.jpg", "clip_000002.jpg", "a.png"]
    assert doc["model"]["input_size"] == [320, 427]  # the shipped model's 384 / 512, run at 320


def test_a_video_capture_with_the_oracle(tmp_path):
    root = tmp_path / "captures"
    assert main(["simulate", "--out", str(root), "--days", "1", "--rows", "1", "--sub-regions", "1",
                 "--frames", "4", "--size", "160x120", "--video"]) == 0
    out = tmp_path / "det"
    assert main(["detect", str(root), "--out", str(out), "--model", "oracle", "--no-draw"]) == 0
    doc = json.loads((out / "detections.json").read_text())
    assert [im["file_name"][-10:] for im in doc["images"]] == [f"{i:06d}.jpg" for i in range(4)]


def test_a_misspelt_oracle_gets_a_hint(farm, tmp_path, capsys):
    assert main(["detect", str(farm), "--out", str(tmp_path / "out"), "--model", "orcale"]) == 2
    assert "orcale: model file not found; did you mean --model oracle?" in capsys.readouterr().err
    assert main(["detect", str(farm), "--out", str(tmp_path / "out"), "--model", "mine.safetensors"]) == 2
    err = capsys.readouterr().err
    assert "mine.safetensors: model file not found" in err and "oracle" not in err
    assert not (tmp_path / "out").exists()


def test_evaluate_with_the_oracle_says_why_not(tmp_path, capsys):
    assert main(["evaluate", "--model", "oracle", "--coco", "c.json", "--images", str(tmp_path),
                 "--out", str(tmp_path / "ev")]) == 2
    assert "--model oracle is the ground truth itself" in capsys.readouterr().err
    assert not (tmp_path / "ev").exists()
