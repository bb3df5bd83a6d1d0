"""Procedural sprites: pepper leaves and blocky *Red Jet* fruit, drawn with numpy/OpenCV.

A sprite is ``(color, alpha)``: ``color`` float32 (h, w, 3) BGR in 0..255 (not premultiplied) and
``alpha`` float32 (h, w) in 0..1. Fruit sprites also carry ``mask`` (h, w) bool: the fruit body and
calyx, i.e. the pixels that count as fruit for ground truth (the pedicel does not).

Leaves are drawn once per farm into a bank at a reference size and then scaled, rotated and tinted
per placement; fruit are drawn per fruit and day (their size and colour change as they grow and ripen).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from pepperq.simulate.crops import tilt_layers
from pepperq.simulate.spec import rng_for

__all__ = ["LeafSprite", "FruitSprite", "leaf_bank", "draw_fruit", "transform_sprite"]

LEAF_BANK_SIZE = 36
LEAF_REF_LENGTH_PX = 200


@dataclass(frozen=True)
class LeafSprite:
    color: np.ndarray  # (h, w, 3) float32 BGR 0..255
    alpha: np.ndarray  # (h, w) float32 0..1


@dataclass(frozen=True)
class FruitSprite:
    color: np.ndarray  # (h, w, 3) float32 BGR 0..255
    alpha: np.ndarray  # (h, w) float32 0..1
    mask: np.ndarray  # (h, w) bool: body + calyx
    anchor: tuple[int, int]  # (x, y) px of the body centre inside the sprite


def _smooth_noise(rng: np.random.Generator, h: int, w: int, sigma: float) -> np.ndarray:
    """Zero-mean, unit-std low-frequency noise (h, w) float32."""
    n = rng.standard_normal((h, w)).astype(np.float32)
    n = cv2.GaussianBlur(n, (0, 0), sigma)
    s = float(n.std()) or 1.0
    return (n - n.mean()) / s


def _leaf(rng: np.random.Generator, length: int) -> LeafSprite:
    """One leaf lying along +x (base at the left, tip at the right), BGR around a glossy mid-green."""
    width = int(length * rng.uniform(0.45, 0.68))
    h, w = width + 8, length + 8
    ss = 2  # supersampling for antialiased edges
    t = np.linspace(0.0, 1.0, 120)
    # Ovate-lanceolate outline: widest about a third from the base, pointed tip, slightly wavy edge.
    peak = rng.uniform(0.3, 0.42)
    p = math.log(0.5) / math.log(peak)
    prof = np.sin(np.pi * t**p) ** rng.uniform(0.8, 1.3)
    wav = 1.0 + 0.05 * np.sin(t * rng.uniform(10, 22) + rng.uniform(0, 6.3))
    curl = rng.uniform(-0.12, 0.12) * width * (t - 0.5) ** 2 * 4
    half_l = prof * wav * width / 2 * rng.uniform(0.85, 1.0)
    half_r = prof * wav * width / 2 * rng.uniform(0.85, 1.0)
    xs = 4 + t * (length - 1)
    cy = h / 2 + curl
    top = np.stack([xs, cy - half_l], 1)
    bot = np.stack([xs[::-1], (cy + half_r)[::-1]], 1)
    poly = (np.concatenate([top, bot]) * ss).astype(np.int32)
    mask = np.zeros((h * ss, w * ss), np.uint8)
    cv2.fillPoly(mask, [poly], 255, lineType=cv2.LINE_AA)
    alpha = cv2.resize(mask, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0

    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    ti = np.clip((xx - 4) / max(length - 1, 1), 0, 1)
    mid = h / 2 + np.interp(ti, t, curl)
    half = np.where(yy < mid, np.interp(ti, t, half_l), np.interp(ti, t, half_r)) + 1e-3
    across = np.clip((yy - mid) / half, -1, 1)  # -1..1 from one edge over the midrib to the other

    # Crinkled ("savoyed") surface: a bump map lit from the top-left gives the blistered look.
    bump = _smooth_noise(rng, h, w, rng.uniform(2.0, 3.5)) + 0.3 * _smooth_noise(rng, h, w, 1.0)
    gy, gx = np.gradient(bump)
    relief = 1.0 + rng.uniform(0.22, 0.42) * (-gx - gy)
    # The leaf is folded along the midrib: one half faces the light more.
    fold = 1.0 + rng.uniform(0.08, 0.22) * np.sign(rng.uniform(-1, 1)) * across
    broad = 1.0 + 0.14 * _smooth_noise(rng, h, w, 10.0)
    # Greyish blue-green, as the RealSense renders pepper leaves under a white roof (hue ~40/180, low saturation).
    # Some leaves hang turned over: the underside is paler, matte, with raised veins.
    underside = rng.random() < 0.2
    if underside:
        relief = 1.0 + (relief - 1.0) * 0.6
    base = np.array([98, 118, 111] if underside else [80, 98, 93], np.float32) * np.float32(rng.uniform(0.85, 1.15))
    base = base * rng.uniform(0.95, 1.05, 3).astype(np.float32)
    color = base[None, None, :] * (relief * fold * broad)[..., None]

    # Veins: a lighter midrib and side veins running towards the tip.
    vein = np.zeros((h, w), np.float32)
    mid_pts = np.stack([xs, cy], 1).astype(np.int32)
    cv2.polylines(vein, [mid_pts], False, 1.0, max(1, length // 90), cv2.LINE_AA)
    for k in range(int(rng.integers(5, 9))):
        t0 = 0.1 + 0.8 * (k + rng.uniform(0.2, 0.8)) / 8
        i0 = int(t0 * 119)
        x0, y0 = xs[i0], cy[i0]
        for side in (-1, 1):
            x1 = x0 + 0.22 * length * rng.uniform(0.7, 1.1)
            y1 = y0 + side * (half_l[i0] if side < 0 else half_r[i0]) * 0.85
            cv2.line(vein, (int(x0), int(y0)), (int(x1), int(y1)), 0.6, 1, cv2.LINE_AA)
    vein = cv2.GaussianBlur(vein, (0, 0), 0.7)
    color += vein[..., None] * np.array([30, 45, 30], np.float32) * (1.8 if underside else 1.0)

    # Gloss: specular highlights on the crests of the blisters and a broad sheen band.
    crest = np.clip(-gx - gy - 0.25, 0, None) * 1.2
    sheen_axis = rng.uniform(-0.6, 0.6)
    sheen = np.exp(-((across - sheen_axis) ** 2) / rng.uniform(0.05, 0.3)) * rng.uniform(0.0, 0.7)
    sheen *= np.clip(1 + 0.35 * _smooth_noise(rng, h, w, 6.0), 0, 2)
    spec = np.clip(crest * rng.uniform(0.2, 0.7) + sheen, 0, 1.2) * (0.3 if underside else 1.0)
    color += spec[..., None] * np.array([95, 100, 98], np.float32)

    # Spray residue / white speckles seen on the real leaves.
    if rng.random() < 0.45 and not underside:
        n = int(rng.integers(5, 30))
        spots = np.zeros((h, w), np.float32)
        for _ in range(n):
            cx, cyy = int(rng.uniform(0, w)), int(rng.uniform(0, h))
            cv2.circle(spots, (cx, cyy), int(rng.integers(1, 3)), float(rng.uniform(0.4, 1.0)), -1, cv2.LINE_AA)
        spots = cv2.GaussianBlur(spots, (0, 0), 0.8)
        color = color * (1 - spots[..., None]) + spots[..., None] * np.array([200, 210, 205], np.float32)
    # Darker, thin edge.
    edge = np.clip(np.abs(across) - 0.85, 0, None) / 0.15
    color *= (1.0 - 0.25 * edge)[..., None]
    return LeafSprite(np.clip(color, 0, 255).astype(np.float32), alpha)


@functools.lru_cache(maxsize=8)
def leaf_bank(seed: int) -> tuple[LeafSprite, ...]:
    """The farm's leaf sprites at :data:`LEAF_REF_LENGTH_PX` (drawn once per farm and process)."""
    rng = rng_for(seed, "leaf-bank")
    return tuple(_leaf(rng, LEAF_REF_LENGTH_PX) for _ in range(LEAF_BANK_SIZE))


def transform_sprite(
    color: np.ndarray, alpha: np.ndarray, length_px: float, angle_deg: float, flip: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Scale a bank sprite to ``length_px``, rotate it by ``angle_deg`` (about its centre), optionally flip.

    Returns (color (h, w, 3), alpha (h, w)) float32, the sprite centred in the output.
    """
    scale = max(length_px, 2.0) / LEAF_REF_LENGTH_PX
    h, w = alpha.shape
    diag = int(math.ceil(math.hypot(h, w) * scale)) + 2
    m = cv2.getRotationMatrix2D((w / 2, h / 2), angle_deg, scale)
    m[0, 2] += diag / 2 - w / 2
    m[1, 2] += diag / 2 - h / 2
    if flip:
        m = np.array([[1, 0, 0], [0, -1, diag]], np.float64) @ np.vstack([m, [0, 0, 1]])
    c = cv2.warpAffine(color, m, (diag, diag), flags=cv2.INTER_LINEAR, borderValue=(0, 0, 0))
    a = cv2.warpAffine(alpha, m, (diag, diag), flags=cv2.INTER_LINEAR, borderValue=0)
    return c, a


# ---- fruit ---------------------------------------------------------------------------------------
GREEN_BGR = np.array([44, 82, 56], np.float32)
RED_BGR = np.array([30, 38, 150], np.float32)
JUVENILE_BGR = np.array([56, 104, 82], np.float32)


def draw_fruit(
    rng: np.random.Generator,
    width_px: float,
    height_px: float,
    redness: float,
    juvenile: bool,
    lobes: int,
    tilt_deg: float,
    ripe_bgr: tuple[float, float, float] | None = None,
    turning_bgr: tuple[float, float, float] | None = None,
) -> FruitSprite:
    """Draw one blocky pepper hanging from its pedicel.

    Args:
        rng: the fruit's own generator (seeded from the fruit id and date).
        width_px, height_px: body size in px.
        redness: 0 (green) .. 1 (red); values in between give a mixed (turning) fruit with red patches.
        juvenile: small, lighter and more matte green fruit.
        lobes: 3 or 4 lobes visible at the bottom.
        tilt_deg: small rotation of the whole fruit.
        ripe_bgr, turning_bgr: the variety's ripe and turning colours (``None``: Red Jet's red and brown).

    Returns:
        The sprite; ``mask.sum()`` is the fruit's full (unoccluded) area in px.
    """
    bw, bh = max(width_px, 3.0), max(height_px, 3.0)
    pad_top = int(bh * 0.45) + 3
    pad = int(max(bw, bh) * 0.12) + 3
    w = int(bw + 2 * pad)
    h = int(bh + pad + pad_top)
    ss = 2
    cx, cy = w / 2, pad_top + bh / 2
    yy, xx = np.mgrid[0 : h * ss, 0 : w * ss].astype(np.float32) / ss
    u = (xx - cx) / (bw / 2)  # -1..1 across the body
    v = (yy - cy) / (bh / 2)  # -1 (shoulder) .. 1 (bottom)
    # Blocky: a superellipse, slightly tapered to the bottom, with lobes on the bottom edge and a dip at the top.
    n = 2.6 + 0.8 * rng.random() if not juvenile else 2.2 + 0.4 * rng.random()
    taper = 1.0 - rng.uniform(0.05, 0.16) * np.clip((v + 1) / 2, 0, 1)
    uu = u / taper
    lobe_wave = np.abs(np.cos(np.pi * lobes * (uu + 1) / 2 / 2))
    vb = v + np.where(v > 0, 0.10 * lobe_wave * np.clip(np.abs(uu) < 0.95, 0, 1), 0.0)
    vb = vb - np.where(v < 0, 0.08 * np.exp(-(uu**2) / 0.08), 0.0)
    r = np.abs(uu) ** n + np.abs(vb) ** n
    body_hi = (r <= 1.0).astype(np.float32)
    # Calyx: a dark olive cap on the shoulder; pedicel: a short curved stem going up.
    cal_w = bw * rng.uniform(0.22, 0.32)
    cal = (((xx - cx) / (cal_w / 2)) ** 2 + ((yy - (cy - bh * 0.47)) / (bh * 0.09)) ** 2) <= 1.0
    ped = np.zeros((h * ss, w * ss), np.uint8)
    bend = rng.uniform(-0.3, 0.3) * bw
    pts = np.array(
        [[cx, cy - bh * 0.48], [cx + bend * 0.3, cy - bh * 0.7], [cx + bend, cy - bh * 0.5 - pad_top * 0.95]]
    )
    cv2.polylines(ped, [(pts * ss).astype(np.int32)], False, 255, max(2, int(bw * 0.09 * ss)), cv2.LINE_AA)
    down = lambda a: cv2.resize(a, (w, h), interpolation=cv2.INTER_AREA)  # noqa: E731
    body = down(body_hi)
    calyx = down(cal.astype(np.float32))
    pedicel = down(ped.astype(np.float32) / 255.0)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    u = (xx - cx) / (bw / 2)
    v = (yy - cy) / (bh / 2)
    # Shading from an approximate normal of the rounded box, light from the upper left and the camera.
    nx = np.clip(u, -1, 1) ** 3
    ny = np.clip(v, -1, 1) ** 3
    nz = np.sqrt(np.clip(1 - 0.6 * (nx**2 + ny**2), 0.05, 1))
    light = np.array([-0.35, -0.45, 0.82])
    lam = np.clip(nx * light[0] + ny * light[1] + nz * light[2], 0, 1)
    shade = 0.32 + 0.78 * lam
    # Creases between the lobes.
    for k in range(1, lobes):
        xk = -1 + 2 * k / lobes
        shade *= 1 - 0.28 * np.exp(-((u - xk) ** 2) / 0.012) * np.clip((v + 0.6) / 1.6, 0, 1)
    if redness <= 0.0:
        t = np.zeros((h, w), np.float32)
    elif redness >= 1.0:
        t = np.ones((h, w), np.float32)
    else:
        # Turning fruit: red patches grow from a random side; the blend passes through dark brown.
        patches = _smooth_noise(rng, h, w, max(bw / 6, 1.5))
        grad = rng.uniform(-1, 1) * u + rng.uniform(-1, 1) * v
        t = np.clip((patches * 0.8 + grad + (redness - 0.5) * 4.0) * 0.5 + 0.5, 0, 1).astype(np.float32)
    base_g = (JUVENILE_BGR if juvenile else GREEN_BGR) * rng.uniform(0.82, 1.18, 3).astype(np.float32)
    base_r = (RED_BGR if ripe_bgr is None else np.array(ripe_bgr, np.float32)) * rng.uniform(0.85, 1.15, 3).astype(np.float32)
    # Chocolate-brown of Red Jet's turning zone (a yellow variety turns through olive).
    mid = np.array([20, 40, 75] if turning_bgr is None else turning_bgr, np.float32)
    tt = t[..., None]
    col = np.where(tt < 0.5, base_g * (1 - 2 * tt) + mid * 2 * tt, mid * (2 - 2 * tt) + base_r * (2 * tt - 1))
    col = col * shade[..., None] * (1 + 0.05 * _smooth_noise(rng, h, w, 3.0))[..., None]
    # Glossy: a sharp specular streak and a softer secondary highlight (weaker on matte juveniles).
    hx, hy = rng.uniform(-0.55, -0.2), rng.uniform(-0.5, -0.1)
    spec = np.exp(-(((u - hx) / 0.13) ** 2 + ((v - hy) / 0.45) ** 2))
    spec += 0.45 * np.exp(-(((u - hx - 0.9) / 0.1) ** 2 + ((v - hy - 0.3) / 0.35) ** 2))
    gloss = rng.uniform(0.5, 1.0) * (0.35 if juvenile else 1.0)
    col = col + (spec * gloss * 200)[..., None]
    cal_col = np.array([30, 85, 60], np.float32) * rng.uniform(0.8, 1.2)
    ped_col = np.array([50, 120, 80], np.float32) * rng.uniform(0.8, 1.2)
    ped_shade = (0.7 + 0.3 * np.clip(1 - np.abs(u) * 2, 0, 1))[..., None]
    color = pedicel[..., None] * ped_col * ped_shade
    alpha = pedicel.copy()
    color = color * (1 - body[..., None]) + col * body[..., None]
    alpha = alpha * (1 - body) + body
    color = color * (1 - calyx[..., None]) + cal_col * shade[..., None] * calyx[..., None]
    alpha = np.maximum(alpha, calyx)
    if abs(tilt_deg) > 0.5:
        color, alpha, body, calyx = tilt_layers((color.astype(np.float32), alpha, body, calyx), (cx, cy), tilt_deg)
    mask = (np.maximum(body, calyx) >= 0.5)
    # Ground truth and pixels agree exactly: a fruit pixel is fully opaque fruit, nothing else is.
    alpha = np.where(mask, 1.0, np.minimum(alpha, 0.999)).astype(np.float32)
    return FruitSprite(np.clip(color, 0, 255).astype(np.float32), alpha, mask, (int(round(cx)), int(round(cy))))
