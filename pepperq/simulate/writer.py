"""Write a simulated farm to disk in the nightly capture layout, with ground truth beside each capture."""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
import logging
import re
import shutil
import tempfile
from pathlib import Path
from typing import Iterator, Sequence

import cv2
import numpy as np
import pyarrow as pa

from pepperq.capture.ground_truth import GT_SCHEMA, write_ground_truth
from pepperq.capture.manifest import Manifest, SubRegionRef, write_manifest
from pepperq.capture.odometry import Odometry, write_odometry_csv
from pepperq.simulate.camera import PinholeCamera
from pepperq.simulate.depth_scene import DepthScene
from pepperq.simulate.farm import QUALITY_NAMES
from pepperq.simulate.render import FrameTruth, SubRegionScene
from pepperq.simulate.spec import FarmSpec

__all__ = [
    "COUNT_MIN_VISIBLE_FRACTION",
    "COUNT_RULE",
    "counts_document",
    "iter_farm_frames",
    "iter_frames",
    "make_scene",
    "replace_farm",
    "simulate_farm",
    "simulate_sub_region",
    "truth_table",
]

log = logging.getLogger(__name__)

#: A fruit counts when its best frame shows at least this share of it (the paper's annotators counted fruit a
#: person could see; below a third hidden behind leaves a fruit is usually not recognisable).
COUNT_MIN_VISIBLE_FRACTION = 0.3
COUNT_RULE = (
    "a fruit counts in a sub-region when (1) its centre crosses the image's vertical centre line during the "
    "capture, i.e. its position along the row x_m is in [row_offset_m, row_offset_m + length_m), so adjacent "
    "sub-regions never count the same fruit, and (2) in at least one frame its visible_fraction "
    f"(visible pixels / full silhouette) is >= {COUNT_MIN_VISIBLE_FRACTION}"
)
CAMERA = "simulated-realsense-sr300"
ODOMETRY_NAME = "odometry.csv"
#: Renderer 2 only: the camera's full true motion (ground truth beside boxes.parquet).
CAMERA_TRUTH_NAME = "ground_truth/camera.csv"
#: What a simulated farm's folder holds at its top: date folders and the preview sheet.
_FARM_ENTRY = re.compile(r"^(\d{4}-\d{2}-\d{2}|preview\.png)$")


def make_scene(spec: FarmSpec, row: str, date: dt.date, sub_region_index: int) -> SubRegionScene:
    """The capture's scene: renderer 1 (:class:`SubRegionScene`) without ``spec.motion``, renderer 2
    (:class:`~pepperq.simulate.depth_scene.DepthScene`) with it."""
    if spec.motion is None:
        return SubRegionScene(spec, row, date, sub_region_index)
    return DepthScene(spec, row, date, sub_region_index)


def _scene(spec: FarmSpec, date: dt.date, row: str, sub_region: str | int) -> SubRegionScene:
    if isinstance(sub_region, str):
        if sub_region not in spec.sub_regions:
            raise ValueError(f"sub-region {sub_region!r} is not one of {list(spec.sub_regions)}")
        sub_region = spec.sub_regions.index(sub_region)
    return make_scene(spec, row, date, int(sub_region))


def iter_frames(
    spec: FarmSpec, date: dt.date, row: str, sub_region: str | int, *, compress: bool = True
) -> Iterator[tuple[int, np.ndarray, FrameTruth]]:
    """Render a sub-region in memory, without writing files (the fast path for training data).

    Args:
        spec: the farm.
        date: one of ``spec.dates``.
        row: one of ``spec.rows``.
        sub_region: name (``"sub-01"``) or 0-based index.
        compress: pass each image through JPEG at ``spec.jpeg_quality``, giving exactly the pixels
            :func:`simulate_farm` writes (and ``cv2.imread`` reads back) for ``output="frames"``.

    Yields:
        ``(frame index, image BGR uint8 (H, W, 3), FrameTruth)``.

    Raises:
        ValueError: the date, row or sub-region is not part of the farm.
    """
    scene = _scene(spec, date, row, sub_region)
    for img, _depth, truth in scene.frames():
        if compress:
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, spec.jpeg_quality])
            img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        yield truth.index, img, truth


def iter_farm_frames(
    spec: FarmSpec,
    rows: Sequence[str] | None = None,
    every_nth_frame: int = 1,
    *,
    compress: bool = True,
) -> Iterator[tuple[SubRegionRef, int, np.ndarray, FrameTruth]]:
    """Every night, row and sub-region of a farm in memory: the training-data path (no files written).

    Args:
        spec: the farm.
        rows: only these rows (e.g. the training rows); None = all.
        every_nth_frame: yield frames 0, n, 2n, ... of each capture (all frames are still rendered: the
            scene is sequential, but skipped frames cost no JPEG round trip).
        compress: JPEG round trip as in :func:`iter_frames`.

    Yields:
        ``(ref, frame index, image BGR uint8, FrameTruth)``; ``ref.captures`` is ``Path(".")``.

    Raises:
        ValueError: a row is not in the farm, or ``every_nth_frame < 1``.
    """
    if every_nth_frame < 1:
        raise ValueError(f"every_nth_frame must be >= 1, got {every_nth_frame}")
    wanted = spec.rows if rows is None else tuple(rows)
    for r in wanted:
        if r not in spec.rows:
            raise ValueError(f"row {r!r} is not in the farm's rows {list(spec.rows)}")
    params = [cv2.IMWRITE_JPEG_QUALITY, spec.jpeg_quality]
    for date in spec.dates:
        for row in wanted:
            for k, name in enumerate(spec.sub_regions):
                ref = SubRegionRef(Path("."), date, row, name)
                for img, _depth, truth in make_scene(spec, row, date, k).frames():
                    if truth.index % every_nth_frame:
                        continue
                    if compress:
                        img = cv2.imdecode(cv2.imencode(".jpg", img, params)[1], cv2.IMREAD_COLOR)
                    yield ref, truth.index, img, truth


def truth_table(truths: list[FrameTruth]) -> pa.Table:
    """Per-frame truths -> a table in :data:`pepperq.capture.ground_truth.GT_SCHEMA`."""
    if truths:
        xyxy = np.concatenate([t.xyxy for t in truths]).reshape(-1, 4)
        frame = np.concatenate([np.full(len(t.fruit_id), t.index, np.int32) for t in truths])
        fid = np.concatenate([t.fruit_id for t in truths])
        q = np.concatenate([t.quality for t in truths]).astype(np.int64)
        vf = np.concatenate([t.visible_fraction for t in truths])
        juv = np.concatenate([t.juvenile for t in truths])
    else:
        xyxy = np.zeros((0, 4), np.float32)
        frame, fid, q, vf, juv = (np.zeros(0, d) for d in (np.int32, np.int64, np.int64, np.float32, bool))
    names = np.asarray(QUALITY_NAMES, dtype=object)
    return pa.table(
        {
            "frame": pa.array(frame, pa.int32()),
            "fruit_id": pa.array(fid, pa.int64()),
            "x1": pa.array(xyxy[:, 0], pa.float32()),
            "y1": pa.array(xyxy[:, 1], pa.float32()),
            "x2": pa.array(xyxy[:, 2], pa.float32()),
            "y2": pa.array(xyxy[:, 3], pa.float32()),
            "quality": pa.array(list(names[q]) if len(q) else [], pa.string()),
            "visible_fraction": pa.array(vf, pa.float32()),
            "juvenile": pa.array(juv, pa.bool_()),
        },
        schema=GT_SCHEMA,
    )


def counts_document(scene: SubRegionScene, truths: list[FrameTruth]) -> dict:
    """The ``counts.json`` document of a capture under :data:`COUNT_RULE`."""
    best: dict[int, float] = {}
    for t in truths:
        for fid, vf in zip(t.fruit_id.tolist(), t.visible_fraction.tolist()):
            if vf > best.get(fid, 0.0):
                best[fid] = vf
    counts = {q: 0 for q in QUALITY_NAMES}
    hidden = {q: 0 for q in QUALITY_NAMES}
    fruit = []
    z_of = {}
    if isinstance(scene, DepthScene):
        z_of = dict(zip((f.fruit_id for f in scene.fruit), scene.fruit_z_m.tolist()))
    for f in sorted(scene.fruit, key=lambda f: f.fruit_id):
        if not scene.owns(f.x_m):
            continue
        q = QUALITY_NAMES[f.quality]
        vf = best.get(f.fruit_id, 0.0)
        if vf >= COUNT_MIN_VISIBLE_FRACTION:
            counts[q] += 1
            entry = {"fruit_id": f.fruit_id, "quality": q, "x_m": round(f.x_m, 4), "juvenile": f.juvenile,
                     "max_visible_fraction": round(vf, 4)}
            if z_of:
                entry["z_m"] = round(z_of[f.fruit_id], 4)  # renderer 2: the fruit's own distance
            fruit.append(entry)
        else:
            hidden[q] += 1
    doc = {
        "qualities": list(QUALITY_NAMES),
        "counts": counts,
        "total": sum(counts.values()),
        "rule": COUNT_RULE,
        "min_visible_fraction": COUNT_MIN_VISIBLE_FRACTION,
        "hidden": hidden,  # fruit owned by the sub-region but never visible enough to count
        "foliage": scene.foliage,
        "fruit": fruit,
    }
    if isinstance(scene, DepthScene):
        doc["renderer"] = 2
        doc["motion"] = scene.motion.to_json()
        doc["speed_m_s"] = scene.spec.speed_m_s
    return doc


def scene_odometry(scene: SubRegionScene) -> Odometry:
    """The capture's true odometry: renderer 2's trajectory, or renderer 1's steady frames (i / fps)."""
    if isinstance(scene, DepthScene):
        return scene.odometry()
    return Odometry(np.arange(scene.n_frames) / scene.spec.frame_rate_hz, np.asarray(scene.x_cam_m, np.float64))


def write_camera_truth(path: Path, scene: DepthScene) -> Path:
    """Renderer 2's full camera motion per frame (what the odometry does not see: bob, pitch, yaw, roll, drops),
    for scoring motion estimators: ``frame,timestamp_s,x_m,y_m,pitch_rad,yaw_rad,roll_rad,dropped_before``."""
    tr = scene.trajectory
    lines = ["frame,timestamp_s,x_m,y_m,pitch_rad,yaw_rad,roll_rad,dropped_before"]
    for k in range(len(tr)):
        lines.append(f"{k},{tr.timestamp_s[k]:.6f},{scene.x_cam_m[k]:.6f},{tr.y_m[k]:.6f},{tr.pitch_rad[k]:.7f},"
                     f"{tr.yaw_rad[k]:.7f},{tr.roll_rad[k]:.7f},{int(tr.dropped_before[k])}")
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def _start_time(spec: FarmSpec, date: dt.date, row_index: int, sub_index: int) -> dt.datetime:
    tz = dt.timezone(dt.timedelta(hours=spec.utc_offset_h))
    duration_s = spec.frames_per_sub_region / spec.frame_rate_hz
    start = dt.datetime.combine(date, dt.time(20, 0), tzinfo=tz)
    # Wrapped at 14 h so a farm of many rows still starts every capture in its night (20:00 to 10:00).
    offset_s = round(row_index * 600 + sub_index * (duration_s + 20)) % (14 * 3600)
    return start + dt.timedelta(seconds=offset_s)


def simulate_sub_region(captures: Path, spec: FarmSpec, date: dt.date, row: str, sub_index: int) -> SubRegionRef:
    """Render and write one sub-region capture (atomically: a temp folder renamed into place).

    Returns:
        The written capture's reference.
    """
    scene = make_scene(spec, row, date, sub_index)
    ref = SubRegionRef(Path(captures), date, row, scene.sub_region)
    final = ref.path
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{scene.sub_region}.", dir=final.parent))
    try:
        truths: list[FrameTruth] = []
        writer = None
        video_name = f"video.{spec.video_container}"
        if spec.output == "frames":
            (tmp / "frames").mkdir()
        else:
            writer = cv2.VideoWriter(
                str(tmp / video_name), cv2.VideoWriter_fourcc(*"mp4v"), spec.frame_rate_hz, spec.frame_size
            )
            if not writer.isOpened():
                raise RuntimeError(f"{tmp / video_name}: OpenCV cannot open an mp4v video writer")
        if spec.write_depth:
            (tmp / "depth").mkdir()
        params = [cv2.IMWRITE_JPEG_QUALITY, spec.jpeg_quality]
        for img, depth, truth in scene.frames():
            if writer is None:
                ok, buf = cv2.imencode(".jpg", img, params)
                (tmp / "frames" / f"{truth.index:06d}.jpg").write_bytes(buf.tobytes())
            else:
                writer.write(img)
            if depth is not None:
                cv2.imwrite(str(tmp / "depth" / f"{truth.index:06d}.png"), depth)
            truths.append(truth)
        if writer is not None:
            writer.release()
        counts = counts_document(scene, truths)
        gt_boxes, gt_counts = write_ground_truth(tmp, truth_table(truths), counts)
        write_odometry_csv(tmp / ODOMETRY_NAME, scene_odometry(scene))
        if isinstance(scene, DepthScene):
            write_camera_truth(tmp / CAMERA_TRUTH_NAME, scene)
        manifest = Manifest(
            frame_rate_hz=float(spec.frame_rate_hz),
            frame_size=spec.frame_size,
            direction=spec.direction,
            start_time=_start_time(spec, date, spec.rows.index(row), sub_index),
            source_kind=spec.output,
            source_path="frames/{index:06d}.jpg" if spec.output == "frames" else video_name,
            camera=CAMERA,
            num_frames=spec.frames_per_sub_region,
            depth_pattern="depth/{index:06d}.png" if spec.write_depth else None,
            gt_boxes=gt_boxes,
            gt_counts=gt_counts,
            row_offset_m=round(scene.row_offset_m, 6),
            length_m=round(scene.length_m, 6),
            qualities=QUALITY_NAMES,
            intrinsics=PinholeCamera(*spec.frame_size, scene.zoom).intrinsics(),
            odometry_path=ODOMETRY_NAME,
        )
        write_manifest(tmp, manifest)
        if final.exists():
            shutil.rmtree(final)
        tmp.rename(final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info("%s: %d frames, counts %s", ref.key, spec.frames_per_sub_region, counts["counts"])
    return ref


def simulate_farm(out_dir: str | Path, spec: FarmSpec) -> list[SubRegionRef]:
    """Simulate every night, row and sub-region of ``spec`` into ``out_dir`` (the captures folder).

    Writes ``<out_dir>/<date>/<row>/<sub_region>/`` with ``frames/`` (or ``video.mkv`` / ``.mp4``), optional
    ``depth/``, ``ground_truth/boxes.parquet`` + ``counts.json`` and ``manifest.json``. Re-running
    replaces each sub-region folder whole.

    Args:
        out_dir: captures folder (created if missing).
        spec: the farm.

    Returns:
        One :class:`SubRegionRef` per capture, ordered by date, row, sub-region.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    refs = []
    for date in spec.dates:
        for row in spec.rows:
            for k in range(spec.sub_regions_per_row):
                refs.append(simulate_sub_region(out, spec, date, row, k))
    return refs


def replace_farm(out_dir: str | Path, spec: FarmSpec) -> list[SubRegionRef]:
    """Simulate ``spec`` as the whole of ``out_dir``, replacing the farm there: nothing of it is left.

    The new farm is written beside the old one and swapped in by renames; if writing fails, the old
    farm stays as it was.

    Returns:
        As :func:`simulate_farm`.

    Raises:
        ValueError: ``out_dir`` holds something a simulated farm does not (named; nothing is removed).
    """
    out = Path(out_dir)
    foreign = sorted(p.name for p in out.iterdir() if not _FARM_ENTRY.fullmatch(p.name)) if out.is_dir() else []
    if foreign:
        raise ValueError(f"{out}: not a simulated farm, it also holds {foreign[:5]}; not replaced")
    out.parent.mkdir(parents=True, exist_ok=True)
    new = Path(tempfile.mkdtemp(prefix=f".{out.name}.new-", dir=out.parent))
    try:
        refs = simulate_farm(new, spec)
    except BaseException:
        shutil.rmtree(new, ignore_errors=True)
        raise
    old = new.with_name(new.name.replace(".new-", ".old-", 1))
    if out.exists():
        out.rename(old)
    new.rename(out)
    shutil.rmtree(old, ignore_errors=True)
    return [dataclasses.replace(ref, captures=out) for ref in refs]


def read_counts(ref: SubRegionRef) -> dict:
    """The ``counts.json`` of a written capture."""
    return json.loads((ref.path / "ground_truth" / "counts.json").read_text(encoding="utf-8"))
