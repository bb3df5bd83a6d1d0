"""MOT metrics (HOTA, MOTA, IDF1) with TrackEval, and MOTChallenge-format export.

MOTChallenge text rows are ``frame, id, x, y, w, h, conf, class, visibility, unused`` with 1-based
frames and top-left ``x, y`` in px. :func:`mot_metrics` runs TrackEval's ``HOTA``, ``CLEAR`` and
``Identity`` metric classes in memory on the same data TrackEval's ``MotChallenge2DBox`` dataset
builds for a single class without distractors (ground-truth rows with ``conf == 0`` are ignored,
ids re-labelled contiguously, similarity = box IoU). :func:`mot_metrics_official` runs the full
TrackEval evaluator on exported files instead; the tests check both on the TUD-Campus and
TUD-Stadtmitte sequences shipped inside ``motmetrics`` against published reference values.
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
import tempfile
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from pepperq.capture.ground_truth import GroundTruth
from pepperq.track.boxes import iou_matrix
from pepperq.track.tracks import Track

__all__ = [
    "MOT_METRIC_KEYS",
    "gt_to_mot",
    "mot_metrics",
    "mot_metrics_official",
    "read_mot_txt",
    "tracks_to_mot",
    "write_mot_txt",
]

log = logging.getLogger(__name__)

#: Keys of the summary :func:`mot_metrics` returns (percentages for the scores, counts otherwise).
MOT_METRIC_KEYS = ("HOTA", "DetA", "AssA", "LocA", "MOTA", "MOTP", "IDF1", "IDP", "IDR", "IDSW", "MT", "ML", "Frag",
                   "CLR_TP", "CLR_FN", "CLR_FP", "num_gt_ids", "num_tracker_ids")


def tracks_to_mot(tracks: Sequence[Track], only_detected: bool = True) -> np.ndarray:
    """MOTChallenge rows for a run's tracks.

    Args:
        tracks: the tracks (frame indices 0-based).
        only_detected: export only frames where the track was matched (a real tracker's output);
            ``False`` also exports the held / predicted boxes of missed frames.

    Returns:
        (R, 10) float64 rows ``frame(1-based), id, x, y, w, h, conf, -1, -1, -1`` sorted by frame, id.
    """
    parts = []
    for t in tracks:
        m = t.detected if only_detected else np.ones(t.frames.size, bool)
        b = t.xyxy[m].astype(np.float64)
        n = b.shape[0]
        parts.append(np.column_stack([
            t.frames[m] + 1, np.full(n, t.track_id), b[:, 0], b[:, 1], b[:, 2] - b[:, 0], b[:, 3] - b[:, 1],
            np.where(t.detected[m], t.scores[m], 0.0), -np.ones((n, 3)),
        ]))
    rows = np.concatenate(parts) if parts else np.zeros((0, 10))
    return rows[np.lexsort((rows[:, 1], rows[:, 0]))]


def gt_to_mot(gt: GroundTruth, min_visible_fraction: float = 0.0, counted_only: bool = False) -> np.ndarray:
    """MOTChallenge ground-truth rows (class 1, conf 1) from a sub-region's ground truth.

    Args:
        gt: the ground truth (frame indices 0-based).
        min_visible_fraction: rows of fruit less visible than this get conf 0 (ignored by the metrics).
        counted_only: give conf 0 to fruit that are not in ``gt.counted_ids``.

    Returns:
        (M, 10) float64 rows ``frame(1-based), fruit_id + 1, x, y, w, h, conf, 1, visibility, -1``.
    """
    b = gt.xyxy.astype(np.float64)
    keep = gt.visible_fraction >= min_visible_fraction
    if counted_only:
        keep &= np.isin(gt.fruit_id, np.fromiter(gt.counted_ids, np.int64, len(gt.counted_ids)))
    n = b.shape[0]
    rows = np.column_stack([
        gt.frame.astype(np.float64) + 1, gt.fruit_id.astype(np.float64) + 1, b[:, 0], b[:, 1],
        b[:, 2] - b[:, 0], b[:, 3] - b[:, 1], keep.astype(np.float64), np.ones(n),
        gt.visible_fraction.astype(np.float64), -np.ones(n),
    ])
    return rows[np.lexsort((rows[:, 1], rows[:, 0]))]


def write_mot_txt(path: str | Path, rows: np.ndarray) -> Path:
    """Write MOTChallenge rows as CSV text atomically (frame and id as integers)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".tmp", dir=path.parent)
    with os.fdopen(fd, "w", encoding="utf-8") as fh:
        for r in np.asarray(rows, np.float64).reshape(-1, 10):
            fh.write(f"{int(r[0])},{int(r[1])},{r[2]:.2f},{r[3]:.2f},{r[4]:.2f},{r[5]:.2f},"
                     f"{r[6]:g},{int(r[7])},{r[8]:g},{int(r[9])}\n")
    os.replace(tmp, path)
    return path


def read_mot_txt(path: str | Path) -> np.ndarray:
    """Read a MOTChallenge text file (>= 7 comma-separated columns) into (R, 10) float64 rows.

    Raises:
        ValueError: a row has fewer than 7 columns or a non-number; the message names the file and line.
    """
    path = Path(path)
    rows = []
    with path.open(encoding="utf-8") as fh:
        for i, line in enumerate(fh, 1):
            line = line.strip()
            if not line:
                continue
            parts = line.replace(" ", "").split(",")
            if len(parts) < 7:
                raise ValueError(f"{path}:{i}: expected >= 7 comma-separated columns, got {len(parts)}")
            try:
                vals = [float(v) for v in parts[:10]]
            except ValueError:
                raise ValueError(f"{path}:{i}: not a number in {line!r}") from None
            rows.append(vals + [-1.0] * (10 - len(vals)))
    return np.asarray(rows, np.float64).reshape(-1, 10)


def _sequence_data(gt_rows: np.ndarray, trk_rows: np.ndarray) -> dict:
    """The per-sequence dict TrackEval's metric classes consume."""
    gt_rows = gt_rows[gt_rows[:, 6] != 0]  # zero-marked ground truth is ignored, as in MotChallenge2DBox
    num_t = int(max(gt_rows[:, 0].max(initial=0), trk_rows[:, 0].max(initial=0)))
    gt_ids_u, gt_lab = np.unique(gt_rows[:, 1].astype(np.int64), return_inverse=True)
    tr_ids_u, tr_lab = np.unique(trk_rows[:, 1].astype(np.int64), return_inverse=True)
    gt_f = gt_rows[:, 0].astype(np.int64)
    tr_f = trk_rows[:, 0].astype(np.int64)
    gt_lo = np.searchsorted(gt_f, np.arange(1, num_t + 2)) if gt_rows.size else np.zeros(num_t + 1, np.int64)
    tr_lo = np.searchsorted(tr_f, np.arange(1, num_t + 2)) if trk_rows.size else np.zeros(num_t + 1, np.int64)
    gt_xyxy = np.column_stack([gt_rows[:, 2:4], gt_rows[:, 2:4] + gt_rows[:, 4:6]]) if gt_rows.size else np.zeros((0, 4))
    tr_xyxy = np.column_stack([trk_rows[:, 2:4], trk_rows[:, 2:4] + trk_rows[:, 4:6]]) if trk_rows.size else np.zeros((0, 4))
    data = {"gt_ids": [], "tracker_ids": [], "similarity_scores": []}
    for t in range(num_t):
        g = slice(gt_lo[t], gt_lo[t + 1])
        k = slice(tr_lo[t], tr_lo[t + 1])
        data["gt_ids"].append(gt_lab[g].astype(int))
        data["tracker_ids"].append(tr_lab[k].astype(int))
        data["similarity_scores"].append(iou_matrix(gt_xyxy[g], tr_xyxy[k]))
    data.update(num_timesteps=num_t, num_gt_ids=int(gt_ids_u.size), num_tracker_ids=int(tr_ids_u.size),
                num_gt_dets=int(gt_rows.shape[0]), num_tracker_dets=int(trk_rows.shape[0]))
    return data


def _sorted(rows: np.ndarray) -> np.ndarray:
    rows = np.asarray(rows, np.float64).reshape(-1, 10)
    return rows[np.lexsort((rows[:, 1], rows[:, 0]))]


def _summary(hota: dict, clear: dict, ident: dict, num_gt_ids: int, num_tracker_ids: int) -> dict[str, float]:
    out = {
        "HOTA": 100 * float(np.mean(hota["HOTA"])),
        "DetA": 100 * float(np.mean(hota["DetA"])),
        "AssA": 100 * float(np.mean(hota["AssA"])),
        "LocA": 100 * float(np.mean(hota["LocA"])),
        "MOTA": 100 * float(clear["MOTA"]),
        "MOTP": 100 * float(clear["MOTP"]),
        "IDF1": 100 * float(ident["IDF1"]),
        "IDP": 100 * float(ident["IDP"]),
        "IDR": 100 * float(ident["IDR"]),
    }
    for key in ("IDSW", "MT", "ML", "Frag", "CLR_TP", "CLR_FN", "CLR_FP"):
        out[key] = int(clear[key])
    out["num_gt_ids"] = int(num_gt_ids)
    out["num_tracker_ids"] = int(num_tracker_ids)
    return out


def mot_metrics(
    sequences: Mapping[str, tuple[np.ndarray, np.ndarray]],
) -> dict[str, dict[str, float]]:
    """HOTA / CLEAR (MOTA) / Identity (IDF1) per sequence and combined, with TrackEval.

    Args:
        sequences: name -> (ground-truth rows, tracker rows), each (R, 10) MOTChallenge rows.

    Returns:
        name -> summary (keys :data:`MOT_METRIC_KEYS`, scores in percent), plus ``"COMBINED"`` (TrackEval's
        combination over sequences) when there is more than one sequence.
    """
    from trackeval.metrics import CLEAR, HOTA, Identity

    metrics = (HOTA(), CLEAR({"PRINT_CONFIG": False}), Identity({"PRINT_CONFIG": False}))
    per: dict[str, tuple[dict, dict, dict]] = {}
    out: dict[str, dict[str, float]] = {}
    gt_ids = tr_ids = 0
    for name, (gt_rows, trk_rows) in sequences.items():
        data = _sequence_data(_sorted(gt_rows), _sorted(trk_rows))
        res = tuple(m.eval_sequence(data) for m in metrics)
        per[name] = res
        out[name] = _summary(*res, data["num_gt_ids"], data["num_tracker_ids"])
        gt_ids += data["num_gt_ids"]
        tr_ids += data["num_tracker_ids"]
    if len(per) > 1:
        combined = tuple(m.combine_sequences({k: v[i] for k, v in per.items()}) for i, m in enumerate(metrics))
        out["COMBINED"] = _summary(*combined, gt_ids, tr_ids)
    return out


def mot_metrics_official(gt_rows: np.ndarray, trk_rows: np.ndarray, seq_name: str = "seq",
                         num_frames: int | None = None, im_size: tuple[int, int] = (640, 480)) -> dict[str, float]:
    """Run TrackEval's own ``MotChallenge2DBox`` evaluator on exported files (a cross-check).

    The ground truth's class column is set to 1 (pedestrian) as TrackEval's MOT17 reader requires.

    Args:
        gt_rows: (M, 10) MOTChallenge ground-truth rows.
        trk_rows: (R, 10) tracker rows.
        seq_name: sequence name used in the temporary layout.
        num_frames: sequence length (default: the last frame in either file).
        im_size: (width, height) px written to seqinfo.ini.

    Returns:
        summary with the keys of :data:`MOT_METRIC_KEYS`.
    """
    import trackeval

    gt_rows = _sorted(gt_rows).copy()
    gt_rows[:, 7] = 1
    trk_rows = _sorted(trk_rows)
    n = num_frames or int(max(gt_rows[:, 0].max(initial=1), trk_rows[:, 0].max(initial=1)))
    with tempfile.TemporaryDirectory(prefix="pepperq-trackeval-") as tmp:
        root = Path(tmp)
        seq_dir = root / "gt" / "PQ-test" / seq_name
        write_mot_txt(seq_dir / "gt" / "gt.txt", gt_rows)
        (seq_dir / "seqinfo.ini").write_text(
            f"[Sequence]\nname={seq_name}\nseqLength={n}\nimWidth={im_size[0]}\nimHeight={im_size[1]}\n"
            "frameRate=15\nimDir=img1\nimExt=.jpg\n"
        )
        write_mot_txt(root / "trackers" / "PQ-test" / "pepperq" / "data" / f"{seq_name}.txt", trk_rows)
        ev = trackeval.Evaluator({"USE_PARALLEL": False, "PRINT_RESULTS": False, "PRINT_CONFIG": False,
                                  "OUTPUT_SUMMARY": False, "OUTPUT_DETAILED": False, "PLOT_CURVES": False,
                                  "TIME_PROGRESS": False, "DISPLAY_LESS_PROGRESS": True, "LOG_ON_ERROR": None})
        ds = trackeval.datasets.MotChallenge2DBox({
            "GT_FOLDER": str(root / "gt"), "TRACKERS_FOLDER": str(root / "trackers"), "BENCHMARK": "PQ",
            "SPLIT_TO_EVAL": "test", "TRACKERS_TO_EVAL": ["pepperq"], "SKIP_SPLIT_FOL": False,
            "DO_PREPROC": True, "PRINT_CONFIG": False, "SEQ_INFO": {seq_name: n},
        })
        metrics = [trackeval.metrics.HOTA(), trackeval.metrics.CLEAR({"PRINT_CONFIG": False}),
                   trackeval.metrics.Identity({"PRINT_CONFIG": False})]
        with contextlib.redirect_stdout(io.StringIO()):  # TrackEval prints progress unconditionally
            res, _ = ev.evaluate([ds], metrics)
    r = res["MotChallenge2DBox"]["pepperq"][seq_name]["pedestrian"]
    num_gt = int(np.unique(gt_rows[gt_rows[:, 6] != 0, 1]).size)
    return _summary(r["HOTA"], r["CLEAR"], r["Identity"], num_gt, int(np.unique(trk_rows[:, 1]).size))
