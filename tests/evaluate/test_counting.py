"""Count evaluation: tables, detection sources, tuning, on synthetic captures written to disk."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from pepperq.capture.manifest import CaptureError
from pepperq.config import TrackerConfig
from pepperq.evaluate.counting import (
    DetectionNoise,
    count_error_objective,
    degrade_detections,
    evaluate_counts,
    gt_detections,
    load_sequences,
    percent_error,
    run_tracker,
    tune_mean_score_per_quality,
    tune_tracker,
)
from pepperq.simulate.detections import synthetic_sequence, write_synthetic_capture
from pepperq.types import Detections, QualityClasses

Q = QualityClasses()


def write_capture(root, date, row, sub, seed, direction="right_to_left", num_frames=90, num_fruit=20):
    """A synthetic sub-region on disk: manifest + ground truth (no images); returns its true counts."""
    seq = synthetic_sequence(num_frames=num_frames, num_fruit=num_fruit, speed_px=8, seed=seed, direction=direction,
                             box_size_px=(40, 55))
    folder = write_synthetic_capture(root, date, row, sub, seq, direction=direction)
    return json.loads((folder / "ground_truth" / "counts.json").read_text())["counts"]


@pytest.fixture(scope="module")
def captures(tmp_path_factory):
    root = tmp_path_factory.mktemp("captures")
    truth = {}
    for d, date in enumerate(["2026-12-01", "2026-12-02"]):
        for s in range(2):
            truth[(date, s)] = write_capture(root, date, "row-01", f"sub-0{s + 1}", seed=10 * d + s,
                                             direction="right_to_left" if s == 0 else "left_to_right")
    return root, truth


def test_percent_error():
    assert percent_error(11, 10) == pytest.approx(10.0)
    assert percent_error(9, 10) == pytest.approx(10.0)
    assert percent_error(0, 0) == 0.0
    assert percent_error(3, 0) is None


def test_gt_boxes_as_detections_count_nearly_exactly(captures):
    root, truth = captures
    seqs = load_sequences(root, Q, "gt")
    assert len(seqs) == 4
    table = evaluate_counts(seqs, TrackerConfig(), Q, with_mot=True)
    comb = table.combined
    assert comb.ground_truth["total"] == sum(sum(c.values()) for c in truth.values())
    # Random synthetic boxes overlap freely (no occlusion model), so stage 2 may merge a pair.
    assert table.summary()["total_error_pct"] <= 3.0
    assert all(abs(r.signed_error["total"]) <= 1 for r in table.rows if r.level == "sub_region")
    assert table.summary()["HOTA"] > 70
    levels = [r.level for r in table.rows]
    assert levels == ["sub_region"] * 4 + ["day"] * 2 + ["combined"]
    day = [r for r in table.rows if r.level == "day"][0]
    subs = [r for r in table.rows if r.level == "sub_region" and r.key.startswith(day.key)]
    assert day.estimated["total"] == sum(r.estimated["total"] for r in subs)
    text = table.to_text()
    assert "combined (Estimated)" in text and "combined (% error)" in text
    doc = json.loads(json.dumps(table.to_json()))
    assert doc["summary"]["gt_total"] == comb.ground_truth["total"]


def test_gt_detections_align_with_frames(captures):
    root, _ = captures
    (seq, *_) = load_sequences(root, Q, "gt")
    assert len(seq.detections) == 90
    for f in (0, 45, 89):
        rows = seq.ground_truth.frame_rows(f)
        np.testing.assert_allclose(seq.detections[f].xyxy, seq.ground_truth.xyxy[rows])
        names = np.array(Q.names)[seq.detections[f].quality]
        assert names.tolist() == seq.ground_truth.quality[rows].tolist()


def test_degraded_detections_are_deterministic_and_degraded(captures):
    root, _ = captures
    (seq, *_) = load_sequences(root, Q, "gt")
    noise = DetectionNoise(drop_prob=0.2, false_positives_per_frame=0.5)
    a = degrade_detections(seq.detections, (640, 480), noise, seed=1)
    b = degrade_detections(seq.detections, (640, 480), noise, seed=1)
    assert all(np.array_equal(x.xyxy, y.xyxy) for x, y in zip(a, b))
    n_clean = sum(len(d) for d in seq.detections)
    n_true = sum(int((d.scores >= 0.6).sum()) for d in a)
    assert n_true < n_clean  # some dropped
    assert any((d.scores < 0.5).any() for d in a)  # low-score false positives exist
    np.testing.assert_allclose(a[5].quality_probs.sum(axis=1), 1.0, rtol=1e-5)


def test_noisy_detections_count_worse_than_gt_but_tracker_copes(captures):
    root, _ = captures
    clean = evaluate_counts(load_sequences(root, Q, "gt"), TrackerConfig(), Q)
    noisy = evaluate_counts(load_sequences(root, Q, "gt-noisy", seed=3), TrackerConfig(), Q)
    assert count_error_objective(noisy)[0] >= count_error_objective(clean)[0]
    assert noisy.summary()["total_error_pct"] < 30


def test_frame_step_runs_on_fewer_frames(captures):
    root, _ = captures
    (seq, *_) = load_sequences(root, Q, "gt")
    tracks = run_tracker(seq, TrackerConfig(), Q, frame_step=4)
    assert max(t.last_frame for t in tracks) <= (90 - 1) // 4
    with pytest.raises(ValueError, match="frame_step"):
        run_tracker(seq, TrackerConfig(), Q, frame_step=0)


@pytest.mark.parametrize("name", ["sort", "bytetrack", "ocsort"])
def test_baselines_run_through_the_same_evaluation(captures, name):
    root, _ = captures
    table = evaluate_counts(load_sequences(root, Q, "gt", dates=["2026-12-01"]), TrackerConfig(), Q, tracker=name,
                            with_mot=True)
    assert table.settings["tracker"] == name
    # Ground-truth boxes are easy: every baseline counts each sub-region within 2 fruit of the truth
    # (a tracker that lost or duplicated tracks, or a counting rule not applied, is off by far more).
    subs = [r for r in table.rows if r.level == "sub_region"]
    assert len(subs) == 2 and all(abs(r.signed_error["total"]) <= 2 for r in subs), [r.signed_error for r in subs]
    # The table is the baseline's own tracks counted by the shared rule, not the paper tracker's.
    seq = load_sequences(root, Q, "gt", dates=["2026-12-01"])[0]
    from pepperq.track import count_by_quality

    assert subs[0].estimated == count_by_quality(run_tracker(seq, TrackerConfig(), Q, tracker=name), Q)
    assert table.mot["COMBINED"]["HOTA"] > 50


def test_tuning_uses_only_train_and_prefers_lower_error(captures):
    root, _ = captures
    train = load_sequences(root, Q, "gt", dates=["2026-12-01"])
    grid = {"min_match_iou": (0.3, 0.95), "merge_iou": (0.4,)}
    best, results = tune_tracker(train, TrackerConfig(), Q, grid)
    assert len(results) == 2
    assert results[0]["objective"] <= results[1]["objective"]
    # gamma_dt = 0.95 cannot follow jittery motion at 8 px / frame: every frame re-births tracks.
    assert best.min_match_iou == 0.3
    with pytest.raises(ValueError, match="not TrackerConfig fields"):
        tune_tracker(train, TrackerConfig(), Q, {"gamma": (1,)})


def test_parallel_tuning_gives_the_same_results(captures, monkeypatch):
    import pepperq.evaluate.counting as counting

    root, _ = captures
    train = load_sequences(root, Q, "gt")
    grid = {"min_match_iou": (0.3, 0.95), "merge_iou": (0.2, 0.4), "stop_zone_frac": (0.1, 0.15)}
    in_parent = []
    evaluate = counting.evaluate_counts
    monkeypatch.setattr(counting, "evaluate_counts", lambda *a, **k: in_parent.append(1) or evaluate(*a, **k))
    best1, res1 = tune_tracker(train, TrackerConfig(), Q, grid)
    assert len(in_parent) == 8
    best2, res2 = tune_tracker(train, TrackerConfig(), Q, grid, workers=2)
    assert len(in_parent) == 8  # the 8 points of the parallel run were evaluated in the forked workers
    assert best1 == best2
    assert [(r["params"], r["objective"]) for r in res1] == [(r["params"], r["objective"]) for r in res2]


def test_unknown_sources_and_qualities_are_refused(captures, tmp_path):
    root, _ = captures
    with pytest.raises(ValueError, match="detections must be"):
        load_sequences(root, Q, "yolo")
    with pytest.raises(CaptureError, match="no sub-region"):
        (tmp_path / "2026-12-01").mkdir()
        load_sequences(tmp_path, Q, "gt")
    (seq, *_) = load_sequences(root, Q, "gt")
    with pytest.raises(CaptureError, match="unknown"):
        gt_detections(seq.ground_truth, seq.manifest, QualityClasses(("ripe", "unripe")))


def test_empty_sub_region_counts_zero(tmp_path):
    write_capture(tmp_path, "2026-12-01", "row-01", "sub-01", seed=1, num_fruit=0)
    seqs = load_sequences(tmp_path, Q, "gt")
    table = evaluate_counts(seqs, dataclasses.replace(TrackerConfig(), motion_compensation=True), Q)
    assert table.combined.estimated == {"green": 0, "mixed": 0, "red": 0, "total": 0}
    assert table.summary()["total_error_pct"] == 0.0


def _rescored(seq, score_of_quality, ghost_score):
    """``seq`` with every detection scored by its quality and, for its red fruit, a ghost copy 200 px
    above or below (a spurious red track) scored ``ghost_score``."""
    frames = []
    for d in seq.detections:
        q = d.quality_probs.argmax(axis=1)
        scores = np.asarray(score_of_quality, np.float32)[q]
        red = q == 2
        ghost = d.xyxy[red].copy()
        ghost[:, [1, 3]] += np.where(ghost[:, 1:2] < 200, 200.0, -200.0)
        frames.append(Detections(np.concatenate([d.xyxy, ghost]),
                                 np.concatenate([scores, np.full(len(ghost), ghost_score, np.float32)]),
                                 np.concatenate([d.quality_probs, d.quality_probs[red]])))
    return dataclasses.replace(seq, detections=frames)


def test_per_quality_mean_score_tuning_picks_each_qualitys_own_limit(captures):
    root, _ = captures
    # Green fruit score 0.62 (hard to see), red fruit 0.95 beside red ghosts at 0.72: no single limit counts
    # both right; a green limit <= 0.6 and a red one in (0.72, 0.95] count both exactly.
    plain = load_sequences(root, Q, "gt")
    train = [_rescored(s, (0.62, 0.9, 0.95), 0.72) for s in plain]
    base = TrackerConfig(min_track_mean_score=0.8)
    best, results = tune_mean_score_per_quality(train, base, Q, values=(0.0, 0.5, 0.6, 0.7, 0.75, 0.8, 0.9))
    assert len(results) == 7
    # Ties take the value nearest the base limit (0.8): green 0.6, mixed 0.8, red 0.8.
    assert best.min_track_mean_score_per_quality == (0.6, 0.8, 0.8)
    assert dataclasses.replace(best, min_track_mean_score_per_quality=()) == base
    tuned = evaluate_counts(train, best, Q).combined
    single = evaluate_counts(train, base, Q).combined
    assert single.estimated["green"] == 0 < single.ground_truth["green"]
    # As good as on the clean boxes (the tracker's own few errors aside).
    clean = evaluate_counts(plain, TrackerConfig(), Q).combined
    assert tuned.signed_error["green"] == clean.signed_error["green"]
    assert tuned.signed_error["red"] == clean.signed_error["red"]
    assert evaluate_counts(train, TrackerConfig(min_track_mean_score=0.6), Q).combined.signed_error["red"] > 0
    # The exactness the one-run-per-value search rests on: a quality's counts depend only on its own limit.
    for r in results:
        for name in Q.names:
            mixed = [0.0, 0.0, 0.0]
            mixed[Q.names.index(name)] = r["value"]
            table = evaluate_counts(train, dataclasses.replace(base, min_track_mean_score_per_quality=tuple(mixed)), Q)
            assert table.combined.signed_error[name] == r["per_quality"][name]["signed_error"]
    # The default objective sums each night's |error|; "combined" the split's one |error|.
    days = [row for row in evaluate_counts(train, dataclasses.replace(base, min_track_mean_score=0.0), Q).rows
            if row.level == "day"]
    assert results[0]["per_quality"]["red"]["objective"][0] == sum(abs(d.signed_error["red"]) for d in days) > 0
    _, res_c = tune_mean_score_per_quality(train, base, Q, values=(0.0,), level="combined")
    assert res_c[0]["per_quality"]["red"]["objective"][0] == abs(results[0]["per_quality"]["red"]["signed_error"])
    with pytest.raises(ValueError, match="candidate value"):
        tune_mean_score_per_quality(train, base, Q, values=())
    with pytest.raises(ValueError, match="level"):
        tune_mean_score_per_quality(train, base, Q, level="row")
