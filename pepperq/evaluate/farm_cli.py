"""The farm's own truth, as commands: frames to label, and the models the farm promotes.

``pepperq select-frames``   pick frames worth labelling from a night; write them with the model's pre-labels
                            (COCO, CVAT for images 1.1, Label Studio); see :mod:`pepperq.evaluate.select_frames`
``pepperq models list``     the models the farm has used, which one counts now, and the promotion history
``pepperq models promote``  make a model the farm's, after checking its classes and its evaluation on the
                            farm's held-out labelled frames against the current one
``pepperq models rollback`` return to the model promoted before

They load and evaluate detectors (``detect``) and read captures and the store, so they live in
``evaluate``, above those stages. The registry itself is :mod:`pepperq.store.models_registry`.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from pepperq.store.errors import StoreError

__all__ = ["register"]


def register(subparsers) -> None:
    _register_select(subparsers)
    _register_models(subparsers)


# ------------------------------------------------------------------------------------------------ select-frames
def _register_select(subparsers) -> None:
    p = subparsers.add_parser(
        "select-frames", help="pick frames worth labelling from a night, with the model's boxes as pre-labels",
        description="Pick frames worth labelling from one night (spread over rows, sub-regions and foliage, no "
                    "near-duplicates, the model's unsure frames first) and write them with the current model's "
                    "boxes as pre-labels: annotations.json (COCO; CVAT and Roboflow import it too), "
                    "cvat_annotations.xml (CVAT for images 1.1), label_studio_tasks.json + label_studio_config.xml "
                    "(Label Studio, boxes as predictions), selection.json (why each frame). Correct the boxes, "
                    "export COCO, then: pepperq train --init ... and pepperq evaluate.")
    p.add_argument("--captures", required=True, type=Path, help="capture root (<captures>/<date>/<row>/<sub_region>/)")
    p.add_argument("--date", required=True, help="the night, YYYY-MM-DD")
    p.add_argument("--n", type=int, default=25, help="frames to pick (default 25)")
    p.add_argument("--out", required=True, type=Path, help="folder to write (new or empty; --overwrite replaces it)")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it holds files")
    p.add_argument("--model", default=None,
                   help="the current model, a .safetensors file (default: the store's promoted model with --store, "
                        "else the shipped one)")
    p.add_argument("--store", type=Path, default=None, help="track store whose promoted model is the current one")
    p.add_argument("--rows", nargs="*", default=None, help="only these rows (default all)")
    p.add_argument("--stride", type=int, default=5, help="every N-th frame is a candidate (default 5)")
    p.add_argument("--min-gap", type=int, default=15, help="picks of one sub-region at least N frames apart (15)")
    p.add_argument("--duplicate-distance", type=float, default=0.25,
                   help="thumbnails closer than this (0..2) are near-duplicates (default 0.25)")
    p.add_argument("--threshold", type=float, default=None,
                   help="score threshold of the pre-labels, and where uncertainty is measured (default: the "
                        "tracker min_score tuned for the model, else 0.5)")
    p.add_argument("--seed", type=int, default=0, help="tie-break seed (same night, model and seed: same frames)")
    p.add_argument("--threads", type=int, default=None, help="torch threads")
    p.add_argument("--label-studio-prefix", default="/data/local-files/?d=",
                   help="prefix of the image URLs in the Label Studio tasks (default: Label Studio's local files, "
                        "with LABEL_STUDIO_LOCAL_FILES_DOCUMENT_ROOT = the --out folder)")
    p.set_defaults(func=_select)


def _current_model(model: str | None, store: Path | None) -> str | None:
    if model is not None or store is None:
        return model
    from pepperq.store.models_registry import ModelRegistry

    path = ModelRegistry(store).current_model_path()
    return None if path is None else str(path)


def _load(model: str | None, threads: int | None):
    """The detector of a model file, or a clear error naming the file."""
    from pepperq.detect import load_detector

    try:
        return load_detector(model, num_threads=threads)
    except (ValueError, FileNotFoundError, OSError) as exc:
        raise ValueError(f"model {model or 'shipped'}: the file does not load as a pepperq detector: {exc}") from None


def model_tracker_table(model: str | None) -> dict | None:
    """The tracker settings recorded for a model in its own config (``<weights>.json``; the shipped card), or None."""
    from pepperq.detect.inference import DEFAULT_MODEL_PATH

    card = (DEFAULT_MODEL_PATH if model is None else Path(model)).with_suffix(".json")
    try:
        doc = json.loads(card.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    table = doc.get("tracker") if isinstance(doc, dict) else None
    return table if isinstance(table, dict) else None


def tuned_min_score(model: str | None) -> float:
    """The counting score threshold tuned for the model (its tracker ``min_score``), else the paper's 0.5."""
    table = model_tracker_table(model) or {}
    value = table.get("min_score", 0.5)
    return float(value) if isinstance(value, (int, float)) and 0 < value < 1 else 0.5


def _select(args: argparse.Namespace) -> int:
    from pepperq.evaluate.select_frames import SelectionSettings, select_frames, write_selection
    if args.out.exists() and any(args.out.iterdir()):
        if not args.overwrite:
            print(f"pepperq: error: --out {args.out} holds files already; give another folder or --overwrite",
                  file=sys.stderr)
            return 2
        shutil.rmtree(args.out)
    try:
        model = _current_model(args.model, args.store)
    except StoreError as exc:
        print(f"pepperq: error: {exc}", file=sys.stderr)
        return 2
    det = _load(model, args.threads)
    threshold = args.threshold if args.threshold is not None else tuned_min_score(model)
    settings = SelectionSettings(n=args.n, stride=args.stride, min_gap_frames=args.min_gap,
                                 duplicate_distance=args.duplicate_distance, threshold=threshold, seed=args.seed)
    picks, seen = select_frames(args.captures, args.date, det, settings, args.rows)
    name = f"{det.name}@{det.version}"
    files = write_selection(picks, args.out, det.qualities.names, settings, name, seen, args.label_studio_prefix)
    boxes = sum(int((c.detections.scores >= threshold).sum()) for c in picks)
    print(f"{len(picks)} of {seen} candidate frames picked from {args.date} ({boxes} pre-labels by {name}, "
          f"score >= {threshold:g}) -> {args.out}")
    for kind, path in files.items():
        print(f"  {kind}: {path}")
    return 0


# ------------------------------------------------------------------------------------------------ models
def _register_models(subparsers) -> None:
    p = subparsers.add_parser("models", help="the farm's models: list, promote, roll back",
                              description="The models the farm has used (the store's models table) and which "
                                          "one counts: the scheduled flow uses the promoted model and the "
                                          "tracker settings tuned for it unless given --model.")
    sub = p.add_subparsers(dest="models_command", metavar="ACTION", required=True)
    ls = sub.add_parser("list", help="the farm's models, the current one and the history")
    ls.add_argument("--store", required=True, type=Path)
    ls.add_argument("--json", action="store_true", help="print JSON")
    ls.set_defaults(func=_list)

    pr = sub.add_parser("promote", help="make a model the farm's (refused if it evaluates worse than the current one)")
    pr.add_argument("model", help="the .safetensors model file to promote")
    pr.add_argument("--store", required=True, type=Path)
    pr.add_argument("--coco", default=None, help="the farm's held-out labelled frames (COCO json) to compare on")
    pr.add_argument("--images", default=None, help="folder the --coco file names are relative to")
    pr.add_argument("--category-map", default="", help="category=quality pairs of the --coco export")
    pr.add_argument("--farm-config", default=None, help="farm TOML whose [detector] qualities are the farm's classes "
                                                       "(default: the current model's)")
    pr.add_argument("--tracker-json", default=None,
                    help="tracker settings tuned for this model (a tune-tracker result's best_config, or a table); "
                         "default: the model's own <weights>.json \"tracker\", if any")
    pr.add_argument("--force", action="store_true",
                    help="promote even if it evaluates worse, or without --coco (never with other classes)")
    pr.add_argument("--reason", default="", help="a note kept in the history")
    pr.add_argument("--threads", type=int, default=None, help="torch threads")
    pr.set_defaults(func=_promote)

    rb = sub.add_parser("rollback", help="return to the model promoted before the current one")
    rb.add_argument("--store", required=True, type=Path)
    rb.add_argument("--reason", default="")
    rb.set_defaults(func=_rollback)


def _fail(message: str) -> int:
    print(f"pepperq: error: {message}", file=sys.stderr)
    return 2


def _list(args: argparse.Namespace) -> int:
    from pepperq.store.models_registry import ModelRegistry

    reg = ModelRegistry(args.store)
    try:
        models, history, cur = reg.models(), reg.history(), reg.current()
    except StoreError as exc:
        return _fail(str(exc))
    if args.json:
        print(json.dumps({"current": cur.sha256 if cur else None, "models": [m.to_json() for m in models],
                          "history": history}, indent=1))
        return 0
    if not models:
        print(f"no models registered in {args.store}: the flows use their default model (the shipped one)")
        return 0
    print(f"{'':2}{'version':<14}{'name':<28}{'classes':<20}{'F1@0.4':>8}  {'tracker':<14}registered")
    for m in models:
        f1 = m.evaluation.get("f1")
        print(f"{'*' if cur and m.sha256 == cur.sha256 else ' ':2}{m.version:<14}{m.name[:27]:<28}"
              f"{','.join(m.qualities)[:19]:<20}{'' if f1 is None else f'{100 * f1:.1f}':>8}  "
              f"{(m.tracker_settings_id or 'none')[:12]:<14}{m.registered_at}")
    print(f"current: {cur.version + ' ' + cur.name if cur else 'none (the flows default model)'}")
    for e in history:
        forced = " (forced)" if e.get("forced") else ""
        print(f"  {e['at']} {e['action']} {e['sha256'][:12]}{forced} {e.get('reason') or ''}".rstrip())
    return 0


def _tracker_table(path: str | None) -> dict | None:
    if path is None:
        return None
    p = Path(path)
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"--tracker-json {p}: cannot read it: {exc}") from None
    table = doc.get("best_config", doc.get("tracker", doc)) if isinstance(doc, dict) else doc
    if not isinstance(table, dict):
        raise ValueError(f"--tracker-json {p}: expected a table of tracker settings")
    return table


def _evaluate(det, coco: str, images: str, category_map: str) -> dict:
    """F1@0.4 (P = R) and quality accuracy of a detector on the farm's held-out frames."""
    from pepperq.detect.classes import check_classes, merge_category_maps
    from pepperq.detect.data import load_coco, parse_category_map
    from pepperq.detect.train import evaluate_model
    from pepperq.detect.weights import file_sha256

    cmap = merge_category_maps(det.category_map, parse_category_map(category_map))
    samples, report = load_coco(coco, images, det.qualities, cmap)
    check_classes(det.qualities.names, [report], "the model's", every_class=False,
                  hint="Map the data's categories to the model's classes with --category-map CATEGORY=QUALITY")
    result = evaluate_model(det.model, det.config, samples)
    d = result["detection"]["0.4"]["f1_equal_pr"]
    return {"coco": str(Path(coco).absolute()), "coco_sha256": file_sha256(coco), "images": len(samples),
            "boxes": int(sum(len(s.xyxy) for s in samples)), "f1": float(d["f1"]),
            "best_f1": float(result["detection"]["0.4"]["best_f1"]["f1"]),
            "quality_accuracy": result["quality"]["average_accuracy"]}


def _farm_qualities(farm_config: str | None, current_det) -> tuple[tuple[str, ...], str]:
    if farm_config is not None:
        from pepperq.config import load_farm_config

        return tuple(load_farm_config(farm_config).detector.qualities), f"farm config {farm_config} [detector]"
    return tuple(current_det.qualities.names), f"the current model {current_det.name}@{current_det.version}"


def _promote(args: argparse.Namespace) -> int:
    from pepperq.detect.weights import file_sha256, read_metadata
    from pepperq.store.models_registry import ModelRegistry

    if (args.coco is None) != (args.images is None):
        return _fail("--coco and --images go together")
    reg = ModelRegistry(args.store)
    try:
        current = reg.current()
    except StoreError as exc:
        return _fail(str(exc))
    cand = _load(args.model, args.threads)
    cur_path = None if current is None else str(args.store.absolute() / current.file)
    cur_det = _load(cur_path, args.threads)
    qualities, where = _farm_qualities(args.farm_config, cur_det)
    if tuple(cand.qualities.names) != qualities:
        return _fail(f"model {args.model} has the classes {list(cand.qualities.names)}, the farm's are "
                     f"{list(qualities)} (from {where}); a model of other classes cannot count this farm "
                     "(--force does not change that)")
    sha = file_sha256(args.model)
    if current is not None and current.sha256 == sha:
        return _fail(f"model {args.model} ({sha[:12]}) is the current model already")
    tracker = _tracker_table(args.tracker_json) or model_tracker_table(args.model)
    evaluation: dict = {}
    if args.coco is not None:
        evaluation = _evaluate(cand, args.coco, args.images, args.category_map)
        baseline = _evaluate(cur_det, args.coco, args.images, args.category_map)
        print(f"held-out frames {args.coco} ({evaluation['images']} images, {evaluation['boxes']} boxes): "
              f"F1@0.4 {100 * evaluation['f1']:.1f} for {cand.name}@{cand.version}, "
              f"{100 * baseline['f1']:.1f} for the current {cur_det.name}@{cur_det.version}")
        if current is not None:
            reg.register(cur_path, sha256=current.sha256, name=current.name, qualities=current.qualities,
                         variant=current.variant, backbone=current.backbone, evaluation=baseline)
        evaluation["baseline"] = {"version": cur_det.version, "name": cur_det.name, "f1": baseline["f1"],
                                  "quality_accuracy": baseline["quality_accuracy"]}
        if evaluation["f1"] < baseline["f1"] and not args.force:
            return _fail(f"refused: {args.model} evaluates worse than the current model on the farm's held-out "
                         f"frames (F1@0.4 {100 * evaluation['f1']:.1f} < {100 * baseline['f1']:.1f}); not "
                         "promoted, the current model stays (--force to promote it anyway)")
    elif not args.force:
        return _fail("no held-out frames to compare the model with the current one on: give --coco and --images "
                     "(the farm's labelled frames), or --force")
    _, info = read_metadata(args.model)
    training = {k: info[k] for k in ("command", "data", "train_settings", "init", "step") if k in info}
    rec = reg.register(args.model, sha256=sha, name=cand.name, qualities=tuple(cand.qualities.names),
                       variant=cand.config.variant, backbone=cand.config.backbone, training_data=training,
                       evaluation=evaluation, tracker=tracker)
    forced = bool(args.force and (not evaluation or evaluation["f1"] < evaluation["baseline"]["f1"]))
    reg.promote(sha, forced=forced, reason=args.reason)
    print(f"promoted {rec.name}@{rec.version} ({rec.file} in {args.store}){' (forced)' if forced else ''}; tracker "
          f"settings: {'tuned for it, id ' + rec.tracker_settings_id if rec.tracker else 'none recorded (the flows then need a farm config [tracker] or --tracker-settings paper)'}")
    return 0


def _rollback(args: argparse.Namespace) -> int:
    from pepperq.store.models_registry import ModelRegistry

    reg = ModelRegistry(args.store)
    try:
        was = reg.current()
        now = reg.rollback(args.reason)
    except StoreError as exc:
        return _fail(str(exc))
    print(f"rolled back {was.name}@{was.version}; current: "
          f"{now.name + '@' + now.version if now else 'none (the flows default model)'}")
    return 0
