"""Training Parallel-FRCNN / MultiClass-FRCNN from scratch (CPU), with validation, checkpoints and resume.

A run directory holds::

    last.safetensors    weights + config after the latest checkpoint (fp32)
    best.safetensors    weights with the best validation F1 at IoU 0.4 (fp32)
    model.safetensors   the final weights (fp16; what is shipped)
    state.pt            optimiser/scheduler/progress, loaded with ``torch.load(weights_only=True)``
                        (tensors and plain containers only: no pickled code runs)
    history.jsonl       one JSON line per logged step and per validation (F1 as 0-1 fractions, accuracy in %)
    results.csv         one row per step (losses) and per validation (F1, quality accuracy in %), appended
                        as training goes; results.png its plot, redrawn at every validation (run_log.py)

A run never replaces another silently: :func:`train_detector` refuses a folder holding a run unless
asked to resume it or to overwrite it, and :func:`new_run_dir` picks ``out``, ``out2``, ``out3``, ...
for a new one, as common training CLIs do.
"""

from __future__ import annotations

import itertools
import json
import logging
import math
import random
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch

from pepperq.config import DetectorConfig
from pepperq.detect.data import AugmentSettings, DetectionDataset, Sample, collate
from pepperq.detect.inference import outputs_to_detections
from pepperq.detect.models import BACKBONES, build_model, dead_levels
from pepperq.detect.run_log import RunLog
from pepperq.detect.weights import load_weights, save_weights
from pepperq.detect.metrics import FrameTruth, evaluate_detections
from pepperq.types import QualityClasses

__all__ = ["PARAMETER_GROUPS", "RUN_FILES", "TrainSettings", "TrainResult", "init_from_model", "new_run_dir",
           "train_detector", "evaluate_model", "predict_samples", "parse_quality_weights", "quality_loss_factor",
           "total_loss"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainSettings:
    """Optimisation settings (AdamW, linear warm-up then cosine decay over the steps or the time budget).

    Attributes:
        epochs: passes over the training set.
        max_steps: stop after this many optimiser steps even if epochs remain (``None``: the epochs
            decide). A step budget means the same on any machine and for any number of images; the
            learning-rate schedule runs over ``min(epochs * steps_per_epoch, max_steps)``.
        batch_size: images per step.
        lr: peak learning rate.
        weight_decay: AdamW weight decay.
        warmup_iters: linear warm-up steps from lr/100.
        grad_clip: max gradient norm.
        seed: seeds torch, numpy, python and the per-item augmentation.
        max_minutes: stop (and save) after this wall time; ``None`` = no limit.
        checkpoint_every_iters: write ``last.safetensors`` + ``state.pt`` this often.
        val_every_epochs: validate every N epochs (and at the end); ignored when ``val_every_steps`` is set.
        val_every_steps: validate every N optimiser steps instead (and at the end). With a handful of
            images an epoch is one or two steps, so epoch-based validation and patience measure almost
            nothing; steps keep the same meaning whatever the data set's size.
        max_val_images: validate on at most this many images (speed).
        num_threads: torch threads (``None`` = torch default).
        augment: augmentation settings.
        crop_px: train on random crop_px squares at the network's input scale (``None``: whole
            frames). A 256 px crop costs about a third of a 512x384 frame.
        freeze_backbone_iters: fine-tuning: keep the backbone (not the FPN) fixed for the first this
            many steps, so the fresh layers settle before their gradients reach it (0 = never).
        backbone_lr_factor: the backbone body's learning rate as a fraction of ``lr`` (the FPN and heads take
            ``lr``); 0 keeps the body fixed throughout. AdamW at lr 1e-3 moves every pretrained weight by about
            1e-3 a step: it drove EfficientNet-Lite0's stride-32 stage to saturate its ReLU6 everywhere, so that
            level's output no longer depended on the image (model card, "The dead stride-32 stage").
        patience_vals: early stopping: stop when this many validations in a row did not improve the
            best validation F1 @ IoU 0.4 (``None`` = never; the count is saved with the checkpoint, so
            it carries across ``--resume``). With ``val_every_steps`` the patience is
            ``patience_vals * val_every_steps`` steps.
            ``best.safetensors`` keeps the best weights either way.
        quality_weights: Parallel-FRCNN: per-quality class weights of the quality cross-entropy (one per
            quality, in order; ``None`` = unweighted, the paper's loss). See :func:`parse_quality_weights`.
        quality_ramp_iters: Parallel-FRCNN: the quality loss enters the total with weight
            ``min(1, step / quality_ramp_iters)``, so detection is learnt first (0 = full weight from the
            start, the paper's L = Ld + Lq). See :func:`quality_loss_factor`.
    """

    epochs: int = 12
    max_steps: int | None = None
    batch_size: int = 4
    lr: float = 2e-3
    weight_decay: float = 1e-4
    warmup_iters: int = 200
    grad_clip: float = 10.0
    seed: int = 0
    max_minutes: float | None = None
    checkpoint_every_iters: int = 200
    val_every_epochs: int = 1
    val_every_steps: int | None = None
    max_val_images: int = 150
    num_threads: int | None = None
    augment: AugmentSettings = field(default_factory=AugmentSettings)
    crop_px: int | None = None
    freeze_backbone_iters: int = 0
    backbone_lr_factor: float = 1.0
    patience_vals: int | None = None
    quality_weights: tuple[float, ...] | None = None
    quality_ramp_iters: int = 0

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1:
            raise ValueError(f"epochs and batch_size must be >= 1, got {self.epochs}, {self.batch_size}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1 or None, got {self.max_steps}")
        if self.val_every_steps is not None and self.val_every_steps < 1:
            raise ValueError(f"val_every_steps must be >= 1 or None, got {self.val_every_steps}")
        if self.quality_ramp_iters < 0:
            raise ValueError(f"quality_ramp_iters must be >= 0, got {self.quality_ramp_iters}")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if not 0.0 <= self.backbone_lr_factor <= 1.0:
            raise ValueError(f"backbone_lr_factor must be in [0, 1], got {self.backbone_lr_factor}")
        if self.quality_weights is not None:
            w = tuple(float(v) for v in self.quality_weights)
            if not w or any(not math.isfinite(v) or v <= 0 for v in w):
                raise ValueError(f"quality_weights must be positive finite numbers, got {self.quality_weights}")
            object.__setattr__(self, "quality_weights", w)


def parse_quality_weights(
    text: str, qualities: Sequence[str], boxes_per_quality: Mapping[str, int]
) -> tuple[float, ...] | None:
    """The ``--quality-weights`` option: ``none``, ``auto`` or one number per quality.

    ``auto`` weights each quality by the inverse square root of its training box count, scaled to
    mean 1 (a class 4x rarer gets twice the weight; milder than inverse frequency, which over-corrects
    and costs the common classes accuracy). A quality with no boxes gets the largest weight.

    Raises:
        ValueError: not ``none``/``auto``, wrong count, or a non-positive number.
    """
    text = text.strip().lower()
    if text in ("", "none"):
        return None
    if text == "auto":
        counts = np.array([float(boxes_per_quality.get(q, 0)) for q in qualities])
        if not (counts > 0).any():
            raise ValueError("'auto' needs training boxes, found none")
        counts[counts == 0] = counts[counts > 0].min()
        w = 1.0 / np.sqrt(counts)
        return tuple(float(v) for v in w / w.mean())
    try:
        w = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"expected 'none', 'auto' or {len(qualities)} comma-separated numbers, got {text!r}") from None
    if len(w) != len(qualities):
        raise ValueError(f"got {len(w)} weights for {len(qualities)} qualities {list(qualities)}")
    if any(not math.isfinite(v) or v <= 0 for v in w):
        raise ValueError(f"weights must be positive numbers, got {text!r}")
    return w


@dataclass
class TrainResult:
    """What a run produced."""

    run_dir: Path
    final_model: Path
    best_model: Path | None
    iterations: int
    epochs_done: int
    wall_s: float
    best_val_f1: float | None
    history: list[dict]


#: The files a training run writes into its folder.
RUN_FILES: tuple[str, ...] = ("last.safetensors", "best.safetensors", "model.safetensors", "state.pt",
                              "history.jsonl", "results.csv", "results.png")


def new_run_dir(out: str | Path) -> Path:
    """The folder for a new run asked for at ``out``: ``out`` itself if it is missing or empty, else the
    first of ``out2``, ``out3``, ... this call creates (an existing one, empty or not, is passed over).

    Raises:
        OSError: a folder cannot be created.
    """
    out = Path(out)
    if not out.exists() or (out.is_dir() and not any(out.iterdir())):
        out.mkdir(parents=True, exist_ok=True)
        return out
    for n in itertools.count(2):
        candidate = out.with_name(f"{out.name}{n}")
        try:
            candidate.mkdir()  # atomic: two runs started at once never share a folder
            return candidate
        except FileExistsError:
            pass


def _earlier_run_files(run_dir: Path, resume: bool, overwrite: bool) -> list[Path]:
    """The files of an earlier run a new run replaces; refused unless ``overwrite`` (a resumed run keeps them)."""
    earlier = [] if resume else [run_dir / n for n in RUN_FILES if (run_dir / n).exists()]
    if earlier and not overwrite:
        raise ValueError(f"{run_dir} holds a training run ({', '.join(p.name for p in earlier)}): resume it, "
                         "train into a new folder, or overwrite it explicitly")
    return earlier


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)


def _lr_factor(step: int, total: int, warmup: int, time_progress: float = 0.0) -> float:
    """Linear warm-up, then cosine decay to 2 % over the steps — or over the time budget, whichever is further."""
    if step < warmup:
        return 0.01 + 0.99 * step / max(1, warmup)
    progress = max((step - warmup) / max(1, total - warmup), time_progress)
    return 0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


def quality_loss_factor(step: int, ramp_iters: int) -> float:
    """The weight of the quality loss at ``step``: linear from 0 to 1 over ``ramp_iters`` steps (0: always 1)."""
    return 1.0 if ramp_iters <= 0 else min(1.0, step / ramp_iters)


def total_loss(losses: dict[str, torch.Tensor], quality_factor: float = 1.0) -> torch.Tensor:
    """The training loss: the sum of the model's losses, the quality loss (if any) times ``quality_factor``."""
    return sum(v * quality_factor if k == "loss_quality" else v for k, v in losses.items())


def predict_samples(model: torch.nn.Module, config: DetectorConfig, samples: Sequence[Sample], batch_size: int = 4):
    """Run ``model`` (eval mode) over samples. Returns a list of Detections in order."""
    ds = DetectionDataset(samples, config.variant, augment=None)
    model.eval()
    out = []
    with torch.inference_mode():
        for start in range(0, len(ds), batch_size):
            images = [ds[i][0] for i in range(start, min(len(ds), start + batch_size))]
            out.extend(outputs_to_detections(o, config) for o in model(images))
    return out


def evaluate_model(model, config: DetectorConfig, samples: Sequence[Sample], **kwargs) -> dict:
    """:func:`pepperq.detect.metrics.evaluate_detections` of ``model`` on ``samples``."""
    preds = predict_samples(model, config, samples)
    truths = [FrameTruth(s.xyxy, s.quality, s.juvenile, s.ignore_xyxy) for s in samples]
    kwargs.setdefault("per_quality", config.variant == "multiclass")
    return evaluate_detections(preds, truths, QualityClasses(config.qualities), **kwargs)


def _val_summary(result: dict) -> dict:
    d = result["detection"]["0.4"]
    q = result["quality"]
    s = {"val_f1_04": d["f1_equal_pr"]["f1"], "val_best_f1_04": d["best_f1"]["f1"],
         "val_quality_acc": q["average_accuracy"], "val_quality_per_class": q["accuracy_per_quality"]}
    if "per_quality" in result:
        s["val_f1_04_per_quality"] = {k: v["0.4"]["f1_equal_pr"]["f1"] for k, v in result["per_quality"].items()}
    return s


def _set_transform_size(model, crop_px: int | None, config: DetectorConfig) -> None:
    """Crop training feeds images already at network scale: make the R-CNN transform leave them alone."""
    if crop_px is None:
        model.transform.min_size, model.transform.max_size = (config.min_size,), config.max_size
    else:
        model.transform.min_size, model.transform.max_size = (crop_px,), crop_px


#: Parameter groups of a Parallel-/MultiClass-FRCNN, by state-dict prefix, in network order.
PARAMETER_GROUPS: tuple[tuple[str, str], ...] = (
    ("backbone", "backbone.body."),
    ("fpn", "backbone.fpn."),
    ("rpn", "rpn."),
    ("box head", "roi_heads.box_head."),
    ("classifier", "roi_heads.box_predictor.cls_score."),
    ("box regressor", "roi_heads.box_predictor.bbox_pred."),
    ("quality layer", "roi_heads.quality_predictor."),
)


def _group_of(key: str) -> str:
    for name, prefix in PARAMETER_GROUPS:
        if key.startswith(prefix):
            return name
    return "other"


def init_from_model(model: torch.nn.Module, config: DetectorConfig, path: str | Path) -> dict[str, str]:
    """Initialise ``model`` from a trained pepperq model file, keeping what still means the same thing.

    The backbone, FPN, RPN and box head do not depend on the quality classes and are always taken.
    The classifier and box regressor are per class in MultiClass-FRCNN, and the quality layer is
    per quality in Parallel-FRCNN: they are taken only when the variant and the quality names (in
    order) are the same as the init model's, and otherwise start fresh (their tensors would mean
    other classes, or do not fit). Parallel's fruit/background classifier and box regressor are
    class-agnostic and are taken from a Parallel init model whatever its qualities.

    Args:
        model: a freshly built model for ``config``.
        config: its config.
        path: the init model (``.safetensors`` from ``pepperq train``).

    Returns:
        group name -> ``"taken"`` or ``"fresh (why)"``, in network order (see :data:`PARAMETER_GROUPS`).

    Raises:
        ValueError: the init model has another backbone or input size: nothing but the RPN would fit.
    """
    path = Path(path)
    state, init_cfg, _ = load_weights(path)
    if init_cfg.backbone != config.backbone:
        raise ValueError(f"{path}: init model has backbone {init_cfg.backbone!r}, this run {config.backbone!r}; "
                         f"fine-tune with --backbone {init_cfg.backbone}")
    same_classes = init_cfg.qualities == config.qualities
    class_specific = {"quality layer"} if config.variant == "parallel" else {"classifier", "box regressor"}
    if init_cfg.variant != config.variant:
        class_specific = {"classifier", "box regressor", "quality layer"}
    own = model.state_dict()
    usable, groups = {}, {}
    for name, prefix in PARAMETER_GROUPS:
        keys = [k for k in own if k.startswith(prefix)]
        if not keys:
            continue
        if name in class_specific and not (same_classes and init_cfg.variant == config.variant):
            why = (f"variant {init_cfg.variant} -> {config.variant}" if init_cfg.variant != config.variant
                   else f"qualities {list(init_cfg.qualities)} -> {list(config.qualities)}")
            groups[name] = f"fresh ({why})"
            continue
        fits = [k for k in keys if k in state and state[k].shape == own[k].shape]
        if len(fits) == len(keys):
            groups[name] = "taken"
            usable.update({k: state[k] for k in keys})
        else:
            groups[name] = f"fresh ({len(keys) - len(fits)}/{len(keys)} tensors missing or of another shape)"
    other = [k for k in own if _group_of(k) == "other" and k in state and state[k].shape == own[k].shape]
    usable.update({k: state[k] for k in other})
    model.load_state_dict(usable, strict=False)
    taken = [g for g, v in groups.items() if v == "taken"]
    fresh = "; ".join(f"{g} {v[len('fresh '):]}" for g, v in groups.items() if v != "taken")
    log.info("init from %s (%s, qualities %s): taken %s; started fresh: %s", path, init_cfg.variant,
             list(init_cfg.qualities), ", ".join(taken) or "nothing", fresh or "nothing")
    return groups


def train_detector(
    train_samples: Sequence[Sample],
    val_samples: Sequence[Sample],
    config: DetectorConfig,
    settings: TrainSettings,
    run_dir: str | Path,
    resume: bool = False,
    init: str | Path | None = None,
    info: Mapping[str, Any] | None = None,
    on_step: Callable[[int, int, dict], None] | None = None,
    overwrite: bool = False,
) -> TrainResult:
    """Train a detector and write its run directory.

    Args:
        train_samples, val_samples: from :func:`pepperq.detect.data.load_coco` (+ split).
        config: model config (variant, qualities, sizes, backbone).
        settings: optimisation settings.
        run_dir: output folder.
        resume: continue from ``run_dir/last.safetensors`` + ``state.pt``.
        init: initialise matching tensors from another model file (fine-tuning).
        info: extra metadata stored in the saved models (data description, command).
        on_step: called after every step with (step, total_steps, losses) — the CLI's progress bar.
        overwrite: a new run (not ``resume``) in a folder holding a run's files (:data:`RUN_FILES`)
            removes them first; without it such a folder is refused (see :func:`new_run_dir`).

    Returns:
        A :class:`TrainResult`.

    Raises:
        ValueError: no training samples; resume asked but nothing to resume, or config mismatch;
            ``run_dir`` holds a run and neither ``resume`` nor ``overwrite`` is set.
    """
    if not train_samples:
        raise ValueError("no training images")
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    replaced = _earlier_run_files(run_dir, resume, overwrite)
    torch.set_flush_denormal(True)
    if settings.num_threads:
        torch.set_num_threads(settings.num_threads)
    _seed_everything(settings.seed)
    # A new model starts its backbone from ImageNet weights where the backbone has them (BackboneSpec.pretrained).
    pretrained = not resume and init is None and BACKBONES[config.backbone].pretrained is not None
    model = _new_model(config, settings, pretrained)
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = _optimizer(params, settings, list(model.backbone.body.parameters()))
    dataset = DetectionDataset(train_samples, config.variant, settings.augment, seed=settings.seed,
                               crop_px=settings.crop_px, network_min_size=config.min_size,
                               network_max_size=config.max_size)
    meta = _run_meta(info, settings, config, pretrained)
    progress = _Progress()
    if resume:
        progress = _resume(run_dir, model, optimizer, config)
    elif init is not None:
        meta["init"] = {"model": str(init), "groups": init_from_model(model, config, init)}
    if replaced:
        log.warning("%s: replacing the earlier run's %s", run_dir, ", ".join(p.name for p in replaced))
        for p in replaced:
            p.unlink()
    run = _Run(model, optimizer, params, dataset, val_samples, config, settings, run_dir, meta, progress, on_step)
    try:
        epochs_done = run.fit()
        dead = _check_levels(model, dataset)
        if dead is not None:
            meta["dead_levels"] = dead
        final = save_weights(run_dir / "model.safetensors", model.state_dict(), config,
                             {**meta, "step": progress.step}, half=True)
    finally:
        run.close()
    wall = run.elapsed_s()
    log.info("training finished: %d steps in %.1f min", progress.step, wall / 60)
    return TrainResult(run_dir, final, run.best_path if run.best_path.is_file() else None, progress.step,
                       epochs_done, wall, progress.best_f1, run.history)


def _check_levels(model: torch.nn.Module, dataset: DetectionDataset, n: int = 4) -> list[str] | None:
    """The trained model's dead FPN inputs (:func:`~pepperq.detect.models.dead_levels`) on the first ``n``
    training images, warned about; ``None`` when there are too few images to tell."""
    plain = DetectionDataset(dataset.samples[:n], dataset.variant, augment=None)
    if len(plain) < 2:
        return None
    dead = dead_levels(model, [plain[i][0] for i in range(len(plain))])
    if dead:
        log.warning("backbone level(s) %s give the same output for every image: that stage is dead and its FPN "
                    "levels cannot find fruit (train the backbone slower: --backbone-lr-factor 0.1)", ", ".join(dead))
    return dead


def _new_model(config: DetectorConfig, settings: TrainSettings, pretrained: bool) -> torch.nn.Module:
    """The untrained model, with the settings' quality-loss class weights.

    Raises:
        ValueError: quality weights for the multi-class variant, or not one per quality.
    """
    model = build_model(config, pretrained_backbone=pretrained)
    if settings.quality_weights is not None:
        if config.variant != "parallel":
            raise ValueError("quality_weights apply to the parallel variant only")
        if len(settings.quality_weights) != len(config.qualities):
            raise ValueError(f"quality_weights has {len(settings.quality_weights)} values for "
                             f"{len(config.qualities)} qualities {list(config.qualities)}")
        model.roi_heads.quality_weight = torch.tensor(settings.quality_weights, dtype=torch.float32)
    return model


def _optimizer(params: list[torch.nn.Parameter], settings: TrainSettings,
               body: Sequence[torch.nn.Parameter] = ()) -> torch.optim.Optimizer:
    """AdamW, with weight decay on weight matrices and kernels only (not on biases and norm scales).

    Each group's ``lr_factor`` scales the scheduled learning rate: ``settings.backbone_lr_factor`` for the
    backbone body's parameters (``body``), 1 for the rest. At a factor of 1 the body shares the two groups, as
    before the factor existed, so the optimiser state of earlier runs still resumes.
    """
    in_body = {id(p) for p in body} if settings.backbone_lr_factor != 1.0 else set()
    groups = []
    for factor, members in ((1.0, [p for p in params if id(p) not in in_body]),
                            (settings.backbone_lr_factor, [p for p in params if id(p) in in_body])):
        decay = [p for p in members if p.ndim > 1]
        no_decay = [p for p in members if p.ndim <= 1]
        groups += [{"params": g, "weight_decay": wd, "lr_factor": factor}
                   for g, wd in ((decay, settings.weight_decay), (no_decay, 0.0)) if g or factor == 1.0]
    return torch.optim.AdamW(groups, lr=settings.lr)


def _run_meta(info: Mapping[str, Any] | None, settings: TrainSettings, config: DetectorConfig,
              pretrained: bool) -> dict[str, Any]:
    """The metadata saved with every model file of the run: ``info``, the train settings, the backbone's start."""
    meta = {"name": info.get("name") if info else None, **dict(info or {}),
            "train_settings": {k: (asdict(v) if hasattr(v, "__dataclass_fields__") else v)
                               for k, v in asdict(settings).items()}}
    if pretrained:
        meta["backbone_init"] = BACKBONES[config.backbone].pretrained
    return meta


@dataclass
class _Progress:
    """Where a run stands: what ``state.pt`` saves besides the optimiser (the position is where training resumes)."""

    step: int = 0
    epoch: int = 0
    batch_in_epoch: int = 0
    best_f1: float | None = None
    #: Validations since the best one (early stopping).
    stale_vals: int = 0
    #: Wall time of earlier sessions of a resumed run, s.
    elapsed_before_s: float = 0.0


def _resume(run_dir: Path, model: torch.nn.Module, optimizer: torch.optim.Optimizer,
            config: DetectorConfig) -> _Progress:
    """Load the run's last weights and optimiser state; returns its progress.

    Raises:
        ValueError: nothing to resume, or the saved config differs from ``config``.
    """
    last_path, state_path = run_dir / "last.safetensors", run_dir / "state.pt"
    if not (last_path.is_file() and state_path.is_file()):
        raise ValueError(f"{run_dir}: nothing to resume (need last.safetensors and state.pt)")
    state, saved_cfg, _ = load_weights(last_path)
    if saved_cfg != config:
        raise ValueError(f"{last_path}: saved config {saved_cfg} differs from the requested {config}")
    model.load_state_dict(state)
    st = torch.load(state_path, weights_only=True)
    # The optimiser's groups carry the backbone's rate (lr_factor): a resume with another one would either fail
    # inside torch (another number of groups) or silently keep the saved rate (load_state_dict restores it).
    saved = sorted({float(g.get("lr_factor", 1.0)) for g in st["optimizer"]["param_groups"]})
    wanted = sorted({float(g.get("lr_factor", 1.0)) for g in optimizer.param_groups})
    if saved != wanted:
        raise ValueError(f"{state_path}: the run was trained with the backbone's learning-rate factor(s) {saved}, "
                         f"not {wanted}: resume with its --backbone-lr-factor")
    optimizer.load_state_dict(st["optimizer"])
    progress = _Progress(
        step=int(st["step"]), epoch=int(st["epoch"]), batch_in_epoch=int(st["batch_in_epoch"]),
        best_f1=None if float(st["best_f1"]) < 0 else float(st["best_f1"]),
        stale_vals=int(st.get("stale_vals", 0)),  # runs saved before this key start again at 0
        elapsed_before_s=float(st["elapsed_s"]),
    )
    torch.set_rng_state(st["torch_rng"])
    log.info("resumed %s at epoch %d batch %d (step %d)", run_dir, progress.epoch, progress.batch_in_epoch,
             progress.step)
    return progress


class _Run:
    """One session of a training run: steps, checkpoints, validation and the history file of ``run_dir``."""

    def __init__(self, model, optimizer, params, dataset: DetectionDataset, val_samples: Sequence[Sample],
                 config: DetectorConfig, settings: TrainSettings, run_dir: Path, meta: dict, progress: _Progress,
                 on_step: Callable[[int, int, dict], None] | None) -> None:
        self.model, self.optimizer, self.params, self.dataset = model, optimizer, params, dataset
        self.val_samples, self.config, self.settings, self.meta = val_samples, config, settings, meta
        self.progress, self.on_step = progress, on_step
        self.state_path = run_dir / "state.pt"
        self.last_path = run_dir / "last.safetensors"
        self.best_path = run_dir / "best.safetensors"
        self.history: list[dict] = []
        self.steps_per_epoch = math.ceil(len(dataset) / settings.batch_size)
        self.total_steps = self.steps_per_epoch * settings.epochs
        if settings.max_steps is not None:
            self.total_steps = min(self.total_steps, settings.max_steps)
        self.budget_s = None if settings.max_minutes is None else 60.0 * settings.max_minutes
        self.last_position = [progress.epoch, progress.batch_in_epoch]
        self.backbone_params = list(model.backbone.body.parameters())
        self.t0 = time.monotonic()
        self._history_file = open(run_dir / "history.jsonl", "a", encoding="utf-8")
        self.results = RunLog(run_dir, config.qualities, keep_upto_step=progress.step)  # results.csv / .png

    def close(self) -> None:
        self._history_file.close()
        self.results.close()

    def elapsed_s(self) -> float:
        """Wall time of the whole run so far (earlier sessions included), s."""
        return self.progress.elapsed_before_s + time.monotonic() - self.t0

    def log(self, entry: dict) -> None:
        """Append one entry to the history (in memory and ``history.jsonl``)."""
        self.history.append(entry)
        self._history_file.write(json.dumps(entry) + "\n")
        self._history_file.flush()

    def checkpoint(self, epoch: int, batch_in_epoch: int) -> None:
        """Save ``last.safetensors`` and ``state.pt`` (written beside, then renamed) at this position."""
        p = self.progress
        self.last_position[:] = [epoch, batch_in_epoch]
        save_weights(self.last_path, self.model.state_dict(), self.config, self.meta)
        tmp = self.state_path.with_suffix(".tmp")
        torch.save(
            {
                "optimizer": self.optimizer.state_dict(),
                "elapsed_s": self.elapsed_s(),
                "step": p.step,
                "epoch": epoch,
                "batch_in_epoch": batch_in_epoch,
                "best_f1": -1.0 if p.best_f1 is None else p.best_f1,
                "stale_vals": p.stale_vals,
                "torch_rng": torch.get_rng_state(),
            },
            tmp,
        )
        tmp.replace(self.state_path)

    def validate(self, epoch: int) -> None:
        """Evaluate on (up to ``max_val_images``) validation images at full size; save ``best`` on a better F1."""
        p, s = self.progress, self.settings
        if not self.val_samples:
            return
        sub = list(self.val_samples)[: s.max_val_images]
        _set_transform_size(self.model, None, self.config)
        summary = _val_summary(evaluate_model(self.model, self.config, sub))
        _set_transform_size(self.model, s.crop_px, self.config)
        self.model.train()
        self.log({"type": "val", "epoch": epoch, "step": p.step, **summary})
        self.results.validation(p.step, epoch, summary)
        acc = summary["val_quality_acc"]
        log.info("epoch %d val: F1@0.4 %.1f %%, quality acc %s %%", epoch, 100 * summary["val_f1_04"],
                 "n/a" if acc is None else f"{acc:.1f}")
        p.stale_vals += 1
        if p.best_f1 is None or summary["val_f1_04"] > p.best_f1:
            p.stale_vals = 0
            p.best_f1 = summary["val_f1_04"]
            save_weights(self.best_path, self.model.state_dict(), self.config,
                         {**self.meta, "val": summary, "step": p.step})

    def fit(self) -> int:
        """Train from the saved position to the last epoch, the time limit or an early stop; returns epochs done."""
        p, s = self.progress, self.settings
        _set_transform_size(self.model, s.crop_px, self.config)
        if s.backbone_lr_factor == 0.0:
            for param in self.backbone_params:
                param.requires_grad_(False)
            log.info("backbone fixed throughout (backbone_lr_factor 0)")
        elif p.step < s.freeze_backbone_iters:
            for param in self.backbone_params:
                param.requires_grad_(False)
            log.info("backbone frozen for the first %d steps", s.freeze_backbone_iters)
        self.t0 = time.monotonic()
        self.model.train()
        stopped = early_stopped = False
        outcome = None
        start_epoch, start_batch = p.epoch, p.batch_in_epoch
        epoch = start_epoch
        for epoch in range(start_epoch, s.epochs):
            outcome = self._train_epoch(epoch, start_batch if epoch == start_epoch else 0)
            stopped, early_stopped = outcome == "time", outcome == "early"
            if stopped or early_stopped:
                break
            validate = (s.val_every_steps is None and (epoch + 1) % s.val_every_epochs == 0
                        and epoch + 1 < s.epochs)
            if validate:
                self.validate(epoch + 1)
            self.checkpoint(epoch + 1, 0)  # after validation: best F1 and the patience count are saved with it
            if validate and self._out_of_patience():
                log.info("early stop after epoch %d: %d validations without a better F1@0.4 than %.3f",
                         epoch + 1, p.stale_vals, p.best_f1)
                early_stopped = True
                break
        if not early_stopped:
            self.validate(epoch + (0 if stopped else 1))
            self.checkpoint(*self.last_position)  # the same position, with this validation's best F1 and patience
        _set_transform_size(self.model, None, self.config)
        return epoch + (0 if stopped or outcome == "early" else 1)

    def _out_of_patience(self) -> bool:
        s = self.settings
        return bool(s.patience_vals) and self.progress.stale_vals >= s.patience_vals

    def _train_epoch(self, epoch: int, first_batch: int) -> str | None:
        """One epoch's batches from ``first_batch``, checkpointing (and, with ``val_every_steps``, validating)
        on the way; returns ``"time"`` when the time ran out, ``"early"`` on an early stop, else ``None``."""
        p, s = self.progress, self.settings
        self.dataset.epoch = epoch
        order = np.random.default_rng([s.seed, epoch]).permutation(len(self.dataset))
        for b in range(first_batch, self.steps_per_epoch):
            idx = order[b * s.batch_size : (b + 1) * s.batch_size]
            self._step(*collate([self.dataset[int(i)] for i in idx]), epoch)
            natural_end = epoch + 1 == s.epochs and b + 1 == self.steps_per_epoch
            budget_end = s.max_steps is not None and p.step >= s.max_steps and not natural_end
            last_step = natural_end or budget_end
            if s.val_every_steps and p.step % s.val_every_steps == 0 and self.val_samples and not last_step:
                self.validate(epoch)
                self.checkpoint(epoch, b + 1)
                if self._out_of_patience():
                    log.info("early stop at step %d: %d validations (%d steps) without a better F1@0.4 than %.3f",
                             p.step, p.stale_vals, p.stale_vals * s.val_every_steps, p.best_f1)
                    return "early"
            elif p.step % s.checkpoint_every_iters == 0:
                self.checkpoint(epoch, b + 1)
            if self.budget_s is not None and self.elapsed_s() > self.budget_s:
                log.warning("time limit of %.1f min reached at step %d; stopping", s.max_minutes, p.step)
                self.checkpoint(epoch, b + 1)
                return "time"
            if budget_end:
                log.info("step budget of %d steps reached", s.max_steps)
                self.checkpoint(epoch, b + 1)
                return "time"  # like the time limit: stop here, validate and save the final model
        return None

    def _step(self, images, targets, epoch: int) -> None:
        """One optimiser step on a batch (learning-rate schedule, clipped gradients, backbone unfreezing, logging).

        Raises:
            FloatingPointError: the loss is not finite.
        """
        p, s = self.progress, self.settings
        losses = self.model(images, targets)
        loss = total_loss(losses, quality_loss_factor(p.step, s.quality_ramp_iters))
        if not torch.isfinite(loss):
            raise FloatingPointError(f"loss is {loss.item()} at step {p.step}: {({k: v.item() for k, v in losses.items()})}")
        lr = s.lr * _lr_factor(p.step, self.total_steps, s.warmup_iters,
                               0.0 if self.budget_s is None else self.elapsed_s() / self.budget_s)
        for g in self.optimizer.param_groups:
            g["lr"] = lr * g.get("lr_factor", 1.0)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.params, s.grad_clip)
        self.optimizer.step()
        p.step += 1
        if p.step == s.freeze_backbone_iters and s.backbone_lr_factor > 0.0:
            for param in self.backbone_params:
                param.requires_grad_(True)
            log.info("backbone unfrozen at step %d", p.step)
        vals = {k: float(v.detach()) for k, v in losses.items()}
        vals["loss"] = float(loss.detach())
        self.results.step(p.step, epoch, lr, vals)
        if self.on_step is not None:
            self.on_step(p.step, self.total_steps, vals)
        if p.step % 20 == 0:
            self.log({"type": "train", "epoch": epoch, "step": p.step, "lr": lr,
                      "elapsed_s": round(time.monotonic() - self.t0, 1), **vals})
