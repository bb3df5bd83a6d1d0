"""The ``pepperq`` command. Each stage registers its own sub-commands from ``pepperq.<stage>.cli``.

A stage module provides ``register(subparsers)``, adding parsers whose ``func`` takes the parsed
arguments and returns an exit code. Library code never sees the argparse namespace.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import io
import logging
import sys

from pepperq.argtypes import DefaultsHelpFormatter

#: Stage modules that contribute sub-commands, in help order. Count evaluation and tracker tuning span
#: the stages (capture, detect, track), so their commands live in ``evaluate``, the layer above them.
STAGE_MODULES = (
    "pepperq.simulate.cli",
    "pepperq.detect.cli",
    "pepperq.evaluate.cli",
    "pepperq.evaluate.farm_cli",
    "pepperq.store.cli",
    "pepperq.store.hand_counts_cli",
    "pepperq.report.cli",
)


def _pipeline_detectors(model: str | None, num_threads: int | None):
    """The nightly flow's detector factory (``"oracle"`` reads each capture's ground truth): ``pepperq detect``
    gets it from here because the pipeline sits above ``detect`` in the layering."""
    from pepperq.pipeline import make_detector_factory

    return make_detector_factory(model, num_threads)


def _finish_subparsers(parser: argparse.ArgumentParser) -> None:
    """Every sub-command (nested ones too) shows its defaults in --help and takes -v after its name."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                sub.formatter_class = DefaultsHelpFormatter
                if not any("--verbose" in a.option_strings for a in sub._actions):
                    sub.add_argument("-v", "--verbose", dest="sub_verbose", action="count",
                                     default=argparse.SUPPRESS,
                                     help="debug log output (default: info); also accepted before the command")
                _finish_subparsers(sub)


def typed_options(argv: list[str]) -> frozenset[str]:
    """The destinations of the options typed in ``argv`` (``--batch-size 8`` counts even though 8 is the default).

    argparse itself decides: ``argv`` is parsed again by a parser whose every default is "absent", so
    abbreviations, ``--flag=value``, ``--`` and deprecated spellings are read exactly as in the real parse.
    ``argv`` must already have parsed (this parse cannot fail then); its warnings are not printed twice.
    """
    parser = build_parser()
    todo = [parser]
    while todo:
        p = todo.pop()
        p._defaults.clear()  # set_defaults(func=...) and the like: not typed
        for action in p._actions:
            if isinstance(action, argparse._SubParsersAction):
                todo.extend(action.choices.values())
            elif action.dest != argparse.SUPPRESS:
                action.default = argparse.SUPPRESS
    with contextlib.redirect_stderr(io.StringIO()):
        return frozenset(vars(parser.parse_args(argv)))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pepperq",
        description="Count and grade sweet peppers from nightly greenhouse-row captures.",
        formatter_class=DefaultsHelpFormatter,
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="debug log output (default: info)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in STAGE_MODULES:
        importlib.import_module(name).register(sub)
    if "detect" in sub.choices:
        sub.choices["detect"].set_defaults(detector_factory=_pipeline_detectors)
    _finish_subparsers(parser)
    return parser


def log_level(args: argparse.Namespace) -> int:
    """INFO, or DEBUG with ``-v`` given before or after the sub-command (counted together)."""
    return logging.WARNING - 10 * min(args.verbose + getattr(args, "sub_verbose", 0) + 1, 2)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(argv)
    args._typed = typed_options(argv)  # a named recipe yields to options typed (pepperq train --recipe)
    logging.basicConfig(
        level=log_level(args),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
    )
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except (ValueError, FileNotFoundError) as exc:
        print(f"pepperq: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
