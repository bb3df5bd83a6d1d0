"""pepperq.pipeline: one sub-region through frames -> detector -> tracker -> store, and the night's plan."""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import numpy as np
import pytest

from pepperq import pipeline
from pepperq.capture.manifest import CaptureError, SubRegionRef
from pepperq.config import TrackerConfig
from pepperq.store import TrackStore
from pepperq.types import Detections, QualityClasses
from tests.store.captures import QUALITIES, break_manifest, make_capture, make_night

DATE = "2026-12-01"


def ref(captures: Path, row: str = "r01", sr: str = "s01") -> SubRegionRef:
    return SubRegionRef(captures, dt.date.fromisoformat(DATE), row, sr)


class ConstantDetector:
    """A FrameDetector that is not the oracle: one fixed box in every frame (a static false positive)."""

    name, version, qualities = "constant", "1", QualityClasses(QUALITIES)

    def __init__(self) -> None:
        self.calls: list[list[int]] = []

    def detect_batch(self, images, frame_indices):
        self.calls.append(list(frame_indices))
        return [Detections.from_labels(np.array([[60, 50, 76, 66]], np.float32), [1], 3) for _ in images]


class FailingDetector(ConstantDetector):
    def detect_batch(self, images, frame_indices):
        if frame_indices[0] >= 16:
            raise RuntimeError("detector crashed")
        return super().detect_batch(images, frame_indices)


def test_oracle_counts_every_fruit_once(tmp_path: Path) -> None:
    make_capture(tmp_path / "cap" / DATE / "r01" / "s01", ["red", "green", "red", "mixed"], 60,
                 row_offset_m=10.0, length_m=6.0)
    store = TrackStore(tmp_path / "store")
    seen = []
    res = pipeline.process_sub_region(ref(tmp_path / "cap"), pipeline.make_detector_factory("oracle"),
                                      TrackerConfig(), store, batch_size=7, night_run_id="night-1",
                                      progress=lambda done, total: seen.append((done, total)))
    assert res["counts"] == {"green": 1, "mixed": 1, "red": 2, "total": 4}
    assert res["frames_read"] == 60 and res["frames_skipped"] == 0
    assert seen[0] == (7, 60) and seen[-1] == (60, 60)
    store.refresh_views()
    tracks = store.query("SELECT quality_name, position_m, num_detections, counted FROM tracks ORDER BY track_id")
    assert sorted(tracks.column("quality_name").to_pylist()) == ["green", "mixed", "red", "red"]
    pos = np.array(tracks.column("position_m").to_pylist())
    assert ((pos >= 10.0) & (pos <= 16.0)).all() and (np.diff(pos) > 0).all()  # later fruit, further along
    n_det = store.query("SELECT count(*) AS n FROM detections").column("n").to_pylist()[0]
    assert n_det == res["num_detections"] > 0
    run = store.query("SELECT status, model_name, frames_read, night_run_id, tracker_params FROM runs").to_pylist()[0]
    assert run["status"] == "ok" and run["model_name"].startswith("ground-truth-oracle")
    assert run["frames_read"] == 60 and run["night_run_id"] == "night-1"
    assert '"min_match_iou": 0.3' in run["tracker_params"]


def test_any_frame_detector_is_accepted_and_batched(tmp_path: Path) -> None:
    make_capture(tmp_path / "cap" / DATE / "r01" / "s01", ["red"], 40)
    det = ConstantDetector()
    res = pipeline.process_sub_region(ref(tmp_path / "cap"), det, TrackerConfig(), TrackStore(tmp_path / "s"),
                                      batch_size=16)
    assert [len(c) for c in det.calls] == [16, 16, 8]
    assert res["num_detections"] == 40 and res["num_tracks"] == 1


def test_a_sub_region_without_fruit_stores_zero_counts(tmp_path: Path) -> None:
    make_capture(tmp_path / "cap" / DATE / "r01" / "s01", [], 20)
    store = TrackStore(tmp_path / "store")
    res = pipeline.process_sub_region(ref(tmp_path / "cap"), pipeline.make_detector_factory("oracle"),
                                      TrackerConfig(), store)
    assert res["counts"] == {"green": 0, "mixed": 0, "red": 0, "total": 0} and res["num_tracks"] == 0
    got = store.query("SELECT quality_name, count FROM counts ORDER BY quality").to_pylist()
    assert got == [{"quality_name": q, "count": 0} for q in QUALITIES]
    assert store.query("SELECT count(*) AS n FROM detections").column("n").to_pylist() == [0]


def test_corrupt_frames_are_skipped_and_recorded(tmp_path: Path) -> None:
    folder = tmp_path / "cap" / DATE / "r01" / "s01"
    make_capture(folder, ["red", "green"], 50)
    (folder / "frames" / "000003.jpg").write_bytes(b"")
    (folder / "frames" / "000004.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    store = TrackStore(tmp_path / "store")
    res = pipeline.process_sub_region(ref(tmp_path / "cap"), pipeline.make_detector_factory("oracle"),
                                      TrackerConfig(), store)
    assert res["frames_read"] == 48 and res["frames_skipped"] == 2
    run = store.query("SELECT frames_skipped, skip_reasons, skipped_frames FROM runs").to_pylist()[0]
    assert run["frames_skipped"] == 2 and "empty" in run["skip_reasons"] and "000004.jpg" in run["skipped_frames"]


def test_a_failure_is_recorded_and_keeps_the_previous_data(tmp_path: Path) -> None:
    make_capture(tmp_path / "cap" / DATE / "r01" / "s01", ["red", "green"], 50)
    store = TrackStore(tmp_path / "store")
    ok = pipeline.process_sub_region(ref(tmp_path / "cap"), ConstantDetector(), TrackerConfig(), store)
    with pytest.raises(RuntimeError, match="detector crashed"):
        pipeline.process_sub_region(ref(tmp_path / "cap"), FailingDetector(), TrackerConfig(), store,
                                    night_run_id="n2")
    store.refresh_views()
    assert store.query("SELECT DISTINCT run_id FROM tracks").column("run_id").to_pylist() == [ok["run_id"]]
    fail = store.query("SELECT error_type, error, night_run_id FROM failures").to_pylist()
    assert fail[0]["error_type"] == "RuntimeError" and "detector crashed" in fail[0]["error"]
    assert store.query("SELECT status FROM night_runs").column("status").to_pylist() == ["failed"]


def test_plan_night_validates_manifests(tmp_path: Path) -> None:
    make_night(tmp_path / "cap", DATE, num_frames=40)
    break_manifest(tmp_path / "cap" / DATE / "r01" / "s02")
    (tmp_path / "cap" / DATE / "r02" / "bad name").mkdir()
    store = tmp_path / "store"
    plan = pipeline.plan_night(tmp_path / "cap", DATE, store, night_run_id="n1")
    assert [(v["row"], v["sub_region"]) for v in plan["valid"]] == [("r01", "s01"), ("r02", "s01")]
    assert plan["invalid"][0]["sub_region"] == "s02" and "direction" in plan["invalid"][0]["error"]
    assert plan["refused"] and "bad name" in plan["refused"][0]["path"]
    TrackStore(store).refresh_views()
    fails = TrackStore(store).query("SELECT row, sub_region, folder, error FROM failures ORDER BY folder").to_pylist()
    assert [(f["row"], f["sub_region"], f["folder"]) for f in fails] == [("r01", "s02", "r01/s02"),
                                                                         ("r02", None, "r02/bad name")]
    assert "direction" in fails[0]["error"] and "'bad name' is not allowed" in fails[1]["error"]
    only = pipeline.plan_night(tmp_path / "cap", DATE, store, rows=["r02"])
    assert [v["row"] for v in only["valid"]] == ["r02"]


def test_a_missing_night_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(CaptureError, match="no captures for 2026-12-02"):
        pipeline.plan_night(tmp_path, "2026-12-02", tmp_path / "store")


def test_oracle_needs_ground_truth(tmp_path: Path) -> None:
    from tests.capture.helpers import make_frames_capture

    make_frames_capture(tmp_path / "cap" / DATE / "r01" / "s01", n=5)
    with pytest.raises(CaptureError, match="needs ground truth"):
        pipeline.run_sub_region(tmp_path / "cap", DATE, "r01", "s01", tmp_path / "store", model="oracle")


def test_summary_and_prune(tmp_path: Path) -> None:
    expected = make_night(tmp_path / "cap", DATE, num_frames=40)
    store = tmp_path / "store"
    results = [pipeline.run_sub_region(tmp_path / "cap", DATE, r, s, store, model="oracle")
               for r, s in (("r01", "s01"), ("r01", "s02"), ("r02", "s01"))]
    pipeline.refresh_store(store)
    summary = pipeline.summarise_night(store, DATE, "n1", results, [{"row": "r03", "sub_region": "x", "error": "E"}])
    assert summary["status"] == "partial"
    assert {r["row"]: {q: r[q] for q in QUALITIES} for r in summary["rows"]} == expected
    assert Path(summary["reports"][0]).is_file() and (store / "nights" / DATE / "n1.json").is_file()
    import shutil

    shutil.rmtree(tmp_path / "cap" / DATE / "r01" / "s02")
    assert pipeline.prune_removed(store, tmp_path / "cap", DATE, ["r01"]) == [f"{DATE}/r01/s02"]
    assert [k.sub_region for k in TrackStore(store).slices(DATE, "r01")] == ["s01"]


def test_skipped_frames_keep_tracker_frame_numbers_equal_to_the_capture_s(tmp_path: Path) -> None:
    """A corrupt frame is a frame in which nothing was seen: track frame numbers stay capture frame numbers."""
    folder = tmp_path / "cap" / DATE / "r01" / "s01"
    make_capture(folder, ["red"], 40)
    frames = sorted((folder / "frames").iterdir())
    frames[5].write_bytes(b"")  # zero-byte frame 5
    frames[6].unlink()  # gap at 6
    store = TrackStore(tmp_path / "store")
    det = ConstantDetector()
    res = pipeline.process_sub_region(ref(tmp_path / "cap"), det, TrackerConfig(start_zone_frac=0.0),
                                      store, batch_size=4, night_run_id="night-1")
    assert res["frames_read"] == 38 and res["frames_skipped"] == 1 and res["frames_missing"] == 1
    store.refresh_views()
    seen = store.query("SELECT DISTINCT frame FROM detections ORDER BY frame").column("frame").to_pylist()
    assert seen == [i for i in range(40) if i not in (5, 6)]
    tracks = store.query("SELECT first_frame, last_frame FROM tracks ORDER BY track_id").to_pylist()
    # The constant box is matched in every frame it is seen; the 2-frame hole is shorter than the 3 the paper
    # allows, so one track spans the whole capture and ends on the capture's last frame number.
    assert tracks == [{"first_frame": 0, "last_frame": 39}]


def test_summary_reports_come_from_the_report_stage_and_a_failing_one_falls_back_to_a_table(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    make_capture(tmp_path / "cap" / DATE / "r01" / "s01", ["red", "green"], 60)
    store = tmp_path / "store"
    results = [pipeline.run_sub_region(tmp_path / "cap", DATE, "r01", "s01", store, model="oracle")]
    pipeline.refresh_store(store)
    summary = pipeline.summarise_night(store, DATE, "n1", results, [])
    assert "report_error" not in summary and summary["status"] == "complete"
    assert summary["report_dir"] == str(store / "reports" / DATE)
    assert Path(summary["reports"][0]).name == "index.html" and summary["report_markdown"]
    assert all(Path(p).is_file() for p in summary["reports"])

    def broken_report(*args, **kwargs):
        raise RuntimeError("report stage broke")

    monkeypatch.setattr(pipeline, "build_night_reports", broken_report)
    fallback = pipeline.summarise_night(store, DATE, "n2", results, [], out_dir=tmp_path / "out")
    assert fallback["report_error"] == "RuntimeError: report stage broke"
    assert fallback["reports"] == [str(tmp_path / "out" / DATE / "summary.md")]
    assert Path(fallback["reports"][0]).read_text(encoding="utf-8") == fallback["summary_markdown"]
    assert "| r01 |" in fallback["summary_markdown"] and "report_markdown" not in fallback


def test_pipeline_imports_the_report_stage_but_never_prefect() -> None:
    import subprocess
    import sys

    code = ("import sys, pepperq.pipeline; "
            "assert 'pepperq.report' in sys.modules; "
            "bad = sorted(m for m in sys.modules if m == 'prefect' or m.startswith('prefect.')); "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


# --------------------------------------------------------------------------------------------- one loop, any tracker
@pytest.fixture(scope="module")
def small_farm(tmp_path_factory) -> Path:
    """A small simulated farm: 1 night, 2 rows of 2 sub-regions, 48 frames each (fruit cross the centre line)."""
    from pepperq.simulate import FarmSpec
    from pepperq.simulate.writer import simulate_farm

    out = tmp_path_factory.mktemp("farm")
    simulate_farm(out, FarmSpec(seed=5, start_date=dt.date.fromisoformat(DATE), days=1, rows=("row-01", "row-02"),
                                sub_regions_per_row=2, frames_per_sub_region=48, frame_rate_hz=15.0, speed_m_s=0.2,
                                foliage=("sparse",), frame_size=(160, 120), fruit_per_m=30.0))
    return out


def _nightly_tracks(captures: Path, store_root: Path, **kw) -> tuple[dict, dict]:
    """Counts and (track id, first, last frame, counted) per sub-region key, through pipeline.run_sub_region."""
    counts = {}
    for sr in pipeline.plan_night(captures, DATE, store_root)["valid"]:
        res = pipeline.run_sub_region(captures, DATE, sr["row"], sr["sub_region"], store_root, model="oracle", **kw)
        counts[res["key"]] = res["counts"]
    store = TrackStore(store_root)
    store.refresh_views()
    rows = store.query("SELECT row, sub_region, track_id, first_frame, last_frame, counted FROM tracks "
                       "ORDER BY row, sub_region, track_id").to_pylist()
    tracks: dict[str, list] = {}
    for r in rows:
        tracks.setdefault(f"{DATE}/{r['row']}/{r['sub_region']}", []).append(
            (r["track_id"], r["first_frame"], r["last_frame"], r["counted"]))
    return counts, tracks


@pytest.mark.parametrize("tracker_name", ["paper", "bytetrack"], ids=["paper", "bytetrack"])
def test_the_nightly_run_and_the_count_evaluation_share_one_tracking_loop(small_farm, tmp_path, tracker_name):
    """The figures the README quotes (evaluate) are the farm's (nightly): same counts and tracks per sub-region."""
    from pepperq.evaluate.counting import evaluate_counts, load_sequences, run_tracker

    q = QualityClasses()
    nightly_counts, nightly_tracks = _nightly_tracks(small_farm, tmp_path / "store", tracker_name=tracker_name)
    cfg = pipeline.resolve_tracker_settings("oracle").config
    seqs = load_sequences(small_farm, q, "gt", min_visible_fraction=pipeline.ORACLE_MIN_VISIBLE_FRACTION)
    table = evaluate_counts(seqs, cfg, q, tracker=tracker_name)
    evaluated = {r.key: r.estimated for r in table.rows if r.level == "sub_region"}
    assert len(evaluated) == 4 and sum(c["total"] for c in evaluated.values()) > 4
    assert evaluated == nightly_counts
    for seq in seqs:
        tracks = run_tracker(seq, cfg, q, tracker=tracker_name)
        assert [(t.track_id, t.first_frame, t.last_frame, t.counted) for t in tracks] == nightly_tracks[seq.ref.key]


def test_a_night_counted_with_another_tracker_records_it(small_farm, tmp_path):
    import json

    from pepperq.evaluate.counting import load_sequences, run_tracker

    def recorded(store_root: Path) -> dict:
        (run,) = TrackStore(store_root).query("SELECT tracker_params FROM runs").to_pylist()
        return json.loads(run["tracker_params"])

    res = pipeline.run_sub_region(small_farm, DATE, "row-01", "sub-01", tmp_path / "bt", model="oracle",
                                  tracker_name="bytetrack", publish=True)
    pipeline.run_sub_region(small_farm, DATE, "row-01", "sub-01", tmp_path / "paper", model="oracle")
    params = recorded(tmp_path / "bt")
    assert params["tracker_name"] == "bytetrack"
    # The paper tracker's record is as it always was (TrackerConfig values and their source only).
    paper_params = recorded(tmp_path / "paper")
    assert "tracker_name" not in paper_params and paper_params.pop("settings_source")
    assert TrackerConfig(**paper_params) == pipeline.resolve_tracker_settings("oracle").config
    assert params["min_match_iou"] == pipeline.ORACLE_TRACKER["min_match_iou"]  # the settings stay recorded too
    # ByteTrack really ran: its track count is its own, not the paper tracker's.
    seq = next(s for s in load_sequences(small_farm, QualityClasses(), "gt", min_visible_fraction=0.3)
               if s.ref.key.endswith("row-01/sub-01"))
    cfg = pipeline.resolve_tracker_settings("oracle").config
    assert res["num_tracks"] == len(run_tracker(seq, cfg, QualityClasses(), tracker="bytetrack"))
    assert res["num_tracks"] != len(run_tracker(seq, cfg, QualityClasses(), tracker="paper"))


def test_an_unknown_tracker_is_refused_naming_the_known_ones(small_farm, tmp_path):
    with pytest.raises(ValueError, match=r"unknown tracker 'kalman'.*paper, sort, bytetrack, ocsort"):
        pipeline.run_sub_region(small_farm, DATE, "row-01", "sub-01", tmp_path / "store", model="oracle",
                                tracker_name="kalman")
    with pytest.raises(ValueError, match="registered trackers: paper"):
        pipeline.process_sub_region(SubRegionRef(small_farm, dt.date.fromisoformat(DATE), "row-01", "sub-01"),
                                    pipeline.make_detector_factory("oracle"), TrackerConfig(),
                                    TrackStore(tmp_path / "store"), tracker_name="kalman")
    assert not (tmp_path / "store").exists() or not any((tmp_path / "store").rglob("*.parquet"))


def test_the_detector_backend_reaches_the_model(small_farm, tmp_path, monkeypatch):
    """run_sub_region(detector_backend=...) (the flows' --detector-backend) runs the backbone in ONNX Runtime:
    its export lands in the cache, and the night's counts and detections are those of eager PyTorch."""
    from pepperq.detect.inference import DEFAULT_MODEL_PATH

    if not DEFAULT_MODEL_PATH.is_file():
        pytest.skip("the shipped model is missing from this checkout")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    pipeline._load_model.cache_clear()  # a detector loaded by another test would not look at this cache
    got = {backend: pipeline.run_sub_region(small_farm, DATE, "row-01", "sub-01", tmp_path / backend, model=None,
                                            detector_threads=1, detector_backend=backend)
           for backend in ("torch", "onnxruntime")}
    pipeline._load_model.cache_clear()
    assert len(list((tmp_path / "cache" / "pepperq" / "onnx").glob("*.onnx"))) == 1
    assert got["torch"]["counts"]["total"] > 0
    assert got["onnxruntime"]["counts"] == got["torch"]["counts"]
    assert got["onnxruntime"]["num_detections"] == got["torch"]["num_detections"]
