"""Renderer 2: every leaf, stem and fruit at its own depth, a pinhole camera that speeds up, stops and shakes.

Renderer 1 (:mod:`pepperq.simulate.render`) slides five flat layers at one steady speed. Here each object
(leaf, stem, fruit) has its own distance ``Z`` (m) from the camera, drawn once per row (it is the same plant
on every night): leaves of the wall 0.56-0.80 m, the fruit and leaves around them 0.34-0.56 m, the near
leaves 0.30-0.36 m (:data:`DEPTH_RANGES`, scaled about their middle by ``MotionSpec.depth_spread``). The
next row, the roof and its posts stay a far backdrop at 1.9 m. An object's sprite is drawn once at its own
scale ``f / Z`` and pasted each frame, back to front, where the camera of
:mod:`pepperq.simulate.camera` sees it::

    u = cx + f * (X - x_cam) / Z + f * yaw        v = cy + f * (Y - y_cam) / Z + f * pitch

then the frame turns by ``roll`` about the principal point. Between two frames an object therefore moves
by ``f * dx / Z`` px: near leaves fastest, fruit at their own speeds, the backdrop slowest. Motion blur
follows each object's own image speed at that frame (the speed varies), defocus its distance
(:data:`DEFOCUS_Z_M`), and the camera's processing (exposure, white balance, vignetting, halation, sharpening,
noise) is renderer 1's own, so the two look alike.

Ground truth is computed from the same pixels, with renderer 1's rule: a fruit pixel is visible when the
fruit is the nearest fruit there and everything painted in front of it lets through more than half the
light; boxes are the visible pixels' extent after the roll, before blur and noise.

The depth frame is the depth (mm) of the object that covers each pixel (alpha >= 0.5), 1900 mm for the
backdrop. The odometry (:meth:`DepthScene.odometry`) is the camera's true position and exposure time, so an
``f * dx / Z`` prediction from it is exact up to the shake the odometry does not see (pitch, yaw, roll, bob).
"""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass
from typing import Iterator

import cv2
import numpy as np
from scipy import ndimage

from pepperq.capture.odometry import Odometry
from pepperq.simulate.camera import CameraTrajectory, PinholeCamera, camera_trajectory
from pepperq.simulate.farm import (
    FRUIT_LAYERS,
    LAYERS,
    LEAF_KEEP,
    PLANT_SPACING_M,
    date_jitter,
    fruit_population,
    fruit_state,
    leaf_population,
)
from pepperq.simulate.render import (
    LAYER_LIGHT,
    VISIBLE_TRANSMISSION,
    FrameTruth,
    SceneFruit,
    SubRegionScene,
    _background_tile,
    _fruit_sprite,
    draw_stem,
    _light_tile,
)
from pepperq.simulate.randomise import vary_leaf
from pepperq.simulate.spec import FarmSpec, rng_for
from pepperq.simulate.sprites import leaf_bank, transform_sprite

__all__ = ["DEPTH_RANGES", "DepthScene"]

#: (near, far) distance (m) of each plant layer's objects at ``depth_spread = 1``.
DEPTH_RANGES = {"wall": (0.56, 0.80), "fruit_back": (0.44, 0.56), "fruit_front": (0.34, 0.46), "front": (0.30, 0.36)}
BACKGROUND_Z_M = dict(LAYERS)["background"]
#: Defocus (Gaussian sigma as a share of the image width) against distance: renderer 1's per-layer values
#: (:data:`~pepperq.simulate.render.LAYER_DEFOCUS`) at their layers' depths, linear between: the camera focuses
#: on the fruit (0.38-0.48 m), the near leaves blur most.
DEFOCUS_Z_M = (0.28, 0.38, 0.48, 0.62, 1.9)
DEFOCUS_FRAC = (0.0035, 0.0, 0.0, 0.0012, 0.004)


@dataclass
class _Item:
    """One object: its place, depth and sprite (premultiplied colour, alpha), drawn when first in view."""

    kind: str  # "leaf", "stem" or "fruit"
    layer: str
    index: int  # into its population (leaf / plant / scene fruit)
    x_m: float
    y_m: float
    z_m: float
    radius_px: float  # half the sprite's width, for the visibility test
    fruit_index: int = -1  # scene fruit index for fruit
    sprite: tuple | None = None  # (premultiplied colour, alpha, mask or None, anchor (x, y))
    blurred: tuple | None = None  # (kernel, sprite) for the last motion-blur kernel


def _depths(spec: FarmSpec, row: str, purpose: str, layer: str, n: int, spread: float) -> np.ndarray:
    """(n,) per-object distance (m) in ``layer``'s range, drawn per row (not per night): the same plant every
    night. ``purpose`` names the population (leaves of a layer, fruit of a layer, stems)."""
    lo, hi = DEPTH_RANGES[layer]
    u = rng_for(spec.seed, "object-depth", row, purpose).random(n)
    return (lo + hi) / 2 + spread * (u - 0.5) * (hi - lo)


class DepthScene(SubRegionScene):
    """One sub-region capture rendered with per-object depth and the camera's own motion (renderer 2).

    Same interface as :class:`~pepperq.simulate.render.SubRegionScene`: ``frames()`` yields
    ``(image, depth mm or None, FrameTruth)``; plus :attr:`trajectory`, :meth:`odometry` and :attr:`camera`.

    Raises:
        ValueError: the spec has no ``motion``, or the row, date or sub-region is not part of the farm.
    """

    def __init__(self, spec: FarmSpec, row: str, date: dt.date, sub_region_index: int) -> None:
        if spec.motion is None:
            raise ValueError("DepthScene needs a FarmSpec with motion set (renderer 2); motion=None is renderer 1")
        if row not in spec.rows:
            raise ValueError(f"row {row!r} is not in the farm's rows {list(spec.rows)}")
        if not 0 <= sub_region_index < spec.sub_regions_per_row:
            raise ValueError(f"sub_region_index must be in 0..{spec.sub_regions_per_row - 1}, got {sub_region_index}")
        self.spec, self.row, self.date = spec, row, date
        self.motion = spec.motion
        self.day = spec.day_index(date)
        self.sub_region_index = sub_region_index
        self.sub_region = spec.sub_regions[sub_region_index]
        self.foliage = spec.foliage_on(self.day)
        self.W, self.H = spec.frame_size
        self.zoom = spec.zoom_of(row, date, sub_region_index)
        self.camera = PinholeCamera(self.W, self.H, self.zoom)
        self.f = self.camera.f
        self.cx, self.cy = self.camera.cx, self.camera.cy
        self.n_frames = spec.frames_per_sub_region
        self.row_offset_m = sub_region_index * spec.sub_region_length_m
        self.length_m = spec.sub_region_length_m
        traj = camera_trajectory(self.motion, rng_for(spec.seed, "trajectory", row, date, sub_region_index),
                                 self.n_frames, spec.frame_rate_hz, self.length_m)
        self.trajectory: CameraTrajectory = traj
        # right_to_left: the camera moves towards +x, so the plants move left in the image.
        forward = spec.direction == "right_to_left"
        self.x_cam_m = self.row_offset_m + (traj.x_m if forward else self.length_m - traj.x_m)
        # The canvas is larger than the frame by a pad each side, so the roll never shows an empty corner.
        corner = math.hypot(self.W, self.H) / 2
        self.pad = int(math.ceil(corner * float(np.abs(traj.roll_rad).max(initial=0.0)))) + 2
        self.Wc, self.Hc = self.W + 2 * self.pad, self.H + 2 * self.pad
        # The backdrop and light tiles have one height per frame size (cached across captures); taller canvases
        # repeat their edge rows.
        self._bg_height = self.H + 2 * (int(math.ceil(0.05 * self.H)) + 2)
        self._rng = rng_for(spec.seed, "scene", row, date, sub_region_index)
        sway_rng = rng_for(spec.seed, "sway", row, date, sub_region_index)
        t = traj.timestamp_s * spec.frame_rate_hz
        self.sway_px = 0.004 * self.W * np.sin(2 * np.pi * t / sway_rng.uniform(12, 30) + sway_rng.uniform(0, 6.3))
        # Renderer 1's exposure, white balance, gain drift, vignette and noise (its bob and blur are unused here:
        # the trajectory shakes the camera and each object blurs by its own speed).
        self.margin, self.ppm = 0, {name: self.f / z for name, z in LAYERS}
        self._setup_camera_effects()
        if self.motion.exposure_ms is not None:
            self.exposure_frac = min(1.0, self.motion.exposure_ms / 1000.0 * spec.frame_rate_hz)
        self._setup_items()

    # ---- set-up ---------------------------------------------------------------------------------
    def _in_view(self, x_m: np.ndarray, z_m: np.ndarray, radius_px: np.ndarray) -> np.ndarray:
        """Objects that come into the canvas in at least one frame of the capture."""
        lo, hi = float(self.x_cam_m.min()), float(self.x_cam_m.max())
        yaw = float(np.abs(self.trajectory.yaw_rad).max(initial=0.0)) * self.f + 0.004 * self.W
        reach = (self.Wc / 2 + radius_px + yaw) * z_m / self.f
        return (x_m + reach >= lo) & (x_m - reach <= hi)

    def _setup_items(self) -> None:
        spec, spread = self.spec, self.motion.depth_spread
        items: list[_Item] = []
        self._leaf_angle: dict[str, np.ndarray] = {}
        # Fruit: renderer 1's population and states, each at its own depth.
        pop = fruit_population(spec, self.row)
        st = fruit_state(pop, self.day)
        z_fruit = np.empty(len(pop.x_m))
        for li, layer in enumerate(FRUIT_LAYERS):
            sel = pop.layer == li
            z_fruit[sel] = _depths(spec, self.row, f"fruit-{layer}", layer, int(sel.sum()), spread)
        radius = st.height_m * self.f / np.maximum(z_fruit, 1e-3)
        keep = st.present & self._in_view(pop.x_m, np.maximum(z_fruit, 1e-3), radius)
        self.fruit: list[SceneFruit] = []
        for k in np.flatnonzero(keep):
            layer = FRUIT_LAYERS[int(pop.layer[k])]
            z = float(z_fruit[k])
            ppm = self.f / z
            s = _fruit_sprite(spec.seed, int(pop.fruit_id[k]), float(st.width_m[k] * ppm), float(st.height_m[k] * ppm),
                              float(st.redness[k]), bool(st.juvenile[k]), int(pop.lobes[k]), float(pop.tilt_deg[k]),
                              spec.crop, spec.variety, spec.randomise)
            fi = len(self.fruit)
            self.fruit.append(SceneFruit(fruit_id=int(pop.fruit_id[k]), x_m=float(pop.x_m[k]),
                                         quality=int(st.quality[k]), juvenile=bool(st.juvenile[k]), layer=layer,
                                         area_px=int(s.mask.sum())))
            shade = rng_for(spec.seed, "fruit-shade", int(pop.fruit_id[k]), self.date).uniform(0.62, 1.1)
            color = s.color * np.float32(LAYER_LIGHT[layer] * shade)
            item = _Item("fruit", layer, int(k), float(pop.x_m[k]), float(pop.y_m[k]), z,
                         float(max(s.alpha.shape)), fruit_index=fi)  # the anchor need not be central
            item.sprite = self._finish_sprite(item, color, s.alpha, s.mask, s.anchor)
            items.append(item)
        self.fruit_z_m = np.array([it.z_m for it in items], np.float64)
        # Leaves of the four plant layers, each at its own depth.
        for layer in ("wall", "fruit_back", "fruit_front", "front"):
            lp = leaf_population(spec, self.row, layer)
            keep = lp.removal_rank < LEAF_KEEP[self.foliage][layer]
            dxy, dang = date_jitter(spec, self.row, layer, self.date, len(lp.x_m))
            z = _depths(spec, self.row, f"leaves-{layer}", layer, len(lp.x_m), spread)
            radius = lp.length_m * self.f / z * 0.75
            x = lp.x_m + dxy[:, 0]
            for j in np.flatnonzero(keep & self._in_view(x, z, radius)):
                items.append(_Item("leaf", layer, int(j), float(x[j]), float(lp.y_m[j] + dxy[j, 1]), float(z[j]),
                                   float(radius[j])))
            self._leaf_angle[layer] = lp.angle_deg + dang
        # Stems at each plant, among the back fruit.
        k0 = int(math.floor((self.x_cam_m.min() - 1.0) / PLANT_SPACING_M)) - 1
        k1 = int(math.ceil((self.x_cam_m.max() + 1.0) / PLANT_SPACING_M)) + 1
        # Depths by plant number, so a plant's stem keeps its depth whichever sub-region films it.
        lo, hi = DEPTH_RANGES["fruit_back"]
        for k in range(k0, k1):
            u = rng_for(spec.seed, "object-depth", self.row, "stem", k).random()
            z = (lo + hi) / 2 + 0.5 * spread * (u - 0.5) * (hi - lo)
            x = (k + 0.5) * PLANT_SPACING_M
            r = 0.3 * self.f / z
            if self._in_view(np.array([x]), np.array([z]), np.array([r]))[0]:
                items.append(_Item("stem", "fruit_back", k, x, 0.0, z, r))
        # Painter's order: far to near (ties: fruit after the leaves at the same depth).
        items.sort(key=lambda it: (-it.z_m, it.kind == "fruit"))
        self.items = items
        self._x = np.array([it.x_m for it in items])
        self._y = np.array([it.y_m for it in items])
        self._z = np.array([it.z_m for it in items])
        self._r = np.array([it.radius_px for it in items])
        self._front = np.array([it.layer == "front" for it in items])

    def _finish_sprite(self, item: _Item, color: np.ndarray, alpha: np.ndarray, mask, anchor) -> tuple:
        """Light (dappled, anchored to the plants), defocus and premultiply a sprite."""
        h, w = alpha.shape
        ppm = self.f / item.z_m
        tile = _light_tile(self.spec.seed, self.row, item.layer, self.date, self.W, self._bg_height)
        gx0 = item.x_m * ppm - anchor[0]
        gy0 = self._bg_height / 2 + item.y_m * ppm - anchor[1]
        cols = np.floor((gx0 + np.arange(w)) / 8.0).astype(np.int64) % tile.shape[1]
        rows = np.clip(np.round(gy0 + np.arange(h)).astype(np.int64), 0, tile.shape[0] - 1)
        color = color * tile[rows][:, cols][..., None]
        sigma = float(np.interp(item.z_m, DEFOCUS_Z_M, DEFOCUS_FRAC)) * self.W
        if sigma >= 0.4:
            m = int(math.ceil(2 * sigma))
            color = cv2.copyMakeBorder(color, m, m, m, m, cv2.BORDER_CONSTANT, value=0)
            alpha = cv2.copyMakeBorder(alpha, m, m, m, m, cv2.BORDER_CONSTANT, value=0)
            mask = None if mask is None else np.pad(mask, m)
            anchor = (anchor[0] + m, anchor[1] + m)
            color = cv2.GaussianBlur(color * alpha[..., None], (0, 0), sigma)
            alpha = cv2.GaussianBlur(alpha, (0, 0), sigma)
        else:
            color = color * alpha[..., None]
        # Crop to the drawn pixels: a rotated leaf fills half its square, a stem a tenth of its canvas.
        rows_any, cols_any = np.flatnonzero((alpha > 1e-3).any(axis=1)), np.flatnonzero((alpha > 1e-3).any(axis=0))
        if rows_any.size == 0:
            rows_any = cols_any = np.array([0])
        r0, r1, c0, c1 = rows_any[0], rows_any[-1] + 1, cols_any[0], cols_any[-1] + 1
        crop = (slice(r0, r1), slice(c0, c1))
        return (np.ascontiguousarray(color[crop], np.float32), np.ascontiguousarray(alpha[crop], np.float32),
                None if mask is None else np.ascontiguousarray(mask[crop]), (anchor[0] - c0, anchor[1] - r0))

    def _make_sprite(self, item: _Item) -> tuple:
        ppm = self.f / item.z_m
        light = LAYER_LIGHT[item.layer]
        if item.kind == "leaf":
            lp = leaf_population(self.spec, self.row, item.layer)
            j = item.index
            leaf = leaf_bank(self.spec.seed)[int(lp.sprite[j])]
            angle, flip = float(self._leaf_angle[item.layer][j]), bool(lp.flip[j])
            length_px = float(lp.length_m[j] * ppm)
            c, a = transform_sprite(leaf.color, leaf.alpha, length_px, angle, flip)
            c = c * (lp.tint[j] * light).astype(np.float32)
            if self.spec.randomise:  # renderer 1's holes, yellowing and backlight, drawn from the same generator
                c, a = vary_leaf(c, a, rng_for(self.spec.seed, "randomise-leaf", self.row, item.layer, int(j)))
            d = a.shape[0]
            if not lp.in_front_of_fruit[j] and item.layer != "front" and length_px >= 12:
                c, a, d = self._with_petiole(c, a, length_px, angle, flip, ppm, light)
            return self._finish_sprite(item, c, a, None, (d // 2, d // 2))
        return self._stem_sprite(item, ppm, light)

    @staticmethod
    def _with_petiole(c, a, length_px, angle_deg, flip, ppm, light):
        """The leaf stalk behind the blade, as renderer 1 draws it: the sprite grows to hold it."""
        t = math.radians(angle_deg)
        ux, uy = -math.cos(t), math.sin(t)
        if flip:
            uy = -uy
        half = length_px / 2
        reach = half * 0.85 + 0.04 * ppm
        thick = max(1, int(round(0.0025 * ppm)))
        d0 = a.shape[0]
        d = max(d0, 2 * int(math.ceil(reach + 0.01 * ppm + thick)) + 4)
        d += (d - d0) % 2
        m = (d - d0) // 2
        cc = np.zeros((d, d, 3), np.float32)
        aa = np.zeros((d, d), np.float32)
        x = y = d / 2
        p0 = (int(round(x + 0.85 * half * ux)), int(round(y + 0.85 * half * uy)))
        p1 = (int(round(x + reach * ux)), int(round(y + reach * uy + 0.01 * ppm)))
        cv2.line(cc, p0, p1, tuple(float(v) * light for v in (48, 88, 72)), thick, cv2.LINE_8)
        cv2.line(aa, p0, p1, 1.0, thick, cv2.LINE_8)
        la = a[..., None]
        cc[m : m + d0, m : m + d0] = cc[m : m + d0, m : m + d0] * (1 - la) + c * la
        aa[m : m + d0, m : m + d0] = aa[m : m + d0, m : m + d0] * (1 - a) + a
        return cc, aa, d

    def _stem_sprite(self, item: _Item, ppm: float, light: float) -> tuple:
        """A plant's main stems, trellis twine and side branches (renderer 1's drawing, at the stem's depth)."""
        half_h = int(math.ceil(self.Hc / 2 + 0.02 * ppm)) + 8
        half_w = int(math.ceil(0.3 * ppm))
        hs, ws = 2 * half_h, 2 * half_w
        mask = np.zeros((hs, ws), np.uint8)
        twine = np.zeros((hs, ws), np.uint8)
        ys = np.linspace(-0.6, 0.6, 25)
        rng = rng_for(self.spec.seed, "stem", self.row, item.index)
        for _s in range(int(rng.integers(1, 3))):
            x_m = rng.normal(0, 0.03)
            draw_stem(mask, twine, rng, ys, x_m, half_w, half_h, ppm)
        color = np.zeros((hs, ws, 3), np.float32)
        alpha = np.zeros((hs, ws), np.float32)
        for m, col in ((twine, (160, 180, 185)), (mask, (50, 72, 70))):
            a = m.astype(np.float32) / 255.0 * 0.95
            color = color * (1 - a[..., None]) + np.array(col, np.float32) * light * a[..., None]
            alpha = alpha * (1 - a) + a
        return self._finish_sprite(item, color, alpha, None, (half_w, half_h))

    # ---- frames ---------------------------------------------------------------------------------
    def _blurred(self, item: _Item, k: int) -> tuple:
        """The item's sprite smeared horizontally over ``k`` px (its image motion during the exposure)."""
        if item.sprite is None:
            item.sprite = self._make_sprite(item)
        if k <= 1:
            return item.sprite
        if item.blurred is not None and item.blurred[0] == k:
            return item.blurred[1]
        c, a, mask, anchor = item.sprite
        m = k // 2 + 1
        c = cv2.blur(cv2.copyMakeBorder(c, 0, 0, m, m, cv2.BORDER_CONSTANT, value=0), (k, 1))
        a = cv2.blur(cv2.copyMakeBorder(a, 0, 0, m, m, cv2.BORDER_CONSTANT, value=0), (k, 1))
        mask = None if mask is None else np.pad(mask, ((0, 0), (m, m)))
        out = (c, a, mask, (anchor[0] + m, anchor[1]))
        item.blurred = (k, out)
        return out

    def _positions(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(u, v) canvas px of every item's anchor in frame ``i``."""
        tr = self.trajectory
        u = self.Wc / 2 + self.f * (self._x - self.x_cam_m[i]) / self._z + self.f * tr.yaw_rad[i]
        u = u + np.where(self._front, self.sway_px[i], 0.0)
        v = self.Hc / 2 + self.f * (self._y - tr.y_m[i]) / self._z + self.f * tr.pitch_rad[i]
        return u, v

    def _render(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Composite frame ``i`` on the canvas: (light float32 (Hc, Wc, 3), visible fruit ids, depth mm)."""
        tr = self.trajectory
        Wc, Hc = self.Wc, self.Hc
        bg = _background_tile(self.spec.seed, self.row, self.W, self._bg_height, self.spec.randomise)
        u_bg = self.x_cam_m[i] * self.f / BACKGROUND_Z_M - Wc / 2 - self.f * tr.yaw_rad[i]
        dy_bg = int(round(-self.f * tr.y_m[i] / BACKGROUND_Z_M + self.f * tr.pitch_rad[i]))
        cols = (int(round(u_bg)) + np.arange(Wc)) % bg.shape[1]
        rows = np.clip(np.arange(Hc) + (bg.shape[0] - Hc) // 2 - dy_bg, 0, bg.shape[0] - 1)
        out = bg[rows][:, cols].astype(np.float32)
        ids = np.zeros((Hc, Wc), np.int32)
        trans = np.ones((Hc, Wc), np.float32)
        depth = np.full((Hc, Wc), int(BACKGROUND_Z_M * 1000), np.uint16) if self.spec.write_depth else None
        u, v = self._positions(i)
        speed_px = tr.speed_m_s[i] / self.spec.frame_rate_hz * self.f / self._z * self.exposure_frac
        seen = (u + self._r >= 0) & (u - self._r <= Wc)
        fruit_below = False  # transmission matters only in front of a fruit: skip it until the first one
        for n in np.flatnonzero(seen):
            item = self.items[n]
            c, a, mask, (ax, ay) = self._blurred(item, int(max(1, round(speed_px[n]))))
            h, w = a.shape
            x0, y0 = int(round(u[n])) - ax, int(round(v[n])) - ay
            sx0, sy0, sx1, sy1 = max(x0, 0), max(y0, 0), min(x0 + w, Wc), min(y0 + h, Hc)
            if sx1 <= sx0 or sy1 <= sy0:
                continue
            dst = (slice(sy0, sy1), slice(sx0, sx1))
            src = (slice(sy0 - y0, sy1 - y0), slice(sx0 - x0, sx1 - x0))
            clear = 1.0 - a[src]
            o = out[dst]
            o *= clear[..., None]
            o += c[src]
            if mask is not None:
                m = mask[src]
                ids[dst][m] = item.fruit_index + 1
                clear = np.where(m, np.float32(0.0), clear)
                t = trans[dst]
                t *= clear
                t[m] = 1.0
                fruit_below = True
            elif fruit_below:
                t = trans[dst]
                t *= clear
            if depth is not None:
                np.copyto(depth[dst], np.uint16(round(item.z_m * 1000)), where=clear <= 0.5)
        ids[trans <= VISIBLE_TRANSMISSION] = 0
        self._evict(seen)
        return out, ids, depth

    def _evict(self, seen: np.ndarray) -> None:
        """Free the sprites of objects out of this frame's view (the camera rarely comes back for them)."""
        for n in np.flatnonzero(~seen):
            item = self.items[n]
            if item.kind != "fruit" and item.sprite is not None:
                item.sprite = item.blurred = None

    def _roll(self, i: int, image: np.ndarray, ids: np.ndarray, depth: np.ndarray | None):
        """Turn the canvas by the frame's roll about the principal point and crop the frame."""
        p, W, H = self.pad, self.W, self.H
        roll = float(self.trajectory.roll_rad[i])
        if roll == 0.0:
            crop = (slice(p, p + H), slice(p, p + W))
            return image[crop], ids[crop], None if depth is None else depth[crop]
        m = cv2.getRotationMatrix2D((self.cx + p, self.cy + p), math.degrees(roll), 1.0)
        m[:, 2] -= p
        image = cv2.warpAffine(image, m, (W, H), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
        ids = cv2.warpAffine(ids.astype(np.float32), m, (W, H), flags=cv2.INTER_NEAREST).astype(np.int32)
        if depth is not None:
            depth = cv2.warpAffine(depth, m, (W, H), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
        return image, ids, depth

    def _truth(self, i: int, ids: np.ndarray) -> FrameTruth:
        n_fruit = len(self.fruit)
        counts = np.bincount(ids.ravel(), minlength=n_fruit + 1)
        boxes, keep = [], []
        for fi, sl in enumerate(ndimage.find_objects(ids, max_label=n_fruit)):
            if sl is None or counts[fi + 1] == 0:
                continue
            keep.append(fi)
            boxes.append((sl[1].start, sl[0].start, sl[1].stop, sl[0].stop))
        fr = [self.fruit[k] for k in keep]
        return FrameTruth(
            index=i,
            fruit_id=np.asarray([f.fruit_id for f in fr], np.int64),
            xyxy=np.asarray(boxes, np.float32).reshape(-1, 4),
            quality=np.asarray([f.quality for f in fr], np.int8),
            visible_fraction=np.minimum(np.asarray([counts[k + 1] / self.fruit[k].area_px for k in keep], np.float32),
                                        1.0),
            juvenile=np.asarray([f.juvenile for f in fr], bool),
            visible_px=np.asarray([counts[k + 1] for k in keep], np.int64),
        )

    def frames(self) -> Iterator[tuple[np.ndarray, np.ndarray | None, FrameTruth]]:
        """Yield ``(image BGR uint8 (H, W, 3), depth uint16 mm (H, W) or None, truth)`` per frame, in order."""
        self._ae = None
        for it in self.items:
            if it.kind != "fruit":
                it.sprite = it.blurred = None
        for i in range(self.n_frames):
            light, ids, depth = self._render(i)
            light8 = np.clip(light + 0.5, 0, 255).astype(np.uint8)
            img, ids, depth = self._roll(i, light8, ids, depth)
            truth = self._truth(i, ids)
            yield self._finish(i, np.ascontiguousarray(img)), depth, truth

    # ---- the capture's metadata -------------------------------------------------------------------
    def odometry(self) -> Odometry:
        """The camera's true exposure times and positions along the row (the capture's ``odometry.csv``)."""
        return Odometry(self.trajectory.timestamp_s.copy(), self.x_cam_m.copy())

    def intrinsics(self):
        return self.camera.intrinsics()
