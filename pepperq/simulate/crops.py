"""Crops as data: a crop's fruit shape, sizes, ripening colours and how its fruit hang (:class:`CropSpec`).

The simulator draws a fruit from its crop's spec: the *shape* (``blocky``: a lobed superellipse, the sweet
pepper; ``round``: a slightly flattened sphere with a star calyx, the tomato, ribbed for a beefsteak), a
mature *width* range, the
colour of each ripening stage (the *variety* sets the ripe colour: a yellow pepper ripens from green through
a mixed stage to yellow) and whether fruit hang alone or in *trusses*.

Quality classes are ripening **stages**, whatever the variety's hue: ``green`` (unripe), ``mixed`` (turning)
and ``red`` (ripe: the variety's ripe colour, red, yellow or orange). One model grades every variety of a
crop, the labour plan's harvest-ready class is always the last stage, and a farm with yellow and red
varieties counts both as ripe. (The alternative, classes per variety, would split the few labelled frames
of a farm over more classes and make the report's classes depend on the variety list.) A grower who wants
hue-specific classes trains a model with its own ``--qualities``; the simulator renders stages.

``pepper``/``red`` is the simulator's original crop: a farm with it renders exactly as before.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import MappingProxyType
from typing import Mapping

import cv2
import numpy as np

__all__ = ["CROPS", "CropSpec", "Variety", "crop_spec", "draw_round_fruit", "tilt_layers"]

SHAPES = ("blocky", "round")


@dataclass(frozen=True)
class Variety:
    """One variety of a crop: the BGR colour of its ripe stage, and of its turning (mixed) stage."""

    name: str
    ripe_bgr: tuple[float, float, float]
    turning_bgr: tuple[float, float, float]


@dataclass(frozen=True)
class CropSpec:
    """One crop.

    Attributes:
        name: ``pepper``, ``tomato``, ...
        shape: ``blocky`` (lobed superellipse) or ``round``.
        width_m: (min, max) mature body width, m.
        aspect: (min, max) height / width.
        green_bgr: the unripe stage's BGR colour (mature fruit).
        varieties: name -> :class:`Variety`; the first is the default.
        truss_size: (min, max) fruit per truss (1, 1: fruit hang alone).
        gloss: (min, max) strength of the specular highlight.
        ribs: (min, max) ribs of a ``round`` fruit's outline and shading (a beefsteak tomato's); (0, 0): smooth.
    """

    name: str
    shape: str
    width_m: tuple[float, float]
    aspect: tuple[float, float]
    green_bgr: tuple[float, float, float]
    varieties: Mapping[str, Variety]
    truss_size: tuple[int, int] = (1, 1)
    gloss: tuple[float, float] = (0.5, 1.0)
    ribs: tuple[int, int] = (0, 0)

    def __post_init__(self) -> None:
        if self.shape not in SHAPES:
            raise ValueError(f"CropSpec {self.name}: shape must be one of {SHAPES}, got {self.shape!r}")
        lo, hi = self.width_m
        if not 0.005 <= lo <= hi <= 0.5:
            raise ValueError(f"CropSpec {self.name}: width_m must be (min, max) in 0.005..0.5 m, got {self.width_m}")
        if not 1 <= self.truss_size[0] <= self.truss_size[1] <= 20:
            raise ValueError(f"CropSpec {self.name}: truss_size must be (min, max) in 1..20, got {self.truss_size}")
        if not (self.ribs == (0, 0) or 3 <= self.ribs[0] <= self.ribs[1] <= 16):
            raise ValueError(f"CropSpec {self.name}: ribs must be (0, 0) or (min, max) in 3..16, got {self.ribs}")
        if not self.varieties:
            raise ValueError(f"CropSpec {self.name}: needs at least one variety")
        object.__setattr__(self, "varieties", MappingProxyType(dict(self.varieties)))

    def variety(self, name: str | None) -> Variety:
        """The named variety (``None`` or ``""``: the crop's first).

        Raises:
            ValueError: an unknown variety, naming the crop's.
        """
        if not name:
            return next(iter(self.varieties.values()))
        if name not in self.varieties:
            raise ValueError(f"crop {self.name!r} has no variety {name!r}; expected one of {list(self.varieties)}")
        return self.varieties[name]


CROPS: Mapping[str, CropSpec] = MappingProxyType({
    # Sweet pepper (the paper's Red Jet, and yellow/orange blocky varieties): 6.5-9.2 cm wide, lobed, alone.
    "pepper": CropSpec(
        "pepper", "blocky", (0.065, 0.092), (0.92, 1.18), (44, 82, 56),
        {"red": Variety("red", (30, 38, 150), (20, 40, 75)),
         "yellow": Variety("yellow", (20, 175, 215), (30, 110, 120)),
         "orange": Variety("orange", (15, 105, 225), (25, 70, 120))},
    ),
    # Round truss tomato: 4.5-7 cm, slightly flattened, trusses of 3-6, glossier; turning fruit go orange.
    "tomato": CropSpec(
        "tomato", "round", (0.045, 0.07), (0.82, 0.98), (70, 150, 105),
        {"red": Variety("red", (35, 40, 190), (40, 120, 215)),
         "yellow": Variety("yellow", (30, 185, 225), (60, 170, 190))},
        truss_size=(3, 6), gloss=(0.7, 1.2),
    ),
    # Beefsteak tomato: 7.5-11 cm, flattened and ribbed, alone or in pairs and threes; ripe pinkish red.
    "beefsteak": CropSpec(
        "beefsteak", "round", (0.075, 0.11), (0.7, 0.88), (80, 155, 110),
        {"red": Variety("red", (60, 55, 200), (60, 130, 215)),
         "pink": Variety("pink", (95, 85, 215), (90, 150, 220))},
        truss_size=(1, 3), gloss=(0.5, 1.0), ribs=(5, 9),
    ),
})


def crop_spec(name: str) -> CropSpec:
    """The named crop.

    Raises:
        ValueError: an unknown crop, naming the known ones.
    """
    if name not in CROPS:
        raise ValueError(f"unknown crop {name!r}; expected one of {list(CROPS)}")
    return CROPS[name]


def _smooth(rng: np.random.Generator, h: int, w: int, sigma: float) -> np.ndarray:
    n = cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32), (0, 0), sigma)
    return (n - n.mean()) / (float(n.std()) or 1.0)


def tilt_layers(layers, centre: tuple[float, float], tilt_deg: float) -> list[np.ndarray]:
    """A fruit sprite's layers (colour, alpha, body, ...) turned by ``tilt_deg`` about ``centre``, bilinear, each
    on its own canvas (all of one size)."""
    m = cv2.getRotationMatrix2D(centre, tilt_deg, 1.0)
    return [cv2.warpAffine(x, m, (x.shape[1], x.shape[0]), flags=cv2.INTER_LINEAR) for x in layers]


def draw_round_fruit(rng: np.random.Generator, crop: CropSpec, variety: Variety, width_px: float, height_px: float,
                     redness: float, juvenile: bool, tilt_deg: float):
    """Draw one round fruit (tomato) with a star calyx: ``(color, alpha, mask, anchor)`` as a FruitSprite has.

    Ripening starts at the blossom end (the bottom) and spreads up, through the variety's turning colour.
    The highlight is a sharp specular spot plus a window-shaped reflection (glossy skin under a bright roof).
    """
    bw, bh = max(width_px, 3.0), max(height_px, 3.0)
    pad_top = int(bh * 0.25) + 3
    pad = int(max(bw, bh) * 0.1) + 3
    w, h = int(bw + 2 * pad), int(bh + pad + pad_top)
    cx, cy = w / 2, pad_top + bh / 2
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    u, v = (xx - cx) / (bw / 2), (yy - cy) / (bh / 2)
    r2 = u**2 + v**2
    groove = None
    if crop.ribs[1] > 0:
        # Ribs: the outline dips between them (radius 1 - depth * (1 - |cos|)), and the skin darkens in the grooves.
        n_ribs = int(rng.integers(crop.ribs[0], crop.ribs[1] + 1))
        turn = np.arctan2(v, u) + rng.uniform(0, np.pi)
        groove = (1.0 - np.abs(np.cos(0.5 * n_ribs * turn))) ** 2
        r2 = r2 / (1.0 - rng.uniform(0.03, 0.06) * groove) ** 2
    body = np.clip((1.0 - np.sqrt(r2)) * min(bw, bh) / 2 + 0.5, 0, 1).astype(np.float32)  # antialiased edge
    nz = np.sqrt(np.clip(1 - r2, 0.0, 1))
    lam = np.clip(-0.35 * u - 0.45 * v + 0.82 * nz, 0, 1)
    shade = 0.3 + 0.8 * lam
    if groove is not None:
        shade = shade * (1.0 - 0.18 * groove * np.clip(np.sqrt(r2), 0, 1))
    green = np.array(crop.green_bgr, np.float32) * (1.15 if juvenile else 1.0)
    ripe = np.array(variety.ripe_bgr, np.float32)
    turning = np.array(variety.turning_bgr, np.float32)
    if redness <= 0:
        t = np.zeros((h, w), np.float32)
    elif redness >= 1:
        t = np.ones((h, w), np.float32)
    else:
        t = np.clip((v + 1) / 2 * 0.9 + 0.25 * _smooth(rng, h, w, max(bw / 5, 1.0)) + 2.0 * redness - 1.0, 0, 1)
    tt = t[..., None].astype(np.float32)
    col = np.where(tt < 0.5, green * (1 - 2 * tt) + turning * 2 * tt, turning * (2 - 2 * tt) + ripe * (2 * tt - 1))
    col = col * rng.uniform(0.85, 1.15, 3).astype(np.float32)
    col = col * shade[..., None] * (1 + 0.04 * _smooth(rng, h, w, 2.0))[..., None]
    gloss = rng.uniform(*crop.gloss) * (0.4 if juvenile else 1.0)
    hx, hy = rng.uniform(-0.5, -0.2), rng.uniform(-0.55, -0.25)
    spot = np.exp(-(((u - hx) / 0.12) ** 2 + ((v - hy) / 0.1) ** 2))
    window = np.exp(-(((u - hx * 0.6) / 0.3) ** 2 + ((v - hy * 0.4) / 0.22) ** 2)) * 0.35
    col = col + ((spot + window) * gloss * 210)[..., None]
    alpha = body.copy()
    color = col * body[..., None]
    # Star calyx: 5-6 green sepals radiating from the stem scar, on top of the body.
    calyx = np.zeros((h, w), np.float32)
    top = (int(round(cx)), int(round(cy - bh * 0.42)))
    n_sepals = int(rng.integers(5, 7))
    for k in range(n_sepals):
        ang = 2 * np.pi * k / n_sepals + rng.uniform(-0.3, 0.3)
        ln = bw * rng.uniform(0.18, 0.3)
        end = (int(round(top[0] + ln * np.cos(ang))), int(round(top[1] + 0.45 * ln * np.sin(ang))))
        cv2.line(calyx, top, end, 1.0, max(1, int(bw * 0.05)), cv2.LINE_AA)
    cv2.line(calyx, top, (top[0] + int(rng.uniform(-0.1, 0.1) * bw), max(0, top[1] - pad_top + 1)), 1.0,
             max(1, int(bw * 0.06)), cv2.LINE_AA)
    cal_col = np.array([40, 110, 60], np.float32) * rng.uniform(0.8, 1.2)
    color = color * (1 - calyx[..., None]) + cal_col * calyx[..., None]
    alpha = np.maximum(alpha, calyx)
    if abs(tilt_deg) > 0.5:
        color, alpha, body = tilt_layers((color.astype(np.float32), alpha, body), (cx, cy), tilt_deg)
    mask = body >= 0.5  # the stem and sepals beyond the body are not fruit (as a pepper's pedicel)
    alpha = np.where(mask, 1.0, np.minimum(alpha, 0.999)).astype(np.float32)
    # Straight colour (not premultiplied), as the sprites module's: divide out the edge alpha.
    color = np.where(alpha[..., None] > 1e-3, color / np.maximum(alpha, 1e-3)[..., None], 0)
    return np.clip(color, 0, 255).astype(np.float32), alpha, mask, (int(round(cx)), int(round(cy)))
