"""The nightly capture format: what the robot leaves on disk.

Layout::

    <captures>/<YYYY-MM-DD>/<row>/<sub_region>/
        manifest.json
        frames/000000.jpg, 000001.jpg, ...      (source.kind == "frames"), or
        video.mkv                                (source.kind == "video"; MKV survives a cut, an MP4 does not)
        depth/000000.png ...                     (optional, 16-bit depth in mm)
        ground_truth/boxes.parquet               (optional, simulator or annotated)
        ground_truth/counts.json                 (optional)

``manifest.json`` (format_version 1)::

    {
      "format_version": 1,
      "camera": "realsense-sr300",
      "frame_rate_hz": 15.0,
      "frame_size": [640, 480],            # width, height in px
      "direction": "right_to_left",        # how the scene moves across the image
      "start_time": "2026-12-12T22:00:00+10:00",
      "source": {"kind": "frames", "pattern": "frames/{index:06d}.jpg"}
             or {"kind": "video", "path": "video.mkv"},
      "num_frames": 300,                   # optional: expected frame count
      "depth": {"pattern": "depth/{index:06d}.png",           # optional: 16-bit PNGs, 0 = no depth
                "scale_m": 0.001},                               #   metres per unit (default 0.001: mm)
      "intrinsics": {"fx": 473.6, "fy": 473.6, "cx": 320.0, "cy": 240.0},  # optional: pinhole, px
      "odometry": {"path": "odometry.csv"},                  # optional: per-frame camera position
      "ground_truth": {"boxes": "ground_truth/boxes.parquet",
                       "counts": "ground_truth/counts.json"},  # optional
      "row_offset_m": 0.0,                 # optional: where along the row the sub-region starts
      "length_m": 12.5,                    # optional: sub-region length along the row
      "qualities": ["green", "mixed", "red"]  # optional
    }

Every number must be finite and in its range, or the manifest is refused naming the file, the key and the
value (one NaN or 1e308 would otherwise reach the store and every later report): ``frame_rate_hz`` in
[0.1, 1000] Hz, ``frame_size`` 8..16384 px a side, ``num_frames`` 0..1 000 000 (18.5 h at 15 Hz),
``row_offset_m`` in [0, 10 000] m and ``length_m`` in (0, 10 000] m (a greenhouse row is far shorter);
``intrinsics`` ``fx``, ``fy`` in (0, 100 x width] px and the principal point inside the frame; ``depth.scale_m``
in [1e-6, 0.1]. The odometry file itself is read and checked by :mod:`pepperq.capture.odometry`.

``start_time`` must lie in the night of its date folder: on that date or the next one, in the manifest's own
UTC offset (a night's capture starts in the evening and may run past midnight). A start on another day means
a misfiled capture or a wrong camera clock; counting it under this night would file its fruit under the
wrong night, so it is refused (fix the folder or the manifest's ``start_time``).

``direction`` is the apparent motion of the plants in the image: with ``right_to_left`` fruit enter at
the right edge and leave at the left (the paper's Figure of start and stop zones).
"""

from __future__ import annotations

import datetime as dt
import json
import math
import os
import re
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

from pepperq.types import validate_name

__all__ = [
    "CameraIntrinsics",
    "DIRECTIONS",
    "MANIFEST_NAME",
    "CaptureError",
    "Manifest",
    "SubRegionRef",
    "find_sub_regions",
    "load_manifest",
    "night_of",
    "parse_date",
    "write_manifest",
]

MANIFEST_NAME = "manifest.json"
FORMAT_VERSION = 1
DIRECTIONS = ("right_to_left", "left_to_right")
_DATE_RE = re.compile(r"^\d{4}-\d{2}-\d{2}$")
#: Ranges of the manifest's numbers (see the module docstring).
MIN_FRAME_RATE_HZ, MAX_FRAME_RATE_HZ = 0.1, 1000.0
MAX_NUM_FRAMES = 1_000_000
MAX_ROW_M = 10_000.0
#: Depth PNG units: a RealSense D4xx writes millimetres (an SR300 1/8 mm: ``"scale_m": 0.000125``).
DEFAULT_DEPTH_SCALE_M = 0.001
# Relative paths inside a sub-region folder: no absolute paths, no '..'.
_REL_RE = re.compile(r"^(?!/)(?!.*(^|/)\.\.(/|$))[A-Za-z0-9_./{}:-]+$")


class CaptureError(ValueError):
    """A capture folder, manifest or frame is invalid; the message names the file."""


def parse_date(text: str, where: str = "date") -> dt.date:
    """Parse a ``YYYY-MM-DD`` folder name, refusing anything else and dates more than a day ahead."""
    if not isinstance(text, str) or not _DATE_RE.fullmatch(text):
        raise CaptureError(f"{where}: {text!r} is not a date folder (expected YYYY-MM-DD)")
    try:
        day = dt.date.fromisoformat(text)
    except ValueError as exc:
        raise CaptureError(f"{where}: {text!r} is not a valid date: {exc}") from None
    if day > dt.date.today() + dt.timedelta(days=1):
        raise CaptureError(f"{where}: {text} is in the future")
    return day


@dataclass(frozen=True)
class CameraIntrinsics:
    """A pinhole camera's intrinsics in px: a point (X, Y, Z) in the camera frame images at
    ``(cx + fx * X / Z, cy + fy * Y / Z)``. Lens distortion is assumed corrected (a RealSense's colour stream
    is rectified)."""

    fx: float
    fy: float
    cx: float
    cy: float

    def to_json(self) -> dict[str, float]:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy}


@dataclass(frozen=True)
class Manifest:
    """A validated sub-region manifest. Paths are relative to the sub-region folder."""

    frame_rate_hz: float
    frame_size: tuple[int, int]  # (width, height) px
    direction: str
    start_time: dt.datetime
    source_kind: str  # "frames" | "video"
    source_path: str  # pattern for frames, file for video
    camera: str = "unknown"
    num_frames: int | None = None
    depth_pattern: str | None = None
    gt_boxes: str | None = None
    gt_counts: str | None = None
    row_offset_m: float | None = None
    length_m: float | None = None
    qualities: tuple[str, ...] | None = None
    format_version: int = FORMAT_VERSION
    depth_scale_m: float = DEFAULT_DEPTH_SCALE_M
    intrinsics: CameraIntrinsics | None = None
    odometry_path: str | None = None

    def to_json(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "format_version": self.format_version,
            "camera": self.camera,
            "frame_rate_hz": self.frame_rate_hz,
            "frame_size": list(self.frame_size),
            "direction": self.direction,
            "start_time": self.start_time.isoformat(),
            "source": (
                {"kind": "frames", "pattern": self.source_path}
                if self.source_kind == "frames"
                else {"kind": "video", "path": self.source_path}
            ),
        }
        if self.num_frames is not None:
            d["num_frames"] = self.num_frames
        if self.depth_pattern:
            d["depth"] = {"pattern": self.depth_pattern}
            if self.depth_scale_m != DEFAULT_DEPTH_SCALE_M:
                d["depth"]["scale_m"] = self.depth_scale_m
        if self.intrinsics is not None:
            d["intrinsics"] = self.intrinsics.to_json()
        if self.odometry_path:
            d["odometry"] = {"path": self.odometry_path}
        if self.gt_boxes or self.gt_counts:
            d["ground_truth"] = {k: v for k, v in (("boxes", self.gt_boxes), ("counts", self.gt_counts)) if v}
        if self.row_offset_m is not None:
            d["row_offset_m"] = self.row_offset_m
        if self.length_m is not None:
            d["length_m"] = self.length_m
        if self.qualities is not None:
            d["qualities"] = list(self.qualities)
        return d


def _get(d: dict, key: str, types, where: str, required: bool = True, default=None):
    if key not in d:
        if required:
            raise CaptureError(f"{where}: missing required key {key!r}")
        return default
    value = d[key]
    if isinstance(value, bool) and bool not in (types if isinstance(types, tuple) else (types,)):
        raise CaptureError(f"{where}: {key!r} must be {types}, got {value!r}")
    if not isinstance(value, types):
        raise CaptureError(f"{where}: {key!r} must be {getattr(types, '__name__', types)}, got {value!r}")
    return value


def _metres(d: dict, key: str, where: str, allow_zero: bool) -> float | None:
    """An optional length along the row: finite, in [0, MAX_ROW_M] (or (0, MAX_ROW_M])."""
    value = _get(d, key, (int, float), where, required=False)
    if value is None:
        return None
    if not (math.isfinite(value) and (value >= 0 if allow_zero else value > 0) and value <= MAX_ROW_M):
        lo = "[0" if allow_zero else "(0"
        raise CaptureError(f"{where}: {key} must be a finite number in {lo}, {MAX_ROW_M:g}] metres, got {value!r}")
    return float(value)


def night_of(folder: str | Path) -> dt.date | None:
    """The date folder two levels above a sub-region folder (``<captures>/<date>/<row>/<sub>``), if any."""
    name = Path(folder).absolute().parent.parent.name
    if not _DATE_RE.fullmatch(name):
        return None
    try:
        return dt.date.fromisoformat(name)
    except ValueError:
        return None


def _check_night(start: dt.datetime, night: dt.date, where: str) -> None:
    """Refuse a start time whose local date is neither the night's date nor the morning after."""
    day = start.date()
    if day not in (night, night + dt.timedelta(days=1)):
        raise CaptureError(
            f"{where}: start_time {start.isoformat()} is on {day}, not in the night of {night} (expected "
            f"{night}, or {night + dt.timedelta(days=1)} after midnight); a misfiled capture or a wrong camera clock?"
        )


def _rel(path: Any, where: str, key: str) -> str:
    if not isinstance(path, str) or not _REL_RE.fullmatch(path):
        raise CaptureError(f"{where}: {key} {path!r} must be a relative path inside the sub-region folder")
    return path


def manifest_from_json(data: Any, where: str, night: dt.date | None = None) -> Manifest:
    """Validate a parsed manifest; ``where`` names the file in errors.

    Args:
        data: the parsed JSON.
        where: the manifest's path, for errors.
        night: the date folder the capture is filed under; ``start_time`` must lie in its night.
    """
    if not isinstance(data, dict):
        raise CaptureError(f"{where}: manifest must be a JSON object, got {type(data).__name__}")
    known = {
        "format_version", "camera", "frame_rate_hz", "frame_size", "direction", "start_time", "source",
        "num_frames", "depth", "ground_truth", "row_offset_m", "length_m", "qualities", "intrinsics", "odometry",
    }
    unknown = sorted(set(data) - known)
    if unknown:
        raise CaptureError(f"{where}: unknown key(s) {unknown}")
    version = _get(data, "format_version", int, where, required=False, default=FORMAT_VERSION)
    if version != FORMAT_VERSION:
        raise CaptureError(f"{where}: format_version {version} is not supported (expected {FORMAT_VERSION})")
    fps = _get(data, "frame_rate_hz", (int, float), where)
    if not (math.isfinite(fps) and MIN_FRAME_RATE_HZ <= fps <= MAX_FRAME_RATE_HZ):
        raise CaptureError(f"{where}: frame_rate_hz must be in (0, {MAX_FRAME_RATE_HZ:g}] "
                           f"(at least {MIN_FRAME_RATE_HZ:g} Hz), got {fps!r}")
    size = _get(data, "frame_size", list, where)
    if len(size) != 2 or not all(isinstance(v, int) and not isinstance(v, bool) and 8 <= v <= 16384 for v in size):
        raise CaptureError(f"{where}: frame_size must be [width, height] integers in 8..16384, got {size!r}")
    direction = _get(data, "direction", str, where)
    if direction not in DIRECTIONS:
        raise CaptureError(f"{where}: direction must be one of {list(DIRECTIONS)}, got {direction!r}")
    start_raw = _get(data, "start_time", str, where)
    try:
        start = dt.datetime.fromisoformat(start_raw)
    except ValueError:
        raise CaptureError(f"{where}: start_time {start_raw!r} is not an ISO-8601 date-time") from None
    if start.tzinfo is None:
        raise CaptureError(f"{where}: start_time {start_raw!r} needs a UTC offset, e.g. +10:00")
    if start > dt.datetime.now(dt.timezone.utc) + dt.timedelta(days=1):
        raise CaptureError(f"{where}: start_time {start_raw} is in the future")
    if night is not None:
        _check_night(start, night, where)
    source = _get(data, "source", dict, where)
    kind = _get(source, "kind", str, f"{where}: source")
    if kind == "frames":
        path = _rel(_get(source, "pattern", str, f"{where}: source"), where, "source.pattern")
        if "{index" not in path:
            raise CaptureError(f"{where}: source.pattern {path!r} must contain '{{index:06d}}' or similar")
    elif kind == "video":
        path = _rel(_get(source, "path", str, f"{where}: source"), where, "source.path")
    else:
        raise CaptureError(f"{where}: source.kind must be 'frames' or 'video', got {kind!r}")
    num_frames = _get(data, "num_frames", int, where, required=False)
    if num_frames is not None and not 0 <= num_frames <= MAX_NUM_FRAMES:
        raise CaptureError(f"{where}: num_frames must be >= 0 and at most {MAX_NUM_FRAMES}, got {num_frames}")
    depth = _get(data, "depth", dict, where, required=False)
    depth_pattern = _rel(_get(depth, "pattern", str, f"{where}: depth"), where, "depth.pattern") if depth else None
    depth_scale = _depth_scale(depth or {}, where)
    intrinsics = _intrinsics(data, (size[0], size[1]), where)
    odometry = _get(data, "odometry", dict, where, required=False)
    odometry_path = None
    if odometry is not None:
        unknown = sorted(set(odometry) - {"path"})
        if unknown:
            raise CaptureError(f"{where}: odometry has unknown key(s) {unknown} (expected 'path')")
        odometry_path = _rel(_get(odometry, "path", str, f"{where}: odometry"), where, "odometry.path")
    gt = _get(data, "ground_truth", dict, where, required=False) or {}
    gt_boxes = _rel(gt["boxes"], where, "ground_truth.boxes") if "boxes" in gt else None
    gt_counts = _rel(gt["counts"], where, "ground_truth.counts") if "counts" in gt else None
    row_offset = _metres(data, "row_offset_m", where, allow_zero=True)
    length = _metres(data, "length_m", where, allow_zero=False)
    qualities = _get(data, "qualities", list, where, required=False)
    if qualities is not None and not all(isinstance(q, str) for q in qualities):
        raise CaptureError(f"{where}: qualities must be a list of strings, got {qualities!r}")
    return Manifest(
        frame_rate_hz=float(fps),
        frame_size=(size[0], size[1]),
        direction=direction,
        start_time=start,
        source_kind=kind,
        source_path=path,
        camera=str(data.get("camera", "unknown")),
        num_frames=num_frames,
        depth_pattern=depth_pattern,
        gt_boxes=gt_boxes,
        gt_counts=gt_counts,
        row_offset_m=row_offset,
        length_m=length,
        qualities=None if qualities is None else tuple(qualities),
        format_version=version,
        depth_scale_m=depth_scale,
        intrinsics=intrinsics,
        odometry_path=odometry_path,
    )


def _depth_scale(depth: dict, where: str) -> float:
    """``depth.scale_m``: metres per depth-PNG unit, default millimetres."""
    unknown = sorted(set(depth) - {"pattern", "scale_m"})
    if unknown:
        raise CaptureError(f"{where}: depth has unknown key(s) {unknown} (expected 'pattern', 'scale_m')")
    scale = _get(depth, "scale_m", (int, float), f"{where}: depth", required=False, default=DEFAULT_DEPTH_SCALE_M)
    if not (math.isfinite(scale) and 1e-6 <= scale <= 0.1):
        raise CaptureError(f"{where}: depth.scale_m must be metres per unit in [1e-06, 0.1], got {scale!r}")
    return float(scale)


def _intrinsics(data: dict, size: tuple[int, int], where: str) -> CameraIntrinsics | None:
    """``intrinsics``: fx, fy, cx, cy in px, checked against the frame size."""
    raw = _get(data, "intrinsics", dict, where, required=False)
    if raw is None:
        return None
    keys = ("fx", "fy", "cx", "cy")
    unknown, missing = sorted(set(raw) - set(keys)), [k for k in keys if k not in raw]
    if unknown or missing:
        raise CaptureError(f"{where}: intrinsics must have exactly {list(keys)} (px); unknown {unknown}, "
                           f"missing {missing}")
    values = {k: _get(raw, k, (int, float), f"{where}: intrinsics") for k in keys}
    w, h = size
    for k, limit in (("fx", 100.0 * w), ("fy", 100.0 * h)):
        if not (math.isfinite(values[k]) and 0 < values[k] <= limit):
            raise CaptureError(f"{where}: intrinsics.{k} must be a focal length in (0, {limit:g}] px, got {values[k]!r}")
    for k, limit in (("cx", w), ("cy", h)):
        if not (math.isfinite(values[k]) and 0 <= values[k] <= limit):
            raise CaptureError(f"{where}: intrinsics.{k} must be inside the frame [0, {limit}] px, got {values[k]!r}")
    return CameraIntrinsics(*(float(values[k]) for k in keys))


def load_manifest(folder: str | Path) -> Manifest:
    """Read and validate ``<folder>/manifest.json``.

    In the capture layout (``<captures>/<date>/<row>/<sub_region>``) the date folder is the capture's
    night, and ``start_time`` must lie in it.

    Raises:
        CaptureError: the manifest is missing, not JSON, or invalid; the message names the file.
    """
    path = Path(folder) / MANIFEST_NAME
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CaptureError(f"{path}: manifest missing") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CaptureError(f"{path}: cannot read manifest: {exc}") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CaptureError(f"{path}: not valid JSON: {exc}") from None
    return manifest_from_json(data, str(path), night=night_of(folder))


def write_manifest(folder: str | Path, manifest: Manifest) -> Path:
    """Write ``manifest.json`` atomically (temp file, then rename)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    target = folder / MANIFEST_NAME
    fd, tmp = tempfile.mkstemp(prefix=".manifest.", suffix=".tmp", dir=folder)
    with os.fdopen(fd, "w", encoding="utf-8") as fh:
        json.dump(manifest.to_json(), fh, indent=2)
    os.replace(tmp, target)
    return target


@dataclass(frozen=True)
class SubRegionRef:
    """One sub-region capture of one night: ``<captures>/<date>/<row>/<sub_region>``."""

    captures: Path
    date: dt.date
    row: str
    sub_region: str

    def __post_init__(self) -> None:
        validate_name(self.row, "row")
        validate_name(self.sub_region, "sub-region")

    @property
    def path(self) -> Path:
        return self.captures / self.date.isoformat() / self.row / self.sub_region

    @property
    def key(self) -> str:
        return f"{self.date.isoformat()}/{self.row}/{self.sub_region}"


@dataclass
class DiscoveryReport:
    """What :func:`find_sub_regions` found and what it refused, with reasons."""

    found: list[SubRegionRef] = field(default_factory=list)
    refused: list[tuple[str, str]] = field(default_factory=list)  # (path, reason)


def find_sub_regions(
    captures: str | Path, date: dt.date | str, rows: list[str] | None = None
) -> DiscoveryReport:
    """List the sub-regions captured on ``date``, sorted by row then sub-region.

    Folders whose names fail :func:`pepperq.types.validate_name` are refused (listed with the reason),
    never followed. Symlinks that leave the capture tree are refused too.
    """
    captures = Path(captures)
    day = parse_date(date, str(captures / date)) if isinstance(date, str) else date
    night = captures / day.isoformat()
    report = DiscoveryReport()
    if not night.is_dir():
        raise CaptureError(f"{night}: no captures for {day.isoformat()}")
    wanted = None if rows is None else {validate_name(r, "row") for r in rows}
    root = night.resolve()
    for row_dir in sorted(night.iterdir()):
        if not row_dir.is_dir():
            continue
        try:
            validate_name(row_dir.name, "row")
        except ValueError as exc:
            report.refused.append((str(row_dir), str(exc)))
            continue
        if wanted is not None and row_dir.name not in wanted:
            continue
        for sr_dir in sorted(row_dir.iterdir()):
            if not sr_dir.is_dir():
                continue
            try:
                validate_name(sr_dir.name, "sub-region")
            except ValueError as exc:
                report.refused.append((str(sr_dir), str(exc)))
                continue
            if not sr_dir.resolve().is_relative_to(root):
                report.refused.append((str(sr_dir), "links outside the capture folder"))
                continue
            report.found.append(SubRegionRef(captures, day, row_dir.name, sr_dir.name))
    return report


def iter_dates(captures: str | Path) -> Iterator[dt.date]:
    """The valid date folders under ``captures``, oldest first (others are skipped)."""
    for p in sorted(Path(captures).iterdir()):
        if p.is_dir() and _DATE_RE.fullmatch(p.name):
            try:
                yield dt.date.fromisoformat(p.name)
            except ValueError:
                continue
