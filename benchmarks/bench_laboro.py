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
RECIPES: dict[str, list[str]] = {
    "readme": ["--lr", "2e-4", "--warmup-iters", "20", "--freeze-backbone-iters", "100", "--crop", "256",
               "--batch-size", "4", "--epochs", "400", "--val-fraction", "0.17"],
    # All frames train (no validation split), a higher learning rate for the fresh FPN/RPN/heads.
    "lr1e-3_noval": ["--lr", "1e-3", "--warmup-iters", "50", "--freeze-backbone-iters", "100", "--crop", "256",
                     "--batch-size", "4", "--epochs", "400", "--val-fraction", "0"],
    "lr1e-3_noval_576": ["--lr", "1e-3", "--warmup-iters", "50", "--freeze-backbone-iters", "100", "--crop", "256",
                         "--batch-size", "4", "--epochs", "400", "--val-fraction", "0", "--min-size", "576",
                         "--max-size", "768"],
    # pepperq train --recipe few-shot (pepperq/detect/recipes.py): what the README recommends.
    "few-shot": ["--recipe", "few-shot"],  # 600 steps in the runs before 2026-12-22, 1500 since (its "steps")
    # The same at a larger network input (small fruit: Laboro's 768x1024 photos at 576 px instead of 384).
    "few-shot_576": ["--recipe", "few-shot", "--min-size", "576", "--max-size", "768"],
    # The same with a short frozen-backbone phase and warm-up (for short budgets: ~120 steps on a busy CPU).
    "few-shot_fz20": ["--recipe", "few-shot", "--freeze-backbone-iters", "20", "--warmup-iters", "20"],
    # The same with the README recipe's learning rate (is lr 1e-3 what hurts?).
    "few-shot_lr2e-4": ["--recipe", "few-shot", "--lr", "2e-4", "--warmup-iters", "20"],
    # Longer: on a random 10-frame sample, 600 steps leave the model at F1 77 on its own training frames.
    "few-shot_1500": ["--recipe", "few-shot", "--max-steps", "1500"],
    "few-shot_3000": ["--recipe", "few-shot", "--max-steps", "3000"],
    "few-shot_576_1500": ["--recipe", "few-shot", "--min-size", "576", "--max-size", "768", "--max-steps", "1500"],
}


#: How the training images are chosen from the train split (``--pick``).
PICKS = ("random", "first")


def subset(split: Path, n: int | None, out: Path, pick: str = "random", seed: int = 0) -> tuple[Path, list[str]]:
    """A COCO file of ``n`` images of ``split`` (all when ``None``) and their annotations; and their file names.

    ``pick`` "random": a sample drawn with ``seed`` (``numpy.random.default_rng``), listed in id order;
    "first": the first ``n`` by id (the split is ordered by scene, so these are all of one kind).

    Raises:
        ValueError: an unknown ``pick``, or ``n`` larger than the split.
    """
    if pick not in PICKS:
        raise ValueError(f"pick must be one of {PICKS}, got {pick!r}")
    doc = json.loads((split / "annotations.json").read_text())
    images = sorted(doc["images"], key=lambda im: im["id"])
    if n is not None and not 1 <= n <= len(images):
        raise ValueError(f"{split}: asked for {n} images, the split has {len(images)} (give 1-{len(images)}, "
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


def one(backbone: str, n: int | None, seed: int, max_minutes: float, patience: int, data: Path, work: Path,
        recipe: str = "readme", pick: str = "random", threads: int = 1, eval_train: bool = False) -> dict:
    pepperq = [sys.executable, "-m", "pepperq.cli"]
    train_json, names = subset(data / "train", n, work / f"train_{n}_{pick}_{seed}.json", pick, seed)
    run_dir = work / f"{_run_name(backbone)}_{n}_{seed}_{recipe}_{pick}"
    start = _start(backbone)
    t0 = time.perf_counter()
    run(pepperq + ["train", "--coco", str(train_json), "--images", str(data / "train" / "images"),
                   "--out", str(run_dir), "--qualities", "green,mixed,red", "--category-map", CATEGORY_MAP,
                   "--seed", str(seed), "--max-minutes", str(max_minutes), "--threads", str(threads),
                   *(["--patience", str(patience)] if patience else []), *RECIPES[recipe], *start])
    train_s = time.perf_counter() - t0
    row = {"backbone": backbone, "frames": n or "all", "seed": seed, "recipe": recipe, "patience": patience,
           "max_minutes": max_minutes, "pick": pick, "threads": threads, "train_s": round(train_s, 1),
           "images": names if n else None}
    scored = [("best", "test"), ("model", "test")] + ([("model", "train")] if eval_train else [])
    for weights, split in scored:
        if not (run_dir / f"{weights}.safetensors").is_file():
            continue  # no validation split: no best.safetensors
        ev = work / f"eval_{run_dir.name}_{weights}_{split}"
        coco = data / "test" / "annotations.json" if split == "test" else train_json
        run(pepperq + ["evaluate", "--model", str(run_dir / f"{weights}.safetensors"), "--threads", str(threads),
                       "--coco", str(coco), "--images", str(data / split / "images"),
                       "--category-map", CATEGORY_MAP, "--out", str(ev)])
        # --eval-train scores the model on its own training frames: high there but low on test = too few or
        # unrepresentative frames (over-fitting); low on both = under-training or a bug.
        row[weights if split == "test" else "model_on_train_frames"] = scores(ev / "results.json")
    history = [json.loads(x) for x in (run_dir / "history.jsonl").read_text().splitlines()]
    row["steps"] = max((h.get("step", 0) for h in history), default=0)
    return row


#: What makes two runs the same cell (a new run replaces the older row), with the value a row written before
#: that key existed stands for.
KEY_DEFAULTS = {"backbone": None, "frames": None, "seed": None, "recipe": "readme", "patience": None,
                "max_minutes": None, "pick": "first", "threads": 1}


def _key(row: dict) -> list:
    return [row.get(k, d) for k, d in KEY_DEFAULTS.items()]


CARD = ROOT / "pepperq" / "models" / "MODEL_CARD.md"
CARD_START, CARD_END = "<!-- laboro-table:start -->", "<!-- laboro-table:end -->"


def table(doc: dict) -> str:
    """The model card's Markdown table of every run in a results document (``laboro.json``)."""
    lines = ["| backbone | recipe | frames | picked | seed | minutes | steps | weights | F1@0.4 (P=R) | best F1 "
             "| P / R at best | ripeness acc. % |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    runs = sorted(doc["runs"], key=lambda r: (str(r["backbone"]), str(r.get("recipe", "readme")),
                                               int(r["frames"]) if str(r["frames"]).isdigit() else 10**6,
                                               r.get("pick", "first"), r["seed"]))
    for r in runs:
        for weights in ("model", "best", "model_on_train_frames"):
            m = r.get(weights)
            if m is None:
                continue
            pr = m["precision_recall_at_best"]
            shown = "model, on its training frames" if weights == "model_on_train_frames" else weights
            lines.append(f"| {r['backbone']} | {r.get('recipe', 'readme')} | {r['frames']} | {r.get('pick', 'first')} "
                         f"| {r['seed']} | {r['max_minutes']:g} | {r.get('steps', '')} | {shown} | {m['f1_equal_pr']} "
                         f"| {m['best_f1']} | {pr[0]} / {pr[1]} | {m['ripeness_accuracy']} |")
    return "\n".join(lines)


CURVE_START, CURVE_END = "<!-- laboro-curve:start -->", "<!-- laboro-curve:end -->"


def curve_table(doc: dict) -> str:
    """The learning curve: per backbone x recipe x seed of randomly picked frames, the final model's best F1,
    ripeness accuracy and training steps at each number of training frames (one column per N; "all" = the
    whole split). A run stopped by its time limit shows fewer steps than its recipe's budget."""
    runs = [r for r in doc["runs"] if r.get("pick") == "random" and r.get("model")]
    sizes = sorted({int(r["frames"]) for r in runs if str(r["frames"]).isdigit()}) + (
        ["all"] if any(not str(r["frames"]).isdigit() for r in runs) else [])
    lines = ["| backbone | recipe | seed | " + " | ".join(f"{n} frames" for n in sizes) + " |",
             "|---|---|---|" + "---|" * len(sizes)]
    groups: dict[tuple, dict] = {}
    for r in runs:
        n = int(r["frames"]) if str(r["frames"]).isdigit() else "all"
        groups.setdefault((str(r["backbone"]), r.get("recipe", "readme"), r["seed"]), {})[n] = {
            **r["model"], "steps": r.get("steps", "?")}
    for (backbone, recipe, seed), by_n in sorted(groups.items(), key=lambda kv: tuple(map(str, kv[0]))):
        cells = [f"{by_n[n]['best_f1']} / {by_n[n]['ripeness_accuracy']} % ({by_n[n]['steps']})" if n in by_n else ""
                 for n in sizes]
        lines.append(f"| {backbone} | {recipe} | {seed} | " + " | ".join(cells) + " |")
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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, default=DATA)
    p.add_argument("--frames", type=int, nargs="+", default=[10], help="training images per run (0 = all 149)")
    p.add_argument("--backbones", nargs="+", default=["shipped", "efficientnet_lite0_fpn"],
                   help="'shipped' fine-tunes the shipped model (--init); 'init:PATH' fine-tunes that model (e.g. the "
                        "simulated-tomato model of bench_laboro_transfer.py); any other name trains that backbone")
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--max-minutes", type=float, default=12.0, help="per training run")
    p.add_argument("--patience", type=int, default=20, help="validations without a better F1 before stopping; 0 = off")
    p.add_argument("--recipes", nargs="+", default=["readme"], choices=sorted(RECIPES))
    p.add_argument("--pick", choices=PICKS, default="random",
                   help="training images: a random sample drawn with the run's seed (default), or the first N of "
                        "the split (all large tomatoes: what the runs before 2026-12-20 13:00 used)")
    p.add_argument("--threads", type=int, default=1, help="torch threads of training and evaluation")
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
        keep = args.work / time.strftime("laboro-%Y%m%d-%H%M%S")
        keep.mkdir(parents=True)
    with contextlib.nullcontext(str(keep)) if args.work else tempfile.TemporaryDirectory(prefix="laboro-") as tmp:
        for n in args.frames:
            for backbone in args.backbones:
                for seed, recipe in itertools.product(args.seeds, args.recipes):
                    row = one(backbone, n or None, seed, args.max_minutes, args.patience, args.data, Path(tmp),
                              recipe, args.pick, args.threads, args.eval_train)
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
