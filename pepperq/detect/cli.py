"""``pepperq train``, ``pepperq evaluate`` and ``pepperq detect``."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from collections import Counter
from pathlib import Path

log = logging.getLogger(__name__)

_IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"}
_VIDEO_SUFFIXES = {".mp4", ".avi", ".mov", ".mkv", ".webm"}


def register(subparsers) -> None:
    p = subparsers.add_parser("train", help="train a Parallel- or MultiClass-FRCNN on a COCO detection export")
    p.add_argument("--coco", required=True, action="append",
                   help="COCO detection json (CVAT, Roboflow, Label Studio export); repeat with --images to "
                        "train on several exports at once")
    p.add_argument("--images", required=True, action="append",
                   help="folder the json's file_names are relative to (one per --coco, in the same order)")
    p.add_argument("--out", required=True,
                   help="run directory (checkpoints, history, model.safetensors). If it holds a run already, the "
                        "new run goes to OUT2, OUT3, ... beside it (the folder used is printed)")
    p.add_argument("--variant", choices=("parallel", "multiclass"), default="parallel")
    p.add_argument("--qualities", default="green,mixed,red", help="ordered quality class names, comma-separated")
    p.add_argument("--category-map", default="", help="category=quality pairs, e.g. ripe=red,unripe=green")
    p.add_argument("--backbone", default=None,
                   help="see pepperq.detect.models.BACKBONES (default: the --init model's, else convnet_fpn)")
    p.add_argument("--min-size", type=int, default=None,
                   help="network input shorter side, px (default: the --init model's, else 384)")
    p.add_argument("--max-size", type=int, default=None,
                   help="network input longer side cap, px (default: the --init model's, else 512)")
    p.add_argument("--epochs", type=int, default=16)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--warmup-iters", type=int, default=150)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--val-fraction", type=float, default=None,
                   help="fraction of images held out for validation (default: 0.1, none below 20 images)")
    p.add_argument("--val-every-steps", type=int, default=None, metavar="N",
                   help="validate every N steps instead of every epoch (--patience then counts these validations)")
    p.add_argument("--max-steps", type=int, default=None, help="stop after N optimiser steps (default: the epochs)")
    p.add_argument("--recipe", default="default", choices=("default", "few-shot"),
                   help="named settings (pepperq/detect/recipes.py); options given on the command line win. "
                        "few-shot: fine-tuning on 5-50 labelled real photos (the ImageNet EfficientNet backbone, "
                        "a step budget, real-photo augmentation)")
    p.add_argument("--crop", type=int, default=256,
                   help="train on random CROP px squares at network scale (faster on CPU); 0 = whole frames")
    p.add_argument("--max-minutes", type=float, default=None, help="stop and save after this wall time")
    p.add_argument("--threads", type=int, default=None,
                   help="torch threads (1 is fastest on a busy 2-core machine: oversubscribed OMP threads stall)")
    reuse = p.add_mutually_exclusive_group()
    reuse.add_argument("--resume", action="store_true", help="continue the run in --out")
    reuse.add_argument("--exist-ok", action="store_true",
                       help="train into --out even if it holds a run, replacing that run's files")
    p.add_argument("--init", nargs="?", const="shipped", default=None, metavar="MODEL",
                   help="fine-tune: start from a trained pepperq model file (bare --init: the shipped model). "
                        "With other quality classes the backbone, FPN, RPN and box head are kept and only the "
                        "class-specific layers start fresh (logged)")
    p.add_argument("--freeze-backbone-iters", type=int, default=0,
                   help="fine-tuning: keep the backbone fixed for the first N steps")
    p.add_argument("--patience", type=int, default=None,
                   help="early stopping: stop after N validations without a better val F1@0.4 (best.safetensors "
                        "keeps the best weights either way)")
    p.add_argument("--quality-weights", default="none",
                   help="Parallel only: class weights of the quality loss. 'none' (the paper's plain "
                        "cross-entropy), 'auto' (inverse square root of each quality's box count, mean 1: "
                        "helps a rare class such as mixed), or one number per quality, e.g. 1,2,1")
    p.add_argument("--quality-ramp-iters", type=int, default=0, metavar="N",
                   help="Parallel only: raise the quality loss's weight linearly from 0 to 1 over the first N "
                        "steps, so detection is learnt first (default 0: full weight, the paper's loss)")
    p.add_argument("--name", default=None, help="model name stored in the weights")
    p.set_defaults(func=_train, _train_parser=p)

    p = subparsers.add_parser("evaluate", help="the paper's detection + quality evaluation of a model on COCO data")
    p.add_argument("--model", default=None, help="model .safetensors (default: the shipped model)")
    p.add_argument("--coco", required=True)
    p.add_argument("--images", required=True)
    p.add_argument("--out", required=True, help="folder for results.json and PNG plots")
    p.add_argument("--category-map", default="",
                   help="category=quality pairs; default: the map stored in the model at training")
    p.add_argument("--min-score", type=float, default=0.5, help="min fruit score for the quality confusion matrix")
    p.add_argument("--threads", type=int, default=None)
    p.set_defaults(func=_evaluate)

    p = subparsers.add_parser("detect", help="run a model on images or a video; writes COCO results + drawn images")
    p.add_argument("inputs", nargs="+", help="image files, folders of images, or a video file")
    p.add_argument("--model", default=None, help="model .safetensors (default: the shipped model)")
    p.add_argument("--out", required=True)
    p.add_argument("--min-score", type=float, default=0.5, help="draw/keep detections with score >= this")
    p.add_argument("--no-draw", action="store_true", help="write the json only")
    p.add_argument("--coco", default=None,
                   help="a COCO file of these images: take its image ids (matched by file name) and category "
                        "ids (through the model's stored category map), so results_coco.json can be scored "
                        "against it (pycocotools loadRes / COCOeval)")
    p.add_argument("--batch-size", type=int, default=1)
    p.add_argument("--threads", type=int, default=None)
    p.set_defaults(func=_detect)


def _qualities(text: str):
    from pepperq.types import QualityClasses

    names = tuple(n.strip() for n in text.split(",") if n.strip())
    return QualityClasses(names)


def _load_exports(cocos: list[str], images: list[str], qualities, cmap: dict[str, str]):
    """(samples, reports) of every export, each import summarised on stderr."""
    from pepperq.detect.data import load_coco

    samples, reports = [], []
    for coco, folder in zip(cocos, images):
        got, report = load_coco(coco, folder, qualities, cmap)
        print(f"import {coco}: {report.summary()}", file=sys.stderr)
        samples.extend(got)
        reports.append(report)
    return samples, reports


def _train_dir(out: str, resume: bool, exist_ok: bool) -> Path:
    """The run folder: ``--out`` to resume or with ``--exist-ok``, else a new one (numbered if --out holds a run)."""
    from pepperq.detect.train import new_run_dir

    asked = Path(out)
    if resume and not ((asked / "last.safetensors").is_file() and (asked / "state.pt").is_file()):
        raise ValueError(f"{asked}: nothing to resume (need last.safetensors and state.pt)")
    if exist_ok:
        asked.mkdir(parents=True, exist_ok=True)
    run_dir = asked if resume or exist_ok else new_run_dir(asked)
    note = f" ({asked} holds an earlier run: --resume continues it, --exist-ok replaces it)" if run_dir != asked else ""
    print(f"run folder {run_dir}{note}", file=sys.stderr)
    return run_dir


def _train(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from pepperq.config import DetectorConfig
    from pepperq.detect.classes import check_classes
    from pepperq.detect.data import parse_category_map, split_samples
    from pepperq.detect.train import TrainSettings, parse_quality_weights, train_detector

    qualities = _qualities(args.qualities)
    cmap = parse_category_map(args.category_map)
    if len(args.coco) != len(args.images):
        print(f"error: {len(args.coco)} --coco file(s) but {len(args.images)} --images folder(s); give one "
              "--images per --coco, in the same order", file=sys.stderr)
        return 2
    samples, reports = _load_exports(args.coco, args.images, qualities, cmap)
    check_classes(qualities.names, reports, "requested",
                  hint="Fix --qualities, or map categories to them with --category-map CATEGORY=QUALITY")
    boxes_per_quality = {q: sum(r.boxes_per_quality.get(q, 0) for r in reports) for q in qualities.names}
    ignored = dict(sum((Counter(r.ignored_categories) for r in reports), Counter()))
    try:
        quality_weights = parse_quality_weights(args.quality_weights, qualities.names, boxes_per_quality)
    except ValueError as exc:
        print(f"error: --quality-weights: {exc}", file=sys.stderr)
        return 2
    if quality_weights is not None:
        if args.variant != "parallel":
            print("error: --quality-weights applies to the parallel variant only", file=sys.stderr)
            return 2
        log.info("quality loss weights: %s", dict(zip(qualities.names, quality_weights)))
    if args.quality_ramp_iters and args.variant != "parallel":
        print("error: --quality-ramp-iters applies to the parallel variant only", file=sys.stderr)
        return 2
    if args.quality_ramp_iters < 0:
        print(f"error: --quality-ramp-iters must be >= 0, got {args.quality_ramp_iters}", file=sys.stderr)
        return 2
    recipe = _apply_recipe(args)
    if args.val_fraction is None:
        from pepperq.detect.recipes import MIN_IMAGES_FOR_VAL_SPLIT, auto_val_fraction

        args.val_fraction = auto_val_fraction(len(samples))
        if args.val_fraction == 0:
            print(f"{len(samples)} images (< {MIN_IMAGES_FOR_VAL_SPLIT}): no validation split, all train; the final "
                  "weights are the model (--val-fraction to hold some out)", file=sys.stderr)
    train, val = split_samples(samples, args.val_fraction, args.seed)
    out = _train_dir(args.out, args.resume, args.exist_ok)
    report_doc = reports[0].to_dict() if len(reports) == 1 else {c: r.to_dict() for c, r in zip(args.coco, reports)}
    (out / "import_report.json").write_text(json.dumps(report_doc, indent=2), encoding="utf-8")
    init_cfg = None
    if args.init is not None:
        from pepperq.detect.inference import DEFAULT_MODEL_PATH
        from pepperq.detect.weights import read_metadata

        if args.init == "shipped":
            args.init = str(DEFAULT_MODEL_PATH)
        init_cfg, _ = read_metadata(args.init)
    config = DetectorConfig(
        variant=args.variant, qualities=qualities.names,
        min_size=args.min_size or (init_cfg.min_size if init_cfg else 384),
        max_size=args.max_size or (init_cfg.max_size if init_cfg else 512),
        backbone=args.backbone or (init_cfg.backbone if init_cfg else "convnet_fpn"),
    )
    settings = TrainSettings(
        epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, warmup_iters=args.warmup_iters, seed=args.seed,
        max_minutes=args.max_minutes, num_threads=args.threads, crop_px=args.crop or None,
        freeze_backbone_iters=args.freeze_backbone_iters, patience_vals=args.patience,
        quality_weights=quality_weights, quality_ramp_iters=args.quality_ramp_iters,
        max_steps=args.max_steps, val_every_steps=args.val_every_steps, augment=recipe.augment,
    )
    info = {
        "name": args.name or f"{args.variant}_frcnn",
        "command": "pepperq " + " ".join(sys.argv[1:]) if sys.argv and "pepperq" in sys.argv[0] else None,
        "data": {"coco": [str(c) for c in args.coco], "images": [str(i) for i in args.images],
                 "train_images": len(train), "val_images": len(val), "boxes_per_quality": boxes_per_quality,
                 "ignored_categories": ignored},
        # Stored so evaluate/detect map the same data's categories the same way without --category-map.
        "category_map": {k: v for r in reports for k, v in r.category_map.items()},
        "recipe": recipe.name,
    }
    bar = tqdm(unit="step", dynamic_ncols=True, mininterval=2.0)

    def on_step(step: int, total: int, losses: dict) -> None:
        if bar.total != total:
            bar.total = total
        bar.n = step
        bar.set_postfix({k.replace("loss_", ""): f"{v:.3f}" for k, v in losses.items()}, refresh=False)
        bar.refresh()

    t0 = time.monotonic()
    result = train_detector(train, val, config, settings, out, resume=args.resume, init=args.init, info=info,
                            on_step=on_step, overwrite=args.exist_ok)
    bar.close()
    print(
        f"trained {result.iterations} steps in {(time.monotonic() - t0) / 60:.1f} min; best val F1@0.4 "
        f"{result.best_val_f1}; model {result.final_model}",
        file=sys.stderr,
    )
    return 0


def _apply_recipe(args: argparse.Namespace):
    """Fill the options not given on the command line from ``--recipe``; returns the recipe.

    An option counts as given when its value differs from its default. A recipe's backbone yields to
    ``--init`` (fine-tuning keeps the init model's backbone).
    """
    from pepperq.detect.recipes import RECIPES

    recipe = RECIPES[args.recipe]
    parser = args._train_parser
    for dest, value in recipe.options.items():
        if dest == "backbone" and args.init is not None:
            continue
        if getattr(args, dest) == parser.get_default(dest):
            setattr(args, dest, value)
    return recipe


def _evaluate(args: argparse.Namespace) -> int:
    from pepperq.detect.classes import check_classes, merge_category_maps
    from pepperq.detect.data import load_coco, parse_category_map
    from pepperq.detect.inference import load_detector
    from pepperq.detect.train import evaluate_model
    from pepperq.detect.metrics import write_plots, write_results

    det = load_detector(args.model, num_threads=args.threads)
    cmap = merge_category_maps(det.category_map, parse_category_map(args.category_map))
    if any(k != v for k, v in det.category_map.items()):
        print(f"category map stored in the model: {det.category_map}", file=sys.stderr)
    samples, report = load_coco(args.coco, args.images, det.qualities, cmap)
    print(f"import: {report.summary()}", file=sys.stderr)
    check_classes(det.qualities.names, [report], "the model's", every_class=False,
                  hint="Map the data's categories to the model's classes with --category-map CATEGORY=QUALITY")
    result = evaluate_model(det.model, det.config, samples, min_score=args.min_score)
    result["model"] = {"name": det.name, "version": det.version, "variant": det.config.variant,
                       "path": str(args.model or "default")}
    result["data"] = {"coco": str(args.coco), "images": str(args.images), "import": report.to_dict()}
    path = write_results(result, args.out)
    write_plots(result, args.out, title=det.config.variant)
    d = result["detection"]["0.4"]["f1_equal_pr"]
    q = result["quality"]
    acc = q["average_accuracy"]
    print(
        f"F1@0.4 (P=R) {100 * d['f1']:.1f}  best F1@0.4 {100 * result['detection']['0.4']['best_f1']['f1']:.1f}  "
        f"quality avg acc {acc if acc is None else round(acc, 1)} % {q['accuracy_per_quality']}  -> {path}"
    )
    for qname, per in result.get("per_quality", {}).items():
        print(f"  {qname}: F1@0.4 {100 * per['0.4']['f1_equal_pr']['f1']:.1f}")
    juv = result["juvenile"]
    if juv["num_juvenile"]:
        print(f"  juvenile recall {juv['recall_juvenile']:.3f} ({juv['num_juvenile']} boxes)")
    return 0


def _iter_inputs(inputs: list[str]):
    """Yield (name, BGR image) from image files, folders and videos."""
    import cv2

    for item in inputs:
        p = Path(item)
        if p.is_dir():
            files = sorted(f for f in p.iterdir() if f.suffix.lower() in _IMAGE_SUFFIXES)
            if not files:
                raise ValueError(f"{p}: no images in folder")
        elif p.is_file():
            files = [p]
        else:
            raise FileNotFoundError(f"{p}: no such file or folder")
        for f in files:
            if f.suffix.lower() in _VIDEO_SUFFIXES:
                cap = cv2.VideoCapture(str(f))
                if not cap.isOpened():
                    raise ValueError(f"{f}: cannot open video")
                i = 0
                while True:
                    ok, frame = cap.read()
                    if not ok:
                        break
                    yield f"{f.stem}_{i:06d}.jpg", frame
                    i += 1
                cap.release()
                continue
            img = cv2.imread(str(f), cv2.IMREAD_COLOR)
            if img is None:
                log.warning("%s: unreadable image, skipped", f)
                print(f"skipped unreadable image {f}", file=sys.stderr)
                continue
            yield f.name, img


def _coco_ids(path: str) -> tuple[dict[str, int], dict[int, str]]:
    """(file name without folders -> image id, category id -> name) of a COCO file."""
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
        images = {Path(str(im["file_name"])).name: int(im["id"]) for im in doc["images"]}
        return images, {int(c["id"]): str(c["name"]) for c in doc.get("categories") or []}
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: COCO file not found") from None
    except (json.JSONDecodeError, KeyError, TypeError, ValueError, AttributeError) as exc:
        raise ValueError(f"{path}: not a COCO file with images [{{id, file_name}}] and categories [{{id, name}}]: "
                         f"{exc}") from None


def _quality_category_ids(path: str, categories: dict[int, str], det) -> list[int]:
    """The COCO file's category id of each of the model's qualities, through the model's category map.

    A quality the file has no category for gets an id above the file's (warned); a file whose categories
    are none of the model's classes is refused.
    """
    from pepperq.detect.classes import ClassMismatchError, resolve_category

    names = det.qualities.names
    if not categories:
        log.warning("%s: no categories; results use category ids 1..%d for %s", path, len(names), list(names))
        return list(range(1, len(names) + 1))
    ids: dict[str, int] = {}
    for cid, name in sorted(categories.items()):
        q = resolve_category(name, det.category_map, names, path)
        if q is not None:
            ids.setdefault(q, cid)
    cats = ", ".join(f"{n} (id {i})" for i, n in sorted(categories.items()))
    if not ids:
        raise ClassMismatchError(f"{path}: no category maps to a class of the model; the model's classes "
                                 f"{list(names)}; the file's categories: {cats}")
    missing = [q for q in names if q not in ids]
    if missing:
        log.warning("%s: no category for the model's class(es) %s (categories: %s); they get new ids", path,
                    missing, cats)
        ids.update({q: max(categories) + 1 + i for i, q in enumerate(missing)})
    return [ids[q] for q in names]


def _detect(args: argparse.Namespace) -> int:
    import cv2

    from pepperq.detect.inference import load_detector
    from pepperq.types import xyxy_to_xywh

    det = load_detector(args.model, num_threads=args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    colours = [(0, 200, 0), (0, 200, 255), (0, 0, 255), (255, 0, 0), (255, 0, 255), (255, 255, 0)]
    images_doc, results = [], []
    batch: list[tuple[str, object]] = []
    known_ids, category_ids = None, list(range(1, len(det.qualities) + 1))
    if args.coco:
        known_ids, categories = _coco_ids(args.coco)
        category_ids = _quality_category_ids(args.coco, categories, det)

    def flush() -> None:
        dets = det.detect_batch([b[1] for b in batch], list(range(len(batch))))
        for (name, img), d in zip(batch, dets):
            image_id = len(images_doc) + 1
            if known_ids is not None:
                if name not in known_ids:
                    raise ValueError(f"{args.coco}: no image with file name {name!r}")
                image_id = known_ids[name]
            images_doc.append({"id": image_id, "file_name": name, "width": img.shape[1], "height": img.shape[0]})
            d = d.filter(args.min_score)
            for box, s, q, probs in zip(xyxy_to_xywh(d.xyxy), d.scores, d.quality, d.quality_probs):
                results.append({"image_id": image_id, "category_id": category_ids[int(q)],
                                "bbox": [round(float(v), 2) for v in box], "score": round(float(s), 4),
                                "quality": det.qualities.name(int(q)),
                                "quality_probs": [round(float(v), 4) for v in probs]})
            if not args.no_draw:
                canvas = img.copy()
                for box, s, q in zip(d.xyxy.astype(int), d.scores, d.quality):
                    c = colours[int(q) % len(colours)]
                    cv2.rectangle(canvas, tuple(box[:2]), tuple(box[2:]), c, 2)
                    cv2.putText(canvas, f"{det.qualities.name(int(q))} {s:.2f}", (box[0], max(box[1] - 4, 10)),
                                cv2.FONT_HERSHEY_SIMPLEX, 0.45, c, 1, cv2.LINE_AA)
                cv2.imwrite(str(out / (Path(name).stem + "_det.jpg")), canvas)
        batch.clear()

    for name, img in _iter_inputs(args.inputs):
        batch.append((name, img))
        if len(batch) >= max(1, args.batch_size):
            flush()
    if batch:
        flush()
    # detections.json is itself a COCO dataset (ids, area, iscrowd), loadable with pycocotools COCO().
    annotations = [{**r, "id": i + 1, "area": round(r["bbox"][2] * r["bbox"][3], 2), "iscrowd": 0}
                   for i, r in enumerate(results)]
    doc = {
        "model": {"name": det.name, "version": det.version},
        "images": images_doc,
        "categories": [{"id": i, "name": n} for i, n in zip(category_ids, det.qualities.names)],
        "annotations": annotations,
    }
    (out / "detections.json").write_text(json.dumps(doc), encoding="utf-8")
    (out / "results_coco.json").write_text(json.dumps(results), encoding="utf-8")
    print(f"{len(results)} detections on {len(images_doc)} images -> {out}")
    return 0
