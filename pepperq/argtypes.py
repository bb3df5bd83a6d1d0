"""Command-line argument types and help shared by every ``pepperq`` sub-command.

argparse calls a ``type=`` function on the flag's text; raising :class:`argparse.ArgumentTypeError` makes it
print ``pepperq <command>: error: argument --flag: <message>`` and exit 2 before anything runs. Using these
everywhere means ``--min-score 5`` or ``--epochs 0`` is refused with the flag named, instead of running and
quietly producing nothing.

Layer 0 (imports nothing of pepperq): each stage's ``cli.py`` uses it.
"""

from __future__ import annotations

import argparse
import copy
import math
import sys
from typing import Any, Callable

__all__ = [
    "DefaultsHelpFormatter",
    "DeprecatedAlias",
    "fraction_below_one",
    "int_in_range",
    "non_negative_float",
    "non_negative_int",
    "positive_float",
    "positive_int",
    "probability",
    "scale_range",
]


def _number(text: str, kind: Callable[[str], Any], what: str):
    try:
        value = kind(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    if isinstance(value, float) and not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return value


def probability(text: str) -> float:
    """A number in [0, 1] (a score threshold, a visible fraction)."""
    v = _number(text, float, "a number from 0 to 1")
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a number from 0 to 1, got {text!r}")
    return v


def fraction_below_one(text: str) -> float:
    """A number in [0, 1) (a share held out: 1 would leave nothing to train on)."""
    v = _number(text, float, "a number from 0 up to (not including) 1")
    if not 0.0 <= v < 1.0:
        raise argparse.ArgumentTypeError(f"expected a number from 0 up to (not including) 1, got {text!r}")
    return v


def positive_float(text: str) -> float:
    """A finite number > 0."""
    v = _number(text, float, "a number > 0")
    if not v > 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return v


def non_negative_float(text: str) -> float:
    """A finite number >= 0."""
    v = _number(text, float, "a number >= 0")
    if not v >= 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return v


def positive_int(text: str) -> int:
    """A whole number >= 1."""
    v = _number(text, int, "a whole number >= 1")
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}")
    return v


def non_negative_int(text: str) -> int:
    """A whole number >= 0."""
    v = _number(text, int, "a whole number >= 0")
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 0, got {text!r}")
    return v


def scale_range(text: str) -> tuple[float, float]:
    """``LO,HI``: a range of scale factors, 0 < LO <= HI <= 8 (``0.7,1.4``; ``1`` alone is ``1,1``)."""
    parts = text.split(",")
    what = "LO,HI with 0 < LO <= HI <= 8, e.g. 0.7,1.4"
    if len(parts) not in (1, 2):
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    lo, hi = (_number(x.strip(), float, what) for x in (parts * 2)[:2])
    if not 0 < lo <= hi <= 8:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return lo, hi


def int_in_range(low: int, high: int) -> Callable[[str], int]:
    """A ``type=`` for a whole number in [low, high]."""

    def parse(text: str) -> int:
        v = _number(text, int, f"a whole number from {low} to {high}")
        if not low <= v <= high:
            raise argparse.ArgumentTypeError(f"expected a whole number from {low} to {high}, got {text!r}")
        return v

    parse.__name__ = f"int_{low}_{high}"
    return parse


class DeprecatedAlias(argparse.Action):
    """A hidden old spelling of a flag: stores into the new flag's ``dest`` and warns once on stderr.

    Use with ``help=argparse.SUPPRESS`` so ``--help`` shows only the new name; existing scripts keep working.
    Give ``new=`` the current spelling (named in the warning).
    """

    def __init__(self, option_strings, dest, new: str, **kwargs) -> None:
        self.new = new
        super().__init__(option_strings, dest, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        print(f"{parser.prog}: warning: {option_string} is deprecated, use {self.new}", file=sys.stderr)
        setattr(namespace, self.dest, values)


class DefaultsHelpFormatter(argparse.HelpFormatter):
    """Appends ``(default: X)`` to every option's help unless the help already names its default.

    On/off switches (``store_true``), counters and hidden options are left alone; a ``None`` default
    reads ``none`` (an option that is off unless given). Options whose ``None`` means something else
    ("the shipped model") say so in their own help, with the word "default".
    """

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "default" in text.lower() or "%(default)" in text or action.default is argparse.SUPPRESS:
            return text
        if isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction, argparse._CountAction,
                               argparse._HelpAction, argparse._VersionAction)):
            return text
        if not action.option_strings and action.nargs not in (argparse.OPTIONAL, argparse.ZERO_OR_MORE):
            return text
        if action.required:
            return text
        default = action.default
        if default is None:
            shown = "none"
        elif isinstance(default, (list, tuple)):
            shown = " ".join(str(v) for v in default) if default else "none"
        else:
            shown = str(default)
        return f"{text} (default: {shown.replace('%', '%%')})".strip()

    def _format_action(self, action: argparse.Action) -> str:
        # argparse prints no help line for an option without help text: give it one holding the default.
        if not action.help and action.option_strings:
            shown = self._get_help_string(action)
            if shown:
                action = copy.copy(action)
                action.help = shown
        return super()._format_action(action)
