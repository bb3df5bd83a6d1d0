"""What to simulate: :class:`FarmSpec`, validated at construction, and the seeding helpers.

Every random draw in the simulator comes from a :class:`numpy.random.Generator` seeded from
``(seed, purpose, row, date, sub_region)`` through :func:`rng_for` (CRC-32 of names, never Python
``hash()``, never the global RNG), so the same spec gives byte-identical ground truth and images.
"""

from __future__ import annotations

import datetime as dt
import math
import zlib
from dataclasses import dataclass

import numpy as np

from pepperq.capture.manifest import MAX_NUM_FRAMES, MIN_FRAME_RATE_HZ
from pepperq.simulate.camera import FRUIT_WIDTH_M, MotionSpec
from pepperq.simulate.crops import crop_spec
from pepperq.types import DIRECTIONS, Direction, validate_name

__all__ = ["FOLIAGE_LEVELS", "FarmSpec", "rng_for", "sub_region_names"]

#: Foliage levels: ``dense`` is the paper's Tuesday/Wednesday crop, ``sparse`` its Thursday crop with
#: leaves removed to facilitate harvesting; ``medium`` sits between.
FOLIAGE_LEVELS = ("dense", "medium", "sparse")
OUTPUTS = ("frames", "video")
#: Video containers the simulator writes (both mp4v frames). MKV stays readable up to a cut (a power loss);
#: an MP4 keeps its index (moov atom) at the end, so a cut MP4 opens in no reader.
VIDEO_CONTAINERS = ("mkv", "mp4")


def _stable_int(value: object) -> int:
    """A platform- and run-independent 32-bit integer for a seed component."""
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        return int(value) & 0xFFFFFFFF
    if isinstance(value, dt.date):
        return value.toordinal()
    return zlib.crc32(str(value).encode("utf-8"))


def rng_for(seed: int, *parts: object) -> np.random.Generator:
    """A Generator seeded from ``seed`` and named parts (purpose, row, date, sub-region...)."""
    return np.random.default_rng(np.random.SeedSequence([_stable_int(seed)] + [_stable_int(p) for p in parts]))


def sub_region_names(count: int) -> tuple[str, ...]:
    """Sub-region folder names ``sub-01, sub-02, ...`` in capture order along the row."""
    return tuple(f"sub-{k + 1:02d}" for k in range(count))


@dataclass(frozen=True)
class FarmSpec:
    """One simulated farm: rows of pepper plants captured on consecutive days.

    Attributes:
        seed: master seed; everything is deterministic given the spec.
        start_date: the first capture night; day ``d`` is ``start_date + d`` days.
        days: number of consecutive capture nights (fruit persist, ripen and are harvested between them).
        rows: row names (folder names; see :func:`pepperq.types.validate_name`).
        sub_regions_per_row: contiguous sub-regions captured per row, named ``sub-01``...
        frames_per_sub_region: frames captured per sub-region.
        frame_rate_hz: camera frame rate.
        speed_m_s: platform speed along the row. A sub-region is ``frames / fps * speed`` metres long.
        direction: apparent motion of the plants in the image (``right_to_left``: fruit enter at the right).
        foliage: foliage level per day, cycled (``("dense", "sparse")``: dense, sparse, dense, ...).
        quality_mix: (green, mixed, red) shares of the *mature* fruit on the first day (paper: 36/8/56 %).
        juvenile_frac: share of the fruit present on the first day that are juvenile (small, green).
        frame_size: (width, height) px.
        output: ``"frames"`` (JPEG folder) or ``"video"`` (``video.<video_container>``).
        jpeg_quality: JPEG quality of written frames (and of the in-memory compression round trip).
        fruit_per_m: fruit hanging per metre of row inside the camera's vertical field of view.
        write_depth: also write 16-bit depth PNGs (mm) of the front-most layer per pixel.
        utc_offset_h: UTC offset of the capture clock (the paper's farm is in Queensland, +10).
        video_container: ``"mkv"`` (default: frames before a cut stay readable) or ``"mp4"``.
        motion: None (default) renders with renderer 1 (:mod:`pepperq.simulate.render`: five flat depth layers,
            one steady speed; old seeds give the same bytes); a :class:`~pepperq.simulate.camera.MotionSpec`
            renders with renderer 2 (:mod:`pepperq.simulate.depth_scene`: every object at its own depth,
            varying speed, stops, drops, shake). ``motion.speed_fw_per_frame`` overrides ``speed_m_s``.
        crop: the crop drawn, a name in :data:`pepperq.simulate.crops.CROPS` (``pepper``, ``tomato``).
        variety: the crop's variety (its ripe colour; ``""``: the crop's first, red).
        randomise: domain randomisation (:mod:`pepperq.simulate.randomise`): camera white balance, exposure,
            gamma, blur, noise and JPEG; the greenhouse behind the row; leaves with holes, yellowing and
            backlight; dark glossy fruit. Off by default: a farm without it renders exactly as before.
        camera_zoom: (min, max) focal-length factor drawn per sub-region capture, log-uniform (a closer camera
            or a narrower lens: fruit and leaves larger, fewer in view, faster across the frame); the manifest's
            intrinsics carry the capture's focal length. ``(1.0, 1.0)`` (default): the camera of before.
    """

    seed: int = 0
    start_date: dt.date = dt.date(2026, 12, 1)
    days: int = 2
    rows: tuple[str, ...] = ("row-01", "row-02")
    sub_regions_per_row: int = 2
    frames_per_sub_region: int = 120
    frame_rate_hz: float = 15.0
    speed_m_s: float = 0.1
    direction: Direction = "right_to_left"
    foliage: tuple[str, ...] = ("dense", "sparse")
    quality_mix: tuple[float, float, float] = (0.36, 0.08, 0.56)
    juvenile_frac: float = 0.1
    frame_size: tuple[int, int] = (640, 480)
    output: str = "frames"
    jpeg_quality: int = 90
    fruit_per_m: float = 14.0
    write_depth: bool = False
    utc_offset_h: float = 10.0
    video_container: str = "mkv"
    motion: MotionSpec | None = None
    crop: str = "pepper"
    variety: str = ""
    randomise: bool = False
    camera_zoom: tuple[float, float] = (1.0, 1.0)

    def __post_init__(self) -> None:
        def fail(key: str, expected: str, got: object) -> None:
            raise ValueError(f"FarmSpec.{key} must be {expected}, got {got!r}")

        if self.motion is not None:
            if not isinstance(self.motion, MotionSpec):
                fail("motion", "None or a MotionSpec", self.motion)
            fw = self.motion.speed_fw_per_frame
            if fw is not None and isinstance(self.frame_rate_hz, (int, float)):
                object.__setattr__(self, "speed_m_s", float(fw * FRUIT_WIDTH_M * self.frame_rate_hz))

        if not isinstance(self.seed, (int, np.integer)) or isinstance(self.seed, bool):
            fail("seed", "an int", self.seed)
        if isinstance(self.start_date, dt.datetime) or not isinstance(self.start_date, dt.date):
            fail("start_date", "a datetime.date", self.start_date)
        if not isinstance(self.days, int) or self.days < 1:
            fail("days", "an int >= 1", self.days)
        last = self.start_date + dt.timedelta(days=self.days - 1)
        if last > dt.date.today():
            fail("start_date", f"such that the last capture night ({last}) is not in the future", self.start_date)
        rows = (self.rows,) if isinstance(self.rows, str) else tuple(self.rows)
        object.__setattr__(self, "rows", rows)
        if not rows:
            fail("rows", "at least one row name", self.rows)
        for r in rows:
            validate_name(r, "row")
        if len(set(rows)) != len(rows):
            fail("rows", "unique names", rows)
        if not isinstance(self.sub_regions_per_row, int) or not 1 <= self.sub_regions_per_row <= 99:
            fail("sub_regions_per_row", "an int in 1..99", self.sub_regions_per_row)
        if not isinstance(self.frames_per_sub_region, int) or not 1 <= self.frames_per_sub_region <= MAX_NUM_FRAMES:
            fail("frames_per_sub_region", f"an int in 1..{MAX_NUM_FRAMES}", self.frames_per_sub_region)
        # The manifest's ranges, so every farm written is one the pipeline reads.
        for key, lo, hi in (("frame_rate_hz", MIN_FRAME_RATE_HZ, 1000.0), ("speed_m_s", 0.0, 5.0)):
            v = getattr(self, key)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0 and lo <= v <= hi):
                fail(key, f"a number in ({lo:g}, {hi:g}]" if lo == 0 else f"a number in [{lo:g}, {hi:g}]", v)
        if self.direction not in DIRECTIONS:
            fail("direction", f"one of {list(DIRECTIONS)}", self.direction)
        foliage = (self.foliage,) if isinstance(self.foliage, str) else tuple(self.foliage)
        object.__setattr__(self, "foliage", foliage)
        if not foliage or any(f not in FOLIAGE_LEVELS for f in foliage):
            fail("foliage", f"a non-empty sequence of {list(FOLIAGE_LEVELS)}", self.foliage)
        mix = tuple(float(v) for v in self.quality_mix)
        if len(mix) != 3 or any(not math.isfinite(v) or v < 0 for v in mix) or sum(mix) <= 0:
            fail("quality_mix", "three non-negative shares (green, mixed, red) with a positive sum", self.quality_mix)
        object.__setattr__(self, "quality_mix", tuple(v / sum(mix) for v in mix))
        if not isinstance(self.juvenile_frac, (int, float)) or not 0 <= self.juvenile_frac <= 1:
            fail("juvenile_frac", "a number in [0, 1]", self.juvenile_frac)
        size = tuple(self.frame_size)
        if len(size) != 2 or not all(isinstance(v, int) and 32 <= v <= 4096 for v in size):
            fail("frame_size", "(width, height) ints in 32..4096", self.frame_size)
        object.__setattr__(self, "frame_size", size)
        if self.output not in OUTPUTS:
            fail("output", f"one of {list(OUTPUTS)}", self.output)
        if self.video_container not in VIDEO_CONTAINERS:
            fail("video_container", f"one of {list(VIDEO_CONTAINERS)}", self.video_container)
        if not isinstance(self.jpeg_quality, int) or not 1 <= self.jpeg_quality <= 100:
            fail("jpeg_quality", "an int in 1..100", self.jpeg_quality)
        if not isinstance(self.fruit_per_m, (int, float)) or not 0 <= self.fruit_per_m <= 200:
            fail("fruit_per_m", "a number in [0, 200]", self.fruit_per_m)
        try:
            crop_spec(self.crop).variety(self.variety)
        except ValueError as exc:
            raise ValueError(f"FarmSpec.crop/variety: {exc}") from None
        if not isinstance(self.randomise, bool):
            fail("randomise", "a bool", self.randomise)
        zoom = tuple(self.camera_zoom) if isinstance(self.camera_zoom, (tuple, list)) else None
        if (zoom is None or len(zoom) != 2
                or not all(isinstance(z, (int, float)) and not isinstance(z, bool) for z in zoom)
                or not 0.25 <= zoom[0] <= zoom[1] <= 4.0):
            fail("camera_zoom", "(min, max) with 0.25 <= min <= max <= 4", self.camera_zoom)
        object.__setattr__(self, "camera_zoom", (float(zoom[0]), float(zoom[1])))
        if not isinstance(self.utc_offset_h, (int, float)) or not -14 <= self.utc_offset_h <= 14:
            fail("utc_offset_h", "hours in [-14, 14]", self.utc_offset_h)

    # ---- derived geometry -------------------------------------------------------------------
    @property
    def dates(self) -> tuple[dt.date, ...]:
        return tuple(self.start_date + dt.timedelta(days=d) for d in range(self.days))

    @property
    def sub_regions(self) -> tuple[str, ...]:
        return sub_region_names(self.sub_regions_per_row)

    @property
    def renderer(self) -> int:
        """1: flat depth layers, steady speed (``motion`` None); 2: per-object depth and real motion."""
        return 1 if self.motion is None else 2

    def zoom_of(self, row: str, date: dt.date, sub_region_index: int) -> float:
        """The focal-length factor of one sub-region capture (:attr:`camera_zoom`; 1.0 when it is (1, 1))."""
        lo, hi = self.camera_zoom
        if lo == hi:
            return lo
        rng = rng_for(self.seed, "camera-zoom", row, date, sub_region_index)
        return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))

    @property
    def step_m(self) -> float:
        """Camera travel between consecutive frames (m)."""
        return self.speed_m_s / self.frame_rate_hz

    @property
    def sub_region_length_m(self) -> float:
        return self.frames_per_sub_region * self.step_m

    @property
    def row_length_m(self) -> float:
        return self.sub_regions_per_row * self.sub_region_length_m

    def foliage_on(self, day_index: int) -> str:
        return self.foliage[day_index % len(self.foliage)]

    def day_index(self, date: dt.date) -> int:
        d = (date - self.start_date).days
        if not 0 <= d < self.days:
            raise ValueError(f"date {date} is outside the farm's capture nights {self.dates[0]}..{self.dates[-1]}")
        return d
