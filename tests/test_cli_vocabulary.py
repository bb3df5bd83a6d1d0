"""One vocabulary across the `pepperq` commands: flag names, visible defaults, -v anywhere, range-checked numbers."""

from __future__ import annotations

import argparse
import logging

import pytest

from pepperq.argtypes import DefaultsHelpFormatter, fraction_below_one, int_in_range, positive_float, probability
from pepperq.cli import build_parser, log_level, main
from pepperq.detect.cli import TRAIN_RECIPES, _recipe

COUNTING = ("evaluate-counts", "tune-tracker", "compare-trackers", "frame-rate-sweep")


def _subcommands(parser: argparse.ArgumentParser, prefix: str = ""):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield f"{prefix}{name}", sub
                yield from _subcommands(sub, f"{prefix}{name} ")


def test_every_option_of_every_command_shows_its_default_in_help():
    missing = []
    for name, sub in _subcommands(build_parser()):
        assert isinstance(sub.formatter_class, type) and issubclass(sub.formatter_class, DefaultsHelpFormatter), name
        fmt = sub._get_formatter()
        for action in sub._actions:
            if action.help is argparse.SUPPRESS or action.required or not action.option_strings:
                continue
            if isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction, argparse._HelpAction,
                                   argparse._CountAction)):
                continue
            if "default" not in fmt._get_help_string(action).lower():
                missing.append(f"{name} {action.option_strings[0]}")
    assert not missing, missing
    text = build_parser()._subparsers._group_actions[0].choices["train"].format_help()
    text = " ".join(text.split())  # help lines wrap
    assert "(default: 16)" in text and "(default: 0.1, none below 20 images)" in text  # --epochs, --val-fraction


def test_verbose_works_before_and_after_the_command():
    parser = build_parser()
    before = parser.parse_args(["-v", "report", "--date", "2026-12-01"])
    after = parser.parse_args(["report", "--date", "2026-12-01", "-v"])
    neither = parser.parse_args(["report", "--date", "2026-12-01"])
    assert log_level(before) == log_level(after) == logging.DEBUG
    assert log_level(neither) == logging.INFO


@pytest.mark.parametrize("command", COUNTING)
def test_counting_commands_take_farm_config_and_the_old_spelling_warns(command, tmp_path, capsys):
    parser = build_parser()
    base = [command, "--captures", str(tmp_path)]
    args = parser.parse_args(base + ["--farm-config", "farm.toml", "--split", "row-01"])
    assert str(args.farm_config) == "farm.toml" and args.split == ["row-01"] and args.detections == "model"
    assert capsys.readouterr().err == ""
    old = parser.parse_args(base + ["--config", "old.toml", "--train-split", "row-02"])
    assert str(old.farm_config) == "old.toml" and old.split == ["row-02"]
    err = capsys.readouterr().err
    assert "--config is deprecated, use --farm-config" in err and "--train-split is deprecated, use --split" in err
    help_text = parser._subparsers._group_actions[0].choices[command].format_help()
    assert "--farm-config" in help_text and "--config " not in help_text and "--train-split" not in help_text


def test_deprecated_config_still_reads_the_farm_file(tmp_path, capsys):
    from pepperq.simulate.detections import synthetic_sequence, write_synthetic_capture

    write_synthetic_capture(tmp_path / "cap", "2026-12-01", "row-01", "sub-01",
                            synthetic_sequence(num_frames=30, num_fruit=4, speed_px=10, seed=1))
    bad = tmp_path / "farm.toml"
    bad.write_text("[tracker]\nmin_match_iou = 7\n")
    for flag in ("--farm-config", "--config"):
        assert main(["evaluate-counts", "--detections", "gt", "--captures", str(tmp_path / "cap"), flag,
                     str(bad)]) == 2
        assert "min_match_iou" in capsys.readouterr().err  # the file was read under either spelling


def test_train_recipe_defaults_depend_on_init_and_flags_win():
    def ns(**kw):
        base = {"init": None, "lr": None, "warmup_iters": None, "freeze_backbone_iters": None}
        return argparse.Namespace(**{**base, **kw})

    assert _recipe(ns()) == TRAIN_RECIPES["scratch"]
    assert _recipe(ns(init="shipped")) == TRAIN_RECIPES["fine-tune"]
    assert TRAIN_RECIPES["fine-tune"]["lr"] < 1e-3  # README: 1e-3 made a fine-tuned model forget a rare class
    assert _recipe(ns(init="shipped", lr=5e-4))["lr"] == 5e-4
    help_text = build_parser()._subparsers._group_actions[0].choices["train"].format_help()
    assert "0.002 from scratch, 0.0002 with --init" in " ".join(help_text.split())


@pytest.mark.parametrize("fn, good, bad", [
    (probability, ["0", "1", "0.5"], ["1.01", "-1", "inf", "nan", "x"]),
    (fraction_below_one, ["0", "0.99"], ["1", "-0.1"]),
    (positive_float, ["1e-4"], ["0", "-1", "inf"]),
    (int_in_range(1, 3), ["1", "3"], ["0", "4", "1.5"]),
])
def test_argument_types(fn, good, bad):
    for text in good:
        fn(text)
    for text in bad:
        with pytest.raises(argparse.ArgumentTypeError):
            fn(text)


def test_python_dash_m_pepperq_is_the_pepperq_command():
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-m", "pepperq", "sql"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 2
    assert "pepperq sql: error: give the SQL" in done.stderr
