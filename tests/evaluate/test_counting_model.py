"""Count evaluation on a real detector's detections (pepperq.evaluate.counting.model_detections)."""

import datetime as dt
import os

import numpy as np
import pytest

from pepperq.capture.manifest import SubRegionRef
from pepperq.evaluate.counting import model_detections
from pepperq.types import Detections, QualityClasses
from tests.capture.helpers import make_frames_capture


class IndexDetector:
    """One box per frame whose score encodes the frame index."""

    name, version, qualities = "index", "v1", QualityClasses()

    def __init__(self):
        self.frames_seen = []

    def detect_batch(self, images, frame_indices):
        self.frames_seen += list(frame_indices)
        return [Detections(np.array([[i, 0, i + 5, 5]], np.float32), np.array([i / 100], np.float32),
                           np.array([[0.2, 0.3, 0.5]], np.float32)) for i in frame_indices]


class Exploding(IndexDetector):
    def detect_batch(self, images, frame_indices):
        raise AssertionError("should have been read from the cache")


def test_model_detections_are_frame_aligned_and_cached(tmp_path):
    folder = tmp_path / "cap" / "2026-12-01" / "row-01" / "sub-01"
    manifest = make_frames_capture(folder, n=9)
    (folder / "frames" / "000004.jpg").write_bytes(b"")  # a corrupt frame stays an empty frame
    ref = SubRegionRef(tmp_path / "cap", dt.date(2026, 12, 1), "row-01", "sub-01")
    det = IndexDetector()
    dets = model_detections(ref, manifest, det, num_frames=10, batch_size=4, min_score=0.02, cache_dir=tmp_path / "c")
    assert len(dets) == 10
    assert [len(d) for d in dets] == [0, 0, 1, 1, 0, 1, 1, 1, 1, 0]  # 0,1 below min_score; 4 corrupt; 9 absent
    assert dets[6].xyxy[0, 0] == 6 and dets[6].scores[0] == pytest.approx(0.06)
    assert sorted(det.frames_seen) == [0, 1, 2, 3, 5, 6, 7, 8]
    again = model_detections(ref, manifest, Exploding(), num_frames=10, cache_dir=tmp_path / "c")
    for a, b in zip(dets, again):
        np.testing.assert_array_equal(a.xyxy, b.xyxy)
        np.testing.assert_array_equal(a.quality_probs, b.quality_probs)


def test_cached_detections_of_another_farm_with_the_same_dates_are_not_reused(tmp_path):
    """Two captures folders with the same date/row/sub-region share a cache path; each must get its own."""
    refs = []
    for farm in ("farm-a", "farm-b"):
        folder = tmp_path / farm / "2026-12-01" / "row-01" / "sub-01"
        manifest = make_frames_capture(folder, n=6)
        refs.append((SubRegionRef(tmp_path / farm, dt.date(2026, 12, 1), "row-01", "sub-01"), manifest))
    (ref_a, man_a), (ref_b, man_b) = refs
    model_detections(ref_a, man_a, IndexDetector(), num_frames=6, cache_dir=tmp_path / "c")
    det_b = IndexDetector()
    model_detections(ref_b, man_b, det_b, num_frames=6, cache_dir=tmp_path / "c")
    assert sorted(det_b.frames_seen) == list(range(6))  # recomputed, not farm A's
    model_detections(ref_b, man_b, Exploding(), num_frames=6, cache_dir=tmp_path / "c")  # now farm B's is cached
    st = (ref_b.path / "manifest.json").stat()  # the capture re-written in place (same bytes, a later time)
    os.utime(ref_b.path / "manifest.json", ns=(st.st_atime_ns, st.st_mtime_ns + 2_000_000_000))
    det_again = IndexDetector()
    model_detections(ref_b, man_b, det_again, num_frames=6, cache_dir=tmp_path / "c")
    assert sorted(det_again.frames_seen) == list(range(6))
