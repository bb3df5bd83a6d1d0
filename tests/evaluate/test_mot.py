"""MOT metrics: our TrackEval use checked on the TUD sequences shipped inside motmetrics."""

from __future__ import annotations

import os

import numpy as np
import pytest

from pepperq.capture.ground_truth import GroundTruth
from pepperq.config import TrackerConfig
from pepperq.evaluate.mot import gt_to_mot, mot_metrics, mot_metrics_official, read_mot_txt, tracks_to_mot, write_mot_txt
from pepperq.track import PaperTracker
from pepperq.simulate.detections import synthetic_sequence

motmetrics = pytest.importorskip("motmetrics")
DATA = os.path.join(os.path.dirname(motmetrics.__file__), "data")

# Reference values found with three tools (TrackEval, py-motmetrics, trackers.eval), per the issue.
REFERENCE = {
    "TUD-Campus": {"MOTA": 52.65, "IDF1": 55.77, "HOTA": 39.14},
    "TUD-Stadtmitte": {"MOTA": 56.40, "IDF1": 64.46, "HOTA": 39.79},
}


def _load(seq):
    return read_mot_txt(f"{DATA}/{seq}/gt.txt"), read_mot_txt(f"{DATA}/{seq}/test.txt")


@pytest.mark.parametrize("seq", sorted(REFERENCE), ids=sorted(REFERENCE))
def test_in_memory_trackeval_matches_reference(seq):
    gt, trk = _load(seq)
    got = mot_metrics({seq: (gt, trk)})[seq]
    for key, ref in REFERENCE[seq].items():
        assert got[key] == pytest.approx(ref, abs=0.011), key


@pytest.mark.parametrize("seq", sorted(REFERENCE), ids=sorted(REFERENCE))
def test_official_trackeval_on_exported_files_agrees(seq):
    gt, trk = _load(seq)
    official = mot_metrics_official(gt, trk, seq_name=seq)
    ours = mot_metrics({seq: (gt, trk)})[seq]
    for key in ("HOTA", "MOTA", "IDF1", "IDSW", "CLR_FP", "CLR_FN"):
        assert official[key] == pytest.approx(ours[key], abs=1e-6), key


def test_combined_over_sequences_differs_from_each():
    seqs = {s: _load(s) for s in REFERENCE}
    out = mot_metrics(seqs)
    assert set(out) == {*REFERENCE, "COMBINED"}
    lo, hi = sorted(out[s]["MOTA"] for s in REFERENCE)
    assert lo <= out["COMBINED"]["MOTA"] <= hi


def test_write_read_round_trip(tmp_path):
    gt, _ = _load("TUD-Campus")
    path = write_mot_txt(tmp_path / "gt.txt", gt)
    back = read_mot_txt(path)
    np.testing.assert_allclose(back[:, :7], gt[:, :7], atol=0.01)
    (tmp_path / "bad.txt").write_text("1,2,3\n")
    with pytest.raises(ValueError, match="bad.txt:1"):
        read_mot_txt(tmp_path / "bad.txt")


def _gt_from_synthetic(seq):
    frames, ids, boxes = [], [], []
    for f, (d, fid) in enumerate(zip(seq.detections, seq.fruit_ids)):
        m = fid >= 0
        frames.append(np.full(m.sum(), f))
        ids.append(fid[m])
        boxes.append(d.xyxy[m])
    fid = np.concatenate(ids)
    return GroundTruth(
        frame=np.concatenate(frames).astype(np.int32), fruit_id=fid.astype(np.int64),
        xyxy=np.concatenate(boxes), quality=np.array(["green"] * fid.size, object),
        visible_fraction=np.ones(fid.size, np.float32), juvenile=np.zeros(fid.size, bool),
        counts={"green": int(np.unique(fid).size)}, counted_ids=frozenset(np.unique(fid).tolist()),
    )


def test_perfect_tracking_of_gt_boxes_scores_100_and_a_broken_run_less():
    seq = synthetic_sequence(num_frames=60, num_fruit=15, seed=2, box_size_px=(40, 50))
    gt = gt_to_mot(_gt_from_synthetic(seq))
    # Tracker with zones off follows every fruit from its first frame to its last.
    cfg = TrackerConfig(start_zone_frac=0.0, stop_zone_frac=0.0, merge_iou=1.0, boundary_containment=1.0)
    tr = PaperTracker(cfg, frame_size=seq.frame_size)
    for d in seq.detections:
        tr.update(d)
    good = mot_metrics({"s": (gt, tracks_to_mot(tr.finish()))})["s"]
    assert good["MOTA"] == pytest.approx(100.0)
    assert good["IDF1"] == pytest.approx(100.0)
    assert good["HOTA"] > 99.0
    # Relabel every track on every 10th frame: identities break, MOTA stays high, IDF1 / HOTA drop.
    rows = tracks_to_mot(tr.finish())
    rows[:, 1] = rows[:, 1] * 1000 + (rows[:, 0] // 10)
    broken = mot_metrics({"s": (gt, rows)})["s"]
    assert broken["IDSW"] > 0
    assert broken["IDF1"] < 60 and broken["HOTA"] < good["HOTA"] - 20


def test_zero_marked_gt_is_ignored():
    seq = synthetic_sequence(num_frames=20, num_fruit=5, seed=4)
    gt = _gt_from_synthetic(seq)
    rows = gt_to_mot(gt, min_visible_fraction=2.0)  # everything marked ignore
    assert (rows[:, 6] == 0).all()
    out = mot_metrics({"s": (rows, np.zeros((0, 10)))})["s"]
    assert out["num_gt_ids"] == 0
