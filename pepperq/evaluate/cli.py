"""Count-evaluation and tracker-tuning commands (they span capture, detect and track, so they live here).

``pepperq evaluate-counts``   the paper's table of tracking results (estimated vs GT per quality)
``pepperq tune-tracker``      grid search of the tracker thresholds on a train split
``pepperq compare-trackers``  the paper's tracker beside SORT, ByteTrack and OC-SORT
``pepperq frame-rate-sweep``  plain vs motion-compensated tracker at 1, 1/2, 1/4, 1/8 of the frame rate
``pepperq motion-sweep``      synthetic parallax rows: each motion source and ByteTrack / BoT-SORT, speeds x fps

Detections come from a model (``model``, the default: the shipped detector unless ``--model``), the
ground truth (``gt``: the tracker alone) or a degraded copy standing in for a detector (``gt-noisy``).
Tracker settings: ``--farm-config farm.toml`` ([tracker] table; ``--config`` is its deprecated spelling),
``--tracker-json`` (the ``best_config`` of a tune-tracker result), then ``--set key=value`` overrides, in
that order.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import tempfile
import tomllib
from pathlib import Path
from typing import Any

from pepperq.argtypes import DeprecatedAlias, positive_int, probability
from pepperq.config import ConfigError, TrackerConfig, from_mapping, load_farm_config
from pepperq.detect.cli import add_backend_option
from pepperq.evaluate import hand_counts_cli
from pepperq.evaluate.grids import TUNING_GRIDS
from pepperq.track.registry import tracker_names
from pepperq.types import QualityClasses


def tracker_config(args: argparse.Namespace, default: TrackerConfig | None = None) -> TrackerConfig:
    """The tracker settings the command runs: ``--farm-config``'s, else ``default`` (the paper's when
    ``None``); ``--tracker-json`` replaces them; ``--set`` overrides single fields of the result."""
    cfg = load_farm_config(args.farm_config).tracker if args.farm_config else (default or TrackerConfig())
    if args.tracker_json:
        path = Path(args.tracker_json)
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise ConfigError(f"{path}: cannot read tracker JSON: {exc}") from None
        table = doc.get("best_config", doc) if isinstance(doc, dict) else doc
        cfg = from_mapping(TrackerConfig, table, str(path))
    if args.set:
        overrides: dict[str, Any] = {}
        for item in args.set:
            if "=" not in item:
                raise ConfigError(f"--set {item!r}: expected key=value")
            key, value = item.split("=", 1)
            try:
                overrides.update(tomllib.loads(f"{key.strip()} = {value.strip()}"))
            except tomllib.TOMLDecodeError:
                overrides[key.strip()] = value.strip()  # a bare string, e.g. quality_fusion=mean_probs
        cfg = from_mapping(TrackerConfig, {**dataclasses.asdict(cfg), **overrides}, "--set")
    return cfg


def _write_json(path: Path | None, doc: Any) -> None:
    if path is None:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".tmp", dir=path.parent)
    with os.fdopen(fd, "w", encoding="utf-8") as fh:
        json.dump(doc, fh, indent=2, default=str)
    os.replace(tmp, path)


def _tracker_options(p: argparse.ArgumentParser, default: str) -> None:
    """The tracker settings options (``--farm-config``, ``--tracker-json``, ``--set``) and ``--json``."""
    p.add_argument("--farm-config", type=Path, default=None,
                   help=f"farm TOML whose [tracker] table to use (default: {default})")
    p.add_argument("--config", dest="farm_config", type=Path, action=DeprecatedAlias, new="--farm-config",
                   help=argparse.SUPPRESS)
    p.add_argument("--tracker-json", type=Path, help="tune-tracker JSON output (its best_config)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a TrackerConfig field")
    p.add_argument("--json", type=Path, help="write the result as JSON here")


def _common(p: argparse.ArgumentParser, split_help: str = "sub-regions to use") -> None:
    p.add_argument("--captures", required=True, type=Path, nargs="+",
                   help="captures folder(s) (<date>/<row>/<sub_region>/); several farms are pooled (distinct dates)")
    p.add_argument("--detections", choices=("model", "gt", "gt-noisy"), default="model",
                   help="whose boxes the tracker counts: 'model' = the detector's (--model, default the shipped "
                        "one), what the nightly run counts; 'gt' = the ground-truth boxes, to measure the tracker "
                        "alone; 'gt-noisy' = a degraded copy of them standing in for a detector (default: model)")
    p.add_argument("--model", default=None,
                   help="with --detections model: a .safetensors file (default: the shipped model)")
    p.add_argument("--detections-cache", type=Path, default=None,
                   help="with --detections model: keep the model's detections here for later runs (default: none, "
                        "detect again)")
    p.add_argument("--threads", type=positive_int, default=None,
                   help="with --detections model: torch threads (default: torch's; 1 is fastest beside another job)")
    add_backend_option(p)
    p.add_argument("--split", dest="split", nargs="*", default=None, metavar="SEL",
                   help=f"{split_help}: dates, row names or key prefixes (date/row[/sub]) (default: all)")
    p.add_argument("--train-split", dest="split", nargs="*", action=DeprecatedAlias, new="--split",
                   help=argparse.SUPPRESS)
    p.add_argument("--seed", type=int, default=0, help="seed of the gt-noisy degradation")
    p.add_argument("--min-visible-fraction", type=probability, default=0.3,
                   help="GT boxes of fruit less visible than this are not detections (and are ignored by "
                   "the MOT metrics)")
    _tracker_options(p, "none, the paper's tracker settings")


def _detector(args: argparse.Namespace):
    """The model of ``--detections model`` (``None`` for the ground-truth sources)."""
    if args.detections != "model":
        return None
    from pepperq.detect import load_detector

    return load_detector(args.model, num_threads=args.threads, backend=args.backend)


def _qualities(args: argparse.Namespace, detector) -> QualityClasses:
    """The crop's quality classes: the model's, else those the captures' manifests name."""
    from pepperq.evaluate.counting import capture_qualities

    return detector.qualities if detector is not None else capture_qualities(args.captures)


def _sequences(args: argparse.Namespace, with_images: bool = False, with_cameras: bool = False):
    """The selected sub-region sequences and their quality classes (see :func:`_qualities`)."""
    from pepperq.capture.manifest import CaptureError
    from pepperq.evaluate.counting import load_sequences, select_sequences

    detector = _detector(args)
    qualities = _qualities(args, detector)
    seqs, where = [], {}
    for folder in args.captures:
        for seq in load_sequences(folder, qualities, args.detections, seed=args.seed, with_images=with_images,
                                  min_visible_fraction=args.min_visible_fraction, detector=detector,
                                  detections_cache=args.detections_cache, with_cameras=with_cameras):
            if seq.ref.key in where:
                raise CaptureError(f"{folder}: sub-region {seq.ref.key} is also in {where[seq.ref.key]}; "
                                   "captures folders evaluated together need distinct dates")
            where[seq.ref.key] = folder
            seqs.append(seq)
    return select_sequences(seqs, args.split), qualities


def _evaluate_counts(args: argparse.Namespace) -> int:
    from pepperq.evaluate.counting import evaluate_counts

    cfg = tracker_config(args)
    seqs, q = _sequences(args, with_images=cfg.motion_needs_images,
                         with_cameras=cfg.needs_odometry)
    table = evaluate_counts(seqs, cfg, q, tracker=args.tracker, frame_step=args.frame_step, with_mot=args.mot,
                            settings={"detections": args.detections, "split": args.split, "seed": args.seed},
                            mot_min_visible_fraction=args.min_visible_fraction, mot_export_dir=args.mot_export)
    levels = ("sub_region", "day", "combined") if args.per_sub_region else ("day", "combined")
    print(table.to_text(levels))
    summ = table.summary()
    print(f"total count error {summ['total_error_pct']:.2f} %, worst quality "
          f"{summ['max_quality_error_pct'] if summ['max_quality_error_pct'] is None else round(summ['max_quality_error_pct'], 2)} %, "
          f"mean |sub-region error| {summ['mean_abs_sub_region_total_error_pct']:.2f} %"
          + (f", HOTA {summ['HOTA']:.2f} MOTA {summ['MOTA']:.2f} IDF1 {summ['IDF1']:.2f}" if "HOTA" in summ else ""))
    _write_json(args.json, table.to_json())
    return 0


def _pct(value: float | None) -> str:
    return "n/a (no such fruit)" if value is None else f"{value:.2f} %"


def _tune(args: argparse.Namespace) -> int:
    from pepperq.evaluate.counting import (DEFAULT_MEAN_SCORE_VALUES, evaluate_counts, tune_mean_score_per_quality,
                                           tune_tracker)

    base = tracker_config(args)
    train, q = _sequences(args)
    best, results = tune_tracker(train, base, q, TUNING_GRIDS[args.grid], workers=args.workers)
    print(f"train split: {len(train)} sub-regions; {len(results)} grid points ({args.grid} grid)")
    print("best 5 (objective = sum |total error| over sub-regions, then sum |per-quality errors|):")
    for r in results[:5]:
        print(f"  {r['objective']}  {r['params']}  total error {r['summary']['total_error_pct']:.2f} %")
    paper = next((r for r in results if all(getattr(TrackerConfig(), k) == v for k, v in r["params"].items())), None)
    if paper:
        print(f"paper defaults: objective {paper['objective']}, total error {paper['summary']['total_error_pct']:.2f} %")
    per_quality = None
    if args.per_quality_mean_score is not None:
        values = args.per_quality_mean_score or DEFAULT_MEAN_SCORE_VALUES
        best, per_quality = tune_mean_score_per_quality(train, best, q, values, level=args.per_quality_level)
        print(f"per-quality track mean-score limits (objective = sum of |error| per {args.per_quality_level}):")
        for name, limit in zip(q.names, best.min_track_mean_score_per_quality):
            r = next(r for r in per_quality if r["value"] == limit)["per_quality"][name]
            print(f"  {name}: {limit:g}  objective {r['objective']}  error {_pct(r['error_pct'])}")
    table = evaluate_counts(train, best, q)
    summ = table.summary()
    print(f"chosen config on the train split: total error {_pct(summ['total_error_pct'])}, per quality "
          + ", ".join(f"{k} {_pct(v)}" for k, v in summ["quality_error_pct"].items()))
    _write_json(args.json, {"train_split": args.split, "train_sub_regions": [s.ref.key for s in train],
                            "captures": [str(c) for c in args.captures],
                            "grid": {k: list(v) for k, v in TUNING_GRIDS[args.grid].items()},
                            "best_config": dataclasses.asdict(best), "train_table": table.to_json(),
                            "results": results, "per_quality_mean_score": per_quality})
    return 0


def _compare(args: argparse.Namespace) -> int:
    from pepperq.evaluate.counting import evaluate_counts

    cfg = tracker_config(args)
    seqs, q = _sequences(args)
    rows = []
    for name in args.trackers:
        table = evaluate_counts(seqs, cfg, q, tracker=name, with_mot=True,
                                mot_min_visible_fraction=args.min_visible_fraction)
        s = table.summary()
        per_frame_ms = 1000.0 * table.settings["tracking_s"] / max(table.settings["frames"], 1)
        rows.append({"tracker": name, **{k: s[k] for k in ("estimated_total", "gt_total", "total_error_pct",
                                                         "max_quality_error_pct",
                                                         "mean_abs_sub_region_total_error_pct", "HOTA", "MOTA",
                                                         "IDF1")}, "ms_per_frame": per_frame_ms,
                     "table": table.to_json()})
    head = (f"{'tracker':<10}{'est':>6}{'gt':>6}{'total err %':>13}{'worst q %':>11}{'mean |sub| %':>14}"
            f"{'HOTA':>8}{'MOTA':>8}{'IDF1':>8}{'ms/frame':>10}")
    print(f"{len(seqs)} sub-regions, detections: {args.detections}")
    print(head)
    print("-" * len(head))
    for r in rows:
        worst = "n/a" if r["max_quality_error_pct"] is None else f"{r['max_quality_error_pct']:.1f}"
        print(f"{r['tracker']:<10}{r['estimated_total']:>6d}{r['gt_total']:>6d}{r['total_error_pct']:>13.2f}"
              f"{worst:>11}{r['mean_abs_sub_region_total_error_pct']:>14.2f}{r['HOTA']:>8.2f}{r['MOTA']:>8.2f}"
              f"{r['IDF1']:>8.2f}{r['ms_per_frame']:>10.3f}")
    _write_json(args.json, {"detections": args.detections, "split": args.split, "trackers": rows})
    return 0


def _per_rate(cfg: TrackerConfig, step: int) -> TrackerConfig:
    """Scale the settings counted in frames that stand for a time span (track confirmation length,
    re-linking gap) to 1/step of the frame rate; gamma thresholds and max_unseen_frames stay."""
    return dataclasses.replace(
        cfg,
        min_track_detections=max(1, math.ceil(cfg.min_track_detections / step)),
        relink_max_gap_frames=math.ceil(cfg.relink_max_gap_frames / step),
        relink_max_overlap_frames=math.ceil(cfg.relink_max_overlap_frames / step),
    )


def _sweep(args: argparse.Namespace) -> int:
    from pepperq.evaluate.counting import evaluate_counts

    cfg = tracker_config(args)
    variants = {
        "plain": dataclasses.replace(cfg, motion="none"),
        "compensated": dataclasses.replace(cfg, motion=cfg.motion if cfg.motion_on else "phase"),
    }
    seqs, q = _sequences(args, with_images=not args.no_images)
    out = []
    print(f"{len(seqs)} sub-regions, detections: {args.detections}, motion from "
          f"{'detections only' if args.no_images else 'images (phase correlation)'}; at 1/N of the rate "
          "min_track_detections, relink_max_gap_frames and relink_max_overlap_frames are divided by N "
          "(same time span)")
    head = f"{'rate':<8}{'variant':<13}{'est':>6}{'gt':>6}{'total err %':>13}{'worst q %':>11}{'mean |sub| %':>14}{'HOTA':>8}"
    print(head)
    print("-" * len(head))
    for step in args.steps:
        for name, c in variants.items():
            c = _per_rate(c, step)
            table = evaluate_counts(seqs, c, q, frame_step=step, with_mot=True,
                                    mot_min_visible_fraction=args.min_visible_fraction)
            s = table.summary()
            worst = "n/a" if s["max_quality_error_pct"] is None else f"{s['max_quality_error_pct']:.1f}"
            print(f"{'1/' + str(step):<8}{name:<13}{s['estimated_total']:>6d}{s['gt_total']:>6d}"
                  f"{s['total_error_pct']:>13.2f}{worst:>11}{s['mean_abs_sub_region_total_error_pct']:>14.2f}"
                  f"{s['HOTA']:>8.2f}")
            out.append({"frame_step": step, "variant": name, "summary": s, "table": table.to_json()})
    _write_json(args.json, {"detections": args.detections, "split": args.split, "images": not args.no_images,
                            "runs": out})
    return 0


def _motion_sweep_table(rows: list[dict], names: list[str]) -> tuple[dict, dict]:
    """Print the sweep's table from its JSON rows; returns (max |error| %, tracker seconds) per column."""
    head = f"{'speed':>6}{'fps':>5}{'truth':>6}" + "".join(f"{n:>11}" for n in names)
    print(head)
    print("-" * len(head))
    for r in rows:
        print(f"{r['speed_fruit_widths_per_frame']:>6.2f}{r['fps']:>5.0f}{r['truth']:>6d}"
              + "".join(f"{r['error_pct'][n]:>+11.1f}" for n in names))
    print("-" * len(head))
    worst = {n: max(abs(r["error_pct"][n]) for r in rows) for n in names}
    secs = {n: round(sum(r["tracker_seconds"][n] for r in rows), 2) for n in names}
    print(f"{'max |err| %':<17}" + "".join(f"{worst[n]:>11.1f}" for n in names))
    print(f"{'tracker s':<17}" + "".join(f"{secs[n]:>11.2f}" for n in names))
    return worst, secs


def _motion_sweep(args: argparse.Namespace) -> int:
    import warnings

    from pepperq.evaluate.motion_sweep import SWEEP_TRACKER, sweep, variants

    if args.from_json:  # the table of earlier runs (e.g. one per frame rate), joined
        docs = []
        for path in args.from_json:
            try:
                docs.append(json.loads(Path(path).read_text(encoding="utf-8")))
            except (OSError, json.JSONDecodeError) as exc:
                raise ConfigError(f"{path}: cannot read a motion-sweep JSON: {exc}") from None
        names = docs[0]["variants"]
        rows = sorted((r for d in docs for r in d["rows"]),
                      key=lambda r: (r["speed_fruit_widths_per_frame"], -r["fps"]))
        worst, secs = _motion_sweep_table(rows, names)
        _write_json(args.json, {**docs[0], "rows": rows, "max_abs_error_pct": worst, "tracker_seconds": secs,
                                "joined_from": [str(p) for p in args.from_json]})
        return 0
    base = tracker_config(args, default=SWEEP_TRACKER)  # --set alone overrides the sweep's own settings
    names = list(args.variants) if args.variants else list(variants(base))
    unknown = sorted(set(names) - set(variants(base)))
    if unknown:
        raise ConfigError(f"--variants: unknown {unknown}; choose from {list(variants(base))}")
    print(f"parallax rows: depths {args.depths} m, fragments {args.fragment_prob:g}, misses {args.miss_prob:g}, "
          f"seeds {args.seeds}; ground-truth boxes; count error % (summed over seeds)")
    doc = {"benchmark": "motion_sweep", "depths_m": args.depths, "fragment_prob": args.fragment_prob,
           "miss_prob": args.miss_prob, "seeds": args.seeds, "tracker_config": dataclasses.asdict(base),
           "variants": names, "rows": []}

    def done(row) -> None:  # each cell is written as soon as it is measured
        doc["rows"].append(row.to_json())
        print(f"{row.speed:>6.2f}{row.fps:>5.0f}{row.truth:>6d}" + "".join(f"{row.error_pct(n):>+11.1f}" for n in names),
              flush=True)
        _write_json(args.json, doc)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the baselines' deprecation chatter
        sweep(args.speeds, args.fps, seeds=tuple(args.seeds), names=tuple(names), base=base, progress=done,
              fragment_prob=args.fragment_prob, miss_prob=args.miss_prob, depths_m=tuple(args.depths))
    worst, secs = _motion_sweep_table(doc["rows"], names)
    _write_json(args.json, {**doc, "max_abs_error_pct": worst, "tracker_seconds": secs})
    return 0


_HAND_COUNTS_PARTS = hand_counts_cli.CliParts(tracker_config, _detector, _qualities, _write_json)


def register(subparsers) -> None:
    p = subparsers.add_parser("evaluate-counts", help="estimated vs ground-truth fruit counts (the paper's table)",
                              description="Track every sub-region and tabulate estimated vs ground-truth counts per "
                              "quality, per sub-region, per day and combined, with percent errors.")
    _common(p)
    p.add_argument("--tracker", default="paper", choices=tracker_names(), help="tracker to count with")
    p.add_argument("--frame-step", type=positive_int, default=1, help="use every N-th frame (N=4: a quarter of the rate)")
    p.add_argument("--mot", action="store_true", help="also compute HOTA / MOTA / IDF1")
    p.add_argument("--mot-export", type=Path, metavar="DIR",
                   help="with --mot: write MOTChallenge gt / tracker files (TrackEval layout) under DIR")
    p.add_argument("--per-sub-region", action="store_true", help="print every sub-region, not only days")
    p.set_defaults(func=_evaluate_counts)
    hand_counts_cli.add_evaluate_options(p, _HAND_COUNTS_PARTS)

    p = subparsers.add_parser("tune-tracker", help="grid-search tracker thresholds on a train split",
                              description="Grid search of gamma_dt, gamma_merge, gamma_bndry and the zones on the "
                              "train split, minimising count error. Never pass the eval split here.")
    _common(p, "sub-regions to tune on (the train split; never the ones you evaluate on)")
    p.add_argument("--grid", choices=sorted(TUNING_GRIDS), default="paper",
                   help="which parameter grid to search (pepperq.evaluate.grids.TUNING_GRIDS)")
    p.add_argument("--per-quality-mean-score", type=probability, nargs="*", default=None, metavar="V",
                   help="after the grid, choose the track mean-score limit per quality class from these values "
                   "(none given: 0, 0.5, 0.6, ..., 0.95)")
    p.add_argument("--per-quality-level", choices=("day", "sub_region", "combined"), default="day",
                   help="with --per-quality-mean-score: sum each quality's |error| per night (default), per "
                   "sub-region, or over the whole split")
    p.add_argument("--workers", type=positive_int, default=1, help="processes evaluating grid points in parallel")
    p.set_defaults(func=_tune)
    hand_counts_cli.add_tune_options(p, _HAND_COUNTS_PARTS)

    p = subparsers.add_parser("compare-trackers", help="paper tracker vs SORT / ByteTrack / OC-SORT",
                              description="Run the paper's tracker and the `trackers` package baselines on the same "
                              "detections; count error and HOTA / MOTA / IDF1 side by side.")
    _common(p)
    p.add_argument("--trackers", nargs="+", default=list(tracker_names()), choices=tracker_names(),
                   help="trackers to run side by side")
    p.set_defaults(func=_compare)

    p = subparsers.add_parser("frame-rate-sweep", help="plain vs motion-compensated tracker at reduced frame rates",
                              description="Count error of the plain and the motion-compensated tracker at 1/N of the "
                              "frame rate (every N-th frame).")
    _common(p)
    p.add_argument("--steps", type=positive_int, nargs="+", default=[1, 2, 4, 8],
                   help="frame steps N: run at 1/N of the frame rate")
    p.add_argument("--no-images", action="store_true",
                   help="estimate motion from the detections only (no image decoding)")
    p.set_defaults(func=_sweep)

    p = subparsers.add_parser("motion-sweep", help="motion sources vs ByteTrack / BoT-SORT on synthetic parallax rows",
                              description="Ground-truth boxes of synthetic rows with parallax (two depths), shake, "
                              "varying speed, a stop and leaf-split fragments; the paper tracker plain and with each "
                              "motion source, and trackers' ByteTrack and BoT-SORT (CMC), at every speed x fps.")
    p.add_argument("--speeds", type=float, nargs="+", default=[0.2, 0.5, 1.0, 1.5],
                   help="fruit widths per frame at the reference depth")
    p.add_argument("--fps", type=float, nargs="+", default=[30.0, 15.0, 10.0, 5.0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--variants", nargs="+", default=None, help="columns (default: all)")
    p.add_argument("--depths", type=float, nargs="+", default=[0.45, 0.6], help="fruit depth layers, m")
    p.add_argument("--fragment-prob", type=float, default=0.1, help="chance a fruit's box is split by a leaf")
    p.add_argument("--miss-prob", type=float, default=0.05)
    _tracker_options(p, "the sweep's own")
    p.add_argument("--from-json", type=Path, nargs="+", metavar="JSON",
                   help="do not run: print (and with --json write) the joined table of earlier runs")
    p.set_defaults(func=_motion_sweep)
