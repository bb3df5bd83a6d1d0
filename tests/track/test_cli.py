"""The tracking commands, end to end on a tiny synthetic capture folder."""

from __future__ import annotations

import json

import pytest

from pepperq.cli import main
from pepperq.simulate.detections import synthetic_sequence, write_synthetic_capture


@pytest.fixture(scope="module")
def captures(tmp_path_factory):
    root = tmp_path_factory.mktemp("cap")
    for d, date in enumerate(["2026-12-01", "2026-12-02"]):
        for r, row in enumerate(["row-01", "row-02"]):
            seq = synthetic_sequence(num_frames=60, num_fruit=12, speed_px=10, seed=100 * d + r, box_size_px=(40, 50))
            write_synthetic_capture(root, date, row, "sub-01", seq)
    return root


def test_evaluate_counts_prints_the_table_and_writes_json(captures, tmp_path, capsys):
    out = tmp_path / "counts.json"
    assert main(["evaluate-counts", "--captures", str(captures), "--json", str(out), "--mot", "--per-sub-region",
                 "--mot-export", str(tmp_path / "mot")]) == 0
    # The exported files read back into the same metrics through TrackEval's own evaluator.
    from pepperq.evaluate.mot import mot_metrics_official, read_mot_txt

    seq = "2026-12-01_row-01_sub-01"
    gt = read_mot_txt(tmp_path / "mot" / "gt" / seq / "gt" / "gt.txt")
    trk = read_mot_txt(tmp_path / "mot" / "trackers" / "paper" / "data" / f"{seq}.txt")
    official = mot_metrics_official(gt, trk, seq_name=seq, num_frames=60)
    assert official["HOTA"] == pytest.approx(json.loads(out.read_text())["mot"][seq.replace("_", "/")]["HOTA"], abs=1e-6)
    text = capsys.readouterr().out
    assert "combined (Estimated)" in text and "HOTA" in text
    doc = json.loads(out.read_text())
    assert doc["summary"]["gt_total"] > 0
    assert doc["settings"]["detections"] == "gt"


def test_tune_then_evaluate_with_the_tuned_config(captures, tmp_path, capsys):
    tuned = tmp_path / "tuned.json"
    assert main(["tune-tracker", "--captures", str(captures), "--train-split", "row-01", "--grid", "quick",
                 "--json", str(tuned)]) == 0
    doc = json.loads(tuned.read_text())
    assert all(k.endswith("/row-01/sub-01") for k in doc["train_sub_regions"])
    assert main(["evaluate-counts", "--captures", str(captures), "--split", "row-02", "--tracker-json", str(tuned),
                 "--set", "quality_fusion=mean_probs"]) == 0
    assert "combined" in capsys.readouterr().out


def test_compare_trackers_and_sweep(captures, tmp_path, capsys):
    out = tmp_path / "cmp.json"
    assert main(["compare-trackers", "--captures", str(captures), "--detections", "gt-noisy", "--json", str(out)]) == 0
    names = [r["tracker"] for r in json.loads(out.read_text())["trackers"]]
    assert names == ["paper", "sort", "bytetrack", "ocsort"]
    assert main(["frame-rate-sweep", "--captures", str(captures), "--steps", "1", "4", "--no-images"]) == 0
    text = capsys.readouterr().out
    assert "1/4" in text and "compensated" in text


def test_bad_split_and_bad_override_are_reported(captures, capsys):
    assert main(["evaluate-counts", "--captures", str(captures), "--split", "row-99"]) == 2
    assert "row-99" in capsys.readouterr().err
    assert main(["evaluate-counts", "--captures", str(captures), "--set", "min_match_iou=2"]) == 2
    assert "min_match_iou" in capsys.readouterr().err


def test_tuning_pools_several_captures_folders_and_sets_per_quality_limits(captures, tmp_path, capsys):
    other = tmp_path / "farm-b"
    seq = synthetic_sequence(num_frames=60, num_fruit=12, speed_px=10, seed=7, box_size_px=(40, 50))
    write_synthetic_capture(other, "2026-12-03", "row-01", "sub-01", seq)
    tuned = tmp_path / "tuned.json"
    assert main(["tune-tracker", "--captures", str(captures), str(other), "--grid", "quick",
                 "--per-quality-mean-score", "0", "0.5", "--json", str(tuned)]) == 0
    doc = json.loads(tuned.read_text())
    assert len(doc["train_sub_regions"]) == 5 and "2026-12-03/row-01/sub-01" in doc["train_sub_regions"]
    assert len(doc["best_config"]["min_track_mean_score_per_quality"]) == 3
    assert [r["value"] for r in doc["per_quality_mean_score"]] == [0.0, 0.5]
    assert "per-quality track mean-score limits" in capsys.readouterr().out
    # The tuned JSON's per-quality limits load back for evaluation.
    assert main(["evaluate-counts", "--captures", str(other), "--tracker-json", str(tuned)]) == 0


def test_two_captures_folders_with_the_same_sub_region_are_refused(captures, tmp_path, capsys):
    assert main(["evaluate-counts", "--captures", str(captures), str(captures)]) == 2
    err = capsys.readouterr().err
    assert "2026-12-01/row-01/sub-01 is also in" in err and "distinct dates" in err


@pytest.mark.parametrize("command", ["evaluate-counts", "tune-tracker", "compare-trackers", "frame-rate-sweep"])
def test_threads_and_model_reach_the_detector_loader(captures, monkeypatch, capsys, command):
    import pepperq.detect

    seen = {}

    def fake_load_detector(model=None, num_threads=None):
        seen.update(model=model, num_threads=num_threads)
        raise FileNotFoundError(f"{model}: stop here")

    monkeypatch.setattr(pepperq.detect, "load_detector", fake_load_detector)
    assert main([command, "--captures", str(captures), "--detections", "model", "--model", "m.safetensors",
                 "--threads", "1"]) == 2
    assert seen == {"model": "m.safetensors", "num_threads": 1}
    assert "m.safetensors: stop here" in capsys.readouterr().err


def test_every_named_grid_searches_tracker_config_fields_with_valid_values():
    import dataclasses as dc

    from pepperq.config import TrackerConfig
    from pepperq.track.cli import _GRIDS

    fields = {f.name for f in dc.fields(TrackerConfig)}
    for name, grid in _GRIDS.items():
        assert set(grid) <= fields, name
        for key, values in grid.items():
            for v in values:
                TrackerConfig(**{key: v})  # in range, else ConfigError
