"""The ``pepperq`` command. Each stage registers its own sub-commands from ``pepperq.<stage>.cli``.

A stage module provides ``register(subparsers)``, adding parsers whose ``func`` takes the parsed
arguments and returns an exit code. Library code never sees the argparse namespace.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pepperq",
        description="Count and grade sweet peppers from nightly greenhouse-row captures.",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in STAGE_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.WARNING - 10 * min(args.verbose + 1, 2),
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
