"""Contact sheets: a grid of simulated frames (both foliage levels, several positions) to judge realism."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import cv2
import numpy as np

from pepperq.capture.ground_truth import load_ground_truth
from pepperq.capture.manifest import find_sub_regions, iter_dates, load_manifest
from pepperq.simulate.farm import QUALITY_NAMES
from pepperq.simulate.spec import FarmSpec
from pepperq.simulate.writer import iter_frames

__all__ = ["render_preview"]

log = logging.getLogger(__name__)

_BOX_BGR = {"green": (80, 255, 80), "mixed": (0, 170, 255), "red": (60, 60, 255)}


def _tile(img: np.ndarray, boxes, caption: str, tile_width: int) -> np.ndarray:
    h, w = img.shape[:2]
    s = tile_width / w
    out = cv2.resize(img, (tile_width, int(round(h * s))), interpolation=cv2.INTER_AREA)
    for (x1, y1, x2, y2), q, vf in boxes:
        p1 = (int(x1 * s), int(y1 * s))
        p2 = (int(x2 * s) - 1, int(y2 * s) - 1)
        cv2.rectangle(out, p1, p2, _BOX_BGR.get(q, (255, 255, 255)), 1)
        cv2.putText(out, f"{vf:.2f}", (p1[0] + 2, p1[1] + 10), cv2.FONT_HERSHEY_PLAIN, 0.8, (255, 255, 255), 1)
    cv2.rectangle(out, (0, 0), (tile_width, 14), (0, 0, 0), -1)
    cv2.putText(out, caption, (3, 11), cv2.FONT_HERSHEY_PLAIN, 0.8, (255, 255, 255), 1)
    return out


def _grid(tiles: list[np.ndarray], cols: int) -> np.ndarray:
    th, tw = tiles[0].shape[:2]
    rows = (len(tiles) + cols - 1) // cols
    sheet = np.zeros((rows * (th + 4), cols * (tw + 4), 3), np.uint8)
    for k, t in enumerate(tiles):
        r, c = divmod(k, cols)
        sheet[r * (th + 4) : r * (th + 4) + t.shape[0], c * (tw + 4) : c * (tw + 4) + t.shape[1]] = t
    return sheet


def render_preview(
    source: str | Path | FarmSpec,
    out_png: str | Path,
    *,
    show_boxes: bool = True,
    frames_per_capture: int = 3,
    max_captures: int = 4,
    tile_width: int = 426,
    row: str | None = None,
    reference: str | Path | None = None,
) -> Path:
    """Write a contact sheet PNG: a few frames from captures of each foliage level, boxes optionally drawn.

    Each row of the sheet is one capture (date/row/sub-region, foliage level in the caption); the
    columns are frames spread over the capture. Boxes are coloured by quality and labelled with
    their visible fraction.

    Args:
        source: a captures folder written by :func:`pepperq.simulate.simulate_farm`, or a spec
            (rendered in memory, nothing else written).
        out_png: the PNG to write.
        show_boxes: draw the ground-truth boxes.
        frames_per_capture: columns.
        max_captures: at most this many captures (sheet rows); each foliage level is shown first.
        tile_width: px per tile.
        row: only this row (default: the first).
        reference: a folder of real frames (``*.jpg``, ``*.png``; e.g. ``../shared/reference``) shown in the
            sheet's last row(s), captioned ``real``, to judge the simulated frames against.

    Returns:
        ``out_png`` as a Path.

    Raises:
        ValueError / FileNotFoundError: nothing to show.
    """
    tiles: list[np.ndarray] = []
    if isinstance(source, FarmSpec):
        spec = source
        row = row or spec.rows[0]
        picks: list[tuple[int, int]] = []  # (day, sub-region)
        seen = set()
        for d in range(spec.days):
            if spec.foliage_on(d) not in seen:
                seen.add(spec.foliage_on(d))
                picks.append((d, 0))
        for d in range(spec.days):
            for k in range(spec.sub_regions_per_row):
                if len(picks) < max_captures and (d, k) not in picks:
                    picks.append((d, k))
        picks = picks[:max_captures]
        n = spec.frames_per_sub_region
        wanted = sorted({int(round(v)) for v in np.linspace(0, n - 1, frames_per_capture + 2)[1:-1]}) or [0]
        for d, k in picks:
            date = spec.dates[d]
            for index, img, truth in iter_frames(spec, date, row, k):
                if index in wanted:
                    rows_ = zip(truth.xyxy.tolist(), truth.quality.tolist(), truth.visible_fraction.tolist())
                    boxes = [(b, QUALITY_NAMES[q], vf) for b, q, vf in rows_] if show_boxes else []
                    cap = f"{date} {row} {spec.sub_regions[k]} f{index} {spec.foliage_on(d)}"
                    tiles.append(_tile(img, boxes, cap, tile_width))
                if index >= wanted[-1]:
                    break
    else:
        captures = Path(source)
        if not captures.is_dir():
            raise FileNotFoundError(f"{captures}: captures folder not found")
        refs = []
        for date in iter_dates(captures):
            refs += find_sub_regions(captures, date, [row] if row else None).found
        if not refs:
            raise ValueError(f"{captures}: no captures to preview")
        row = row or refs[0].row
        refs = [r for r in refs if r.row == row]
        by_foliage: dict[str, list] = {}
        for r in refs:
            try:
                fol = json.loads((r.path / "ground_truth" / "counts.json").read_text()).get("foliage", "?")
            except (OSError, ValueError):
                fol = "?"
            by_foliage.setdefault(fol, []).append(r)
        chosen = [v[0] for v in by_foliage.values()]
        for r in refs:
            if len(chosen) < max_captures and r not in chosen:
                chosen.append(r)
        fol_of = {id(r): f for f, v in by_foliage.items() for r in v}
        for r in chosen[:max_captures]:
            m = load_manifest(r.path)
            gt = load_ground_truth(r.path, m)
            n = m.num_frames or 1
            wanted = sorted({int(round(v)) for v in np.linspace(0, n - 1, frames_per_capture + 2)[1:-1]}) or [0]
            imgs = _load(r.path, m, wanted)
            for index in wanted:
                if index not in imgs:
                    continue
                boxes = []
                if show_boxes and gt is not None:
                    rows_ = gt.frame_rows(index)
                    boxes = [(gt.xyxy[j].tolist(), str(gt.quality[j]), float(gt.visible_fraction[j])) for j in rows_]
                cap = f"{r.key} f{index} {fol_of.get(id(r), '?')}"
                tiles.append(_tile(imgs[index], boxes, cap, tile_width))
    if not tiles:
        raise ValueError("no frames to preview")
    if reference is not None:
        tiles += [np.zeros_like(tiles[0])] * (-len(tiles) % frames_per_capture)  # the real frames start a row
        tiles += _reference_tiles(Path(reference), tiles[0].shape[:2], frames_per_capture, tile_width)
    sheet = _grid(tiles, frames_per_capture)
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out_png), sheet):
        raise ValueError(f"{out_png}: cannot write PNG")
    log.info("preview %s: %d tiles", out_png, len(tiles))
    return out_png


def _reference_tiles(folder: Path, tile_hw: tuple[int, int], cols: int, tile_width: int) -> list[np.ndarray]:
    """The real frames of ``folder`` as tiles (cropped to the sheet's tile height), starting a new sheet row."""
    files = sorted(p for p in folder.glob("*") if p.suffix.lower() in (".jpg", ".jpeg", ".png")) if folder.is_dir() else []
    if not files:
        raise FileNotFoundError(f"{folder}: no reference frames (*.jpg, *.png) found")
    out = []
    for f in files:
        img = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError(f"{f}: not a readable image")
        out.append(_tile(img, [], f"real {f.name}", tile_width)[: tile_hw[0]])
    return out


def _load(folder: Path, manifest, wanted: list[int]) -> dict[int, np.ndarray]:
    out = {}
    if manifest.source_kind == "frames":
        for i in wanted:
            img = cv2.imread(str(folder / manifest.source_path.format(index=i)), cv2.IMREAD_COLOR)
            if img is not None:
                out[i] = img
        return out
    cap = cv2.VideoCapture(str(folder / manifest.source_path))
    i = 0
    try:
        while i <= max(wanted):
            ok, img = cap.read()
            if not ok:
                break
            if i in wanted:
                out[i] = img
            i += 1
    finally:
        cap.release()
    return out
