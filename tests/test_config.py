import pytest

import typing

from pepperq.config import (ConfigError, CountRule, DetectorConfig, DetectorVariant, FarmConfig, QualityFusion,
                            TrackerConfig, load_farm_config)


def test_defaults_are_the_papers():
    t = TrackerConfig()
    assert (t.min_match_iou, t.merge_iou, t.boundary_containment) == (0.3, 0.4, 0.5)
    assert (t.start_zone_frac, t.stop_zone_frac, t.max_unseen_frames) == (0.2, 0.15, 3)


def test_load_farm_config(tmp_path):
    p = tmp_path / "farm.toml"
    p.write_text('name = "giru"\n[tracker]\nmin_match_iou = 0.25\nmin_track_mean_score_per_quality = [0.7, 1]\n'
                 '[detector]\nqualities = ["ripe", "unripe"]\n')
    cfg = load_farm_config(p)
    assert cfg.name == "giru" and cfg.tracker.min_match_iou == 0.25 and cfg.detector.qualities == ("ripe", "unripe")
    assert cfg.tracker.min_track_mean_score_per_quality == (0.7, 1.0)
    assert load_farm_config(None) == FarmConfig()


@pytest.mark.parametrize(
    "text, message",
    [
        ("[tracker]\nmin_match_iuo = 0.3\n", "unknown key(s) ['min_match_iuo']"),
        ("[tracker]\nmerge_iou = 1.5\n", "merge_iou = 1.5 is out of range"),
        ("[tracker]\nmax_unseen_frames = 2.5\n", "expected an integer"),
        ("[labour]\nshift_hours = 0\n", "shift_hours = 0.0 is out of range"),
        ("colour = 'red'\n", "unknown key(s) ['colour']"),
        ("[tracker\n", "not valid TOML"),
        ("[tracker]\nmin_track_mean_score_per_quality = ['high', 'low']\n", "expected a list of numbers"),
        ("[tracker]\nmin_track_mean_score_per_quality = [0.5, 2]\n", "min_track_mean_score_per_quality = 2.0 is out"),
        ("[tracker]\nmin_track_mean_score_per_quality = [0.5, 0.6]\n",
         "has 2 values but detector.qualities names 3 (green, mixed, red)"),
        ("[tracker]\ncount_rule = 'centre-line'\n",
         "tracker: count_rule must be 'centre_line' or 'row_position' or 'all_tracks', got 'centre-line'"),
        ("[tracker]\nquality_fusion = 3\n", "tracker: quality_fusion must be 'majority' or 'mean_probs', got 3"),
        ("[detector]\nvariant = 'multi'\n", "detector: variant must be 'parallel' or 'multiclass', got 'multi'"),
    ],
    ids=["typo-key", "range", "type", "labour-range", "top-unknown", "syntax", "per-quality-type", "per-quality-range",
         "per-quality-count", "count-rule", "quality-fusion-type", "variant"],
)
def test_bad_config_names_file_and_key(tmp_path, text, message):
    p = tmp_path / "farm.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_farm_config(p)
    assert str(p) in str(info.value) and message in str(info.value)


def test_missing_config_file(tmp_path):
    with pytest.raises(ConfigError, match="config file not found"):
        load_farm_config(tmp_path / "nope.toml")


@pytest.mark.parametrize(
    "cls, key, options",
    [(TrackerConfig, "count_rule", CountRule), (TrackerConfig, "quality_fusion", QualityFusion),
     (DetectorConfig, "variant", DetectorVariant)],
    ids=["count_rule", "quality_fusion", "variant"],
)
def test_string_options_are_literals_checked_at_construction(cls, key, options):
    assert typing.get_type_hints(cls)[key] == options
    for value in typing.get_args(options):
        assert getattr(cls(**{key: value}), key) == value
    with pytest.raises(ConfigError, match=f"{cls.__name__}: {key} must be"):
        cls(**{key: "nope"})
