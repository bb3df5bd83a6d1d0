"""Few-frame fine-tuning on real photographs: the Laboro Tomato learning curve, per backbone.

Trains with ``pepperq train`` on N images of Laboro's train split (three ripeness stages mapped onto
green / mixed / red) and scores ``pepperq evaluate`` on its whole test split (the paper's protocol:
F1 where precision equals recall at IoU 0.4, ripeness accuracy of matched fruit). Each (backbone, N,
seed) is one run; results go to ``benchmarks/results/laboro.json`` (figures only: the data's licence is
non-commercial, so no image, label or weight trained on it leaves the temporary folder).

The N images are a random sample of the train split drawn with the run's seed (``--pick random``, the
default). The split is ordered by scene: its first 18 images hold only large tomatoes (``b_*``, 2-6 per
image) while 68 % of the test split's fruit are cherry tomatoes (``l_*``), so the first N images
(``--pick first``, what the runs before 2026-12-20 13:00 used) cannot teach a third of what is scored.

**Which images score a run** (``--eval``). "holdout" (the default since 2026-12-22): a fixed set of
:data:`HOLDOUT_IMAGES` train-split images drawn with ``--holdout-seed``, never trained on; the N training images
are drawn from the other 100. "test": Laboro's published test split (every run before 2026-12-22). The test
split of this copy is unsound as a measure: in a hand audit of 80 randomly drawn test annotations (crops with
the polygon drawn, seeds 5 and 6 of ``numpy.random.default_rng``), 24 held no tomato at all (leaves, stems,
film, floor) and 16 more sat beside the tomato they seemed meant for (IoU well below 0.4); of 80 randomly drawn
train-split annotations 2 held no tomato (3-4 more were doubtful: dark or blurred) and about 8 were shifted. A perfect detector would score recall
~0.6 on the test split; so a run's "model" figures say how it ranks, not how good it is. Rows of both kinds are
kept; the key tells them apart.

The data is ``../shared/real/laboro-tomato`` beside the checkout (``--data`` to point elsewhere); without
it the script says so and exits 0. Usage::

    .venv/bin/python benchmarks/bench_laboro.py [--frames 10 25] [--backbones shipped efficientnet_lite0_fpn]
        [--seeds 0] [--max-minutes 12]
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import itertools
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "benchmarks" / "results" / "laboro.json"
DATA = ROOT.parent / "shared" / "real" / "laboro-tomato"
CATEGORY_MAP = ("b_green=green,l_green=green,b_half_ripened=mixed,l_half_ripened=mixed,"
                "b_fully_ripened=red,l_fully_ripened=red")
#: Training recipes compared here (``--recipe``); "readme" is the earlier README recipe
#: ("Train on your own images"), the others are candidates for few-frame fine-tuning.
#: The rows measured before the few-shot recipe trained the backbone at a tenth of its rate keep the full rate.
_FULL_RATE = ["--backbone-lr-factor", "1"]

RECIPES: dict[str, list[str]] = {
    "readme": ["--lr", "2e-4", "--warmup-iters", "20", "--freeze-backbone-iters", "100", "--crop", "256",
               "--batch-size", "4", "--epochs", "400", "--val-fraction", "0.17"],
    # All frames train (no validation split), a higher learning rate for the fresh FPN/RPN/heads.
    "lr1e-3_noval": ["--lr", "1e-3", "--warmup-iters", "50", "--freeze-backbone-iters", "100", "--crop", "256",
                     "--batch-size", "4", "--epochs", "400", "--val-fraction", "0"],
    "lr1e-3_noval_576": ["--lr", "1e-3", "--warmup-iters", "50", "--freeze-backbone-iters", "100", "--crop", "256",
                         "--batch-size", "4", "--epochs", "400", "--val-fraction", "0", "--min-size", "576",
                         "--max-size", "768"],
    # pepperq train --recipe few-shot (pepperq/detect/recipes.py) as it was: 600 steps in the runs before 2026-12-22,
    # 1500 since (its "steps").
    "few-shot": ["--recipe", "few-shot", *_FULL_RATE],
    # The same at a larger network input (small fruit: Laboro's 768x1024 photos at 576 px instead of 384).
    "few-shot_576": ["--recipe", "few-shot", "--min-size", "576", "--max-size", "768", *_FULL_RATE],
    # The same with a short frozen-backbone phase and warm-up (for short budgets: ~120 steps on a busy CPU).
    "few-shot_fz20": ["--recipe", "few-shot", "--freeze-backbone-iters", "20", "--warmup-iters", "20", *_FULL_RATE],
    # The same with the README recipe's learning rate (is lr 1e-3 what hurts?).
    "few-shot_lr2e-4": ["--recipe", "few-shot", "--lr", "2e-4", "--warmup-iters", "20", *_FULL_RATE],
    # Longer: on a random 10-frame sample, 600 steps leave the model at F1 77 on its own training frames.
    "few-shot_1500": ["--recipe", "few-shot", "--max-steps", "1500", *_FULL_RATE],
    "few-shot_3000": ["--recipe", "few-shot", "--max-steps", "3000", *_FULL_RATE],
    "few-shot_576_1500": ["--recipe", "few-shot", "--min-size", "576", "--max-size", "768", "--max-steps", "1500",
                          *_FULL_RATE],
    # The same with 384 px crops, 2 a batch (about the pixels of 4 x 256 px): at 576 a 256 px crop holds 2.25x fewer
    # fruit than at 384 px.
    "few-shot_576_crop384_1500": ["--recipe", "few-shot", "--min-size", "576", "--max-size", "768", "--crop", "384",
                                  "--batch-size", "2", "--max-steps", "1500", *_FULL_RATE],
    # 384 px crops at the default 384 px input, 2 a batch (the pixels of 4 x 256 px): a large fruit is whole in a crop
    # more often (the EfficientNet detectors' coarse FPN levels never learnt to score one; model card).
    "few-shot_crop384_1500": ["--recipe", "few-shot", "--crop", "384", "--batch-size", "2", "--max-steps", "1500",
                              *_FULL_RATE],
    # The backbone body at a tenth of the learning rate, and fixed: at lr 1e-3 the EfficientNet's stride-32 stage
    # stopped depending on the image (model card, "The dead stride-32 stage").
    "few-shot_bodylr0.1_1500": ["--recipe", "few-shot", "--max-steps", "1500", "--backbone-lr-factor", "0.1"],
    # The recipe as it is now (the backbone at 0.1 since 2026-12-22 15:40): the same as the row above.
    "few-shot_now_1500": ["--recipe", "few-shot", "--max-steps", "1500"],
    # The same at a 576 px input: with the stride-32 stage alive, do the small fruit gain without the large losing?
    "few-shot_now_576_1500": ["--recipe", "few-shot", "--min-size", "576", "--max-size", "768", "--max-steps", "1500"],
    "few-shot_bodylr0_1500": ["--recipe", "few-shot", "--max-steps", "1500", "--backbone-lr-factor", "0"],
}


#: How the training images are chosen from the train split (``--pick``).
PICKS = ("random", "first")
#: What scores a run (``--eval``): held-out train-split images, or the published test split.
EVALS = ("holdout", "test")
#: Train-split images held out for scoring under ``--eval holdout`` (of 149: 100 remain to train on).
HOLDOUT_IMAGES = 49


def holdout_ids(split: Path, n: int = HOLDOUT_IMAGES, seed: int = 0) -> frozenset[int]:
    """The ids of the ``n`` images of ``split`` held out for scoring: a sample drawn with ``seed``
    (``numpy.random.default_rng``) from the images in id order, independent of any run's training seed.

    Raises:
        ValueError: ``n`` is not below the number of images (nothing would be left to train on).
    """
    ids = sorted(im["id"] for im in json.loads((split / "annotations.json").read_text())["images"])
    if not 1 <= n < len(ids):
        raise ValueError(f"{split}: cannot hold out {n} of {len(ids)} images (give 1-{len(ids) - 1})")
    chosen = np.random.default_rng(seed).choice(len(ids), size=n, replace=False)
    return frozenset(ids[i] for i in chosen)


def subset(split: Path, n: int | None, out: Path, pick: str = "random", seed: int = 0,
           exclude: frozenset[int] = frozenset(), only: frozenset[int] | None = None) -> tuple[Path, list[str]]:
    """A COCO file of ``n`` images of ``split`` (all when ``None``) and their annotations; and their file names.

    ``pick`` "random": a sample drawn with ``seed`` (``numpy.random.default_rng``), listed in id order;
    "first": the first ``n`` by id (the split is ordered by scene, so these are all of one kind). Images whose
    id is in ``exclude`` (the held-out ones) are never picked; ``only`` keeps just those ids (the held-out set).

    Raises:
        ValueError: an unknown ``pick``, or ``n`` larger than the images left to pick from.
    """
    if pick not in PICKS:
        raise ValueError(f"pick must be one of {PICKS}, got {pick!r}")
    doc = json.loads((split / "annotations.json").read_text())
    images = sorted((im for im in doc["images"] if im["id"] not in exclude and (only is None or im["id"] in only)),
                    key=lambda im: im["id"])
    if n is not None and not 1 <= n <= len(images):
        left = f" ({len(exclude)} held out)" if exclude else ""
        raise ValueError(f"{split}: asked for {n} images, the split has {len(images)}{left} (give 1-{len(images)}, "
                         "or none for all)")
    if n and pick == "first":
        images = images[:n]
    elif n:
        chosen = np.random.default_rng(seed).choice(len(images), size=n, replace=False)
        images = [images[i] for i in sorted(chosen)]
    ids = {im["id"] for im in images}
    doc = {**doc, "images": images, "annotations": [a for a in doc["annotations"] if a["image_id"] in ids]}
    out.write_text(json.dumps(doc))
    return out, [im["file_name"] for im in images]


def run(cmd: list[str]) -> None:
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[:3])}... exit {proc.returncode}: {proc.stderr[-2000:]}")


def scores(results_json: Path) -> dict:
    """The figures a row keeps from a ``pepperq evaluate`` results.json: F1@0.4 (P=R and best, percent), P / R
    at the best F1, ripeness accuracy of matched fruit and its per-class mean."""
    res = json.loads(Path(results_json).read_text())
    det, q = res["detection"]["0.4"], res["quality"]
    cm = q["confusion_counts"]
    return {
        "f1_equal_pr": round(100 * det["f1_equal_pr"]["f1"], 1), "best_f1": round(100 * det["best_f1"]["f1"], 1),
        "precision_recall_at_best": [round(100 * det["best_f1"][k], 1) for k in ("precision", "recall")],
        "ripeness_accuracy": round(100 * sum(cm[i][i] for i in range(len(cm))) / max(1, q["matched"]), 1),
        "ripeness_mean_per_class": q["average_accuracy"] and round(q["average_accuracy"], 1),
        "num_gt": res["num_gt"],
    }


def _start(backbone: str) -> list[str]:
    """``pepperq train`` options a ``--backbones`` entry stands for: ``shipped`` (--init the shipped model),
    ``init:PATH`` (--init that model, e.g. one trained on simulated tomatoes by bench_laboro_transfer.py),
    else a backbone name."""
    if backbone == "shipped":
        return ["--init"]
    if backbone.startswith("init:"):
        return ["--init", backbone.removeprefix("init:")]
    return ["--backbone", backbone]


def _run_name(backbone: str) -> str:
    """A folder-name part for a ``--backbones`` entry; ``init:PATH`` gets a hash of the path, so two models that
    are both called ``model.safetensors`` get two run folders."""
    if backbone.startswith("init:"):
        return "init-" + hashlib.sha256(backbone.encode()).hexdigest()[:10]
    return backbone


def eval_sets(data: Path, work: Path, evaluate_on: str, holdout_seed: int = 0) -> dict[str, tuple[Path, Path]]:
    """Name -> (COCO file, image folder) of what a run is scored on: for "holdout" the held-out train-split
    images ("model") and, for comparison with the earlier rows, the published test split ("model_on_test_split");
    for "test" the test split alone ("model")."""
    test = (data / "test" / "annotations.json", data / "test" / "images")
    if evaluate_on == "test":
        return {"model": test}
    held = holdout_ids(data / "train", seed=holdout_seed)
    coco, _ = subset(data / "train", None, work / f"holdout_{holdout_seed}.json", only=held)
    return {"model": (coco, data / "train" / "images"), "model_on_test_split": test}


def one(backbone: str, n: int | None, seed: int, max_minutes: float, patience: int, data: Path, work: Path,
        recipe: str = "readme", pick: str = "random", threads: int = 1, eval_train: bool = False,
        evaluate_on: str = "holdout", holdout_seed: int = 0) -> dict:
    pepperq = [sys.executable, "-m", "pepperq.cli"]
    if evaluate_on not in EVALS:
        raise ValueError(f"evaluate_on must be one of {EVALS}, got {evaluate_on!r}")
    exclude = holdout_ids(data / "train", seed=holdout_seed) if evaluate_on == "holdout" else frozenset()
    train_json, names = subset(data / "train", n, work / f"train_{n}_{pick}_{seed}_{evaluate_on}.json", pick, seed,
                               exclude=exclude)
    run_dir = work / f"{_run_name(backbone)}_{n}_{seed}_{recipe}_{pick}_{evaluate_on}"
    start = _start(backbone)
    t0 = time.perf_counter()
    run(pepperq + ["train", "--coco", str(train_json), "--images", str(data / "train" / "images"),
                   "--out", str(run_dir), "--qualities", "green,mixed,red", "--category-map", CATEGORY_MAP,
                   "--seed", str(seed), "--max-minutes", str(max_minutes), "--threads", str(threads),
                   *(["--patience", str(patience)] if patience else []), *RECIPES[recipe], *start])
    train_s = time.perf_counter() - t0
    row = {"backbone": backbone, "frames": n or "all", "seed": seed, "recipe": recipe, "patience": patience,
           "max_minutes": max_minutes, "pick": pick, "threads": threads, "eval": evaluate_on,
           "train_s": round(train_s, 1), "images": names if n else None}
    if evaluate_on == "holdout":
        row["holdout"] = {"seed": holdout_seed, "images": HOLDOUT_IMAGES}
    sets = eval_sets(data, work, evaluate_on, holdout_seed)
    # --eval-train scores the model on its own training frames: high there but low on the held-out images = too
    # few or unrepresentative frames (over-fitting); low on both = under-training or a bug.
    scored = [("best", "best", sets["model"]), *((key, "model", where) for key, where in sets.items())]
    if eval_train:
        scored.append(("model_on_train_frames", "model", (train_json, data / "train" / "images")))
    for key, weights, (coco, images) in scored:
        if not (run_dir / f"{weights}.safetensors").is_file():
            continue  # no validation split: no best.safetensors
        ev = work / f"eval_{run_dir.name}_{key}"
        run(pepperq + ["evaluate", "--model", str(run_dir / f"{weights}.safetensors"), "--threads", str(threads),
                       "--coco", str(coco), "--images", str(images), "--category-map", CATEGORY_MAP, "--out", str(ev)])
        row[key] = scores(ev / "results.json")
    history = [json.loads(x) for x in (run_dir / "history.jsonl").read_text().splitlines()]
    row["steps"] = max((h.get("step", 0) for h in history), default=0)
    return row


#: What makes two runs the same cell (a new run replaces the older row), with the value a row written before
#: that key existed stands for.
KEY_DEFAULTS = {"backbone": None, "frames": None, "seed": None, "recipe": "readme", "patience": None,
                "max_minutes": None, "pick": "first", "threads": 1, "eval": "test"}


def _key(row: dict) -> list:
    return [row.get(k, d) for k, d in KEY_DEFAULTS.items()]


CARD = ROOT / "pepperq" / "models" / "MODEL_CARD.md"
CARD_START, CARD_END = "<!-- laboro-table:start -->", "<!-- laboro-table:end -->"


#: How the tables name what a run was scored on (a row's "eval").
SCORED_ON = {"holdout": f"{HOLDOUT_IMAGES} held-out train images", "test": "test split"}


def table(doc: dict) -> str:
    """The model card's Markdown table of every run in a results document (``laboro.json``)."""
    lines = ["| backbone | recipe | frames | picked | seed | minutes | steps | weights | scored on | F1@0.4 (P=R) "
             "| best F1 | P / R at best | ripeness acc. % |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    runs = sorted(doc["runs"], key=lambda r: (str(r["backbone"]), str(r.get("recipe", "readme")),
                                               int(r["frames"]) if str(r["frames"]).isdigit() else 10**6,
                                               r.get("pick", "first"), r["seed"]))
    for r in runs:
        scored_on = SCORED_ON[r.get("eval", "test")]
        for key in ("model", "best", "model_on_test_split", "model_on_train_frames"):
            m = r.get(key)
            if m is None:
                continue
            pr = m["precision_recall_at_best"]
            weights, where = {"model_on_test_split": ("model", SCORED_ON["test"]),
                              "model_on_train_frames": ("model", "its own training frames")}.get(key, (key, scored_on))
            lines.append(f"| {r['backbone']} | {r.get('recipe', 'readme')} | {r['frames']} | {r.get('pick', 'first')} "
                         f"| {r['seed']} | {r['max_minutes']:g} | {r.get('steps', '')} | {weights} | {where} "
                         f"| {m['f1_equal_pr']} | {m['best_f1']} | {pr[0]} / {pr[1]} | {m['ripeness_accuracy']} |")
    return "\n".join(lines)


CURVE_START, CURVE_END = "<!-- laboro-curve:start -->", "<!-- laboro-curve:end -->"


def curve_table(doc: dict) -> str:
    """The learning curve: per backbone x recipe x seed of randomly picked frames, the final model's best F1,
    ripeness accuracy and training steps at each number of training frames (one column per N; "all" = the
    whole split). A run stopped by its time limit shows fewer steps than its recipe's budget."""
    runs = [r for r in doc["runs"] if r.get("pick") == "random" and r.get("model")]
    sizes = sorted({int(r["frames"]) for r in runs if str(r["frames"]).isdigit()}) + (
        ["all"] if any(not str(r["frames"]).isdigit() for r in runs) else [])
    lines = ["| backbone | recipe | seed | scored on | " + " | ".join(f"{n} frames" for n in sizes) + " |",
             "|---|---|---|---|" + "---|" * len(sizes)]
    groups: dict[tuple, dict] = {}
    for r in runs:
        n = int(r["frames"]) if str(r["frames"]).isdigit() else "all"
        groups.setdefault((str(r["backbone"]), r.get("recipe", "readme"), r["seed"], r.get("eval", "test")), {})[n] = {
            **r["model"], "steps": r.get("steps", "?")}
    for (backbone, recipe, seed, scored), by_n in sorted(groups.items(), key=lambda kv: tuple(map(str, kv[0]))):
        cells = [f"{by_n[n]['best_f1']} / {by_n[n]['ripeness_accuracy']} % ({by_n[n]['steps']})" if n in by_n else ""
                 for n in sizes]
        lines.append(f"| {backbone} | {recipe} | {seed} | {SCORED_ON[scored]} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _fill(text: str, start: str, end: str, body: str, card: Path) -> str:
    if start not in text or end not in text:
        raise ValueError(f"{card}: no {start} ... {end} markers to fill")
    head, rest = text.split(start, 1)
    _, tail = rest.split(end, 1)
    return f"{head}{start}\n{body}\n{end}{tail}"


def write_card(results: Path, card: Path = CARD) -> None:
    """Replace the tables between the card's laboro-table and laboro-curve markers with :func:`table` and
    :func:`curve_table` of ``results``."""
    doc = json.loads(results.read_text(encoding="utf-8"))
    text = _fill(card.read_text(encoding="utf-8"), CARD_START, CARD_END, table(doc), card)
    card.write_text(_fill(text, CURVE_START, CURVE_END, curve_table(doc), card), encoding="utf-8")


def _seed(text: str) -> int:
    """A non-negative integer (numpy's generators take no negative seed)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, default=DATA)
    p.add_argument("--frames", type=int, nargs="+", default=[10],
                   help=f"training images per run (0 = all: 149, or {149 - HOLDOUT_IMAGES} with --eval holdout)")
    p.add_argument("--backbones", nargs="+", default=["shipped", "efficientnet_lite0_fpn"],
                   help="'shipped' fine-tunes the shipped model (--init); 'init:PATH' fine-tunes that model (e.g. the "
                        "simulated-tomato model of bench_laboro_transfer.py); any other name trains that backbone")
    p.add_argument("--seeds", type=_seed, nargs="+", default=[0])
    p.add_argument("--max-minutes", type=float, default=12.0, help="per training run")
    p.add_argument("--patience", type=int, default=20, help="validations without a better F1 before stopping; 0 = off")
    p.add_argument("--recipes", nargs="+", default=["readme"], choices=sorted(RECIPES))
    p.add_argument("--pick", choices=PICKS, default="random",
                   help="training images: a random sample drawn with the run's seed (default), or the first N of "
                        "the split (all large tomatoes: what the runs before 2026-12-20 13:00 used)")
    p.add_argument("--threads", type=int, default=1, help="torch threads of training and evaluation")
    p.add_argument("--eval", choices=EVALS, default="holdout", dest="evaluate_on",
                   help=f"score on {HOLDOUT_IMAGES} held-out train-split images (default; training frames are drawn "
                        "from the rest) or on the published test split (see the module docstring: its labels are "
                        "unsound)")
    p.add_argument("--holdout-seed", type=_seed, default=0, help="seed of the held-out images (--eval holdout)")
    p.add_argument("--eval-train", action="store_true",
                   help="also score the final model on its own training frames (under- or over-fitting?)")
    p.add_argument("--work", type=Path, default=None,
                   help="keep the run and evaluation folders here (default: a temporary folder, deleted). Weights "
                        "trained on Laboro are under its non-commercial licence: keep them out of the repository")
    p.add_argument("--out", type=Path, default=OUT)
    p.add_argument("--write-card", action="store_true",
                   help="only rewrite the model card's Laboro table from --out (no training)")
    args = p.parse_args(argv)
    if args.write_card:
        write_card(args.out)
        print(f"wrote the Laboro table of {args.out} into {CARD}")
        return 0
    if not (args.data / "train" / "annotations.json").is_file():
        print(f"skipped: no Laboro Tomato data at {args.data}")
        return 0
    if args.work:  # a new folder per invocation: a run folder that exists would make pepperq train number a new one
        # (mkdtemp: two invocations started in the same second each get their own).
        args.work.mkdir(parents=True, exist_ok=True)
        keep = Path(tempfile.mkdtemp(prefix=time.strftime("laboro-%Y%m%d-%H%M%S-"), dir=args.work))
    with contextlib.nullcontext(str(keep)) if args.work else tempfile.TemporaryDirectory(prefix="laboro-") as tmp:
        for n in args.frames:
            for backbone in args.backbones:
                for seed, recipe in itertools.product(args.seeds, args.recipes):
                    row = one(backbone, n or None, seed, args.max_minutes, args.patience, args.data, Path(tmp),
                              recipe, args.pick, args.threads, args.eval_train, args.evaluate_on,
                              args.holdout_seed)
                    print(json.dumps(row), flush=True)
                    # Re-read first: another bench process (other frames or backbones) may have written rows.
                    rows = json.loads(args.out.read_text())["runs"] if args.out.is_file() else []
                    rows = [r for r in rows if _key(r) != _key(row)] + [row]
                    args.out.parent.mkdir(parents=True, exist_ok=True)
                    args.out.write_text(json.dumps({"recipes": RECIPES, "category_map": CATEGORY_MAP, "runs": rows},
                                                   indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
