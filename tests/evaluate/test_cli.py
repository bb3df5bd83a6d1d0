"""The count-evaluation and tuning commands, end to end on a tiny synthetic capture folder."""

from __future__ import annotations

import json

import pytest

from pepperq.cli import main
from pepperq.config import TrackerConfig
from pepperq.evaluate.counting import evaluate_counts, load_sequences
from pepperq.simulate.detections import synthetic_sequence, write_synthetic_capture
from pepperq.types import QualityClasses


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
    assert main(["evaluate-counts", "--detections", "gt", "--captures", str(captures), "--json", str(out), "--mot", "--per-sub-region",
                 "--mot-export", str(tmp_path / "mot")]) == 0
    # The exported files read back into the same metrics through TrackEval's own evaluator.
    from pepperq.evaluate.mot import mot_metrics_official, read_mot_txt

    seq = "2026-12-01_row-01_sub-01"
    gt = read_mot_txt(tmp_path / "mot" / "gt" / seq / "gt" / "gt.txt")
    trk = read_mot_txt(tmp_path / "mot" / "trackers" / "paper" / "data" / f"{seq}.txt")
    official = mot_metrics_official(gt, trk, seq_name=seq, num_frames=60)
    assert official["HOTA"] == pytest.approx(json.loads(out.read_text())["mot"][seq.replace("_", "/")]["HOTA"], abs=1e-6)
    doc = json.loads(out.read_text())
    # The command's table is the library's on the same detections, sub-region by sub-region.
    lib = evaluate_counts(load_sequences(captures, QualityClasses()), TrackerConfig(), QualityClasses())
    assert {r["key"]: r["estimated"] for r in doc["rows"]} == {r.key: r.estimated for r in lib.rows}
    assert {r["key"]: r["ground_truth"] for r in doc["rows"]} == {r.key: r.ground_truth for r in lib.rows}
    assert doc["summary"]["gt_total"] == sum(r.ground_truth["total"] for r in lib.rows if r.level == "sub_region")
    assert doc["settings"]["detections"] == "gt"
    text = capsys.readouterr().out
    assert f"total count error {doc['summary']['total_error_pct']:.2f} %" in text


def test_tune_then_evaluate_with_the_tuned_config(captures, tmp_path, capsys):
    tuned = tmp_path / "tuned.json"
    assert main(["tune-tracker", "--detections", "gt", "--captures", str(captures), "--split", "row-01", "--grid", "quick",
                 "--json", str(tuned)]) == 0
    doc = json.loads(tuned.read_text())
    assert all(k.endswith("/row-01/sub-01") for k in doc["train_sub_regions"])
    # The best config is the grid point with the lowest objective, and its train table is that point's.
    best = min(doc["results"], key=lambda r: tuple(r["objective"]))
    assert doc["best_config"]["min_match_iou"] == best["params"]["min_match_iou"] in (0.3, 0.5)
    evaluated = tmp_path / "eval.json"
    assert main(["evaluate-counts", "--detections", "gt", "--captures", str(captures), "--split", "row-02", "--tracker-json", str(tuned),
                 "--set", "quality_fusion=mean_probs", "--json", str(evaluated)]) == 0
    used = json.loads(evaluated.read_text())["settings"]["tracker_config"]
    assert used == {**doc["best_config"], "quality_fusion": "mean_probs"}
    assert all("/row-02/" in r["key"] for r in json.loads(evaluated.read_text())["rows"] if r["level"] == "sub_region")


def test_compare_trackers_and_sweep(captures, tmp_path, capsys):
    out = tmp_path / "cmp.json"
    assert main(["compare-trackers", "--captures", str(captures), "--detections", "gt-noisy", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["trackers"]
    assert [r["tracker"] for r in rows] == ["paper", "sort", "bytetrack", "ocsort", "botsort"]
    seqs = load_sequences(captures, QualityClasses(), "gt-noisy")
    for r in rows:  # each row is that tracker's own count on the same detections
        lib = evaluate_counts(seqs, TrackerConfig(), QualityClasses(), tracker=r["tracker"])
        assert r["estimated_total"] == lib.combined.estimated["total"], r["tracker"]
    sweep = tmp_path / "sweep.json"
    assert main(["frame-rate-sweep", "--detections", "gt", "--captures", str(captures), "--steps", "1", "4", "--no-images",
                 "--json", str(sweep)]) == 0
    runs = json.loads(sweep.read_text())["runs"]
    assert [(r["frame_step"], r["variant"]) for r in runs] == [(1, "plain"), (1, "compensated"), (4, "plain"),
                                                               (4, "compensated")]
    # At 1/4 of the rate every sub-region of 60 frames is tracked on 15, with the confirmation length / 4.
    quarter = runs[2]["table"]["settings"]
    assert quarter["frames"] == 4 * 15 and quarter["frame_step"] == 4
    assert quarter["tracker_config"]["motion_compensation"] is False
    assert quarter["tracker_config"]["motion"] == "none"
    # The old switch is read as motion = "phase" (and stored normalised: `motion` alone says what runs).
    assert runs[3]["table"]["settings"]["tracker_config"]["motion"] == "phase"


def test_bad_split_and_bad_override_are_reported(captures, capsys):
    assert main(["evaluate-counts", "--detections", "gt", "--captures", str(captures), "--split", "row-99"]) == 2
    assert "row-99" in capsys.readouterr().err
    assert main(["evaluate-counts", "--detections", "gt", "--captures", str(captures), "--set", "min_match_iou=2"]) == 2
    assert "min_match_iou" in capsys.readouterr().err


def test_tuning_pools_several_captures_folders_and_sets_per_quality_limits(captures, tmp_path, capsys):
    other = tmp_path / "farm-b"
    seq = synthetic_sequence(num_frames=60, num_fruit=12, speed_px=10, seed=7, box_size_px=(40, 50))
    write_synthetic_capture(other, "2026-12-03", "row-01", "sub-01", seq)
    tuned = tmp_path / "tuned.json"
    assert main(["tune-tracker", "--detections", "gt", "--captures", str(captures), str(other), "--grid", "quick",
                 "--per-quality-mean-score", "0", "0.5", "--json", str(tuned)]) == 0
    doc = json.loads(tuned.read_text())
    assert len(doc["train_sub_regions"]) == 5 and "2026-12-03/row-01/sub-01" in doc["train_sub_regions"]
    assert len(doc["best_config"]["min_track_mean_score_per_quality"]) == 3
    assert [r["value"] for r in doc["per_quality_mean_score"]] == [0.0, 0.5]
    assert "per-quality track mean-score limits" in capsys.readouterr().out
    # The tuned JSON's per-quality limits load back for evaluation.
    assert main(["evaluate-counts", "--detections", "gt", "--captures", str(other), "--tracker-json", str(tuned)]) == 0


def test_two_captures_folders_with_the_same_sub_region_are_refused(captures, tmp_path, capsys):
    assert main(["evaluate-counts", "--detections", "gt", "--captures", str(captures), str(captures)]) == 2
    err = capsys.readouterr().err
    assert "2026-12-01/row-01/sub-01 is also in" in err and "distinct dates" in err


@pytest.mark.parametrize("command", ["evaluate-counts", "tune-tracker", "compare-trackers", "frame-rate-sweep"])
@pytest.mark.parametrize("backend", [None, "onnxruntime"], ids=["default-backend", "onnxruntime"])
def test_threads_and_model_reach_the_detector_loader(captures, monkeypatch, capsys, command, backend):
    import pepperq.detect

    if backend == "onnxruntime":
        pytest.importorskip("onnxruntime")
    seen = {}

    def fake_load_detector(model=None, num_threads=None, backend="unset"):
        seen.update(model=model, num_threads=num_threads, backend=backend)
        raise FileNotFoundError(f"{model}: stop here")

    monkeypatch.setattr(pepperq.detect, "load_detector", fake_load_detector)
    extra = ["--backend", backend] if backend else []
    assert main([command, "--captures", str(captures), "--detections", "model", "--model", "m.safetensors",
                 "--threads", "1", *extra]) == 2
    assert seen == {"model": "m.safetensors", "num_threads": 1, "backend": backend or "torch"}
    assert "m.safetensors: stop here" in capsys.readouterr().err


def test_every_named_grid_searches_tracker_config_fields_with_valid_values():
    import dataclasses as dc

    from pepperq.config import TrackerConfig
    from pepperq.evaluate.grids import TUNING_GRIDS as _GRIDS

    fields = {f.name for f in dc.fields(TrackerConfig)}
    for name, grid in _GRIDS.items():
        assert set(grid) <= fields, name
        for key, values in grid.items():
            for v in values:
                TrackerConfig(**{key: v})  # in range, else ConfigError


def test_counting_commands_take_the_crops_classes_from_the_captures(tmp_path):
    """A two-class crop (tomato: unripe / ripe): the classes come from the manifests, not the pepper default."""
    names = ("unripe", "ripe")
    for r, row in enumerate(["row-01", "row-02"]):
        seq = synthetic_sequence(num_frames=60, num_fruit=10, speed_px=10, seed=r, box_size_px=(40, 50),
                                 num_qualities=2)
        write_synthetic_capture(tmp_path / "cap", "2026-12-01", row, "sub-01", seq, quality_names=names)
    out = tmp_path / "counts.json"
    assert main(["evaluate-counts", "--detections", "gt", "--captures", str(tmp_path / "cap"), "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["qualities"] == list(names)
    combined = next(r for r in doc["rows"] if r["level"] == "combined")
    assert set(combined["estimated"]) == {"unripe", "ripe", "total"}
    gt = combined["ground_truth"]
    assert gt["unripe"] + gt["ripe"] == gt["total"] > 0 and gt["unripe"] > 0 and gt["ripe"] > 0
    tuned = tmp_path / "tuned.json"
    assert main(["tune-tracker", "--detections", "gt", "--captures", str(tmp_path / "cap"), "--grid", "quick",
                 "--per-quality-mean-score", "0", "0.5", "--json", str(tuned)]) == 0
    assert len(json.loads(tuned.read_text())["best_config"]["min_track_mean_score_per_quality"]) == 2


def test_a_models_classes_win_over_the_default(captures):
    """With --detections model the qualities are the model's (a stand-in with two classes here)."""
    import argparse

    from pepperq.evaluate.cli import _qualities

    class TwoClassModel:
        qualities = QualityClasses(("unripe", "ripe"))

    args = argparse.Namespace(captures=[captures])
    assert _qualities(args, TwoClassModel()).names == ("unripe", "ripe")
    assert _qualities(args, None).names == QualityClasses().names  # the pepper manifests' own


def test_captures_naming_different_classes_are_refused(tmp_path, capsys):
    seq = synthetic_sequence(num_frames=30, num_fruit=4, speed_px=10, seed=1, num_qualities=2)
    write_synthetic_capture(tmp_path, "2026-12-01", "row-01", "sub-01", seq, quality_names=("unripe", "ripe"))
    seq3 = synthetic_sequence(num_frames=30, num_fruit=4, speed_px=10, seed=2)
    write_synthetic_capture(tmp_path, "2026-12-01", "row-02", "sub-01", seq3)
    assert main(["evaluate-counts", "--detections", "gt", "--captures", str(tmp_path)]) == 2
    assert "differ from" in capsys.readouterr().err


def test_motion_sweep_table_json_and_join(tmp_path, capsys):
    out = tmp_path / "ms.json"
    assert main(["motion-sweep", "--speeds", "1.2", "--fps", "10", "--seeds", "0", "--variants", "plain",
                 "detections", "bytetrack", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    (row,) = doc["rows"]
    assert doc["variants"] == ["plain", "detections", "bytetrack"] and row["truth"] > 10
    for name, n in row["counts"].items():  # the error column is the count against the truth
        assert row["error_pct"][name] == pytest.approx(100.0 * (n - row["truth"]) / row["truth"], abs=0.01)
    # The detection source follows 48 px / frame; without motion the boxes do not overlap.
    assert abs(row["error_pct"]["detections"]) < abs(row["error_pct"]["plain"])
    joined = tmp_path / "joined.json"
    assert main(["motion-sweep", "--from-json", str(out), str(out), "--json", str(joined)]) == 0
    assert len(json.loads(joined.read_text())["rows"]) == 2
    assert "max |err| %" in capsys.readouterr().out
    assert main(["motion-sweep", "--variants", "kalman"]) == 2
    assert "kalman" in capsys.readouterr().err


def test_motion_sweep_set_overrides_the_sweeps_own_settings(tmp_path):
    """--set alone changes one field of the sweep's settings (it once started from the paper's defaults)."""
    import dataclasses

    from pepperq.evaluate.motion_sweep import SWEEP_TRACKER

    out = tmp_path / "ms.json"
    assert main(["motion-sweep", "--speeds", "1.2", "--fps", "10", "--seeds", "0", "--variants", "plain",
                 "--set", "min_score=0.45", "--json", str(out)]) == 0
    got = json.loads(out.read_text())["tracker_config"]
    want = json.loads(json.dumps(dataclasses.asdict(dataclasses.replace(SWEEP_TRACKER, min_score=0.45))))
    assert got == want
