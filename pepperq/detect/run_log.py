"""A training run's ``results.csv`` and ``results.png``: what a researcher watches while a model trains.

``results.csv`` gets one row per optimiser step (``kind = train``: learning rate and losses) and one per
validation (``kind = val``: F1 at IoU 0.4 where P = R, the best F1 over thresholds, the average and per-class
quality accuracy), appended and flushed as they happen, so ``tail -f`` or a notebook can follow a run.
Every metric column is in percent (``*_pct``), the unit the commands print. ``results.png`` is redrawn from
it at every validation (matplotlib, Agg, written beside and renamed, so a viewer never sees half a file).

A resumed run continues the file: rows after the checkpoint it resumes from are dropped first (those
steps are trained again), so no step appears twice.
"""

from __future__ import annotations

import csv
import logging
import os
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

__all__ = ["LOSS_COLUMNS", "RESULTS_CSV", "RESULTS_PNG", "RunLog", "plot_results", "read_results"]

log = logging.getLogger(__name__)

RESULTS_CSV = "results.csv"
RESULTS_PNG = "results.png"
#: Loss columns: the total, torchvision's four, Parallel-FRCNN's quality loss (empty for MultiClass).
LOSS_COLUMNS = ("loss", "loss_classifier", "loss_box_reg", "loss_objectness", "loss_rpn_box_reg", "loss_quality")


def _columns(qualities: Sequence[str]) -> list[str]:
    return (["kind", "step", "epoch", "wall_s", "lr", *LOSS_COLUMNS, "val_f1_04_pct", "val_best_f1_04_pct",
             "val_quality_acc_pct"] + [f"val_acc_{q}_pct" for q in qualities])


def read_results(path: str | Path) -> list[dict[str, str]]:
    """The rows of a ``results.csv`` (empty if there is none)."""
    path = Path(path)
    if not path.is_file():
        return []
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def _pct(value: float | None) -> str:
    return "" if value is None else f"{100.0 * value:.2f}"


def _acc(value: float | None) -> str:
    return "" if value is None else f"{value:.2f}"


class RunLog:
    """Appends a run's steps and validations to ``results.csv`` and redraws ``results.png``.

    Args:
        run_dir: the run folder.
        qualities: the model's quality names (one accuracy column each).
        keep_upto_step: rows of an earlier session with a step above this are dropped (a resumed run
            repeats them); 0 for a new run starts the file afresh.
    """

    def __init__(self, run_dir: str | Path, qualities: Sequence[str], keep_upto_step: int = 0) -> None:
        self.csv_path = Path(run_dir) / RESULTS_CSV
        self.png_path = Path(run_dir) / RESULTS_PNG
        self.columns = _columns(qualities)
        self.qualities = tuple(qualities)
        kept = [r for r in read_results(self.csv_path) if _int(r.get("step")) <= keep_upto_step] if keep_upto_step else []
        self._t0 = time.monotonic() - max((_float(r.get("wall_s")) or 0.0 for r in kept), default=0.0)
        tmp = self.csv_path.with_suffix(".csv.tmp")
        with open(tmp, "w", newline="", encoding="utf-8") as fh:
            writer = csv.DictWriter(fh, self.columns, extrasaction="ignore")
            writer.writeheader()
            writer.writerows(kept)
        os.replace(tmp, self.csv_path)
        self._fh = open(self.csv_path, "a", newline="", encoding="utf-8")
        self._writer = csv.DictWriter(self._fh, self.columns, extrasaction="ignore")

    def _write(self, row: Mapping[str, Any]) -> None:
        self._writer.writerow({"wall_s": f"{time.monotonic() - self._t0:.1f}", **row})
        self._fh.flush()

    def step(self, step: int, epoch: int, lr: float, losses: Mapping[str, float]) -> None:
        """One optimiser step's learning rate and losses (``loss`` = the total that was minimised)."""
        self._write({"kind": "train", "step": step, "epoch": epoch, "lr": f"{lr:.6g}",
                     **{k: f"{float(v):.5f}" for k, v in losses.items() if k in LOSS_COLUMNS}})

    def validation(self, step: int, epoch: int, summary: Mapping[str, Any]) -> None:
        """One validation (the summary of :func:`pepperq.detect.train._val_summary`: F1 as 0-1 fractions,
        accuracies in percent), then redraw the plot."""
        per_class = summary.get("val_quality_per_class") or {}
        self._write({"kind": "val", "step": step, "epoch": epoch,
                     "val_f1_04_pct": _pct(summary.get("val_f1_04")),
                     "val_best_f1_04_pct": _pct(summary.get("val_best_f1_04")),
                     "val_quality_acc_pct": _acc(summary.get("val_quality_acc")),
                     **{f"val_acc_{q}_pct": _acc(per_class.get(q)) for q in self.qualities}})
        self.plot()

    def plot(self) -> Path | None:
        """Redraw ``results.png`` from ``results.csv``; a plotting failure is logged, never stops training."""
        try:
            return plot_results(self.csv_path, self.png_path)
        except Exception as exc:  # noqa: BLE001 - a plot must not kill an hour of training
            log.warning("%s: could not draw the training curves: %s", self.png_path, exc)
            return None

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()
            self.plot()


def _int(text: Any) -> int:
    try:
        return int(float(text))
    except (TypeError, ValueError):
        return 0


def _float(text: Any) -> float | None:
    try:
        return float(text)
    except (TypeError, ValueError):
        return None


def plot_results(csv_path: str | Path, png_path: str | Path) -> Path:
    """Draw a ``results.csv``: losses over steps (left), validation F1 and quality accuracy in % (right)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_results(csv_path)
    train = [r for r in rows if r.get("kind") == "train"]
    val = [r for r in rows if r.get("kind") == "val"]
    fig, (ax_loss, ax_val) = plt.subplots(1, 2, figsize=(10, 4))
    for col in LOSS_COLUMNS:
        pts = [(_int(r["step"]), _float(r.get(col))) for r in train]
        # A loss of exactly 0 (e.g. no box in a crop) cannot go on the log axis: it is a gap in the line.
        pts = [(s, v if v > 0 else float("nan")) for s, v in pts if v is not None]
        if any(v == v for _, v in pts):
            ax_loss.plot(*zip(*pts), label=col, linewidth=2.0 if col == "loss" else 1.0,
                         alpha=1.0 if col == "loss" else 0.7)
    ax_loss.set_xlabel("step")
    ax_loss.set_ylabel("loss")
    ax_loss.set_title("training losses")
    ax_loss.grid(alpha=0.3)
    if ax_loss.lines:
        ax_loss.set_yscale("log")
        ax_loss.legend(fontsize=7)
    for col, label, style in (("val_f1_04_pct", "F1 @ IoU 0.4 (P = R)", "o-"),
                              ("val_best_f1_04_pct", "best F1 @ IoU 0.4", "s--"),
                              ("val_quality_acc_pct", "quality accuracy (average)", "^-")):
        pts = [(_int(r["step"]), _float(r.get(col))) for r in val]
        pts = [(s, v) for s, v in pts if v is not None]
        if pts:
            ax_val.plot(*zip(*pts), style, label=label, markersize=4)
    ax_val.set_xlabel("step")
    ax_val.set_ylabel("%")
    ax_val.set_ylim(0, 100)
    ax_val.set_title("validation")
    ax_val.grid(alpha=0.3)
    if ax_val.lines:
        ax_val.legend(fontsize=7, loc="lower right")
    else:
        ax_val.text(0.5, 0.5, "no validation yet", ha="center", va="center", transform=ax_val.transAxes)
    fig.tight_layout()
    png_path = Path(png_path)
    tmp = png_path.with_name(png_path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, png_path)
    return png_path
