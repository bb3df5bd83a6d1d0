"""Transfer without real training: a tomato model trained on simulated tomatoes only, scored on Laboro Tomato.

Three steps, each a pepperq command (skipped when ``--work`` already holds its output, so a run can be
re-scored or resumed): ``pepperq simulate --crop tomato`` renders a farm and exports every n-th frame as COCO;
``pepperq train`` trains a detector on it (by default the ImageNet EfficientNet backbone with the few-shot
recipe's augmentation and a step budget); ``pepperq evaluate`` scores it on Laboro's test split and on the
49 held-out train-split images of ``bench_laboro.py --eval holdout`` (the test split's labels are unsound: see
that script's docstring; the held-out images are the figure to compare with fine-tuning), with the
paper's protocol (F1 where precision equals recall at IoU 0.4; ripeness accuracy of matched fruit). One row per
(simulator settings, backbone, steps, seed) goes to ``benchmarks/results/laboro_transfer.json``.

Only figures leave ``--work``: the model is trained on simulated images alone, but it is scored on data under a
non-commercial licence, and the script never copies that data. Without the Laboro folder it says so and exits 0::

    nice -n 10 python benchmarks/bench_laboro_transfer.py --work /tmp/simtomato
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from pepperq.argtypes import probability, scale_range  # noqa: E402
from pepperq.simulate import FarmSpec  # noqa: E402
from pepperq.simulate.crops import CROPS  # noqa: E402
from bench_laboro import CATEGORY_MAP, DATA, eval_sets, run, scores  # noqa: E402  (the benchmark folder is not a package)

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "benchmarks" / "results" / "laboro_transfer.json"


def simulate_args(args: argparse.Namespace, crop: str = "tomato", seed_offset: int = 0) -> list[str]:
    """The ``pepperq simulate`` options of the training farm (of ``crop``: a second farm has seed + 1)."""
    return ["--seed", str(args.sim_seed + seed_offset), "--rows", str(args.rows), "--sub-regions", str(args.sub_regions),
            "--days", str(args.days), "--frames", str(args.frames), "--crop", crop,
            "--quality-mix", args.quality_mix, "--fruit-per-m", str(args.fruit_per_m), "--foliage", args.foliage,
            "--coco-every", str(args.coco_every), *(["--randomise"] if args.randomise else []),
            *(["--zoom", args.zoom] if args.zoom else [])]


def train_args(args: argparse.Namespace) -> list[str]:
    """The ``pepperq train`` options (after --coco/--images/--out)."""
    return ["--recipe", "few-shot", "--backbone", args.backbone, "--max-steps", str(args.max_steps),
            "--val-fraction", "0", "--seed", str(args.seed), "--threads", str(args.threads),
            "--max-minutes", str(args.max_minutes),
            *(["--scale-jitter", args.scale_jitter] if args.scale_jitter else []),
            *(["--backbone-lr-factor", str(args.backbone_lr_factor)] if args.backbone_lr_factor is not None else [])]


SETTINGS = "bench_settings.json"


def _range_text(text: str) -> str:
    """``LO,HI`` checked as ``pepperq train --scale-jitter`` checks it (before any work), passed on as given."""
    scale_range(text)
    return text


def _zoom_text(text: str) -> str:
    """``LO,HI`` checked as ``pepperq simulate --zoom`` and :class:`FarmSpec` check it, passed on as given."""
    try:
        FarmSpec(camera_zoom=scale_range(text))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def _check_reuse(work: Path, settings: dict) -> None:
    """Record the farm's and the training's settings in ``work``; refuse a ``work`` made with other ones.

    A farm or model found in ``work`` is reused, so the row's settings must be the ones that made them. A
    ``work`` that holds a farm or model but no settings file (made by hand) is taken as made with these.

    Raises:
        SystemExit: ``work`` was made with other settings (names the file and what differs).
    """
    path = work / SETTINGS
    if path.is_file():
        old = json.loads(path.read_text())
        differ = [k for k in settings if old.get(k) != settings[k] and _made(work, k)]
        if differ:
            raise SystemExit(f"{path}: {work} was made with other {' and '.join(differ)} settings "
                             f"({ {k: old.get(k) for k in differ} }); use another --work or delete it")
    work.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(settings, indent=1) + "\n")


def _made(work: Path, step: str) -> bool:
    """Does ``work`` hold the output of ``step`` ("simulate" or "train")?"""
    return (work / ("coco/annotations.json" if step == "simulate" else "run/model.safetensors")).is_file()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, default=DATA, help="the Laboro Tomato folder (default: %(default)s)")
    p.add_argument("--work", type=Path, default=None, help="farm, model and evaluation (default: a temporary folder)")
    p.add_argument("--sim-seed", type=int, default=3001)
    p.add_argument("--rows", type=int, default=3)
    p.add_argument("--sub-regions", type=int, default=4)
    p.add_argument("--days", type=int, default=2)
    p.add_argument("--frames", type=int, default=120)
    p.add_argument("--quality-mix", default="0.55,0.2,0.25", help="green,mixed,red (Laboro: 0.63,0.17,0.20)")
    p.add_argument("--fruit-per-m", type=float, default=24.0)
    p.add_argument("--foliage", default="medium,sparse")
    p.add_argument("--coco-every", type=int, default=4)
    p.add_argument("--randomise", action=argparse.BooleanOptionalAction, default=True,
                   help="domain randomisation (pepperq/simulate/randomise.py) (default: on)")
    p.add_argument("--zoom", type=_zoom_text, default=None, metavar="LO,HI",
                   help="pepperq simulate --zoom: a focal-length factor per capture (default: none, the camera of "
                        "before); e.g. 0.8,2.2 renders Laboro-sized close-up tomatoes")
    p.add_argument("--extra-crop", default=None, choices=sorted(set(CROPS) - {"tomato"}),
                   help="also render a farm of this crop (e.g. beefsteak: Laboro's large tomatoes; seed + 1, the "
                        "same settings) and train on both")
    p.add_argument("--backbone", default="efficientnet_lite0_fpn")
    p.add_argument("--max-steps", type=int, default=2000)
    p.add_argument("--max-minutes", type=float, default=35.0)
    p.add_argument("--seed", type=int, default=0, help="training seed")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--scale-jitter", type=_range_text, default=None, metavar="LO,HI",
                   help="pepperq train --scale-jitter (default: the few-shot recipe's); e.g. 0.8,2.5: simulated "
                        "fruit up to 2.5x their rendered size, for Laboro's close-up tomatoes")
    p.add_argument("--backbone-lr-factor", type=probability, default=None, metavar="F",
                   help="pepperq train --backbone-lr-factor (default: the few-shot recipe's)")
    p.add_argument("--out", type=Path, default=OUT)
    args = p.parse_args(argv)
    if not (args.data / "test" / "annotations.json").is_file():
        print(f"{args.data}: no Laboro Tomato test split here; skipped (see benchmarks/README.md)")
        return 0
    pepperq = [sys.executable, "-m", "pepperq.cli"]
    with tempfile.TemporaryDirectory(prefix="laboro-transfer-") as tmp:
        work = args.work or Path(tmp)
        coco, run_dir = work / "coco", work / "run"
        farms = [(coco, work / "captures", simulate_args(args))]
        if args.extra_crop:
            farms.append((work / f"coco_{args.extra_crop}", work / f"captures_{args.extra_crop}",
                          simulate_args(args, args.extra_crop, 1)))
        sim_settings = [f[2] for f in farms] if args.extra_crop else simulate_args(args)
        _check_reuse(work, {"simulate": sim_settings, "train": train_args(args)})
        sim_s = train_s = None  # None: the step's output was in --work already
        if not _made(work, "simulate") or not all((c / "annotations.json").is_file() for c, _, _ in farms):
            t0 = time.perf_counter()
            for farm_coco, captures, farm_args in farms:
                if not (farm_coco / "annotations.json").is_file():
                    run(pepperq + ["simulate", "--out", str(captures), "--coco", str(farm_coco), *farm_args])
            sim_s = round(time.perf_counter() - t0, 1)
        if not _made(work, "train"):
            t0 = time.perf_counter()
            data = [x for c, _, _ in farms for x in ("--coco", str(c / "annotations.json"), "--images", str(c))]
            run(pepperq + ["train", *data, "--out", str(run_dir), *train_args(args)])
            train_s = round(time.perf_counter() - t0, 1)
        scored = {}
        for key, (ann, images) in {"test": (args.data / "test" / "annotations.json", args.data / "test" / "images"),
                                   "holdout": eval_sets(args.data, work, "holdout")["model"]}.items():
            run(pepperq + ["evaluate", "--model", str(run_dir / "model.safetensors"), "--threads", str(args.threads),
                           "--coco", str(ann), "--images", str(images), "--category-map", CATEGORY_MAP,
                           "--out", str(work / f"ev_{key}"), "--exist-ok"])
            scored[key] = scores(work / f"ev_{key}" / "results.json")
        history = [json.loads(x) for x in (run_dir / "history.jsonl").read_text().splitlines()]
        row = {
            "simulator": {"args": sim_settings,
                          "images": sum(len(json.loads((c / "annotations.json").read_text())["images"])
                                        for c, _, _ in farms)},
            "backbone": args.backbone, "train_args": train_args(args),
            "steps": max((h.get("step", 0) for h in history), default=0),
            "seconds": {"simulate": sim_s, "train": train_s},
            **scored,
            "measured_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "machine": platform.machine(),
        }
    print(json.dumps(row))
    rows = json.loads(args.out.read_text())["runs"] if args.out.is_file() else []
    key = ("simulator", "backbone", "train_args")
    rows = [r for r in rows if [r[k]["args"] if k == "simulator" else r[k] for k in key]
            != [row[k]["args"] if k == "simulator" else row[k] for k in key]] + [row]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"benchmark": "bench_laboro_transfer.py", "runs": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
