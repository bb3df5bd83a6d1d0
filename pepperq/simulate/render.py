"""Render one sub-region capture: frames plus exact per-frame ground truth.

The scene is a stack of depth layers (background row, leaf wall, two fruit layers, near leaves), each
pre-rendered once into a horizontal *strip* in that layer's own pixel scale ``f / z``. A frame is the
strips cropped at the camera position and composited back to front, so near leaves move faster than
fruit and the background slower (parallax). Strips are built in chunks of frames, which keeps memory
bounded for long captures; element placement is in integer global pixels per layer, so chunks join
without seams.

Ground truth is computed from the same pixels: a fruit pixel is visible in a frame when the fruit is the
top element of its layer there (fruit and leaves in the same layer overlap in painter's order) and the
layers in front let through more than half the light (combined transmission > 0.5). The box is the
extent of the visible pixels, ``visible_fraction`` = visible pixels / the fruit's full silhouette
(body + calyx, before occlusion and frame clipping). Boxes are measured before motion blur, noise and
compression, so a blurred edge may spill a pixel or two past its box.

Camera and scene effects, all deterministic per (seed, row, date, sub-region): per-layer defocus (the
camera focuses on the fruit) and motion blur (each layer smears by its own image speed), dappled light
anchored to the plants, per-fruit shading, near-leaf sway, a smooth vertical bob of the platform, gain
drift with partial auto-exposure, warm/cool white balance per night, vignetting, halation around the
clipped roof gaps and sensor noise; JPEG compression is applied by the writer / ``iter_frames``.
"""

from __future__ import annotations

import datetime as dt
import functools
import logging
import math
from dataclasses import dataclass
from typing import Iterator

import cv2
import numpy as np

from pepperq.simulate.farm import (
    FRUIT_LAYERS,
    LAYERS,
    LEAF_KEEP,
    PLANT_SPACING_M,
    QUALITY_NAMES,
    date_jitter,
    fruit_population,
    fruit_state,
    leaf_population,
)
from pepperq.simulate.spec import FarmSpec, rng_for
from pepperq.simulate.crops import crop_spec, draw_round_fruit
from pepperq.simulate.randomise import apply_camera_look, camera_look, glossy_fruit, greenhouse_clutter, vary_leaf
from pepperq.simulate.sprites import FruitSprite, draw_fruit, leaf_bank, transform_sprite

__all__ = ["FrameTruth", "SceneFruit", "SubRegionScene", "draw_stem", "focal_px"]

log = logging.getLogger(__name__)

#: Horizontal focal length as a share of the image width: a RealSense colour camera's ~68 degree field.
FOCAL_FRAC = 0.74
CHUNK_FRAMES = 192
#: Brightness of each layer: less light reaches deep into the canopy.
LAYER_LIGHT = {"wall": 0.62, "fruit_back": 0.86, "fruit_front": 1.0, "front": 1.08}
#: Defocus (Gaussian sigma as a share of the image width) per layer: the camera focuses on the fruit.
LAYER_DEFOCUS = {"background": 0.004, "wall": 0.0012, "fruit_back": 0.0, "fruit_front": 0.0, "front": 0.0035}
VISIBLE_TRANSMISSION = 0.5
#: Strength of the dappled light (gain 1 +- this) on the plant layers.
LIGHT_PATCH_AMPLITUDE = 0.22


def focal_px(width_px: int) -> float:
    return FOCAL_FRAC * width_px


@dataclass(frozen=True)
class FrameTruth:
    """Ground truth of one frame, row-aligned arrays of length N (N may be 0)."""

    index: int
    fruit_id: np.ndarray  # (N,) int64
    xyxy: np.ndarray  # (N, 4) float32 px, visible part; pixel (c, r) covers [c, c+1) x [r, r+1)
    quality: np.ndarray  # (N,) int8 index into QUALITY_NAMES
    visible_fraction: np.ndarray  # (N,) float32 in (0, 1]
    juvenile: np.ndarray  # (N,) bool
    visible_px: np.ndarray  # (N,) int64 visible pixels


@dataclass(frozen=True)
class SceneFruit:
    """A fruit that can appear in this capture."""

    fruit_id: int
    x_m: float
    quality: int
    juvenile: bool
    layer: str
    area_px: int


@dataclass
class _Strip:
    g0: int  # global px of column 0
    color: np.ndarray  # (H, Ws, 3) float32 premultiplied
    alpha: np.ndarray  # (H, Ws) float32
    ids: np.ndarray | None = None  # (H, Ws) int32: scene fruit index + 1, 0 none (fruit layers only)
    color8: np.ndarray | None = None  # (H, Ws, 3) uint8 premultiplied colour, for fast compositing
    trans8: np.ndarray | None = None  # (H, Ws, 3) uint8 255 * (1 - alpha)


def _paste(strip: _Strip, color: np.ndarray, alpha: np.ndarray, x0: int, y0: int) -> tuple | None:
    """Composite a sprite (straight colour, alpha) over the strip at top-left (x0, y0) strip px.

    Returns the (strip slice, sprite slice) pair actually written, or None when outside.
    """
    H, Ws = strip.alpha.shape
    h, w = alpha.shape
    sx0, sy0 = max(x0, 0), max(y0, 0)
    sx1, sy1 = min(x0 + w, Ws), min(y0 + h, H)
    if sx1 <= sx0 or sy1 <= sy0:
        return None
    dst = (slice(sy0, sy1), slice(sx0, sx1))
    src = (slice(sy0 - y0, sy1 - y0), slice(sx0 - x0, sx1 - x0))
    a = alpha[src]
    a3 = a[..., None]
    strip.color[dst] = strip.color[dst] * (1.0 - a3) + color[src] * a3
    strip.alpha[dst] = strip.alpha[dst] * (1.0 - a) + a
    return dst, src


@functools.lru_cache(maxsize=16)
def _background_tile(seed: int, row: str, width: int, height: int, randomise: bool = False) -> np.ndarray:
    """A periodic (height, period) BGR uint8 texture: the next row's plants against the white roof.

    The sky through the roof is near white (the RealSense clips it); the far plants are dark, desaturated
    leaf silhouettes in clumps (one per plant, every 0.25 m) with bright gaps between them. It is drawn at
    half resolution for frames >= 320 px wide (it is out of focus anyway) and scaled up, which keeps the
    per-row set-up cost low. The texture repeats every ``4 * width`` px. ``randomise``: draw the greenhouse
    (roof glare, gutters, lamps, pipes, floor film: :func:`~pepperq.simulate.randomise.greenhouse_clutter`).
    """
    rng = rng_for(seed, "background", row)
    period = max(4 * width, 256)
    scale = 2 if width >= 320 else 1
    ph, pw = -(-height // scale), period // scale
    yy = np.linspace(0, 1, ph, dtype=np.float32)[:, None, None]
    sky = np.array([252, 254, 252], np.float32) * rng.uniform(0.98, 1.06)
    tile = _Strip(0, np.ones((ph, pw, 3), np.float32) * sky * (1.0 - 0.12 * yy), np.ones((ph, pw), np.float32))
    # Greenhouse posts and trellis wires, behind the far plants.
    for _ in range(int(rng.integers(1, 3))):
        x = int(rng.uniform(0, pw))
        cv2.line(tile.color, (x, 0), (x, ph), (165, 168, 165), max(1, width // (100 * scale)), cv2.LINE_AA)
    for _ in range(2):
        y = int(rng.uniform(0.05, 0.4) * ph)
        cv2.line(tile.color, (0, y), (pw, y), (185, 188, 185), 1, cv2.LINE_AA)
    if randomise:
        greenhouse_clutter(tile.color, rng_for(seed, "randomise-background", row), scale)
    bank = leaf_bank(seed)
    ppm = focal_px(width) / LAYERS[0][1] / scale
    spacing = PLANT_SPACING_M * ppm
    n_per_plant = int(0.9 * 0.12 / 0.1**2 * 15)
    for k in range(int(pw / spacing) + 1):
        xc = k * spacing + rng.normal(0, 0.05 * ppm)
        top = ph * rng.uniform(-0.15, 0.25)
        for _ in range(n_per_plant):
            x = xc + rng.normal(0, 0.08 * ppm)
            y = rng.uniform(top, ph * 1.05)
            leaf = bank[int(rng.integers(len(bank)))]
            length = rng.uniform(0.07, 0.16) * ppm
            c, a = transform_sprite(leaf.color, leaf.alpha, length, rng.uniform(-180, 180), False)
            c = c * rng.uniform(0.35, 0.8) + np.float32(10)
            d = a.shape[0]
            for dx in (-pw, 0, pw):
                _paste(tile, c, a, int(x - d / 2) + dx, int(y - d / 2))
    # Scale up and blur with wrap-around so the texture stays seamless across its period.
    sigma = max(0.6, LAYER_DEFOCUS["background"] * width)
    m = int(4 * sigma) + 2
    mh = -(-m // scale)
    wrapped = np.concatenate([tile.color[:, -mh:], tile.color, tile.color[:, :mh]], axis=1)
    if scale > 1:
        wrapped = cv2.resize(wrapped, (wrapped.shape[1] * scale, ph * scale), interpolation=cv2.INTER_LINEAR)
    m_full = mh * scale
    out = cv2.GaussianBlur(wrapped, (0, 0), sigma)[:height, m_full : m_full + period]
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)  # uint8 keeps the cache small (~4 MB per row at 640x480)


# ~0.3 MB per sprite at 640x480: 128 of them bound the cache to ~40 MB.
@functools.lru_cache(maxsize=128)
def _fruit_sprite(
    seed: int, fruit_id: int, width_px: float, height_px: float, redness: float, juvenile: bool, lobes: int, tilt: float,
    crop: str = "pepper", variety: str = "", randomise: bool = False,
):
    """A fruit's sprite, drawn from its own generator and cached: adjacent sub-regions of a night share fruit.

    The crop's spec (:mod:`pepperq.simulate.crops`) picks the shape and colours; Red Jet pepper draws as it
    always did. ``randomise``: dark glossy green and a sharp specular spot (:func:`glossy_fruit`)."""
    sprite = _draw_sprite(seed, fruit_id, width_px, height_px, redness, juvenile, lobes, tilt, crop, variety)
    if not randomise:
        return sprite
    color = glossy_fruit(sprite.color, sprite.mask, redness, rng_for(seed, "randomise-fruit", fruit_id))
    return FruitSprite(color, sprite.alpha, sprite.mask, sprite.anchor)


def _draw_sprite(seed, fruit_id, width_px, height_px, redness, juvenile, lobes, tilt, crop, variety):
    rng = rng_for(seed, "fruit-sprite", fruit_id)
    spec = crop_spec(crop)
    if spec.shape == "round":
        return FruitSprite(*draw_round_fruit(rng, spec, spec.variety(variety), width_px, height_px, redness, juvenile,
                                             tilt))
    if not variety or variety == "red":
        return draw_fruit(rng, width_px, height_px, redness, juvenile, lobes, tilt)
    v = spec.variety(variety)
    return draw_fruit(rng, width_px, height_px, redness, juvenile, lobes, tilt, v.ripe_bgr, v.turning_bgr)


@functools.lru_cache(maxsize=32)
def _light_tile(seed: int, row: str, layer: str, date: dt.date, width: int, height: int) -> np.ndarray:
    """Dappled light on a layer: a smooth gain map (height, period / 8), periodic, anchored to the row.

    Light through the roof and the canopy above falls unevenly; the pattern moves with the plants (it is
    indexed by global strip columns) and changes night to night.
    """
    rng = rng_for(seed, "light", row, layer, date)
    period8 = max(width // 2, 32)  # period = 4 * width at full resolution
    h8 = max(-(-height // 8), 4)
    n = rng.standard_normal((h8, period8)).astype(np.float32)
    n = np.concatenate([n, n, n], axis=1)  # wrap for a seamless blur
    n = cv2.GaussianBlur(n, (0, 0), max(1.5, width / 8 * 0.06))[:, period8 : 2 * period8]
    n = (n - n.mean()) / (n.std() + 1e-6)
    g = 1.0 + LIGHT_PATCH_AMPLITUDE * np.tanh(n)
    return cv2.resize(g.astype(np.float32), (period8, height), interpolation=cv2.INTER_LINEAR)



def draw_stem(mask: np.ndarray, twine: np.ndarray, rng: np.random.Generator, ys: np.ndarray, x_m: float,
              x0_px: float, cy_px: float, ppm: float) -> None:
    """One main stem at ``x_m`` (m), its trellis twine and 2-4 side branches, drawn into ``mask`` and ``twine``
    (uint8) at ``ppm`` pixels per metre; ``x0_px`` / ``cy_px`` place x = 0 and the stem's vertical centre.
    Both renderers draw their stems with it, so the random draws come in the same order."""
    wob = rng.uniform(0.005, 0.02) * np.sin(ys * rng.uniform(3, 8) + rng.uniform(0, 6.3))
    px = (x_m + wob) * ppm + x0_px
    py = cy_px + ys * ppm
    pts = np.stack([px, py], 1).astype(np.int32)
    cv2.polylines(mask, [pts], False, 255, max(1, int(0.006 * ppm)), cv2.LINE_AA)
    if rng.random() < 0.6:
        cv2.polylines(twine, [pts + np.array([int(0.012 * ppm), 0])], False, 160, 1, cv2.LINE_AA)
    for _b in range(int(rng.integers(2, 5))):
        y0 = rng.uniform(-0.5, 0.5)
        ang = rng.uniform(0.4, 1.2) * (1 if rng.random() < 0.5 else -1)
        ln = rng.uniform(0.08, 0.2)
        i0 = np.interp(y0, ys, px), cy_px + y0 * ppm
        i1 = i0[0] + math.sin(ang) * ln * ppm, i0[1] - math.cos(ang) * ln * ppm
        p0, p1 = (int(i0[0]), int(i0[1])), (int(i1[0]), int(i1[1]))
        cv2.line(mask, p0, p1, 255, max(1, int(0.004 * ppm)), cv2.LINE_AA)

class SubRegionScene:
    """One sub-region capture of one night: frames and ground truth, generated lazily in chunks.

    Args:
        spec: the farm.
        row: row name (one of ``spec.rows``).
        date: capture night (one of ``spec.dates``).
        sub_region_index: 0-based index along the row.

    Raises:
        ValueError: the row, date or sub-region is not part of the farm.
    """

    def __init__(
        self, spec: FarmSpec, row: str, date: dt.date, sub_region_index: int, *, chunk_frames: int = CHUNK_FRAMES
    ) -> None:
        if row not in spec.rows:
            raise ValueError(f"row {row!r} is not in the farm's rows {list(spec.rows)}")
        if not 0 <= sub_region_index < spec.sub_regions_per_row:
            raise ValueError(f"sub_region_index must be in 0..{spec.sub_regions_per_row - 1}, got {sub_region_index}")
        if chunk_frames < 1:
            raise ValueError(f"chunk_frames must be >= 1, got {chunk_frames}")
        self.chunk_frames = int(chunk_frames)
        self.spec = spec
        self.row = row
        self.date = date
        self.day = spec.day_index(date)
        self.sub_region_index = sub_region_index
        self.sub_region = spec.sub_regions[sub_region_index]
        self.foliage = spec.foliage_on(self.day)
        self.W, self.H = spec.frame_size
        self.zoom = spec.zoom_of(row, date, sub_region_index)
        self.f = focal_px(self.W) * self.zoom
        self.cx, self.cy = self.W / 2.0, self.H / 2.0
        # Strips are taller than the frame by a margin each side: the camera bobs up and down a little.
        self.margin = int(math.ceil(0.02 * self.H)) + 1
        self.Hs = self.H + 2 * self.margin
        self.scy = self.cy + self.margin  # strip row of the camera axis when the camera is level
        self.n_frames = spec.frames_per_sub_region
        self.row_offset_m = sub_region_index * spec.sub_region_length_m
        self.length_m = spec.sub_region_length_m
        i = np.arange(self.n_frames, dtype=np.float64)
        travel = (i + 0.5) * spec.step_m
        # right_to_left: the camera moves towards +x, so the plants move left in the image.
        self.x_cam_m = self.row_offset_m + (travel if spec.direction == "right_to_left" else self.length_m - travel)
        self.ppm = {name: self.f / z for name, z in LAYERS}
        self.z = dict(LAYERS)
        self.offsets = {
            name: np.round(self.x_cam_m * self.ppm[name] - self.cx).astype(np.int64) for name, _ in LAYERS
        }
        self._rng = rng_for(spec.seed, "scene", row, date, sub_region_index)
        # The near leaves sway a little in the air the platform pushes (smooth, zero-mean, ~0.4 % of W).
        sway_rng = rng_for(spec.seed, "sway", row, date, sub_region_index)
        t = np.arange(self.n_frames)
        sway = np.sin(2 * np.pi * t / sway_rng.uniform(12, 30) + sway_rng.uniform(0, 6.3))
        self.offsets["front"] = self.offsets["front"] + np.round(0.004 * self.W * sway).astype(np.int64)
        self._setup_fruit()
        self._setup_camera_effects()

    # ---- set-up ---------------------------------------------------------------------------------
    def _setup_fruit(self) -> None:
        pop = fruit_population(self.spec, self.row)
        st = fruit_state(pop, self.day)
        half_view_m = {n: (self.W / 2 + 0.2 * self.W) / self.ppm[n] for n in FRUIT_LAYERS}
        lo, hi = self.x_cam_m.min(), self.x_cam_m.max()
        self.fruit: list[SceneFruit] = []
        self._fruit_pop_index: list[int] = []
        for k in np.flatnonzero(st.present):
            layer = FRUIT_LAYERS[int(pop.layer[k])]
            if not lo - half_view_m[layer] <= pop.x_m[k] <= hi + half_view_m[layer]:
                continue
            self._fruit_pop_index.append(int(k))
        self._pop, self._state = pop, st
        self._sprites: dict[int, object] = {}
        for k in self._fruit_pop_index:
            layer = FRUIT_LAYERS[int(pop.layer[k])]
            ppm = self.ppm[layer]
            sprite = _fruit_sprite(
                self.spec.seed,
                int(pop.fruit_id[k]),
                float(st.width_m[k] * ppm),
                float(st.height_m[k] * ppm),
                float(st.redness[k]),
                bool(st.juvenile[k]),
                int(pop.lobes[k]),
                float(pop.tilt_deg[k]),
                self.spec.crop,
                self.spec.variety,
                self.spec.randomise,
            )
            self._sprites[k] = sprite
            self.fruit.append(
                SceneFruit(
                    fruit_id=int(pop.fruit_id[k]),
                    x_m=float(pop.x_m[k]),
                    quality=int(st.quality[k]),
                    juvenile=bool(st.juvenile[k]),
                    layer=layer,
                    area_px=int(sprite.mask.sum()),
                )
            )
        # Strip-space rectangle (global px) of each fruit sprite: x0, y0 and its sprite.
        self._fruit_place = []
        for k in self._fruit_pop_index:
            layer = FRUIT_LAYERS[int(pop.layer[k])]
            s = self._sprites[k]
            gx = int(round(pop.x_m[k] * self.ppm[layer])) - s.anchor[0]
            gy = int(round(self.scy + pop.y_m[k] * self.ppm[layer])) - s.anchor[1]
            self._fruit_place.append((layer, gx, gy, s))

    def _setup_camera_effects(self) -> None:
        rng = self._rng
        n = self.n_frames
        day_rng = rng_for(self.spec.seed, "day-light", self.date)
        self.exposure = float(day_rng.uniform(0.88, 1.12)) * float(rng.uniform(0.96, 1.04))
        # Colour temperature drifts along the warm-cool axis only (no magenta casts).
        warm = float(day_rng.uniform(-0.035, 0.035) + rng.uniform(-0.01, 0.01))
        self.white_balance = np.array([1.0 - warm, 1.0, 1.0 + warm], np.float32)
        phase = rng.uniform(0, 2 * np.pi)
        period = rng.uniform(40, 160)
        walk = np.clip(np.cumsum(rng.normal(0, 0.004, n)), -0.12, 0.12)  # bounded for long captures
        self.frame_gain = (1 + 0.05 * np.sin(2 * np.pi * np.arange(n) / period + phase) + walk).astype(np.float32)
        # The platform bobs on its rails: a smooth vertical image shift of up to +-margin px (camera pitch,
        # the same for every depth).
        bob = 0.6 * np.sin(2 * np.pi * np.arange(n) / rng.uniform(20, 60) + rng.uniform(0, 6.3))
        bob += 0.4 * np.clip(np.cumsum(rng.normal(0, 0.15, n)), -1, 1)
        self.dy = np.clip(np.round(bob * self.margin), -self.margin, self.margin).astype(np.int64)
        # Motion blur: the exposure covers this share of the frame period, so each layer smears by its own
        # image speed (near leaves most, the background least). Blur commutes with the strip's translation,
        # so it is applied once per strip rather than per frame.
        self.exposure_frac = float(day_rng.uniform(0.15, 0.45))
        self.blur_px = {
            name: int(max(1, round(self.spec.step_m * self.ppm[name] * self.exposure_frac))) for name, _ in LAYERS
        }
        yy, xx = np.mgrid[0 : self.H, 0 : self.W].astype(np.float32)
        r2 = ((xx - self.cx) / self.cx) ** 2 + ((yy - self.cy) / self.cy) ** 2
        self.vignette = (1.0 - 0.22 * r2 / 2).astype(np.float32)
        self._gain_map8 = np.clip(self.vignette[..., None] * self.white_balance * 128 + 0.5, 0, 255).astype(np.uint8)
        self.noise_sigma = float(rng.uniform(2.0, 4.5))
        self.ae_target = float(rng.uniform(105, 130))
        self.sharpen = float(rng.uniform(0.25, 0.55)) if self.W >= 64 else 0.0
        self._ae: float | None = None
        pad = 16
        noise = np.round(rng.standard_normal((2, self.H + pad, self.W + pad, 3)) * self.noise_sigma)
        noise = np.clip(noise, -255, 255)
        self._noise_pos = np.clip(noise, 0, None).astype(np.uint8)
        self._noise_neg = np.clip(-noise, 0, None).astype(np.uint8)
        self._noise_offsets = rng.integers(0, pad, (n, 3))
        self.look = None
        if self.spec.randomise:
            self.look = camera_look(rng_for(self.spec.seed, "randomise-camera", self.row, self.date,
                                            self.sub_region_index))

    # ---- strips ---------------------------------------------------------------------------------
    def _leaves_for(self, layer: str):
        pop = leaf_population(self.spec, self.row, layer)
        keep = pop.removal_rank < LEAF_KEEP[self.foliage][layer]
        dxy, dang = date_jitter(self.spec, self.row, layer, self.date, len(pop.x_m))
        return pop, keep, dxy, dang

    def _draw_leaves(self, strip: _Strip, layer: str, g1: int, front_of_fruit: bool | None) -> None:
        pop, keep, dxy, dang = self._leaves_for(layer)
        ppm = self.ppm[layer]
        bank = leaf_bank(self.spec.seed)
        light = LAYER_LIGHT[layer]
        for j in np.flatnonzero(keep):
            if front_of_fruit is not None and bool(pop.in_front_of_fruit[j]) != front_of_fruit:
                continue
            length_px = pop.length_m[j] * ppm
            gx = (pop.x_m[j] + dxy[j, 0]) * ppm
            if gx + length_px < strip.g0 or gx - length_px > g1:
                continue
            gy = self.scy + (pop.y_m[j] + dxy[j, 1]) * ppm
            if gy + length_px < 0 or gy - length_px > self.Hs:
                continue
            leaf = bank[int(pop.sprite[j])]
            angle = float(pop.angle_deg[j] + dang[j])
            if not front_of_fruit and length_px >= 12:
                self._draw_petiole(strip, gx - strip.g0, gy, length_px, angle, bool(pop.flip[j]), ppm, light)
            c, a = transform_sprite(leaf.color, leaf.alpha, length_px, angle, bool(pop.flip[j]))
            c = c * (pop.tint[j] * light).astype(np.float32)
            if self.spec.randomise:
                c, a = vary_leaf(c, a, rng_for(self.spec.seed, "randomise-leaf", self.row, layer, int(j)))
            d = a.shape[0]
            placed = _paste(strip, c, a, int(round(gx - d / 2)) - strip.g0, int(round(gy - d / 2)))
            if placed is not None and strip.ids is not None:
                dst, src = placed
                strip.ids[dst][a[src] >= 0.5] = 0

    @staticmethod
    def _draw_petiole(
        strip: _Strip, x: float, y: float, length_px: float, angle_deg: float, flip: bool, ppm: float, light: float
    ) -> None:
        """The leaf stalk: a thin opaque line from the leaf's base away from the blade (drawn before the leaf)."""
        t = math.radians(angle_deg)
        ux, uy = -math.cos(t), math.sin(t)
        if flip:
            uy = -uy
        half = length_px / 2
        p0 = (int(round(x + 0.85 * half * ux)), int(round(y + 0.85 * half * uy)))
        reach = half * 0.85 + 0.04 * ppm
        p1 = (int(round(x + reach * ux)), int(round(y + reach * uy + 0.01 * ppm)))
        thick = max(1, int(round(0.0025 * ppm)))
        cv2.line(strip.color, p0, p1, tuple(float(v) * light for v in (48, 88, 72)), thick, cv2.LINE_8)
        cv2.line(strip.alpha, p0, p1, 1.0, thick, cv2.LINE_8)

    def _draw_stems(self, strip: _Strip, layer: str, g1: int) -> None:
        """Main stems and trellis twine at each plant, side branches towards the leaves."""
        ppm = self.ppm[layer]
        Ws = strip.alpha.shape[1]
        k0 = int(math.floor(strip.g0 / ppm / PLANT_SPACING_M)) - 1
        k1 = int(math.ceil(g1 / ppm / PLANT_SPACING_M)) + 1
        mask = np.zeros((self.Hs, Ws), np.uint8)
        twine = np.zeros((self.Hs, Ws), np.uint8)
        ys = np.linspace(-0.6, 0.6, 25)
        for k in range(k0, k1):
            rng = rng_for(self.spec.seed, "stem", self.row, k)
            for s in range(int(rng.integers(1, 3))):
                x_m = (k + 0.5) * PLANT_SPACING_M + rng.normal(0, 0.03)
                draw_stem(mask, twine, rng, ys, x_m, -strip.g0, self.scy, ppm)
        for m, col in ((twine, (160, 180, 185)), (mask, (50, 72, 70))):
            a = m.astype(np.float32) / 255.0 * 0.95
            c = np.empty((self.Hs, Ws, 3), np.float32)
            c[:] = np.array(col, np.float32) * LAYER_LIGHT[layer]
            _paste(strip, c, a, 0, 0)

    def _build_strip(self, layer: str, i0: int, i1: int) -> _Strip:
        off = self.offsets[layer][i0:i1]
        # Pad beyond the frames' reach so defocus and motion blur see the same neighbourhood in every chunk.
        pad = int(math.ceil(4 * LAYER_DEFOCUS[layer] * self.W)) + self.blur_px[layer] + 4
        g0, g1 = int(off.min()) - pad, int(off.max()) + self.W + pad
        Ws = g1 - g0
        if layer == "background":
            tile = _background_tile(self.spec.seed, self.row, self.W, self.Hs, self.spec.randomise)
            cols = np.arange(g0, g1) % tile.shape[1]
            color = tile[:, cols].astype(np.float32)
            return self._motion_blur(_Strip(g0, color, np.ones((self.Hs, Ws), np.float32)), layer)
        strip = _Strip(g0, np.zeros((self.Hs, Ws, 3), np.float32), np.zeros((self.Hs, Ws), np.float32))
        if layer in FRUIT_LAYERS:
            strip.ids = np.zeros((self.Hs, Ws), np.int32)
            if layer == "fruit_back":
                self._draw_stems(strip, layer, g1)
            self._draw_leaves(strip, layer, g1, front_of_fruit=False)
            for fi, (fl, gx, gy, s) in enumerate(self._fruit_place):
                if fl != layer:
                    continue
                # Fruit deep in the canopy, or shaded by a leaf above, get less light; varies night to night.
                shade = rng_for(self.spec.seed, "fruit-shade", self.fruit[fi].fruit_id, self.date).uniform(0.62, 1.1)
                c = s.color * np.float32(LAYER_LIGHT[layer] * shade)
                placed = _paste(strip, c, s.alpha, gx - g0, gy)
                if placed is not None:
                    dst, src = placed
                    strip.ids[dst][s.mask[src]] = fi + 1
            self._draw_leaves(strip, layer, g1, front_of_fruit=True)
        else:
            self._draw_leaves(strip, layer, g1, front_of_fruit=None)
        self._dapple(strip, layer)
        sigma = LAYER_DEFOCUS[layer] * self.W
        if sigma >= 0.4:
            strip.color = cv2.GaussianBlur(strip.color, (0, 0), sigma)
            strip.alpha = cv2.GaussianBlur(strip.alpha, (0, 0), sigma)
        return self._motion_blur(strip, layer)

    def _dapple(self, strip: _Strip, layer: str) -> None:
        """Multiply the strip by the row's light pattern, interpolated at its global columns."""
        tile = _light_tile(self.spec.seed, self.row, layer, self.date, self.W, self.Hs)
        p8 = tile.shape[1]
        u = np.arange(strip.g0, strip.g0 + strip.alpha.shape[1], dtype=np.float64) / 8.0
        c0 = np.floor(u).astype(np.int64)
        w = (u - c0).astype(np.float32)
        gain = tile[:, c0 % p8] * (1.0 - w) + tile[:, (c0 + 1) % p8] * w
        strip.color *= gain[..., None]

    def _motion_blur(self, strip: _Strip, layer: str) -> _Strip:
        k = self.blur_px[layer]
        if k > 1:
            strip.color = cv2.blur(strip.color, (k, 1))
            strip.alpha = cv2.blur(strip.alpha, (k, 1))
        return strip

    # ---- frames ---------------------------------------------------------------------------------
    def _frame_truth(self, i: int, strips: dict[str, _Strip]) -> FrameTruth:
        names = [n for n, _ in LAYERS]
        ids, boxes, quals, vfs, juvs, vis = [], [], [], [], [], []
        for fi, (layer, gx, gy, s) in enumerate(self._fruit_place):
            ox = int(self.offsets[layer][i])
            r0 = self.margin + int(self.dy[i])
            h, w = s.mask.shape
            fx0, fy0 = gx - ox, gy - r0
            a0, a1 = max(fx0, 0), min(fx0 + w, self.W)
            b0, b1 = max(fy0, 0), min(fy0 + h, self.H)
            if a1 <= a0 or b1 <= b0:
                continue
            st = strips[layer]
            c0 = a0 + ox - st.g0
            win = st.ids[b0 + r0 : b1 + r0, c0 : c0 + (a1 - a0)] == fi + 1
            if not win.any():
                continue
            trans = np.ones(win.shape, np.float32)
            for nearer in names[names.index(layer) + 1 :]:
                sn = strips[nearer]
                cn = a0 + int(self.offsets[nearer][i]) - sn.g0
                trans *= 1.0 - sn.alpha[b0 + r0 : b1 + r0, cn : cn + (a1 - a0)]
            visible = win & (trans > VISIBLE_TRANSMISSION)
            npx = int(visible.sum())
            if npx == 0:
                continue
            rows = np.flatnonzero(visible.any(axis=1))
            cols = np.flatnonzero(visible.any(axis=0))
            fruit = self.fruit[fi]
            ids.append(fruit.fruit_id)
            boxes.append((a0 + cols[0], b0 + rows[0], a0 + cols[-1] + 1, b0 + rows[-1] + 1))
            quals.append(fruit.quality)
            vfs.append(npx / fruit.area_px)
            juvs.append(fruit.juvenile)
            vis.append(npx)
        return FrameTruth(
            index=i,
            fruit_id=np.asarray(ids, np.int64),
            xyxy=np.asarray(boxes, np.float32).reshape(-1, 4),
            quality=np.asarray(quals, np.int8),
            visible_fraction=np.minimum(np.asarray(vfs, np.float32), 1.0),
            juvenile=np.asarray(juvs, bool),
            visible_px=np.asarray(vis, np.int64),
        )

    def _compose(self, i: int, strips: dict[str, _Strip]) -> tuple[np.ndarray, np.ndarray | None]:
        """Composite frame ``i`` in 8-bit fixed point with OpenCV's vectorised ops (4x less memory traffic)."""
        W = self.W
        out = None
        depth = None
        want_depth = self.spec.write_depth
        rows = slice(self.margin + int(self.dy[i]), self.margin + int(self.dy[i]) + self.H)
        for name, z in LAYERS:
            st = strips[name]
            c0 = int(self.offsets[name][i]) - st.g0
            col = st.color8[rows, c0 : c0 + W]
            if out is None:
                out = col.copy()
                if want_depth:
                    depth = np.full((self.H, W), int(z * 1000), np.uint16)
                continue
            # out = out * (1 - a) + premultiplied colour, on row-strided views of the strips.
            cv2.multiply(out, st.trans8[rows, c0 : c0 + W], dst=out, scale=1.0 / 255.0)
            cv2.add(out, col, dst=out)
            if want_depth:
                depth[st.alpha[rows, c0 : c0 + W] >= 0.5] = int(z * 1000)
        return self._finish(i, out), depth

    def _finish(self, i: int, out: np.ndarray) -> np.ndarray:
        """The camera's processing of frame ``i``'s composited light ``out`` (uint8 BGR, changed in place):
        auto-exposure, gain and vignette, halation, sharpening, sensor noise."""
        W = self.W
        # Auto-exposure: the camera slowly and partly corrects the brightness (bright sky gaps darken the frame).
        mean = float(out[::8, ::8].mean()) + 1.0
        want = float(np.clip(self.ae_target / mean, 0.6, 1.8))
        self._ae = want if self._ae is None else 0.85 * self._ae + 0.15 * want
        gain = self.exposure * float(self.frame_gain[i]) * self._ae**0.6
        cv2.multiply(out, self._gain_map8, dst=out, scale=gain / 128.0)
        # Halation: light from the clipped roof gaps bleeds over the leaf edges around them.
        if W >= 64:
            small = cv2.resize(out, (W // 8, self.H // 8), interpolation=cv2.INTER_AREA)
            glow = cv2.GaussianBlur(cv2.subtract(small, (200, 200, 200, 0)), (0, 0), 1.5)
            glow = cv2.resize(glow, (W, self.H), interpolation=cv2.INTER_LINEAR)
            cv2.add(out, glow, dst=out)
        # The camera's ISP sharpens (unsharp mask) before its sensor noise is added.
        if self.sharpen > 0:
            out = cv2.addWeighted(out, 1.0 + self.sharpen, cv2.GaussianBlur(out, (0, 0), 1.0), -self.sharpen, 0)
        ny, nx, nb = (int(v) for v in self._noise_offsets[i])
        cv2.add(out, self._noise_pos[nb % 2, ny : ny + self.H, nx : nx + W], dst=out)
        cv2.subtract(out, self._noise_neg[nb % 2, ny : ny + self.H, nx : nx + W], dst=out)
        if self.look is not None:
            out = apply_camera_look(out, self.look, rng_for(self.spec.seed, "randomise-noise", self.row, self.date,
                                                            self.sub_region_index, i))
        return out

    def frames(self) -> Iterator[tuple[np.ndarray, np.ndarray | None, FrameTruth]]:
        """Yield ``(image BGR uint8 (H, W, 3), depth uint16 mm (H, W) or None, truth)`` per frame, in order.

        The image is not yet compressed (see :func:`pepperq.simulate.iter_frames` for the JPEG round trip).
        """
        names = [n for n, _ in LAYERS]
        self._ae = None
        for i0 in range(0, self.n_frames, self.chunk_frames):
            i1 = min(i0 + self.chunk_frames, self.n_frames)
            strips = {n: self._build_strip(n, i0, i1) for n in names}
            for n in names:
                st = strips[n]
                st.color8 = np.clip(st.color + 0.5, 0, 255).astype(np.uint8)
                st.trans8 = np.repeat(np.clip((1.0 - st.alpha) * 255 + 0.5, 0, 255).astype(np.uint8)[..., None], 3, 2)
                st.color = None  # type: ignore[assignment]  # only the 8-bit copy is needed from here
            for i in range(i0, i1):
                truth = self._frame_truth(i, strips)
                img, depth = self._compose(i, strips)
                yield img, depth, truth
            del strips

    # ---- counting -------------------------------------------------------------------------------
    def owns(self, x_m: float) -> bool:
        """True when the fruit centre crosses the image's vertical centre line during this capture."""
        return self.row_offset_m <= x_m < self.row_offset_m + self.length_m

    def quality_name(self, q: int) -> str:
        return QUALITY_NAMES[q]
