"""``pepperq simulate`` end to end on a tiny farm, and the in-memory farm iterator."""

from __future__ import annotations

import json

from pepperq.cli import main
from pepperq.simulate import FarmSpec, iter_farm_frames


def test_cli_writes_captures_counts_preview_and_coco(tmp_path, capsys):
    out = tmp_path / "cap"
    rc = main([
        "simulate", "--out", str(out), "--start-date", "2026-11-01", "--days", "2", "--rows", "2",
        "--sub-regions", "1", "--frames", "6", "--size", "96x72", "--foliage", "dense,sparse",
        "--preview", "--coco", str(tmp_path / "coco"), "--coco-rows", "row-02", "--coco-every", "3",
    ])
    assert rc == 0
    text = capsys.readouterr().out
    lines = [ln for ln in text.splitlines() if ln.startswith("2026-11-0")]
    assert len(lines) == 4  # 2 nights x 2 rows x 1 sub-region
    first = lines[0].split()
    counts = json.loads((out / "2026-11-01" / "row-01" / "sub-01" / "ground_truth" / "counts.json").read_text())
    assert first[:4] == ["2026-11-01", "row-01", "sub-01", "dense"]
    assert int(first[-1]) == counts["total"]
    assert (out / "preview.png").is_file()
    doc = json.loads((tmp_path / "coco" / "annotations.json").read_text())
    assert {i["row"] for i in doc["images"]} == {"row-02"} and len(doc["images"]) == 2 * 2


def test_cli_rejects_bad_foliage(tmp_path, capsys):
    assert main(["simulate", "--out", str(tmp_path), "--foliage", "jungle"]) == 2
    assert "foliage" in capsys.readouterr().err


def test_iter_farm_frames_selects_rows_and_frames():
    import datetime as dt

    spec = FarmSpec(start_date=dt.date(2026, 11, 1), days=1, rows=("a", "b"), sub_regions_per_row=2,
                    frames_per_sub_region=5, frame_size=(64, 48))
    got = [(r.row, r.sub_region, i) for r, i, _img, _t in iter_farm_frames(spec, rows=["b"], every_nth_frame=2)]
    assert got == [("b", s, i) for s in ("sub-01", "sub-02") for i in (0, 2, 4)]


def test_preview_from_spec_shows_each_foliage_level(tmp_path):
    import datetime as dt

    import cv2

    from pepperq.simulate import render_preview

    spec = FarmSpec(start_date=dt.date(2026, 11, 1), days=2, rows=("row-01",), sub_regions_per_row=1,
                    frames_per_sub_region=6, frame_size=(96, 72), foliage=("dense", "sparse"))
    png = render_preview(spec, tmp_path / "sheet.png", frames_per_capture=2, tile_width=96)
    sheet = cv2.imread(str(png))
    # Two captures (one per foliage level) x two frames, 96x72 tiles with a 4 px gutter.
    assert sheet.shape[:2] == (2 * (72 + 4), 2 * (96 + 4))


def test_cli_motion_writes_renderer2_capture_with_odometry(tmp_path, capsys):
    from pepperq.capture.manifest import load_manifest
    from pepperq.capture.odometry import load_odometry
    from pepperq.simulate.camera import FRUIT_WIDTH_M

    out = tmp_path / "cap"
    rc = main(["simulate", "--out", str(out), "--start-date", "2026-11-01", "--days", "1", "--rows", "1",
               "--sub-regions", "1", "--size", "96x72", "--fps", "10", "--speed-fw", "1.0", "--sub-region-m", "0.77",
               "--depth", "--shake", "0"])
    assert rc == 0
    sub = out / "2026-11-01" / "row-01" / "sub-01"
    m = load_manifest(sub)
    assert m.num_frames == 10  # 0.77 m / (1 fruit width of 0.077 m per frame)
    odo = load_odometry(sub, m)
    assert (odo.x_m[-1] - odo.x_m[0]) / 9 == __import__("pytest").approx(FRUIT_WIDTH_M, rel=0.35)
    counts = json.loads((sub / "ground_truth" / "counts.json").read_text())
    assert counts["renderer"] == 2 and counts["motion"]["shake"] == 0.0
    assert counts["speed_m_s"] == __import__("pytest").approx(FRUIT_WIDTH_M * 10)


def test_cli_motion_rejects_bad_values(tmp_path, capsys):
    assert main(["simulate", "--out", str(tmp_path / "a"), "--speed-fw", "9"]) == 2
    assert "MotionSpec.speed_fw_per_frame must be a number in [0.01, 3], got 9.0" in capsys.readouterr().err
    assert main(["simulate", "--out", str(tmp_path / "b"), "--frames", "5", "--sub-region-m", "1"]) == 2
    assert "--frames or --sub-region-m" in capsys.readouterr().err
    assert main(["simulate", "--out", str(tmp_path / "c"), "--speed", "0.2", "--speed-fw", "1.0"]) == 2
    assert "--speed (m/s) or --speed-fw" in capsys.readouterr().err
    assert not (tmp_path / "c").exists()
