"""``--hand-counts`` of ``pepperq evaluate-counts`` and ``pepperq tune-tracker``: the farm's own counts as the truth.

``evaluate-counts --hand-counts --store S`` prints the paper's table from the store's ``count_validation``
view (no captures needed). ``tune-tracker --hand-counts --store S --captures C`` tunes the tracker on the
hand-counted sub-regions' captures with a held-out check (:func:`pepperq.evaluate.hand_counts.tune_on_hand_counts`).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from pepperq.evaluate.grids import TUNING_GRIDS

__all__ = ["CliParts", "add_evaluate_options", "add_tune_options"]


@dataclass(frozen=True)
class CliParts:
    """The helpers of :mod:`pepperq.evaluate.cli` these options share (passed in: no import back into it)."""

    tracker_config: Callable[[argparse.Namespace], Any]
    detector: Callable[[argparse.Namespace], Any]
    qualities: Callable[[argparse.Namespace, Any], Any]
    write_json: Callable[[Path | None, Any], None]


def _store(args: argparse.Namespace):
    from pepperq.store import TrackStore

    if args.store is None:
        raise ValueError("--hand-counts needs --store (the track store holding the hand counts)")
    if not (args.store / "store.json").is_file():
        raise ValueError(f"--store {args.store}: not a pepperq store (no store.json); run a night first")
    return TrackStore(args.store)


def _date(text: str) -> str:
    import datetime as dt

    try:
        return dt.date.fromisoformat(text).isoformat()
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a date (YYYY-MM-DD)") from None


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--hand-counts", action="store_true",
                   help="use the hand counts in --store as the truth (pepperq hand-counts import), not the "
                   "captures' ground truth")
    p.add_argument("--store", type=Path, default=None, help="with --hand-counts: the track store")
    p.add_argument("--dates", nargs="+", default=None, metavar="YYYY-MM-DD", type=_date,
                   help="with --hand-counts: only these nights' hand counts")
    action = p._option_string_actions["--captures"]  # noqa: SLF001 - required only without --hand-counts
    action.required = False


def _dispatch(p: argparse.ArgumentParser, hand_counts: Callable, needs_captures: bool,
              default_grid: str | None = None) -> None:
    original = p.get_default("func")

    def run(args: argparse.Namespace) -> int:
        if default_grid is not None and args.grid is None and not args.hand_counts:
            args.grid = default_grid
        if args.hand_counts:
            if needs_captures and not args.captures:
                p.error("--hand-counts needs --captures (the frames of the hand-counted sub-regions)")
            return hand_counts(args)
        if not args.captures:
            p.error("the following arguments are required: --captures")
        return original(args)

    p.set_defaults(func=run)


def add_evaluate_options(p: argparse.ArgumentParser, parts: CliParts) -> None:
    """Add ``--hand-counts`` / ``--store`` / ``--dates`` to the ``evaluate-counts`` parser."""
    _common(p)
    _dispatch(p, lambda args: _evaluate(args, parts), needs_captures=False)


def add_tune_options(p: argparse.ArgumentParser, parts: CliParts) -> None:
    """Add ``--hand-counts`` and its held-out check to the ``tune-tracker`` parser."""
    _common(p)
    p.add_argument("--hold-out", choices=("sub-region", "night"), default="sub-region",
                   help="with --hand-counts: leave out whole sub-regions (every night of each) or the last nights")
    p.add_argument("--held-out-fraction", type=float, default=0.3,
                   help="with --hand-counts: the share of sub-regions / nights left out of the tuning (default 0.3)")
    # --grid's default depends on --hand-counts: the hand_counts grid with them, the parser's own without.
    default_grid = p.get_default("grid")
    p.set_defaults(grid=None)
    _dispatch(p, lambda args: _tune(args, parts), needs_captures=True, default_grid=default_grid)


def _evaluate(args: argparse.Namespace, parts: CliParts) -> int:
    from pepperq.evaluate.hand_counts import validation_table

    table, groups, unmatched = validation_table(_store(args), args.dates)
    levels = ("sub_region", "day", "combined") if args.per_sub_region else ("day", "combined")
    print("Estimated vs counted by hand (the hand counts stand in the table's GT lines)")
    print(table.to_text(levels))
    for g in groups:
        s = g.summary
        head = f"model {g.model_name or '?'} {g.model_version or ''}, tracker settings {g.tracker_settings_id or 'not recorded'}"
        if s is None:
            print(f"{head}: {len(g.keys)} sub-region(s), none with fruit counted by hand")
            continue
        t = ("" if s.mean_interval_pct is None else
             f" (95 % t-interval {s.mean_interval_pct[0]:+.1f} to {s.mean_interval_pct[1]:+.1f} %)")
        print(f"{head}: {s.n} sub-region(s) compared, total {s.estimated_total} estimated vs {s.hand_total} counted "
              f"({s.total_error_pct:+.2f} %); mean |sub-region error| {s.mean_abs_error_pct:.1f} % "
              f"(95 % bootstrap interval {s.abs_interval_pct[0]:.1f}-{s.abs_interval_pct[1]:.1f} %); "
              f"mean signed error {s.mean_error_pct:+.1f} %{t}")
    if unmatched:
        print(f"{len(unmatched)} hand-counted sub-region(s) without a published estimate, left out: "
              + ", ".join(unmatched[:10]) + (" ..." if len(unmatched) > 10 else ""))
    parts.write_json(args.json, {**table.to_json(), "groups": [
        {"model_name": g.model_name, "model_version": g.model_version, "tracker_settings_id": g.tracker_settings_id,
         "sub_regions": list(g.keys), "summary": g.summary.to_json() if g.summary else None} for g in groups],
        "without_estimate": unmatched})
    return 0


def _score_line(name: str, s: dict) -> str:
    signed = "n/a" if s["total_signed_error_pct"] is None else f"{s['total_signed_error_pct']:+.2f} %"
    mean = s["mean_abs_sub_region_total_error_pct"]
    return (f"  {name:<10}{s['sub_regions']:>4} sub-regions  total {s['estimated_total']} vs {s['hand_total']} by hand "
            f"({signed}); mean |sub-region error| {'n/a' if mean is None else f'{mean:.1f} %'}")


def _tune(args: argparse.Namespace, parts: CliParts) -> int:
    from pepperq.evaluate.counting import DEFAULT_MEAN_SCORE_VALUES, select_sequences
    from pepperq.evaluate.hand_counts import hand_count_sequences, hand_counts_of_store, tune_on_hand_counts

    if len(args.captures) != 1:
        raise ValueError(f"--hand-counts takes one --captures folder (the store's), got {len(args.captures)}")
    if not args.captures[0].is_dir():
        raise ValueError(f"--captures {args.captures[0]}: no such folder (the captures the store's nights ran on)")
    store = _store(args)
    hand = hand_counts_of_store(store, args.dates)
    if not hand:
        raise ValueError(f"--store {args.store}: no hand counts" + (f" for {', '.join(args.dates)}" if args.dates else "")
                         + "; import some with: pepperq hand-counts import FILE.csv --store STORE")
    base = parts.tracker_config(args)
    detector = parts.detector(args)
    qualities = parts.qualities(args, detector)
    seqs = hand_count_sequences(hand, args.captures[0], qualities, args.detections, detector,
                                args.detections_cache, seed=args.seed, min_visible_fraction=args.min_visible_fraction)
    seqs = select_sequences(seqs, args.split)
    grid_name = args.grid or "hand_counts"
    values = None
    if args.per_quality_mean_score is not None:
        values = args.per_quality_mean_score or DEFAULT_MEAN_SCORE_VALUES
    result = tune_on_hand_counts(seqs, base, qualities, TUNING_GRIDS[grid_name], hold_out=args.hold_out,
                                 held_out_fraction=args.held_out_fraction, seed=args.seed,
                                 per_quality_values=values, per_quality_level=args.per_quality_level,
                                 workers=args.workers)
    print(f"{len(seqs)} hand-counted sub-region(s): {len(result['train'])} to tune on, {len(result['held_out'])} "
          f"held out ({args.hold_out}s left out); {result['grid_points']} grid points ({grid_name} grid); "
          "supervision: the hand counts only")
    for when in ("before", "after"):
        print(f"{when} ({'the settings that ran' if when == 'before' else 'tuned on the train split'}):")
        for split in ("train", "held_out"):
            print(_score_line(split.replace("_", "-"), result[when][split]))
    changed = {k: v for k, v in result["best_config"].items() if result["base_config"].get(k) != v}
    print(f"tuned settings (changed): {changed or 'none'}")
    print(f"recommendation: {result['recommendation']}")
    parts.write_json(args.json, {**result, "captures": [str(c) for c in args.captures], "store": str(args.store),
                            "detections": args.detections})
    return 0
