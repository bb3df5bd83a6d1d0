"""Hand counts: import with row-by-row checks, the paper's table from them, tuning on them with a held-out check,
and the farm's validation summary (issue 17)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pepperq import pipeline
from pepperq.cli import main
from pepperq.config import TrackerConfig, settings_hash, settings_hash_of_record
from pepperq.evaluate.counting import SubRegionSequence
from pepperq.evaluate.grids import TUNING_GRIDS
from pepperq.evaluate.hand_counts import split_hold_out, validation_table
from pepperq.store import TrackStore
from pepperq.store.hand_counts import HandCountsError, import_hand_counts
from pepperq.store.validation import summarise_validation
from tests.store.captures import make_night

D1, D2 = "2026-12-01", "2026-12-02"
NIGHT = {
    "r01": {"s01": ["red", "green", "red"], "s02": ["mixed", "red"]},
    "r02": {"s01": ["green", "green", "mixed", "red"], "s02": ["red", "red", "green"]},
}
HEADER = "date,row,sub_region,green,mixed,red,who,note\n"


@pytest.fixture(scope="module")
def farm(tmp_path_factory) -> tuple[Path, Path]:
    """Two nights of 4 tiny sub-regions each, counted by the ground-truth oracle (exact counts)."""
    root = tmp_path_factory.mktemp("farm")
    cap, store = root / "cap", root / "store"
    for day in (D1, D2):
        make_night(cap, day, NIGHT, num_frames=40)
        for row, subs in NIGHT.items():
            for sub in subs:
                pipeline.run_sub_region(cap, day, row, sub, store, model="oracle")
    pipeline.refresh_store(store)
    return cap, store


def _csv(path: Path, lines: list[str]) -> Path:
    path.write_text(HEADER + "".join(line + "\n" for line in lines), encoding="utf-8")
    return path


def _fresh_store(farm: tuple[Path, Path], tmp_path: Path) -> Path:
    import shutil

    dest = tmp_path / "store"
    shutil.copytree(farm[1], dest, symlinks=True)
    return dest


def test_table_from_hand_counts_per_quality_sub_region_and_totals(farm, tmp_path: Path, capsys) -> None:
    store = _fresh_store(farm, tmp_path)
    # The oracle counts exactly: r01/s01 is green 1, mixed 0, red 2; the scout counted one red more there.
    csv = _csv(tmp_path / "hc.csv", [f"{D1},r01,s01,1,0,3,anna,", f"{D1},r02,s01,2,1,1,ben,both sides"])
    assert main(["hand-counts", "import", str(csv), "--store", str(store)]) == 0
    table, groups, unmatched = validation_table(TrackStore(store))
    assert unmatched == []
    by_key = {(r.level, r.key): r for r in table.rows}
    r = by_key[("sub_region", f"{D1}/r01/s01")]
    assert r.estimated == {"green": 1, "mixed": 0, "red": 2, "total": 3}
    assert r.ground_truth == {"green": 1, "mixed": 0, "red": 3, "total": 4}
    combined = by_key[("combined", "combined")]
    assert combined.estimated["total"] == 7 and combined.ground_truth["total"] == 8
    # Grouped by the model version and tracker settings that ran (the oracle's version is per capture).
    ran = TrackStore(store).query("SELECT row, model_version, tracker_params FROM runs WHERE date = ?::DATE "
                                  "AND sub_region = 's01' ORDER BY row", [D1]).to_pylist()
    assert [(g.model_name, g.model_version, g.tracker_settings_id) for g in groups] == sorted(
        ("ground-truth-oracle", r["model_version"], settings_hash_of_record(r["tracker_params"])) for r in ran)
    assert all(len(g.tracker_settings_id) == 12 for g in groups)
    by_sub = {g.keys: g.summary for g in groups}
    s = by_sub[(f"{D1}/r01/s01",)]
    assert s.n == 1 and s.mean_abs_error_pct == pytest.approx(25.0) and s.total_error_pct == pytest.approx(-25.0)
    assert by_sub[(f"{D1}/r02/s01",)].mean_abs_error_pct == pytest.approx(0.0)

    out_json = tmp_path / "t.json"
    assert main(["evaluate-counts", "--hand-counts", "--store", str(store), "--per-sub-region",
                 "--json", str(out_json)]) == 0
    out = capsys.readouterr().out
    assert f"{D1}/r01/s01" in out and "combined" in out and "1 sub-region(s) compared" in out
    doc = json.loads(out_json.read_text())
    assert sum(g["summary"]["n"] for g in doc["groups"]) == 2 and doc["without_estimate"] == []
    assert main(["evaluate-counts", "--hand-counts", "--store", str(store), "--dates", D2]) == 2
    assert f"no hand counts for {D2}" in capsys.readouterr().err


def test_no_hand_counts_is_a_clear_error(farm, tmp_path: Path, capsys) -> None:
    assert main(["evaluate-counts", "--hand-counts", "--store", str(farm[1])]) == 2
    assert "no hand counts" in capsys.readouterr().err
    assert main(["evaluate-counts", "--hand-counts", "--store", str(tmp_path / "nothing")]) == 2
    assert "not a pepperq store" in capsys.readouterr().err
    assert main(["evaluate-counts", "--hand-counts"]) == 2
    assert "needs --store" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["evaluate-counts", "--hand-counts", "--store", str(farm[1]), "--dates", "2026-13-01"])
    assert "'2026-13-01' is not a date" in capsys.readouterr().err


def test_bad_rows_unknown_rows_and_dates_are_named_and_nothing_is_written(farm, tmp_path: Path) -> None:
    store = _fresh_store(farm, tmp_path)
    csv = _csv(tmp_path / "bad.csv", [f"{D1},r01,s01,1,0,2,anna,", f"{D1},r09,s01,1,0,2,anna,",
                                      f"2026-11-30,r01,s01,1,0,2,anna,", f"{D1},r01,s02,x,0,2,anna,",
                                      f"{D1},r01,s01,1,0,-1,anna,", f"{D1},r02,s07,1,0,2,anna,"])
    with pytest.raises(HandCountsError) as err:
        import_hand_counts(csv, TrackStore(store))
    text = str(err.value)
    assert "nothing imported" in text
    assert f"{csv}:3" in text and "row 'r09'" in text
    assert f"{csv}:4" in text and "night 2026-11-30 is not in the store" in text
    assert f"{csv}:5" in text and "column 'green'" in text
    assert f"{csv}:6" in text
    assert f"{csv}:7" in text and "sub-region 's07'" in text
    with pytest.raises(ValueError, match="no hand counts"):
        validation_table(TrackStore(store))


def test_reimport_is_idempotent_and_a_correction_replaces_its_sub_region(farm, tmp_path: Path) -> None:
    store = _fresh_store(farm, tmp_path)
    csv = _csv(tmp_path / "hc.csv", [f"{D1},r01,s01,1,0,3,anna,", f"{D1},r02,s01,2,1,1,ben,"])
    assert import_hand_counts(csv, TrackStore(store)).written == [D1]
    assert import_hand_counts(csv, TrackStore(store)).written == []
    _csv(tmp_path / "fix.csv", [f"{D1},r01,s01,1,0,2,anna,recount"])
    import_hand_counts(tmp_path / "fix.csv", TrackStore(store))
    table, _, _ = validation_table(TrackStore(store))
    subs = {r.key: r.ground_truth["total"] for r in table.rows if r.level == "sub_region"}
    assert subs == {f"{D1}/r01/s01": 3, f"{D1}/r02/s01": 4}


def test_tune_on_hand_counts_prints_train_and_held_out_error(farm, tmp_path: Path, capsys) -> None:
    cap, _ = farm
    store = _fresh_store(farm, tmp_path)
    lines = []
    for day in (D1, D2):
        for row, subs in NIGHT.items():
            for sub, quals in subs.items():
                lines.append(f"{day},{row},{sub},{quals.count('green')},{quals.count('mixed')},{quals.count('red')},s,")
    import_hand_counts(_csv(tmp_path / "hc.csv", lines), TrackStore(store))
    # Settings that lose every fruit (no track lives 30 frames): tuning on the hand counts alone must recover.
    out_json = tmp_path / "tune.json"
    assert main(["tune-tracker", "--hand-counts", "--store", str(store), "--captures", str(cap),
                 "--detections", "gt", "--set", "min_track_detections=30", "--hold-out", "sub-region",
                 "--held-out-fraction", "0.5", "--json", str(out_json)]) == 0
    out = capsys.readouterr().out
    assert "held-out" in out and "train" in out and "supervision: the hand counts only" in out
    doc = json.loads(out_json.read_text())
    assert set(doc["train"]).isdisjoint(doc["held_out"]) and len(doc["train"]) + len(doc["held_out"]) == 8
    held_places = {k.split("/", 1)[1] for k in doc["held_out"]}
    assert all(k.split("/", 1)[1] not in held_places for k in doc["train"])  # whole sub-regions left out
    assert doc["before"]["held_out"]["estimated_total"] == 0
    assert doc["after"]["held_out"]["total_error_pct"] == pytest.approx(0.0)
    assert doc["after"]["train"]["total_error_pct"] == pytest.approx(0.0)
    assert doc["recommended_config"]["min_track_detections"] < 30

    assert main(["tune-tracker", "--hand-counts", "--store", str(store), "--captures", str(cap),
                 "--detections", "gt", "--hold-out", "night", "--held-out-fraction", "0.5"]) == 0
    assert "4 held out (nights left out)" in capsys.readouterr().out


def test_tune_on_hand_counts_from_the_shipped_farm_config(farm, tmp_path: Path, capsys) -> None:
    """configs/farm.toml's limits are speed-free (min_track_visible_frac); the hand-counts grid searched the
    frame-counted min_track_detections, and every grid point was refused as setting both."""
    cap, _ = farm
    store = _fresh_store(farm, tmp_path)
    lines = [f"{day},{row},{sub},{q.count('green')},{q.count('mixed')},{q.count('red')},s,"
             for day in (D1, D2) for row, subs in NIGHT.items() for sub, q in subs.items()]
    import_hand_counts(_csv(tmp_path / "hc.csv", lines), TrackStore(store))
    farm_toml = Path(__file__).resolve().parents[2] / "configs" / "farm.toml"
    out_json = tmp_path / "tune.json"
    assert main(["tune-tracker", "--hand-counts", "--store", str(store), "--captures", str(cap), "--detections",
                 "gt", "--farm-config", str(farm_toml), "--held-out-fraction", "0.5", "--json", str(out_json)]) == 0
    best = json.loads(out_json.read_text())["best_config"]
    assert best["min_track_visible_frac"] in TUNING_GRIDS["hand_counts"]["min_track_visible_frac"]
    assert best["min_track_detections"] == 1
    assert best["relink_max_gap_visible_frac"] == 0.45  # the farm's other speed-free limit is kept


def test_a_grid_over_one_form_of_a_limit_turns_the_other_off() -> None:
    from pepperq.evaluate.counting import _base_for_grid

    speed_free = TrackerConfig(min_track_visible_frac=0.15)
    assert _base_for_grid(speed_free, ["min_track_detections"]) == TrackerConfig()
    frames = TrackerConfig(min_track_detections=10)
    assert _base_for_grid(frames, ["min_track_visible_frac"]) == TrackerConfig()
    assert _base_for_grid(frames, ["min_score"]) is frames
    with pytest.raises(ValueError, match="both min_track_visible_frac and min_track_detections"):
        _base_for_grid(TrackerConfig(), ["min_track_visible_frac", "min_track_detections"])


def test_tune_without_captures_or_with_a_missing_capture_is_a_clear_error(farm, tmp_path: Path, capsys) -> None:
    store = _fresh_store(farm, tmp_path)
    import_hand_counts(_csv(tmp_path / "hc.csv", [f"{D1},r01,s01,1,0,2,a,", f"{D1},r01,s02,0,1,1,a,"]),
                       TrackStore(store))
    with pytest.raises(SystemExit):
        main(["tune-tracker", "--hand-counts", "--store", str(store)])
    assert "needs --captures" in capsys.readouterr().err
    assert main(["tune-tracker", "--hand-counts", "--store", str(store), "--captures", str(tmp_path / "none"),
                 "--detections", "gt"]) == 2
    assert "no such folder" in capsys.readouterr().err
    other = tmp_path / "other"
    make_night(other, D1, {"r01": {"s01": ["red"]}}, num_frames=40)  # r01/s02 was not captured here
    assert main(["tune-tracker", "--hand-counts", "--store", str(store), "--captures", str(other),
                 "--detections", "gt"]) == 2
    assert "r01/s02 has no capture" in capsys.readouterr().err


def _seqs(keys: list[tuple[str, str, str]]) -> list[SubRegionSequence]:
    import datetime as dt

    from pepperq.capture.manifest import SubRegionRef

    return [SubRegionSequence(SubRegionRef(Path("/c"), dt.date.fromisoformat(d), r, s), None, None, [])
            for d, r, s in keys]


def test_split_hold_out_leaves_whole_places_or_nights_out() -> None:
    keys = [(d, r, s) for d in (D1, D2) for r in ("r01", "r02") for s in ("s01", "s02", "s03")]
    train, held = split_hold_out(_seqs(keys), "sub-region", 0.34, seed=3)
    held_places = {(x.ref.row, x.ref.sub_region) for x in held}
    assert len(held_places) == 2 and len(held) == 4
    assert not held_places & {(x.ref.row, x.ref.sub_region) for x in train}
    train, held = split_hold_out(_seqs(keys), "night", 0.5)
    assert {x.ref.date.isoformat() for x in held} == {D2} and {x.ref.date.isoformat() for x in train} == {D1}
    with pytest.raises(ValueError, match="at least 2 nights"):
        split_hold_out(_seqs(keys[:3]), "night")
    with pytest.raises(ValueError, match="at least 2 hand-counted sub-regions"):
        split_hold_out(_seqs(keys[:1]), "sub-region")
    with pytest.raises(ValueError, match="--hold-out"):
        split_hold_out(_seqs(keys), "row")


def test_settings_hash_ignores_the_source_and_follows_the_values() -> None:
    cfg = TrackerConfig(min_score=0.4)
    rec = pipeline.TrackerSettings(cfg, "tuned on the farm").record()
    assert settings_hash_of_record(rec) == settings_hash(cfg)
    assert settings_hash_of_record(pipeline.TrackerSettings(cfg, "another source").record()) == settings_hash(cfg)
    assert settings_hash(TrackerConfig()) != settings_hash(cfg)
    assert settings_hash(cfg, "sort") != settings_hash(cfg)
    assert settings_hash_of_record(pipeline.TrackerSettings(cfg, "x", "sort").record()) == settings_hash(cfg, "sort")
    assert settings_hash_of_record(None) == ""


def test_summarise_validation_figures() -> None:
    s = summarise_validation([(11, 10), (9, 10), (20, 20), (5, 0)])
    assert s.n == 3  # the zero hand count carries no relative error
    assert s.mean_abs_error_pct == pytest.approx(20 / 3)
    assert s.mean_error_pct == pytest.approx(0.0)
    assert s.abs_interval_pct[0] <= s.mean_abs_error_pct <= s.abs_interval_pct[1]
    assert s.mean_interval_pct[0] < 0 < s.mean_interval_pct[1]
    assert summarise_validation([(3, 0)]) is None


def test_a_hand_counted_sub_region_whose_run_failed_is_listed_without_estimate(tmp_path: Path, capsys) -> None:
    import datetime as dt

    from tests.report.sim_store import SimFarm, write_night

    store = TrackStore(tmp_path / "store")
    day = dt.date(2026, 12, 1)
    published = write_night(store, SimFarm(), day, failed=[("row-02", "sub-01")])
    g, m, r = published[("row-01", "sub-01")]
    _csv(tmp_path / "hc.csv", [f"{day},row-01,sub-01,{g},{m},{r + 1},a,", f"{day},row-02,sub-01,3,0,4,a,"])
    import_hand_counts(tmp_path / "hc.csv", store)
    table, groups, unmatched = validation_table(store)
    assert unmatched == [f"{day}/row-02/sub-01"]
    assert [r.key for r in table.rows if r.level == "sub_region"] == [f"{day}/row-01/sub-01"]
    assert main(["evaluate-counts", "--hand-counts", "--store", str(store.root)]) == 0
    assert "1 hand-counted sub-region(s) without a published estimate" in capsys.readouterr().out
