"""``pepperq simulate``: write a simulated farm's captures with ground truth (and optionally a preview / COCO)."""

from __future__ import annotations

import argparse
import datetime as dt
import json
from pathlib import Path

from pepperq.argtypes import scale_range
from pepperq.simulate.camera import FRUIT_WIDTH_M, MotionSpec
from pepperq.simulate.coco import DEFAULT_MIN_VISIBLE_FRACTION, export_coco
from pepperq.simulate.preview import render_preview
from pepperq.simulate.spec import FOLIAGE_LEVELS, VIDEO_CONTAINERS, FarmSpec
from pepperq.simulate.writer import read_counts, replace_farm, simulate_farm
from pepperq.types import DIRECTIONS


def _csv(text: str) -> tuple[str, ...]:
    return tuple(p.strip() for p in text.split(",") if p.strip())


def _mix(text: str) -> tuple[float, float, float]:
    parts = _csv(text)
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"--quality-mix needs three numbers green,mixed,red, got {text!r}")
    try:
        return tuple(float(p) for p in parts)  # type: ignore[return-value]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--quality-mix needs numbers, got {text!r}") from None


def _rows(text: str) -> tuple[str, ...]:
    """``3`` -> row-01..row-03, or a comma-separated list of names."""
    if text.isdigit():
        return tuple(f"row-{k + 1:02d}" for k in range(int(text)))
    return _csv(text)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate",
        help="simulate greenhouse-row captures with exact ground truth",
        description="Render a simulated farm (rows x sub-regions x nights) into the nightly capture layout, "
        "with per-frame ground-truth boxes and true counts beside each capture.",
    )
    d = FarmSpec()
    p.add_argument("--out", required=True, type=Path, help="captures folder to write (new or empty)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the whole farm in a non-empty --out (nothing of the old farm is kept)")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--start-date", type=dt.date.fromisoformat, default=d.start_date, help="first night, YYYY-MM-DD")
    p.add_argument("--days", type=int, default=d.days)
    p.add_argument("--rows", type=_rows, default=d.rows, help="row count (e.g. 2) or names row-01,row-02")
    p.add_argument("--sub-regions", type=int, default=d.sub_regions_per_row, help="sub-regions per row")
    p.add_argument("--frames", type=int, default=None,
                   help=f"frames per sub-region (default {d.frames_per_sub_region}, or from --sub-region-m)")
    p.add_argument("--sub-region-m", type=float, default=None, metavar="M",
                   help="sub-region length along the row (m) instead of --frames: frames = M / (speed / fps), "
                        "so farms at different speeds and frame rates film the same plants")
    p.add_argument("--fps", type=float, default=d.frame_rate_hz)
    p.add_argument("--speed", type=float, default=None,
                   help=f"m/s along the row (default: {d.speed_m_s}; renderer 2 can take --speed-fw instead)")
    p.add_argument("--direction", choices=DIRECTIONS, default=d.direction)
    p.add_argument("--foliage", type=_csv, default=d.foliage, help=f"per night, cycled; of {','.join(FOLIAGE_LEVELS)}")
    p.add_argument("--quality-mix", type=_mix, default=d.quality_mix, help="green,mixed,red shares")
    p.add_argument("--juvenile-frac", type=float, default=d.juvenile_frac)
    p.add_argument("--fruit-per-m", type=float, default=d.fruit_per_m)
    p.add_argument("--size", default="640x480", help="WIDTHxHEIGHT px")
    p.add_argument("--jpeg-quality", type=int, default=d.jpeg_quality)
    p.add_argument("--video", action="store_true", help="write one video instead of a JPEG folder")
    p.add_argument("--video-container", choices=VIDEO_CONTAINERS, default=d.video_container,
                   help="mkv (default): the frames before a cut (a power loss) stay readable; mp4: its index "
                        "(moov atom) is written last, so a cut file opens in no reader")
    p.add_argument("--depth", action="store_true", help="also write 16-bit depth PNGs (mm)")
    p.add_argument("--crop", default=d.crop, help="crop drawn (pepperq/simulate/crops.py): pepper, tomato")
    p.add_argument("--variety", default=d.variety, help="the crop's variety, its ripe colour (pepper: red, yellow, "
                   "orange); default the crop's first")
    p.add_argument("--randomise", action="store_true",
                   help="domain randomisation: camera, greenhouse, leaves, glossy fruit (pepperq/simulate/randomise.py)")
    p.add_argument("--zoom", type=scale_range, default=d.camera_zoom, metavar="LO,HI",
                   help="focal-length factor per sub-region capture, log-uniform in [LO, HI] (0.25-4): a closer "
                        "camera or a narrower lens, e.g. 0.8,2.2 for close-up fruit (default: 1, the camera of before)")
    m = p.add_argument_group(
        "real motion (renderer 2)",
        "Every leaf, stem and fruit at its own depth (0.3-0.8 m) through a pinhole camera, with varying speed, "
        "stops, frame drops and shake; also writes ground_truth/camera.csv (the full motion). Without --motion the "
        "flat-layer renderer 1 runs and old seeds give the same frames.")
    md = MotionSpec()
    m.add_argument("--motion", action="store_true", help="render with real motion (implied by any option below)")
    m.add_argument("--speed-fw", type=float, default=None, metavar="S",
                   help=f"mean speed in fruit widths per frame ({FRUIT_WIDTH_M * 100:g} cm each; 0.2-1.5 the sweep's "
                        "range); sets --speed to S * fruit width * fps")
    m.add_argument("--speed-variation", type=float, default=None, help=f"relative speed changes (default "
                   f"{md.speed_variation})")
    m.add_argument("--stops", type=float, default=None, help=f"expected stops per sub-region (default "
                   f"{md.stops_per_capture})")
    m.add_argument("--drop-rate", type=float, default=None, help=f"share of frames dropped (default {md.drop_rate})")
    m.add_argument("--shake", type=float, default=None, help=f"camera shake scale, 0 = none (default {md.shake})")
    m.add_argument("--depth-spread", type=float, default=None,
                   help=f"scale of each object's own depth, 0 = one depth per layer (default {md.depth_spread})")
    m.add_argument("--exposure-ms", type=float, default=None, help="exposure for motion blur (default: a share of "
                   "the frame period per night)")
    p.add_argument("--preview", nargs="?", const="", default=None, metavar="PNG",
                   help="also write a contact sheet (default <out>/preview.png)")
    p.add_argument("--preview-reference", type=Path, default=None, metavar="DIR",
                   help="real frames shown beside the simulated ones in the preview (e.g. ../shared/reference)")
    p.add_argument("--coco", type=Path, default=None, metavar="DIR", help="also export a COCO json + images here")
    p.add_argument("--coco-rows", type=_csv, default=None, help="rows for the COCO export (default all)")
    p.add_argument("--coco-every", type=int, default=5, help="every n-th frame into the COCO export")
    p.add_argument("--coco-min-visible", type=float, default=DEFAULT_MIN_VISIBLE_FRACTION)
    p.set_defaults(func=_run)


def _check_out(out: Path, overwrite: bool) -> None:
    """Refuse an ``--out`` that is a file, or a non-empty folder without ``--overwrite``."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out}: --out is a file, not a captures folder")
    if not overwrite and out.is_dir() and any(out.iterdir()):
        raise ValueError(f"{out}: --out is not empty (an earlier farm?); give a new or empty folder, or "
                         "--overwrite to replace the whole farm")


_MOTION_ARGS = {"speed_fw": "speed_fw_per_frame", "speed_variation": "speed_variation",
                "stops": "stops_per_capture", "drop_rate": "drop_rate", "shake": "shake",
                "depth_spread": "depth_spread", "exposure_ms": "exposure_ms"}


def motion_from_args(args: argparse.Namespace) -> MotionSpec | None:
    """The MotionSpec the options ask for, or None (renderer 1) when no motion option is given."""
    given = {key: getattr(args, name) for name, key in _MOTION_ARGS.items() if getattr(args, name) is not None}
    if not (args.motion or given):
        return None
    return MotionSpec(**given)


def frames_for(sub_region_m: float, speed_m_s: float, fps: float) -> int:
    """Frames that film ``sub_region_m`` of row at ``speed_m_s`` and ``fps`` (at least 1)."""
    if not (sub_region_m > 0 and speed_m_s > 0 and fps > 0):
        raise ValueError(f"--sub-region-m must be > 0 m, got {sub_region_m}")
    return max(1, int(round(sub_region_m * fps / speed_m_s)))


def _run(args: argparse.Namespace) -> int:
    try:
        w, h = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        raise ValueError(f"--size must be WIDTHxHEIGHT, got {args.size!r}") from None
    motion = motion_from_args(args)
    speed = FarmSpec().speed_m_s if args.speed is None else args.speed
    if motion is not None and motion.speed_fw_per_frame is not None:
        if args.speed is not None:
            raise ValueError("give --speed (m/s) or --speed-fw (fruit widths per frame), not both")
        speed = motion.speed_fw_per_frame * FRUIT_WIDTH_M * args.fps
    if args.frames is not None and args.sub_region_m is not None:
        raise ValueError("give --frames or --sub-region-m, not both")
    frames = FarmSpec().frames_per_sub_region if args.frames is None else args.frames
    if args.sub_region_m is not None:
        frames = frames_for(args.sub_region_m, speed, args.fps)
    spec = FarmSpec(
        seed=args.seed, start_date=args.start_date, days=args.days, rows=args.rows,
        sub_regions_per_row=args.sub_regions, frames_per_sub_region=frames, frame_rate_hz=args.fps,
        speed_m_s=speed, direction=args.direction, motion=motion, foliage=args.foliage, quality_mix=args.quality_mix,
        juvenile_frac=args.juvenile_frac, frame_size=(w, h), output="video" if args.video else "frames",
        jpeg_quality=args.jpeg_quality, fruit_per_m=args.fruit_per_m, write_depth=args.depth,
        video_container=args.video_container, crop=args.crop, variety=args.variety, randomise=args.randomise,
        camera_zoom=args.zoom,
    )
    _check_out(args.out, args.overwrite)
    refs = replace_farm(args.out, spec) if args.overwrite else simulate_farm(args.out, spec)
    head = ("date", "row", "sub-region", "foliage")
    print(f"{head[0]:<10}  {head[1]:<10} {head[2]:<10} {head[3]:<7} {'green':>5} {'mixed':>5} {'red':>5} {'total':>5}")
    for ref in refs:
        c = read_counts(ref)
        n = c["counts"]
        print(f"{ref.date.isoformat():<10}  {ref.row:<10} {ref.sub_region:<10} {c.get('foliage', ''):<7} "
              f"{n['green']:>5} {n['mixed']:>5} {n['red']:>5} {c['total']:>5}")
    if args.preview is not None:
        png = Path(args.preview) if args.preview else args.out / "preview.png"
        print(f"preview: {render_preview(args.out, png, reference=args.preview_reference)}")
    if args.coco is not None:
        path = export_coco(args.out, args.coco, rows=args.coco_rows, every_nth_frame=args.coco_every,
                           min_visible_fraction=args.coco_min_visible)
        doc = json.loads(path.read_text())
        print(f"coco: {path} ({len(doc['images'])} images, {len(doc['annotations'])} boxes)")
    return 0
