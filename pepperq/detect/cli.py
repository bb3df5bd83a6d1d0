"""``pepperq train``, ``pepperq evaluate`` and ``pepperq detect``."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import time
from collections import Counter
from pathlib import Path

from pepperq.argtypes import (fraction_below_one, int_in_range, non_negative_int, positive_float, positive_int,
                              scale_range, probability)
from pepperq.config import MIN_SIZE_RANGE, PROPOSALS_RANGE

log = logging.getLogger(__name__)


#: Learning rate, warm-up and backbone freeze a new run gets: from scratch, and fine-tuning a model (--init). The
#: fine-tuning values are the recipe of pepperq/models/MODEL_CARD.md, "Fine-tuning learning curve": the shipped
#: model at lr 2e-4 with the backbone frozen for 100 steps kept every class on 10-100 new frames, while release 1
#: fine-tuned at lr 1e-3 had forgotten the rare mixed class; from scratch, 2e-3 trained every release's first run.
TRAIN_RECIPES = {
    "scratch": {"lr": 2e-3, "warmup_iters": 150, "freeze_backbone_iters": 0},
    "fine-tune": {"lr": 2e-4, "warmup_iters": 20, "freeze_backbone_iters": 100},
}


def _recipe_help(key: str, what: str) -> str:
    s, f = TRAIN_RECIPES["scratch"][key], TRAIN_RECIPES["fine-tune"][key]
    return f"{what} (default: {s:g} from scratch, {f:g} with --init, the model card's fine-tuning recipe)"


def _add_out(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--out", required=True,
                   help=f"{what}. If it holds earlier results, the new ones go to OUT2, OUT3, ... beside it "
                        "(the folder used is printed)")


def detector_backend(text: str) -> str:
    """A ``type=`` for ``--backend``: one of :data:`pepperq.detect.BACKENDS`, and ``onnxruntime`` only when it
    imports (refused before any model loads, naming the package to install)."""
    import importlib.util

    from pepperq.detect.backends import BACKENDS

    if text not in BACKENDS:
        raise argparse.ArgumentTypeError(f"expected one of {', '.join(BACKENDS)}, got {text!r}")
    if text == "onnxruntime" and importlib.util.find_spec("onnxruntime") is None:
        raise argparse.ArgumentTypeError("onnxruntime is not installed (pip install onnxruntime onnx)")
    return text


def add_backend_option(p: argparse.ArgumentParser) -> None:
    """``--backend``: what runs the detector's backbone (the RPN and RoI heads are eager PyTorch either way)."""
    p.add_argument("--backend", type=detector_backend, default="torch",
                   help="what runs the model's backbone: torch (eager PyTorch) or onnxruntime (exported once per "
                        "model file to ~/.cache/pepperq/onnx and checked against PyTorch when it loads)")


#: A ``type=`` for ``--input-size``: the network's shorter side, px (DetectorConfig's min_size range).
input_size = int_in_range(*MIN_SIZE_RANGE)


def add_input_size_option(p: argparse.ArgumentParser) -> None:
    """``--input-size``: run the model at another shorter side than it was trained at (speed against small fruit)."""
    p.add_argument("--input-size", type=input_size, default=None, metavar="PX",
                   help="shorter image side fed to the network, px (the model's min_size, `pepperq train "
                        "--min-size`; default: the model's own, 384 for the shipped one, so a 640x480 frame runs at "
                        "512x384); smaller is faster and finds fewer small fruit")


#: A ``type=`` for ``--proposals``: region proposals kept per image (DetectorConfig's range).
proposals = int_in_range(*PROPOSALS_RANGE)


def add_proposals_option(p: argparse.ArgumentParser, training: bool = False) -> None:
    """``--proposals``: region proposals kept per image at test time (recall in crowded photographs against time)."""
    what = ("stored in the model, so detect and evaluate use it (default: the --init model's, else the "
            "backbone's 150)" if training else "instead of the model's own (default: the model's; 150 for the "
            "shipped one)")
    p.add_argument("--proposals", type=proposals, default=None, metavar="N",
                   help=f"region proposals kept per image at test time, {what}. A simulated frame holds a few "
                        "dozen fruit; crowded, cluttered photographs need more (1000 is torchvision's default), "
                        "at some cost in time")


def register(subparsers) -> None:
    p = subparsers.add_parser("train", help="train a Parallel- or MultiClass-FRCNN on a COCO detection export",
                              description="Train a detector. The run folder gets results.csv (losses per step, "
                              "validation F1 and quality accuracy in percent, written as training goes) and "
                              "results.png (its plot, redrawn at every validation).")
    p.add_argument("--coco", required=True, action="append",
                   help="COCO detection json (CVAT, Roboflow, Label Studio export); repeat with --images to "
                        "train on several exports at once")
    p.add_argument("--images", required=True, action="append",
                   help="folder the json's file_names are relative to (one per --coco, in the same order)")
    p.add_argument("--out", required=True,
                   help="run directory (checkpoints, history, results.csv, model.safetensors). If it holds a run "
                        "already, the new run goes to OUT2, OUT3, ... beside it (the folder used is printed)")
    p.add_argument("--variant", choices=("parallel", "multiclass"), default="parallel",
                   help="parallel: fruit detector + parallel quality layer (the paper's Parallel-FRCNN); "
                        "multiclass: one detector class per quality")
    p.add_argument("--qualities", default="green,mixed,red",
                   help="ordered quality class names, comma-separated, least ripe first (reports and drawn "
                        "boxes colour them green ... red in this order)")
    p.add_argument("--category-map", default="",
                   help="category=quality pairs, e.g. ripe=red,unripe=green (default: none, categories named "
                        "as the qualities)")
    p.add_argument("--backbone", default=None,
                   help="see pepperq.detect.models.BACKBONES (default: the --init model's, else convnet_fpn)")
    p.add_argument("--min-size", type=positive_int, default=None,
                   help="network input shorter side, px (default: the --init model's, else 384)")
    p.add_argument("--max-size", type=positive_int, default=None,
                   help="network input longer side cap, px (default: the --init model's, else 512)")
    add_proposals_option(p, training=True)
    p.add_argument("--epochs", type=positive_int, default=16, help="passes over the training images")
    p.add_argument("--batch-size", type=positive_int, default=8, help="images per step")
    p.add_argument("--lr", type=positive_float, default=None, help=_recipe_help("lr", "peak learning rate"))
    p.add_argument("--warmup-iters", type=non_negative_int, default=None,
                   help=_recipe_help("warmup_iters", "linear warm-up steps"))
    p.add_argument("--seed", type=int, default=0, help="seeds the split, the augmentation and the weights")
    p.add_argument("--val-fraction", type=fraction_below_one, default=None,
                   help="fraction of images held out for validation (0: no validation, no best.safetensors) "
                        "(default: 0.1, none below 20 images)")
    p.add_argument("--val-every-steps", type=positive_int, default=None, metavar="N",
                   help="validate every N steps instead of every epoch (--patience then counts these validations) "
                        "(default: every epoch)")
    p.add_argument("--max-steps", type=positive_int, default=None,
                   help="stop after N optimiser steps (default: the epochs)")
    p.add_argument("--recipe", default="default", choices=("default", "few-shot"),
                   help="named settings (pepperq/detect/recipes.py); options given on the command line win. "
                        "few-shot: fine-tuning on 5-50 labelled real photos (the ImageNet EfficientNet backbone, "
                        "a step budget, real-photo augmentation)")
    p.add_argument("--scale-jitter", type=scale_range, default=None, metavar="LO,HI",
                   help="random extra scale of each training image, on top of the network's input scale (e.g. "
                        "0.8,2.5 also teaches fruit up to 2.5x as large as the frames show them: close-up fruit) "
                        "(default: the recipe's augmentation's, 0.8,1.25 without a recipe)")
    p.add_argument("--crop", type=non_negative_int, default=256,
                   help="train on random CROP px squares at network scale (faster on CPU); 0 = whole frames")
    p.add_argument("--max-minutes", type=positive_float, default=None,
                   help="stop and save after this wall time (default: no limit)")
    p.add_argument("--threads", type=positive_int, default=None,
                   help="torch threads (default: torch's; 1 is fastest on a busy 2-core machine: oversubscribed "
                        "OMP threads stall)")
    reuse = p.add_mutually_exclusive_group()
    reuse.add_argument("--resume", action="store_true", help="continue the run in --out")
    reuse.add_argument("--exist-ok", action="store_true",
                       help="train into --out even if it holds a run, replacing that run's files")
    p.add_argument("--init", nargs="?", const="shipped", default=None, metavar="MODEL",
                   help="fine-tune: start from a trained pepperq model file (bare --init: the shipped model). "
                        "With other quality classes the backbone, FPN, RPN and box head are kept and only the "
                        "class-specific layers start fresh (logged) (default: none, train from scratch)")
    p.add_argument("--freeze-backbone-iters", type=non_negative_int, default=None,
                   help=_recipe_help("freeze_backbone_iters", "keep the backbone fixed for the first N steps"))
    p.add_argument("--backbone-lr-factor", type=probability, default=1.0, metavar="F",
                   help="the backbone's learning rate as a fraction of --lr (the FPN and heads take --lr); 0 keeps "
                        "it fixed throughout. A pretrained backbone needs less than 1: at AdamW lr 1e-3 the "
                        "EfficientNet's stride-32 stage stopped depending on the image (default: 1, or the "
                        "recipe's)")
    p.add_argument("--patience", type=positive_int, default=None,
                   help="early stopping: stop after N validations without a better val F1@0.4 (best.safetensors "
                        "keeps the best weights either way) (default: none, never stop early)")
    p.add_argument("--quality-weights", default="none",
                   help="Parallel only: class weights of the quality loss. 'none' (the paper's plain "
                        "cross-entropy), 'auto' (inverse square root of each quality's box count, mean 1: "
                        "helps a rare class such as mixed), or one number per quality, e.g. 1,2,1")
    p.add_argument("--quality-ramp-iters", type=non_negative_int, default=0, metavar="N",
                   help="Parallel only: raise the quality loss's weight linearly from 0 to 1 over the first N "
                        "steps, so detection is learnt first (default 0: full weight, the paper's loss)")
    p.add_argument("--name", default=None, help="model name stored in the weights (default: <variant>_frcnn)")
    p.set_defaults(func=_train, _train_parser=p)

    p = subparsers.add_parser("evaluate", help="the paper's detection + quality evaluation of a model on COCO data",
                              description="F1 where precision = recall and the quality confusion at IoU 0.4 "
                              "(the paper's measures), printed in percent with one decimal; results.json keeps "
                              "fractions 0-1 for F1 / precision / recall and percent for accuracies (see its "
                              "'units'). Plots: pr_curves.png, pr_curves_per_quality.png, quality_confusion.png.")
    p.add_argument("--model", default=None, help="model .safetensors (default: the shipped model)")
    p.add_argument("--coco", required=True, help="COCO detection json of the images to score against")
    p.add_argument("--images", required=True, help="folder the json's file_names are relative to")
    _add_out(p, "folder for results.json and PNG plots")
    p.add_argument("--exist-ok", action="store_true", help="write into --out even if it holds results, replacing them")
    p.add_argument("--category-map", default="",
                   help="category=quality pairs; default: the map stored in the model at training")
    p.add_argument("--min-score", type=probability, default=0.5,
                   help="min fruit score (0-1) for the quality confusion matrix")
    p.add_argument("--threads", type=positive_int, default=None, help="torch threads (default: torch's)")
    p.add_argument("--review", type=_review_tiles, default=48, metavar="N",
                   help="contact sheets of the first N missed labels (largest first) and N false positives (highest "
                        "score first) at the P=R operating point, and review.csv of every error: where a model is "
                        "blind, and labelling mistakes (default 48; 0 = only review.csv; at most 4000)")
    add_backend_option(p)
    add_input_size_option(p)
    add_proposals_option(p)
    p.set_defaults(func=_evaluate)

    p = subparsers.add_parser("detect", help="run a model on images, videos or capture folders; writes COCO "
                              "results + drawn images",
                              description="Detect fruit on image files, folders of images, videos, or capture "
                              "folders (a sub-region, row or night folder of the nightly layout, read through its "
                              "manifest.json). --model oracle reports a capture's ground-truth boxes, as the "
                              "nightly flow's oracle does.")
    p.add_argument("inputs", nargs="+",
                   help="image files, folders of images, video files, or capture folders (with manifest.json)")
    p.add_argument("--model", default=None,
                   help="model .safetensors, or 'oracle' (the ground truth of capture folders) (default: the "
                        "shipped model)")
    _add_out(p, "folder for detections.json, results_coco.json and the drawn images")
    p.add_argument("--exist-ok", action="store_true",
                   help="write into --out even if it holds results, replacing them")
    p.add_argument("--min-score", type=probability, default=0.5, help="draw/keep detections with score >= this (0-1)")
    p.add_argument("--no-draw", action="store_true", help="write the json only")
    p.add_argument("--coco", default=None,
                   help="a COCO file of these images: take its image ids (matched by file name) and category "
                        "ids (through the model's stored category map), so results_coco.json can be scored "
                        "against it (pycocotools loadRes / COCOeval) (default: none, ids from 1)")
    p.add_argument("--batch-size", type=positive_int, default=1, help="frames per forward pass")
    p.add_argument("--threads", type=positive_int, default=None, help="torch threads (default: torch's)")
    add_backend_option(p)
    add_input_size_option(p)
    add_proposals_option(p)
    p.set_defaults(func=_detect)


def _input_size_of(det) -> dict:
    """``{"input_size": [min, max], "proposals": N}`` of a network detector (N ``None``: the backbone's own);
    ``{}`` for the oracle (it runs no network)."""
    config = getattr(det, "config", None)
    if config is None:
        return {}
    return {"input_size": [config.min_size, config.max_size], "proposals": config.proposals}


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
    named = _apply_recipe(args)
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
        proposals=args.proposals or (init_cfg.proposals if init_cfg else None),
    )
    recipe = _recipe(args)
    settings = TrainSettings(
        epochs=args.epochs, batch_size=args.batch_size, lr=recipe["lr"], warmup_iters=recipe["warmup_iters"],
        seed=args.seed, max_minutes=args.max_minutes, num_threads=args.threads, crop_px=args.crop or None,
        freeze_backbone_iters=recipe["freeze_backbone_iters"], backbone_lr_factor=args.backbone_lr_factor,
        patience_vals=args.patience,
        quality_weights=quality_weights, quality_ramp_iters=args.quality_ramp_iters,
        max_steps=args.max_steps, val_every_steps=args.val_every_steps,
        augment=named.augment if args.scale_jitter is None else
        dataclasses.replace(named.augment, scale_jitter=args.scale_jitter),
    )
    info = {
        "name": args.name or f"{args.variant}_frcnn",
        "command": "pepperq " + " ".join(sys.argv[1:]) if sys.argv and "pepperq" in sys.argv[0] else None,
        "data": {"coco": [str(c) for c in args.coco], "images": [str(i) for i in args.images],
                 "train_images": len(train), "val_images": len(val), "boxes_per_quality": boxes_per_quality,
                 "ignored_categories": ignored},
        # Stored so evaluate/detect map the same data's categories the same way without --category-map.
        "category_map": {k: v for r in reports for k, v in r.category_map.items()},
        "recipe": named.name,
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
    best = "n/a (no validation images)" if result.best_val_f1 is None else f"{100 * result.best_val_f1:.1f}"
    print(
        f"trained {result.iterations} steps in {(time.monotonic() - t0) / 60:.1f} min; best val F1@0.4 {best}; "
        f"model {result.final_model}; curves {out / 'results.csv'} and {out / 'results.png'}",
        file=sys.stderr,
    )
    return 0


def _recipe(args: argparse.Namespace) -> dict:
    """lr, warm-up and backbone freeze: the flags given, the rest from :data:`TRAIN_RECIPES` (printed)."""
    kind = "fine-tune" if args.init is not None else "scratch"
    recipe = {k: v if getattr(args, k) is None else getattr(args, k) for k, v in TRAIN_RECIPES[kind].items()}
    print(f"{kind} recipe: lr {recipe['lr']:g}, warm-up {recipe['warmup_iters']} steps, backbone frozen for "
          f"{recipe['freeze_backbone_iters']} steps", file=sys.stderr)
    return recipe


def _out_dir(out: str, exist_ok: bool) -> Path:
    """``--out``, or with earlier results in it a new numbered one beside it (``--exist-ok``: ``--out`` itself)."""
    from pepperq.detect.train import new_run_dir

    asked = Path(out)
    if asked.exists() and not asked.is_dir():
        raise ValueError(f"{asked}: --out is a file, not a folder")
    if exist_ok:
        asked.mkdir(parents=True, exist_ok=True)
        return asked
    got = new_run_dir(asked)
    if got != asked:
        print(f"output folder {got} ({asked} holds earlier results: --exist-ok writes into it)", file=sys.stderr)
    return got


def _pct(fraction: float | None) -> str:
    """A 0-1 fraction as percent with one decimal (how every command prints F1, precision and recall)."""
    return "n/a" if fraction is None else f"{100 * fraction:.1f}"


def _apply_recipe(args: argparse.Namespace):
    """Fill the options not given on the command line from ``--recipe``; returns the recipe.

    An option counts as given when it was typed (``args._typed``, from :func:`pepperq.cli.typed_options`:
    ``--batch-size 8`` wins over the recipe although 8 is the default); for args parsed elsewhere, when its
    value differs from its default. A recipe's backbone yields to ``--init`` (fine-tuning keeps the init model's
    backbone).
    """
    from pepperq.detect.recipes import RECIPES

    recipe = RECIPES[args.recipe]
    parser = args._train_parser
    typed = getattr(args, "_typed", None)
    for dest, value in recipe.options.items():
        if dest == "backbone" and args.init is not None:
            continue
        given = dest in typed if typed is not None else getattr(args, dest) != parser.get_default(dest)
        if not given:
            setattr(args, dest, value)
    return recipe


def _review_tiles(text: str) -> int:
    """``--review N``: 0 up to :data:`pepperq.detect.review.MAX_TILES` (a contact sheet's JPEG height limit)."""
    from pepperq.detect.review import MAX_TILES

    n = non_negative_int(text)
    if n > MAX_TILES:
        raise argparse.ArgumentTypeError(f"at most {MAX_TILES} tiles a sheet (a JPEG is at most 65500 px tall), got {n}")
    return n


def _evaluate(args: argparse.Namespace) -> int:
    from pepperq.detect.classes import check_classes, merge_category_maps
    from pepperq.detect.data import load_coco, parse_category_map
    from pepperq.detect.inference import load_detector
    from pepperq.detect.metrics import FrameTruth, evaluate_detections, write_plots, write_results
    from pepperq.detect.review import review_errors, write_review
    from pepperq.detect.train import predict_samples

    if args.model == "oracle":
        raise ValueError("--model oracle is the ground truth itself: evaluate scores a model file against the "
                         "COCO ground truth (use `pepperq detect --model oracle` on capture folders to draw it)")
    det = load_detector(args.model, num_threads=args.threads, backend=args.backend, input_size=args.input_size,
                         proposals=args.proposals)
    cmap = merge_category_maps(det.category_map, parse_category_map(args.category_map))
    if any(k != v for k, v in det.category_map.items()):
        print(f"category map stored in the model: {det.category_map}", file=sys.stderr)
    samples, report = load_coco(args.coco, args.images, det.qualities, cmap)
    print(f"import: {report.summary()}", file=sys.stderr)
    check_classes(det.qualities.names, [report], "the model's", every_class=False,
                  hint="Map the data's categories to the model's classes with --category-map CATEGORY=QUALITY")
    out = _out_dir(args.out, args.exist_ok)
    preds = predict_samples(det.model, det.config, samples)
    truths = [FrameTruth(s.xyxy, s.quality, s.juvenile, s.ignore_xyxy) for s in samples]
    # Recall by size in the network input's pixels (the R-CNN transform's scale), where anchors and levels act.
    c = det.config
    scales = [min(c.min_size / min(s.width, s.height), c.max_size / max(s.width, s.height)) for s in samples]
    result = evaluate_detections(preds, truths, det.qualities, min_score=args.min_score, per_quality=True,
                                 size_scales=scales)
    result["model"] = {"name": det.name, "version": det.version, "variant": det.config.variant,
                       "path": str(args.model or "default"), "backend": args.backend, **_input_size_of(det)}
    result["data"] = {"coco": str(args.coco), "images": str(args.images), "import": report.to_dict()}
    path = write_results(result, out)
    write_plots(result, out, title=det.config.variant)
    d = result["detection"]["0.4"]
    operating = d["f1_equal_pr"]["score_threshold"]
    if operating is not None:
        errors = review_errors(preds, truths, operating, iou_threshold=0.4)
        write_review(errors, samples, det.qualities, out, max_tiles=args.review)
        missed = sum(e.kind == "missed" for e in errors)
        print(f"review: {missed} missed labels, {len(errors) - missed} false positives at score >= {operating:.2f} "
              f"(P=R) -> {out / 'review.csv'}", file=sys.stderr)
    q = result["quality"]
    acc = q["average_accuracy"]
    per_class = ", ".join(f"{k} {'n/a' if v is None else f'{v:.1f}'}" for k, v in q["accuracy_per_quality"].items())
    print(f"F1@0.4 (P=R) {_pct(d['f1_equal_pr']['f1'])} %  best F1@0.4 {_pct(d['best_f1']['f1'])} %  "
          f"quality avg acc {'n/a' if acc is None else f'{acc:.1f}'} % ({per_class})  -> {path}")
    for qname, per in result.get("per_quality", {}).items():
        print(f"  {qname}: F1@0.4 {_pct(per['0.4']['f1_equal_pr']['f1'])} %")
    juv = result["juvenile"]
    if juv["num_juvenile"]:
        print(f"  juvenile recall {_pct(juv['recall_juvenile'])} % ({juv['num_juvenile']} boxes)")
    print("  recall at best F1 by box side at the network input: " + ", ".join(
        f"{_size_bin(b)} px {_pct(b['recall'])} % (n {b['num_gt']})"
        for b in result["recall_by_size"]["bins"] if b["num_gt"]))
    return 0


def _size_bin(b: dict) -> str:
    """``"16-24"`` or ``">= 192"``: a ``recall_by_size`` bin's range."""
    return f">= {b['min_px']:g}" if b["max_px"] is None else f"{b['min_px']:g}-{b['max_px']:g}"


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
        q = resolve_category(name, getattr(det, "category_map", {}), names, path)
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


def _detectors(args: argparse.Namespace, items):
    """``(detector of an input item, the first detector)``: one model for all, or the oracle per capture.

    ``--model oracle`` needs the nightly flow's detector factory, which ``pepperq.cli`` hands in as
    ``args.detector_factory`` (the pipeline sits above ``detect`` in the layering).

    Raises:
        ValueError: ``--model oracle`` with an input that is not a capture folder.
    """
    from pepperq.detect.inference import load_detector

    if args.model == "oracle":
        factory = getattr(args, "detector_factory", None)
        bad = [str(i.path) for i in items if i.kind != "capture"]
        if bad:
            raise ValueError(f"--model oracle reads the ground truth of capture folders (with manifest.json); "
                             f"{bad[0]} is not one")
        if factory is None:  # register() used without pepperq.cli.build_parser
            raise ValueError("--model oracle needs the nightly pipeline's detector factory: run `pepperq detect`")
        made: dict = {}

        def for_item(item):
            if item.path not in made:
                made[item.path] = factory("oracle", args.threads)(item.path, item.manifest)
            return made[item.path]

        return for_item, for_item(items[0])
    if args.model is not None and not Path(args.model).exists():
        import difflib

        near = difflib.get_close_matches(args.model, ["oracle"], n=1, cutoff=0.6)
        hint = "; did you mean --model oracle?" if near else ""
        raise ValueError(f"{args.model}: model file not found{hint}")
    det = load_detector(args.model, num_threads=args.threads, backend=args.backend, input_size=args.input_size,
                         proposals=args.proposals)
    return (lambda item: det), det


def _detect(args: argparse.Namespace) -> int:
    import cv2

    from pepperq.detect.draw import draw_detections
    from pepperq.detect.inputs import iter_frames, plan_inputs
    from pepperq.types import xyxy_to_xywh

    items = plan_inputs(args.inputs)
    detector_of, det = _detectors(args, items)
    asked_existed = Path(args.out).exists()
    out = _out_dir(args.out, args.exist_ok)
    made_out = out != Path(args.out) or not asked_existed  # a folder made here is removed if nothing is read
    images_doc, results, skipped = [], [], []
    batch: list = []
    known_ids, category_ids = None, list(range(1, len(det.qualities) + 1))
    if args.coco:
        known_ids, categories = _coco_ids(args.coco)
        category_ids = _quality_category_ids(args.coco, categories, det)

    def flush() -> None:
        model = detector_of(batch[0].item)
        dets = model.detect_batch([f.image for f in batch], [f.index for f in batch])
        for frame, d in zip(batch, dets):
            name, img = frame.name, frame.image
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
                cv2.imwrite(str(out / (Path(name).stem + "_det.jpg")), draw_detections(img, d, det.qualities.names))
        batch.clear()

    for frame in iter_frames(items, skipped):
        if batch and frame.item != batch[0].item:
            flush()  # one batch never mixes inputs: the oracle is per capture, frame indices per sequence
        batch.append(frame)
        if len(batch) >= args.batch_size:
            flush()
    if batch:
        flush()
    for line in skipped:
        print(f"skipped {line}", file=sys.stderr)
    if not images_doc:
        if made_out and not any(out.iterdir()):
            out.rmdir()
        print(f"pepperq detect: error: no readable image in {', '.join(args.inputs)}; nothing written",
              file=sys.stderr)
        return 2
    # detections.json is itself a COCO dataset (ids, area, iscrowd), loadable with pycocotools COCO().
    annotations = [{**r, "id": i + 1, "area": round(r["bbox"][2] * r["bbox"][3], 2), "iscrowd": 0}
                   for i, r in enumerate(results)]
    doc = {
        "model": {"name": det.name, "version": det.version, **_input_size_of(det)},
        "images": images_doc,
        "categories": [{"id": i, "name": n} for i, n in zip(category_ids, det.qualities.names)],
        "annotations": annotations,
    }
    (out / "detections.json").write_text(json.dumps(doc), encoding="utf-8")
    (out / "results_coco.json").write_text(json.dumps(results), encoding="utf-8")
    print(f"{len(results)} detections on {len(images_doc)} images -> {out}")
    return 0
